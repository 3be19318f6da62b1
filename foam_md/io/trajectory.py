"""Trajectories: extended XYZ or GSD, appended frame by frame, read back.

A run's trajectory (``[output] trajectory``) holds the start, a frame every
``[output] frame_every`` steps and at each chunk's end, or one per sweep
point; its extension picks its format (:func:`trajectory_file`):

``.extxyz``
  positions, per-atom ``radius``, ``forces`` and ``fixed``; frame info
  ``step``, ``energy`` (as calculator result), ``max_force``; readable by
  ``ase.io.read(path, index=':')`` and by OVITO.
``.gsd``
  HOOMD's schema (:mod:`foam_md.io.gsd`).

Each frame is formatted in memory and appended whole as the run goes, so a
run killed at any moment (even by SIGKILL) leaves a file of whole frames,
every prefix of it readable (see :class:`TrajectoryWriter` for how).
:func:`read_trajectory` reads both formats as ASE ``Atoms``.
"""
import contextlib
import io
import json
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
from foam_md.io import gsd

# the trajectory formats a run writes, by file extension; read, also .xyz
TRAJECTORY_FORMATS = {'.extxyz': 'extxyz', '.gsd': 'gsd'}
READ_FORMATS = {**TRAJECTORY_FORMATS, '.xyz': 'extxyz'}
DEFAULT_TRAJECTORY = 'trajectory.extxyz'

def trajectory_file(value) -> Optional[str]:
  """The trajectory's file name for ``[output] trajectory``: ``True`` is
  ``trajectory.extxyz``, ``False`` none, a string a file name in the run
  directory whose extension (``.extxyz`` or ``.gsd``) picks the format."""
  if value is True:
    return DEFAULT_TRAJECTORY
  if value is False:
    return None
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
  if suffix not in READ_FORMATS:
    raise FoamInputError(f'{path}: not a trajectory (.extxyz or .gsd)')
  return READ_FORMATS[suffix]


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
  return pickle.dumps(gsd.gsd_chunks(atoms), protocol=pickle.HIGHEST_PROTOCOL)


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

  def __init__(self, path, atoms=None, fsync: bool = False):
    self.path, self.template, self.fsync = Path(path), atoms, fsync
    self.format = trajectory_format(path)
    self.frames = 0
    self._appender = None

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()
    return False

  def write(self, step, positions, forces, energy, template=None):
    """Append a frame of the bubbles of ``template`` (default :attr:`template`;
    ``Atoms`` with ``radius``, ``fixed`` and the cell) at ``positions``
    ``[n, 3]`` with net ``forces`` ``[n, 3]`` and ``energy``, after ``step``."""
    if template is not None:
      self.template = template
    atoms = self.template.copy()
    atoms.positions = np.asarray(positions)
    forces = np.asarray(forces)
    atoms.info.update(step=int(step),
                      max_force=float(np.linalg.norm(forces, axis=1).max(initial=0.)))
    # energy and forces travel as calculator results: ASE reads them back with
    # atoms.get_potential_energy() / get_forces(), OVITO as frame attributes
    atoms.calc = SinglePointCalculator(atoms, energy=float(energy), forces=forces)
    self.write_encoded(_ENCODERS[self.format](atoms))

  def write_encoded(self, data: bytes) -> None:
    """Append one frame already encoded in the writer's format (an extended-XYZ
    frame's bytes as another file holds them, e.g. a Dask point's)."""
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
  if trajectory_format(path) == 'gsd':
    return gsd.read_gsd(path, index)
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


def writer(run_dir, name: Optional[str]):
  """The trajectory writer of a run into ``run_dir / name`` (a context
  manager that closes it however the run ends), or None for no ``name``."""
  return contextlib.nullcontext() if name is None else TrajectoryWriter(Path(run_dir) / name)


