"""A sweep's points as independent tasks on Dask (``dask.distributed``).

    foam-md run sweep.toml --workers 4                  # a local cluster of 4 processes
    foam-md run sweep.toml --scheduler tcp://host:8786  # an existing cluster

Point ``i`` of a ``[sweep]`` runs the config of that point alone
(:meth:`foam_md.app.config.Config.point`: a sweep of its one value) as a run of
its own, :func:`foam_md.app.runner.run_config` in a worker process, into
``points/NNN/`` of the run directory (``results.json``, ``history.csv``,
``sweep.csv``, its trajectory frame). The sweep's ``results.json``,
``sweep.csv``, ``history.csv`` (its last point's) and trajectory (a frame per
point) are then assembled from the points, with the same numbers as the
serial run (:func:`foam_md.app.runner.run_sweep`) of the whole config.

A point is complete when its ``results.json`` (written last, atomically, by
``run_config``) records the point's config unchanged, no error and no
interruption; a rerun into the same run directory (``--force`` where the
sweep's own ``results.json`` is there) skips complete points. A point that
raises, or whose worker process dies (a crash, the out-of-memory killer),
is reported as failed (``error`` in its ``points/NNN/results.json``, in the
sweep's ``results.json`` and its summary line; exit status 1) and the others
go on. The workers must see the run directory (one machine, or a shared file
system on a cluster).

JAX runs in processes, not threads: a worker is a process with one thread,
and each task sets float64 or float32 for its process as ``foam-md run``
does. A local cluster is started with ``worker-saturation`` 1 (a worker holds
only the point it runs) and ``allowed-failures`` 0 (a point whose worker
died is failed at once, not retried on another; the rerun retries it): then
a dying worker takes only its own point with it. Give an existing
cluster's scheduler the same two settings for the same guarantee.
"""
import json
import logging
import sys
import time
import traceback
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Optional

import msgspec
import numpy as np

from foam_md import bubbles

from foam_md.io import outputs
from foam_md.app.config import Config
from foam_md.equilibrate import History
from foam_md.errors import FoamInputError

POINTS = 'points'
# a local cluster's scheduler settings (see the module docstring)
SCHEDULER_SETTINGS = {'distributed.scheduler.worker-saturation': 1.0,
                      'distributed.scheduler.allowed-failures': 0}


def check(cfg: Config) -> None:
  """Refuse a config that cannot run as Dask tasks (before anything is written)."""
  if cfg.sweep.parameter is None:
    raise FoamInputError('--workers/--scheduler: the config has no [sweep] to spread over workers')
  if cfg.sweep.batch:
    raise FoamInputError('sweep.batch: a batched sweep runs in one process; '
                         'drop batch or --workers/--scheduler')


@contextmanager
def connect(workers: Optional[int] = None, scheduler: Optional[str] = None):
  """A ``distributed.Client`` of a new local cluster of ``workers`` processes
  (one thread each), or of the cluster at ``scheduler``; closed on exit."""
  import dask
  import distributed
  if scheduler is not None:
    with distributed.Client(scheduler) as client:
      yield client
    return
  if workers is None or workers < 1:
    raise FoamInputError(f'--workers: must be >= 1, got {workers}')
  with dask.config.set(SCHEDULER_SETTINGS):
    # silence_logs: a point's failure is reported by the sweep, not by the nanny's warnings
    with distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                  dashboard_address=None, silence_logs=logging.ERROR) as cluster:
      with distributed.Client(cluster) as client:
        yield client


def point_dir(out: Path, index: int) -> Path:
  """The run directory of point ``index``: ``points/NNN``."""
  return Path(out) / POINTS / f'{index:03d}'


def _config_record(cfg: Config):
  """``cfg`` as ``results.json`` records it (``config``), to compare with one read back."""
  return json.loads(json.dumps(msgspec.to_builtins(cfg)))


def read_point(out: Path, cfg: Config, index: int) -> Optional[dict]:
  """The results of point ``index`` of ``cfg`` if it is complete (see the
  module docstring), else None."""
  path = point_dir(out, index) / 'results.json'
  try:
    results = json.loads(path.read_text())
  except (OSError, ValueError):
    return None
  if (results.get('error') is not None or results.get('interrupted', True)
      or results.get('config') != _config_record(cfg.point(index))):
    return None
  return results


def run_point(cfg: Config, index: int, out: Path, config_path=None,
              compilation_cache: bool = False) -> str:
  """Run point ``index`` of ``cfg`` into :func:`point_dir` (in a worker
  process) unless it is complete. Returns ``'done'``, ``'skipped'`` or the
  error's line; an error is also written to the point's ``results.json``."""
  if read_point(out, cfg, index) is not None:
    return 'skipped'
  import jax
  from foam_md.app import cli, runner
  jax.config.update('jax_enable_x64', not cfg.equilibrate.float32)
  if compilation_cache:
    cli.enable_compilation_cache()
  point = cfg.point(index)
  try:
    runner.run_config(point, point_dir(out, index), overwrite=True, log=lambda line: None,
                      config_path=config_path)
  except Exception as error:  # a point's failure is its own: reported, the sweep goes on
    line = f'{type(error).__name__}: {error}'
    point_dir(out, index).mkdir(parents=True, exist_ok=True)
    outputs.write_json(point_dir(out, index) / 'results.json',
                       {'error': line, 'traceback': traceback.format_exc(),
                        'config': msgspec.to_builtins(point)})
    return line
  return 'done'


def _error(status: Optional[str]) -> str:
  """Why a point is not complete, from what its task returned (None: not run)."""
  if status is None:
    return 'not run (interrupted)'
  if status in ('done', 'skipped'):  # its results changed under it
    return 'its results.json is missing or incomplete'
  return status


def _read_history(path: Path) -> History:
  """A ``history.csv`` (:func:`foam_md.io.outputs.write_history`) read back."""
  table = np.genfromtxt(path, delimiter=',', skip_header=1, ndmin=2).reshape(-1, 4)
  return History(table[:, 0].astype(int), table[:, 1], table[:, 2], table[:, 3])


def _progress(total: int):
  from tqdm import tqdm
  return tqdm(total=total, unit='point', desc='sweep', disable=not sys.stderr.isatty())


def run_sweep(cfg: Config, out: Path, client, log: Callable = print, config_path=None,
              interrupt=None, compilation_cache: bool = False):
  """Run the points of ``cfg``'s sweep as tasks of ``client`` and assemble
  the sweep's outputs in ``out`` (see the module docstring). ``interrupt``
  (:class:`foam_md.app.runner.Interrupt`) stops waiting for the points left
  (complete ones stay for a rerun). Returns ``(results, history of the last
  point, timings)`` as :func:`foam_md.app.runner.run_sweep` does."""
  import distributed
  from foam_md.app.runner import SWEEP_KEYS, summary_line
  t = time.perf_counter()
  parameter, values = cfg.sweep.parameter, cfg.sweep.values
  futures = {client.submit(run_point, cfg, i, out, config_path, compilation_cache,
                           key=f'foam-md-point-{i}-{time.time_ns()}', pure=False): i
             for i in range(len(values))}
  status, pending, bar = {}, set(futures), _progress(len(values))
  while pending and not (interrupt is not None and interrupt.reason):
    try:
      done, pending = distributed.wait(pending, timeout=1, return_when='FIRST_COMPLETED')
    except distributed.TimeoutError:
      continue
    for future in done:
      index = futures[future]
      if future.status == 'finished':
        status[index] = future.result()
      else:
        error = future.exception()
        status[index] = (f'the worker process running it died ({error!r})'
                         if isinstance(error, distributed.KilledWorker)
                         else f'{type(error).__name__}: {error}')
      bar.update(1)
      results = read_point(out, cfg, index)
      if results is not None:
        log(summary_line(results, parameter, evaluated=cfg.equilibrate.max_steps == 0))
      else:
        log(f'{parameter} = {values[index]:.6g}: FAILED: {status[index]}')
  bar.close()
  client.cancel(list(pending))
  points = {i: read_point(out, cfg, i) for i in range(len(values))}
  errors = {i: _error(status.get(i)) for i, p in points.items() if p is None}
  failed = [{'index': i, parameter: values[i], 'error': e} for i, e in errors.items()]
  sweep = [points[i]['sweep'][0] if points[i] is not None else
           {parameter: values[i], **dict.fromkeys(SWEEP_KEYS), 'converged': False,
            'valid': False, 'error': errors[i]}
           for i in range(len(values))]
  complete = [i for i, p in points.items() if p is not None]
  results = {}
  if complete:
    # the last point's results, less what run_config adds for the sweep as a whole
    results = {k: v for k, v in points[complete[-1]].items()
               if k not in ('sweep', 'config', 'config_path', 'timings', 'interrupted',
                            'signal', 'method')}
  results.setdefault('steps', 0)  # no point complete: none to report
  results.update(sweep=sweep, converged=all(p['converged'] for p in sweep),
                 valid=all(p['valid'] for p in sweep), failed_points=failed,
                 skipped_points=sorted(i for i, s in status.items() if s == 'skipped'))
  _assemble_files(cfg, out, parameter, sweep, complete)
  history = (_read_history(point_dir(out, complete[-1]) / 'history.csv') if complete
             else History(*(np.zeros(0),) * 4))
  return results, history, {'points': time.perf_counter() - t}


def _assemble_files(cfg: Config, out: Path, parameter: str, sweep: list, complete: list) -> None:
  """The sweep's ``sweep.csv`` and trajectory (a frame per complete point) from its points."""
  rows = [{**p, 'energy': p['energy'] or dict.fromkeys(('total', 'contacts', 'external'))}
          for p in sweep]
  outputs.write_sweep(out / 'sweep.csv', parameter, rows)
  name = cfg.output.trajectory_file
  if name is None or not complete:
    return
  if outputs.trajectory_format(name) == 'extxyz':
    # the points' own bytes: the text of a frame read back has lost digits
    tmp = out / (name + '.tmp')
    with open(tmp, 'wb') as handle:
      for index in complete:
        handle.write((point_dir(out, index) / name).read_bytes())
    tmp.replace(out / name)
    return
  writer = None
  for index in complete:
    atoms = outputs.read_trajectory(point_dir(out, index) / name, -1)
    positions, radii, box = bubbles.to_arrays(atoms)
    template = bubbles.from_arrays(positions, radii, box, fixed=atoms.arrays['fixed'])
    if writer is None:
      writer = outputs.TrajectoryWriter(out / name, template)
    writer.template = template
    writer.write(atoms.info['step'], positions, atoms.get_forces(), atoms.info['energy'])
  if writer is not None:
    writer.close()
