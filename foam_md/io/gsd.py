"""GSD trajectory frames (HOOMD's schema), written and read back.

HOOMD's schema (``gsd.hoomd``; HOOMD-blue, OVITO and freud read it), all
floats float64 (``precision='double'``): ``particles/diameter`` = 2 R,
``particles/types`` ``['free', 'fixed']`` with ``particles/typeid`` 1 for
a fixed bubble, ``configuration/step``, and per frame the logs
``log/foam_md/energy`` [1] (gamma R0^2), ``log/foam_md/max_force`` [1]
(gamma R0), ``log/particles/foam_md/force`` [n, 3], ``log/foam_md/cell``
[3, 3] (the ASE cell, rows the lattice vectors; zeros in free space) and
``log/foam_md/origin`` [3]. HOOMD's box is a parallelepiped centred on
the origin with lattice vectors (Lx, 0, 0), (xy Ly, Ly, 0), (xz Lz, yz
Lz, Lz): the file's positions are ``(r - origin) @ Q``, with ``Q`` the
rotation (a reflection too, for a left-handed cell) that brings the cell
into that form and ``origin`` the cell's centre, wrapped into the box with
``particles/image`` counting the lattice vectors taken off. A free-space
scene gets the box that just encloses the bubbles' spheres, centred on
them (``origin``; ``Q`` = 1, images 0); HOOMD-based readers see it as
periodic. ``configuration/box`` is float32 in gsd whatever the precision,
so :func:`foam_md.io.trajectory.read_trajectory` takes the cell from ``log/foam_md/cell``: the
round trip of positions, radii, cell, step, energy and forces is exact to
float64 rounding (~1e-16 relative).
"""
import numpy as np
from ase import Atoms
from ase.calculators.singlepoint import SinglePointCalculator

from foam_md.cell import Cell, hoomd_lattice
from foam_md.errors import FoamInputError

# particles/types of a GSD trajectory: typeid 1 marks a fixed bubble
GSD_TYPES = ('free', 'fixed')


def gsd_chunks(atoms) -> dict:
  """The GSD chunks (``'particles/position'``: array, ...) of one frame of
  bubbles: ``Atoms`` with ``radius`` (and ``fixed``) arrays, ``info['step']``
  and a calculator holding energy and forces (see the module docstring)."""
  positions = np.asarray(atoms.positions, dtype=np.float64)
  radii = np.asarray(atoms.arrays['radius'], dtype=np.float64)
  fixed = np.asarray(atoms.arrays.get('fixed', np.zeros(len(atoms), bool)), bool)
  if atoms.pbc.any():
    cell = np.asarray(atoms.cell.array, dtype=np.float64)
    box, inside, image, q, origin = Cell(cell).in_hoomd_box(positions)
  else:
    # the box that just encloses the spheres, centred on them
    cell, q = np.zeros((3, 3)), np.eye(3)
    lo, hi = (positions - radii[:, None]).min(axis=0), (positions + radii[:, None]).max(axis=0)
    origin, box = 0.5 * (lo + hi), np.concatenate([hi - lo, np.zeros(3)])
    inside, image = positions - origin, np.zeros_like(positions)
  energy, forces = atoms.calc.results['energy'], atoms.calc.results['forces']
  return {
      'configuration/step': int(atoms.info['step']),
      'configuration/box': box,
      'particles/N': len(atoms),
      'particles/types': list(GSD_TYPES),
      'particles/typeid': fixed.astype(np.uint32),
      'particles/position': inside,
      'particles/image': image.astype(np.int32),
      'particles/diameter': 2. * radii,
      'log/foam_md/energy': np.array([energy], dtype=np.float64),
      'log/foam_md/max_force': np.array([atoms.info['max_force']], dtype=np.float64),
      'log/particles/foam_md/force': np.asarray(forces, dtype=np.float64) @ q,
      'log/foam_md/cell': cell,
      'log/foam_md/origin': origin,
  }


def read_gsd(path, index):
  """Frames ``index`` (an int or a slice) of a GSD file as bubble ``Atoms``
  (:func:`foam_md.io.trajectory.read_trajectory`)."""
  import gsd.hoomd  # only where a GSD file is read
  try:
    trajectory = gsd.hoomd.open(str(path), 'r')
  except Exception as error:  # gsd raises RuntimeError, OSError, ... on a bad file
    raise FoamInputError(f'{path}: not a readable GSD trajectory ({error})') from None
  with trajectory:
    n = len(trajectory)
    if isinstance(index, slice):
      return [_gsd_atoms(trajectory, k, path) for k in range(n)[index]]
    if not -n <= index < n:
      raise FoamInputError(f'{path}: no frame {index} ({n} frames)')
    return _gsd_atoms(trajectory, index % n, path)


def _gsd_atoms(trajectory, k, path):
  frame = trajectory[k]
  p = frame.particles
  types = list(p.types)
  fixed = (np.asarray(p.typeid) == types.index('fixed')) if 'fixed' in types else \
      np.zeros(p.N, bool)
  log = frame.log
  if 'foam_md/cell' in log:
    cell, origin = np.asarray(log['foam_md/cell']), np.asarray(log['foam_md/origin'])
    periodic = bool(np.any(cell))
    q, lattice = Cell(cell).hoomd_basis() if periodic else (np.eye(3), None)
  else:  # another program's file: HOOMD's frame, the box's corner at the origin
    lattice = hoomd_lattice(frame.configuration.box)
    cell, q, origin, periodic = lattice, np.eye(3), 0.5 * lattice.sum(axis=0), True
  positions = np.asarray(p.position, dtype=np.float64)
  if periodic:
    positions = positions + np.asarray(p.image, dtype=np.float64) @ lattice
  positions = positions @ q.T + origin
  atoms = Atoms('X' * p.N, positions=positions, cell=cell if periodic else None, pbc=periodic)
  atoms.new_array('radius', 0.5 * np.asarray(p.diameter, dtype=np.float64))
  atoms.new_array('fixed', fixed)
  atoms.info['step'] = int(frame.configuration.step)
  if 'foam_md/energy' in log:
    energy = float(log['foam_md/energy'][0])
    forces = np.asarray(log['particles/foam_md/force'], dtype=np.float64) @ q.T
    atoms.info.update(energy=energy, max_force=float(log['foam_md/max_force'][0]))
    atoms.calc = SinglePointCalculator(atoms, energy=energy, forces=forces)
  return atoms


