"""Free and periodic space for foams, built on ``jax_md.space``.

A :class:`Space` bundles jax-md's ``displacement`` and ``shift`` functions with
the box they were made for. Boxes use ASE's convention: a ``[3, 3]`` cell matrix
whose rows are the lattice vectors (lengths in units of R0). Orthorhombic boxes
use ``space.periodic``; any other cell (hcp, sheared) uses
``space.periodic_general`` in real (not fractional) coordinates, so positions are
always Cartesian.
"""
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
import jax.numpy as jnp
from jax_md import space as jmd_space

from foam_md.errors import FoamInputError


@dataclass(frozen=True)
class Space:
  """Geometry of the simulation region.

  Attributes:
    displacement: jax-md displacement function, ``displacement(Ra, Rb)`` gives
      ``Ra - Rb`` (minimum image when periodic), shape ``[3]``.
    shift: jax-md shift function ``shift(R, dR)`` (wraps into the box when
      periodic).
    box: ``None`` in free space, else the ``[3, 3]`` cell (rows are lattice
      vectors).
    orthorhombic: whether the cell is diagonal.
  """
  displacement: Callable
  shift: Callable
  box: Optional[np.ndarray]
  orthorhombic: bool

  @property
  def periodic(self) -> bool:
    return self.box is not None

  @property
  def volume(self) -> Optional[float]:
    return None if self.box is None else float(abs(np.linalg.det(self.box)))

  @property
  def side(self):
    """Box lengths ``[3]`` for ``jax_md.partition`` (orthorhombic) or the
    jax-md box matrix (columns are lattice vectors) for a general cell."""
    if self.box is None:
      return None
    if self.orthorhombic:
      return jnp.asarray(np.diag(self.box))
    return jnp.asarray(self.box.T)

  def perpendicular_widths(self) -> Optional[np.ndarray]:
    """:func:`perpendicular_widths` of the box (None in free space)."""
    return None if self.box is None else perpendicular_widths(self.box)


def perpendicular_widths(cell) -> np.ndarray:
  """Distances between opposite faces of ``cell`` ``[3, 3]`` (rows) ``[3]``
  (minimum image is exact only for interactions shorter than half of the
  smallest)."""
  a, b, c = np.asarray(cell, dtype=np.float64)
  volume = abs(np.linalg.det(np.stack([a, b, c])))
  return volume / np.array([np.linalg.norm(np.cross(b, c)),
                            np.linalg.norm(np.cross(c, a)),
                            np.linalg.norm(np.cross(a, b))])


# A box exactly twice the interaction range wide is fine (a pair at the
# cutoff exerts no force); this relative tolerance keeps the round-off of a
# computed width from refusing it.
WIDTH_RTOL = 1e-12


def too_thin(cell, cutoff: float) -> Optional[str]:
  """Why a periodic ``cell`` ``[3, 3]`` (rows) is too thin for interactions
  of range ``cutoff`` (its minimum image would miss contacts: a width below
  twice the range), or None."""
  width = float(perpendicular_widths(cell).min())
  if width >= 2. * cutoff * (1. - WIDTH_RTOL):
    return None
  return (f'its narrowest width {width:.10g} is below twice the interaction range '
          f'(2 x {cutoff:.10g} = {2. * cutoff:.10g})')


def free_space() -> Space:
  displacement, shift = jmd_space.free()
  return Space(displacement, shift, None, True)


def periodic_space(box) -> Space:
  """Periodic space for a box given as side lengths ``[3]`` or a cell ``[3, 3]``."""
  box = np.asarray(box, dtype=np.float64)
  if box.shape == (3,):
    box = np.diag(box)
  if box.shape != (3, 3) or not np.all(np.isfinite(box)):
    raise FoamInputError(f'box must be 3 lengths or a 3x3 cell matrix, got {box.tolist()}')
  if abs(np.linalg.det(box)) < 1e-12:
    raise FoamInputError(f'box {box.tolist()} has zero volume')
  orthorhombic = bool(np.allclose(box, np.diag(np.diag(box))))
  if orthorhombic:
    if np.any(np.diag(box) <= 0):
      raise FoamInputError(f'box lengths must be positive, got {np.diag(box).tolist()}')
    displacement, shift = jmd_space.periodic(jnp.asarray(np.diag(box)))
  else:
    displacement, shift = jmd_space.periodic_general(
        jnp.asarray(box.T), fractional_coordinates=False)
  return Space(displacement, shift, box, orthorhombic)


def make_space(box=None) -> Space:
  """Free space for ``box=None``, periodic space otherwise."""
  return free_space() if box is None else periodic_space(box)
