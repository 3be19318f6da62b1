"""A sweep's points as independent tasks on Dask (``dask.distributed``).

    foam-md run sweep.toml --workers 4                  # a local cluster of 4 processes
    foam-md run sweep.toml --scheduler tcp://host:8786  # an existing cluster

Point ``i`` of a ``[sweep]`` runs the config of that point alone
(:meth:`foam_md.app.config.Config.point`: a sweep of its one value) as a run of
its own, :func:`foam_md.app.runner.run_config` in a worker process (the
driver hands :class:`DaskSweep` that function: this module does not import
the driver), into
``points/NNN/`` of the run directory (``results.json``, ``history.csv``,
``sweep.csv``, its trajectory frame). The sweep's ``results.json``,
``sweep.csv``, ``history.csv`` (its last point's) and trajectory (a frame per
point) are then assembled from the points, with the same numbers as the
serial run (:class:`foam_md.app.jobs.SerialSweep`) of the whole config.

A point is complete when its ``results.json`` (written last, atomically, by
``run_config``) records the point's config unchanged, no error and no
interruption; a rerun into the same run directory (``--force`` where the
sweep's own ``results.json`` is there) skips complete points. A point that
raises, or whose worker process dies (a crash, the out-of-memory killer),
is reported as failed (``error`` in its ``points/NNN/results.json``, in the
sweep's ``results.json`` and its summary line; exit status 1) and the others
go on. The workers must see the run directory (one machine, or a shared file
system on a cluster). Each point is checked by its own run, in its worker:
a bad point fails alone (only point 0 is checked before the sweep starts).

JAX runs in processes, not threads: a worker is a process with one thread,
and each task sets float64 or float32 for its process as ``foam-md run``
does. A local cluster is started with ``worker-saturation`` 1 (a worker holds
only the point it runs) and ``allowed-failures`` 0 (a point whose worker
died is failed at once, not retried on another; the rerun retries it): then
a dying worker takes only its own point with it. Give an existing
cluster's scheduler the same two settings for the same guarantee.

A SIGINT or SIGTERM stops the sweep as it stops a serial one: the local
cluster's workers ignore the terminal's SIGINT (no worker traceback, no
worker dying with its point), the sweep writes the signal's name to
``points/stop``, the points running stop at their next chunk end (their
``results.json`` says ``interrupted``), those not started end at once, and
the sweep waits for them (at most ``STOP_WAIT`` s) before it reports each
point as what its ``results.json`` says. ``--scheduler`` must be an address
such as ``tcp://host:8786``, answering within ``CONNECT_TIMEOUT`` s;
``--workers`` at most :func:`max_workers`.
"""
import json
import logging
import os
import resource
import signal
import sys
import time
import traceback
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Optional

import distributed
import numpy as np

from foam_md import bubbles
from foam_md.app import jobs, process
from foam_md.app.process import Interrupt
from foam_md.app.config import Config
from foam_md.equilibrate import History
from foam_md.errors import FoamInputError
from foam_md.io import trajectory as trajectories
from foam_md.io import tables

POINTS = 'points'
STOP = 'stop'  # points/stop: the signal that interrupted the sweep
NOT_RUN = 'not run (interrupted)'
# how long a connection to --scheduler may take, and how long an interrupted
# sweep waits for its running points to stop at a chunk end (s)
CONNECT_TIMEOUT = 10
STOP_WAIT = 60
# file descriptors a local worker takes (its nanny's and its own sockets,
# pipes, the scheduler's end): a rough upper estimate
WORKER_FDS = 64
# a local cluster's scheduler settings (see the module docstring)
SCHEDULER_SETTINGS = {'distributed.scheduler.worker-saturation': 1.0,
                      'distributed.scheduler.allowed-failures': 0}


def max_workers() -> int:
  """The most ``--workers`` a local cluster may have: the CPUs this process
  may use (a worker is a process with one thread) and the file descriptors
  it may open (WORKER_FDS a worker; the soft limit is raised to the hard one
  first)."""
  soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
  if hard != resource.RLIM_INFINITY and soft < hard:
    try:
      resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
      soft = hard
    except (ValueError, OSError):
      pass
  cpus = len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else os.cpu_count()
  fds = soft // WORKER_FDS if soft != resource.RLIM_INFINITY else cpus
  return max(1, min(cpus or 1, fds))


def check_scheduler(address: str) -> None:
  """Refuse a ``--scheduler`` that is not an address such as ``tcp://host:8786``."""
  from distributed.comm.addressing import parse_address, parse_host_port
  try:
    scheme, location = parse_address(address, strict=True)
    if scheme in ('tcp', 'tls'):
      parse_host_port(location)  # a port is required
    elif scheme not in ('inproc', 'ucx', 'ws', 'wss'):
      raise ValueError(f'unknown protocol {scheme!r}')
  except (ValueError, TypeError) as error:
    raise FoamInputError(f'--scheduler: {address!r} is not a Dask scheduler address such as '
                         f'tcp://host:8786 ({error})') from None


class IgnoreInterrupts(distributed.WorkerPlugin):
  """A worker plugin: the terminal's SIGINT reaches the local workers too (one
  process group); the sweep stops them itself (see the module docstring).
  ``setup`` runs in the worker's event loop, its main thread."""

  def setup(self, worker):
    import threading
    if threading.current_thread() is threading.main_thread():
      signal.signal(signal.SIGINT, signal.SIG_IGN)


@contextmanager
def connect(workers: Optional[int] = None, scheduler: Optional[str] = None):
  """A ``distributed.Client`` of a new local cluster of ``workers`` processes
  (one thread each), or of the cluster at ``scheduler``; closed on exit."""
  import dask
  if scheduler is not None:
    check_scheduler(scheduler)
    try:
      client = distributed.Client(scheduler, timeout=CONNECT_TIMEOUT)
    except (OSError, TimeoutError) as error:
      raise FoamInputError(f'--scheduler: no Dask scheduler answered at {scheduler} within '
                           f'{CONNECT_TIMEOUT} s ({type(error).__name__})') from None
    with client:
      yield client
    return
  bound = max_workers()
  if workers is None or not 1 <= workers <= bound:
    raise FoamInputError(f'--workers: must be between 1 and {bound} (the CPUs and file '
                         f'descriptors this process may use), got {workers}')
  with dask.config.set(SCHEDULER_SETTINGS):
    # the workers start with SIGINT ignored (inherited), restarted ones by the plugin
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
      # silence_logs: a point's failure is reported by the sweep, not by the nanny's
      # warnings, nor by a worker's heartbeat error (with traceback) when the
      # scheduler closes first at a shutdown (seen under load); no dashboard, and the scheduler's HTTP server on a free port (its
      # default, 8787, may be another cluster's: a warning on stderr)
      cluster = distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                         dashboard_address=':0', scheduler_kwargs={'dashboard': False},
                                         silence_logs=logging.CRITICAL)
    finally:
      signal.signal(signal.SIGINT, previous)
    with cluster, distributed.Client(cluster) as client:
      client.register_plugin(IgnoreInterrupts(), name='foam-md-ignore-interrupts')
      yield client


class PointInterrupt(Interrupt):
  """A point's :class:`~foam_md.app.process.Interrupt` in a worker (which
  gets no signal): the sweep's, read from its stop file."""

  def __init__(self, stop: Path):
    super().__init__()
    self.stop = Path(stop)

  @property
  def reason(self) -> Optional[str]:
    if self.signal is None and self.stop.is_file():
      try:
        self.signal = signal.Signals[self.stop.read_text().strip()]
      except (OSError, KeyError):
        self.signal = signal.SIGINT
    return super().reason


def point_dir(out: Path, index: int) -> Path:
  """The run directory of point ``index``: ``points/NNN``."""
  return Path(out) / POINTS / f'{index:03d}'


def read_point(out: Path, cfg: Config, index: int) -> Optional[dict]:
  """The results of point ``index`` of ``cfg`` if it is complete (see the
  module docstring), else None."""
  path = point_dir(out, index) / 'results.json'
  try:
    results = json.loads(path.read_text())
  except (OSError, ValueError):
    return None
  # cfg as results.json records it (its "config"), to compare with the one read back
  record = json.loads(json.dumps(cfg.point(index).to_dict()))
  if (results.get('error') is not None or results.get('interrupted', True)
      or results.get('config') != record):
    return None
  return results


def run_point(cfg: Config, index: int, out: Path, config_path=None,
              compilation_cache: bool = False, run_config: Callable = None) -> str:
  """Run point ``index`` of ``cfg`` into :func:`point_dir` with ``run_config``
  (:func:`foam_md.app.runner.run_config`; in a worker process) unless it is
  complete. Returns ``'done'``, ``'skipped'`` or the error's line; an error
  is also written to the point's ``results.json``."""
  if read_point(out, cfg, index) is not None:
    return 'skipped'
  interrupt = PointInterrupt(Path(out) / POINTS / STOP)
  if interrupt.reason:
    return NOT_RUN
  process.use_float64(not cfg.equilibrate.float32)
  if compilation_cache:
    process.enable_compilation_cache()
  point = cfg.point(index)
  try:
    results = run_config(point, point_dir(out, index), overwrite=True, log=lambda line: None,
                         config_path=config_path, interrupt=interrupt)
  except Exception as error:  # a point's failure is its own: reported, the sweep goes on
    line = f'{type(error).__name__}: {error}'
    point_dir(out, index).mkdir(parents=True, exist_ok=True)
    tables.write_json(point_dir(out, index) / 'results.json',
                       {'error': line, 'traceback': traceback.format_exc(),
                        'config': point.to_dict()})
    return line
  return f'interrupted after {results["steps"]} steps' if results['interrupted'] else 'done'


def _error(status: Optional[str]) -> str:
  """Why a point is not complete, from what its task returned (None: not run)."""
  if status is None:
    return NOT_RUN
  if status in ('done', 'skipped'):  # its results changed under it
    return 'its results.json is missing or incomplete'
  return status


def _progress(total: int):
  from tqdm import tqdm
  return tqdm(total=total, unit='point', desc='sweep', disable=not sys.stderr.isatty())


class Finished(jobs.Point):
  """A point a worker ran: its ``results.json`` ``record`` read back, with
  every compute already applied there (no scene in this process)."""

  def __init__(self, out: Path, index: int, record: dict):
    self.out, self.index, self.record, self.framed = out, index, record, True

  def describe(self) -> dict:
    return {}

  def row(self, computes) -> dict:
    return {k: v for k, v in self.record.items() if k not in jobs.RUN_KEYS}

  @property
  def history(self) -> History:
    h = tables.read_history(point_dir(self.out, self.index) / 'history.csv')
    return History(h['step'].astype(int), h['max_force'], h['mean_force'], h['energy'])

  def write_frame(self, writer) -> None:
    path = point_dir(self.out, self.index) / writer.path.name
    if writer.format == 'extxyz':
      # the point's own bytes: the text of a frame read back has lost digits
      writer.write_encoded(path.read_bytes())
      return
    atoms = trajectories.read_trajectory(path, -1)
    positions, radii, box = bubbles.to_arrays(atoms)
    writer.write(atoms.info['step'], positions, atoms.get_forces(), atoms.info['energy'],
                 bubbles.from_arrays(positions, radii, box, fixed=atoms.arrays['fixed']))


class DaskSweep(jobs.Job):
  """The points of a ``[sweep]`` as tasks of a ``distributed.Client`` (see
  the module docstring); ``run_config``: the driver each worker runs a point
  with. Yields the complete points as they finish."""

  def __init__(self, cfg, base=None, log=print, client=None, run_config=None, config_path=None,
               compilation_cache: bool = False):
    super().__init__(cfg, base, log)
    self.client, self.run_config = client, run_config
    self.config_path, self.compilation_cache = config_path, compilation_cache

  @classmethod
  def wanted(cls, cfg, dask):
    return dask

  def check(self):
    if self.cfg.sweep.parameter is None:
      raise FoamInputError('--workers/--scheduler: the config has no [sweep] to spread over '
                           'workers')
    if self.cfg.sweep.batch:
      raise FoamInputError('sweep.batch: a batched sweep runs in one process; '
                           'drop batch or --workers/--scheduler')
    self.label = self.cfg.sweep.parameter
    self._scene(self.cfg.point(0))  # the first point's refusals before the cluster works

  def states(self, run):
    values = self.cfg.sweep.values
    stop = Path(run.out) / POINTS / STOP
    stop.unlink(missing_ok=True)  # that of an earlier, interrupted run
    futures = {self.client.submit(run_point, self.cfg, i, run.out, self.config_path,
                                  self.compilation_cache, self.run_config,
                                  key=f'foam-md-point-{i}-{time.time_ns()}', pure=False): i
               for i in range(len(values))}
    self.status, pending, bar = {}, set(futures), _progress(len(values))
    deadline = None
    while pending and (deadline is None or time.monotonic() < deadline):
      if deadline is None and run.stopped():
        # the points stop at a chunk end and report what they did (module docstring)
        stop.parent.mkdir(parents=True, exist_ok=True)
        stop.write_text((run.signal() or signal.SIGINT).name)
        deadline = time.monotonic() + STOP_WAIT
      try:
        done, pending = distributed.wait(pending, timeout=1, return_when='FIRST_COMPLETED')
      except distributed.TimeoutError:
        continue
      for future in done:
        index = futures[future]
        self.status[index] = self._status(future)
        bar.update(1)
        record = read_point(run.out, self.cfg, index)
        if record is not None:
          yield Finished(run.out, index, record)
        else:
          self.log(f'{self.label} = {values[index]:.6g}: FAILED: {self.status[index]}')
    bar.close()
    self.client.cancel(list(pending))
    stop.unlink(missing_ok=True)

  @staticmethod
  def _status(future) -> str:
    if future.status == 'finished':
      return future.result()
    error = future.exception()
    return (f'the worker process running it died ({error!r})'
            if isinstance(error, distributed.KilledWorker) else f'{type(error).__name__}: {error}')

  def finish(self, run, points, rows):
    values, parameter = self.cfg.sweep.values, self.label
    done = {p.index: (p, r) for p, r in zip(points, rows)}
    errors = {i: _error(self.status.get(i)) for i in range(len(values)) if i not in done}
    sweep = [done[i][0].record['sweep'][0] if i in done else
             {parameter: values[i], **dict.fromkeys(jobs.SWEEP_KEYS), 'converged': False,
              'valid': False, 'error': errors[i]}
             for i in range(len(values))]
    complete = sorted(done)
    results, history = {'steps': 0}, History(*(np.zeros(0),) * 4)  # no point complete: none
    if complete:
      last, row = done[complete[-1]]
      results, history = dict(row), last.history
    results.update(sweep=sweep, converged=all(p['converged'] for p in sweep),
                   valid=all(p['valid'] for p in sweep),
                   failed_points=[{'index': i, parameter: values[i], 'error': e}
                                  for i, e in errors.items()],
                   skipped_points=sorted(i for i, s in self.status.items() if s == 'skipped'))
    rows = [{**p, 'energy': p['energy'] or dict.fromkeys(('total', 'contacts', 'external'))}
            for p in sweep]
    tables.write_sweep(run.out / 'sweep.csv', parameter, rows)
    if run.writer is not None:
      for index in complete:  # in the sweep's order, not as they finished
        done[index][0].write_frame(run.writer)
    return results, history
