"""The Morse-Witten model: weakly deformed bubbles with many-body contacts.

Every contact ``c`` (bubble pair or bubble-wall) carries one compressive force
``f_c >= 0``, shared by both bodies. Bubble ``i``'s facet at contact ``c`` moves
by (see ``shared/physics.md``)

    x_ic = (f_c / 24 pi) [5 + 6 ln(f_c / (8 pi R_i))] - sum_{c' != c} G(theta_cc') f_c',

and the facets close the gap: ``x_ic + x_jc = -delta_c`` (wall: ``x_ic = -delta_c``).

The coupled solve (all contacts of the foam at once). With
``psi(f; R) = (f^2 / 8 pi) [ln(8 pi R / f) - 1/3]`` the contact equations are the
stationarity conditions of the convex function

    Phi(f) = sum_i [sum_{c in i} psi(f_c; R_i) + 1/2 sum_{c != c' in i} G_cc' f_c f_c'] - sum_c f_c delta_c,

``dPhi/df_c = -(x_ic + x_jc + delta_c)``, so the forces are ``argmin_{f >= 0} Phi``
and ``f_c = 0`` with ``dPhi/df_c >= 0`` is a contact that has opened. We solve it
with a projected Newton method (Bertsekas 1982): the Hessian ``diag(psi'') +
G`` is sparse (blocks per bubble), so each Newton direction comes from
preconditioned conjugate gradients (matrix-free, written here to stop on
non-positive curvature and at inexact-Newton tolerances);
an Armijo search along the projected path keeps every iterate feasible. Newton
converges quadratically, so the residual ``|x_ic + x_jc + delta_c|`` reaches
1e-12 in float64 in a handful of iterations; the loop is a ``lax.while_loop``
bounded by ``max_iterations``. We chose Newton over the fixed-point iteration of
Hoehler & Cohen-Addad because the latter solves each bubble separately and needs
damping to converge when contacts open and close.

In a minimiser (``energy_fn.warm_start``) each step's solve starts from the
last step's forces, keeps the last slot table while the candidate contacts are
the same, and stops at a residual ``step_tol`` times the last largest net
force (never below ``tol``): far from equilibrium a step needs its forces to
about 1 %, at equilibrium the solve is to the full tolerance.

The energy is ``U = -min Phi = sum_i E_i`` (eq. 9 of the original study). By the
envelope theorem ``dU/dr = -dPhi/dr`` at the optimal forces, so the energy
function returns ``-Phi(stop_gradient(f*), r)``: ``jax.grad`` of it is the exact
force, central ``f_c n_c`` plus the small non-central terms from ``dG/dtheta``.

Validity. ``Phi`` is strictly convex only while ``psi'' > 0`` (``f < 8 pi R
e^(-11/6) = 4.02 R``) and the coupling keeps the Hessian positive definite;
past that (e.g. fcc below liquid fraction 0.151) no solution exists. The solver
never returns NaN: it caps forces below the convexity bound and reports
``valid = False`` when it hits the cap, meets negative curvature, runs out of
iterations, has more candidate contacts on a bubble than ``max_contacts``, or a
contact at the edge of the candidate margin carries force.
"""
from typing import Callable, Optional, Sequence

import numpy as np
import jax
import jax.numpy as jnp
from jax import lax
from jax_md import dataclasses, partition

from foam_md import contacts as contacts_lib
from foam_md.structures import check_radii
from foam_md.walls import Wall, wall_arrays

PI = np.pi
# psi'' > 0 requires f < 8 pi R exp(-11/6); stay just below it
CONVEXITY_LIMIT = 8. * PI * np.exp(-11. / 6.)
ACCURATE_FORCE = 0.5
# a minimiser's slot table holds the contacts within 1.25 x the margin
TABLE_MARGIN = 1.25


def green(cos_theta):
  """Green's function G of a bubble as a function of cos(theta) (any shape).

  ``G = -(1/4pi) [1/2 + (4/3) c + c ln((1 - c)/2)]``; finite for c -> 1 (clamped).
  """
  c = jnp.clip(cos_theta, -1., 1.)
  return -(0.5 + (4. / 3.) * c + c * jnp.log(jnp.maximum(1. - c, 1e-15) / 2.)) / (4. * PI)


def _log_ratio(f, R):
  # ln(8 pi R / f), finite at f = 0 (where every term using it is multiplied by
  # f); the floor sqrt(tiny) keeps 8 pi R / f finite in float32 and float64
  floor = np.sqrt(jnp.finfo(jnp.result_type(f, float)).tiny)
  return jnp.log(8. * PI * R / jnp.maximum(f, floor))


def psi(f, R):
  """Single-contact potential ``(f^2/8pi)(ln(8 pi R/f) - 1/3)``."""
  return f ** 2 / (8. * PI) * (_log_ratio(f, R) - 1. / 3.)


def dpsi(f, R):
  """``dpsi/df = -x_self`` with ``x_self = (f/24pi)(5 + 6 ln(f / 8 pi R))``."""
  return f / (4. * PI) * (_log_ratio(f, R) - 5. / 6.)


def d2psi(f, R):
  return (_log_ratio(f, R) - 11. / 6.) / (4. * PI)


def single_contact_displacement(f, R=1.0):
  """Facet displacement of a bubble with one contact: ``(f/4pi)(5/6 + ln(f/8piR))``
  (with the 5/24pi self term, i.e. ``x_self``); physics.md result 1."""
  return -dpsi(f, R)


@dataclasses.dataclass
class Slots:
  """Contacts seen from each bubble (integer bookkeeping, no geometry).

  Attributes:
    contact: ``[n, k]`` contact index per slot (``c`` = empty slot).
    valid: ``[n, k]`` whether the slot is used.
    sign: ``[n, k]`` +1 where the bubble is the contact's ``i``, -1 where ``j``.
    slot_i, slot_j: ``[c]`` the slot of each contact in the rows of ``i``, ``j``.
    overflow: a bubble had more than ``k`` candidate contacts.
  """
  contact: jnp.ndarray
  valid: jnp.ndarray
  sign: jnp.ndarray
  slot_i: jnp.ndarray
  slot_j: jnp.ndarray
  overflow: jnp.ndarray


def _group_by_bubble(bubble, n):
  """``(order, key)``: a stable argsort of ``bubble`` ``[m]`` (values in
  ``[0, n]``) and the sorted values. XLA's CPU sort of one integer array is
  several times faster than its stable key-value argsort, so where the index
  fits beside the key in one integer (always with 64-bit types, and in 32 bits
  for small systems) we sort ``bubble * m + index``, which breaks ties by index
  exactly as a stable argsort does."""
  m = bubble.shape[0]
  wide = jax.dtypes.canonicalize_dtype(jnp.int64) == jnp.int64  # False without x64
  if wide or (n + 1) * m < 2 ** 31:
    dtype = jnp.int64 if wide else jnp.int32
    packed = jnp.sort(bubble.astype(dtype) * m + jnp.arange(m, dtype=dtype))
    return (packed % m).astype(jnp.int32), (packed // m).astype(jnp.int32)
  order = jnp.argsort(bubble, stable=True)
  return order, bubble[order]


def build_slots(con: contacts_lib.Contacts, n: int, k: int) -> Slots:
  """Assign every candidate contact a slot in the rows of its bubble(s)."""
  c = con.i.shape[0]
  pair = con.mask & ~con.is_wall
  bubble = jnp.concatenate([jnp.where(con.mask, con.i, n), jnp.where(pair, con.j, n)])
  which = jnp.concatenate([jnp.arange(c, dtype=jnp.int32)] * 2)
  sign = jnp.concatenate([jnp.ones(c, jnp.int32), -jnp.ones(c, jnp.int32)])
  order, key = _group_by_bubble(bubble, n)
  # rank within the bubble's group: position minus the group's start
  counts = jnp.zeros(n + 1, jnp.int32).at[key].add(1)
  rank = jnp.arange(2 * c, dtype=jnp.int32) - (jnp.cumsum(counts) - counts)[key]
  overflow = jnp.any((rank >= k) & (key < n))
  slot = jnp.zeros(2 * c, jnp.int32).at[order].set(rank)
  rows = jnp.where(key < n, key, n + 1)  # n + 1 is out of range: dropped
  table = jnp.full((n, k), c, jnp.int32).at[rows, rank].set(which[order], mode='drop')
  signs = jnp.zeros((n, k), jnp.int32).at[rows, rank].set(sign[order], mode='drop')
  slot = jnp.minimum(slot, k - 1)
  return Slots(table, table < c, signs, slot[:c], slot[c:], overflow)


def slot_directions(con: contacts_lib.Contacts, slots: Slots):
  """``[n, k, 3]`` unit vectors from each bubble's centre to its contacts
  (a differentiable gather from the contact directions)."""
  idx = jnp.minimum(slots.contact, con.i.shape[0] - 1)
  return con.direction[idx] * slots.sign[..., None].astype(con.direction.dtype)


@dataclasses.dataclass
class Solution:
  """Result of the coupled contact-force solve.

  Attributes:
    contacts: the candidate contacts (``[c]`` arrays).
    force: ``[c]`` contact forces f_c (0 for open or non-candidate contacts).
    x_i, x_j: ``[c]`` facet displacements of the two bodies (``x_j`` = 0 for walls).
    residual: ``[c]`` projected gradient; ``|x_i + x_j + delta|`` where f > 0.
    bubble_energy: ``[n]`` E_i, eq. 9 of the original study.
    max_residual: largest ``|residual|``.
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
  iterations: jnp.ndarray
  converged: jnp.ndarray
  at_limit: jnp.ndarray
  negative_curvature: jnp.ndarray
  overflow: jnp.ndarray
  edge_force: jnp.ndarray
  valid: jnp.ndarray


class _Problem:
  """Phi, its gradient and Hessian products for fixed contact geometry."""

  def __init__(self, con, slots, radii):
    self.con, self.slots = con, slots
    self.pair = con.mask & ~con.is_wall
    self.R_i = radii[con.i]
    # a wall has no radius: its contact is capped by the bubble's own
    self.R_j = jnp.where(self.pair, radii[con.j], self.R_i)
    direction = slot_directions(con, slots)
    cos = jnp.einsum('nkd,nld->nkl', direction, direction)
    k = slots.contact.shape[1]
    use = slots.valid[:, :, None] & slots.valid[:, None, :] & ~jnp.eye(k, dtype=bool)
    self.G = jnp.where(use, green(cos), 0.)
    self.f_cap = CONVEXITY_LIMIT * (1. - 1e-6) * jnp.minimum(self.R_i, self.R_j)

  def stopped(self):
    """The same problem with every array under ``stop_gradient`` (for the
    solve inside a differentiated energy: it shares the Green's function
    table instead of computing it twice)."""
    other = object.__new__(_Problem)
    for name, value in self.__dict__.items():
      setattr(other, name, jax.tree_util.tree_map(jax.lax.stop_gradient, value))
    return other

  def coupling(self, f):
    """``[n, k]``: sum over the bubble's other contacts of G f."""
    f_pad = jnp.concatenate([f, jnp.zeros(1, f.dtype)])
    return jnp.einsum('nkl,nl->nk', self.G, f_pad[self.slots.contact])

  def _gather(self, per_slot):
    s = self.slots
    own = per_slot[self.con.i, s.slot_i]
    other = jnp.where(self.pair, per_slot[jnp.where(self.pair, self.con.j, 0), s.slot_j], 0.)
    return own, other

  def _facets(self, f, own, other):
    # facet displacements from the coupling sums of both sides of each contact
    x_i = -dpsi(f, self.R_i) - own
    x_j = jnp.where(self.pair, -dpsi(f, self.R_j) - other, 0.)
    return x_i, x_j

  def displacements(self, f):
    """Facet displacements ``(x_i, x_j)`` ``[c]`` for forces ``f``."""
    return self._facets(f, *self._gather(self.coupling(f)))

  def diag(self, f):
    return d2psi(f, self.R_i) + jnp.where(self.pair, d2psi(f, self.R_j), 0.)

  def hvp(self, f_diag, v):
    own, other = self._gather(self.coupling(v))
    return f_diag * v + own + other

  def value(self, f, overlap=None):
    overlap = self.con.overlap if overlap is None else overlap
    per_contact = psi(f, self.R_i) + jnp.where(self.pair, psi(f, self.R_j), 0.) - f * overlap
    f_pad = jnp.concatenate([f, jnp.zeros(1, f.dtype)])[self.slots.contact]
    coupling = 0.5 * jnp.einsum('nk,nkl,nl->', f_pad, self.G, f_pad)
    return jnp.sum(jnp.where(self.con.mask, per_contact, 0.)) + coupling

  def value_and_grad(self, f):
    """``(Phi, dPhi/df)`` at ``f`` from one coupling product (the solver's
    line search needs both at every trial point)."""
    own, other = self._gather(self.coupling(f))
    psi_j = jnp.where(self.pair, psi(f, self.R_j), 0.)
    # 1/2 f.G.f = 1/2 sum_c f_c (own_c + other_c): each slot of a contact once
    per_contact = psi(f, self.R_i) + psi_j - f * self.con.overlap + 0.5 * f * (own + other)
    x_i, x_j = self._facets(f, own, other)
    mask = self.con.mask
    return (jnp.sum(jnp.where(mask, per_contact, 0.)),
            jnp.where(mask, -(x_i + x_j + self.con.overlap), 0.))

  def bubble_energy(self, f, n):
    """E_i per bubble, ``[n]``."""
    def self_term(R):
      return f ** 2 / (8. * PI) * (_log_ratio(f, R) - 4. / 3.)
    e = jnp.zeros(n, f.dtype).at[self.con.i].add(jnp.where(self.con.mask, self_term(self.R_i), 0.))
    e = e.at[jnp.where(self.pair, self.con.j, 0)].add(jnp.where(self.pair, self_term(self.R_j), 0.))
    f_pad = jnp.concatenate([f, jnp.zeros(1, f.dtype)])[self.slots.contact]
    return e + 0.5 * jnp.einsum('nk,nkl,nl->n', f_pad, self.G, f_pad)

  def self_law(self, y):
    """``[c]`` forces whose own facet terms alone give ``dPhi/df = -y``
    (``dpsi(f, R_i) + dpsi(f, R_j) = y``, ``y >= 0``): where a contact opens
    from zero force, psi'' is infinite (logarithmic) and a Newton step moves
    it by almost nothing, this law does not."""
    y = jnp.maximum(y, 0.)
    sides = jnp.where(self.pair, 2., 1.)
    f = y
    for _ in range(6):
      logs = _log_ratio(f, self.R_i) + jnp.where(self.pair, _log_ratio(f, self.R_j), 0.)
      f = 4. * PI * y / jnp.maximum(logs - sides * 5. / 6., 1.)
    return jnp.minimum(f, 0.5 * self.f_cap)

  def initial_guess(self):
    # two-bubble single-contact law with half the overlap on each side
    delta = jnp.maximum(self.con.overlap, 0.)
    R = jnp.minimum(self.R_i, self.R_j)
    f = delta
    for _ in range(4):
      f = 2. * PI * delta / jnp.maximum(_log_ratio(f, R) - 5. / 6., 1.)
    return jnp.where(self.con.mask, jnp.minimum(f, 0.5 * self.f_cap), 0.)


def _pcg(matvec, b, inv_diag, tol, atol, maxiter):
  """Jacobi-preconditioned conjugate gradients from ``x = 0`` until
  ``max|r| <= max(tol max|b|, atol)`` (the max-norm, as the Newton residual
  is measured; a 2-norm over thousands of contacts would ask for several more
  iterations than the step needs). Stops where a search direction has
  curvature ``p.Ap <= 0`` (the matrix is not positive definite there).
  Returns ``(x, iterations, nonpositive curvature met)``."""
  stop = jnp.maximum(tol * jnp.max(jnp.abs(b)), atol)
  z = inv_diag * b

  def cond(state):
    _, r, _, _, _, k, bad = state
    return (jnp.max(jnp.abs(r)) > stop) & (k < maxiter) & ~bad

  def body(state):
    x, r, z, p, rz, k, _ = state
    Ap = matvec(p)
    pAp = jnp.vdot(p, Ap)
    bad = ~(pAp > 0)
    alpha = jnp.where(bad, 0., rz / jnp.where(bad, 1., pAp))
    x = x + alpha * p
    r = r - alpha * Ap
    z = inv_diag * r
    rz_new = jnp.vdot(r, z)
    p = z + (rz_new / rz) * p
    return x, r, z, p, rz_new, k + 1, bad

  state = (jnp.zeros_like(b), b, z, z, jnp.vdot(b, z), jnp.zeros((), jnp.int32),
           jnp.zeros((), bool))
  x, *_, k, bad = lax.while_loop(cond, body, state)
  return x, k, bad


def _solve(problem: _Problem, f0, tol, max_iterations, cg_iterations):
  mask, cap = problem.con.mask, problem.f_cap
  eps = jnp.finfo(f0.dtype).eps

  def projected_residual(f, g):
    return jnp.where(mask, f - jnp.clip(f - g, 0., cap), 0.)

  def cond(state):
    f, phi, g, it, neg, _ = state
    return (jnp.max(jnp.abs(projected_residual(f, g))) > tol) & (it < max_iterations)

  def body(state):
    f, phi0, g, it, neg, n_cg = state
    # free variables: positive forces, or zero forces that want to grow;
    # forces at the cap that want to grow stay there
    free = mask & ((f > 0) | (g < 0)) & ~((f >= cap) & (g < 0))
    h_diag = jnp.where(free, problem.diag(f), 1.)

    def matvec(v):
      return jnp.where(free, problem.hvp(h_diag, jnp.where(free, v, 0.)), v)
    rhs = jnp.where(free, -g, 0.)
    # inexact Newton: CG only as far as the step needs (relative residual
    # min(0.01, |g| / 100) keeps the outer convergence quadratic), and never
    # below a tenth of the final tolerance
    g_max = jnp.max(jnp.abs(projected_residual(f, g)))
    d, k_cg, curved_down = _pcg(matvec, rhs, 1. / h_diag, jnp.clip(0.01 * g_max, 1e-14, 0.01),
                                0.1 * tol, cg_iterations)
    bad = curved_down | ~jnp.all(jnp.isfinite(d)) | ~(jnp.vdot(g, d) < 0)
    d = jnp.where(bad, rhs / h_diag, d)
    # contacts closing from zero force: start them on the single-contact law
    d = jnp.where(free & (f <= 0), problem.self_law(-g), d)
    slack = 10. * eps * (jnp.abs(phi0) + 1.)

    def ls_cond(ls):
      return ~ls[4] & (ls[5] < 60)

    def ls_body(ls):
      t, _, _, _, _, k = ls
      f_new = jnp.where(mask, jnp.clip(f + t * d, 0., cap), 0.)
      phi, g_new = problem.value_and_grad(f_new)
      ok = phi <= phi0 + 1e-4 * jnp.vdot(g, f_new - f) + slack
      return t * 0.5, f_new, phi, g_new, ok, k + 1
    start = (jnp.ones((), f.dtype), f, phi0, g, False, 0)
    _, f_new, phi, g_new, _, _ = lax.while_loop(ls_cond, ls_body, start)
    return f_new, phi, g_new, it + 1, neg | curved_down, n_cg + k_cg

  zero = jnp.zeros((), jnp.int32)
  phi0, g0 = problem.value_and_grad(f0)
  state = (f0, phi0, g0, zero, jnp.zeros((), bool), zero)
  f, _, g, it, neg, n_cg = lax.while_loop(cond, body, state)
  return f, projected_residual(f, g), it, neg, n_cg


def _max_bulge():
  """The largest outward bulge per unit force, -min G (at cos(theta) ~ 0.25)."""
  c = np.linspace(-1., 1. - 1e-9, 200001)
  return 1.001 * float(np.max((0.5 + (4. / 3.) * c + c * np.log((1. - c) / 2.)) / (4. * PI)))


_MAX_BULGE = _max_bulge()


def _touching_beyond_margin(problem: _Problem, f, capacity: int = 256):
  """Whether a pair (or wall) outside the candidate set would touch.

  Its facets would sit at the zero-force displacements ``x = -sum G f`` (the
  bulges of the solved shapes); it touches when ``x_i + x_j + delta > 0``.
  Pairs whose gap exceeds the largest possible bulges are skipped; the others
  (at most ``capacity``, else the answer is True) are checked exactly.
  """
  con, slots = problem.con, problem.slots
  n = slots.contact.shape[0]
  pair = problem.pair
  load = jnp.zeros(n, f.dtype).at[con.i].add(jnp.where(con.mask, f, 0.))
  load = load.at[jnp.where(pair, con.j, 0)].add(jnp.where(pair, f, 0.))
  reach = _MAX_BULGE * load
  other = jnp.where(con.is_wall, 0., reach[jnp.where(con.is_wall, 0, con.j)])
  # padding entries of a neighbour list have i == j
  suspect = ~con.mask & (con.i != con.j) & (-con.overlap < reach[con.i] + other)
  count = jnp.sum(suspect)
  (idx,) = jnp.nonzero(suspect, size=capacity, fill_value=0)
  f_pad = jnp.concatenate([f, jnp.zeros(1, f.dtype)])
  directions = slot_directions(con, slots)

  def bulge(b, unit):
    cos = jnp.einsum('skd,sd->sk', directions[b], unit)
    return -jnp.sum(jnp.where(slots.valid[b], green(cos) * f_pad[slots.contact[b]], 0.), axis=1)

  wall = con.is_wall[idx]
  gap_closed = (bulge(con.i[idx], con.direction[idx])
                + jnp.where(wall, 0., bulge(jnp.where(wall, 0, con.j[idx]), -con.direction[idx]))
                + con.overlap[idx])
  return jnp.any((jnp.arange(capacity) < count) & (gap_closed > 0)) | (count > capacity)


def _make(displacement, radii, walls, margin, max_contacts, tol, max_iterations,
          cg_iterations, step_tol, pairs_fn, bounded_slots):
  """Shared core: ``solve_fn(R, neighbor, **kw) -> Solution``, ``energy_fn``."""
  check_radii(radii, np.size(radii))
  radii = jnp.asarray(radii, dtype=float)
  n = radii.shape[0]
  normals, offsets = wall_arrays(walls)
  if tol is None:
    tol = 1e-12 if radii.dtype == jnp.float64 else 1e-5

  def geometry(R, neighbor, **kwargs):
    i, j = pairs_fn(neighbor)
    return contacts_lib.all_contacts(displacement, R, radii, i, j, normals, offsets, margin,
                                     **kwargs)

  def solve_problem(problem, f_init, reuse=None, solve_tol=tol):
    # reuse: [c] where f_init belongs to the same contact (else the guess)
    con = problem.con
    if f_init is None:
      f0 = problem.initial_guess()
    else:
      f0 = jnp.clip(f_init, 0., problem.f_cap)
      if reuse is not None:
        f0 = jnp.where(reuse, f0, problem.initial_guess())
      f0 = jnp.where(con.mask, f0, 0.)
    return _solve(problem, f0, solve_tol, max_iterations, cg_iterations)

  def solve_geometry(con, f_init):
    slots = build_slots(con, n, max_contacts)
    problem = _Problem(con, slots, radii)
    f, residual, it, neg, _ = solve_problem(problem, f_init)
    return problem, slots, f, residual, it, neg

  def solve_fn(R, neighbor=None, f_init=None, **kwargs) -> Solution:
    con = geometry(R, neighbor, **kwargs)
    problem, slots, f, residual, it, neg = solve_geometry(con, f_init)
    x_i, x_j = problem.displacements(f)
    max_residual = jnp.max(jnp.abs(residual))
    converged = max_residual <= tol
    at_limit = jnp.any(con.mask & (f >= problem.f_cap * (1. - 1e-9)))
    edge_force = _touching_beyond_margin(problem, f)
    valid = converged & ~at_limit & ~neg & ~slots.overflow & ~edge_force
    return Solution(con, f, x_i, x_j, residual, problem.bubble_energy(f, n),
                    max_residual, it, converged, at_limit, neg, slots.overflow,
                    edge_force, valid)

  def energy_fn(R, neighbor=None, f_init=None, **kwargs):
    con = geometry(R, neighbor, **kwargs)
    slots = build_slots(jax.lax.stop_gradient(con), n, max_contacts)
    problem = _Problem(con, slots, radii)
    f = solve_problem(problem.stopped(), f_init)[0]
    # envelope theorem: differentiate Phi at the fixed optimal forces
    return -problem.value(jax.lax.stop_gradient(f))

  @jax.jit
  def most_candidates(R, neighbor):
    con = geometry(R, neighbor)
    pair = (con.mask & ~con.is_wall).astype(jnp.int32)
    count = jnp.zeros(n, jnp.int32).at[con.i].add(con.mask.astype(jnp.int32))
    return jnp.max(count.at[jnp.where(con.is_wall, 0, con.j)].add(pair))

  def init_state(R, neighbor=None, grow=None):
    """Warm-start state before the first solve: no contact is known, no
    slot table built, and the first solve is to the full tolerance.

    Called on the host, it sizes the slot table from the data, as jax-md
    sizes a neighbour list: the most candidate contacts of a bubble at ``R``
    plus 4 (all-pairs: at most ``max_contacts``), and at least as many as the
    earlier state ``grow`` had (more, if it overflowed). Under a trace:
    ``max_contacts``.
    """
    i, _ = pairs_fn(neighbor)
    c = i.shape[0] + n * normals.shape[0]
    k = max_contacts
    if not isinstance(R, jax.core.Tracer):
      k = int(most_candidates(R, neighbor)) + 4
      if grow is not None:
        old = grow['slots'].contact.shape[1]
        k = max(k, old + max(4, old // 4) if bool(grow['overflow']) else old)
      if bounded_slots:
        k = min(k, max_contacts)
      k = max(k, 1)
    none = -2 * jnp.ones(c, jnp.int32)
    table = jnp.full((n, k), c, jnp.int32)
    zeros_c = jnp.zeros(c, jnp.int32)
    slots = Slots(table, table < c, jnp.zeros_like(table), zeros_c, zeros_c, jnp.zeros((), bool))
    return {'force': jnp.zeros(c, radii.dtype), 'i': none, 'j': none, 'wall': none,
            'table': jnp.zeros(c, bool), 'slots': slots, 'overflow': jnp.zeros((), bool),
            'force_scale': jnp.zeros((), radii.dtype)}

  def energy_with_state(R, neighbor, state, **kwargs):
    """``(energy, state)``: the energy, its solve started from the forces of
    the previous call (contact by contact, where the same pair is at the same
    index; a rebuilt neighbour list falls back to the single-contact guess).

    The slot table is rebuilt only when the candidate contacts changed. The
    solve stops at the residual ``step_tol * state['force_scale']`` (clipped to
    ``[tol, 1e-3]``): a minimiser stores there the largest net force of its
    last step, so that far from equilibrium a step solves only as accurately
    as its forces need, and near it to the full tolerance."""
    con = geometry(R, neighbor, **kwargs)
    fixed = jax.lax.stop_gradient(con)
    same = (state['i'] == con.i) & (state['j'] == con.j) & (state['wall'] == con.wall)
    k = state['slots'].contact.shape[1]
    # the table holds the contacts within a slightly wider margin: it stays
    # valid (contacts that left it carry zero force) until a candidate
    # outside it appears, instead of being rebuilt whenever one crosses
    scale = jnp.where(con.is_wall, radii[con.i], 0.5 * (radii[con.i] + radii[con.j]))
    near = ((con.i != con.j) | con.is_wall) & (fixed.overlap > -TABLE_MARGIN * margin * scale)
    table = lax.cond(jnp.all(same) & ~jnp.any(fixed.mask & ~state['table']),
                     lambda: (state['slots'], state['table']),
                     lambda: (build_slots(fixed.set(mask=near | fixed.mask), n, k),
                              near | fixed.mask))
    slots, in_table = table
    problem = _Problem(con, slots, radii)
    solve_tol = jnp.clip(step_tol * state['force_scale'], tol, max(tol, 1e-3))
    f = jax.lax.stop_gradient(
        solve_problem(problem.stopped(), state['force'], same, solve_tol)[0])
    new = jax.lax.stop_gradient({'force': f, 'i': con.i, 'j': con.j, 'wall': con.wall,
                                 'table': in_table, 'slots': slots,
                                 'overflow': slots.overflow,
                                 'force_scale': state['force_scale']})
    return -problem.value(f), new

  energy_fn.warm_start = (init_state, energy_with_state)
  return solve_fn, energy_fn


def morse_witten(displacement: Callable, radii, walls: Sequence[Wall] = (),
                 margin: float = 0.2, max_contacts: Optional[int] = None,
                 tol: Optional[float] = None, max_iterations: int = 50,
                 cg_iterations: int = 200, step_tol: float = 1e-3):
  """Morse-Witten energy over all pairs (small systems, no neighbour list).

  Args:
    displacement: jax-md displacement function.
    radii: ``[n]`` bubble radii.
    walls: planar walls, each a contact candidate of every bubble.
    margin: pairs count as candidate contacts while their gap is below
      ``margin`` (R_i + R_j)/2 (walls: ``margin R_i``), so that bulging
      bubbles can touch neighbours their spheres do not reach.
    max_contacts: slots per bubble of ``solve_fn`` (default: all ``n - 1``
      partners + walls); a minimiser state sizes its table from the data.
    tol: residual tolerance (1e-12 in float64, 1e-5 in float32).
    max_iterations: bound on Newton iterations; cg_iterations: on CG per step.
    step_tol: in a minimiser's steps (``warm_start``), each solve stops at the
      residual ``step_tol`` times the largest net force of the last step
      (never below ``tol``): the step's forces are then accurate to about 1 %
      of themselves. 0 solves every step to ``tol``.
  Returns:
    ``(energy_fn, solve_fn)``: ``energy_fn(R, f_init=None, **kwargs)`` is
    sum_i E_i (gamma R0^2); ``solve_fn(R, f_init=None, **kwargs)`` returns the
    :class:`Solution` with every contact force, displacement and validity flag.
    ``energy_fn.warm_start`` is ``(init_state(R, neighbor), energy(R, neighbor,
    state, **kwargs) -> (energy, state))``: the same energy with the contact
    forces carried from call to call (the minimisers use it; see
    :mod:`foam_md.equilibrate`).
  """
  n = len(np.asarray(radii))
  i, j = contacts_lib.all_pairs(n)
  k = max_contacts or max(n - 1 + len(walls), 1)
  solve_fn, energy_fn = _make(displacement, radii, walls, margin, k, tol,
                              max_iterations, cg_iterations, step_tol, lambda _: (i, j),
                              bounded_slots=max_contacts is None)

  def energy(R, f_init=None, **kwargs):
    return energy_fn(R, None, f_init=f_init, **kwargs)
  # (init_state(R, neighbor), energy(R, neighbor, state, **kwargs)) for the
  # minimisers, which carry the contact forces from step to step
  energy.warm_start = energy_fn.warm_start

  def solve(R, f_init=None, **kwargs):
    return solve_fn(R, None, f_init=f_init, **kwargs)
  return energy, solve


def morse_witten_neighbor_list(displacement: Callable, box, radii,
                               walls: Sequence[Wall] = (), margin: float = 0.2,
                               max_contacts: int = 24, tol: Optional[float] = None,
                               max_iterations: int = 50, cg_iterations: int = 200,
                               step_tol: float = 1e-3, dr_threshold: float = 0.2,
                               **neighbor_kwargs):
  """Morse-Witten energy on a jax-md ``OrderedSparse`` neighbour list.

  Arguments as :func:`morse_witten`; ``box``, ``dr_threshold`` and
  ``neighbor_kwargs`` go to ``jax_md.partition.neighbor_list`` with the cutoff
  ``(2 + margin) max(R)``. ``max_contacts`` is the slot capacity of
  ``solve_fn`` (more candidates on a bubble are flagged as ``overflow``); the
  minimisers' states size their own slot tables from the data and grow them.
  Returns:
    ``(neighbor_fn, energy_fn, solve_fn)`` with ``energy_fn(R, neighbor, ...)``
    (and ``energy_fn.warm_start`` as in :func:`morse_witten`)
    and ``solve_fn(R, neighbor, ...)``.
  """
  check_radii(radii, np.size(radii))
  r_max = float(np.max(radii))
  neighbor_kwargs.setdefault('format', partition.OrderedSparse)
  neighbor_fn = partition.neighbor_list(displacement, box, (2. + margin) * r_max,
                                        dr_threshold, **neighbor_kwargs)
  solve_fn, energy_fn = _make(displacement, radii, walls, margin, max_contacts, tol,
                              max_iterations, cg_iterations, step_tol,
                              contacts_lib.neighbor_pairs, bounded_slots=False)
  return neighbor_fn, energy_fn, solve_fn
