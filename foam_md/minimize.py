"""Minimisers that move the free bubbles on an energy that carries a state.

Each method is a :class:`Method`, its step split around the one force
evaluation, driven by :func:`stepper` on a :class:`MinimizerState` for a
``force_fn(R, energy_state, **kwargs) -> (F, energy_state, energy)`` (see
:func:`force_function`); :func:`minimizer` gives jax-md's ``(init_fn,
apply_fn)`` pair of it:

- ``fire`` (default): jax-md's FIRE (``jax_md.minimize.fire_descent``), the
  same velocity-Verlet step and FIRE update operation by operation, with the
  energy state threaded through (jax-md's force function cannot return one;
  ``tests/test_minimize.py`` pins the steps to jax-md's).
- ``descent``: the original study's steepest descent. All bubbles move at
  once (sequential updates rippled through symmetric structures) by
  ``step * F_i``, the displacement capped at ``0.1 R_i``.
- ``overdamped``: overdamped dynamics ``dr/dt = F / gamma`` at zero
  temperature, i.e. the gradient step ``dr = (dt / gamma) F`` (what
  ``jax_md.simulate.brownian`` does at ``kT = 0``, without drawing noise).
"""
from typing import Callable, NamedTuple, Optional

import numpy as np
import jax
import jax.numpy as jnp
from jax_md import dataclasses, minimize, util

from foam_md.errors import FoamInputError
from foam_md.interaction import Interaction

METHODS = ('fire', 'descent', 'overdamped')
# without a model's default_dt: FIRE's first step and the overdamped time
# step; FIRE's largest step is DT_MAX times its first (the models choose dt
# with that factor in mind: foam_md.models.MorseWitten.default_dt); the
# descent factor
DT = 0.1
DT_MAX = 4
STEP = 0.1


@dataclasses.dataclass
class DescentState:
  """Positions ``[n, 3]`` and the masked net forces ``[n, 3]`` at them."""
  position: jnp.ndarray
  force: jnp.ndarray


@dataclasses.dataclass
class MinimizerState:
  """A minimiser's state: ``dynamics`` (jax-md's ``FireDescentState`` or a
  :class:`DescentState`, both with ``position`` and ``force``), the energy's
  state, the ``energy`` at ``dynamics.position``, and ``fresh``: no force is
  known yet (the next step evaluates it where the bubbles stand)."""
  dynamics: object
  energy_state: object
  energy: jnp.ndarray
  fresh: jnp.ndarray

  @property
  def position(self):
    return self.dynamics.position

  @property
  def force(self):
    return self.dynamics.force


class Method(NamedTuple):
  """A minimiser as three pure pieces around its one force evaluation:
  ``start(R, F) -> dynamics`` (the state at ``R`` with its force known),
  ``move(dynamics) -> (dynamics, R_next)`` (before the force at the next
  positions) and ``finish(dynamics, R_next, F) -> dynamics`` (after it)."""
  start: Callable
  move: Callable
  finish: Callable


def force_function(interaction: Interaction, free) -> Callable:
  """``force_fn(R, energy_state, neighbor=None, force_scale=0., **kwargs) ->
  (F, energy_state, energy)``: ``F = -dE/dR`` ``[n, 3]`` with fixed bubbles'
  rows zeroed, from one value-and-gradient pass."""
  free = jnp.asarray(free)[:, None]

  def energy(R, state, neighbor, kwargs):
    return interaction.apply(R, state, neighbor, **kwargs)

  value_and_grad = jax.value_and_grad(energy, has_aux=True)

  def force_fn(R, state, neighbor=None, **kwargs):
    (e, state), grad = value_and_grad(R, state, neighbor, kwargs)
    return jnp.where(free, -grad, 0.), state, e
  return force_fn


def _largest(F):
  # the largest net force, which an energy's solve may follow (force_scale)
  return jnp.max(jnp.linalg.norm(F, axis=1))


def stepper(method: Method, force_fn: Callable):
  """``(fresh(R, energy_state), step(state, **kwargs))``: a fresh state
  knows no force; a step of it evaluates the force where the bubbles stand
  (the start), any other step moves them. The force evaluation is written
  once, so a program that starts and steps compiles it once."""
  def fresh(R, energy_state):
    return MinimizerState(method.start(R, jnp.zeros_like(R)), energy_state,
                          jnp.zeros((), R.dtype), jnp.ones((), bool))

  def step(state, **kwargs):
    moved, R_next = method.move(state.dynamics)
    R = jnp.where(state.fresh, state.position, R_next)
    scale = jnp.where(state.fresh, 0., _largest(state.force))
    F, energy_state, e = force_fn(R, state.energy_state, force_scale=scale, **kwargs)
    dynamics = jax.tree_util.tree_map(lambda a, b: jnp.where(state.fresh, a, b),
                                      method.start(R, F), method.finish(moved, R, F))
    return MinimizerState(dynamics, energy_state, e, jnp.zeros((), bool))
  return fresh, step


def descent(shift_fn: Callable, radii, step: float = STEP, max_move: float = 0.1) -> Method:
  """Simultaneous steepest descent: each bubble moves by ``step F_i``, at
  most ``max_move R_i`` (the original study's cap is 0.1 R)."""
  cap = max_move * jnp.asarray(radii)[:, None]

  def move(d):
    norm = jnp.linalg.norm(d.force, axis=1, keepdims=True)
    displacement = step * d.force * jnp.minimum(1., cap / jnp.maximum(step * norm, 1e-300))
    return d, shift_fn(d.position, displacement)
  return Method(DescentState, move, lambda d, R, F: DescentState(R, F))


def overdamped(shift_fn: Callable, radii, dt: float = DT, gamma: float = 1.0) -> Method:
  """Zero-temperature overdamped dynamics: the uncapped gradient step
  ``dr = (dt / gamma) F``."""
  return descent(shift_fn, radii, step=dt / gamma, max_move=np.inf)


def fire(shift_fn: Callable, dt_start: float = DT, dt_max: float = DT_MAX * DT, n_min: int = 5,
         f_inc: float = 1.1, f_dec: float = 0.5, alpha_start: float = 0.1,
         f_alpha: float = 0.99) -> Method:
  """jax-md's FIRE (``minimize.fire_descent``, same parameters), split
  around its force evaluation."""
  dt_start, dt_max, n_min, f_inc, f_dec, alpha_start, f_alpha = util.static_cast(
      dt_start, dt_max, n_min, f_inc, f_dec, alpha_start, f_alpha)

  def start(R, F):
    return minimize.FireDescentState(R, jnp.zeros_like(R), F, jnp.ones((), R.dtype),
                                     dt_start, alpha_start, jnp.zeros((), jnp.int32))

  def move(d):
    # simulate.velocity_verlet, first half
    dt_2 = util.f32(util.f32(d.dt) / 2)
    P = d.momentum + dt_2 * d.force
    return d.set(momentum=P), shift_fn(d.position, util.f32(d.dt) * P / d.mass)

  def finish(d, R, F):
    R_, P, F_, M, dt, alpha, n_pos = dataclasses.unpack(d)
    P = P + util.f32(util.f32(dt) / 2) * F
    # minimize.fire_descent
    F_norm = jnp.sqrt(jnp.sum(F ** 2) + 1e-6)
    P_norm = jnp.sqrt(jnp.sum(P ** 2))
    F_dot_P = jnp.sum(F * P)
    P = P + alpha * (F * P_norm / F_norm - P)
    n_pos = jnp.where(F_dot_P >= 0, n_pos + 1, 0)
    dt_choice = jnp.array([dt * f_inc, dt_max])
    dt = jnp.where(F_dot_P > 0, jnp.where(n_pos > n_min, jnp.min(dt_choice), dt), dt)
    dt = jnp.where(F_dot_P < 0, dt * f_dec, dt)
    alpha = jnp.where(F_dot_P > 0, jnp.where(n_pos > n_min, alpha * f_alpha, alpha), alpha)
    alpha = jnp.where(F_dot_P < 0, alpha_start, alpha)
    P = (F_dot_P >= 0) * P
    return minimize.FireDescentState(R, P, F, M, dt, alpha, n_pos)
  return Method(start, move, finish)


def method(name: str, shift_fn: Callable, radii, dt: Optional[float] = None,
           step: Optional[float] = None) -> Method:
  """The :class:`Method` of a name (``dt``: FIRE's initial step, with
  ``dt_max = 4 dt``, or the overdamped time step; ``step``: the descent
  factor)."""
  dt, step = DT if dt is None else dt, STEP if step is None else step
  if name == 'fire':
    return fire(shift_fn, dt_start=dt, dt_max=DT_MAX * dt)
  if name == 'descent':
    return descent(shift_fn, radii, step=step)
  if name == 'overdamped':
    return overdamped(shift_fn, radii, dt=dt)
  raise FoamInputError(f"unknown equilibration method {name!r}; use one of {', '.join(METHODS)}")


def minimizer(name: str, force_fn: Callable, shift_fn: Callable, radii,
              dt: Optional[float] = None, step: Optional[float] = None):
  """jax-md's pair ``(init_fn(R, energy_state, **kwargs), apply_fn(state,
  **kwargs))`` of a method name (see :func:`method`)."""
  fresh, step_fn = stepper(method(name, shift_fn, radii, dt, step), force_fn)
  return (lambda R, energy_state, **kwargs: step_fn(fresh(R, energy_state), **kwargs)), step_fn
