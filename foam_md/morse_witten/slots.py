"""Contacts seen from each bubble: the slot table of the Morse-Witten solve.

Every candidate contact gets a slot in the row of each of its bubbles (walls:
one), so that the Green's-function coupling of a bubble's contacts is a dense
``[n, k, k]`` block per bubble. The couples list the entries of those blocks
that join two used slots, each unordered pair once: a row is padded to the
fullest bubble's ``k``, so about a quarter of the block is used, and the
Green's function (a logarithm) is evaluated on the couples only. Integer
bookkeeping only, no geometry.
"""
import jax
import jax.numpy as jnp
from jax_md import dataclasses

from foam_md import contacts as contacts_lib


@dataclasses.dataclass
class Slots:
  """Contacts seen from each bubble (integer bookkeeping, no geometry).

  Attributes:
    contact: ``[n, k]`` contact index per slot (``c`` = empty slot).
    valid: ``[n, k]`` whether the slot is used.
    sign: ``[n, k]`` +1 where the bubble is the contact's ``i``, -1 where ``j``.
    slot_i, slot_j: ``[c]`` the slot of each contact in the rows of ``i``, ``j``.
    couple_entry: ``[e]`` the block entry ``(row, a, b)``, ``a < b``, of each
      couple, as an index into the flattened blocks ``[n k k]`` (``n k k`` =
      no couple).
    couple_of: ``[n, k, k]`` the couple of each block entry (``e`` = none).
    overflow: a bubble had more than ``k`` candidate contacts, or the
      blocks more than ``e`` couples.
  """
  contact: jnp.ndarray
  valid: jnp.ndarray
  sign: jnp.ndarray
  slot_i: jnp.ndarray
  slot_j: jnp.ndarray
  couple_entry: jnp.ndarray
  couple_of: jnp.ndarray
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


def all_couples(n: int, k: int) -> int:
  """The most couples ``n`` rows of ``k`` slots can hold."""
  return max(n * k * (k - 1) // 2, 1)


def _couples(valid, e):
  """``(couple_entry, couple_of, overflow)`` of the used slots ``valid``
  ``[n, k]``, at most ``e`` couples."""
  n, k = valid.shape
  upper = valid[:, :, None] & valid[:, None, :] & jnp.triu(jnp.ones((k, k), bool), 1)
  flat = upper.reshape(-1)
  # a couple's number is its rank among the used upper entries, row by row
  rank = (jnp.cumsum(flat) - 1).reshape(n, k, k).astype(jnp.int32)
  entry = jnp.nonzero(flat, size=e, fill_value=n * k * k)[0].astype(jnp.int32)
  lower, rank_t = jnp.swapaxes(upper, 1, 2), jnp.swapaxes(rank, 1, 2)
  couple_of = jnp.where(upper & (rank < e), rank, jnp.where(lower & (rank_t < e), rank_t, e))
  return entry, couple_of, jnp.sum(flat) > e


def build_slots(con: contacts_lib.Contacts, n: int, k: int, e: int = None) -> Slots:
  """Assign every candidate contact a slot in the rows of its bubble(s), and
  list the couples of each row (at most ``e``; default :func:`all_couples`,
  which never overflows)."""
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
  couple_entry, couple_of, too_many = _couples(table < c, all_couples(n, k) if e is None else e)
  return Slots(table, table < c, signs, slot[:c], slot[c:], couple_entry, couple_of,
               overflow | too_many)


def slot_directions(con: contacts_lib.Contacts, slots: Slots):
  """``[n, k, 3]`` unit vectors from each bubble's centre to its contacts
  (a differentiable gather from the contact directions)."""
  idx = jnp.minimum(slots.contact, con.i.shape[0] - 1)
  return con.direction[idx] * slots.sign[..., None].astype(con.direction.dtype)


