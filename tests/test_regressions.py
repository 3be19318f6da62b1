"""Regression tests for bugs and performance changes found while benchmarking
(scripts/bench_speed.py, bench_accuracy.py, stress.py)."""
import numpy as np
import pytest
import jax
import jax.numpy as jnp

from foam_md import bubbles, structures
from foam_md.equilibrate import Equilibrator
from foam_md.external import HarmonicCage
from foam_md.interaction import stateless
from foam_md.models import Durian, MorseWitten
from foam_md.morse_witten import MorseWittenState
from foam_md.neighbors import NeighborPolicy
from foam_md.scene import Scene


def test_morse_witten_warm_start_reaches_the_same_state():
  # carrying the contact forces between steps changes only the solver's
  # starting point: the run ends at the same equilibrium, exactly converged
  R = structures.fcc_cluster(0.2).positions.copy()
  R[0] += [0.08, 0.05, -0.03]
  scene = Scene(R, 1.0, model=MorseWitten(), fixed='outer')
  # solved from scratch at every step: a stateless interaction
  cold = Equilibrator(stateless(scene.energy_fn, uses_neighbor=True), scene.space.shift,
                      scene.radii, scene.free, dt=0.05).run(R)
  warm = scene.equilibrate()
  assert isinstance(scene.parts.minimised.init(jnp.asarray(R)), MorseWittenState)
  assert cold.converged and warm.converged
  np.testing.assert_allclose(np.asarray(warm.position), np.asarray(cold.position), atol=1e-10)
  np.testing.assert_allclose(np.asarray(warm.position)[0], 0., atol=1e-10)
  report = scene.analyse(warm.position)
  assert report.valid and report.extra['solver']['max_residual'] < 1e-12


def test_two_periodic_durian_scenes_with_cell_lists_in_one_process():
  # the Durian cutoff was a jax array, which jax-md stores as the list's static
  # cell_size; a second scene's minimiser could then fail to trace ("arrays
  # cannot be passed as metadata fields"), as in a sweep over the skin
  pair = Scene(structures.bubble_pair(2.0).positions, 1.0, model=MorseWitten(),
               externals=[HarmonicCage(r0=0.9)])
  assert pair.equilibrate(force_tol=1e-10).converged
  R, radii, box = bubbles.to_arrays(structures.random_packing(300, 0.2, 0.1, seed=3))
  tight = Scene(R, radii, box, Durian()).equilibrate(force_tol=1e-12, max_steps=200000)
  assert tight.converged
  for skin in (0.05, 0.8):
    scene = Scene(R, radii, box, Durian(), skin=skin)
    policy = NeighborPolicy.for_space(scene.space, scene.cutoff, skin)
    assert scene.uses_neighbor_list and not policy.kwargs['disable_cell_list']
    # the static field must be a plain number (hashable, compared by value)
    assert not isinstance(scene.allocate().cell_size, jax.Array)
    result = scene.equilibrate(force_tol=1e-8, max_steps=200000)
    assert result.converged
    assert result.energy == pytest.approx(tight.energy, rel=1e-10)


def test_runs_and_evaluations_with_neighbour_lists_compile_once():
  # jax-md puts a new cell-list object (a static pytree field) into every list
  # it allocates; a jitted chunk handed a fresh list compiled again on every
  # run (1-2 s each). Lists for new runs are now the last one updated.
  R, radii, box = bubbles.to_arrays(structures.random_packing(200, 0.2, 0.1, seed=4))
  scene = Scene(R, radii, box, Durian())
  eq = scene.equilibrator(chunk=20)
  for _ in range(3):
    eq.run(R, max_steps=20)
  assert eq._run_chunk._cache_size() == 1
  for _ in range(2):
    scene.analyse(R)
  assert scene._evaluate._cache_size() == 1


def test_second_morse_witten_run_reuses_the_compiled_chunk():
  # a new run's energy state keeps the last run's slot capacity; for all
  # pairs that capacity is bounded by n - 1, and a second run took it past
  # the bound (a new shape: a recompilation of every chunk)
  scene = Scene(structures.bubble_pair(2.0).positions, 1.0, model=MorseWitten(),
                externals=[HarmonicCage(r0=0.9)])
  first = scene.equilibrate()
  second = scene.equilibrate()
  eq = scene.equilibrator()
  # the start is the first iteration of the chunk program: one program
  assert eq._run_chunk._cache_size() == 1 and scene._evaluate._cache_size() == 1
  assert first.steps == second.steps and first.converged


@pytest.mark.parametrize('model', [Durian(), MorseWitten()])
def test_models_on_a_list_never_build_the_all_pairs_table(model, monkeypatch):
  # Durian built the n (n - 1) / 2 pair table with a list too: 37 GB at
  # 10^5 bubbles; the table is for scenes without a list only
  from foam_md import contacts
  built = []
  all_pairs = contacts.all_pairs
  monkeypatch.setattr(contacts, 'all_pairs', lambda n: built.append(n) or all_pairs(n))
  atoms = structures.fcc_crystal(0.2, (3, 3, 3))
  scene = Scene.from_atoms(atoms, model=model, neighbor_list=True)
  R = atoms.positions + np.random.default_rng(0).normal(0., 0.01, atoms.positions.shape)
  result = scene.equilibrate(R, max_steps=3, progress=False)
  assert built == [] and result.steps == 3
  Scene.from_atoms(atoms, model=model, neighbor_list=False)
  assert built == [len(atoms)]
