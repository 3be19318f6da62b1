"""Run outputs: extended XYZ trajectory, history CSV, results JSON.

A run directory holds ``trajectory.extxyz`` (the start, a frame every
``[output] frame_every`` steps and at each chunk's end, or one per sweep point:
positions, per-atom ``radius``, ``forces`` and ``fixed``; frame info ``step``,
``energy`` (as calculator result), ``max_force``; readable by ``ase.io.read(path, index=':')`` and by
OVITO), ``history.csv`` (``step,max_force,mean_force,energy`` per step, energy
only where logged) and ``results.json``. Each frame is formatted in memory and
appended whole as the run goes, so a run killed at any moment (even by
SIGKILL) leaves a file of whole frames, every prefix of it readable (see
:class:`TrajectoryWriter` for how).
``results.json`` is written atomically. Existing outputs are never replaced
unless ``overwrite`` is set.
"""
import csv
import io
import json
import math
import os
import struct
import subprocess
import sys
import weakref
from pathlib import Path

import numpy as np
import ase.io
from ase.calculators.singlepoint import SinglePointCalculator

from foam_md.errors import FoamInputError

# what a run writes, and the plots `foam-md plot` adds (a rerun replaces them all)
RUN_FILES = ('results.json', 'history.csv', 'trajectory.extxyz', 'sweep.csv',
             'convergence.png', 'structure.png', 'summary.png')


def prepare_run_dir(path, overwrite=False) -> Path:
  """Create the run directory; refuse if it holds outputs and not ``overwrite``."""
  path = Path(path)
  if path.exists() and not path.is_dir():
    raise FoamInputError(f'{path}: exists and is not a directory')
  existing = [f for f in RUN_FILES if (path / f).exists()]
  if existing and not overwrite:
    raise FoamInputError(f'{path}: already holds {", ".join(existing)}; '
                         'use --force to overwrite or choose another --out')
  path.mkdir(parents=True, exist_ok=True)
  for f in existing:
    (path / f).unlink()
  return path


# The process that appends the frames (see TrajectoryWriter): it reads
# length-prefixed frames from stdin, writes each one it received whole, and
# answers '.' once it is in the file; at the end of stdin it stops.
_APPENDER = r"""
import os, signal, struct, sys
signal.signal(signal.SIGINT, signal.SIG_IGN)
signal.signal(signal.SIGTERM, signal.SIG_IGN)
source, answer = sys.stdin.buffer, sys.stdout.buffer
def take(size):
  data = b''
  while len(data) < size:
    more = source.read(size - len(data))
    if not more:
      sys.exit(0)
    data += more
  return data
fd = os.open(sys.argv[1], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
while True:
  frame = memoryview(take(struct.unpack('<Q', take(8))[0]))
  while frame:
    frame = frame[os.write(fd, frame):]
  if sys.argv[2] == '1':
    os.fsync(fd)
  answer.write(b'.')
  answer.flush()
"""


def _stop(child):
  child.stdin.close()
  child.wait()


class TrajectoryWriter:
  """Appends frames of a scene to an extended XYZ file, each whole.

  A frame is formatted in memory and handed to a small process of its own,
  which appends it and confirms before :meth:`write` returns. One write
  system call is not enough: Linux checks for a fatal signal between the
  pages of a write, so a SIGKILL can cut a frame of more than 4 kB. The
  appender outlives a killed run and writes only the frames it received
  whole. Frames reach the operating system, not the disk: ``fsync=True`` also
  waits for the disk (a power cut), at the cost of a disk flush a frame.

  Args:
    path: ``.extxyz`` file (created, or emptied, on the first frame).
    atoms: template ``Atoms`` with ``radius`` and ``fixed`` arrays and the cell.
    fsync: wait for each frame to reach the disk.
  """

  def __init__(self, path, atoms, fsync: bool = False):
    self.path, self.template, self.fsync = Path(path), atoms, fsync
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
    text = io.StringIO()
    ase.io.write(text, atoms, format='extxyz')
    data = text.getvalue().encode()
    if self._appender is None:
      # its own session: a Ctrl-C meant for the run does not reach it
      self._appender = subprocess.Popen(
          [sys.executable, '-c', _APPENDER, str(self.path), '1' if self.fsync else '0'],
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
