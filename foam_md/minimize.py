"""Minimisers that move the free bubbles on an energy that carries a state.

Each method is a jax-md style ``(init_fn, apply_fn)`` pair on a
:class:`MinimizerState`, for a ``force_fn(R, energy_state, **kwargs) ->
(F, energy_state, energy)`` (see :func:`force_function`):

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
from typing import Callable, Optional

import numpy as np
import jax
import jax.numpy as jnp
from jax_md import dataclasses, minimize, util

from foam_md.errors import FoamInputError
from foam_md.interaction import Interaction

METHODS = ('fire', 'descent', 'overdamped')


@dataclasses.dataclass
class DescentState:
  """Positions ``[n, 3]`` and the masked net forces ``[n, 3]`` at them."""
  position: jnp.ndarray
  force: jnp.ndarray


@dataclasses.dataclass
class MinimizerState:
  """A minimiser's state: ``dynamics`` (jax-md's ``FireDescentState`` or a
  :class:`DescentState`, both with ``position`` and ``force``), the energy's
  state and the ``energy`` at ``dynamics.position``."""
  dynamics: object
  energy_state: object
  energy: jnp.ndarray

  @property
  def position(self):
    return self.dynamics.position

  @property
  def force(self):
    return self.dynamics.force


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


def descent(force_fn: Callable, shift_fn: Callable, radii, step: float = 0.1,
            max_move: float = 0.1):
  """Simultaneous steepest descent: each bubble moves by ``step F_i``, at
  most ``max_move R_i`` (the original study's cap is 0.1 R)."""
  cap = max_move * jnp.asarray(radii)[:, None]

  def init_fn(R, energy_state, **kwargs):
    F, energy_state, e = force_fn(R, energy_state, force_scale=0., **kwargs)
    return MinimizerState(DescentState(R, F), energy_state, e)

  def apply_fn(state, **kwargs):
    F = state.force
    norm = jnp.linalg.norm(F, axis=1, keepdims=True)
    move = step * F * jnp.minimum(1., cap / jnp.maximum(step * norm, 1e-300))
    R = shift_fn(state.position, move)
    F_new, energy_state, e = force_fn(R, state.energy_state, force_scale=_largest(F), **kwargs)
    return MinimizerState(DescentState(R, F_new), energy_state, e)
  return init_fn, apply_fn


def overdamped(force_fn: Callable, shift_fn: Callable, radii, dt: float = 0.1,
               gamma: float = 1.0):
  """Zero-temperature overdamped dynamics: the uncapped gradient step
  ``dr = (dt / gamma) F``."""
  return descent(force_fn, shift_fn, radii, step=dt / gamma, max_move=np.inf)


def fire(force_fn: Callable, shift_fn: Callable, dt_start: float = 0.1, dt_max: float = 0.4,
         n_min: int = 5, f_inc: float = 1.1, f_dec: float = 0.5, alpha_start: float = 0.1,
         f_alpha: float = 0.99):
  """jax-md's FIRE (``minimize.fire_descent``, same parameters) on a
  state-carrying ``force_fn``."""
  dt_start, dt_max, n_min, f_inc, f_dec, alpha_start, f_alpha = util.static_cast(
      dt_start, dt_max, n_min, f_inc, f_dec, alpha_start, f_alpha)

  def init_fn(R, energy_state, **kwargs):
    F, energy_state, e = force_fn(R, energy_state, force_scale=0., **kwargs)
    dynamics = minimize.FireDescentState(R, jnp.zeros_like(R), F, 1.0, dt_start, alpha_start,
                                         jnp.zeros((), jnp.int32))
    return MinimizerState(dynamics, energy_state, e)

  def apply_fn(state, **kwargs):
    R, P, F, M, dt, alpha, n_pos = dataclasses.unpack(state.dynamics)
    # simulate.velocity_verlet
    dt_vv = util.f32(dt)
    dt_2 = util.f32(dt_vv / 2)
    P = P + dt_2 * F
    R = shift_fn(R, dt_vv * P / M, **kwargs)
    F, energy_state, e = force_fn(R, state.energy_state, force_scale=_largest(state.force),
                                  **kwargs)
    P = P + dt_2 * F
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
    dynamics = minimize.FireDescentState(R, P, F, M, dt, alpha, n_pos)
    return MinimizerState(dynamics, energy_state, e)
  return init_fn, apply_fn


def minimizer(method: str, force_fn: Callable, shift_fn: Callable, radii,
              dt: Optional[float] = None, step: Optional[float] = None):
  """``(init_fn(R, energy_state, **kwargs), apply_fn(state, **kwargs))`` of
  a method name (``dt``: FIRE's initial step, with ``dt_max = 4 dt``, or the
  overdamped time step; ``step``: the descent factor)."""
  if method == 'fire':
    return fire(force_fn, shift_fn, dt_start=dt or 0.1, dt_max=4 * (dt or 0.1))
  if method == 'descent':
    return descent(force_fn, shift_fn, radii, step=step or 0.1)
  if method == 'overdamped':
    return overdamped(force_fn, shift_fn, radii, dt=dt or 0.1)
  raise FoamInputError(f"unknown equilibration method {method!r}; use one of {', '.join(METHODS)}")
