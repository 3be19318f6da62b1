"""A periodic box (a cell): validated once, with what follows from it.

:class:`Cell` owns the rules about a box that the space, the scene, the
deformations, the walls, the pictures and the GSD files share, as ASE's
``ase.cell.Cell``, freud's ``Box`` and HOOMD's ``Box`` own theirs: a valid
cell (finite, three independent rows, positive sides when orthorhombic),
its widths and the rule that they are at least twice the interaction range
(minimum image), one orthorhombic test, its corners, the length along an
axis and HOOMD's form of it. Rows are the lattice vectors (ASE's
convention); lengths in R0.

HOOMD's box is a parallelepiped centred on the origin with lattice vectors
(Lx, 0, 0), (xy Ly, Ly, 0), (xz Lz, yz Lz, Lz): :meth:`Cell.hoomd_basis`
gives the rotation that brings the cell into that form (a QR decomposition
in float64: freud's ``Box.from_matrix`` casts to float32).
"""
import numpy as np

from foam_md.errors import FoamInputError

# relative to the cell's largest entry: off-diagonal entries below it are zero
# (orthorhombic), entries across an axis below it are across it
ZERO = 1e-12


class Cell:
  """A periodic box ``[3, 3]`` (rows), from a scalar (a cube), 3 side lengths
  or a 3x3 matrix; ``where`` names it in error messages."""

  def __init__(self, box, where: str = 'box'):
    matrix = np.asarray(box, dtype=np.float64)
    if matrix.ndim < 2 and matrix.size in (1, 3):
      matrix = np.diag(np.broadcast_to(matrix, (3,)))
    if matrix.shape != (3, 3) or not np.all(np.isfinite(matrix)):
      raise FoamInputError(f'{where}: must be 3 finite side lengths or a 3x3 cell matrix, '
                           f'got {np.asarray(box).tolist()}')
    self.matrix = matrix
    if self.orthorhombic:
      if np.any(np.diag(matrix) <= 0):
        raise FoamInputError(f'{where}: sides must be > 0, got {np.diag(matrix).tolist()}')
      return
    # the volume of the unit rows: independent of the cell's size (no overflow)
    norms = np.linalg.norm(matrix, axis=1)
    if not (np.all(norms > 0) and abs(np.linalg.det(matrix / norms[:, None])) > ZERO):
      raise FoamInputError(f'{where}: the cell {matrix.tolist()} has zero volume (its rows '
                           'must be independent)')

  @property
  def _zero(self) -> float:
    return ZERO * np.abs(self.matrix).max()

  @property
  def orthorhombic(self) -> bool:
    """The rows lie along x, y and z (ASE's ``Cell.orthorhombic``)."""
    return bool(np.all(np.abs(self.matrix - np.diag(np.diag(self.matrix))) <= self._zero))

  @property
  def volume(self) -> float:
    return float(abs(np.linalg.det(self.matrix)))

  def lengths(self) -> np.ndarray:
    """The lattice vectors' lengths ``[3]``."""
    return np.linalg.norm(self.matrix, axis=1)

  def widths(self) -> np.ndarray:
    """Distances between opposite faces ``[3]`` (minimum image is exact only
    for interactions shorter than half of the smallest)."""
    a, b, c = self.matrix
    return self.volume / np.linalg.norm([np.cross(b, c), np.cross(c, a), np.cross(a, b)], axis=1)

  def check_width(self, cutoff: float, where: str = '') -> None:
    """Raise unless every width is at least twice ``cutoff``, the interaction
    range (a bubble would meet two images of another)."""
    width = self.widths().min()
    if width < 2. * cutoff:
      raise FoamInputError(f'{where}{": " if where else ""}box too small: its narrowest width '
                           f'{width:.4g} is below twice the interaction range {cutoff:.4g}; '
                           'repeat the cell')

  def corners(self) -> np.ndarray:
    """The 8 corners ``[8, 3]`` of the cell from the origin, in the order
    ``(i, j, k)`` of ``i a + j b + k c`` over ``{0, 1}^3``."""
    grid = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float)
    return grid @ self.matrix

  def axial_length(self, axis: int, where: str = 'box') -> float:
    """The length along ``axis`` of its one lattice vector along it; the
    other two must lie across it (as in an orthorhombic box)."""
    along = np.flatnonzero(np.abs(self.matrix[:, axis]) > self._zero)
    if len(along) != 1 or np.any(np.abs(np.delete(self.matrix[along[0]], axis)) > self._zero):
      raise FoamInputError(f'{where}: the axial mode needs one cell vector along the axis and '
                           'the other two across it (an orthorhombic box)')
    return float(abs(self.matrix[along[0], axis]))

  def hoomd_basis(self):
    """``(Q [3, 3], lattice [3, 3])``: ``lattice = matrix @ Q`` has HOOMD's
    form, rows (Lx, 0, 0), (xy Ly, Ly, 0), (xz Lz, yz Lz, Lz) with Lx, Ly,
    Lz > 0, and ``Q`` is orthogonal (a rotation, or a reflection for a
    left-handed cell)."""
    q, r = np.linalg.qr(self.matrix.T)  # cell.T = q r: columns of r are the vectors in q's frame
    signs = np.where(np.diag(r) < 0, -1., 1.)
    return q * signs, (signs[:, None] * r).T

  def in_hoomd_box(self, positions):
    """Positions ``[n, 3]`` as HOOMD places them: ``(box [6], inside [n, 3],
    image [n, 3], Q, origin [3])`` with ``inside = (positions - origin) @ Q
    - image @ lattice`` in the box centred on 0 (:meth:`hoomd_basis`;
    ``origin`` the cell's centre, ``image`` integers)."""
    q, lattice = self.hoomd_basis()
    origin = 0.5 * self.matrix.sum(axis=0)
    inside = (np.asarray(positions, dtype=np.float64) - origin) @ q
    image = np.floor(inside @ np.linalg.inv(lattice) + 0.5)
    return hoomd_box(lattice), inside - image @ lattice, image, q, origin


def hoomd_box(lattice) -> np.ndarray:
  """HOOMD's ``[Lx, Ly, Lz, xy, xz, yz]`` of a lattice in HOOMD's form."""
  L = np.asarray(lattice)
  return np.array([L[0, 0], L[1, 1], L[2, 2], L[1, 0] / L[1, 1], L[2, 0] / L[2, 2],
                   L[2, 1] / L[2, 2]])


def hoomd_lattice(box) -> np.ndarray:
  """Lattice vectors ``[3, 3]`` (rows) of HOOMD's ``[Lx, Ly, Lz, xy, xz, yz]``."""
  lx, ly, lz, xy, xz, yz = np.asarray(box, dtype=np.float64)
  return np.array([[lx, 0., 0.], [xy * ly, ly, 0.], [xz * lz, yz * lz, lz]])
