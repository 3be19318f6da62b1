"""The run directory and its tables: ``history.csv``
(``step,max_force,mean_force,energy`` per step, energy only where logged),
``sweep.csv`` (a sweep's points, a strain path's steps) and ``results.json``
(written atomically), each writer next to its reader. Existing outputs are
never replaced unless ``overwrite`` is set (:func:`prepare_run_dir`).
"""
import csv
import json
import math
import os
from pathlib import Path

import numpy as np

from foam_md import deform
from foam_md.errors import FoamInputError

# what a run writes, and the plots `foam-md plot` adds (a rerun replaces them all)
RUN_FILES = ('results.json', 'history.csv', 'trajectory.extxyz', 'trajectory.gsd', 'sweep.csv',
             'convergence.png', 'structure.png', 'summary.png', 'order.png',
             'stress_strain.png')

def prepare_run_dir(path, overwrite=False, files=()) -> Path:
  """Create the run directory; refuse if it holds outputs (``RUN_FILES``
  and the further names in ``files``, e.g. the run's trajectory) and not
  ``overwrite``."""
  path = Path(path)
  if path.exists() and not path.is_dir():
    raise FoamInputError(f'{path}: exists and is not a directory')
  names = dict.fromkeys([*RUN_FILES, *(f for f in files if f)])
  existing = [f for f in names if (path / f).exists()]
  if existing and not overwrite:
    raise FoamInputError(f'{path}: already holds {", ".join(existing)}; '
                         'use --force to overwrite or choose another --out')
  path.mkdir(parents=True, exist_ok=True)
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
