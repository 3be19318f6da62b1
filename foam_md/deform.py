"""Deformations of a foam: affine maps of the box and the bubbles, strain paths.

A deformation gradient ``F`` ``[3, 3]`` maps every point ``x -> F x``: the
cell's rows (lattice vectors) ``a -> F a`` and the bubble centres alike
(:func:`deformed`, the ``[deform] gradient`` of a config). A strain path
(:func:`path_gradient`) is one ``F`` per amplitude of a mode:

- ``simple_shear`` in ``plane = "ab"``: displacement along ``a`` growing
  with ``b``, ``F = I + gamma e_a e_b^T`` (``"xy"``: ``x += gamma y``);
- ``uniaxial`` along ``axis``: volume-preserving stretch,
  ``F = diag(1 + eps)`` along the axis and ``1 / sqrt(1 + eps)`` across it
  (``eps < 0`` squeezes);
- ``compression`` along ``axis``: the axis shortened by ``eps`` at fixed
  cross-section, ``F = I - eps e_a e_a^T`` (the volume shrinks by ``1 - eps``).

:func:`strain_path` runs a path quasi-statically on one compiled program.
The scene's box stays fixed (the *reference*) and the deformation is a
traced energy parameter, jax-md's ``perturbation`` (displacements ``dR -> P
dR``, for ``space.periodic`` and ``space.periodic_general`` alike), so every
step reuses the minimiser and the evaluation the first one compiled. A
:class:`Deformable` keeps that reference: the positions it relaxes live in
the reference box, and the real state is ``P`` times them. Fractional
coordinates do not change under ``P``, so the minimum image of the
reference cell is that of the deformed one, exact while the deformed box is
twice the interaction range wide (checked for every deformation). A
neighbour list is built in the reference box: pairs a deformation brings
closer would be missing, so there the reference is the real box shrunk,
``S`` (reference = ``S`` real, ``P = F S^-1``), until ``P`` shortens no
distance (smallest singular value at least 1); a list of the model's own
range in the reference then holds every pair in range in the deformed box.
A deformation that needs more shrinking than the reference has rebuilds it
(one compilation more; a strain path sizes it for its whole path at once).

Rearrangements: each state knows its contact network, the force-carrying
bubble-bubble contacts as pairs ``i < j`` (:attr:`State.pairs`; wall
contacts are left out: walls do not rearrange); :func:`contact_changes`
counts the contacts made and broken between consecutive states of a path.
A quasi-static step whose network changed has ``rearranged`` true: a
contact that opens or closes smoothly counts as much as the neighbour
exchange of a plastic event (which shows besides as a drop of
:func:`path_stress`).

Forces a minimiser sees are gradients with respect to the reference
positions, ``P^T f`` for the real net forces ``f``: convergence
(``force_tol``) is tested on them, and ``|f| <= force_tol / sigma_min(P)``
(at most ``force_tol`` where the reference is shrunk); results report the
real forces.
"""
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import jax.numpy as jnp

from foam_md import analysis
from foam_md.errors import FoamInputError
from foam_md.cell import Cell
from foam_md.space import make_space
from foam_md.walls import wall_distances

MODES = ('simple_shear', 'uniaxial', 'compression')
AXES = 'xyz'
DEFAULT_PLANE = 'xy'  # simple shear: x displaced in proportion to y
DEFAULT_AXIS = 'z'  # uniaxial and compression
# how far below the largest compression a neighbour-list reference is made,
# so that a pressure search compressing a little further does not rebuild it
REFERENCE_MARGIN = 0.97


def check_gradient(F, where: str = 'deform.gradient') -> np.ndarray:
  """``F`` as a float ``[3, 3]`` array; a one-line error unless it is finite
  with ``det F > 0`` (a singular map flattens the box, a negative
  determinant turns it inside out)."""
  F = np.asarray(F, float)
  if F.shape != (3, 3) or not np.all(np.isfinite(F)):
    raise FoamInputError(f'{where}: expected a 3x3 matrix of finite numbers, got {F.tolist()!r}')
  det = np.linalg.det(F)
  if not det > 1e-12:
    what = 'singular (it flattens the box)' if abs(det) <= 1e-12 else (
        'inverted (it turns the box inside out)')
    raise FoamInputError(f'{where}: det F = {det:.4g}: the deformation is {what}; det F must be > 0')
  return F


def axis_index(axis: str, where: str) -> int:
  if axis not in tuple(AXES):
    raise FoamInputError(f'{where}: expected "x", "y" or "z", got {axis!r}')
  return AXES.index(axis)


def path_gradient(mode: str, amplitude: float, plane: Optional[str] = None,
                  axis: Optional[str] = None) -> np.ndarray:
  """The deformation gradient ``[3, 3]`` of a strain-path ``mode`` at ``amplitude``
  (see the module docstring; ``plane`` default ``DEFAULT_PLANE``, ``axis``
  ``DEFAULT_AXIS``)."""
  F = np.eye(3)
  if mode == 'simple_shear':
    plane = DEFAULT_PLANE if plane is None else plane
    if len(plane) != 2 or plane[0] == plane[1] or not set(plane) <= set(AXES):
      raise FoamInputError(f'deform.plane: expected two different axes such as "xy", got {plane!r}')
    F[AXES.index(plane[0]), AXES.index(plane[1])] = amplitude
    return F
  a = axis_index(DEFAULT_AXIS if axis is None else axis, 'deform.axis')
  if mode == 'uniaxial':
    if not amplitude > -1:
      raise FoamInputError(f'deform.amplitudes: a uniaxial strain {amplitude:g} would flatten '
                           'the box; it must be > -1')
    F *= 1. / np.sqrt(1. + amplitude)
    F[a, a] = 1. + amplitude
  elif mode == 'compression':
    if not amplitude < 1:
      raise FoamInputError(f'deform.amplitudes: a compression {amplitude:g} would flatten the '
                           'box; it must be < 1')
    F[a, a] = 1. - amplitude
  else:
    raise FoamInputError(f'deform.mode: expected one of {", ".join(MODES)}, got {mode!r}')
  return F


def path_rate(mode: str, amplitude: float, plane: Optional[str] = None,
              axis: Optional[str] = None) -> np.ndarray:
  """``dF/d(amplitude)`` ``[3, 3]`` of :func:`path_gradient`."""
  rate = np.zeros((3, 3))
  if mode == 'simple_shear':
    plane = DEFAULT_PLANE if plane is None else plane
    rate[AXES.index(plane[0]), AXES.index(plane[1])] = 1.
    return rate
  a = AXES.index(DEFAULT_AXIS if axis is None else axis)
  if mode == 'uniaxial':
    rate += np.eye(3) * -0.5 * (1. + amplitude) ** -1.5
    rate[a, a] = 1.
  else:
    rate[a, a] = -1.
  return rate


def path_stress(stress, mode: str, amplitude: float, plane: Optional[str] = None,
                axis: Optional[str] = None) -> float:
  """The stress conjugate to a strain path's amplitude ``A``: ``(1/V) dU/dA
  = -stress : (dF/dA F^-1)`` (gamma / R0), with ``stress`` ``[3, 3]`` the
  state's (:meth:`foam_md.scene.Scene.stress` convention). It is the
  shear stress ``-stress_ab`` of a simple shear, ``stress_aa / (1 - A)`` of a
  compression, and grows with the amplitude where the foam resists it."""
  F = path_gradient(mode, amplitude, plane, axis)
  L = path_rate(mode, amplitude, plane, axis) @ np.linalg.inv(F)
  return float(-np.sum(np.asarray(stress) * L))


def deformed(atoms, F):
  """A copy of ASE ``atoms`` deformed affinely by ``F`` ``[3, 3]``: cell rows
  ``a -> F a`` (a periodic box), positions ``x -> F x``."""
  F = check_gradient(F)
  out = atoms.copy()
  out.positions = atoms.positions @ F.T
  if atoms.pbc.any():
    out.set_cell(np.asarray(atoms.cell) @ F.T, scale_atoms=False)
  return out


# -- a scene under a traced deformation ----------------------------------------

@dataclass(frozen=True)
class State:
  """A relaxed state of a :class:`Deformable` (numpy).

  Attributes:
    gradient: the deformation ``F`` ``[3, 3]`` of the scene's own box.
    box: the deformed cell ``[3, 3]`` (rows). positions: real centres ``[n, 3]``.
    reference: the positions in the reference box (where the next step starts).
    forces: real net forces ``[n, 3]`` (gamma R0; fixed bubbles' rows zero).
    stress: ``[3, 3]`` (gamma / R0). analysis: the :class:`~foam_md.analysis.Analysis`
      of the deformed state (real forces, contacts, pressure, liquid fraction).
    result: the minimiser's :class:`~foam_md.equilibrate.Result` (reference frame).
    max_force: the largest real net force on a free bubble (gamma R0).
  """
  gradient: np.ndarray
  box: np.ndarray
  positions: np.ndarray
  reference: np.ndarray
  forces: np.ndarray
  stress: np.ndarray
  analysis: analysis.Analysis
  result: object
  max_force: float

  @property
  def pairs(self) -> frozenset:
    """The contact network: ``(i, j)`` with ``i < j`` of every force-carrying
    bubble-bubble contact (wall contacts left out)."""
    return frozenset((min(c['i'], c['j']), max(c['i'], c['j']))
                     for c in self.analysis.contacts if 'j' in c)

  @property
  def pressure(self) -> float:
    """trace(stress) / 3 (gamma / R0)."""
    return float(np.trace(self.stress)) / 3.

  def to_json(self) -> dict:
    """The per-state keys of ``results.json`` of the deformed state (the
    analysis's, the real positions and largest force, the box and ``F``;
    the runner lays them over the minimiser's, whose positions are in the
    reference box)."""
    out = self.analysis.to_json()
    out.update(positions=self.positions.tolist(), max_force=self.max_force,
               box=self.box.tolist(), deformation_gradient=self.gradient.tolist())
    return out


class Deformable:
  """A periodic :class:`~foam_md.scene.Scene` that relaxes under deformations
  of its box, all on one compiled program (see the module docstring).

  Args:
    scene: the scene; its box is the one deformations ``F`` act on.
    positions: start positions ``[n, 3]`` in that box (default the scene's).
    gradients: the deformations to be asked for (a neighbour-list scene
      sizes its reference box for the most compressing one; one needing a
      smaller reference later rebuilds it, one compilation more).
    axis: None, or the index of the one axis the deformations scale (a
      neighbour-list reference then shrinks along it alone, so that walls
      along it, a cylinder, stay where they are).
    equilibrate: arguments of :meth:`Scene.equilibrate` for every relaxation
      (``method``, ``force_tol``, ``max_steps``, ...).
  """

  def __init__(self, scene, positions=None, gradients: Sequence = (), axis=None, **equilibrate):
    if not scene.space.periodic:
      raise FoamInputError('deform: deforming a box needs a periodic scene (free space has no box)')
    self.base, self.axis, self.settings = scene, axis, equilibrate
    self.shrink, self.scene = np.eye(3), scene
    for F in gradients:
      self.perturbation(F)
    self.start(scene.positions if positions is None else positions)

  def start(self, positions) -> None:
    """Start the next relaxation from ``positions`` ``[n, 3]`` in the scene's own box."""
    self.reference = np.asarray(positions, float) @ self.shrink.T

  def _shrink(self, F) -> np.ndarray:
    """The reference map ``S`` (reference = S real) under which ``P = F S^-1``
    shortens no distance, with a margin for a search that goes a little further."""
    if self.axis is None:
      return np.eye(3) * np.linalg.svd(F, compute_uv=False)[-1] * REFERENCE_MARGIN
    S = np.eye(3)
    S[self.axis, self.axis] = F[self.axis, self.axis] * REFERENCE_MARGIN
    return S

  def perturbation(self, F) -> np.ndarray:
    """The traced deformation ``P = F S^-1`` of the reference box for a
    deformation ``F`` of the scene's box; a neighbour-list scene whose ``P``
    would shorten distances gets a new reference (a new scene: one
    compilation more)."""
    F = check_gradient(F)
    P = F @ np.linalg.inv(self.shrink)
    if self.base.uses_neighbor_list and np.linalg.svd(P, compute_uv=False)[-1] < 1. - 1e-12:
      S = self._shrink(F)
      b = self.base
      self.scene = b.replace(positions=b.positions @ S.T, box=b.space.box @ S.T)
      if hasattr(self, 'reference'):
        self.reference = self.reference @ (S @ np.linalg.inv(self.shrink)).T
      self.shrink = S
      P = F @ np.linalg.inv(S)
    return P

  def check(self, F, where: str = 'deform') -> None:
    """Refuse a deformation ``F`` that the box or the external terms cannot
    follow: a deformed box too thin for the interaction range, walls that
    are not the same in the deformed frame (only walls the deformation maps
    onto themselves follow it: a cylinder along a compressed axis, planes
    across a sheared one) and fields (cages, gravity)."""
    F = check_gradient(F, where)
    b = self.base
    Cell(b.space.box @ F.T, where).check_width(b.cutoff, where)
    if b.fields is not None:
      raise FoamInputError(f'{where}: external fields and cages do not follow a deformation of '
                           'the box; remove them')
    if b.walls:
      # the energy sees walls at the reference positions, the bubbles are at P times them
      P = self.perturbation(F)
      R = jnp.asarray(np.random.default_rng(0).uniform(-1., 1., (16, 3)) @ b.space.box)
      if not np.allclose(np.asarray(wall_distances(R @ P.T, b.walls)),
                         np.asarray(wall_distances(R, b.walls)), rtol=0, atol=1e-9):
        raise FoamInputError(f'{where}: the walls do not follow this deformation of the box '
                             '(only walls it maps onto themselves can)')

  def relax(self, F, **energy_kwargs) -> State:
    """Relax at the deformation ``F`` from where the last relaxation ended
    (:attr:`reference`; at first the start) and return its :class:`State`."""
    self.check(F)
    P = self.perturbation(F)
    result = self.scene.equilibrate(self.reference, **self.settings, **energy_kwargs,
                                    perturbation=P)
    R = np.asarray(result.position)
    if np.all(np.isfinite(R)):
      self.reference = R
    return self.evaluate(F, R, result, **energy_kwargs)

  def evaluate(self, F, R, result=None, **energy_kwargs) -> State:
    """The :class:`State` at positions ``R`` ``[n, 3]`` of the current
    reference box (as :attr:`reference`) deformed by ``F``; ``result``: the
    relaxation that ended there (its neighbour list), if any."""
    F = check_gradient(F)
    P = F @ np.linalg.inv(self.shrink)
    scene, box = self.scene, self.base.space.box @ F.T
    neighbor = result.neighbor if result is not None else None
    kw = dict(energy_kwargs, perturbation=P)
    ev = scene.evaluate(R, neighbor, **kw)
    # minimiser gradients are P^T f: the real forces are f = g P^-1 (rows)
    ev = ev._replace(forces=ev.forces @ np.linalg.inv(P))
    stress = scene.stress(R, neighbor, **kw)
    real = R @ P.T
    a = analysis.analyse(ev, real, scene.radii, make_space(box), scene.walls,
                         scene.model.force_threshold, stress, fixed=~scene.free)
    norms = np.linalg.norm(ev.forces, axis=1)[scene.free]
    return State(np.asarray(F, float), box, real, R, ev.forces, stress, a, result,
                 float(norms.max(initial=0.)))


def strain_path(scene, gradients: Sequence, positions=None, **equilibrate) -> list:
  """Relax ``scene`` (periodic) at each deformation of ``gradients`` in turn,
  each from the last relaxed state (quasi-statically), on one compiled
  program; returns one :class:`State` per gradient. ``equilibrate``: the
  arguments of :meth:`~foam_md.scene.Scene.equilibrate`. Every gradient is
  checked (:meth:`Deformable.check`) before the first relaxation."""
  body = Deformable(scene, positions, gradients, **equilibrate)
  for F in gradients:
    body.check(F)
  return [body.relax(F) for F in gradients]


def contact_changes(before: Optional[State], after: State) -> dict:
  """The ``results.json["sweep"]`` keys of a path step's rearrangement since
  the step ``before`` (None for the first step: all three None):
  ``contacts_made`` and ``contacts_broken``, the bubble-bubble contacts of
  ``after`` that ``before`` had not and the reverse (:attr:`State.pairs`),
  and ``rearranged``, whether any was."""
  if before is None:
    return {'rearranged': None, 'contacts_made': None, 'contacts_broken': None}
  made, broken = len(after.pairs - before.pairs), len(before.pairs - after.pairs)
  return {'rearranged': made + broken > 0, 'contacts_made': made, 'contacts_broken': broken}


def rearrangements(states: Sequence[State]) -> list:
  """:func:`contact_changes` of each state of a path (:func:`strain_path`)
  since the one before it."""
  return [contact_changes(before, after) for before, after in zip([None, *states[:-1]], states)]


REARRANGEMENT_KEYS = tuple(contact_changes(None, None))
STRESS_COLUMNS = [f'stress_{a}{b}' for a in AXES for b in AXES]
