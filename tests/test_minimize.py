"""Minimisers: the state-carrying FIRE is jax-md's FIRE step for step; descent
and overdamped are the step rules they claim (checked against NumPy)."""
import numpy as np
import pytest
import jax
import jax.numpy as jnp
from jax_md import minimize as jmd_minimize

from foam_md import structures
from foam_md.external import HarmonicCage
from foam_md.interaction import stateless
from foam_md.minimize import force_function, minimizer
from foam_md.models import Durian, MorseWitten
from foam_md.scene import Scene


@pytest.fixture(scope='module')
def cell():
  R = structures.fcc_cluster(0.2).positions.copy()
  R[0] += [0.08, 0.05, -0.03]
  return R


def _steps(init_fn, apply_fn, R, steps, **kwargs):
  run = jax.jit(lambda R: jax.lax.fori_loop(
      0, steps, lambda _, s: apply_fn(s, **kwargs), init_fn(R, **kwargs)))
  return run(jnp.asarray(R))


def test_fire_with_an_empty_state_is_jax_md_fire_bitwise(cell):
  scene = Scene(cell, 1.0, model=Durian(), externals=[HarmonicCage(r0=0.5)])
  force_fn = force_function(scene.interaction, scene.free)
  init, apply = minimizer('fire', force_fn, scene.space.shift, scene.radii, dt=0.1)
  ours = _steps(lambda R, **kw: init(R, scene.interaction.init(R), **kw), apply, cell, 60, r0=0.6)
  plain = lambda R, **kw: -jax.grad(scene.energy_fn)(R, **kw)
  j_init, j_apply = jmd_minimize.fire_descent(plain, scene.space.shift, dt_start=0.1, dt_max=0.4)
  theirs = _steps(j_init, j_apply, cell, 60, r0=0.6)
  np.testing.assert_array_equal(np.asarray(ours.position), np.asarray(theirs.position))
  np.testing.assert_array_equal(np.asarray(ours.force), np.asarray(theirs.force))
  assert float(ours.dynamics.dt) == float(theirs.dt)


def test_warm_started_morse_witten_fire_follows_jax_md_fire(cell):
  # the Morse-Witten minimiser threads the contact forces through FIRE; with
  # every step solved to the full tolerance (step_tol = 0) its steps must be
  # jax-md's FIRE steps on the energy solved from scratch every time
  scene = Scene(cell, 1.0, model=MorseWitten(step_tol=0.), fixed='outer')
  steps = 60
  warm = scene.equilibrate(max_steps=steps, chunk=steps, dt=0.05)
  free = jnp.asarray(scene.free)[:, None]
  force = lambda R: jnp.where(free, -jax.grad(scene.energy_fn)(R), 0.)
  init, apply = jmd_minimize.fire_descent(force, scene.space.shift, dt_start=0.05, dt_max=0.2)
  state = _steps(init, apply, cell, steps)
  assert warm.steps == steps
  np.testing.assert_allclose(np.asarray(warm.position), np.asarray(state.position), atol=1e-10)


def _numpy_descent(scene, R, steps, step, cap, **kwargs):
  """The step rule written out: every bubble moves by step F_i, at most cap R_i."""
  R = np.array(R)
  for _ in range(steps):
    F = scene.forces(R, **kwargs)
    norm = np.linalg.norm(F, axis=1, keepdims=True)
    move = step * F
    too_far = step * norm > cap * scene.radii[:, None]
    if too_far.any():
      move = np.where(too_far, move * cap * scene.radii[:, None] / np.where(too_far, step * norm, 1.),
                      move)
    R = R + move
  return R


@pytest.mark.parametrize('method,step,cap,k', [('descent', 0.1, 0.1, 20.),
                                               ('overdamped', 0.1, np.inf, 1.)])
def test_descent_and_overdamped_are_their_step_rules(cell, method, step, cap, k):
  # a stiff cage makes the first descent steps hit the 0.1 R cap
  R = cell * 1.3
  scene = Scene(R, 1.0, model=Durian(), externals=[HarmonicCage(r0=0.5, k=k)])
  kw = {'dt': step} if method == 'overdamped' else {'step': step}
  result = scene.equilibrate(R, method=method, max_steps=12, chunk=12, **kw)
  expected = _numpy_descent(scene, R, 12, step, cap)
  np.testing.assert_allclose(np.asarray(result.position), expected, atol=1e-13, rtol=1e-13)
  if method == 'descent':
    first = np.linalg.norm(np.asarray(
        scene.equilibrate(R, method=method, max_steps=1, chunk=12, **kw).position) - R, axis=1)
    assert np.isclose(first.max(), 0.1, rtol=1e-12)  # the cap acted


def test_overdamped_draws_no_random_numbers(cell):
  # overdamped at kT = 0 is deterministic: one step is exactly R + dt F
  scene = Scene(cell, 1.0, model=Durian(), fixed='outer')
  force_fn = force_function(stateless(scene.energy_fn, uses_neighbor=True), scene.free)
  init, apply = minimizer('overdamped', force_fn, scene.space.shift, scene.radii, dt=0.07)
  state = init(jnp.asarray(cell), None)
  one = apply(state)
  np.testing.assert_array_equal(np.asarray(one.position),
                                np.asarray(cell + 0.07 * np.asarray(state.force)))
