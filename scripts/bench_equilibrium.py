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
  return np.asarray(result.position), dict(
      steps=result.steps, rebuilds=result.rebuilds, reallocations=result.reallocations,
      compile_s=compile_s, run_s=run_s, run_cpu_s=cpu_s, max_force=result.max_force,
      converged=result.converged, energy=result.energy, stop_reason=result.stop_reason)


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


def _phases(scene, positions, cfg, spec, dtype, host_rebuild=True) -> tuple:
  """``(end positions, {phase: measures})``: the row's phases (a Morse-Witten
  pre-relaxation, then the main run) from ``positions``;
  ``host_rebuild=False``: with jax-md's rebuild in the chunks."""
  import numpy as np
  from foam_md.app import jobs
  from foam_md.models import Durian
  from foam_md.scene import Scene
  if not host_rebuild:
    scene._neighbor_rebuild = None  # before its first equilibrator: a private switch
  phases = {}
  if scene.parts.range_limited:
    # the pre-relaxation of jobs.start_positions, phase by phase
    durian = Scene(scene.positions, scene.radii, scene.space.box, Durian(), scene.externals,
                   ~scene.free, scene.uses_neighbor_list, scene.skin)
    if not host_rebuild:
      durian._neighbor_rebuild = None
    positions, phases['prerelax'] = _relax(
        durian, positions, jobs.PRERELAX_FORCE_TOL[np.dtype(dtype)],
        min(cfg.equilibrate.max_steps, jobs.PRERELAX_MAX_STEPS))
  positions, phases['main'] = _relax(scene, positions, spec['force_tol'],
                                     cfg.equilibrate.max_steps, spec.get('dt'))
  return positions, phases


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
  positions, phases = _phases(scene, scene.positions, cfg, spec, dtype)
  row.update(phases)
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
      wall = [sum(run[p]['run_s'] for p in run) for run in runs]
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
                    compare_rebuild=args.compare_rebuild,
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
  if args.json:
    with open(args.json, 'w') as handle:
      json.dump(rows, handle, indent=1)
  return 0


if __name__ == '__main__':
  sys.exit(main())
