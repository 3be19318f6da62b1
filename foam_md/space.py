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

from foam_md.cell import Cell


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

  @property
  def cell(self) -> Optional[Cell]:
    """The box as a :class:`~foam_md.cell.Cell` (None in free space)."""
    return None if self.box is None else Cell(self.box)

  def perpendicular_widths(self) -> Optional[np.ndarray]:
    """:meth:`Cell.widths` of the box (None in free space)."""
    return None if self.box is None else self.cell.widths()


def free_space() -> Space:
  displacement, shift = jmd_space.free()
  return Space(displacement, shift, None, True)


def periodic_space(box) -> Space:
  """Periodic space for a box given as side lengths ``[3]`` or a cell ``[3, 3]``."""
  cell = Cell(box)
  box, orthorhombic = cell.matrix, cell.orthorhombic
  if orthorhombic:
    displacement, shift = jmd_space.periodic(jnp.asarray(np.diag(box)))
  else:
    displacement, shift = jmd_space.periodic_general(
        jnp.asarray(box.T), fractional_coordinates=False)
  return Space(displacement, shift, box, orthorhombic)


def make_space(box=None) -> Space:
  """Free space for ``box=None``, periodic space otherwise."""
  return free_space() if box is None else periodic_space(box)
