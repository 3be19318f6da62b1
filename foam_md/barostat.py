"""States at a given pressure: the box relaxed with the bubbles.

:func:`relax_at_pressure` scales a periodic box, ``F = s I`` (isotropic) or
``F = I + (s - 1) e_a e_a^T`` (``axis = a``: only that box length), relaxing
the bubbles at each ``s`` (:class:`foam_md.deform.Deformable`: the scale is
the traced ``perturbation`` of one compiled program, each relaxation starting
from the last), until the osmotic pressure ``trace(stress) / 3`` (isotropic)
or the axial stress ``stress_aa`` reaches the target. That is the minimum
over the box of ``E + p V`` (isotropic) or of ``E + f L`` for an axial
force ``f`` on a box of length ``L`` along the axis, since ``dE/dL = -A
stress_aa`` with the cross-section ``A = V / L`` (which axial scaling keeps).

Why a search of its own rather than jax-md's box FIRE
(``minimize.fire_descent`` on ``NPTBox`` style states): the Morse-Witten
energy carries a contact solve and a range of validity that the scene's
minimiser already handles (overflow regrowth, range checks), and a
bracketing root search on ``log s`` (SciPy's ``brentq``) converges to round-off
in the scale, with each step a relaxation the scene has compiled once.

The pressure falls as the box grows (a bracket is found by doubling steps
in ``log s``); where compressing leaves the model's range (Morse-Witten past
its limit) before the target is reached, the state returned is the most
compressed valid one with ``valid = False`` and the reason; so does a
target that would need a box thinner than twice the interaction range (its
minimum image would miss contacts): such a box is not relaxed at all.
"""
import dataclasses
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
from scipy.optimize import brentq

from foam_md.deform import Deformable, State
from foam_md.space import too_thin
from foam_md.errors import FoamInputError

# relative tolerance on the reached pressure
PRESSURE_TOL = 1e-8
# first step in log(scale) of the bracket search (doubled each time) and the
# resolution of the boundary of the model's range it may have to locate
FIRST_STEP = 0.01
RANGE_RESOLUTION = 1e-7
MAX_RELAXATIONS = 200


@dataclass(frozen=True)
class PressureState:
  """The outcome of :func:`relax_at_pressure`.

  Attributes:
    state: the relaxed :class:`~foam_md.deform.State` (box, real positions,
      stress, analysis).
    target: the pressure asked for (gamma / R0). reached: what the state
      has (``trace(stress)/3``, or ``stress_aa`` with an axis).
    axis: None (isotropic) or the axis index. scale: the box scale ``s``.
    converged: reached within ``pressure_tol`` of the target and the
      bubbles relaxed. valid: the state is valid and the target reachable;
      validity_reason: why not. relaxations: how many were run.
    stop_reason: why the search stopped early (an interrupt), else None.
  """
  state: State
  target: float
  reached: float
  axis: Optional[int]
  scale: float
  converged: bool
  valid: bool
  validity_reason: Optional[str]
  relaxations: int
  stop_reason: Optional[str] = None

  def to_json(self) -> dict:
    """The per-state keys of ``results.json`` with the pressure search's."""
    out = self.state.to_json()
    out.update(converged=self.converged, valid=self.valid, validity_reason=self.validity_reason,
               pressure_target=self.target, pressure_reached=self.reached,
               pressure_axis=None if self.axis is None else 'xyz'[self.axis],
               box_scale=self.scale, pressure_relaxations=self.relaxations)
    if self.stop_reason is not None:
      out['stop_reason'] = self.stop_reason
    return out


def _gradient(s, axis):
  if axis is None:
    return np.eye(3) * s
  F = np.eye(3)
  F[axis, axis] = s
  return F


def axial_length(box, axis: int) -> float:
  """The box's length along ``axis`` (its cell vector along it; the other two
  must lie across it, as in an orthorhombic box)."""
  box = np.asarray(box, float)
  along = np.flatnonzero(np.abs(box[:, axis]) > 1e-12)
  if len(along) != 1 or np.any(np.abs(np.delete(box[along[0]], axis)) > 1e-12):
    raise FoamInputError('equilibrate.pressure_axis: the axial mode needs one cell vector along '
                         'the axis and the other two across it (an orthorhombic box)')
  return float(abs(box[along[0], axis]))


WHERE = 'equilibrate.pressure'  # how errors name a pressure run


def check(scene, axis: Optional[int] = None) -> None:
  """Refuse a ``scene`` whose box cannot be relaxed to a pressure (free
  space, an axis the box has no length along, fields or walls that do not
  follow the scaling), before anything runs; the errors name
  ``equilibrate.pressure``."""
  if axis is not None and axis not in (0, 1, 2):
    raise FoamInputError(f'equilibrate.pressure_axis: expected 0, 1 or 2, got {axis!r}')
  if not scene.space.periodic:
    raise FoamInputError(f'{WHERE}: a pressure needs a periodic box (free space has no volume)')
  if axis is not None:
    axial_length(scene.space.box, axis)
  # a growing box: the check needs no new reference
  Deformable(scene, axis=axis, where=WHERE).check(_gradient(np.exp(FIRST_STEP), axis))


def relax_at_pressure(scene, positions=None, pressure: Optional[float] = None,
                      axis: Optional[int] = None, force: Optional[float] = None,
                      pressure_tol: float = PRESSURE_TOL, max_relaxations: int = MAX_RELAXATIONS,
                      stop: Optional[Callable[[], Optional[str]]] = None,
                      **equilibrate) -> PressureState:
  """Relax a periodic ``scene``'s box and bubbles to a target pressure.

  Args:
    scene: a periodic :class:`~foam_md.scene.Scene` (its box is the start).
    positions: start positions ``[n, 3]`` (default the scene's).
    pressure: the target osmotic pressure (gamma / R0, > 0): ``trace(stress)/3``,
      or with ``axis`` the axial stress ``stress_aa``.
    axis: None (isotropic scaling) or 0, 1, 2: only that box length changes.
    force: with ``axis``, instead of ``pressure``: the axial force (gamma
      R0) on the box's cross-section, ``stress_aa V / L``.
    pressure_tol: relative tolerance on the reached pressure.
    max_relaxations: bound on the relaxations of the search.
    stop: called after each relaxation; a returned reason (an interrupt)
      ends the search at the best state so far, not converged.
    equilibrate: :meth:`~foam_md.scene.Scene.equilibrate` arguments of
      every relaxation (``force_tol``, ``max_steps``, ``method``, ...).

  Returns:
    a :class:`PressureState`.
  """
  check(scene, axis)
  if force is not None:
    if axis is None or pressure is not None:
      raise FoamInputError(f'{WHERE}: give a pressure, or an axis and a force')
    # dE/dL = -stress_aa V / L, and axial scaling keeps V / L
    box = scene.space.box
    pressure = force * axial_length(box, axis) / abs(np.linalg.det(box))
    where = 'axial force'
  else:
    where = WHERE
  if pressure is None or not np.isfinite(pressure) or not pressure > 0:
    raise FoamInputError(f'{where}: must be > 0, got {pressure!r} (foams only push: a foam at '
                         'zero pressure has unjammed, and any larger box would do)')
  body = Deformable(scene, positions, axis=axis, where=WHERE, **equilibrate)
  count = [0]

  def relax(u):
    """``(state, ok, pressure, why not ok)`` at the scale ``exp(u)``; a box
    too thin for the interaction range has no state."""
    F = _gradient(np.exp(u), axis)
    thin = too_thin(scene.space.box @ F.T, scene.cutoff)
    if thin:
      return None, False, np.nan, f'the box would be too thin: {thin}'
    if count[0] >= max_relaxations:
      raise FoamInputError(f'{WHERE}: no pressure {pressure:g} within '
                           f'{max_relaxations} relaxations of the box')
    count[0] += 1
    last = body.reference
    state = body.relax(F)
    ok = state.analysis.valid and state.result.stop_reason is None
    if not ok:
      body.reference = last  # the next relaxation starts from the last good state
    value = state.pressure if axis is None else float(state.stress[axis, axis])
    return state, ok, value, None if ok else (state.analysis.validity_reason
                                              or state.result.stop_reason)

  def done(value):
    return abs(value - pressure) <= pressure_tol * pressure

  states = {}  # log(scale) -> (state, ok, pressure, why not ok)

  def record(u):
    states.pop(u, None)  # the last recorded last
    states[u] = relax(u)
    reason = stop() if stop is not None else None
    if reason is not None:
      raise Stopped(reason)
    return states[u]

  def best():
    return min((k for k in states if states[k][1]), default=list(states)[-1],
               key=lambda k: abs(states[k][2] - pressure))

  def outcome(u, reason=None):
    state, ok, value, why = states[u]
    if not ok:
      reason = why
    converged = reason is None and state.result.converged and done(value)
    return PressureState(state, pressure, value, axis, float(np.exp(u)), bool(converged),
                         reason is None, reason, count[0])

  def search():
    u, step = 0., FIRST_STEP
    _, ok, value, _ = record(u)
    # a start outside the model's range: grow the box until it is inside
    while not ok:
      u += step
      step *= 2
      _, ok, value, _ = record(u)
    if done(value):
      return outcome(u)
    # a bracket: pressure above the target at lo (the smaller box), below at hi
    if value > pressure:
      lo = u
      while value > pressure:
        u += step
        step *= 2
        _, ok, value, _ = record(u)
        if not ok:
          return outcome(u)
        if value > pressure:
          lo = u
      hi = u
    else:
      hi, bad = u, None
      while True:
        if bad is None:
          u = hi - step
          step *= 2
        else:  # bisect towards where the model's range ends
          u = 0.5 * (hi + bad)
        state, ok, value, why = record(u)
        if not ok:
          bad = u
          if hi - bad < RANGE_RESOLUTION:
            limit = "the model's range" if state is not None else 'what the periodic box allows'
            return outcome(hi, f'the target pressure {pressure:.6g} is beyond {limit}: '
                               f'the highest pressure of a valid state is {states[hi][2]:.6g} '
                               f'(more compressed: {why})')
        elif value >= pressure:
          lo = u
          break
        else:
          hi = u
    if done(states[lo][2]):
      return outcome(lo)

    class Stop(Exception):
      """Ends the root search at a state within tolerance, or outside the range."""

    def residual(u):
      # the bracket's ends are taken as recorded: relaxed again (from another
      # start) a foam may land in another metastable state, of the other sign
      _, ok, value, _ = states[u] if u in (lo, hi) else record(u)
      if not ok or done(value):
        raise Stop
      return value - pressure
    try:
      brentq(residual, lo, hi, xtol=1e-15, rtol=4 * np.finfo(float).eps, maxiter=max_relaxations)
    except Stop:
      pass
    last = list(states)[-1]
    return outcome(last if not states[last][1] else best())

  try:
    return search()
  except Stopped as stopped:
    return dataclasses.replace(outcome(best()), converged=False, stop_reason=str(stopped))


class Stopped(Exception):
  """A stop requested between two relaxations (its reason)."""
