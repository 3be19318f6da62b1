"""The exact second derivatives of the Morse-Witten energy as one sparse matrix.

At a solved state ``U(r, e) = -Phi(f*, r, e)``, with ``f*`` the minimiser over
the forces (:mod:`.problem`), ``r`` the positions and ``e`` a strain of the
box (jax-md's ``perturbation = I + sum_s e_s S_s``). On the active set ``A``
(``f > 0``) the stationarity ``Phi_f = 0`` holds identically, so the second
derivatives of ``U`` in ``(r, e)`` are the Schur complement, over ``f_A``, of
the Hessian of the saddle function ``L(f_A, r, e) = -Phi`` (the implicit
function theorem: the numbers of
:func:`~foam_md.morse_witten.problem.optimal_forces`'s implicit derivative,
without an inner solve per product).

``Phi`` depends on the geometry only through the contact vectors, so ``L`` is
a sum of small terms: one per contact (its ``psi`` terms and ``-f delta``: the
force and the two centres) and one per bubble (its Green's-function coupling:
the forces of its contacts, its centre and its partners' centres). Their
Hessians, each a dense ``jax.hessian`` of a few tens of variables, add up to
one sparse matrix over the global variables ``(f [c], r [n, 3], e [s])``
(:func:`joint_hessian`), which :func:`foam_md.mechanics.moduli` factorises.
"""
from typing import Callable

import numpy as np
import jax
import jax.numpy as jnp
from jax import lax
from scipy import sparse

from foam_md.morse_witten.problem import green, psi
from foam_md.morse_witten.slots import build_slots

# bubbles (or contacts) whose local Hessians are computed at once
BATCH = 128


def _unit(dR, valid):
  # an empty slot or padding pair has no vector: a fixed one keeps its
  # derivatives finite (its terms are multiplied by zero)
  dR = jnp.where(valid, dR, jnp.array([1., 0., 0.], dR.dtype))
  d = jnp.linalg.norm(dR, axis=-1)
  return dR / d[..., None], d


def local_hessians(displacement: Callable, radii, R, con, force, basis, k: int, **kwargs):
  """Dense Hessians of the terms of ``L = -Phi`` and their global variables.

  Args:
    displacement: the scene's jax-md displacement (takes ``perturbation``).
    radii: ``[n]``; R: ``[n, 3]`` positions.
    con: the candidate contacts (bubble pairs: walls are not handled).
    force: ``[c]`` the solved forces; contacts with ``f > 0`` are active,
      the others hold ``f = 0`` and add nothing.
    basis: ``[s, 3, 3]`` the strain directions ``S_s``.
    k: slots per bubble, at least the most active contacts of one bubble.
    kwargs: passed to ``displacement``.

  Returns:
    ``(blocks, index)``: ``[(n, 4k + 3 + s, 4k + 3 + s), (c, 7 + s, 7 + s)]``
    Hessians of the bubble and contact terms, and ``[(n, 4k + 3 + s), (c, 7 +
    s)]`` the global variable of each row: ``f_c`` is ``c``, component ``a``
    of bubble ``b``'s centre ``c + 3 b + a``, strain ``s`` is ``c + 3 n + s``,
    ``-1`` a padding row.
  """
  n, c, s = R.shape[0], con.i.shape[0], basis.shape[0]
  live = active(con, force, jnp)
  slots = build_slots(con.set(mask=live), n, k)
  f = jnp.where(live, force, 0.)
  strain = jnp.zeros(s, R.dtype)
  position_index = c + 3 * jnp.arange(n)[:, None] + jnp.arange(3)
  strain_index = c + 3 * n + jnp.arange(s)

  def perturbation(e):
    return jnp.eye(3, dtype=e.dtype) + jnp.einsum('s,sij->ij', e, basis)

  def bubble_term(x, valid):
    fk, Rn, Rp, e = x[:k], x[k:k + 3], x[k + 3:4 * k + 3].reshape(k, 3), x[4 * k + 3:]
    P = perturbation(e)
    dR = jax.vmap(lambda p: displacement(p, Rn, perturbation=P, **kwargs))(Rp)
    u, _ = _unit(dR, valid[:, None])
    use = valid[:, None] & valid[None, :] & ~jnp.eye(k, dtype=bool)
    G = jnp.where(use, green(jnp.where(use, u @ u.T, 0.)), 0.)
    return -0.5 * fk @ G @ fk

  slot = jnp.minimum(slots.contact, c - 1)
  valid = slots.valid
  partner = jnp.where(slots.sign > 0, con.j[slot], con.i[slot])
  x_bubble = jnp.concatenate([jnp.where(valid, f[slot], 0.), R,
                              R[partner].reshape(n, 3 * k), jnp.broadcast_to(strain, (n, s))], 1)
  i_bubble = jnp.concatenate([jnp.where(valid, slot, -1), position_index,
                              jnp.where(valid[..., None], position_index[partner], -1).reshape(n, 3 * k),
                              jnp.broadcast_to(strain_index, (n, s))], 1)
  # in batches: a bubble's Hessian holds [4k + 9, k, k] intermediates, so all
  # n at once would need memory growing as n k^3 (GBs at 1000 bubbles)
  h_bubble = lax.map(lambda a: jax.hessian(bubble_term)(*a), (x_bubble, valid),
                     batch_size=BATCH)

  def contact_term(x, R_i, R_j, on):
    fc, Ri, Rj, e = x[0], x[1:4], x[4:7], x[7:]
    _, d = _unit(displacement(Rj, Ri, perturbation=perturbation(e), **kwargs), on)
    own = psi(fc, R_i) + psi(fc, R_j) - fc * (R_i + R_j - d)
    return -jnp.where(on, own, 0.)

  j = jnp.where(live, con.j, 0)
  x_contact = jnp.concatenate([f[:, None], R[con.i], R[j], jnp.broadcast_to(strain, (c, s))], 1)
  i_contact = jnp.concatenate([
      jnp.where(live, jnp.arange(c), -1)[:, None],
      jnp.where(live[:, None], position_index[con.i], -1),
      jnp.where(live[:, None], position_index[j], -1),
      jnp.broadcast_to(strain_index, (c, s))], 1)
  h_contact = lax.map(lambda a: jax.hessian(contact_term)(*a),
                      (x_contact, radii[con.i], radii[j], live), batch_size=BATCH)
  return (h_bubble, h_contact), (i_bubble, i_contact)


def active(con, force, xp=np):
  """``[c]`` bool: the active contacts, bubble pairs carrying force
  (``f > 0``), whose forces are variables of ``L``; ``xp``: NumPy (host) or
  ``jax.numpy``."""
  return xp.asarray(con.mask) & (xp.asarray(con.wall) < 0) & (xp.asarray(force) > 0)


def most_active(con, force, n: int) -> int:
  """The most active pair contacts (:func:`active`) of one bubble (host)."""
  live = active(con, force)
  count = np.bincount(np.asarray(con.i)[live], minlength=n) + np.bincount(
      np.asarray(con.j)[live], minlength=n)
  return int(count.max(initial=0))


def joint_hessian(blocks, index, size: int) -> sparse.csr_matrix:
  """The sparse ``[size, size]`` Hessian of ``L`` over the global variables:
  the sum of the local ``blocks`` at their ``index`` rows (host)."""
  rows, cols, values = [], [], []
  for h, i in zip(blocks, index):
    h, i = np.asarray(h), np.asarray(i)
    r = np.broadcast_to(i[:, :, None], h.shape)
    q = np.broadcast_to(i[:, None, :], h.shape)
    keep = (r >= 0) & (q >= 0) & (h != 0)
    rows.append(r[keep])
    cols.append(q[keep])
    values.append(h[keep])
  return sparse.coo_matrix((np.concatenate(values), (np.concatenate(rows), np.concatenate(cols))),
                           shape=(size, size)).tocsr()
