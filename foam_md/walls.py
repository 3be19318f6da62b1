"""Rigid walls that bubbles press against: planes and cylinders.

A wall is a :class:`Boundary`: for bubble centres ``R`` ``[n, 3]`` it gives
the distance ``s_i`` of each centre from the wall surface (positive on the
allowed side) and the unit vector from the centre towards its nearest point
of the surface. Bubble ``i`` overlaps the wall by ``delta_iw = R_i - s_i``;
the interaction models treat the wall as a contact like any other along that
direction (Durian: a spring; Morse-Witten: a facet with ``x_iw = -delta_iw``
on the plane tangent to the wall at the contact point). Walls act in real
coordinates and are not wrapped by periodic boundaries.

- :class:`Wall`: the plane ``n . x = offset``, unit normal ``n`` into the
  allowed region; ``s_i = n . r_i - offset``, direction ``-n``.
- :class:`Cylinder`: the inside of the tube of inner radius ``R_c`` around
  the line ``center + t axis``; ``s_i = R_c - rho_i`` with ``rho_i`` the
  centre's distance from the axis, direction radially outwards.
"""
from typing import Annotated, Sequence

import msgspec
import numpy as np
import jax.numpy as jnp
from msgspec import Meta

from foam_md.cell import Cell
from foam_md.errors import FoamInputError
from foam_md.schema import Params, check_nonzero

Vector = tuple[float, float, float]


def _normalised(struct, name):
  check_nonzero(f'{struct.where}.{name}', getattr(struct, name))
  v = np.asarray(getattr(struct, name), dtype=np.float64)
  msgspec.structs.force_setattr(struct, name, tuple(float(x) for x in v / np.linalg.norm(v)))


class Boundary(Params):
  """Base of the walls (see the module docstring)."""

  def surface(self, R):
    """``(s [n], direction [n, 3])`` of the centres ``R`` ``[n, 3]`` (traced)."""
    raise NotImplementedError

  def describe(self) -> dict:
    """The wall in ``results.json``'s ``walls``."""
    raise NotImplementedError


class Wall(Boundary, tag='wall', tag_field='kind'):
  """A planar wall. ``normal`` ``[3]`` (normalised on creation) points into the
  allowed region; the plane is ``normal . x = offset`` (length units R0)."""
  normal: Vector
  offset: float = 0.0

  def __post_init__(self):
    super().__post_init__()
    _normalised(self, 'normal')

  def surface(self, R):
    normal = jnp.asarray(self.normal, R.dtype)
    return R @ normal - self.offset, jnp.broadcast_to(-normal, R.shape)

  def describe(self) -> dict:
    return {'normal': list(self.normal), 'offset': self.offset}


class Cylinder(Boundary, tag='cylinder', tag_field='kind', kw_only=True):
  """The inside of a cylindrical tube: inner ``radius`` R_c (R0), ``axis``
  ``[3]`` (normalised on creation), ``center`` ``[3]`` a point on the axis. A
  bubble touches it when its centre's distance from the axis plus its radius
  exceeds R_c."""
  radius: Annotated[float, Meta(gt=0)]
  axis: Vector = (0., 0., 1.)
  center: Vector = (0., 0., 0.)

  def __post_init__(self):
    super().__post_init__()
    _normalised(self, 'axis')

  def radial(self, R):
    """``(rho [n], outward unit vector [n, 3])`` of the centres ``R``; a
    centre on the axis gets a fixed direction across it (nothing is NaN,
    and the gradient of ``rho`` stays finite)."""
    axis = jnp.asarray(self.axis, R.dtype)
    d = R - jnp.asarray(self.center, R.dtype)
    perp = d - (d @ axis)[:, None] * axis
    rho2 = jnp.sum(perp ** 2, axis=1)
    on_axis = rho2 == 0.
    rho = jnp.sqrt(jnp.where(on_axis, 1., rho2))
    side = jnp.asarray(across(self.axis), R.dtype)
    unit = jnp.where(on_axis[:, None], side, perp / rho[:, None])
    return jnp.where(on_axis, 0., rho), unit

  def surface(self, R):
    rho, unit = self.radial(R)
    return self.radius - rho, unit

  def describe(self) -> dict:
    return {'kind': 'cylinder', 'radius': self.radius, 'axis': list(self.axis),
            'center': list(self.center)}


def across(axis):
  """A unit vector perpendicular to ``axis`` ``[3]`` (numpy)."""
  axis = np.asarray(axis, float)
  helper = np.eye(3)[np.argmin(np.abs(axis))]
  v = np.cross(axis, helper)
  return v / np.linalg.norm(v)


def wall_surfaces(R, walls: Sequence[Boundary]):
  """Distances ``[n, w]`` of the centres ``R`` ``[n, 3]`` from each wall's
  surface and unit directions ``[n, w, 3]`` towards it (``w`` may be 0)."""
  if not walls:
    return jnp.zeros((R.shape[0], 0), R.dtype), jnp.zeros((R.shape[0], 0, 3), R.dtype)
  s, direction = zip(*(w.surface(R) for w in walls))
  return jnp.stack(s, axis=1), jnp.stack(direction, axis=1)


def wall_distances(R, walls: Sequence[Boundary]):
  """Signed distances ``[n, w]`` of bubble centres from each wall's surface."""
  return wall_surfaces(R, walls)[0]


def beyond_walls(positions, walls: Sequence[Boundary]) -> list:
  """``[(bubble, wall, signed distance)]`` of the centres ``[n, 3]`` on or
  behind a wall's surface (distance <= 0), bubble by bubble."""
  if not walls:
    return []
  s = np.asarray(wall_distances(jnp.asarray(positions, float), walls))
  return [(int(i), int(w), float(s[i, w])) for i, w in np.argwhere(~(s > 0))]


def check_inside(positions, radii, walls: Sequence[Boundary]) -> None:
  """Raise if a cylinder is narrower than a bubble or any bubble centre lies
  outside a wall (behind a plane, farther from a cylinder's axis than R_c)."""
  radii = np.broadcast_to(np.asarray(radii, float), (len(positions),))
  for w, wall in enumerate(walls):
    if isinstance(wall, Cylinder) and wall.radius < radii.max():
      i = int(np.argmax(radii))
      raise FoamInputError(
          f'cylinder {w} (wall {w}) is narrower than bubble {i}: radius {wall.radius:.6g} '
          f'< bubble radius {radii[i]:.6g}')
  beyond = beyond_walls(positions, walls)
  if beyond:
    i, w, s = beyond[0]
    wall = walls[w]
    if isinstance(wall, Cylinder):
      raise FoamInputError(
          f'bubble {i} starts outside cylinder {w} (centre {wall.radius - s:.4g} from the '
          f'axis, radius = {wall.radius:.6g})')
    normal = ', '.join(f'{x:.6g}' for x in wall.normal)
    raise FoamInputError(
        f'bubble {i} starts outside wall {w} (centre {s:.4g} behind the plane '
        f'normal = [{normal}], offset = {wall.offset:.6g})')


def check_box(walls: Sequence[Boundary], box, cutoff: float) -> None:
  """Raise unless every cylinder fits a periodic ``box`` ``[3, 3]`` (rows):
  the box orthorhombic with the axis along one side, the tube inside the
  cell across it (centres are wrapped into the cell; a tube crossing the
  cell's faces would cut through wrapped bubbles) and the cell wider than
  ``2 R_c + cutoff`` across it (no bubble meets a lateral image)."""
  if box is None:
    return
  box = np.asarray(box, float)
  for w, wall in enumerate(walls):
    if not isinstance(wall, Cylinder):
      continue
    sides = np.diag(box)
    along = np.flatnonzero(np.isclose(np.abs(wall.axis), 1., rtol=0, atol=1e-12))
    if not Cell(box).orthorhombic or len(along) != 1:
      raise FoamInputError(
          f'cylinder {w}: in a periodic box the axis must lie along a side of an '
          f'orthorhombic box, got axis = {list(wall.axis)}')
    for k in set(range(3)) - {int(along[0])}:
      low, high = wall.center[k] - wall.radius, wall.center[k] + wall.radius
      if sides[k] < 2. * wall.radius + cutoff:
        raise FoamInputError(
            f'cylinder {w}: the lateral box side {"xyz"[k]} = {sides[k]:.6g} is too narrow '
            f'for radius {wall.radius:.6g}; it needs >= 2 radius + interaction range = '
            f'{2. * wall.radius + cutoff:.6g}')
      if low < 0. or high > sides[k]:
        raise FoamInputError(
            f'cylinder {w}: the tube crosses the box face across {"xyz"[k]} (it spans '
            f'{low:.6g}..{high:.6g}, the box 0..{sides[k]:.6g}); move center')
