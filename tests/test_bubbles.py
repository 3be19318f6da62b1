"""Tests for foam_md.bubbles: arrays and files to bubble Atoms and back, errors."""
import ase.io
import numpy as np
import pytest
from ase import Atoms

from foam_md import bubbles, structures
from foam_md.errors import FoamInputError


def test_extxyz_roundtrip_keeps_radius(tmp_path):
  crystal = structures.hcp_crystal(0.2, repeat=(2, 1, 1), radius=1.2)
  ase.io.write(tmp_path / 'crystal.extxyz', crystal)
  back = bubbles.read_structure(tmp_path / 'crystal.extxyz')
  assert back.get_chemical_symbols() == ['X'] * len(crystal)
  np.testing.assert_allclose(back.positions, crystal.positions, atol=1e-7)
  np.testing.assert_allclose(back.cell[:], crystal.cell[:], atol=1e-7)
  assert back.arrays['radius'].dtype == np.float64
  np.testing.assert_array_equal(back.arrays['radius'], 1.2)
  assert back.pbc.all()

  fixed = np.arange(13) > 0
  cluster = structures.fcc_cluster()
  caged = bubbles.from_arrays(cluster.positions, np.linspace(0.9, 1.1, 13),
                              fixed=fixed)
  ase.io.write(tmp_path / 'cage.extxyz', caged)
  positions, radii, box = bubbles.to_arrays(
      bubbles.read_structure(tmp_path / 'cage.extxyz'))
  assert box is None
  np.testing.assert_allclose(radii, np.linspace(0.9, 1.1, 13), rtol=1e-7)
  np.testing.assert_allclose(positions, cluster.positions, atol=1e-7)
  np.testing.assert_array_equal(ase.io.read(tmp_path / 'cage.extxyz')
                                .arrays['fixed'], fixed)


def test_read_structure_defaults_radius(tmp_path):
  ase.io.write(tmp_path / 'plain.xyz', Atoms('X2', positions=[[0, 0, 0], [2, 0, 0]]))
  atoms = bubbles.read_structure(tmp_path / 'plain.xyz')
  assert atoms.arrays['radius'].dtype == np.float64
  np.testing.assert_array_equal(atoms.arrays['radius'], [1.0, 1.0])


def test_to_and_from_arrays():
  positions = np.array([[0.0, 0, 0], [1, 2, 3]])
  atoms = bubbles.from_arrays(positions, [1.0, 2.0], box=[4, 5, 6],
                              fixed=[True, False])
  got_positions, got_radii, box = bubbles.to_arrays(atoms)
  assert got_positions.dtype == got_radii.dtype == np.float64
  np.testing.assert_array_equal(got_positions, positions)
  np.testing.assert_array_equal(got_radii, [1.0, 2.0])
  np.testing.assert_array_equal(box, np.diag([4.0, 5.0, 6.0]))
  np.testing.assert_array_equal(atoms.arrays['fixed'], [True, False])
  assert list(atoms.constraints[0].get_indices()) == [0]
  free = bubbles.from_arrays(positions, 1.0)
  assert bubbles.to_arrays(free)[2] is None and not free.pbc.any()
  # Atoms built elsewhere, without radii, are unit bubbles.
  np.testing.assert_array_equal(bubbles.to_arrays(Atoms('X3'))[1], 1.0)
  with pytest.raises(FoamInputError, match='mixed periodicity'):
    bubbles.to_arrays(Atoms('X', cell=[2, 2, 2], pbc=[True, True, False]))


def test_liquid_fraction():
  assert abs(bubbles.liquid_fraction([1.0], 10.0)
             - (1 - 4 / 3 * np.pi / 1000)) < 1e-15
  tilted = np.array([[2.0, 0, 0], [1, 2, 0], [0, 0, 2]])
  assert abs(bubbles.liquid_fraction([0.5], tilted)
             - (1 - np.pi / 48)) < 1e-15
  with pytest.raises(FoamInputError, match='periodic box'):
    bubbles.liquid_fraction([1.0], None)


def test_bad_bubbles_name_the_index():
  positions = np.zeros((3, 3)) + np.arange(3)[:, None]
  with pytest.raises(FoamInputError, match='bubble 1 has radius -1'):
    bubbles.from_arrays(positions, [1.0, -1.0, 1.0])
  with pytest.raises(FoamInputError, match='bubble 2 has radius 0'):
    bubbles.from_arrays(positions, [1.0, 1.0, 0.0])
  positions[2, 1] = np.nan
  with pytest.raises(FoamInputError, match='bubble 2 has a non-finite position'):
    bubbles.from_arrays(positions, 1.0)
  atoms = structures.fcc_cluster()
  atoms.positions[5, 0] = np.inf
  with pytest.raises(FoamInputError, match='bubble 5'):
    bubbles.to_arrays(atoms)
  with pytest.raises(FoamInputError, match=r'shape \[n, 3\]'):
    bubbles.from_arrays(np.zeros((3, 2)), 1.0)
  with pytest.raises(FoamInputError, match='bubble 0'):
    bubbles.outer_mask(np.zeros((2, 3)), radii=[-1.0, 1.0])


def test_bad_files(tmp_path):
  missing = tmp_path / 'missing.extxyz'
  with pytest.raises(FoamInputError, match='missing.extxyz not found'):
    bubbles.read_structure(missing)
  garbage = tmp_path / 'garbage.extxyz'
  garbage.write_text('not a structure\n')
  with pytest.raises(FoamInputError, match='cannot read .*garbage.extxyz'):
    bubbles.read_structure(garbage)
  empty = tmp_path / 'empty.extxyz'
  ase.io.write(empty, Atoms())
  with pytest.raises(FoamInputError, match='no bubble positions'):
    bubbles.read_structure(empty)
  bad = tmp_path / 'bad.extxyz'
  atoms = structures.bubble_pair()
  atoms.arrays['radius'][1] = -2.0
  ase.io.write(bad, atoms)
  with pytest.raises(FoamInputError, match='bad.extxyz: bubble 1 has radius'):
    bubbles.read_structure(bad)
