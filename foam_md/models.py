"""Bubble-bubble interaction models: parameters that build their interaction.

A model is a :class:`~foam_md.schema.Params` struct (the Python API object,
the ``[model]`` table of a config, and what ``results.json`` records) with

- ``interaction_range(radii)``: the largest centre distance at which two
  bubbles can interact (the neighbour-list cutoff and the box check);
- ``default_dt``: the FIRE / overdamped time step that suits its contacts;
- ``force_threshold``: contacts above it are reported as outside the
  model's accurate range;
- ``default_force_tol(dtype)`` and ``check_force_tol(force_tol, dtype)``: the
  convergence threshold a run takes when none is given, and the refusal of
  one the model cannot reach;
- ``build(space, radii, walls, neighbors, free) -> ModelParts``.

:class:`Durian` and :class:`MorseWitten` are the two shipped models; a user's
own model (see ``tests/test_protocol.py``, Hertzian spheres) plugs in the
same way, and nothing outside a model dispatches on its name.
"""
import functools
from dataclasses import dataclass
from typing import Annotated, Callable, Optional

import numpy as np
import jax
import jax.numpy as jnp
from jax_md import dataclasses
from msgspec import Meta

from foam_md import contacts as contacts_lib
from foam_md import durian as durian_lib
from foam_md import morse_witten as mw_lib
from foam_md.morse_witten import hessian as mw_hessian
from foam_md.morse_witten import pair as mw_pair
from foam_md import physics, precision
from foam_md.errors import FoamInputError
from foam_md.interaction import Interaction, Unbounded, stateless
from foam_md.neighbors import ListKeeper, NeighborPolicy
from foam_md.schema import Params


@dataclass(frozen=True)
class ModelParts:
  """What a model builds for a scene.

  Attributes:
    neighbor_fn: the jax-md neighbour list the contacts come from (None: all pairs).
    energy: the complete contact energy (the analysis's and ASE's).
    evaluate: ``evaluate(R, neighbor=None, **kwargs) -> (energy, dE/dR [n, 3],
      report)`` in one pass, traced; the report has ``contacts``, ``force``
      ``[c]`` and the methods ``contact_fields(c)``, ``extra()`` and
      ``validity(radii)`` (see :class:`foam_md.durian.ContactForces`).
    minimised: the energy a minimiser moves the bubbles on (the same
      energy, or one that leaves out constant terms), and
      minimised_neighbor_fn: its neighbour list.
    range_limited: states can leave the model's range of validity (a run
      then checks the report's validity after each chunk).
    local_hessians: None (the moduli go through jax-md's Hessian-vector
      products of ``energy``), or ``local_hessians(R, contacts, force,
      basis, k=..., **kwargs) -> (blocks, index)``: at a state whose report
      has ``contacts`` and ``force``, the dense Hessians of the local terms
      of the energy's saddle function over the forces, positions and the
      strains ``basis`` (Morse-Witten:
      :func:`foam_md.morse_witten.hessian.local_hessians`), which
      :func:`foam_md.mechanics.moduli` adds up and factorises.
    contact_forces: None (a flow then takes ``evaluate``'s report), or
      ``contact_forces(R, state, neighbor=None, **kwargs) -> report`` (with
      ``contacts`` and ``force`` ``[c]``) of the state that ``minimised``'s
      ``apply`` returned at ``R``: its contacts without solving them again
      (:mod:`foam_md.flow` needs them at every step).
  """
  neighbor_fn: Optional[object]
  energy: Interaction
  evaluate: Callable
  minimised: Interaction
  minimised_neighbor_fn: Optional[object]
  range_limited: bool = False
  local_hessians: Optional[Callable] = None
  contact_forces: Optional[Callable] = None


def value_and_grad_report(energy_fn: Callable, report_fn: Callable) -> Callable:
  """``evaluate`` of :class:`ModelParts` for a plain energy and a report."""
  value_and_grad = jax.value_and_grad(energy_fn)

  def evaluate(R, neighbor=None, **kwargs):
    energy, grad = value_and_grad(R, neighbor, **kwargs)
    return energy, grad, report_fn(R, neighbor, **kwargs)
  return evaluate


@dataclasses.dataclass
class FixedPairEnergy(Unbounded):
  """State of a Durian minimiser that leaves out the pairs of two fixed
  bubbles: their (constant) energy, added back to every evaluation."""
  energy: jnp.ndarray


class Durian(Params, tag='durian', tag_field='name', kw_only=True):
  """Durian's soft spheres: energy ``(k/alpha) delta^alpha`` per contact.

  Attributes:
    k: spring constant k_D (default gamma/2); alpha: exponent (2: harmonic,
      5/2: Hertz-like).
    force_threshold: contacts above this force are reported as outside the
      accurate range.
  """
  k: Annotated[float, Meta(gt=0)] = 0.5
  # at most 10: delta^alpha of a deep overlap overflows beyond
  alpha: Annotated[float, Meta(gt=1, le=10)] = 2.0
  force_threshold: Annotated[float, Meta(gt=0)] = physics.ACCURATE_FORCE
  default_dt = 0.1
  # memory of a run per bubble (foam_md.app.limits): positions, forces, FIRE
  # state and neighbour list, with jit's temporaries; a rough upper estimate
  bytes_per_bubble = 4_000

  def interaction_range(self, radii) -> float:
    return 2. * float(np.max(radii))

  def default_force_tol(self, dtype) -> float:
    """The convergence threshold on the largest net force, when none is given."""
    return precision.force_tol(dtype)

  def check_force_tol(self, force_tol: float, dtype) -> None:
    """Durian forces are resolved to round-off: every tolerance > 0 is reachable."""

  def build(self, space, radii, walls, neighbors: Optional[NeighborPolicy], free) -> ModelParts:
    radii = jnp.asarray(radii, dtype=float)
    n = radii.shape[0]

    def contact_energy(fixed=None):
      """``(neighbor_fn, energy_fn(R, neighbor=None, **kw))``."""
      if neighbors is None:
        energy_fn = durian_lib.durian(space.displacement, radii, self.k, self.alpha, walls,
                                      fixed=fixed)
        return None, lambda R, neighbor=None, **kw: energy_fn(R, **kw)
      return durian_lib.durian_neighbor_list(space.displacement, neighbors.box, radii, self.k,
                                             self.alpha, walls, fixed=fixed, **neighbors.kwargs)
    neighbor_fn, energy_fn = contact_energy()
    # the table of all pairs only without a list: it has n^2 / 2 rows
    ij = contacts_lib.all_pairs(n) if neighbors is None else None

    def report(R, neighbor=None, **kwargs):
      i, j = contacts_lib.neighbor_pairs(neighbor) if neighbor is not None else ij
      return durian_lib.contact_forces(space.displacement, R, radii, i, j, walls, self.k,
                                       self.alpha, **kwargs)
    energy = stateless(energy_fn, uses_neighbor=True)
    evaluate = value_and_grad_report(energy_fn, report)
    if np.all(free):
      return ModelParts(neighbor_fn, energy, evaluate, energy, neighbor_fn,
                        contact_forces=lambda R, state, neighbor=None, **kw: report(
                            R, neighbor, **kw))
    # the minimiser leaves out the pairs of two fixed bubbles, whose energy
    # is a constant of the run, measured when its state is made
    moving_neighbor_fn, moving_fn = contact_energy(fixed=~np.asarray(free))
    full, moving = jax.jit(energy_fn), jax.jit(moving_fn)
    lists = ListKeeper(neighbor_fn) if neighbor_fn is not None else None

    def init(R, neighbor=None, capacity=None):
      R = jnp.asarray(R)
      constant = full(R, lists.at(R) if lists else None) - moving(R, neighbor)
      return FixedPairEnergy(constant)

    def apply(R, state, neighbor=None, **kwargs):
      return moving_fn(R, neighbor, **kwargs) + state.energy, state
    return ModelParts(neighbor_fn, energy, evaluate, Interaction(init, apply), moving_neighbor_fn)


class MorseWittenPairs(Params, tag='morse_witten_pairs', tag_field='name', kw_only=True):
  """Pairwise contacts with Morse-Witten's single-contact stiffness
  (:mod:`foam_md.morse_witten.pair`): no contact solve, a pre-relaxation
  for Morse-Witten runs (measured against Durian's in docs/benchmarks.md,
  issue 20).

  Attributes:
    coupling: the mean-field share of the Green's coupling on each facet,
      ``sum_{c' != c} G`` at equal forces (<= 0; the fcc crystal's is
      ``analytic.FCC_COUPLING`` = -0.157; 0: every contact as if alone).
    force_threshold: contacts above this force are reported as outside the
      accurate range.
  """
  coupling: Annotated[float, Meta(le=0, ge=-0.5)] = 0.
  force_threshold: Annotated[float, Meta(gt=0)] = physics.ACCURATE_FORCE
  # the contacts are as stiff as Morse-Witten's (see MorseWitten.default_dt)
  default_dt = 0.05
  # pairwise as Durian's: the same range, tolerances and memory
  bytes_per_bubble = Durian.bytes_per_bubble
  interaction_range = Durian.interaction_range
  default_force_tol = Durian.default_force_tol
  check_force_tol = Durian.check_force_tol

  def build(self, space, radii, walls, neighbors: Optional[NeighborPolicy], free) -> ModelParts:
    radii = jnp.asarray(radii, dtype=float)
    if neighbors is None:
      all_pairs_fn = mw_pair.mw_pair(space.displacement, radii, self.coupling, walls)
      neighbor_fn, ij = None, contacts_lib.all_pairs(radii.shape[0])

      def energy_fn(R, neighbor=None, **kwargs):
        return all_pairs_fn(R, **kwargs)
    else:
      neighbor_fn, energy_fn = mw_pair.mw_pair_neighbor_list(
          space.displacement, neighbors.box, radii, self.coupling, walls, **neighbors.kwargs)

    def report(R, neighbor=None, **kwargs):
      i, j = contacts_lib.neighbor_pairs(neighbor) if neighbor is not None else ij
      con = contacts_lib.all_contacts(space.displacement, R, radii, i, j, walls, **kwargs)
      R_i = radii[con.i]
      force = jnp.where(con.is_wall, mw_pair.facet_force(con.overlap, R_i, self.coupling),
                        mw_pair.pair_force(con.overlap, R_i,
                                           radii[jnp.where(con.is_wall, con.i, con.j)],
                                           self.coupling))
      return durian_lib.ContactForces(con, jnp.where(con.mask, force, 0.))
    # the pairs of two fixed bubbles stay in (a constant energy): this model
    # only pre-relaxes
    energy = stateless(energy_fn, uses_neighbor=True)
    return ModelParts(neighbor_fn, energy, value_and_grad_report(energy_fn, report), energy,
                      neighbor_fn)


class MorseWitten(Params, tag='morse_witten', tag_field='name', kw_only=True):
  """Morse-Witten bubbles: weakly deformed, many-body contacts.

  Attributes:
    margin: candidate margin (gap below ``margin (R_i + R_j)/2``); at forces
      ~0.6 bulging bubbles touch across gaps of ~0.1.
    tol: contact residual tolerance (default ``precision.solve_tol``).
    max_iterations: Newton iteration bound.
    force_threshold: contacts above this force are reported as outside the
      accurate range.
    step_tol: solve tolerance of a minimiser's steps, relative to the
      largest net force of the last step (0: every step to ``tol``).
  """
  margin: Annotated[float, Meta(ge=0)] = 0.2
  tol: Optional[Annotated[float, Meta(gt=0)]] = None
  max_iterations: Annotated[int, Meta(gt=0)] = 50
  force_threshold: Annotated[float, Meta(gt=0)] = physics.ACCURATE_FORCE
  step_tol: Annotated[float, Meta(ge=0)] = 1e-3
  # Morse-Witten contacts are 2-7 times stiffer than Durian springs (k_D =
  # 1/2) at forces 0.01-0.6, so dt_max = 4 dt = 0.4 lets FIRE overshoot into
  # states without a Morse-Witten solution
  default_dt = 0.05
  # as Durian's, plus the slot table and its Newton blocks
  bytes_per_bubble = 60_000

  def interaction_range(self, radii) -> float:
    return (2. + self.margin) * float(np.max(radii))

  def _solve_tol(self, dtype) -> float:
    return precision.solve_tol(dtype) if self.tol is None else self.tol

  def default_force_tol(self, dtype) -> float:
    """The precision's default, or the smallest net force a solve to ``tol``
    resolves (:func:`foam_md.precision.mw_force_tol_floor`), the larger."""
    return max(precision.force_tol(dtype), precision.mw_force_tol_floor(self._solve_tol(dtype)))

  def check_force_tol(self, force_tol: float, dtype) -> None:
    """Refuse a force tolerance the contact solve cannot reach: net forces
    are resolved only to a few times its residual tolerance."""
    tol = self._solve_tol(dtype)
    floor = precision.mw_force_tol_floor(tol)
    if force_tol < floor:
      told = 'model.tol' if self.tol is not None else (
          f'model.tol (default in {np.dtype(dtype).name})')
      raise FoamInputError(
          f'equilibrate.force_tol: {force_tol:g} is below what a Morse-Witten solve to '
          f'{told} = {tol:g} resolves; use equilibrate.force_tol >= {floor:g} '
          f'({precision.MW_FORCE_TOL_FACTOR:g} x model.tol) or a smaller model.tol')

  def build(self, space, radii, walls, neighbors: Optional[NeighborPolicy], free) -> ModelParts:
    fns = mw_lib.morse_witten_functions(
        space.displacement, radii, walls, self.margin, neighbor=neighbors is not None,
        tol=self.tol, max_iterations=self.max_iterations, step_tol=self.step_tol)
    neighbor_fn = None
    if neighbors is not None:
      neighbor_fn = neighbors.neighbor_fn(space, self.interaction_range(radii))
    energy = stateless(fns.energy_fn, uses_neighbor=True)
    radii = jnp.asarray(radii, dtype=float)

    def contact_forces(R, state, neighbor=None, **kwargs):
      # the interaction's state holds the forces of its last solve, which it
      # puts in the order of these contacts; the n (n - 1) / 2 table only
      # without a list, and only when traced (a flow's records)
      i, j = (contacts_lib.neighbor_pairs(neighbor) if neighbor is not None
              else contacts_lib.all_pairs(radii.shape[0]))
      con = contacts_lib.all_contacts(space.displacement, R, radii, i, j, walls, self.margin,
                                      **kwargs)
      force = state.list_forces(con.i.shape[0])
      return durian_lib.ContactForces(con, jnp.where(con.mask, force, 0.))
    # a fixed bubble's contacts shape its free neighbours through G: the
    # minimiser keeps every contact
    return ModelParts(neighbor_fn, energy, fns.evaluate, fns.interaction, neighbor_fn,
                      range_limited=True,
                      local_hessians=functools.partial(mw_hessian.local_hessians,
                                                       space.displacement, radii),
                      contact_forces=contact_forces)
