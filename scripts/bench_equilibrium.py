"""Time to equilibrium, end to end: a random foam relaxed to force_tol 1e-10.

    python scripts/bench_equilibrium.py                       # N = 10^3, both models
    python scripts/bench_equilibrium.py --sizes 1000 10000 --models durian
    python scripts/bench_equilibrium.py --float32 --json out.json
    python scripts/bench_equilibrium.py --device gpu          # or cpu; auto: JAX's choice

Packings: ``[structure] kind = "random"`` at liquid fraction 0.3 (inside the
Morse-Witten range), lognormal radii of spread 0.1, seed 0, periodic. Durian
runs FIRE from the packing; Morse-Witten first relaxes it with Durian springs
as ``foam-md run`` does (:func:`foam_md.app.jobs.start_positions`), then runs
its own FIRE. Each phase reports its steps, the neighbour-list rebuilds inside
its chunks, the compile time (its first call, which evaluates the start) and
the run time; a row also gives the structure build, the wall time of the
whole process, its peak RSS (``resource.getrusage``) and the cost of one
neighbour-list rebuild per bubble (jax-md's cell-list search and the host's
cKDTree rebuild that runs use in periodic boxes, each timed alone).

``--compare-rebuild REPEATS`` runs each row's phases also with jax-md's
rebuild inside the chunks (as before the host rebuild), the two variants
alternated ``REPEATS`` times on the same packing in the row's process, and
prints a table of both (steps, rebuilds, best and median CPU seconds).
The float32 rows (``--float32``) relax to the float32 tolerance of the model
and give their energy's relative difference from the float64 row.

Each row runs in its own process: its peak memory is its own, and float64 or
float32 is chosen before JAX makes an array. Nothing here is CPU-specific:
``--device auto`` lets JAX pick a GPU where there is one.
"""
import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

LIQUID_FRACTION, POLYDISPERSITY, FORCE_TOL = 0.3, 0.1, 1e-10
# a phase also reports the steps until its largest force first drops below this
MARK = 1e-5


def _relax(scene, positions, force_tol, max_steps, dt=None):
  """One phase: compile (a run of 0 steps: the start), then the run (its
  wall and CPU seconds: on a shared machine the CPU time is the steadier)."""
  import numpy as np
  t = time.perf_counter()
  scene.equilibrate(positions, force_tol=force_tol, max_steps=0, dt=dt, progress=False)
  compile_s = time.perf_counter() - t
  t, cpu = time.perf_counter(), time.process_time()
  result = scene.equilibrate(positions, force_tol=force_tol, max_steps=max_steps, dt=dt,
                             progress=False)
  run_s, cpu_s = time.perf_counter() - t, time.process_time() - cpu
  below = result.history.max_force[1:] < MARK
  return np.asarray(result.position), dict(
      steps=result.steps, rebuilds=result.rebuilds, reallocations=result.reallocations,
      compile_s=compile_s, run_s=run_s, run_cpu_s=cpu_s, max_force=result.max_force,
      converged=result.converged, energy=result.energy, stop_reason=result.stop_reason,
      steps_to_mark=int(np.argmax(below)) + 1 if below.any() else None)


def foam_config(model, n: int, seed: int = 0, **equilibrate):
  """The benchmark's random foam as a :class:`foam_md.app.config.Config`:
  ``n`` bubbles at :data:`LIQUID_FRACTION`, lognormal radii of spread
  :data:`POLYDISPERSITY`, no trajectory; ``equilibrate``: keys of
  ``[equilibrate]``."""
  from foam_md.app import config
  return config.Config(
      model=model,
      structure=config.Random(n_bubbles=n, liquid_fraction=LIQUID_FRACTION,
                              polydispersity=POLYDISPERSITY, seed=seed),
      equilibrate=config.Equilibrate(**equilibrate), output=config.Output(trajectory=False))


def _set_capacity_multiplier(value):
  """Give jax-md's neighbour lists this ``capacity_multiplier`` (an experiment)."""
  from foam_md.neighbors import NeighborPolicy
  for_space = NeighborPolicy.for_space.__func__

  def patched(cls, *args, **kwargs):
    policy = for_space(cls, *args, **kwargs)
    return cls(policy.box, {**policy.kwargs, 'capacity_multiplier': value})
  NeighborPolicy.for_space = classmethod(patched)


def _best(fn, repeat):
  """``(wall, CPU)`` seconds of ``fn()``, best of ``repeat`` after a first call."""
  import jax
  jax.block_until_ready(fn())
  best = cpu = float('inf')
  for _ in range(repeat):
    t, c = time.perf_counter(), time.process_time()
    jax.block_until_ready(fn())
    best, cpu = min(best, time.perf_counter() - t), min(cpu, time.process_time() - c)
  return best, cpu


def _rebuild_cost(scene, R, repeat=3):
  """``(wall, CPU)`` seconds of one jax-md neighbour-list rebuild (``update``
  after a bubble moved by the skin) and ``(wall, CPU)`` of the host's
  (:class:`foam_md.neighbors.HostRebuild`; None where runs keep jax-md's),
  best of ``repeat``; all None with all pairs."""
  import jax
  if scene.neighbor_fn is None:
    return (None, None), (None, None)
  nbr = scene.allocate(R)
  moved = jax.numpy.asarray(R).at[0, 0].add(scene.skin)
  update = jax.jit(lambda R, nbr: nbr.update(R))
  host = scene._neighbor_rebuild
  return (_best(lambda: update(moved, nbr).idx, repeat),
          (None, None) if host is None else _best(lambda: host.rebuild(nbr, moved).idx, repeat))


def start_model(start: str):
  """``(model, force_tol or None)`` of a pre-relaxation named ``start``:
  ``durian`` (harmonic springs, today's), ``pairs`` or ``pairs:COUPLING``
  (:class:`foam_md.models.MorseWittenPairs`, ``fcc`` for the crystal's
  coupling), each optionally ``@FORCE_TOL`` (default the runner's). A
  suffix ``+tail=DT`` (taken off before this) runs the Morse-Witten phase
  to :data:`MARK` with the model's time step and the rest with ``DT``;
  ``+step_tol=TOL`` runs it with that ``MorseWitten.step_tol``."""
  from foam_md import analytic
  from foam_md.models import Durian, MorseWittenPairs
  name, _, tol = start.partition('@')
  name, _, coupling = name.partition(':')
  if name == 'durian':
    model = Durian()
  elif name == 'pairs':
    model = MorseWittenPairs(coupling=analytic.FCC_COUPLING if coupling == 'fcc'
                             else float(coupling or 0.))
  else:
    raise SystemExit(f'unknown start {start!r}')
  return model, float(tol) if tol else None


def _phases(scene, positions, cfg, spec, dtype, host_rebuild=True, start='durian') -> tuple:
  """``(end positions, {phase: measures})``: the row's phases (a Morse-Witten
  pre-relaxation named ``start``, :func:`start_model`, then the main run)
  from ``positions``; ``host_rebuild=False``: with jax-md's rebuild in the
  chunks."""
  import msgspec
  import numpy as np
  from foam_md.app import jobs
  from foam_md.scene import Scene
  if not host_rebuild:
    scene._neighbor_rebuild = None  # before its first equilibrator: a private switch
  phases = {}
  if scene.parts.range_limited:
    # the pre-relaxation of jobs.start_positions, phase by phase
    model, tol = start_model(start.partition('+')[0])
    pre = Scene(scene.positions, scene.radii, scene.space.box, model, scene.externals,
                ~scene.free, scene.uses_neighbor_list, scene.skin)
    if not host_rebuild:
      pre._neighbor_rebuild = None
    positions, phases['prerelax'] = _relax(
        pre, positions, tol or jobs.PRERELAX_FORCE_TOL[np.dtype(dtype)],
        min(cfg.equilibrate.max_steps, jobs.PRERELAX_MAX_STEPS))
  options = dict(option.split('=') for option in start.split('+')[1:])
  tail = options.get('tail')
  if 'step_tol' in options:
    # the model with another step_tol, on a scene of its own
    scene = Scene(scene.positions, scene.radii, scene.space.box,
                  msgspec.structs.replace(scene.model, step_tol=float(options['step_tol'])),
                  scene.externals, ~scene.free, scene.uses_neighbor_list, scene.skin)
  if tail:
    positions, phases['head'] = _relax(scene, positions, MARK, cfg.equilibrate.max_steps,
                                       spec.get('dt'))
    positions, phases['tail'] = _relax(scene, positions, spec['force_tol'],
                                       cfg.equilibrate.max_steps, float(tail))
    # the two as one phase for the tables
    head, rest = phases['head'], phases['tail']
    phases['main'] = dict(rest, steps=head['steps'] + rest['steps'],
                          rebuilds=head['rebuilds'] + rest['rebuilds'],
                          run_s=head['run_s'] + rest['run_s'],
                          run_cpu_s=head['run_cpu_s'] + rest['run_cpu_s'],
                          compile_s=head['compile_s'] + rest['compile_s'],
                          steps_to_mark=head['steps'])
    return positions, phases
  positions, phases['main'] = _relax(scene, positions, spec['force_tol'],
                                     cfg.equilibrate.max_steps, spec.get('dt'))
  return positions, phases


def _largest_shift(scene, a, b) -> float:
  """The largest distance (minimum image) between the bubbles of two states."""
  import jax
  import numpy as np
  d = jax.vmap(scene.space.displacement)(jax.numpy.asarray(a), jax.numpy.asarray(b))
  return float(np.linalg.norm(np.asarray(d), axis=1).max())


def one(spec: dict) -> dict:
  """Measure one row (in this process): ``spec`` has n, model, float32,
  skin, max_steps, dt (None: the model's), capacity_multiplier (None:
  foam_md's) and compare_rebuild (None, or the repeats of both rebuilds)."""
  t_process = time.perf_counter()
  import jax
  jax.config.update('jax_enable_x64', not spec['float32'])
  import numpy as np
  from foam_md.app import jobs
  if spec.get('capacity_multiplier'):
    _set_capacity_multiplier(spec['capacity_multiplier'])
  from foam_md.models import Durian, MorseWitten
  model = {'durian': Durian, 'morse_witten': MorseWitten}[spec['model']]()
  dtype = np.float32 if spec['float32'] else np.float64
  force_tol = model.default_force_tol(dtype) if spec['float32'] else FORCE_TOL
  cfg = foam_config(model, spec['n'], force_tol=force_tol, float32=spec['float32'],
                    skin=spec['skin'], max_steps=spec['max_steps'])
  t = time.perf_counter()
  scene = jobs.build_scene(cfg)
  row = dict(spec, device=jax.devices()[0].platform, structure_s=time.perf_counter() - t,
             neighbor_list=scene.uses_neighbor_list, force_tol=force_tol,
             host_rebuild=scene._neighbor_rebuild is not None)
  spec = dict(spec, force_tol=force_tol)
  starts = spec.get('starts') or ['durian']
  positions, phases = _phases(scene, scene.positions, cfg, spec, dtype, start=starts[0])
  row.update(phases)
  save_dir = spec.get('save_dir')
  if save_dir and scene.parts.range_limited:
    Path(save_dir).mkdir(parents=True, exist_ok=True)
    np.save(Path(save_dir) / f'{spec["n"]}_{starts[0]}.npy', positions)
  if scene.parts.range_limited and len(starts) > 1:
    # the other starts from the same packing in this process, each end state
    # compared with the first's
    row['start_runs'] = {starts[0]: dict(phases, energy_difference=0., largest_shift=0.)}
    for start in starts[1:]:
      end, other = _phases(scene, scene.positions, cfg, spec, dtype, start=start)
      if save_dir:
        np.save(Path(save_dir) / f'{spec["n"]}_{start}.npy', end)
      row['start_runs'][start] = dict(other, energy_difference=other['main']['energy']
                                  - phases['main']['energy'],
                                  largest_shift=_largest_shift(scene, end, positions))
  if spec.get('compare_rebuild'):
    # both variants alternated on the same packing: the host's (above, first)
    # and jax-md's rebuild inside the chunks, each on a scene of its own
    jaxmd = jobs.build_scene(cfg)
    runs = {'host': [phases], 'jax-md': []}
    for repeat in range(spec['compare_rebuild']):
      runs['jax-md'].append(_phases(jaxmd, jaxmd.positions, cfg, spec, dtype, False)[1])
      if repeat + 1 < spec['compare_rebuild']:
        runs['host'].append(_phases(scene, scene.positions, cfg, spec, dtype)[1])
    row['compare_rebuild_runs'] = runs
  jaxmd_cost, host_cost = _rebuild_cost(scene, positions)
  for key, seconds in zip(('rebuild_us_per_bubble', 'rebuild_cpu_us_per_bubble',
                           'host_rebuild_us_per_bubble', 'host_rebuild_cpu_us_per_bubble'),
                          jaxmd_cost + host_cost):
    row[key] = None if seconds is None else 1e6 * seconds / spec['n']
  if spec.get('save'):
    np.save(spec['save'], positions)
  row['wall_s'] = time.perf_counter() - t_process
  row['peak_rss_mb'] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
  return row


def _run_cpu(row) -> float:
  """CPU seconds of a row's runs (pre-relaxation and main), compiles left out."""
  return sum(row[p]['run_cpu_s'] for p in ('prerelax', 'main') if p in row)


def evaluate_in_float64(spec: dict) -> dict:
  """Energy and largest net force, in float64, of the end state a float32
  row saved (``spec['save']``): what float32 left of the equilibrium."""
  import jax
  jax.config.update('jax_enable_x64', True)
  import numpy as np
  from foam_md.app import jobs
  from foam_md.models import Durian, MorseWitten
  model = {'durian': Durian, 'morse_witten': MorseWitten}[spec['model']]()
  cfg = foam_config(model, spec['n'], skin=spec['skin'])
  scene = jobs.build_scene(cfg)
  evaluation = scene.evaluate(np.load(spec['save']).astype(np.float64))
  return dict(energy=float(evaluation.contact_energy + evaluation.external_energy),
              max_force=float(np.linalg.norm(evaluation.forces, axis=1).max()))


def _cell(row, phase, key, fmt='{}'):
  value = row.get(phase, {}).get(key)
  return '-' if value is None else fmt.format(value)


def table(rows) -> str:
  """The rows as a Markdown table."""
  head = ('| N | model | dtype | device | prerelax steps / rebuilds | steps / rebuilds | '
          'compile (s) | run (s) | run CPU (s) | wall (s) | rebuild wall / CPU (us/bubble) | peak RSS (MB) | '
          'max force | converged | float32: energy error / max force in float64 | '
          'float32 speed-up (CPU) |')
  lines = [head, '|' + '---|' * head.count(' | ') + '---|']
  for r in rows:
    if 'error' in r:
      lines.append(f'| {r["n"]} | {r["model"]} | {"float32" if r["float32"] else "float64"} '
                   f'| - | {r["error"]} |')
      continue
    pre = (f'{_cell(r, "prerelax", "steps")} / {_cell(r, "prerelax", "rebuilds")}'
           if 'prerelax' in r else '-')
    compile_s = sum(r[p]['compile_s'] for p in ('prerelax', 'main') if p in r)
    run_s = sum(r[p]['run_s'] for p in ('prerelax', 'main') if p in r)
    cpu_s = _run_cpu(r)
    error, speedup = r.get('energy_error'), r.get('speedup')
    check = r.get('float64_check', {}).get('max_force')
    per_bubble = ('-' if r['rebuild_us_per_bubble'] is None else
                  f'{r["rebuild_us_per_bubble"]:.1f} / {r.get("rebuild_cpu_us_per_bubble", 0):.1f}')
    lines.append(
        f'| {r["n"]} | {r["model"]} | {"float32" if r["float32"] else "float64"} | '
        f'{r["device"]} | {pre} | {r["main"]["steps"]} / {r["main"]["rebuilds"]} | '
        f'{compile_s:.1f} | {run_s:.1f} | {cpu_s:.1f} | {r["wall_s"]:.1f} | '
        f'{per_bubble} | {r["peak_rss_mb"]:.0f} | '
        f'{r["main"]["max_force"]:.2e} | {r["main"]["converged"]} | '
        f'{"-" if error is None else f"{error:.1e} / {check:.1e}"} | '
        f'{"-" if speedup is None else f"{speedup:.2f}"} |')
  return '\n'.join(lines)


def compare_table(rows) -> str:
  """The rows run with ``--compare-rebuild`` as a Markdown table: each
  variant's steps / rebuilds (pre-relaxation + main), its best and median
  CPU seconds over the repeats (compiles left out), its best wall seconds."""
  import numpy as np
  lines = ['| N | model | dtype | rebuild | repeats | prerelax steps / rebuilds | '
           'steps / rebuilds | run CPU best / median (s) | run wall best (s) | '
           'rebuild CPU (us/bubble) |', '|---|---|---|---|---|---|---|---|---|---|']
  for r in rows:
    for variant, runs in r.get('compare_rebuild_runs', {}).items():
      cpu = [_run_cpu(run) for run in runs]
      wall = [sum(run[p]['run_s'] for p in ('prerelax', 'main') if p in run) for run in runs]
      pre = {f'{run["prerelax"]["steps"]} / {run["prerelax"]["rebuilds"]}'
             for run in runs if 'prerelax' in run}
      main = {f'{run["main"]["steps"]} / {run["main"]["rebuilds"]}' for run in runs}
      cost = r['host_rebuild_cpu_us_per_bubble' if variant == 'host' else
               'rebuild_cpu_us_per_bubble']
      lines.append(
          f'| {r["n"]} | {r["model"]} | {"float32" if r["float32"] else "float64"} | '
          f'{variant} | {len(runs)} | {", ".join(sorted(pre)) or "-"} | '
          f'{", ".join(sorted(main))} | {min(cpu):.1f} / {np.median(cpu):.1f} | '
          f'{min(wall):.1f} | {"-" if cost is None else f"{cost:.1f}"} |')
  return '\n'.join(lines)


def starts_table(rows) -> str:
  """The Morse-Witten rows' pre-relaxations side by side (``--starts``): per
  phase its steps and CPU seconds (compiles left out), the Morse-Witten steps
  until the largest force first drops below :data:`MARK`, and the end
  state against the first start's (energy difference, largest shift)."""
  lines = ['| N | start | prerelax steps | prerelax CPU (s) | Morse-Witten steps | '
           f'of which to {MARK:g} | Morse-Witten CPU (s) | CPU per step (ms) | total CPU (s) | '
           'energy | energy - first | largest shift |', '|' + '---|' * 12]
  for r in rows:
    for start, run in r.get('start_runs', {}).items():
      pre, main = run['prerelax'], run['main']
      lines.append(
          f'| {r["n"]} | {start} | {pre["steps"]} | {pre["run_cpu_s"]:.1f} | {main["steps"]} | '
          f'{main["steps_to_mark"]} | {main["run_cpu_s"]:.1f} | '
          f'{1e3 * main["run_cpu_s"] / max(main["steps"], 1):.1f} | '
          f'{pre["run_cpu_s"] + main["run_cpu_s"]:.1f} | {main["energy"]:.10g} | '
          f'{run["energy_difference"]:.2e} | {run["largest_shift"]:.2e} |')
  return '\n'.join(lines)


def _child(flag, spec, env, timeout) -> dict:
  """What this script prints with ``flag`` and ``spec`` in a process of its own."""
  try:
    done = subprocess.run([sys.executable, __file__, flag, json.dumps(spec)], env=env,
                          capture_output=True, text=True, timeout=timeout, check=False)
  except subprocess.TimeoutExpired:
    return dict(spec, error=f'over {timeout:g} s')
  if done.returncode != 0:
    return dict(spec, error=(done.stderr.strip().splitlines() or ['failed'])[-1])
  return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  p.add_argument('--sizes', type=int, nargs='+', default=[1000])
  p.add_argument('--models', nargs='+', default=['durian', 'morse_witten'],
                 choices=('durian', 'morse_witten'))
  p.add_argument('--float32', action='store_true', help='add float32 rows')
  p.add_argument('--device', default='auto', choices=('auto', 'cpu', 'gpu'),
                 help="JAX's platform (auto: a GPU where there is one)")
  p.add_argument('--skin', type=float, default=0.2, help='neighbour-list skin (R0)')
  p.add_argument('--max-steps', type=int, default=100_000)
  p.add_argument('--dt', type=float, help="FIRE's initial step of the main run (default the model's)")
  p.add_argument('--capacity-multiplier', type=float,
                 help="jax-md's cell and neighbour list capacity_multiplier (default foam_md's)")
  p.add_argument('--compare-rebuild', type=int, metavar='REPEATS',
                 help="also run with jax-md's neighbour-list rebuild inside the chunks, the "
                      'two variants alternated REPEATS times in one process')
  p.add_argument('--starts', nargs='+', default=['durian'],
                 help='Morse-Witten pre-relaxations to compare in each row (bench_equilibrium.'
                      'start_model: durian, pairs, pairs:fcc, pairs:-0.08, each optionally @TOL)')
  p.add_argument('--save-dir', help='write the Morse-Witten end state of each start here (N_START.npy)')
  p.add_argument('--timeout', type=float, default=3600, help='seconds per row')
  p.add_argument('--json', help='also write the rows here')
  p.add_argument('--one', help=argparse.SUPPRESS)  # a row's spec, in its own process
  p.add_argument('--evaluate', help=argparse.SUPPRESS)  # a float32 end state, in float64
  args = p.parse_args(argv)
  if args.one:
    print(json.dumps(one(json.loads(args.one))))
    return 0
  if args.evaluate:
    print(json.dumps(evaluate_in_float64(json.loads(args.evaluate))))
    return 0
  env = dict(os.environ)
  if args.device != 'auto':
    env['JAX_PLATFORMS'] = args.device.replace('gpu', 'cuda')
  rows = []
  for n in args.sizes:
    for model in args.models:
      by_dtype = {}
      for float32 in (False, True) if args.float32 else (False,):
        spec = dict(n=n, model=model, float32=float32, skin=args.skin, max_steps=args.max_steps,
                    dt=args.dt, capacity_multiplier=args.capacity_multiplier,
                    compare_rebuild=args.compare_rebuild, starts=args.starts,
                    save_dir=args.save_dir,
                    save=str(Path(tempfile.gettempdir()) / f'bench_eq_{os.getpid()}.npy')
                    if float32 else None)
        row = _child('--one', spec, env, args.timeout)
        by_dtype[float32] = row
        if float32 and 'error' not in row:
          check = _child('--evaluate', spec, env, args.timeout)
          row['float64_check'] = check
          if 'error' not in check:
            row['energy_error'] = abs(row['main']['energy'] - check['energy']) / abs(check['energy'])
          if 'error' not in by_dtype[False]:
            row['speedup'] = _run_cpu(by_dtype[False]) / _run_cpu(row)
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
  print(table(rows))
  if args.compare_rebuild:
    print()
    print(compare_table(rows))
  if any('start_runs' in r for r in rows):
    print()
    print(starts_table(rows))
  if args.json:
    with open(args.json, 'w') as handle:
      json.dump(rows, handle, indent=1)
  return 0


if __name__ == '__main__':
  sys.exit(main())
