"""Planar walls: flat, rigid boundaries that bubbles press against.

A wall is the plane ``n . x = offset`` with unit normal ``n`` pointing into the
allowed region. Bubble ``i`` at distance ``s_i = n . r_i - offset`` from the
plane has the overlap ``delta_iw = R_i - s_i``; the interaction models treat
the wall as a contact like any other (Durian: a spring; Morse-Witten: a facet
with ``x_iw = -delta_iw``). Walls act in real coordinates and are not wrapped
by periodic boundaries.
"""
from typing import Sequence

import msgspec
import numpy as np
import jax.numpy as jnp

from foam_md.errors import FoamInputError
from foam_md.schema import Params, check_nonzero


class Wall(Params, tag='wall', tag_field='kind'):
  """A planar wall. ``normal`` ``[3]`` (normalised on creation) points into the
  allowed region; the plane is ``normal . x = offset`` (length units R0)."""
  normal: tuple[float, float, float]
  offset: float = 0.0

  def __post_init__(self):
    super().__post_init__()
    check_nonzero(f'{self.where}.normal', self.normal)
    n = np.asarray(self.normal, dtype=np.float64)
    msgspec.structs.force_setattr(self, 'normal', tuple(float(x) for x in n / np.linalg.norm(n)))


def wall_arrays(walls: Sequence[Wall]):
  """Normals ``[w, 3]`` and offsets ``[w]`` as jax arrays (``w`` may be 0)."""
  normals = np.array([w.normal for w in walls], dtype=np.float64).reshape(-1, 3)
  offsets = np.array([w.offset for w in walls], dtype=np.float64)
  return jnp.asarray(normals), jnp.asarray(offsets)


def wall_distances(R, normals, offsets):
  """Signed distances ``[n, w]`` of bubble centres from each wall plane."""
  return R @ normals.T - offsets[None, :]


def beyond_walls(positions, walls: Sequence[Wall]) -> list:
  """``[(bubble, wall, signed distance)]`` of the centres ``[n, 3]`` on or
  behind a wall's plane (distance <= 0), bubble by bubble."""
  if not walls:
    return []
  normals, offsets = (np.asarray(a) for a in wall_arrays(walls))
  s = np.asarray(positions) @ normals.T - offsets[None, :]
  return [(int(i), int(w), float(s[i, w])) for i, w in np.argwhere(~(s > 0))]


def check_inside(positions, radii, walls: Sequence[Wall]) -> None:
  """Raise if any bubble centre lies outside a wall (behind its plane)."""
  beyond = beyond_walls(positions, walls)
  if beyond:
    i, w, s = beyond[0]
    normal = ', '.join(f'{x:.6g}' for x in walls[w].normal)
    raise FoamInputError(
        f'bubble {i} starts outside wall {w} (centre {s:.4g} behind the plane '
        f'normal = [{normal}], offset = {walls[w].offset:.6g})')
