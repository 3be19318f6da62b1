"""The ASE calculator: ASE's optimisers and constraints on foam_md energies."""
import numpy as np
import pytest
from ase.calculators.fd import calculate_numerical_forces
from ase.constraints import FixAtoms
from ase.optimize import BFGS

from foam_md import structures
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
