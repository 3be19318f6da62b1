"""Run outputs: the trajectory (extended XYZ or GSD), history CSV, results JSON.

A run directory holds its trajectory (``[output] trajectory``: the start, a
frame every ``[output] frame_every`` steps and at each chunk's end, or one per
sweep point), ``history.csv`` (``step,max_force,mean_force,energy`` per step,
energy only where logged) and ``results.json``. The trajectory's extension
picks its format (:func:`trajectory_file`):

``.extxyz``
  positions, per-atom ``radius``, ``forces`` and ``fixed``; frame info
  ``step``, ``energy`` (as calculator result), ``max_force``; readable by
  ``ase.io.read(path, index=':')`` and by OVITO.
``.gsd``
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
  so :func:`read_trajectory` takes the cell from ``log/foam_md/cell``: the
  round trip of positions, radii, cell, step, energy and forces is exact to
  float64 rounding (~1e-16 relative).

Each frame is formatted in memory and appended whole as the run goes, so a
run killed at any moment (even by SIGKILL) leaves a file of whole frames,
every prefix of it readable (see :class:`TrajectoryWriter` for how).
:func:`read_trajectory` reads both formats as ASE ``Atoms``.
``results.json`` is written atomically. Existing outputs are never replaced
unless ``overwrite`` is set.
"""
import csv
import errno
import io
import json
import math
import os
import pickle
import struct
import subprocess
import sys
import weakref
from pathlib import Path
from typing import Optional

import numpy as np
import ase.io
from ase import Atoms
from ase.calculators.singlepoint import SinglePointCalculator

from foam_md.errors import FoamInputError

# what a run writes, and the plots `foam-md plot` adds (a rerun replaces them all)
RUN_FILES = ('results.json', 'history.csv', 'trajectory.extxyz', 'trajectory.gsd', 'sweep.csv',
             'convergence.png', 'structure.png', 'summary.png', 'order.png',
             'stress_strain.png')
# the longest file name (bytes) of Linux's file systems (ext4, xfs, btrfs, tmpfs)
NAME_MAX = 255
# the trajectory formats, by file extension
TRAJECTORY_FORMATS = {'.extxyz': 'extxyz', '.gsd': 'gsd'}
DEFAULT_TRAJECTORY = 'trajectory.extxyz'
# particles/types of a GSD trajectory: typeid 1 marks a fixed bubble
GSD_TYPES = ('free', 'fixed')


def trajectory_file(value) -> Optional[str]:
  """The trajectory's file name for ``[output] trajectory``: ``True`` is
  ``trajectory.extxyz``, ``False`` none, a string a file name in the run
  directory whose extension (``.extxyz`` or ``.gsd``) picks the format.
  A name no file system takes (a NUL character, more than ``NAME_MAX``
  bytes) is refused here; what the run directory's own file system refuses,
  by :func:`prepare_run_dir`."""
  if value is True:
    return DEFAULT_TRAJECTORY
  if value is False:
    return None
  if '\0' in value:
    raise FoamInputError(f'output.trajectory: {value!r} holds a NUL character, which no file '
                         'name can')
  if len(os.fsencode(value)) > NAME_MAX:
    raise FoamInputError(f'output.trajectory: the name is {len(os.fsencode(value))} bytes long; '
                         f'file names have at most {NAME_MAX}')
  name = Path(value)
  if name.name != value or name.name in ('.', '..'):
    raise FoamInputError(f'output.trajectory: {value!r} must be a file name in the run '
                         'directory, without a folder')
  if name.suffix.lower() not in TRAJECTORY_FORMATS or not name.stem:
    raise FoamInputError(f'output.trajectory: {value!r} must end in '
                         f'{" or ".join(TRAJECTORY_FORMATS)} (the extension picks the format)')
  return value


def trajectory_format(path) -> str:
  """``'extxyz'`` or ``'gsd'``: the format of a trajectory file, by its extension."""
  suffix = Path(path).suffix.lower()
  if suffix == '.xyz':
    return 'extxyz'
  if suffix not in TRAJECTORY_FORMATS:
    raise FoamInputError(f'{path}: not a trajectory (.extxyz or .gsd)')
  return TRAJECTORY_FORMATS[suffix]


def prepare_run_dir(path, overwrite=False, files=()) -> Path:
  """Create the run directory; refuse if it holds outputs (``RUN_FILES``
  and the further names in ``files``, e.g. the run's trajectory) and not
  ``overwrite``. What the operating system refuses (a folder below a regular
  file, one it does not let us create or write in, a name its file system
  does not take) is a one-line error naming the path, and the folders this
  call made are removed again: a refused run leaves nothing behind."""
  path = Path(path)
  if '\0' in str(path):
    raise FoamInputError(f'--out {str(path)!r}: holds a NUL character, which no path can')
  if path.exists() and not path.is_dir():
    raise FoamInputError(f'{path}: exists and is not a directory')
  names = dict.fromkeys([*RUN_FILES, *(f for f in files if f)])
  existing = [f for f in names if (path / f).exists()]
  if existing and not overwrite:
    raise FoamInputError(f'{path}: already holds {", ".join(existing)}; '
                         'use --force to overwrite or choose another --out')
  made = []  # the folders this call creates, outermost first
  try:
    for folder in [*reversed(path.parents), path]:
      if folder.exists() and not folder.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, 'is a file, not a folder', str(folder))
      if not folder.is_dir():
        folder.mkdir()
        made.append(folder)
    # what the run will write: every name is created once (and removed), so that
    # a read-only or full file system, or a name it refuses, fails here
    for name in names:
      if name not in existing:
        os.close(os.open(path / name, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644))
        os.unlink(path / name)
  except OSError as error:
    for folder in reversed(made):
      try:
        folder.rmdir()
      except OSError:
        pass  # something else wrote there meanwhile: leave it
    where = error.filename if error.filename is not None else path
    raise FoamInputError(f'{where}: {error.strerror or error} (--out {path})') from None
  for f in existing:
    (path / f).unlink()
  return path


# The process that appends the frames (see TrajectoryWriter): it reads
# length-prefixed frames from stdin, appends each one it received whole (an
# extxyz frame's bytes, or a GSD frame's pickled chunks), and answers '.' once
# it is in the file; at the end of stdin it stops.
_APPENDER = r"""
import os, signal, struct, sys
signal.signal(signal.SIGINT, signal.SIG_IGN)
signal.signal(signal.SIGTERM, signal.SIG_IGN)
path, kind, fsync = sys.argv[1], sys.argv[2], sys.argv[3] == '1'
source, answer = sys.stdin.buffer, sys.stdout.buffer
def take(size):
  data = b''
  while len(data) < size:
    more = source.read(size - len(data))
    if not more:
      return None
    data += more
  return data
if kind == 'gsd':
  import pickle, select, time
  import gsd.hoomd
  # gsd creates its files with mode 0640: made here first, the file gets the
  # umask's mode like every other output (gsd keeps an existing file's mode)
  os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666))
  trajectory = gsd.hoomd.open(path, 'w', precision='double')
  flushed, pending = time.monotonic(), False
  def append(data):
    global pending
    frame = gsd.hoomd.Frame()
    for key, value in pickle.loads(data).items():
      group, name = key.split('/', 1)
      if group == 'log':
        frame.log[name] = value
      else:
        setattr(getattr(frame, group), name, value)
    trajectory.append(frame)
    pending = True
    if fsync:
      flush()
  def flush():
    # gsd writes the frames' chunks, syncs the disk, then adds them to the
    # index (and syncs again): a frame is in the file once it is indexed
    global flushed, pending
    trajectory.flush()
    flushed, pending = time.monotonic(), False
  def idle():
    # a disk sync costs up to tens of ms: flush once a second during a burst
    # of frames, or once no frame came for 0.1 s
    if pending and (time.monotonic() - flushed > 1.
                    or not select.select([source], [], [], 0.1)[0]):
      flush()
else:
  fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
  def append(data):
    frame = memoryview(data)
    while frame:
      frame = frame[os.write(fd, frame):]
    if fsync:
      os.fsync(fd)
  def idle():
    pass
while True:
  idle()
  head = take(8)
  data = None if head is None else take(struct.unpack('<Q', head)[0])
  if data is None:
    break
  append(data)
  answer.write(b'.')
  answer.flush()
if kind == 'gsd':
  trajectory.close()
"""


def _stop(child):
  child.stdin.close()
  child.wait()


def _extxyz_frame(atoms) -> bytes:
  text = io.StringIO()
  ase.io.write(text, atoms, format='extxyz')
  return text.getvalue().encode()


def _gsd_frame(atoms) -> bytes:
  return pickle.dumps(gsd_chunks(atoms), protocol=pickle.HIGHEST_PROTOCOL)


_ENCODERS = {'extxyz': _extxyz_frame, 'gsd': _gsd_frame}


class TrajectoryWriter:
  """Appends frames of a scene to a trajectory file, each whole.

  A frame is formatted in memory and handed to a small process of its own,
  which appends it and confirms before :meth:`write` returns. One write
  system call is not enough: Linux checks for a fatal signal between the
  pages of a write, so a SIGKILL can cut a frame of more than 4 kB. The
  appender outlives a killed run and writes only the frames it received
  whole. Extended XYZ frames reach the operating system, not the disk:
  ``fsync=True`` also waits for the disk (a power cut), at the cost of a
  disk flush a frame. gsd always syncs the disk when it flushes (adds the
  frames to the file's index), so the appender flushes a GSD file once a
  second while frames keep coming, 0.1 s after the last, and at the end
  however the run ends; ``fsync=True`` flushes every frame before
  :meth:`write` returns.

  Args:
    path: ``.extxyz`` or ``.gsd`` file (the extension picks the format; see
      the module docstring), created, or emptied, on the first frame.
    atoms: template ``Atoms`` with ``radius`` and ``fixed`` arrays and the cell.
    fsync: wait for each frame to reach the disk.
  """

  def __init__(self, path, atoms, fsync: bool = False):
    self.path, self.template, self.fsync = Path(path), atoms, fsync
    self.format = trajectory_format(path)
    self.frames = 0
    self._appender = None

  def write(self, step, positions, forces, energy):
    atoms = self.template.copy()
    atoms.positions = np.asarray(positions)
    forces = np.asarray(forces)
    atoms.info.update(step=int(step),
                      max_force=float(np.linalg.norm(forces, axis=1).max(initial=0.)))
    # energy and forces travel as calculator results: ASE reads them back with
    # atoms.get_potential_energy() / get_forces(), OVITO as frame attributes
    atoms.calc = SinglePointCalculator(atoms, energy=float(energy), forces=forces)
    data = _ENCODERS[self.format](atoms)
    if self._appender is None:
      # its own session: a Ctrl-C meant for the run does not reach it
      self._appender = subprocess.Popen(
          [sys.executable, '-c', _APPENDER, str(self.path), self.format,
           '1' if self.fsync else '0'],
          stdin=subprocess.PIPE, stdout=subprocess.PIPE, start_new_session=True)
      self._finished = weakref.finalize(self, _stop, self._appender)
    self._appender.stdin.write(struct.pack('<Q', len(data)) + data)
    self._appender.stdin.flush()
    if self._appender.stdout.read(1) != b'.':
      raise OSError(f'{self.path}: the trajectory could not be written')
    self.frames += 1

  def close(self) -> None:
    """Let the appender finish (it also does when the writer is collected)."""
    if self._appender is not None:
      self._finished()  # a finalizer runs once: not again when the writer is collected

  def write_frames(self, frames) -> None:
    """Append :class:`~foam_md.observers.Frame` records (``step``,
    ``position``, ``force``, ``energy``), e.g. those of a run's report."""
    for frame in frames:
      self.write(frame.step, frame.position, frame.force, frame.energy)


# -- GSD: HOOMD's box and frame ------------------------------------------------

def hoomd_basis(cell):
  """``(Q [3, 3], lattice [3, 3])`` of an ASE cell (rows the lattice
  vectors): ``lattice = cell @ Q`` has HOOMD's form, rows (Lx, 0, 0),
  (xy Ly, Ly, 0), (xz Lz, yz Lz, Lz) with Lx, Ly, Lz > 0, and ``Q`` is
  orthogonal (a rotation, or a reflection for a left-handed cell)."""
  cell = np.asarray(cell, dtype=np.float64)
  q, r = np.linalg.qr(cell.T)  # cell.T = q r: columns of r are the vectors in q's frame
  signs = np.where(np.diag(r) < 0, -1., 1.)
  return q * signs, (signs[:, None] * r).T


def hoomd_box(lattice) -> np.ndarray:
  """HOOMD's ``[Lx, Ly, Lz, xy, xz, yz]`` of a lattice in HOOMD's form."""
  L = np.asarray(lattice)
  return np.array([L[0, 0], L[1, 1], L[2, 2], L[1, 0] / L[1, 1], L[2, 0] / L[2, 2],
                   L[2, 1] / L[2, 2]])


def hoomd_lattice(box) -> np.ndarray:
  """Lattice vectors ``[3, 3]`` (rows) of HOOMD's ``[Lx, Ly, Lz, xy, xz, yz]``."""
  lx, ly, lz, xy, xz, yz = np.asarray(box, dtype=np.float64)
  return np.array([[lx, 0., 0.], [xy * ly, ly, 0.], [xz * lz, yz * lz, lz]])


def in_hoomd_box(positions, cell):
  """Positions ``[n, 3]`` in a periodic ``cell`` (ASE's, rows the lattice
  vectors) as HOOMD places them: ``(box [6], inside [n, 3], image [n, 3],
  Q, origin [3])`` with ``inside = (positions - origin) @ Q - image @
  lattice`` in the box centred on 0 (:func:`hoomd_basis`; ``origin`` the
  cell's centre, ``image`` integers)."""
  cell = np.asarray(cell, dtype=np.float64)
  q, lattice = hoomd_basis(cell)
  origin = 0.5 * cell.sum(axis=0)
  inside = (np.asarray(positions, dtype=np.float64) - origin) @ q
  image = np.floor(inside @ np.linalg.inv(lattice) + 0.5)
  return hoomd_box(lattice), inside - image @ lattice, image, q, origin


def gsd_chunks(atoms) -> dict:
  """The GSD chunks (``'particles/position'``: array, ...) of one frame of
  bubbles: ``Atoms`` with ``radius`` (and ``fixed``) arrays, ``info['step']``
  and a calculator holding energy and forces (see the module docstring)."""
  positions = np.asarray(atoms.positions, dtype=np.float64)
  radii = np.asarray(atoms.arrays['radius'], dtype=np.float64)
  fixed = np.asarray(atoms.arrays.get('fixed', np.zeros(len(atoms), bool)), bool)
  if atoms.pbc.any():
    cell = np.asarray(atoms.cell.array, dtype=np.float64)
    box, inside, image, q, origin = in_hoomd_box(positions, cell)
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


# -- reading trajectories ------------------------------------------------------

def read_trajectory(path, index=slice(None)):
  """Frames of a trajectory (``.extxyz`` or ``.gsd``, by the extension) as
  bubble ``Atoms`` (:mod:`foam_md.bubbles`' convention: ``radius`` and
  ``fixed`` arrays, the cell, pbc all True or all False), with
  ``info['step']``, ``info['energy']`` (gamma R0^2) and ``info['max_force']``
  (gamma R0) and the forces as calculator results where the file has them.

  Args:
    path: the file. A GSD file written by another program (no foam_md logs)
      reads in HOOMD's frame, its box's corner at the origin, periodic.
    index: an int (one frame, returned as ``Atoms``; -1 the last) or a slice
      (a list of ``Atoms``; all frames by default).
  """
  path = Path(path)
  if not path.is_file():
    raise FoamInputError(f'{path}: file missing')
  frames = _read_gsd(path, index) if trajectory_format(path) == 'gsd' else _read_extxyz(path, index)
  for k, atoms in enumerate([frames] if isinstance(frames, Atoms) else frames):
    # a damaged file's NaN would reach plots and meshes as a traceback
    for what, values in (('positions', atoms.positions), ('radius', atoms.arrays['radius']),
                         ('cell', atoms.cell.array)):
      if not np.all(np.isfinite(values)):
        frame = index if isinstance(frames, Atoms) else k
        raise FoamInputError(f'{path}: frame {frame} has non-finite {what}')
  return frames


def _read_extxyz(path, index):
  try:
    frames = ase.io.read(path, index=index, format='extxyz')
  except IndexError:
    raise FoamInputError(f'{path}: no frame {index}') from None
  except Exception as error:  # ase raises many kinds on a malformed file
    raise FoamInputError(f'{path}: not a readable extended-XYZ trajectory ({error})') from None
  for atoms in [frames] if isinstance(frames, Atoms) else frames:
    if 'radius' not in atoms.arrays:
      raise FoamInputError(f"{path}: trajectory frame lacks the per-atom 'radius' array")
    atoms.arrays.setdefault('fixed', np.zeros(len(atoms), dtype=bool))
    atoms.arrays['fixed'] = np.asarray(atoms.arrays['fixed'], dtype=bool)
    if atoms.calc is not None and 'energy' in atoms.calc.results:
      atoms.info['energy'] = float(atoms.calc.results['energy'])
  return frames


def _read_gsd(path, index):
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
    q, lattice = hoomd_basis(cell) if periodic else (np.eye(3), None)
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


def find_trajectory(run_dir) -> Optional[Path]:
  """The trajectory of a run directory: the one its ``results.json``'s config
  names, else its only ``.extxyz`` or ``.gsd`` file; None where it has none."""
  run = Path(run_dir)
  try:
    named = json.loads((run / 'results.json').read_text())['config']['output']['trajectory']
    name = trajectory_file(named)
    if name is not None and (run / name).is_file():
      return run / name
  except (OSError, ValueError, KeyError, TypeError):
    pass  # no usable results.json (e.g. a killed run): look at the files
  found = sorted(f for f in run.iterdir() if f.suffix.lower() in TRAJECTORY_FORMATS and f.is_file())
  if len(found) > 1:
    raise FoamInputError(f'{run}: several trajectories ({", ".join(f.name for f in found)}) '
                         'and no results.json naming one')
  return found[0] if found else None


def write_history(path, history) -> None:
  """``step,max_force,mean_force,energy`` rows of a :class:`History`."""
  with open(path, 'w', newline='') as handle:
    out = csv.writer(handle)
    out.writerow(['step', 'max_force', 'mean_force', 'energy'])
    for s, a, b, e in zip(history.step, history.max_force, history.mean_force, history.energy):
      out.writerow([int(s), repr(float(a)), repr(float(b)), '' if math.isnan(e) else repr(float(e))])


def _plain(value):
  if isinstance(value, dict):
    return {k: _plain(v) for k, v in value.items()}
  if isinstance(value, (list, tuple)):
    return [_plain(v) for v in value]
  if isinstance(value, np.ndarray):
    return _plain(value.tolist())
  if isinstance(value, (np.bool_,)):
    return bool(value)
  if isinstance(value, (np.integer,)):
    return int(value)
  if isinstance(value, (float, np.floating)):
    value = float(value)
    return value if math.isfinite(value) else None
  return value


def write_json(path, data) -> None:
  """Write ``data`` as JSON atomically (temporary file, then rename)."""
  path = Path(path)
  tmp = path.with_suffix(path.suffix + '.tmp')
  tmp.write_text(json.dumps(_plain(data), indent=1))
  os.replace(tmp, path)


def write_sweep(path, parameter, rows) -> None:
  """One CSV row per sweep point: the parameter, convergence and energies."""
  with open(path, 'w', newline='') as handle:
    out = csv.writer(handle)
    out.writerow([parameter, 'converged', 'valid', 'steps', 'max_force', 'energy_total',
                  'energy_contacts', 'energy_external', 'pressure'])
    for r in rows:
      e = r['energy']
      out.writerow([r[parameter], r['converged'], r['valid'], r['steps'], r['max_force'],
                    e['total'], e['contacts'], e['external'], r.get('pressure')])
