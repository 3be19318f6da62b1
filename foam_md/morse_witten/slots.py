"""Contacts seen from each bubble: the slot table of the Morse-Witten solve.

Every candidate contact gets a slot in the row of each of its bubbles (walls:
one), so that the Green's-function coupling of a bubble's contacts is a dense
``[n, k, k]`` block per bubble. Integer bookkeeping only, no geometry.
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


