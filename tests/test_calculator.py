"""The ASE calculator: ASE's optimisers and constraints on foam_md energies."""
import numpy as np
import pytest
from ase.calculators.calculator import PropertyNotImplementedError
from ase.calculators.fd import calculate_numerical_forces, calculate_numerical_stress
from ase.constraints import FixAtoms
from ase.filters import FrechetCellFilter
from ase.optimize import BFGS, FIRE
from ase.stress import full_3x3_to_voigt_6_stress

from foam_md import barostat, bubbles, structures
from foam_md.calculator import FoamCalculator
from foam_md.external import HarmonicCage
from foam_md.models import Durian, MorseWitten
from foam_md.scene import Scene


@pytest.fixture(scope='module')
def mw_calculator():
  return FoamCalculator(MorseWitten())


def test_forces_are_minus_the_energy_gradient(mw_calculator):
  atoms = structures.fcc_cluster(0.2)
  atoms.positions += np.random.default_rng(1).normal(scale=0.02, size=atoms.positions.shape)
  atoms.calc = mw_calculator
  np.testing.assert_allclose(atoms.get_forces(), calculate_numerical_forces(atoms, eps=1e-5), atol=1e-8)
  assert mw_calculator.results['valid']


def test_ase_bfgs_with_fixatoms_matches_the_foam_md_minimiser(mw_calculator):
  atoms = structures.fcc_cluster(0.2)
  atoms.positions[0] += [0.08, 0.05, -0.03]
  start = atoms.positions.copy()
  atoms.set_constraint(FixAtoms(indices=range(1, 13)))
  atoms.calc = mw_calculator
  BFGS(atoms, logfile=None).run(fmax=1e-10, steps=200)
  np.testing.assert_array_equal(atoms.positions[1:], start[1:])
  np.testing.assert_allclose(atoms.positions[0], 0., atol=1e-9)
  reference = Scene(start, 1.0, model=MorseWitten(), fixed='outer').equilibrate()
  assert atoms.get_potential_energy() == pytest.approx(reference.energy, rel=1e-12)


@pytest.mark.parametrize('model', [Durian(), MorseWitten()], ids=['durian', 'morse_witten'])
def test_cage_forces_away_from_symmetric_positions(model):
  # a pressed pair off the cage's axis and centre: the calculator's forces are
  # minus the gradient of its energy (central finite differences), and the
  # cage's part is -2 k (|r - c| - r0) (r - c)/|r - c| on each bubble
  cage = HarmonicCage(r0=0.6, k=1.5, center=(0.1, -0.2, 0.05))
  atoms = structures.bubble_pair(2.0)
  atoms.positions = [[-0.75, 0.12, -0.2], [0.9, -0.35, 0.3]]
  atoms.calc = FoamCalculator(model, externals=[cage])
  forces = atoms.get_forces()
  assert atoms.calc.results['valid']
  np.testing.assert_allclose(forces, calculate_numerical_forces(atoms, eps=1e-5), atol=1e-8)
  bare = atoms.copy()
  bare.calc = FoamCalculator(model)
  dr = atoms.positions - cage.center
  r = np.linalg.norm(dr, axis=1, keepdims=True)
  cage_force = -2 * cage.k * (r - cage.r0) * dr / r
  np.testing.assert_allclose(forces - bare.get_forces(), cage_force, atol=1e-10)
  # not a symmetric state: net force along the pair and off it
  assert np.abs(forces.sum(0)).max() > 0.1 and np.abs(forces).max() > 0.1


def test_externals_and_periodic_cells():
  atoms = structures.fcc_crystal(0.2, (2, 2, 2))
  atoms.calc = FoamCalculator(Durian())
  d = structures.nn_distance(0.2)
  # 6 contacts per bubble, each (k/2) delta^2
  assert atoms.get_potential_energy() == pytest.approx(32 * 6 * 0.25 * (2 - d) ** 2, rel=1e-12)
  assert np.abs(atoms.get_forces()).max() < 1e-12
  pair = structures.bubble_pair(2.0)
  pair.calc = FoamCalculator(Durian(), externals=[HarmonicCage(r0=0.5)])
  # both bubbles at r = 1: the cage stretch is 0.5 each, no overlap
  assert pair.get_potential_energy() == pytest.approx(2 * 0.5 ** 2, rel=1e-14)


# -- stress and ASE's cell tools -------------------------------------------------

def _shaken_crystal(liquid_fraction=0.25, shear=None, seed=0):
  atoms = structures.fcc_crystal(liquid_fraction, (2, 2, 2))
  if shear is not None:  # a triclinic cell: the box and bubbles deformed by F
    atoms.set_cell(atoms.cell[:] @ np.asarray(shear).T, scale_atoms=True)
  atoms.positions += np.random.default_rng(seed).normal(scale=0.02, size=atoms.positions.shape)
  return atoms


SHEAR = [[1.02, 0.03, -0.01], [0.0, 0.99, 0.02], [0.01, 0.0, 1.0]]


@pytest.mark.parametrize('model', [Durian(), MorseWitten()], ids=['durian', 'morse_witten'])
def test_stress_is_ases_sign_and_voigt_order_of_the_scene_stress(model):
  # one calculator sees a cubic cell first, then a triclinic one: the second is
  # the first's compiled program deformed (a perturbation), checked against a
  # scene built on the triclinic cell itself and against ASE's finite
  # differences of the energy under strain
  calc = FoamCalculator(model)
  first = _shaken_crystal()
  first.calc = calc
  first.get_stress()
  atoms = _shaken_crystal(shear=SHEAR, seed=1)
  atoms.calc = calc
  stress = atoms.get_stress()
  positions, radii, box = bubbles.to_arrays(atoms)
  S = Scene(positions, radii, box, model).stress(positions)
  assert np.abs(S - S.T).max() < 1e-12 and np.abs(S - np.diag(np.diag(S))).max() > 1e-4
  xx, yy, zz, yz, xz, xy = -S[0, 0], -S[1, 1], -S[2, 2], -S[1, 2], -S[0, 2], -S[0, 1]
  np.testing.assert_allclose(stress, [xx, yy, zz, yz, xz, xy], rtol=1e-10, atol=1e-14)
  np.testing.assert_allclose(stress, calculate_numerical_stress(atoms, eps=1e-6), atol=1e-9)
  # ASE's pressure is minus a third of its stress trace: the osmotic pressure
  assert -stress[:3].mean() == pytest.approx(np.trace(S) / 3, rel=1e-12) and np.trace(S) > 0
  assert calc.results['valid']


def test_free_space_has_no_stress():
  atoms = structures.fcc_cluster(0.2)
  atoms.calc = FoamCalculator(Durian())
  with pytest.raises(PropertyNotImplementedError):
    atoms.get_stress()


def test_frechet_cell_filter_relaxes_box_and_bubbles_as_the_barostat():
  # the same shaken crystal relaxed to the same osmotic pressure by ASE (FIRE
  # on FrechetCellFilter, which minimises E + p V over the cell and positions)
  # and by foam_md.barostat.relax_at_pressure (isotropic box scaling, brentq):
  # the same volume, liquid fraction and an fcc crystal at rest
  from threadpoolctl import threadpool_limits
  pressure = 0.05
  atoms = _shaken_crystal()
  atoms.calc = FoamCalculator(Durian())
  # numpy's many-threaded BLAS is slower than one thread on these 105-number
  # problems of the optimiser, badly so on a loaded machine
  with threadpool_limits(1):
    opt = FIRE(FrechetCellFilter(atoms, scalar_pressure=pressure), logfile=None)
    assert opt.run(fmax=1e-8, steps=1000)
  positions, radii, box = bubbles.to_arrays(_shaken_crystal())
  reference = barostat.relax_at_pressure(Scene(positions, radii, box, Durian()), pressure=pressure)
  assert reference.converged
  assert atoms.get_volume() == pytest.approx(abs(np.linalg.det(reference.state.box)), rel=1e-8)
  assert -atoms.get_stress()[:3].mean() == pytest.approx(pressure, rel=1e-7)
  assert np.abs(atoms.get_stress()[3:]).max() < 1e-8  # no shear stress left
  assert np.abs(atoms.get_forces()).max() < 1e-8
  cell = atoms.cell.cellpar()
  np.testing.assert_allclose(cell[3:], 90., atol=1e-6)  # the cubic cell stays cubic
  np.testing.assert_allclose(cell[:3], cell[0], rtol=1e-7)


def test_a_periodic_cell_with_a_field_works_in_its_first_cell_only():
  from foam_md.errors import FoamInputError
  from foam_md.external import Gravity
  atoms = _shaken_crystal()
  field = Gravity(bond_number=0.05)
  atoms.calc = FoamCalculator(Durian(), externals=[field])
  positions, radii, box = bubbles.to_arrays(atoms)
  scene = Scene(positions, radii, box, Durian(), [field])
  e_contacts, e_external, forces, _ = scene.evaluate(positions)
  assert atoms.get_potential_energy() == pytest.approx(float(e_contacts + e_external), rel=1e-12)
  np.testing.assert_allclose(atoms.get_forces(), forces, atol=1e-14)
  np.testing.assert_allclose(atoms.get_stress(), full_3x3_to_voigt_6_stress(-scene.stress(positions)),
                             atol=1e-14)
  atoms.set_cell(atoms.cell[:] * 1.01, scale_atoms=True)
  with pytest.raises(FoamInputError, match='FoamCalculator: external fields'):
    atoms.get_forces()
