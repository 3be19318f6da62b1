"""The run directory and its tables: ``history.csv``
(``step,max_force,mean_force,energy`` per step, energy only where logged),
``sweep.csv`` (a sweep's points, a strain path's steps), ``flow.csv`` (a
flow's records, :mod:`foam_md.flow`) and ``results.json``
(written atomically), each writer next to its reader. Existing outputs are
never replaced unless ``overwrite`` is set (:func:`prepare_run_dir`).
"""
import csv
import errno
import json
import math
import os
from pathlib import Path

import numpy as np

from foam_md import deform
from foam_md.errors import FoamInputError

# what a run writes, and the plots `foam-md plot` adds (a rerun replaces them all)
RUN_FILES = ('results.json', 'history.csv', 'trajectory.extxyz', 'trajectory.gsd', 'sweep.csv',
             'flow.csv', 'convergence.png', 'structure.png', 'summary.png', 'order.png',
             'stress_strain.png', 'flow_stress.png', 'flow_curve.png', 'flow_moduli.png',
             'flow_velocity.png')


def _make_and_probe(path: Path, names) -> None:
  """Create the folders of ``path`` that are missing and each file ``names``
  once (then remove it), so that a read-only or full file system, or a name
  it refuses, raises its ``OSError`` here; the folders made are removed
  again when it does."""
  made = []  # the folders this call creates, outermost first
  try:
    for folder in [*reversed(path.parents), path]:
      if folder.exists() and not folder.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, 'is a file, not a folder', str(folder))
      if not folder.is_dir():
        try:
          folder.mkdir()
        except FileExistsError:
          if not folder.is_dir():
            raise
          continue  # made meanwhile by another process (a sweep's workers): theirs
        made.append(folder)
    for name in names:
      os.close(os.open(path / name, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644))
      os.unlink(path / name)
  except OSError:
    for folder in reversed(made):
      try:
        folder.rmdir()
      except OSError:
        pass  # something else wrote there meanwhile: leave it
    raise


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
  try:
    _make_and_probe(path, [n for n in names if n not in existing])
  except OSError as error:
    where = error.filename if error.filename is not None else path
    raise FoamInputError(f'{where}: {error.strerror or error} (--out {path})') from None
  for f in existing:
    (path / f).unlink()
  return path


HISTORY_COLUMNS = ('step', 'max_force', 'mean_force', 'energy')


def write_history(path, history) -> None:
  """``step,max_force,mean_force,energy`` rows of a :class:`History`."""
  with open(path, 'w', newline='') as handle:
    out = csv.writer(handle)
    out.writerow(HISTORY_COLUMNS)
    for s, a, b, e in zip(history.step, history.max_force, history.mean_force, history.energy):
      out.writerow([int(s), repr(float(a)), repr(float(b)), '' if math.isnan(e) else repr(float(e))])


def read_history(path) -> dict:
  """Columns of a ``history.csv`` (:func:`write_history`) as float arrays
  ``[rows]``: ``{'step', 'max_force', 'mean_force', 'energy'}``, energy NaN
  on the rows where it was not logged."""
  path = Path(path)
  with open(path, newline='') as stream:
    reader = csv.DictReader(stream)
    missing = set(HISTORY_COLUMNS[:3]) - set(reader.fieldnames or ())
    if missing:
      raise FoamInputError(f'{path}: not a history.csv (missing column {", ".join(sorted(missing))})')
    rows = []
    for line, row in enumerate(reader, start=2):
      try:
        rows.append([float(row[k]) for k in HISTORY_COLUMNS[:3]]
                    + [float(row.get('energy') or 'nan')])
      except (TypeError, ValueError):
        raise FoamInputError(f'{path}, line {line}: not a number') from None
  if not rows:
    raise FoamInputError(f'{path}: no rows')
  return dict(zip(HISTORY_COLUMNS, np.array(rows).T))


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


def write_path(path, points) -> None:
  """``sweep.csv`` of a strain path: one row per step (``strain``, convergence,
  energies, pressure, liquid fraction, :func:`foam_md.deform.path_stress`, the
  rearrangement since the last step (:func:`foam_md.deform.contact_changes`; empty on the
  first) and the 9 stress components ``stress_xx, stress_xy, ...`` row by
  row; a step without a finite stress has them empty)."""
  with open(path, 'w', newline='') as handle:
    out = csv.writer(handle)
    out.writerow(['strain', 'converged', 'valid', 'steps', 'max_force', 'energy_total',
                  'energy_contacts', 'energy_external', 'pressure', 'liquid_fraction',
                  'path_stress', *deform.REARRANGEMENT_KEYS, *deform.STRESS_COLUMNS])
    for p in points:
      e, stress = p['energy'], p['stress']
      out.writerow([p['strain'], p['converged'], p['valid'], p['steps'], p['max_force'],
                    e['total'], e['contacts'], e['external'], p['pressure'], p['liquid_fraction'],
                    p['path_stress'], *('' if p[k] is None else p[k] for k in deform.REARRANGEMENT_KEYS),
                    *(np.ravel(stress) if stress is not None else [''] * 9)])


def write_flow(path, tables, label=None, values=()) -> None:
  """``flow.csv``: one row per record of each flow table (``name -> [m]``
  columns, :meth:`foam_md.flow.FlowResult.table`); a sweep's tables one
  after another, each row led by its swept ``label`` (``rate``) value."""
  with open(path, 'w', newline='') as handle:
    out = csv.writer(handle)
    for index, table in enumerate(tables):
      if index == 0:
        out.writerow(([label] if label else []) + list(table))
      lead = [repr(float(values[index]))] if label else []
      for row in zip(*table.values()):
        out.writerow(lead + [int(x) if np.issubdtype(np.asarray(x).dtype, np.integer)
                             else repr(float(x)) for x in row])


def read_flow(path) -> dict:
  """The columns of a ``flow.csv`` (:func:`write_flow`) as float arrays ``[rows]``."""
  path = Path(path)
  with open(path, newline='') as stream:
    reader = csv.reader(stream)
    header = next(reader, None)
    if not header or 'time' not in header or 'shear_stress' not in header:
      raise FoamInputError(f'{path}: not a flow.csv (no time and shear_stress columns)')
    try:
      rows = [[float(x) for x in row] for row in reader]
    except ValueError:
      raise FoamInputError(f'{path}: not a number in a row') from None
  if not rows:
    raise FoamInputError(f'{path}: no rows')
  return dict(zip(header, np.array(rows).T))
