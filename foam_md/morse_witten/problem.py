"""The convex problem of the coupled contact solve, for fixed contact geometry.

With ``psi(f; R) = (f^2 / 8 pi) [ln(8 pi R / f) - 1/3]`` the contact equations
of every bubble are the stationarity conditions of

    Phi(f) = sum_i [sum_{c in i} psi(f_c; R_i) + 1/2 sum_{c != c' in i} G_cc' f_c f_c'] - sum_c f_c delta_c,

``dPhi/df_c = -(x_ic + x_jc + delta_c)`` (docs/physics.md). :class:`ContactProblem`
holds the geometry (contacts, slots, the Green's-function table ``G``) and
evaluates Phi, its gradient and Hessian-vector products;
:func:`contact_energy` is ``U = -Phi(f*)`` with exact first and second
derivatives (:func:`optimal_forces` differentiates the solve implicitly).
"""
import functools

import jax
import jax.numpy as jnp
from jax import lax
from jax_md import dataclasses

from foam_md import contacts as contacts_lib
from foam_md import physics
from foam_md.morse_witten.newton import pcg
from foam_md.morse_witten.slots import Slots, slot_directions

green = functools.partial(physics.green, xp=jnp)
green_slope = functools.partial(physics.green_slope, xp=jnp)
psi = functools.partial(physics.psi, xp=jnp)
dpsi = functools.partial(physics.dpsi, xp=jnp)
d2psi = functools.partial(physics.d2psi, xp=jnp)
log_ratio = functools.partial(physics.log_ratio, xp=jnp)
self_energy = functools.partial(physics.self_energy, xp=jnp)
PI = physics.PI


@dataclasses.dataclass
class ContactProblem:
  """Phi of the candidate contacts ``con`` (``[c]``) in the slots ``slots``.

  Attributes:
    con: the candidate contacts; slots: their slot table ``[n, k]``.
    pair: ``[c]`` bubble-pair (not wall) candidates.
    R_i, R_j: ``[c]`` radii of the two bodies (a wall has the bubble's own:
      its contact is capped by it).
    direction: ``[n, k, 3]`` unit vectors from each bubble to its slots.
    G: ``[n, k, k]`` Green's function between the slots of each bubble.
    f_cap: ``[c]`` the force cap just below the convexity bound.
  """
  con: contacts_lib.Contacts
  slots: Slots
  pair: jnp.ndarray
  R_i: jnp.ndarray
  R_j: jnp.ndarray
  direction: jnp.ndarray
  G: jnp.ndarray
  f_cap: jnp.ndarray

  def stopped(self):
    """The same problem under ``stop_gradient`` (for the solve inside a
    differentiated energy: it shares the Green's-function table)."""
    return jax.tree_util.tree_map(jax.lax.stop_gradient, self)

  def at_cap(self, f):
    """``[c]`` candidates whose force reached the convexity cap."""
    return self.con.mask & (f >= self.f_cap * (1. - 1e-9))

  def at_limit(self, f):
    """Whether a force reached the convexity cap (the model past its validity)."""
    return jnp.any(self.at_cap(f))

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

  def value(self, f):
    """Phi at forces ``f`` ``[c]``."""
    per_contact = psi(f, self.R_i) + jnp.where(self.pair, psi(f, self.R_j), 0.) - f * self.con.overlap
    f_pad = jnp.concatenate([f, jnp.zeros(1, f.dtype)])[self.slots.contact]
    coupling = coupling_energy(self.direction, f_pad, self.slots)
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

  def bubble_energy(self, f):
    """E_i per bubble ``[n]`` (eq. 9 of the original study)."""
    n = self.slots.contact.shape[0]
    own = jnp.where(self.con.mask, self_energy(f, self.R_i), 0.)
    e = jnp.zeros(n, f.dtype).at[self.con.i].add(own)
    e = e.at[jnp.where(self.pair, self.con.j, 0)].add(jnp.where(self.pair, self_energy(f, self.R_j), 0.))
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
      logs = log_ratio(f, self.R_i) + jnp.where(self.pair, log_ratio(f, self.R_j), 0.)
      f = 4. * PI * y / jnp.maximum(logs - sides * 5. / 6., 1.)
    return jnp.minimum(f, 0.5 * self.f_cap)

  def initial_guess(self):
    """Forces of the two-bubble single-contact law with half the overlap on
    each side (zero for non-candidates)."""
    delta = jnp.maximum(self.con.overlap, 0.)
    R = jnp.minimum(self.R_i, self.R_j)
    f = delta
    for _ in range(4):
      f = 2. * PI * delta / jnp.maximum(log_ratio(f, R) - 5. / 6., 1.)
    return jnp.where(self.con.mask, jnp.minimum(f, 0.5 * self.f_cap), 0.)


def _couple_green(direction, slots: Slots, slope=False):
  """``[n, k, k]`` blocks of the Green's function (and of its slope in the
  cosine, with ``slope``) from the slot directions ``[n, k, 3]``: the
  cosines of all entries, the function on the couples."""
  n, k, _ = direction.shape
  # written out: XLA's CPU runs a batched product over 3 components at half the speed
  cos = sum(direction[:, :, None, d] * direction[:, None, :, d] for d in range(3))
  cos = cos.reshape(n * k * k)
  cos = jnp.concatenate([cos, jnp.zeros(1, cos.dtype)])[slots.couple_entry]
  unused = slots.couple_entry >= n * k * k

  def block(per_couple):
    return jnp.concatenate([jnp.where(unused, 0., per_couple),
                            jnp.zeros(1, cos.dtype)])[slots.couple_of]
  return (block(green(cos)), block(green_slope(cos))) if slope else block(green(cos))


@jax.custom_jvp
def coupling_energy(direction, f_slot, slots: Slots):
  """``1/2 f.G.f`` of every bubble, for slot directions ``[n, k, 3]`` and
  slot forces ``[n, k]``. Its derivative is written out: the Green's
  function's own would be transposed from the gathers of the couples into
  scatters, which cost XLA's CPU more than the blocks' arithmetic."""
  return 0.5 * jnp.einsum('nk,nkl,nl->', f_slot, _couple_green(direction, slots), f_slot)


@coupling_energy.defjvp
def _coupling_energy_jvp(primals, tangents):
  direction, f_slot, slots = primals
  d_direction, d_f, _ = tangents
  G, slope = _couple_green(direction, slots, slope=True)
  Gf = jnp.einsum('nkl,nl->nk', G, f_slot)
  # d/du_a = sum_b G'(u_a.u_b) f_a f_b u_b; d/df_a = sum_b G_ab f_b
  V = f_slot[..., None] * jnp.einsum('nkl,nld->nkd', slope * f_slot[:, None, :], direction)
  return 0.5 * jnp.sum(f_slot * Gf), jnp.sum(V * d_direction) + jnp.sum(Gf * d_f)


def contact_problem(con: contacts_lib.Contacts, slots: Slots, radii) -> ContactProblem:
  """The :class:`ContactProblem` of contacts ``con`` in ``slots``, radii ``[n]``."""
  pair = con.mask & ~con.is_wall
  R_i = radii[con.i]
  R_j = jnp.where(pair, radii[con.j], R_i)
  direction = slot_directions(con, slots)
  G = _couple_green(direction, slots)
  f_cap = physics.CONVEXITY_LIMIT * (1. - 1e-6) * jnp.minimum(R_i, R_j)
  return ContactProblem(con, slots, pair, R_i, R_j, direction, G, f_cap)


def touching_beyond_margin(problem: ContactProblem, f, capacity: int = 256):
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
  reach = physics.MAX_BULGE * load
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


# relative max-norm residual and iteration bound of the implicit-derivative
# solve H_AA df = -b: the active Hessian psi'' + G is well conditioned (psi''
# grows as f -> 0), so CG reaches round-off in a few tens of iterations
IMPLICIT_TOL = 1e-13
IMPLICIT_ITERATIONS = 500


@jax.custom_jvp
def optimal_forces(problem: ContactProblem, f):
  """The minimiser ``f*`` ``[c]`` of ``problem``'s Phi, given as ``f`` (a
  solve under ``stop_gradient``), with its implicit derivative.

  At the active set ``A`` (``0 < f < f_cap``) stationarity ``Phi_f(f*, r) = 0``
  holds identically in the geometry ``r``, so ``H_AA df_A = -Phi_fr dr``
  (``H = psi'' + G``, symmetric positive definite where the model is valid);
  forces held at a bound (open contacts, capped ones) do not move,
  ``df = 0`` (strict complementarity: an open contact stays open under a small
  change of geometry). The solve is a ``lax.custom_linear_solve``, symmetric,
  so the tangent can be transposed (reverse over this derivative).
  """
  return f


@optimal_forces.defjvp
def _optimal_forces_jvp(primals, tangents):
  problem, f = primals
  dproblem, _ = tangents
  active = problem.con.mask & (f > 0) & ~problem.at_cap(f)
  # -b = the change of the closure residual at fixed forces, Phi_fr dr
  b = jax.jvp(lambda p: p.value_and_grad(f)[1], (problem,), (dproblem,))[1]
  h_diag = jnp.where(active, problem.diag(f), 1.)

  def matvec(v):
    return jnp.where(active, problem.hvp(h_diag, jnp.where(active, v, 0.)), v)

  def solve(matvec, rhs):
    return pcg(matvec, rhs, 1. / h_diag, IMPLICIT_TOL, 0., IMPLICIT_ITERATIONS)[0]
  df = lax.custom_linear_solve(matvec, jnp.where(active, -b, 0.), solve, symmetric=True)
  return f, df


@jax.custom_jvp
def contact_energy(problem: ContactProblem, f):
  """``U = -Phi(f*, r)`` (gamma R0^2) of ``problem`` at its solved forces
  ``f`` ``[c]``, with exact first and second derivatives in the geometry.

  First derivatives (envelope theorem): ``dU = -Phi_r dr``, at fixed ``f*``
  (``Phi_f = 0`` on the active set, ``df* = 0`` off it), the same numbers
  as ``-Phi(stop_gradient(f*), r)`` and no linear solve. Second derivatives
  differentiate that rule, whose ``f*`` carries :func:`optimal_forces`'s
  implicit tangent:

      d2U = -Phi_rr dr dr' - Phi_rf dr f*' dr',   f*'_A = -H_AA^-1 Phi_fr,

  the exact Hessian of the model energy (the terms with ``f*''`` multiply
  ``Phi_f = 0`` and never appear). ``-Phi_rf f*'`` is the softening by the
  forces' rearrangement; ``-Phi(stop_gradient(f*))`` would miss it.
  """
  return -problem.value(f)


@contact_energy.defjvp
def _contact_energy_jvp(primals, tangents):
  problem, f = primals
  dproblem, _ = tangents
  f = optimal_forces(problem, f)
  return jax.jvp(lambda p: -p.value(f), (problem,), (dproblem,))
