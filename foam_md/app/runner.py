"""Run a scene described by a config (see :mod:`foam_md.app.config`).

:func:`run_config` builds the structure and the :class:`~foam_md.scene.Scene`
and hands over to :func:`run_single` (one equilibration, its trajectory
written as it goes) or :func:`run_sweep` (one equilibration per value of a
``[sweep]``, reusing one compilation for an ``r0`` sweep, or all ``r0``
points as one batch), then writes the history and ``results.json`` and
returns the results dict. Timings of each phase (structure, compile and run,
output) are recorded in ``results.json``.

A SIGINT or SIGTERM during a run (:class:`Interrupt`) stops it at the end of
the chunk in progress (or of the compile in progress: the first chunk end or
step 0 after it), like any observer's stop: the state reached is analysed and
``results.json`` (``interrupted``: true, ``signal``, ``stop_reason``
"interrupted by SIGINT") and ``history.csv`` are written for what was done. A
second signal aborts at once (``KeyboardInterrupt``), writing nothing more.
"""
import signal
import threading
import time
from pathlib import Path
from typing import Callable, Optional

import msgspec
import numpy as np

from foam_md import barostat, bubbles, columnar, deform, mechanics, order, precision

from foam_md.io import outputs
from foam_md.app.config import Config, File, Random, Sweep
from foam_md.errors import FoamInputError
from foam_md.app.limits import check_lengths, check_size
from foam_md.equilibrate import Result
from foam_md.observers import Observer
from foam_md.models import Durian
from foam_md.scene import Scene
from foam_md.walls import Boundary, check_box

# A pre-relaxation only has to bring a random start within the Morse-Witten
# range, not to converge: 100 (float64) and 10 (float32) times the force
# tolerances of foam_md.precision, and at most this many steps
PRERELAX_FORCE_TOL = {np.dtype(np.float64): 1e-8, np.dtype(np.float32): 1e-4}
PRERELAX_MAX_STEPS = 20_000
# A batched sweep runs its points in parts of at most this many: one batch's
# time grows faster than its size (2000 points: 2.1 times the time of parts,
# docs/benchmarks.md "Batched sweeps in parts"), and a signal is taken between parts
BATCH_POINTS = 256


class Interrupt:
  """SIGINT and SIGTERM as a request to stop a run (a context manager that
  installs the handlers in the main thread and restores the old ones).

  The handler only records the signal, so no minimiser step, trajectory frame
  or output file is cut in two; :meth:`observer` stops the run at the next
  chunk end. A second signal raises ``KeyboardInterrupt``.
  """
  SIGNALS = (signal.SIGINT, signal.SIGTERM)

  def __init__(self):
    self.signal, self._previous = None, {}

  def __enter__(self):
    if threading.current_thread() is threading.main_thread():
      self._previous = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
    return self

  def __exit__(self, *exc):
    for s, handler in self._previous.items():
      signal.signal(s, handler)
    return False

  def _handle(self, signum, frame):
    if self.signal is not None:
      raise KeyboardInterrupt
    self.signal = signal.Signals(signum)

  @property
  def reason(self) -> Optional[str]:
    """The stop reason once a signal arrived (``"interrupted by SIGINT"``), else None."""
    return None if self.signal is None else f'interrupted by {self.signal.name}'

  def observer(self) -> Observer:
    """An observer returning :attr:`reason`: the run stops at the next chunk end."""
    return Observer(lambda report: self.reason)


def build_scene(cfg: Config, liquid_fraction: Optional[float] = None,
                base: Optional[Path] = None) -> Scene:
  """The :class:`Scene` of a config: its structure (at ``liquid_fraction``,
  a sweep point, when given; a relative structure file is read from
  ``base``), model and external terms as they are."""
  atoms = cfg.structure.build(liquid_fraction, base)
  if isinstance(cfg.structure, File):  # its size is known only now
    check_size(cfg, len(atoms), atoms.cell.lengths() if atoms.pbc.any() else None,
               'structure.path')
  if cfg.deform.gradient is not None:
    atoms = deform.deformed(atoms, cfg.deform.gradient)
    cell = np.asarray(atoms.cell) if atoms.pbc.any() else None
    check_lengths(atoms.positions, cell, 'deform.gradient')
    if cell is not None:
      cutoff = cfg.model.interaction_range(bubbles.to_arrays(atoms)[1])
      check_box([e for e in cfg.external if isinstance(e, Boundary)], cell, cutoff,
                cause='deform.gradient')
      deform.check_box_width(cell, cutoff, 'deform.gradient')
  eq = cfg.equilibrate
  fixed = {} if cfg.structure.fixed is None else {'fixed': cfg.structure.fixed}
  return Scene.from_atoms(atoms, model=cfg.model, externals=cfg.external,
                          neighbor_list=eq.neighbor_list, skin=eq.skin, **fixed)


def start_positions(scene: Scene, cfg: Config, log: Callable = print,
                    interrupt: Optional[Interrupt] = None) -> np.ndarray:
  """Where a run of ``scene`` starts: its positions, relaxed first with Durian
  springs where the model has a range of validity and the start may lie far
  outside it (random packings overlap deeply, a structure may be built
  crushed; the Morse-Witten contact equations have no solution there).
  ``prerelax = "auto"`` does it for random packings and for a start outside
  the range (:func:`check_start` refuses such a start with ``prerelax =
  false``). ``scene`` is not changed; ``interrupt`` stops the pre-relaxation
  too."""
  wanted = cfg.equilibrate.prerelax
  if not wanted or not scene.parts.range_limited:
    return scene.positions
  if wanted == 'auto' and not isinstance(cfg.structure, Random):
    outside = scene.outside_range(scene.positions)
    if outside is None:
      return scene.positions
    log(f'the start is outside the model\'s range ({outside}): pre-relaxing it')
  durian = Scene(scene.positions, scene.radii, scene.space.box, Durian(), scene.externals,
                 ~scene.free, scene.uses_neighbor_list, scene.skin)
  result = durian.equilibrate(
      force_tol=PRERELAX_FORCE_TOL[np.dtype(precision.default_dtype())],
      max_steps=min(cfg.equilibrate.max_steps, PRERELAX_MAX_STEPS),
      observers=[interrupt.observer()] if interrupt else ())
  log(f'pre-relaxed with Durian springs: {result.steps} steps, max force {result.max_force:.2e}')
  return np.asarray(result.position)


def check_start(scene: Scene, cfg: Config) -> None:
  """Refuse a start outside the model's range of validity that the config
  does not let :func:`start_positions` pre-relax (``prerelax = false``):
  the model defines no forces there to integrate."""
  if cfg.equilibrate.prerelax is False:
    outside = scene.outside_range(scene.positions)
    if outside is not None:
      raise FoamInputError(f'equilibrate.prerelax: false, but the start is outside the '
                           f'{scene.model.where} range ({outside}); set prerelax = "auto" or '
                           'true to relax it with Durian springs first')


def _settings(cfg: Config) -> dict:
  """The minimiser's arguments of ``[equilibrate]`` (without a ``force_tol``
  the model's ``default_force_tol``, which the scene applies)."""
  eq = cfg.equilibrate
  return dict(method=eq.method, force_tol=eq.force_tol, max_steps=eq.max_steps, chunk=eq.chunk,
              dt=eq.dt, step=eq.step)


def _result_keys(result: Result) -> dict:
  """The minimiser's part of a state's ``results.json`` keys."""
  return dict(converged=result.converged, steps=result.steps, max_force=result.max_force,
              stop_reason=result.stop_reason, positions=np.asarray(result.position).tolist(),
              neighbor_reallocations=result.reallocations, neighbor_rebuilds=result.rebuilds)


def _point(scene: Scene, result: Result, structure_order: bool, **energy_kwargs) -> dict:
  """The per-state part of ``results.json`` for the end of a run (with
  ``structure_order``, that of :func:`foam_md.order.structure_order`)."""
  point = scene.analyse(result.position, result.neighbor, **energy_kwargs).to_json()
  point.update(_result_keys(result))
  if structure_order:
    point['structure_order'] = order.structure_order(result.position, scene.space.box,
                                                     point['contacts'])
  return point


def _trajectory(cfg: Config, out: Path, scene: Scene):
  """The trajectory writer of a run, or None where ``[output]`` wants none."""
  name = cfg.output.trajectory_file
  return None if name is None else outputs.TrajectoryWriter(out / name, scene.to_atoms())


def run_single(cfg: Config, out: Path, scene: Scene, log: Callable = print,
               interrupt: Optional[Interrupt] = None):
  """Equilibrate ``scene`` once, writing every recorded frame (each
  ``frame_every`` steps, and each chunk's end) to the trajectory as the run
  goes; ``interrupt`` stops it at a chunk end. Returns ``(results, history,
  timings)``."""
  writer = _trajectory(cfg, out, scene)
  observers = []
  if writer is not None:
    observers.append(Observer(lambda report: writer.write_frames(report.frames)))
  if interrupt is not None:
    observers.append(interrupt.observer())
  positions = start_positions(scene, cfg, log, interrupt)
  t = time.perf_counter()
  result = scene.equilibrate(positions, **_settings(cfg), observers=observers,
                             record_every=cfg.output.frame_every if writer else None)
  if writer is not None:
    writer.close()
  timings = {'first_run_with_compile': time.perf_counter() - t}
  results = columnar.annotate({**scene.describe(), **_point(scene, result, cfg.output.structure_order)})
  log(summary_line(results, evaluated=cfg.equilibrate.max_steps == 0))
  return results, result.history, timings


def _sweep_runs(cfg: Config, scene: Scene, base: Optional[Path], log: Callable,
                interrupt: Optional[Interrupt]):
  """``(scene, value, energy kwargs, result)`` for each point of the sweep, in
  order; a liquid-fraction sweep builds a scene per point. ``interrupt``
  stops the point in progress at a chunk end and skips the rest (a batch
  stops between its parts of at most ``BATCH_POINTS``)."""
  parameter, values = cfg.sweep.parameter, cfg.sweep.values
  observers = [interrupt.observer()] if interrupt else []
  positions = start_positions(scene, cfg, log, interrupt)
  if cfg.sweep.batch:
    r0 = np.asarray(values, float)
    size = -(-len(r0) // -(-len(r0) // BATCH_POINTS))  # parts of one size: one program
    for start in range(0, len(r0), size):
      if start > 0 and interrupt is not None and interrupt.reason:
        return
      part = r0[start:start + size]
      padded = np.concatenate([part, np.repeat(part[-1:], size - len(part))])
      results = scene.equilibrate_batch(positions, **_settings(cfg), r0=padded)
      yield from ((scene, v, {'r0': v}, r) for v, r in zip(values[start:start + size], results))
    return
  for index, value in enumerate(values):
    if index > 0 and interrupt is not None and interrupt.reason:
      return
    if parameter in Sweep.STRUCTURE_PARAMETERS and index > 0:
      scene = build_scene(cfg.point(index), base=base)
      positions = start_positions(scene, cfg, log, interrupt)
    kwargs = {'r0': value} if parameter == 'r0' else {}
    yield scene, value, kwargs, scene.equilibrate(positions, **_settings(cfg),
                                                  observers=observers, **kwargs)


SWEEP_KEYS = ('converged', 'valid', 'steps', 'max_force', 'energy', 'positions', 'pressure',
              'validity_reason')


def run_sweep(cfg: Config, out: Path, scene: Scene, log: Callable = print,
              base: Optional[Path] = None, interrupt: Optional[Interrupt] = None):
  """Equilibrate once per value of the ``[sweep]`` (``scene`` is that of the
  first value), writing one trajectory frame per point and ``sweep.csv``.
  Returns ``(results, history of the last point, timings)``."""
  parameter = cfg.sweep.parameter
  writer = _trajectory(cfg, out, scene)
  points, timings, t = [], {}, time.perf_counter()
  for scene, value, kwargs, result in _sweep_runs(cfg, scene, base, log, interrupt):
    timings.setdefault('first_run_with_compile', time.perf_counter() - t)
    point = {**_point(scene, result, cfg.output.structure_order, **kwargs), parameter: value}
    if writer is not None:
      writer.template = scene.to_atoms()
      writer.write(result.steps, result.position, scene.forces(result.position, **kwargs),
                   result.energy)
    points.append(point)
    log(summary_line({**scene.describe(), **point}, parameter,
                     evaluated=cfg.equilibrate.max_steps == 0))
  if writer is not None:
    writer.close()
  outputs.write_sweep(out / 'sweep.csv', parameter, points)
  results = {**scene.describe(), **points[-1],
             'sweep': [{k: p[k] for k in (parameter, *SWEEP_KEYS)} for p in points],
             'converged': all(p['converged'] for p in points),
             'valid': all(p['valid'] for p in points)}
  return results, result.history, timings


def _moduli(scene: Scene, positions, box) -> dict:
  """``results.json["moduli"]`` of a relaxed state at real ``positions`` in
  ``box`` (:func:`foam_md.mechanics.moduli`; a deformed state gets a scene of
  its own box, one compilation more)."""
  if not np.array_equal(np.asarray(box), scene.space.box):
    scene = Scene(positions, scene.radii, box, scene.model, scene.externals, ~scene.free,
                  scene.uses_neighbor_list, scene.skin)
  return mechanics.moduli(scene, np.asarray(positions, float)).to_json()


def _frame(writer, scene: Scene, state) -> None:
  """Write a deformed :class:`~foam_md.deform.State` as a trajectory frame (in its own box)."""
  writer.template = bubbles.from_arrays(state.positions, scene.radii, state.box, fixed=~scene.free)
  writer.write(state.result.steps, state.positions, state.forces, state.analysis.energy['total'])


def _pressure_axis(cfg: Config) -> Optional[int]:
  axis = cfg.equilibrate.pressure_axis
  return None if axis is None else 'xyz'.index(axis)


def run_pressure(cfg: Config, out: Path, scene: Scene, log: Callable = print,
                 interrupt: Optional[Interrupt] = None):
  """Relax the box and the bubbles to ``[equilibrate] pressure``
  (:func:`foam_md.barostat.relax_at_pressure`), writing the end state as the
  trajectory's frame. Returns ``(results, history of the last relaxation, timings)``."""
  eq = cfg.equilibrate
  positions = start_positions(scene, cfg, log, interrupt)
  t = time.perf_counter()
  outcome = barostat.relax_at_pressure(
      scene, positions, pressure=eq.pressure,
      axis=_pressure_axis(cfg),
      pressure_tol=eq.pressure_tol, stop=interrupt and (lambda: interrupt.reason),
      observers=[interrupt.observer()] if interrupt else [], **_settings(cfg))
  timings = {'first_run_with_compile': time.perf_counter() - t}
  state = outcome.state
  writer = _trajectory(cfg, out, scene)
  if writer is not None:
    _frame(writer, scene, state)
    writer.close()
  results = columnar.annotate({**scene.describe(), **_result_keys(state.result), **outcome.to_json()})
  if cfg.output.structure_order:
    results['structure_order'] = order.structure_order(state.positions, state.box,
                                                       results['contacts'])
  log(summary_line(results) + f'; pressure {outcome.reached:.10g} (target {outcome.target:.10g}) '
      f'at liquid fraction {results["liquid_fraction"]:.10g} after {outcome.relaxations} '
      'relaxations of the box')
  return results, state.result.history, timings


PATH_KEYS = ('strain', 'stress', 'path_stress', 'energy', 'converged', 'valid', 'validity_reason', 'steps',
             'max_force', 'pressure', 'liquid_fraction', 'box', 'positions', *deform.REARRANGEMENT_KEYS)


def run_path(cfg: Config, out: Path, scene: Scene, body: deform.Deformable,
             log: Callable = print, interrupt: Optional[Interrupt] = None):
  """The quasi-static strain path of ``[deform]`` (:mod:`foam_md.deform`): one
  relaxation per amplitude, each from the last, on one compiled program,
  stopping after a state that is not valid (the next would start from it);
  a trajectory frame per step and ``sweep.csv``. Returns ``(results,
  history of the last step, timings)``; ``body``: :func:`path_body`."""
  body.start(start_positions(scene, cfg, log, interrupt))
  if interrupt is not None:
    body.settings['observers'] = [interrupt.observer()]
  writer = _trajectory(cfg, out, scene)
  points, timings, t, state = [], {}, time.perf_counter(), None
  for amplitude, F in zip(cfg.deform.amplitudes, cfg.deform.path()):
    if points and interrupt is not None and interrupt.reason:
      break
    before, state = state, body.relax(F)
    timings.setdefault('first_run_with_compile', time.perf_counter() - t)
    point = {**_result_keys(state.result), **state.to_json(), 'strain': amplitude,
             **deform.contact_changes(before, state)}
    point['path_stress'] = None if point['stress'] is None else deform.path_stress(
        point['stress'], cfg.deform.mode, amplitude, cfg.deform.plane, cfg.deform.axis)
    points.append(point)
    if writer is not None:
      _frame(writer, scene, state)
    log(summary_line({**scene.describe(), **point}, 'strain',
                     evaluated=cfg.equilibrate.max_steps == 0))
    if not point['valid']:
      break
  if writer is not None:
    writer.close()
  deform.write_path(out / 'sweep.csv', points)
  if cfg.output.structure_order:
    # results.json holds the last state's (the sweep's rows do not carry it)
    points[-1]['structure_order'] = order.structure_order(state.positions, state.box,
                                                          points[-1]['contacts'])
  results = {**scene.describe(), **points[-1],
             'sweep': [{k: p[k] for k in PATH_KEYS} for p in points],
             'converged': all(p['converged'] for p in points),
             'valid': all(p['valid'] for p in points)}
  return results, state.result.history, timings


def path_body(cfg: Config, scene: Scene) -> deform.Deformable:
  """The :class:`~foam_md.deform.Deformable` of a strain path, every step checked."""
  if not scene.space.periodic:
    raise FoamInputError('deform.mode: a strain path needs a periodic box (free space has none)')
  path = cfg.deform.path()
  body = deform.Deformable(scene, gradients=path, **_settings(cfg))
  for amplitude, F in zip(cfg.deform.amplitudes, path):
    where = f'deform.amplitudes: at {amplitude:g}'
    check_lengths(scene.positions @ F.T, scene.space.box @ F.T, where)
    body.check(F, where)
  return body


def run_config(cfg: Config, out_dir, overwrite: bool = False, log: Callable = print,
               config_path=None, client=None, compilation_cache: bool = False,
               interrupt: Optional[Interrupt] = None) -> dict:
  """Run a config, writing into ``out_dir``; returns the results.

  Args:
    cfg: the config (:func:`foam_md.app.config.load`).
    out_dir: run directory; outputs already there are refused unless ``overwrite``.
    log: called with each line of the summary.
    config_path: the config's file: a relative structure file is read from
      its folder, and ``results.json`` records it.
    client: a ``distributed.Client``: the sweep's points run as its tasks
      (:mod:`foam_md.app.tasks`; resumable) instead of one after another here.
    compilation_cache: the tasks' processes use the persistent compilation
      cache (:func:`foam_md.app.cli.enable_compilation_cache`).
    interrupt: what stops the run (default an :class:`Interrupt` of this
      process's signals; a sweep's point in a worker gets the sweep's).
  """
  if client is not None:
    from foam_md.app import tasks
    tasks.check(cfg)
  t = time.perf_counter()
  base = Path(config_path).parent if config_path is not None else None
  sweep = cfg.sweep
  # the scene is built before the run directory is touched: bad input changes nothing
  scene = build_scene(cfg.point(0) if sweep.parameter else cfg, base=base)
  body = path_body(cfg, scene) if cfg.deform.mode is not None else None
  if cfg.equilibrate.pressure is not None:
    barostat.check(scene, _pressure_axis(cfg))
  check_start(scene, cfg)
  if cfg.analysis.moduli:
    mechanics.check_scene(scene, 'analysis.moduli')  # before anything runs
  timings = {'structure': time.perf_counter() - t}
  out = outputs.prepare_run_dir(out_dir, overwrite, files=[cfg.output.trajectory_file])
  # the handlers stay until results.json is written: a signal never cuts an output
  with interrupt or Interrupt() as interrupt:
    if body is not None:
      results, history, run_timings = run_path(cfg, out, scene, body, log, interrupt)
    elif cfg.equilibrate.pressure is not None:
      results, history, run_timings = run_pressure(cfg, out, scene, log, interrupt)
    elif sweep.parameter is None:
      results, history, run_timings = run_single(cfg, out, scene, log, interrupt)
    elif client is not None:
      from foam_md.app import tasks
      results, history, run_timings = tasks.run_sweep(cfg, out, client, log, config_path,
                                                      interrupt, compilation_cache)
    else:
      results, history, run_timings = run_sweep(cfg, out, scene, log, base, interrupt)
    if cfg.deform.gradient is not None:  # the structure was built deformed by it
      F = np.asarray(results.get('deformation_gradient', np.eye(3)))
      results['deformation_gradient'] = (F @ np.asarray(cfg.deform.gradient)).tolist()
    if cfg.analysis.moduli and interrupt.signal is None:
      t_moduli = time.perf_counter()
      try:
        results['moduli'] = _moduli(scene, results['positions'], results['box'])
      except FoamInputError as error:  # the state reached (not relaxed, invalid) has none
        results.update(moduli=None, moduli_error=str(error))
        log(f'no moduli: {error}')
      run_timings['moduli'] = time.perf_counter() - t_moduli
    results.update(interrupted=interrupt.signal is not None,
                   signal=interrupt.signal and interrupt.signal.name)
    if interrupt.signal is not None:
      results['stop_reason'] = interrupt.reason
    t_out = time.perf_counter()
    outputs.write_history(out / 'history.csv', history)
    results.update(method=cfg.equilibrate.method, config=msgspec.to_builtins(cfg),
                   config_path=None if config_path is None else str(config_path))
    timings.update(run_timings, total_in_run=time.perf_counter() - t,
                   output=time.perf_counter() - t_out)
    results['timings'] = timings
    outputs.write_json(out / 'results.json', results)
  return results


def summary_line(results: dict, parameter: Optional[str] = None, evaluated: bool = False) -> str:
  """One line on a run's end state (a sweep point's with ``parameter``);
  ``evaluated``: the run took no steps by request (``max_steps = 0``)."""
  head = f'{parameter} = {results[parameter]:.6g}: ' if parameter else ''
  # + 0.0 turns a negative zero (a sum of -0.0 terms, no contacts) into 0: no "-0"
  e = {k: v + 0.0 for k, v in results['energy'].items()}
  valid = 'valid' if results['valid'] else f'INVALID ({results["validity_reason"]})'
  done = 'evaluated' if evaluated else (
      f'{"converged" if results["converged"] else "NOT converged"} in {results["steps"]} steps')
  return (f'{head}{results["model"]}, {results["n_bubbles"]} bubbles: {done}, '
          f'max force {results["max_force"] + 0.0:.3e}, energy {e["total"]:.10g} '
          f'(contacts {e["contacts"]:.6g}, external {e["external"]:.6g}), '
          f'{len(results["contacts"])} contacts, {valid}'
          + (f', column {results["column_structure"]["name"]}'
             if results.get('column_structure') else ''))
