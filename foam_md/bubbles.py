"""Bubbles as ASE ``Atoms``: the convention every part of foam_md shares.

Every bubble is an atom with the chemical symbol ``'X'`` (ASE's dummy element,
atomic number 0; it survives an extxyz write/read unchanged) and its radius in
the per-atom float64 array ``atoms.arrays['radius']`` (shape ``[n]``, units of
R0 = 1). Free-space structures have no cell and ``pbc`` all False; periodic ones
have ``pbc`` all True and the cell matrix in ASE's convention: its rows are the
lattice vectors. Optionally a bool per-atom array ``'fixed'`` marks bubbles that
a cage holds in place.

This module converts between that convention and arrays (``from_arrays``,
``to_arrays``, ``read_structure``), validates bubble arrays (``check_radii``,
``check_bubbles``) and measures a structure (``outer_mask``,
``liquid_fraction``). It uses only numpy and ASE, so it can be imported without
JAX.
"""
from pathlib import Path

import ase.io
import numpy as np
from ase import Atoms
from ase.constraints import FixAtoms

from foam_md.cell import Cell
from foam_md.errors import FoamInputError

SYMBOL = 'X'
# A neighbour within this factor of the closest centre distance counts as a
# contact in ``outer_mask``; loose enough for round-off, tight enough to
# exclude the sqrt(2) d second shell of fcc and hcp.
_CONTACT_FACTOR = 1.05


def check_radii(radii, n):
  """Validated float64 copy of radii [n] > 0; a scalar is used for all n."""
  radii = np.asarray(radii, dtype=np.float64)
  if radii.ndim == 0:
    radii = np.full(n, float(radii))
  elif radii.shape != (n,):
    raise FoamInputError(
        f'radii must have shape [{n}] to match {n} positions, '
        f'got {list(radii.shape)}')
  else:
    radii = radii.copy()
  bad = np.flatnonzero(~(np.isfinite(radii) & (radii > 0.0)))
  if bad.size:
    raise FoamInputError(
        f'bubble {bad[0]} has radius {radii[bad[0]]}; '
        'radii must be positive and finite')
  return radii


def check_bubbles(positions, radii):
  """Validated float64 copies: positions [n, 3] finite, radii [n] > 0."""
  positions = np.array(positions, dtype=np.float64)
  if positions.ndim != 2 or positions.shape[1] != 3:
    raise FoamInputError(
        f'positions must have shape [n, 3], got {list(positions.shape)}')
  bad = np.flatnonzero(~np.all(np.isfinite(positions), axis=1))
  if bad.size:
    raise FoamInputError(
        f'bubble {bad[0]} has a non-finite position {positions[bad[0]].tolist()}')
  return positions, check_radii(radii, len(positions))


def _box_matrix(box):
  """[3, 3] cell matrix (rows are lattice vectors) from a scalar, [3] or [3, 3]."""
  # a scalar is a cube, a [3] vector an orthorhombic box: jax-md's
  # space.periodic accepts both, so callers may pass its box unchanged
  return Cell(box).matrix


def from_arrays(positions, radii, box=None, fixed=None):
  """Build bubble ``Atoms`` from arrays.

  Args:
    positions: [n, 3] centres (units of R0), finite.
    radii: [n] radii, positive (a scalar is used for every bubble).
    box: None for free space; otherwise the periodic cell as a [3, 3] matrix
      whose rows are lattice vectors (ASE convention), a [3] vector of
      orthorhombic sides or a scalar cube side.
    fixed: optional [n] bool, True for bubbles held in place. Stored as the
      per-atom array ``'fixed'`` and as an ``ase.constraints.FixAtoms``.

  Returns:
    ``Atoms`` of symbol 'X' with ``arrays['radius']`` float64 [n]; pbc all True
    with the given cell, or all False without a cell when ``box`` is None.
  """
  positions, radii = check_bubbles(positions, radii)
  if box is None:
    atoms = Atoms(SYMBOL * len(positions), positions=positions, pbc=False)
  else:
    atoms = Atoms(SYMBOL * len(positions), positions=positions,
                  cell=_box_matrix(box), pbc=True)
  atoms.new_array('radius', radii)
  if fixed is not None:
    fixed = np.asarray(fixed)
    if fixed.shape != (len(atoms),) or fixed.dtype != bool:
      raise FoamInputError(
          f'fixed must be a bool array of shape [{len(atoms)}], '
          f'got {fixed.dtype} {list(fixed.shape)}')
    atoms.new_array('fixed', fixed.copy())
    atoms.set_constraint(FixAtoms(mask=fixed))
  return atoms


def to_arrays(atoms):
  """Arrays of a bubble ``Atoms``, validated.

  Args:
    atoms: ``Atoms`` with pbc all False (free space) or all True (periodic). A
      missing ``arrays['radius']`` means radius 1.0 for every bubble.

  Returns:
    ``(positions, radii, box)``: positions [n, 3] float64, radii [n] float64 and
    box None in free space, else the [3, 3] cell matrix with lattice vectors as
    rows (ASE convention; jax-md's ``periodic_general`` wants the transpose).
  """
  pbc = np.asarray(atoms.pbc)
  if pbc.any() and not pbc.all():
    raise FoamInputError(
        f'mixed periodicity pbc={pbc.tolist()} is not supported; '
        'use all True or all False')
  radii = atoms.arrays.get('radius', np.ones(len(atoms)))
  positions, radii = check_bubbles(atoms.positions, radii)
  box = _box_matrix(atoms.cell[:]) if pbc.all() else None
  return positions, radii, box


def read_structure(path, index=-1):
  """Read bubbles from any file ASE reads (extxyz keeps radii and the cell).

  Args:
    path: file name.
    index: which frame of a trajectory; one frame (an int or an ASE index
      string that selects one frame).

  Returns:
    ``Atoms`` with ``arrays['radius']`` float64 [n]; a file without a 'radius'
    column gives every bubble radius 1.0.
  """
  path = Path(path)
  if not path.is_file():
    raise FoamInputError(f'structure file {path} not found')
  try:
    atoms = ase.io.read(path, index=index)
  # ase.io raises format-specific types (XYZError, UnknownFileTypeError,
  # ValueError, IndexError, ...); each one means this file is unusable.
  except IndexError:
    raise FoamInputError(f'cannot read structure file {path}: frame index {index!r} is out of '
                         'range') from None
  except Exception as error:
    raise FoamInputError(f'cannot read structure file {path}: {error}') from error
  if isinstance(atoms, list):
    raise FoamInputError(
        f'index {index!r} selects {len(atoms)} frames of {path}; select one')
  if len(atoms) == 0:
    raise FoamInputError(f'structure file {path} contains no bubble positions')
  try:
    _, radii, _ = to_arrays(atoms)
  except FoamInputError as error:
    raise FoamInputError(f'{path}: {error}') from error
  atoms.arrays['radius'] = radii
  return atoms


def outer_mask(positions, radii=None):
  """Bubbles on the outside of a free-space cluster.

  Two bubbles are in contact when their centre distance is within 1.05 times the
  smallest centre distance in the cluster (with ``radii``, the distances are
  first divided by R_i + R_j, so contacts of unequal bubbles count alike). A
  bubble is inner when its number of contacts equals the largest number in the
  cluster (12 for fcc or hcp) and some bubble has fewer; every other bubble is
  outer. So the 13-bubble cell has only bubble 0 inner, while a pair, a single
  bubble or an empty shell are all outer. Cost O(n^2) time and memory.

  Args:
    positions: [n, 3] centres.
    radii: optional [n] radii.

  Returns:
    bool [n], True for outer bubbles.
  """
  positions, sizes = check_bubbles(positions, 1.0 if radii is None else radii)
  n = len(positions)
  if n < 2:
    return np.ones(n, dtype=bool)
  distance = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
  if radii is not None:
    distance /= sizes[:, None] + sizes[None]
  np.fill_diagonal(distance, np.inf)
  contacts = np.sum(distance <= _CONTACT_FACTOR * distance.min(), axis=1)
  if contacts.min() == contacts.max():
    return np.ones(n, dtype=bool)
  return contacts < contacts.max()


def liquid_fraction(radii, box):
  """Liquid fraction ``1 - sum_i (4/3) pi R_i^3 / |det box|`` of a periodic region.

  Args:
    radii: [n] radii (units of R0).
    box: [3, 3] cell matrix (rows are lattice vectors), a [3] vector of
      orthorhombic sides or a scalar cube side. None raises: a free-space
      cluster has no region to take a fraction of.

  Returns:
    float; negative when the bubbles' total volume exceeds the box.
  """
  if box is None:
    raise FoamInputError('liquid fraction needs a periodic box, got box=None')
  radii = check_radii(radii, np.size(radii))
  volume = abs(np.linalg.det(_box_matrix(box)))
  return float(1.0 - np.sum(4.0 / 3.0 * np.pi * radii**3) / volume)
