"""Tests for foam_md.structures: lattice geometry, liquid fractions, errors."""
import itertools

import numpy as np
import pytest
from ase.neighborlist import neighbor_list

from foam_md import bubbles, structures
from foam_md.errors import FoamInputError

FRACTIONS = [0.05, 0.151, 0.2, 1 - np.pi / (3 * np.sqrt(2)), 0.36]
REPEATS = [(1, 1, 1), (2, 3, 1), (3, 3, 3)]
CRYSTALS = [structures.fcc_crystal, structures.hcp_crystal]
CLUSTERS = [structures.fcc_cluster, structures.hcp_cluster]


def pair_distances(positions):
  i, j = np.triu_indices(len(positions), 1)
  return np.linalg.norm(positions[i] - positions[j], axis=1)


def distinct(values, scale):
  """Sorted distinct values, merged where equal up to round-off."""
  values = np.sort(values)
  return values[np.concatenate([[True], np.diff(values) > 1e-9 * scale])]


def test_nn_distance_value_and_inverse():
  assert abs(structures.nn_distance(0.2) - 1.949116838463274) < 1e-12
  assert abs(structures.nn_distance(0.2, radius=1.5)
             - 1.5 * 1.949116838463274) < 1e-12
  # Touching spheres, d = 2R, sit at the critical fraction 1 - pi / (3 sqrt 2).
  phi_c = 1 - np.pi / (3 * np.sqrt(2))
  assert abs(structures.liquid_fraction_of_crystal(2.0) - phi_c) < 1e-12
  assert abs(structures.nn_distance(phi_c) - 2.0) < 1e-12
  for phi in FRACTIONS:
    for radius in (0.5, 1.0, 2.0):
      d = structures.nn_distance(phi, radius)
      assert abs(structures.liquid_fraction_of_crystal(d, radius) - phi) < 1e-12


@pytest.mark.parametrize('crystal', CRYSTALS)
@pytest.mark.parametrize('repeat', REPEATS)
def test_crystal_liquid_fraction_from_box_volume(crystal, repeat):
  per_cell = 4 if crystal is structures.fcc_crystal else 2
  for phi in FRACTIONS:
    atoms = crystal(phi, repeat=repeat)
    assert len(atoms) == per_cell * np.prod(repeat)
    assert atoms.pbc.all()
    radii = atoms.arrays['radius']
    assert radii.dtype == np.float64 and np.all(radii == 1.0)
    gas = len(atoms) * 4 / 3 * np.pi / abs(np.linalg.det(atoms.cell[:]))
    assert abs(1 - gas - phi) < 1e-12
    assert abs(bubbles.liquid_fraction(radii, atoms.cell[:]) - phi) < 1e-12


def test_crystal_cells():
  d = structures.nn_distance(0.2)
  fcc = structures.fcc_crystal(0.2, repeat=(2, 1, 3))
  np.testing.assert_allclose(fcc.cell[:], np.diag([2, 1, 3]) * np.sqrt(2) * d,
                             rtol=0, atol=1e-12)
  hcp = structures.hcp_crystal(0.2)
  lengths, angles = hcp.cell.lengths(), hcp.cell.angles()
  np.testing.assert_allclose(lengths, [d, d, np.sqrt(8 / 3) * d], rtol=1e-12)
  np.testing.assert_allclose(angles, [90, 90, 120], rtol=1e-12)


@pytest.mark.parametrize('crystal', CRYSTALS)
@pytest.mark.parametrize('repeat', [(1, 1, 1), (2, 2, 2)])
def test_crystal_has_twelve_neighbours_at_d(crystal, repeat):
  phi = 0.2
  d = structures.nn_distance(phi)
  atoms = crystal(phi, repeat=repeat)
  # The second shell of both lattices is at sqrt(2) d, beyond this cut-off.
  i, distance = neighbor_list('id', atoms, 1.2 * d)
  assert np.all(np.bincount(i, minlength=len(atoms)) == 12)
  np.testing.assert_allclose(distance, d, rtol=1e-12)


@pytest.mark.parametrize('cluster', CLUSTERS)
def test_thirteen_cell(cluster):
  d = structures.nn_distance(0.2)
  atoms = cluster()
  assert len(atoms) == 13
  assert not atoms.pbc.any() and atoms.cell.rank == 0
  assert np.all(atoms.positions[0] == 0.0)
  np.testing.assert_allclose(np.linalg.norm(atoms.positions[1:], axis=1), d,
                             rtol=1e-12)
  mask = bubbles.outer_mask(atoms.positions)
  assert mask.dtype == bool and not mask[0] and mask[1:].all()
  np.testing.assert_allclose(cluster(spacing=2.1).positions,
                             atoms.positions * 2.1 / d, atol=1e-12)
  big = cluster(radius=2.0)
  np.testing.assert_allclose(big.positions, 2 * atoms.positions, atol=1e-12)
  assert np.all(big.arrays['radius'] == 2.0)


def test_hcp_and_fcc_clusters_differ():
  d = structures.nn_distance(0.2)
  fcc = structures.fcc_cluster().positions / d
  hcp = structures.hcp_cluster().positions / d
  # fcc: second-neighbour distances within the 13 cell are sqrt 2, sqrt 3, 2;
  # hcp adds c = sqrt(8/3) between a bubble above and its mirror image below.
  np.testing.assert_allclose(distinct(pair_distances(fcc), 1),
                             np.sqrt([1, 2, 3, 4]), rtol=1e-12)
  np.testing.assert_allclose(distinct(pair_distances(hcp), 1),
                             np.sqrt([1, 2, 8 / 3, 3, 11 / 3, 4]), rtol=1e-12)
  # hcp along c: 6 in plane, 3 above, 3 below, the lower three right under the
  # upper three.
  height = np.sqrt(2 / 3)
  z = np.round(hcp[1:, 2] / height, 9)
  assert list(np.bincount((z + 1).astype(int))) == [3, 6, 3]
  above, below = hcp[1:][z == 1], hcp[1:][z == -1]
  np.testing.assert_allclose(np.sort(above[:, :2], axis=0),
                             np.sort(below[:, :2], axis=0), atol=1e-12)


def fcc_radii_within(limit):
  """Independent reference: sorted distances, in units of d, of the fcc sites
  within limit * d, enumerated as integer points with i + j + k even (unit d/sqrt 2)."""
  reach = int(np.ceil(limit * np.sqrt(2)))
  grid = np.array(list(itertools.product(range(-reach, reach + 1), repeat=3)))
  grid = grid[grid.sum(axis=1) % 2 == 0]
  radial = np.sort(np.linalg.norm(grid, axis=1) / np.sqrt(2))
  return radial[radial <= limit + 1e-9]


def test_shells_cut_a_sphere():
  d = structures.nn_distance(0.2)
  fcc = structures.fcc_cluster(shells=2)
  reference = fcc_radii_within(2.0)
  assert len(fcc) == len(reference) == 1 + 12 + 6 + 24 + 12
  np.testing.assert_allclose(np.linalg.norm(fcc.positions, axis=1) / d,
                             reference, atol=1e-12)
  assert len(structures.fcc_cluster(shells=3)) == len(fcc_radii_within(3.0))
  # Known ideal-hcp coordination shells: 12, 6, 2, 18, 12, 6 up to 2d.
  radial = np.round(np.linalg.norm(
      structures.hcp_cluster(shells=2).positions, axis=1) / d, 9)
  _, counts = np.unique(radial, return_counts=True)
  assert list(counts) == [1, 12, 6, 2, 18, 12, 6]
  # Only the centre and the first shell have all 12 contacts inside the cut.
  assert np.sum(~bubbles.outer_mask(fcc.positions)) == 13


@pytest.mark.parametrize('cluster', CLUSTERS)
def test_n_bubbles_keeps_closest_sites(cluster):
  d = structures.nn_distance(0.2)
  np.testing.assert_allclose(cluster(n_bubbles=13).positions,
                             cluster().positions, rtol=0, atol=1e-12)
  atoms = cluster(n_bubbles=30)
  assert len(atoms) == 30
  assert np.all(np.diff(np.linalg.norm(atoms.positions, axis=1)) > -1e-12 * d)
  # 30 cuts through the third shell (1 + 12 + 6 < 30 < 1 + 12 + 6 + 24 for fcc,
  # 1 + 12 + 6 + 2 for hcp); the sites kept there are the first of a sphere
  # cut in the same tie-breaking order.
  np.testing.assert_allclose(atoms.positions, cluster(shells=3).positions[:30],
                             rtol=0, atol=1e-12)
  np.testing.assert_array_equal(cluster(n_bubbles=30).positions, atoms.positions)


def test_bubble_pair():
  pair = structures.bubble_pair(2.5, radius=(1.0, 0.5), axis=(0, 0, 2))
  np.testing.assert_allclose(pair.positions, [[0, 0, -1.25], [0, 0, 1.25]])
  np.testing.assert_array_equal(pair.arrays['radius'], [1.0, 0.5])
  assert not pair.pbc.any()
  default = structures.bubble_pair()
  np.testing.assert_allclose(default.positions, [[-1, 0, 0], [1, 0, 0]])
  assert bubbles.outer_mask(default.positions).all()
  with pytest.raises(FoamInputError, match='axis'):
    structures.bubble_pair(axis=(0, 0, 0))


def test_random_packing():
  atoms = structures.random_packing(200, 0.3, polydispersity=0.1, seed=7)
  again = structures.random_packing(200, 0.3, polydispersity=0.1, seed=7)
  other = structures.random_packing(200, 0.3, polydispersity=0.1, seed=8)
  np.testing.assert_array_equal(atoms.positions, again.positions)
  np.testing.assert_array_equal(atoms.arrays['radius'], again.arrays['radius'])
  assert not np.allclose(atoms.positions, other.positions)
  side = atoms.cell.lengths()[0]
  np.testing.assert_allclose(atoms.cell[:], side * np.eye(3), rtol=0, atol=0)
  assert np.all((atoms.positions >= 0) & (atoms.positions < side))
  _, radii, box = bubbles.to_arrays(atoms)
  assert abs(bubbles.liquid_fraction(radii, box) - 0.3) < 1e-12

  mono = structures.random_packing(50, 0.25, radius=1.5)
  assert np.all(mono.arrays['radius'] == 1.5)
  assert abs(bubbles.liquid_fraction(mono.arrays['radius'], mono.cell[:])
             - 0.25) < 1e-12


def test_random_packing_polydispersity():
  radii = structures.random_packing(2000, 0.2, polydispersity=0.2,
                                    radius=1.3).arrays['radius']
  assert abs(np.mean(radii) - 1.3) < 1e-12
  assert np.all(radii > 0)
  # Standard error of the sample relative std is about 0.2 / sqrt(2 n) = 0.003.
  assert abs(np.std(radii) / np.mean(radii) - 0.2) < 0.015


def test_bad_parameters():
  for phi in (0.0, 1.0, -0.1, 1.5, np.nan, 'wet'):
    with pytest.raises(FoamInputError, match='liquid fraction'):
      structures.fcc_crystal(phi)
  # Wet foams above phi_c are fine: the bubbles of the crystal do not touch.
  assert structures.nn_distance(0.5) > 2.0
  for repeat in ((1, 2), (0, 1, 1), (1.5, 1, 1), (True, 1, 1), 2, 'abc'):
    with pytest.raises(FoamInputError, match='repeat'):
      structures.hcp_crystal(0.2, repeat=repeat)
  with pytest.raises(FoamInputError, match='radius'):
    structures.fcc_crystal(0.2, radius=0.0)
  with pytest.raises(FoamInputError, match='not both'):
    structures.fcc_cluster(liquid_fraction=0.2, spacing=2.0)
  with pytest.raises(FoamInputError, match='shells'):
    structures.hcp_cluster(shells=0)
  with pytest.raises(FoamInputError, match='n_bubbles'):
    structures.fcc_cluster(n_bubbles=2.5)
  with pytest.raises(FoamInputError, match='polydispersity'):
    structures.random_packing(10, 0.2, polydispersity=-0.1)
  with pytest.raises(FoamInputError, match='too small'):
    structures.liquid_fraction_of_crystal(1.5)
