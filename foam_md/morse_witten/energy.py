"""Morse-Witten energies: the coupled contact solve as jax-md style factories.

:func:`morse_witten_functions` builds, for a space, radii, walls and a pair
source (all pairs or a jax-md neighbour list),

- ``solve_fn(R, neighbor=None, f_init=None, **kwargs) -> Solution``: every
  contact force, facet displacement and validity flag;
- ``energy_fn(R, neighbor=None, f_init=None, **kwargs)``: ``U = sum_i E_i``
  solved (from ``f_init``, else from scratch), as
  :func:`~foam_md.morse_witten.problem.contact_energy`: ``jax.grad`` gives
  the exact forces (envelope theorem, no linear solve), derivatives under
  jax-md's ``perturbation`` the exact stress, and second derivatives
  (Hessians, ``jax_md.elasticity``) are exact: they differentiate the solve
  implicitly at its active set;
- ``evaluate(R, neighbor=None, **kwargs) -> (energy, dE/dR, Solution)``
  from one solve (the analysis);
- ``interaction``: the same energy as an :class:`~foam_md.interaction.Interaction`
  whose :class:`MorseWittenState` carries the last contact forces and slot
  table, for minimisers: each step's solve starts from the last step's
  forces, keeps the slot table while the candidates are unchanged, and stops
  at ``step_tol`` times the last largest net force (``force_scale``, never
  below ``tol``).
"""
from typing import Callable, NamedTuple, Optional, Sequence

import numpy as np
import jax
import jax.numpy as jnp
from jax import lax
from jax_md import dataclasses, partition

from foam_md import contacts as contacts_lib
from foam_md import physics, precision
from foam_md.bubbles import check_radii
from foam_md.interaction import Interaction
from foam_md.morse_witten import newton
from foam_md.morse_witten.problem import contact_energy, contact_problem, touching_beyond_margin
from foam_md.morse_witten.slots import Slots, all_couples, build_slots
from foam_md.walls import Boundary

# a minimiser's slot table holds the contacts within 1.25 x the margin
TABLE_MARGIN = 1.25
# slots per bubble of a neighbour-list solve_fn (the analysis); minimisers
# size their own tables from the data
ANALYSIS_SLOTS = 24


@dataclasses.dataclass
class Solution:
  """Result of the coupled contact-force solve.

  Attributes:
    contacts: the candidate contacts (``[c]`` arrays).
    force: ``[c]`` contact forces f_c (0 for open or non-candidate contacts).
    x_i, x_j: ``[c]`` facet displacements of the two bodies (``x_j`` = 0 for walls).
    residual: ``[c]`` projected gradient; ``|x_i + x_j + delta|`` where f > 0.
    bubble_energy: ``[n]`` E_i, eq. 9 of the original study.
    max_residual: largest ``|residual|``; tol: the tolerance solved to.
    iterations: Newton iterations used.
    converged: ``max_residual <= tol``.
    at_limit: some force reached the convexity cap (model past its validity).
    negative_curvature: the Hessian was not positive definite on some step.
    overflow: more candidate contacts on a bubble than slots.
    edge_force: a pair or wall outside the candidate margin would touch: the
      bulges of the solved shapes close its gap (raise ``margin``).
    valid: none of the above failures.
  """
  contacts: contacts_lib.Contacts
  force: jnp.ndarray
  x_i: jnp.ndarray
  x_j: jnp.ndarray
  residual: jnp.ndarray
  bubble_energy: jnp.ndarray
  max_residual: jnp.ndarray
  tol: jnp.ndarray
  iterations: jnp.ndarray
  converged: jnp.ndarray
  at_limit: jnp.ndarray
  negative_curvature: jnp.ndarray
  overflow: jnp.ndarray
  edge_force: jnp.ndarray
  valid: jnp.ndarray

  def contact_fields(self, c: int) -> dict:
    """The facet displacements of contact ``c`` for ``results.json``."""
    fields = {'x_i': float(self.x_i[c])}
    if self.contacts.wall[c] < 0:
      fields['x_j'] = float(self.x_j[c])
    return fields

  def extra(self) -> dict:
    return {'bubble_energies': np.asarray(self.bubble_energy).tolist(),
            'solver': {'iterations': int(self.iterations),
                       'max_residual': float(self.max_residual)}}

  def validity(self, radii) -> tuple:
    """``(valid, one-line reason or None, sorted invalid bubbles)`` on the host."""
    if self.valid:
      return True, None, []
    reasons = []
    if not self.converged:
      reasons.append(f'contact solve did not converge in {int(self.iterations)} iterations '
                     f'(residual {float(self.max_residual):.2e})')
    if self.at_limit:
      reasons.append('compressed past the Morse-Witten limit: a contact force reached the '
                     'convexity bound 8 pi R exp(-11/6)')
    if self.negative_curvature:
      reasons.append('the contact equations lost their convexity (no physical solution)')
    if self.overflow:
      reasons.append('more candidate contacts on a bubble than the slots allow')
    if self.edge_force:
      reasons.append('a contact at the edge of the candidate margin carries force; raise model.margin')
    con, radii = self.contacts, np.asarray(radii)
    pair = con.wall < 0
    r_min = np.where(pair, np.minimum(radii[con.i], radii[np.where(pair, con.j, 0)]), radii[con.i])
    bad = con.mask & ((np.abs(self.residual) > self.tol)
                      | (self.force >= physics.CONVEXITY_LIMIT * r_min * (1. - 1e-5)))
    if not bad.any():
      bad = con.mask & (self.force > 0)
    bubbles = set(con.i[bad].tolist()) | set(con.j[bad & pair].tolist())
    return False, '; '.join(reasons), sorted(int(b) for b in bubbles)


@dataclasses.dataclass
class MorseWittenState:
  """What a Morse-Witten minimiser carries from step to step.

  The solve runs on the contacts of the slot table only, gathered from the
  contact list (``[c]``, every pair of the neighbour list) into ``[m]``
  entries: a neighbour list holds about three pairs for each candidate, and
  every vector of the solve would otherwise be three times as long.

  Attributes:
    force: ``[m]`` the contact forces of the last solve.
    index: ``[m]`` where each entry sits in the contact list.
    i, j, wall: ``[m]`` the candidate each entry belongs to (-2: none).
    in_table: ``[c]`` contacts of the list the slot table holds.
    slots: the slot table ``[n, k]`` over the ``[m]`` entries.
    overflow: a bubble had more candidates than ``k`` slots, or the table
      more contacts than ``m`` entries or more couples than ``e``.
    out_of_range: the last solve hit the convexity cap or met negative
      curvature: the contact equations have no physical solution there.
  """
  force: jnp.ndarray
  index: jnp.ndarray
  i: jnp.ndarray
  j: jnp.ndarray
  wall: jnp.ndarray
  in_table: jnp.ndarray
  slots: Slots
  overflow: jnp.ndarray
  out_of_range: jnp.ndarray

  @property
  def capacity(self) -> tuple:
    """``(k, m, e)``: slots per bubble, entries and couples of the table."""
    return self.slots.contact.shape[1], self.force.shape[0], self.slots.couple_entry.shape[0]

  def list_forces(self, c: int):
    """``[c]`` the forces in the order of the contact list (0 off the table)."""
    used = self.i > -2
    return jnp.zeros(c, self.force.dtype).at[self.index].add(jnp.where(used, self.force, 0.))


class MorseWittenFunctions(NamedTuple):
  """See :func:`morse_witten_functions`."""
  energy_fn: Callable
  solve_fn: Callable
  evaluate: Callable
  interaction: Interaction


def _start(problem, f_init, reuse=None):
  """Starting forces ``[c]`` of a solve: ``f_init`` (clipped to the cap)
  where ``reuse`` says it belongs to the same contact, else the single-contact
  guess (all of it without ``f_init``)."""
  if f_init is None:
    return problem.initial_guess()
  f0 = jnp.clip(f_init, 0., problem.f_cap)
  if reuse is not None:
    f0 = jnp.where(reuse, f0, problem.initial_guess())
  return jnp.where(problem.con.mask, f0, 0.)


def _solution(problem, res: newton.SolveResult, tol) -> Solution:
  """The :class:`Solution` of a solve ``res`` of ``problem``."""
  con, f = problem.con, res.force
  x_i, x_j = problem.displacements(f)
  max_residual = jnp.max(jnp.abs(res.residual))
  converged = max_residual <= tol
  at_limit = problem.at_limit(f)
  edge_force = touching_beyond_margin(problem, f)
  overflow = problem.slots.overflow
  valid = converged & ~at_limit & ~res.negative_curvature & ~overflow & ~edge_force
  return Solution(con, f, x_i, x_j, res.residual, problem.bubble_energy(f), max_residual,
                  jnp.asarray(tol, f.dtype), res.iterations, converged, at_limit,
                  res.negative_curvature, overflow, edge_force, valid)


def morse_witten_functions(displacement: Callable, radii, walls: Sequence[Boundary] = (),
                           margin: float = 0.2, neighbor: bool = False,
                           max_contacts: Optional[int] = None, tol: Optional[float] = None,
                           max_iterations: int = 50, cg_iterations: int = 200,
                           step_tol: float = 1e-3) -> MorseWittenFunctions:
  """The Morse-Witten energy, solve and interaction (module docstring).

  Args:
    displacement: jax-md displacement function.
    radii: ``[n]`` bubble radii.
    walls: walls (planes, cylinders: :mod:`foam_md.walls`), each a contact
      candidate of every bubble.
    margin: pairs count as candidate contacts while their gap is below
      ``margin (R_i + R_j)/2`` (walls: ``margin R_i``), so that bulging
      bubbles can touch neighbours their spheres do not reach.
    neighbor: pairs from an ``OrderedSparse`` jax-md neighbour list passed
      as ``neighbor=`` (else all pairs).
    max_contacts: slots per bubble of ``solve_fn`` and ``energy_fn`` (default:
      all ``n - 1`` partners + walls, or ``ANALYSIS_SLOTS`` with a list).
    tol: residual tolerance (``precision.solve_tol``: 1e-12 in float64).
    max_iterations: bound on Newton iterations; cg_iterations: on CG per step.
    step_tol: in the interaction, each solve stops at ``step_tol`` times the
      ``force_scale`` passed to ``apply`` (never below ``tol``); 0 solves
      every step to ``tol``.
  """
  check_radii(radii, np.size(radii))
  radii = jnp.asarray(radii, dtype=float)
  n = radii.shape[0]
  tol = precision.solve_tol(radii.dtype) if tol is None else tol
  if neighbor:
    pairs_fn = contacts_lib.neighbor_pairs
    max_contacts = max_contacts or ANALYSIS_SLOTS
  else:
    all_i, all_j = contacts_lib.all_pairs(n)
    if n == 1 and not walls:
      # a lone bubble has no candidate: one padding pair (j = n, never a
      # candidate) keeps every contact array non-empty for the gathers
      all_i, all_j = jnp.zeros(1, jnp.int32), jnp.ones(1, jnp.int32)
    pairs_fn = lambda _: (all_i, all_j)
    max_contacts = max_contacts or max(n - 1 + len(walls), 1)
  bounded = not neighbor  # all pairs: no bubble has more than max_contacts candidates

  def geometry(R, nbr, **kwargs):
    i, j = pairs_fn(nbr)
    return contacts_lib.all_contacts(displacement, R, radii, i, j, walls, margin,
                                     **kwargs)

  def solve_problem(problem, f_init, reuse=None, solve_tol=tol):
    return newton.solve(problem, _start(problem, f_init, reuse), solve_tol, max_iterations,
                        cg_iterations)

  def posed(R, neighbor, **kwargs):
    con = geometry(R, neighbor, **kwargs)
    return contact_problem(con, build_slots(lax.stop_gradient(con), n, max_contacts), radii)

  def solved(R, neighbor, f_init, **kwargs):
    """``(problem, SolveResult)`` at ``R``: the solve runs on the problem
    under ``stop_gradient``, which shares its Green's-function table."""
    problem = posed(R, neighbor, **kwargs)
    return problem, solve_problem(problem.stopped(), f_init)

  def solve_fn(R, neighbor=None, f_init=None, **kwargs) -> Solution:
    problem, res = solved(R, neighbor, f_init, **kwargs)
    return _solution(problem, res, tol)

  def energy_fn(R, neighbor=None, f_init=None, **kwargs):
    problem, res = solved(R, neighbor, f_init, **kwargs)
    return contact_energy(problem, lax.stop_gradient(res.force))

  def evaluate(R, neighbor=None, **kwargs):
    """``(energy, dE/dR [n, 3], Solution)`` from one solve and one
    geometry (the analysis's evaluation)."""
    def energy(R):
      problem, res = solved(R, neighbor, None, **kwargs)
      return -problem.value(lax.stop_gradient(res.force)), _solution(problem.stopped(), res, tol)
    (e, sol), grad = jax.value_and_grad(energy, has_aux=True)(R)
    return e, grad, sol

  interaction = _warm_interaction(geometry, solve_problem, radii, margin, max_contacts,
                                 bounded, tol, step_tol)
  return MorseWittenFunctions(energy_fn, solve_fn, evaluate, interaction)


def _warm_interaction(geometry, solve_problem, radii, margin, max_contacts, bounded, tol,
                      step_tol) -> Interaction:
  """The Morse-Witten :class:`Interaction` of :func:`morse_witten_functions`
  (its ``geometry(R, neighbor, **kwargs) -> Contacts`` and ``solve_problem``):
  a minimiser's energy, with the last forces and slot table in the state."""
  n = radii.shape[0]

  def table_contacts(con):
    """``[c]`` the contacts the slot table holds: the candidates and those
    within a slightly wider margin, so that the table stays valid (contacts
    that left it carry zero force) until a candidate outside it appears,
    instead of being rebuilt whenever one crosses."""
    scale = jnp.where(con.is_wall, radii[con.i], 0.5 * (radii[con.i] + radii[con.j]))
    # padding entries of a neighbour list have i == j
    near = ((con.i != con.j) | con.is_wall) & (con.overlap > -TABLE_MARGIN * margin * scale)
    return near | con.mask

  def per_bubble(con, mask):
    pair = (mask & ~con.is_wall).astype(jnp.int32)
    count = jnp.zeros(n, jnp.int32).at[con.i].add(mask.astype(jnp.int32))
    return count.at[jnp.where(con.is_wall, 0, con.j)].add(pair)

  @jax.jit
  def sizes(R, nbr):
    """The most candidates of a bubble, the contacts of the table and their
    couples, at ``R``."""
    con = geometry(R, nbr)
    table = table_contacts(con)
    in_row = per_bubble(con, table)
    return (jnp.max(per_bubble(con, con.mask)), jnp.sum(table),
            jnp.sum(in_row * (in_row - 1) // 2))

  def init(R, neighbor=None, capacity=None) -> MorseWittenState:
    """The state before the first solve (host): no contact known, no slot
    table built. Its capacity ``(k, m, e)``: the most candidate contacts of
    a bubble at ``R`` plus 4 slots (all pairs: at most ``max_contacts``), and
    a quarter more entries and couples than the table's contacts and their
    couples at ``R``; at least ``capacity``."""
    c = jax.eval_shape(geometry, jnp.asarray(R), neighbor).i.shape[0]
    most, table, couples = (int(x) for x in sizes(jnp.asarray(R), neighbor))
    k_min, m_min, e_min = capacity or (0, 0, 0)
    k = max(most + 4, k_min)
    k = max(min(k, max_contacts) if bounded else k, 1)
    m = min(max(table + max(table // 4, 16), m_min), c)
    e = min(max(couples + max(couples // 4, 16), e_min), all_couples(n, k))
    none = -2 * jnp.ones(m, jnp.int32)
    table = jnp.full((n, k), m, jnp.int32)
    zeros_m = jnp.zeros(m, jnp.int32)
    slots = Slots(table, table < m, jnp.zeros_like(table), zeros_m, zeros_m,
                  jnp.full(e, n * k * k, jnp.int32), jnp.full((n, k, k), e, jnp.int32),
                  jnp.zeros((), bool))
    return MorseWittenState(jnp.zeros(m, radii.dtype), zeros_m, none, none, none,
                            jnp.zeros(c, bool), slots, jnp.zeros((), bool), jnp.zeros((), bool))

  def apply(R, state: MorseWittenState, neighbor=None, force_scale=0., **kwargs):
    """``(energy, state)``: the solve starts from the forces of the last call
    (contact by contact, where the same candidate is at the same place of
    the list; a rebuilt neighbour list falls back to the single-contact guess)
    and stops at ``step_tol * force_scale`` (clipped to ``[tol, max(tol, 1e-3)]``)."""
    con = geometry(R, neighbor, **kwargs)
    fixed = lax.stop_gradient(con)
    c, (k, m, e) = con.i.shape[0], state.capacity
    used = state.i > -2
    same = used & (state.i == fixed.i[state.index]) & (state.j == fixed.j[state.index]) \
        & (state.wall == fixed.wall[state.index])

    def keep():
      return (state.index, (state.i, state.j, state.wall), state.in_table, state.slots,
              jnp.zeros((), bool), state.force, same)

    def rebuild():
      in_table = table_contacts(fixed)
      count = jnp.sum(in_table)
      index = jnp.nonzero(in_table, size=m, fill_value=0)[0].astype(jnp.int32)
      entry = jnp.arange(m) < count
      ids = tuple(jnp.where(entry, x[index], -2) for x in (fixed.i, fixed.j, fixed.wall))
      slots = build_slots(jax.tree_util.tree_map(lambda a: a[index], fixed).set(mask=entry),
                          n, k, e)
      # the last forces, by place in the list, where the candidate there is unchanged
      f_list = jnp.zeros(c, state.force.dtype).at[state.index].add(jnp.where(same, state.force, 0.))
      reuse = jnp.zeros(c, jnp.int32).at[state.index].add(same.astype(jnp.int32)) > 0
      return index, ids, in_table, slots, count > m, f_list[index], reuse[index] & entry

    index, ids, in_table, slots, too_many, f0, reuse = lax.cond(
        jnp.all(same | ~used) & ~jnp.any(fixed.mask & ~state.in_table), keep, rebuild)
    entry = ids[0] > -2
    sub = jax.tree_util.tree_map(lambda a: a[index], con)
    sub = sub.set(mask=sub.mask & entry)
    problem = contact_problem(sub, slots, radii)
    solve_tol = jnp.clip(step_tol * force_scale, tol, max(tol, 1e-3))
    res = solve_problem(problem.stopped(), f0, reuse, solve_tol)
    f = lax.stop_gradient(res.force)
    new = lax.stop_gradient(MorseWittenState(f, index, *ids, in_table, slots,
                                             slots.overflow | too_many,
                                             problem.at_limit(f) | res.negative_curvature))
    return -problem.value(f), new

  return Interaction(init, apply)


def morse_witten(displacement: Callable, radii, walls: Sequence[Boundary] = (), **kwargs):
  """Morse-Witten energy over all pairs (small systems, no neighbour list).

  Arguments as :func:`morse_witten_functions`. Returns ``(energy_fn,
  solve_fn)``: ``energy_fn(R, f_init=None, **kwargs)`` is sum_i E_i (gamma
  R0^2); ``solve_fn(R, f_init=None, **kwargs)`` returns the :class:`Solution`.
  """
  fns = morse_witten_functions(displacement, radii, walls, **kwargs)

  def energy_fn(R, f_init=None, **kw):
    return fns.energy_fn(R, None, f_init=f_init, **kw)

  def solve_fn(R, f_init=None, **kw):
    return fns.solve_fn(R, None, f_init=f_init, **kw)
  return energy_fn, solve_fn


def morse_witten_neighbor_list(displacement: Callable, box, radii, walls: Sequence[Boundary] = (),
                               margin: float = 0.2, max_contacts: int = ANALYSIS_SLOTS,
                               tol: Optional[float] = None, max_iterations: int = 50,
                               cg_iterations: int = 200, step_tol: float = 1e-3,
                               dr_threshold: float = 0.2, **neighbor_kwargs):
  """Morse-Witten energy on a jax-md ``OrderedSparse`` neighbour list.

  ``box``, ``dr_threshold`` and ``neighbor_kwargs`` go to
  ``jax_md.partition.neighbor_list`` with the cutoff ``(2 + margin) max(R)``;
  the rest as :func:`morse_witten_functions`. Returns ``(neighbor_fn,
  energy_fn(R, neighbor, ...), solve_fn(R, neighbor, ...))``.
  """
  check_radii(radii, np.size(radii))
  neighbor_kwargs.setdefault('format', partition.OrderedSparse)
  neighbor_fn = partition.neighbor_list(displacement, box, (2. + margin) * float(np.max(radii)),
                                        dr_threshold, **neighbor_kwargs)
  fns = morse_witten_functions(displacement, radii, walls, margin, True, max_contacts, tol,
                               max_iterations, cg_iterations, step_tol)
  return neighbor_fn, fns.energy_fn, fns.solve_fn
