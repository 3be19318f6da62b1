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
(``minimize.fire_descent_box``, whose box is a deformation of a reference
box as :class:`~foam_md.deform.Deformable`'s is, its ``mask`` this module's
``axis``): the Morse-Witten
energy carries a contact solve and a range of validity that the scene's
minimiser already handles (overflow regrowth, range checks), and a
bracketing root search on ``log s`` (SciPy's ``brentq``) converges to round-off
in the scale, with each step a relaxation the scene has compiled once.

The pressure falls as the box grows (a bracket is found by doubling steps
in ``log s``); where compressing leaves the model's range (Morse-Witten past
its limit) before the target is reached, the state returned is the most
compressed valid one with ``valid = False`` and the reason.
"""
import dataclasses
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
from scipy.optimize import brentq

from foam_md.deform import Deformable, State
from foam_md.errors import FoamInputError

# relative tolerance on the reached pressure
PRESSURE_TOL = 1e-8
# first step in log(scale) of the bracket search (doubled each time) and the
# resolution of the boundary of the model's range it may have to locate
FIRST_STEP = 0.01
RANGE_RESOLUTION = 1e-7
MAX_RELAXATIONS = 200
AXIS = 'equilibrate.pressure_axis'  # how errors name the axis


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


def check_target(scene, pressure: Optional[float] = None, axis: Optional[int] = None,
                 force: Optional[float] = None) -> float:
  """The target of :func:`relax_at_pressure` (the pressure, or with ``axis``
  the axial stress ``force`` makes), every refusal of its arguments made:
  a box that is not periodic, an axis the box has no length along, a target
  that is not > 0."""
  if axis is not None and axis not in (0, 1, 2):
    raise FoamInputError(f'{AXIS}: expected 0, 1 or 2, got {axis!r}')
  if not scene.space.periodic:
    raise FoamInputError('equilibrate.pressure: a pressure needs a periodic box (free space has '
                         'no volume)')
  if force is not None:
    if axis is None or pressure is not None:
      raise FoamInputError('equilibrate.pressure: give a pressure, or an axis and a force')
    # dE/dL = -stress_aa V / L, and axial scaling keeps V / L
    pressure = force * scene.space.cell.axial_length(axis, AXIS) / scene.space.volume
    where = 'axial force'
  else:
    where = 'equilibrate.pressure'
  if pressure is None or not np.isfinite(pressure) or not pressure > 0:
    raise FoamInputError(f'{where}: must be > 0, got {pressure!r} (foams only push: a foam at '
                         'zero pressure has unjammed, and any larger box would do)')
  if axis is not None:
    scene.space.cell.axial_length(axis, AXIS)
  return pressure


class Stopped(Exception):
  """A stop requested between two relaxations (its reason)."""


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
      every relaxation (``settings``, ``force_tol``, ``max_steps``, ...).

  Returns:
    a :class:`PressureState`.
  """
  pressure = check_target(scene, pressure, axis, force)
  search = PressureSearch(Deformable(scene, positions, axis=axis, **equilibrate), pressure,
                          axis, pressure_tol, max_relaxations, stop)
  try:
    return search.run()
  except Stopped as stopped:
    return dataclasses.replace(search.outcome(search.best()), converged=False,
                               stop_reason=str(stopped))


class PressureSearch:
  """The search of :func:`relax_at_pressure` in ``u = log s``, in three
  phases: into the model's range (:meth:`enter_range`), a bracket of the
  target (:meth:`bracket`), Brent's method in it (:meth:`refine`). Its
  :attr:`records` map each ``u`` relaxed to ``(state, ok, value)``, the
  last recorded last; ``ok``: valid and not stopped; ``value``: the
  pressure (or axial stress) reached."""

  def __init__(self, body: Deformable, target: float, axis: Optional[int], tol: float,
               max_relaxations: int, stop: Optional[Callable[[], Optional[str]]]):
    self.body, self.target, self.axis, self.tol = body, target, axis, tol
    self.max_relaxations, self.stop = max_relaxations, stop
    self.records, self.relaxations = {}, 0

  def done(self, value: float) -> bool:
    return abs(value - self.target) <= self.tol * self.target

  def record(self, u: float):
    """Relax at the scale ``exp(u)`` from the last good state; its record."""
    if self.relaxations >= self.max_relaxations:
      raise FoamInputError(f'equilibrate.pressure: no pressure {self.target:g} within '
                           f'{self.max_relaxations} relaxations of the box')
    self.relaxations += 1
    last = self.body.reference
    state = self.body.relax(_gradient(np.exp(u), self.axis))
    ok = state.analysis.valid and state.result.stop_reason is None
    if not ok:
      self.body.reference = last  # the next relaxation starts from the last good state
    value = state.pressure if self.axis is None else float(state.stress[self.axis, self.axis])
    self.records.pop(u, None)  # the last recorded last
    self.records[u] = state, ok, value
    reason = self.stop() if self.stop is not None else None
    if reason is not None:
      raise Stopped(reason)
    return self.records[u]

  def best(self) -> float:
    """The ``u`` of the valid record nearest the target (else the last)."""
    r = self.records
    return min((k for k in r if r[k][1]), default=list(r)[-1],
               key=lambda k: abs(r[k][2] - self.target))

  def outcome(self, u: float, reason: Optional[str] = None) -> PressureState:
    state, ok, value = self.records[u]
    if not ok:
      reason = state.analysis.validity_reason or state.result.stop_reason
    converged = reason is None and state.result.converged and self.done(value)
    return PressureState(state, self.target, value, self.axis, float(np.exp(u)),
                         bool(converged), reason is None, reason, self.relaxations)

  def run(self) -> PressureState:
    u, step, value = self.enter_range()
    if self.done(value):
      return self.outcome(u)
    ends = self.bracket(u, step, value)
    if isinstance(ends, PressureState):
      return ends
    lo, hi = ends
    if self.done(self.records[lo][2]):
      return self.outcome(lo)
    return self.refine(lo, hi)

  def enter_range(self):
    """``(u, step, value)`` of the first valid state: a start outside the
    model's range grows the box until it is inside."""
    u, step = 0., FIRST_STEP
    _, ok, value = self.record(u)
    while not ok:
      u += step
      step *= 2
      _, ok, value = self.record(u)
    return u, step, value

  def bracket(self, u: float, step: float, value: float):
    """``(lo, hi)``, the pressure above the target at ``lo`` (the smaller
    box) and below it at ``hi``, by doubling steps in ``u``; or the outcome
    where the model's range ends before the target."""
    if value > self.target:  # grow the box
      lo = u
      while value > self.target:
        u += step
        step *= 2
        _, ok, value = self.record(u)
        if not ok:
          return self.outcome(u)
        if value > self.target:
          lo = u
      return lo, u
    hi, bad = u, None  # shrink it, bisecting towards where the model's range ends
    while True:
      if bad is None:
        u = hi - step
        step *= 2
      else:
        u = 0.5 * (hi + bad)
      state, ok, value = self.record(u)
      if not ok:
        bad = u
        if hi - bad < RANGE_RESOLUTION:
          return self.outcome(hi, f"the target pressure {self.target:.6g} is beyond the model's "
                                  f'range: the highest pressure of a valid state is '
                                  f'{self.records[hi][2]:.6g} (more compressed: '
                                  f'{state.analysis.validity_reason or state.result.stop_reason})')
      elif value >= self.target:
        return u, hi
      else:
        hi = u

  def refine(self, lo: float, hi: float) -> PressureState:
    """Brent's method (SciPy's ``brentq``) in the bracket, each evaluation a
    relaxation, until a state is within tolerance or outside the range."""

    def residual(u):
      # the bracket's ends are taken as recorded: relaxed again (from another
      # start) a foam may land in another metastable state, of the other sign
      _, ok, value = self.records[u] if u in (lo, hi) else self.record(u)
      if not ok or self.done(value):
        raise _Found
      return value - self.target
    try:
      brentq(residual, lo, hi, xtol=1e-15, rtol=4 * np.finfo(float).eps,
             maxiter=self.max_relaxations)
    except _Found:
      pass
    last = list(self.records)[-1]
    return self.outcome(last if not self.records[last][1] else self.best())


class _Found(Exception):
  """Ends the root search at a state within tolerance, or outside the range."""
