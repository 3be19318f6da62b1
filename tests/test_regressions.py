"""Regression tests for bugs and performance changes found while benchmarking
(scripts/bench_speed.py, bench_accuracy.py, stress.py)."""
import numpy as np
import pytest
import jax
import jax.numpy as jnp

from foam_md import structures
from foam_md.equilibrate import METHODS, Equilibrator
from foam_md.scene import HarmonicCage, Model, Scene


def _with_trivial_state(energy_fn):
  """The same energy with a (useless) warm-start state, so that the
  Equilibrator takes its state-carrying path."""
  def energy(R, **kwargs):
    return energy_fn(R, **kwargs)

  def energy_with_state(R, neighbor, state, **kwargs):
    return energy_fn(R, **kwargs), state + 1
  energy.warm_start = (lambda R, neighbor: jnp.zeros((), jnp.int32), energy_with_state)
  return energy


@pytest.mark.parametrize('method', METHODS)
def test_state_carrying_minimisers_equal_the_plain_ones_bitwise(method):
  # the warm-start path re-implements jax-md's FIRE and our descent and
  # overdamped steps with a state threaded through: same steps, same numbers
  R = structures.fcc_cluster(0.2).positions.copy()
  R[0] += [0.08, 0.05, -0.03]
  scene = Scene(R, 1.0, model=Model('durian'), externals=[HarmonicCage(r0=0.5)])
  energy = lambda R, **kw: scene.energy_fn(R, None, **kw)
  runs = []
  for fn in (energy, _with_trivial_state(energy)):
    eq = Equilibrator(fn, scene.space.shift, scene.radii, method=method, chunk=7,
                      force_tol=1e-13)
    runs.append(eq.run(R, max_steps=60, r0=0.6))
  a, b = runs
  assert a.steps == b.steps == 60
  np.testing.assert_array_equal(np.asarray(a.position), np.asarray(b.position))
  np.testing.assert_array_equal(a.history.max_force, b.history.max_force)
  np.testing.assert_array_equal(a.history.energy, b.history.energy)


def test_morse_witten_warm_start_reaches_the_same_state():
  # carrying the contact forces between steps changes only the solver's
  # starting point: the run ends at the same equilibrium, exactly converged
  R = structures.fcc_cluster(0.2).positions.copy()
  R[0] += [0.08, 0.05, -0.03]
  scene = Scene(R, 1.0, model=Model('morse_witten'), fixed='outer')
  energy = lambda R, **kw: scene.energy_fn(R, None, **kw)   # no warm_start attribute
  cold = Equilibrator(energy, scene.space.shift, scene.radii, scene.free).run(R)
  warm = scene.equilibrate()
  assert hasattr(scene.energy_fn, 'warm_start')
  assert cold.converged and warm.converged
  np.testing.assert_allclose(np.asarray(warm.position), np.asarray(cold.position), atol=1e-10)
  np.testing.assert_allclose(np.asarray(warm.position)[0], 0., atol=1e-10)
  report = scene.analyse(warm.position)
  assert report['valid'] and report['solver']['max_residual'] < 1e-12


def test_two_periodic_durian_scenes_with_cell_lists_in_one_process():
  # the Durian cutoff was a jax array, which jax-md stores as the list's static
  # cell_size; a second scene's minimiser could then fail to trace ("arrays
  # cannot be passed as metadata fields"), as in a sweep over the skin
  pair = Scene(structures.bubble_pair(2.0).positions, 1.0, model=Model('morse_witten'),
               externals=[HarmonicCage(r0=0.9)])
  assert pair.equilibrate(force_tol=1e-10).converged
  R, radii, box = structures.to_arrays(structures.random_packing(300, 0.2, 0.1, seed=3))
  tight = Scene(R, radii, box, Model('durian')).equilibrate(force_tol=1e-12, max_steps=200000)
  assert tight.converged
  for skin in (0.05, 0.8):
    scene = Scene(R, radii, box, Model('durian'), skin=skin)
    assert scene.uses_neighbor_list and not scene._neighbor_kwargs()[0]['disable_cell_list']
    # the static field must be a plain number (hashable, compared by value)
    assert not isinstance(scene.allocate().cell_size, jax.Array)
    result = scene.equilibrate(force_tol=1e-8, max_steps=200000)
    assert result.converged
    assert result.energy == pytest.approx(tight.energy, rel=1e-10)


def test_runs_and_evaluations_with_neighbour_lists_compile_once():
  # jax-md puts a new cell-list object (a static pytree field) into every list
  # it allocates; a jitted chunk handed a fresh list compiled again on every
  # run (1-2 s each). Lists for new runs are now the last one updated.
  R, radii, box = structures.to_arrays(structures.random_packing(200, 0.2, 0.1, seed=4))
  scene = Scene(R, radii, box, Model('durian'))
  eq = scene.equilibrator(chunk=20)
  for _ in range(3):
    eq.run(R, max_steps=20)
  assert eq._run_chunk._cache_size() == 1
  for _ in range(2):
    scene.analyse(R)
  assert scene._evaluate_jit._cache_size() == 1


def test_second_morse_witten_run_reuses_the_compiled_chunk():
  # a new run's energy state keeps the last run's slot capacity; for all
  # pairs that capacity is bounded by n - 1, and a second run took it past
  # the bound (a new shape: a recompilation of every chunk)
  scene = Scene(structures.bubble_pair(2.0).positions, 1.0, model=Model('morse_witten'),
                externals=[HarmonicCage(r0=0.9)])
  first = scene.equilibrate()
  second = scene.equilibrate()
  eq = scene.equilibrator(dt=0.05)
  assert eq._run_chunk._cache_size() == 1 and eq._init._cache_size() == 1
  assert first.steps == second.steps and first.converged
