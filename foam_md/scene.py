"""A scene: bubbles, a model, cages and fields, ready to equilibrate.

:class:`Scene` is an assembly: the space (free or periodic), the model's
interaction (built by the model itself, :mod:`foam_md.models`), the external
terms the scene declares (and no others), the free mask and the neighbour
policy (all pairs for small systems, a jax-md neighbour list for large
ones). It runs the minimiser (:mod:`foam_md.equilibrate`) and evaluates
states for the analysis (:mod:`foam_md.analysis`)::

    scene = Scene.from_atoms(structures.fcc_cluster(0.2), model=MorseWitten(),
                             fixed='outer')
    result = scene.equilibrate()
    report = scene.analyse(result.position)     # an Analysis; .to_json()
"""
import dataclasses
from typing import Annotated, Literal, Optional, Sequence

import msgspec
import numpy as np
from msgspec import Meta
from scipy.spatial import cKDTree
import jax
import jax.numpy as jnp
from jax_md import quantity

from foam_md import analysis, bubbles, mechanics
from foam_md.equilibrate import Equilibrator, compile_in_parallel
from foam_md.observers import Observer
from foam_md.errors import FoamInputError
from foam_md.interaction import combine, energy_function
from foam_md.models import Durian
from foam_md import neighbors
from foam_md.neighbors import ListKeeper, NeighborPolicy
from foam_md.schema import Params
from foam_md.space import make_space
from foam_md.walls import Boundary, check_box, check_inside

# the neighbour-list skin (jax-md's dr_threshold, R0) unless a scene is given one
SKIN = 0.2
# A compiled chunk holds its history (16 bytes a step) and its recorded frames
# (foam_md.app.limits.FRAME_BYTES a bubble) in memory: at most CHUNK_MAX steps.
CHUNK_MAX = 10**6


class Equilibrate(Params, kw_only=True):
  """How :meth:`Scene.equilibrate` runs the minimiser: the first keys of a
  config's ``[equilibrate]`` table (:class:`foam_md.app.config.Equilibrate`
  adds the scene's and the run's), so Python and a config pass one struct.

  Attributes:
    method: ``"fire"``, ``"descent"`` or ``"overdamped"``.
    force_tol: converged when the largest net force on a free bubble is
      below it (gamma R0; default the model's ``default_force_tol``).
    max_steps: step budget; 0 evaluates the start only. chunk: steps per
      compiled chunk.
    dt: FIRE initial step / overdamped time step (default the model's
      ``default_dt``); step: descent factor.
  """
  method: Literal['fire', 'descent', 'overdamped'] = 'fire'
  force_tol: Optional[Annotated[float, Meta(gt=0)]] = None
  max_steps: Annotated[int, Meta(ge=0)] = 100_000
  chunk: Annotated[int, Meta(gt=0, le=CHUNK_MAX)] = 500
  dt: Optional[Annotated[float, Meta(gt=0)]] = None
  step: Optional[Annotated[float, Meta(gt=0)]] = None
  where = 'equilibrate'


def _settings(settings: Optional[Equilibrate], **given) -> Equilibrate:
  """``settings`` (default :class:`Equilibrate`'s) with the keywords given (not None)."""
  changes = {k: v for k, v in given.items() if v is not None}
  settings = Equilibrate() if settings is None else settings
  return msgspec.structs.replace(settings, **changes) if changes else settings



def _check_positions(positions, radii):
  """Validated positions ``[n, 3]`` and radii ``[n]``, no two centres coincident."""
  positions, radii = bubbles.check_bubbles(positions, radii)
  # coincident centres have no contact direction
  # (relative to the radii up to R0: huge radii must not make distinct centres coincide)
  pairs = cKDTree(positions).query_pairs(1e-9 * min(radii.min(), 1.), output_type='ndarray')
  if len(pairs):
    i, j = sorted(pairs[0])
    raise FoamInputError(f'bubbles {i} and {j} have the same centre {positions[i].tolist()}')
  return positions, radii


def _free_mask(fixed, positions, radii):
  n = len(positions)
  if fixed is None:
    return np.ones(n, bool)
  if isinstance(fixed, str):
    if fixed != 'outer':
      raise FoamInputError(f'fixed: use "outer" or a list of bubble indices, got {fixed!r}')
    return ~bubbles.outer_mask(positions, radii)
  fixed = np.asarray(fixed)
  if fixed.dtype == bool:
    if fixed.shape != (n,):
      raise FoamInputError(f'fixed mask has {fixed.size} entries for {n} bubbles')
    return ~fixed
  free = np.ones(n, bool)
  for i in fixed.reshape(-1):
    if not 0 <= int(i) < n:
      raise FoamInputError(f'fixed: bubble {int(i)} does not exist ({n} bubbles)')
    free[int(i)] = False
  return free


class Scene:
  """Bubbles, model, externals; see the module docstring.

  Args:
    positions: ``[n, 3]`` centres (R0). radii: ``[n]`` or a scalar.
    box: None (free space), side lengths ``[3]`` or a cell ``[3, 3]`` (rows).
    model: a model of :mod:`foam_md.models` (default :class:`~foam_md.models.Durian`)
      or a user's own with the same methods.
    externals: walls (:mod:`foam_md.walls`: contacts of the model) and
      terms with ``build(space, radii) -> Interaction`` (cages, fields).
    fixed: None, ``'outer'``, a list of indices, or a bool mask ``[n]``.
    neighbor_list: ``'auto'`` (neighbour list above ``ALL_PAIRS_MAX``
      bubbles), True or False.
    skin: neighbour-list skin (``dr_threshold``).
  """

  def __init__(self, positions, radii=1.0, box=None, model=None, externals: Sequence = (),
               fixed=None, neighbor_list='auto', skin: float = SKIN):
    positions, radii = _check_positions(positions, radii)
    self.model = Durian() if model is None else model
    self.externals = tuple(externals)
    self.walls = [e for e in self.externals if isinstance(e, Boundary)]
    fields = [e for e in self.externals if not isinstance(e, Boundary)]
    for e in fields:
      if not callable(getattr(e, 'build', None)):
        raise FoamInputError(f'unknown external term {e!r}')
    check_inside(positions, radii, self.walls)
    self.space = make_space(box)
    self.free = _free_mask(fixed, positions, radii)
    self.positions, self.radii, self.n = positions, radii, len(positions)
    self.skin = skin
    self.uses_neighbor_list = neighbors.wanted(self.n, neighbor_list)
    self.cutoff = self.model.interaction_range(radii)
    # a cylinder's own rule first: it names the tube and what it needs
    check_box(self.walls, self.space.box, self.cutoff)
    if self.space.periodic:
      self.space.cell.check_width(self.cutoff)
    policy = (NeighborPolicy.for_space(self.space, self.cutoff, skin)
              if self.uses_neighbor_list else None)
    self.parts = self.model.build(self.space, radii, self.walls, policy, self.free)
    self.neighbor_fn = self.parts.neighbor_fn
    # runs rebuild their lists on the host where the policy can; a minimiser's
    # list that leaves pairs out (Durian's fixed pairs) keeps jax-md's rebuild
    self._neighbor_rebuild = (policy.host_rebuild(self.space) if policy is not None
                              and self.parts.minimised_neighbor_fn is self.neighbor_fn else None)
    self.fields = combine(*[e.build(self.space, radii) for e in fields]) if fields else None
    terms = (self.parts.energy,) + ((self.fields,) if fields else ())
    self.interaction = combine(*terms)
    self._minimised = combine(*(self.parts.minimised,) + terms[1:])
    # the complete energy, jax-md style: energy_fn(R, neighbor=None, **kwargs)
    self.energy_fn = energy_function(self.interaction, self.interaction.init(positions))
    # lists at new positions keep one structure: evaluations compile once
    self._lists = ListKeeper(self.neighbor_fn) if self.neighbor_fn is not None else None
    self._equilibrators = {}
    self._compiled = set()  # equilibrators whose programs were compiled ahead
    self._evaluate = jax.jit(self._evaluation)
    self._stress = jax.jit(self._stress_of)

  def replace(self, positions=None, box=None, model=None) -> 'Scene':
    """This scene with other ``positions``, ``box`` or ``model`` (a new
    scene: its own compilations), the rest as it is."""
    return Scene(self.positions if positions is None else positions, self.radii,
                 self.space.box if box is None else box, self.model if model is None else model,
                 self.externals, ~self.free, self.uses_neighbor_list, self.skin)

  @classmethod
  def from_atoms(cls, atoms, **kwargs):
    """Scene from ASE ``Atoms`` (radii from the per-atom array ``radius``;
    a per-atom bool array ``fixed`` is used unless ``fixed`` is given)."""
    positions, radii, box = bubbles.to_arrays(atoms)
    if 'fixed' not in kwargs and 'fixed' in atoms.arrays:
      kwargs['fixed'] = np.asarray(atoms.arrays['fixed'], bool)
    return cls(positions, radii, box, **kwargs)

  def to_atoms(self, positions=None):
    return bubbles.from_arrays(self.positions if positions is None else np.asarray(positions),
                               self.radii, self.space.box, fixed=~self.free)

  def allocate(self, R=None):
    """A neighbour list for positions ``R`` (None when all pairs are used)."""
    if self.neighbor_fn is None:
      return None
    return self._lists.at(jnp.asarray(self.positions if R is None else R))

  # -- equilibration --------------------------------------------------------

  def equilibrator(self, method=None, force_tol=None, chunk=None, dt=None, step=None,
                   record_every=None, settings: Optional[Equilibrate] = None) -> Equilibrator:
    """The compiled :class:`~foam_md.equilibrate.Equilibrator` for these
    settings (``settings``, an :class:`Equilibrate`, with the keywords given
    laid over it; cached: repeated runs and sweeps compile once). ``dt``
    defaults to the model's ``default_dt``."""
    s = _settings(settings, method=method, force_tol=force_tol, chunk=chunk, dt=dt, step=step)
    method, force_tol, chunk, dt, step = s.method, s.force_tol, s.chunk, s.dt, s.step
    if dt is None and method in ('fire', 'overdamped'):
      dt = self.model.default_dt
    if force_tol is None:
      force_tol = self.model.default_force_tol(jnp.asarray(self.radii).dtype)
    key = (method, force_tol, chunk, dt, step, record_every)
    if key not in self._equilibrators:
      self._equilibrators[key] = Equilibrator(
          self._minimised, self.space.shift, jnp.asarray(self.radii), self.free, method,
          force_tol, chunk, self.parts.minimised_neighbor_fn, dt, step, record_every,
          self._neighbor_rebuild)
    return self._equilibrators[key]

  def _left_range(self, R, neighbor, energy_kwargs):
    """None, or why the state at ``R`` is not a solution of the model (the
    minimiser cannot help once the contact equations lost their solution)."""
    valid, reason, _ = self.evaluate(R, neighbor, **energy_kwargs).report.validity(self.radii)
    return None if valid else f'left the {self.model.where} range: {reason}'

  def outside_range(self, R, **energy_kwargs):
    """None, or why positions ``R`` ``[n, 3]`` lie outside the model's range
    of validity (a start there would be integrated with forces the model
    does not define); always None for a model without such a range."""
    return self._left_range(R, None, energy_kwargs) if self.parts.range_limited else None

  def _analysis_list(self, neighbor):
    # the minimiser's own list, when it leaves pairs out, is no use to the analysis
    return neighbor if self.parts.minimised_neighbor_fn is self.neighbor_fn else None

  def equilibrate(self, positions=None, settings: Optional[Equilibrate] = None, *,
                  method=None, force_tol=None, max_steps=None, chunk=None, dt=None, step=None,
                  observers: Sequence = (), record_every=None, progress=None, **energy_kwargs):
    """Run the minimiser from ``positions`` (default: the scene's) as
    ``settings`` say (an :class:`Equilibrate`, e.g. a config's
    ``[equilibrate]``; the keywords given are laid over it) and return its
    :class:`~foam_md.equilibrate.Result`. ``observers`` see every chunk's
    :class:`~foam_md.observers.Report`; a run of a model with a range of
    validity stops (``stop_reason``) at the end of a chunk that left it."""
    s = _settings(settings, method=method, force_tol=force_tol, max_steps=max_steps,
                  chunk=chunk, dt=dt, step=step)
    eq = self.equilibrator(record_every=record_every, settings=s)
    max_steps = s.max_steps
    R = jnp.asarray(self.positions if positions is None else positions)
    if eq not in self._compiled:
      # the run's chunk (which also makes its start) and the evaluation
      # (range checks and the analysis after the run) compile side by side
      kw = {k: jnp.asarray(v) for k, v in energy_kwargs.items()}
      compile_in_parallel(eq.lowered(R, **energy_kwargs)
                          + [self._evaluate.lower(R, self.allocate(R), kw)])
      self._compiled.add(eq)
    observers = list(observers)
    if self.parts.range_limited:
      # checked after each chunk, not at the start: the minimiser may bring
      # a start outside the range into it
      observers.append(Observer(lambda report: None if report.steps == 0 else self._left_range(
          report.position, self._analysis_list(report.neighbor), energy_kwargs)))
    result = eq.run(R, max_steps, observers=observers, progress=progress, **energy_kwargs)
    return dataclasses.replace(result, neighbor=self._analysis_list(result.neighbor))

  def equilibrate_batch(self, positions=None, settings: Optional[Equilibrate] = None, *,
                        method=None, force_tol=None, max_steps=None, chunk=None, dt=None,
                        step=None, **batched_kwargs):
    """:meth:`equilibrate` once per value of ``[b]`` arrays of traced
    parameters (e.g. ``r0=[0.5, 0.9]``), all points in one vmapped compiled
    chunk (:meth:`~foam_md.equilibrate.Equilibrator.run_batch`; all pairs
    only). Returns one :class:`~foam_md.equilibrate.Result` per point."""
    s = _settings(settings, method=method, force_tol=force_tol, max_steps=max_steps,
                  chunk=chunk, dt=dt, step=step)
    eq, max_steps = self.equilibrator(settings=s), s.max_steps
    R = jnp.asarray(self.positions if positions is None else positions)
    stop_fn = None
    if self.parts.range_limited:
      stop_fn = lambda R, **kwargs: self._left_range(R, None, kwargs)
    return eq.run_batch(R, max_steps, stop_fn=stop_fn, **batched_kwargs)

  # -- analysis -------------------------------------------------------------

  def _evaluation(self, R, neighbor, kwargs):
    """Traced (jitted once per scene): contact energy, its gradient and the
    model's report in one pass, plus the external terms."""
    e_contacts, grad, report = self.parts.evaluate(R, neighbor, **kwargs)
    e_external = jnp.zeros((), R.dtype)
    if self.fields is not None:
      fields = energy_function(self.fields, self.fields.init(R))
      e_external, grad_external = jax.value_and_grad(fields)(R, **kwargs)
      grad = grad + grad_external
    F = jnp.where(jnp.asarray(self.free)[:, None], -grad, 0.)
    return analysis.Evaluation(e_contacts, e_external, F, report)

  def evaluate(self, R, neighbor=None, **energy_kwargs) -> analysis.Evaluation:
    """The :class:`~foam_md.analysis.Evaluation` at positions ``R`` ``[n, 3]``
    (numpy): contact and external energies, forces, the model's report."""
    R = jnp.asarray(R)
    if neighbor is None and self.neighbor_fn is not None:
      neighbor = self._lists.at(R)
    kw = {k: jnp.asarray(v) for k, v in energy_kwargs.items()}
    return jax.tree_util.tree_map(np.asarray, self._evaluate(R, neighbor, kw))

  def forces(self, R, neighbor=None, **energy_kwargs):
    """Net forces ``[n, 3]`` (fixed bubbles' rows zeroed) at positions ``R``."""
    return self.evaluate(R, neighbor, **energy_kwargs).forces

  def _stress_of(self, R, neighbor, deformation, kwargs):
    """Traced (jitted once per scene): ``jax_md.quantity.stress`` of the
    complete energy in the box deformed by ``deformation`` ``[3, 3]``: the
    strain ``e`` acts on top of it, ``(I + e) deformation``."""
    def energy(R, perturbation, **kw):
      return self.energy_fn(R, neighbor, perturbation=perturbation @ deformation, **kw)
    # jax-md divides by the volume of the scene's box, the deformed one is det times it
    return quantity.stress(energy, R, self.space.side, **kwargs) / jnp.linalg.det(deformation)

  def stress(self, R, neighbor=None, perturbation=None, **energy_kwargs):
    """The stress tensor ``[3, 3]`` (gamma / R0) at positions ``R`` ``[n, 3]``:
    ``-(1/V) dU/de`` with the box deformed as ``(I + e)`` (``jax_md.quantity.stress``
    of the complete energy; its trace / 3 is the pressure), or None in free
    space. ``perturbation`` ``[3, 3]``: the state is that of the box and
    positions deformed by it (``x -> perturbation x``), the stress that of
    the deformed box."""
    if not self.space.periodic:
      return None
    R = jnp.asarray(R)
    if neighbor is None and self.neighbor_fn is not None:
      neighbor = self._lists.at(R)
    P = jnp.eye(3, dtype=R.dtype) if perturbation is None else jnp.asarray(perturbation, R.dtype)
    kw = {k: jnp.asarray(v) for k, v in energy_kwargs.items()}
    return np.asarray(self._stress(R, neighbor, P, kw))

  def analyse(self, R, neighbor=None, **energy_kwargs) -> analysis.Analysis:
    """Contacts, energies, pressure, stress and validity at positions ``R`` ``[n, 3]``."""
    return analysis.analyse(self.evaluate(R, neighbor, **energy_kwargs), R, self.radii,
                            self.space, self.walls, self.model.force_threshold,
                            self.stress(R, neighbor, **energy_kwargs), ~self.free)

  def moduli(self, R, neighbor=None, **kwargs):
    """The elastic moduli at relaxed positions ``R`` ``[n, 3]``:
    :func:`foam_md.mechanics.moduli` of this scene."""
    return mechanics.moduli(self, R, neighbor, **kwargs)

  def describe(self) -> dict:
    """Static description of the scene for ``results.json``."""
    parameters = self.model.to_dict()
    return {
        'model': parameters.pop('name', type(self.model).__name__),
        'model_parameters': parameters,
        'n_bubbles': self.n,
        'radii': self.radii.tolist(),
        'box': None if self.space.box is None else self.space.box.tolist(),
        'fixed': (~self.free).tolist(),
        'walls': [w.describe() for w in self.walls],
        'externals': [e.to_dict() for e in self.externals],
        'neighbor_list': self.uses_neighbor_list,
    }
