"""Speed and scaling of foam_md: force evaluation and minimiser step for Durian
and Morse-Witten against jax-md's own soft_sphere_neighbor_list, compile time,
memory, the fitted exponent of time against N, start-up phases and what a
scene skips.

    python scripts/bench_speed.py            # full run (N up to 10^5, ~10 min on 2 cores)
    python scripts/bench_speed.py --quick    # smoke run (N <= 10^3, ~2 min)
    python scripts/bench_speed.py --json out.json
    python scripts/bench_speed.py --fcc-scaling 6 10 15 22   # scaling only, fcc crystals

Each size runs in its own subprocess (so its peak RSS is its own). Packings are
periodic random polydisperse (lognormal radii, relative spread 0.1) at liquid
fraction 0.2 and 0.1, relaxed briefly with Durian springs so that no pair is
deeply overlapped; N = 13 is the fcc cell with the 12 outer bubbles fixed (free
space, all pairs). The jax-md baseline is ``energy.soft_sphere_neighbor_list``
with sigma = 2 max(R): the same cutoff, hence the same neighbour list, as
foam_md's Durian energy, run by the same minimiser loop.
"""
import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# the divergence test's reference force (the start's largest): none, a benchmark
# chunk runs its steps whatever the forces do
NO_REFERENCE = float('inf')


def timed(fn, *args, repeat=3):
  """(first call incl. compile, best of ``repeat`` further calls) in seconds."""
  import jax
  t = time.perf_counter()
  jax.block_until_ready(fn(*args))
  first = time.perf_counter() - t
  best = float('inf')
  for _ in range(repeat):
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    best = min(best, time.perf_counter() - t)
  return first, best


def compiled_bytes(jitted, *args):
  """Temporary + argument + output bytes of the compiled XLA program."""
  try:
    m = jitted.lower(*args).compile().memory_analysis()
    return int(m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes)
  except Exception:  # not every backend reports it
    return None


def make_model(name):
  """The model of a table's name: ``'durian'`` or ``'morse_witten'`` (defaults)."""
  from foam_md.models import Durian, MorseWitten
  return {'durian': Durian, 'morse_witten': MorseWitten}[name]()


def gradient(interaction):
  """Jitted ``(R, neighbor, state) -> (dE/dR, next state)`` of an Interaction."""
  import jax
  return jax.jit(jax.grad(lambda R, nbr, state: interaction.apply(R, state, nbr), has_aux=True))


# ----------------------------------------------------------------- one size
def measure(n, label, R, radii, box, fixed, models, relax_s):
  """Force evaluation, minimiser step, compile time and memory per model."""
  import jax
  import numpy as np
  import jax.numpy as jnp
  from foam_md.equilibrate import Equilibrator
  from foam_md.interaction import stateless
  from foam_md.neighbors import NeighborPolicy
  from foam_md.scene import Scene
  for name in models:
    # Morse-Witten steps cost 10-100 times more: fewer of them
    steps = 20 if len(R) <= 10_000 and (name != 'morse_witten' or len(R) < 1000) else 5
    row = dict(n=n, liquid_fraction=label, model=name, relax_s=relax_s)
    if name == 'jax_md':
      from jax_md import energy as jmd_energy
      base = Scene(R, radii, box, make_model('durian'))
      policy = NeighborPolicy.for_space(base.space, base.cutoff, base.skin)
      # radii binned into 16 species: sigma_ab = R_a + R_b and epsilon_ab =
      # k sigma_ab^2 make (eps/2)(1 - r/sigma)^2 = (k/2) delta^2, Durian's
      # energy up to the binning, so both runs move (and rebuild) alike
      edges = np.linspace(radii.min(), radii.max(), 17)
      species = np.clip(np.digitize(radii, edges[1:-1]), 0, 15)
      centre = np.array([radii[species == s].mean() if np.any(species == s) else edges[s]
                         for s in range(16)])
      sigma = centre[:, None] + centre[None, :]
      neighbor_fn, energy = jmd_energy.soft_sphere_neighbor_list(
          base.space.displacement, policy.box, species=jnp.asarray(species),
          sigma=jnp.asarray(sigma), epsilon=jnp.asarray(0.5 * sigma ** 2), alpha=2.0,
          **policy.kwargs)
      plain = stateless(energy, uses_neighbor=True)
      eq = Equilibrator(plain, base.space.shift, radii, None, chunk=steps,
                        neighbor_fn=neighbor_fn, force_tol=1e-30)
    else:
      # (the equilibrator's dt is the model's default_dt: 0.1 Durian, 0.05 Morse-Witten)
      scene = Scene(R, radii, box, make_model(name), fixed=fixed)
      eq = scene.equilibrator(chunk=steps, force_tol=1e-30)
      neighbor_fn = scene.neighbor_fn
      # the complete energy, every evaluation from scratch
      plain = stateless(scene.energy_fn, uses_neighbor=True)
    Rj = jnp.asarray(R)
    t = time.perf_counter()
    nbr = neighbor_fn.allocate(Rj) if neighbor_fn is not None else None
    row['allocate_s'] = time.perf_counter() - t
    row['force_compile_s'], row['force_s'] = timed(gradient(plain), Rj, nbr, plain.init(),
                                                   repeat=3 if len(R) < 50_000 else 1)
    if name == 'morse_witten':
      # warm: the scene's stateful energy, whose contact solve starts from
      # the forces at a nearby state
      warm = scene.parts.minimised
      warm_gradient = gradient(warm)
      _, st = warm_gradient(Rj, nbr, warm.init(Rj, nbr))
      R2 = Rj + 1e-4 * jax.random.normal(jax.random.PRNGKey(0), Rj.shape)
      _, row['force_warm_s'] = timed(lambda: warm_gradient(R2, nbr, st), repeat=1)
      sol = scene.evaluate(Rj, nbr).report
      row['valid'] = bool(sol.valid)
      row['newton_from_scratch'] = int(sol.iterations)
      row['max_contact_force'] = float(np.max(np.asarray(sol.force)))
    # minimiser steps: one compiled chunk of `steps` FIRE steps (the best of
    # 3 runs of the same chunk). A run's start (the force where the bubbles
    # stand) is the first iteration of the chunk program: a chunk of 0 steps
    # from a fresh state compiles it and evaluates the start (init_compile_s
    # holds the compile; chunk_compile_s, what the first chunk adds, is ~0)
    kwargs = {}
    t = time.perf_counter()
    fresh = eq._fresh(Rj, eq.interaction.init(Rj, nbr))
    state = eq._run_chunk(fresh, nbr, 0, 0, NO_REFERENCE, kwargs)[0]
    jax.block_until_ready(state)
    row['init_compile_s'] = time.perf_counter() - t
    t = time.perf_counter()
    out = eq._run_chunk(state, nbr, steps, 0, NO_REFERENCE, kwargs)
    jax.block_until_ready(out)
    first = time.perf_counter() - t
    run = float('inf')
    for _ in range(3 if len(R) <= 10_000 else 1):
      t = time.perf_counter()
      out = eq._run_chunk(state, nbr, steps, 0, NO_REFERENCE, kwargs)
      jax.block_until_ready(out)
      run = min(run, time.perf_counter() - t)
    row['steps'] = int(out[2])
    row['step_s'] = run / max(int(out[2]), 1)
    row['chunk_compile_s'] = max(first - run, 0.)
    row['chunk_bytes'] = compiled_bytes(eq._run_chunk, state, nbr, steps, 0, NO_REFERENCE, kwargs)
    row['nbr_capacity'] = None if nbr is None else int(nbr.idx.shape[-1])
    print(json.dumps(row), flush=True)


def worker(n, quick, models):
  import jax
  jax.config.update('jax_enable_x64', True)
  import numpy as np
  from foam_md import bubbles, structures
  from foam_md.scene import Scene
  if n == 13:
    atoms = structures.fcc_cluster(0.2)
    R, radii, _ = bubbles.to_arrays(atoms)
    R[0] += [0.08, 0.05, -0.03]
    measure(13, None, R, radii, None, 'outer', [m for m in models if m != 'jax_md'], 0.)
  for lf in ((0.2, 0.1) if n != 13 else ()):
    R, radii, box = bubbles.to_arrays(structures.random_packing(n, lf, 0.1, seed=0))
    relax_steps = (1000 if quick else 3000) if n <= 10_000 else 1000
    cache = Path(os.environ.get('TMPDIR', '/tmp')) / f'foam_md_bench_R_{n}_{lf}_{relax_steps}.npy'
    relax_s = 0.
    if cache.exists():
      R = np.load(cache)
    else:
      # a bounded Durian relaxation, so that the Morse-Witten model has a
      # solution; a wide skin, because a jax-md cell-list rebuild costs ~30 us
      # per bubble here and a random start moves every bubble
      durian = Scene(R, radii, box, make_model('durian'), skin=1.0)
      t = time.perf_counter()
      res = durian.equilibrate(max_steps=relax_steps, chunk=500, force_tol=1e-6)
      relax_s = time.perf_counter() - t
      R = np.asarray(res.position)
      np.save(cache, R)
    # Morse-Witten: not at 10^5 (see fcc_worker), nor at liquid fraction 0.1
    # beyond 10^3, where (as fcc below 0.151) it has no solution and each
    # evaluation runs to the Newton iteration bound
    use = [m for m in models if not (m == 'morse_witten' and (n >= 100_000 or (lf == 0.1 and n > 1000)))]
    measure(n, lf, R, radii, box, None, use, relax_s)
  rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
  print(json.dumps({'n': n, 'peak_rss_bytes': rss}), flush=True)


def fcc_worker(m, quick):
  """Durian and Morse-Witten on a periodic fcc crystal of 4 m^3 bubbles at
  liquid fraction 0.2, displaced by 0.01 at random."""
  import jax
  jax.config.update('jax_enable_x64', True)
  import numpy as np
  from foam_md import bubbles, structures
  atoms = structures.fcc_crystal(0.2, (m, m, m))
  atoms.positions += np.random.default_rng(0).normal(scale=0.01, size=atoms.positions.shape)
  R, radii, box = bubbles.to_arrays(atoms)
  measure(len(R), 'fcc 0.2', R, radii, box, None, ['durian', 'morse_witten'], 0.)
  rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
  print(json.dumps({'n': len(R), 'peak_rss_bytes': rss}), flush=True)


def _worker_records(arguments):
  """The JSON lines a worker subprocess of this script prints (each size in a
  process of its own, so that its peak memory is its own)."""
  out = subprocess.run([sys.executable, __file__] + arguments, capture_output=True, text=True,
                       cwd=ROOT)
  if out.returncode:
    print(out.stderr[-3000:], file=sys.stderr)
  return [json.loads(line) for line in out.stdout.splitlines() if line.startswith('{')]


def fcc_scaling(ms):
  """Time per force evaluation and FIRE step against N on fcc crystals (no
  relaxation needed, so N up to ~10^5 fits in minutes), and the exponent of a
  least-squares fit of log time against log N over the sizes >= 4000."""
  import numpy as np
  rows = []
  for m in ms:
    rows += [d for d in _worker_records(['--fcc-worker', str(m), '--quick']) if 'model' in d]
  print('| N | model | force eval (ms) | MW warm force (ms) | FIRE step (ms) | step / Durian |')
  print('|---|---|---|---|---|---|')
  durian = {r['n']: r['step_s'] for r in rows if r['model'] == 'durian'}
  for r in rows:
    warm = f"{r['force_warm_s'] * 1e3:.3g}" if 'force_warm_s' in r else '-'
    ratio = f"{r['step_s'] / durian[r['n']]:.0f}" if r['model'] != 'durian' else '-'
    print(f"| {r['n']} | {r['model']} | {r['force_s'] * 1e3:.3g} | {warm} | {r['step_s'] * 1e3:.3g} | {ratio} |")
  for model in ('durian', 'morse_witten'):
    for key in ('force_s', 'step_s'):
      pts = [(r['n'], r[key]) for r in rows if r['model'] == model and r['n'] >= 4000]
      if len(pts) >= 2:
        n, t = np.log(np.array(pts)).T
        print(f'{model} {key[:-2]}: exponent {np.polyfit(n, t, 1)[0]:.2f} '
              f'(N = {", ".join(str(p[0]) for p in pts)})')


# ----------------------------------------------------------------- start-up
def _python(code, env=None):
  t = time.perf_counter()
  out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                       env={**os.environ, **(env or {})}, cwd=ROOT)
  if out.returncode:
    raise RuntimeError(out.stderr)
  return time.perf_counter() - t, out.stdout


IMPORTS = r'''
import time, sys
t0 = time.perf_counter()
import jax
t1 = time.perf_counter()
{pre}
t2 = time.perf_counter()
import foam_md.app.runner
t3 = time.perf_counter()
print(t1 - t0, t2 - t1, t3 - t2, 'foam_md.viz.shapes' in sys.modules, 'jax_md.energy' in sys.modules)
'''


def startup(quick):
  rows = []
  for label, pre in (('lean jax-md import (foam_md)', ''), ('import jax_md first', 'import jax_md')):
    best = None
    for _ in range(1 if quick else 2):
      _, out = _python(IMPORTS.format(pre=pre))
      jax_s, pre_s, foam_s, shapes, energy = out.split()
      total = float(jax_s) + float(pre_s) + float(foam_s)
      if best is None or total < best['total_s']:
        best = dict(case=label, jax_s=float(jax_s), jax_md_s=float(pre_s), foam_md_s=float(foam_s),
                    total_s=total, shapes_loaded=shapes == 'True', jax_md_energy_loaded=energy == 'True')
    rows.append(best)
  cli = []
  cache = Path(os.environ.get('TMPDIR', '/tmp')) / 'foam_md_bench_cache'
  import shutil
  shutil.rmtree(cache, ignore_errors=True)
  for label, env in (('cold cache', {'FOAM_MD_CACHE': str(cache)}),
                     ('warm cache', {'FOAM_MD_CACHE': str(cache)}),
                     ('cache off', {'FOAM_MD_CACHE': 'off'})):
    out_dir = cache.parent / 'foam_md_bench_run'
    code = (f"import sys; from foam_md.app import cli; sys.exit(cli.main(['run', 'configs/mw_fcc_fixed_cage.toml', "
            f"'--out', {str(out_dir)!r}, '--force', '--quiet']))")
    wall, _ = _python(code, env)
    res = json.loads((out_dir / 'results.json').read_text())
    t = res['timings']
    cli.append(dict(case=label, wall_s=wall, structure_s=t.get('structure'),
                    run_with_compile_s=t.get('first_run_with_compile'), output_s=t.get('output'),
                    in_run_s=t.get('total_in_run'), steps=res['steps'], converged=res['converged'],
                    valid=res['valid']))
  return rows, cli


# ------------------------------------------------------------ skip savings
def savings(quick):
  import jax
  jax.config.update('jax_enable_x64', True)
  import numpy as np
  from foam_md import bubbles, structures
  from foam_md.external import Gravity, HarmonicCage
  from foam_md.interaction import stateless
  from foam_md.scene import Scene
  out = []
  cell = structures.fcc_cluster(0.2).positions.copy()
  cell[0] += [0.08, 0.05, -0.03]

  def eq_step_time(eq, R, steps=200, warm_steps=None, observers=(), **kw):
    for _ in range(2):  # compile the chunk, then the list update of a second run
      eq.run(R, max_steps=warm_steps or steps, **kw)
    t = time.perf_counter()
    r = eq.run(R, max_steps=steps, observers=observers, **kw)
    return (time.perf_counter() - t) / max(r.steps, 1)

  def step_time(scene, steps=200, chunk=None, record_every=None, observers=(), **kw):
    # dt 0.1 for both models, as these rows have always been measured
    eq = scene.equilibrator(chunk=chunk or steps, force_tol=1e-30, dt=0.1,
                            record_every=record_every)
    return eq_step_time(eq, scene.positions, steps, min(steps, chunk or steps), observers, **kw)

  for model in ('durian', 'morse_witten'):
    m = make_model(model)
    a = step_time(Scene(cell, 1.0, model=m, fixed='outer', neighbor_list=False))
    b = step_time(Scene(cell, 1.0, model=m, fixed='outer', neighbor_list=True))
    out.append(dict(saving=f'all pairs instead of a neighbour list, 13-cell {model}',
                    with_s=a, without_s=b))
  box = np.eye(3) * 40.
  a = step_time(Scene(cell, 1.0, model=make_model('durian'), fixed='outer'))
  b = step_time(Scene(cell + 20., 1.0, box, model=make_model('durian'), fixed='outer'))
  out.append(dict(saving='free space instead of a (large) periodic box, 13-cell durian',
                  with_s=a, without_s=b))
  a = step_time(Scene(cell, 1.0, model=make_model('durian'), fixed='outer'))
  b = step_time(Scene(cell, 1.0, model=make_model('durian'), fixed='outer',
                      externals=[Gravity(bond_number=0.0), HarmonicCage(r0=100.)]))
  out.append(dict(saving='no undeclared external terms (vs zero gravity + inert cage), 13-cell durian',
                  with_s=a, without_s=b))
  # fixed bubbles: the free mask zeroes rows after the gradient; measure what
  # moving every bubble (no mask) costs in steps to converge instead
  s_fixed = Scene(cell, 1.0, model=make_model('morse_witten'), fixed='outer')
  s_free = Scene(cell, 1.0, model=make_model('morse_witten'), externals=[HarmonicCage(r0=2.5)])
  a = step_time(s_fixed)
  b = step_time(s_free)
  out.append(dict(saving='fixed cage (12 bubbles held) vs all 13 free in a cage, 13-cell morse_witten, per step',
                  with_s=a, without_s=b))
  # pairs of two fixed bubbles: left out of the minimiser's Durian energy
  # (smap.bond over the other pairs; a masked neighbour list) vs the full energy
  from foam_md.equilibrate import Equilibrator

  slab_n = 1000 if not quick else 300
  slab_R, slab_radii, slab_box = bubbles.to_arrays(structures.random_packing(slab_n, 0.2, 0.1, seed=2))
  slab_R = np.asarray(Scene(slab_R, slab_radii, slab_box, make_model('durian')).equilibrate(
      max_steps=300, force_tol=1e-6).position)
  slab_fixed = slab_R[:, 2] % slab_box[2, 2] < 0.75 * slab_box[2, 2]
  for label, sc in (('13-cell durian, 12 of 13 fixed', Scene(cell, 1.0, model=make_model('durian'), fixed='outer')),
                    (f'N={slab_n} durian periodic, 3/4 fixed (a slab)',
                     Scene(slab_R, slab_radii, slab_box, make_model('durian'), fixed=slab_fixed))):
    a = step_time(sc)
    full = stateless(sc.energy_fn, uses_neighbor=True)
    b = eq_step_time(Equilibrator(full, sc.space.shift, sc.radii, sc.free, force_tol=1e-30,
                                  chunk=200, neighbor_fn=sc.neighbor_fn, dt=0.1), sc.positions)
    out.append(dict(saving=f'pairs of two fixed bubbles left out, {label}, per step',
                    with_s=a, without_s=b))
  n = 1000 if not quick else 300
  atoms = structures.random_packing(n, 0.2, 0.1, seed=1)
  R, radii, box = bubbles.to_arrays(atoms)
  sc = Scene(R, radii, box, make_model('durian'))
  a = step_time(sc, steps=500, chunk=500)
  frames = []
  b = step_time(sc, steps=500, chunk=500, record_every=1,
                observers=[lambda report: frames.extend(f.position for f in report.frames)])
  out.append(dict(saving=f'energy and frame only every 500 steps instead of every step '
                         f'(recorded in the chunk), N={n} durian',
                  with_s=a, without_s=b))
  # one compilation across an r0 sweep
  pair = structures.bubble_pair(2.0).positions
  values = np.linspace(0.5, 0.99, 5 if quick else 13)
  t = time.perf_counter()
  sc = Scene(pair, 1.0, model=make_model('morse_witten'), externals=[HarmonicCage(r0=0.9)])
  for r0 in values:
    sc.equilibrate(force_tol=1e-12, r0=r0)
  a = (time.perf_counter() - t) / len(values)
  t = time.perf_counter()
  for r0 in values:
    Scene(pair, 1.0, model=make_model('morse_witten'), externals=[HarmonicCage(r0=float(r0))]).equilibrate(force_tol=1e-12)
  b = (time.perf_counter() - t) / len(values)
  out.append(dict(saving=f'one compilation for an r0 sweep ({len(values)} points), per point incl. compile',
                  with_s=a, without_s=b))
  # the sweep as one vmapped batch against one compilation run point by point
  for model in ('durian', 'morse_witten'):
    for points in (5, 64):
      values = np.linspace(0.5, 0.99, points)
      t = time.perf_counter()
      sc = Scene(pair, 1.0, model=make_model(model), externals=[HarmonicCage(r0=0.9)])
      sc.equilibrate_batch(force_tol=1e-12, r0=values)
      a = (time.perf_counter() - t) / points
      t = time.perf_counter()
      sc = Scene(pair, 1.0, model=make_model(model), externals=[HarmonicCage(r0=0.9)])
      for r0 in values:
        sc.equilibrate(force_tol=1e-12, r0=r0)
      b = (time.perf_counter() - t) / points
      out.append(dict(saving=f'r0 sweep as one vmapped batch vs one compilation point by point, '
                             f'2-bubble {model}, {points} points, per point incl. compile',
                      with_s=a, without_s=b))
  for row in out:
    print(json.dumps(row), flush=True)
  return out


# ------------------------------------------------------------------- tables
def fit_exponent(ns, ts):
  import numpy as np
  ns, ts = np.asarray(ns, float), np.asarray(ts, float)
  keep = ns >= 1000
  if keep.sum() < 2:
    return None
  return float(np.polyfit(np.log(ns[keep]), np.log(ts[keep]), 1)[0])


def machine():
  import platform
  import jax
  cpu = platform.processor()
  try:
    for line in open('/proc/cpuinfo'):
      if line.startswith('model name'):
        cpu = line.split(':', 1)[1].strip()
        break
  except OSError:
    pass
  return f'{os.cpu_count()} cores, {cpu}, Python {platform.python_version()}, JAX {jax.__version__}'


def report(rows, rss, start, cli, saves):
  lines = []
  p = lines.append
  p(f'machine: {machine()}')
  p('')
  p('| N | phi | model | force eval (ms) | MW warm force (ms) | FIRE step (ms) | step / jax-md | '
    'step / Durian | compile (s) | chunk memory (MB) | valid |')
  p('|---|---|---|---|---|---|---|---|---|---|---|')
  index = {(r['n'], r['liquid_fraction'], r['model']): r for r in rows}
  for r in rows:
    base = index.get((r['n'], r['liquid_fraction'], 'jax_md'))
    dur = index.get((r['n'], r['liquid_fraction'], 'durian'))
    vs_base = f"{r['step_s'] / base['step_s']:.2f}" if base else '-'
    vs_dur = f"{r['step_s'] / dur['step_s']:.2f}" if dur and r['model'] == 'morse_witten' else '-'
    warm = f"{r['force_warm_s'] * 1e3:.3g}" if 'force_warm_s' in r else '-'
    mem = f"{r['chunk_bytes'] / 2 ** 20:.0f}" if r.get('chunk_bytes') else '-'
    comp = r['force_compile_s'] + r['init_compile_s'] + r['chunk_compile_s']
    phi = '-' if r['liquid_fraction'] is None else r['liquid_fraction']
    p(f"| {r['n']} | {phi} | {r['model']} | {r['force_s'] * 1e3:.3g} | {warm} | "
      f"{r['step_s'] * 1e3:.3g} | {vs_base} | {vs_dur} | {comp:.1f} | {mem} | {r.get('valid', '-')} |")
  p('')
  p('Peak RSS per process: ' +
    ', '.join(f'N={k[0]} {k[1]}: {b / 2 ** 20:.0f} MB' for k, b in sorted(rss.items(), key=str)))
  p('')
  p('Fitted exponent of time against N (N >= 1000):')
  p('')
  p('| model | phi | force eval exponent | step exponent |')
  p('|---|---|---|---|')
  for model in ('jax_md', 'durian', 'morse_witten'):
    for lf in (0.2, 0.1, 'fcc 0.2'):
      sel = sorted([r for r in rows if r['model'] == model and r['liquid_fraction'] == lf],
                   key=lambda r: r['n'])
      ef = fit_exponent([r['n'] for r in sel], [r['force_s'] for r in sel])
      es = fit_exponent([r['n'] for r in sel], [r['step_s'] for r in sel])
      if lf == 'fcc 0.2':
        sel = sorted([r for r in rows if r['model'] == model and r['liquid_fraction'] in (0.2, lf)
                      and (r['liquid_fraction'] == lf or r['n'] < 100_000)], key=lambda r: r['n'])
        ef = fit_exponent([r['n'] for r in sel], [r['force_s'] for r in sel])
        es = fit_exponent([r['n'] for r in sel], [r['step_s'] for r in sel])
        lf = '0.2 random, fcc at 10^5'
      if ef is not None:
        p(f'| {model} | {lf} | {ef:.2f} | {es:.2f} |')
  if start:
    p('')
    p('Start-up (imports, s):')
    p('')
    p('| case | import jax | import jax_md | import foam_md.app.runner | total | shapes loaded | jax_md.energy loaded |')
    p('|---|---|---|---|---|---|---|')
    for r in start:
      p(f"| {r['case']} | {r['jax_s']:.2f} | {r['jax_md_s']:.2f} | {r['foam_md_s']:.2f} | {r['total_s']:.2f} | "
        f"{r['shapes_loaded']} | {r['jax_md_energy_loaded']} |")
    p('')
    p('`foam-md run configs/mw_fcc_fixed_cage.toml` in phases (s):')
    p('')
    p('| compilation cache | wall (process) | structure | compile + run | output | steps | converged, valid |')
    p('|---|---|---|---|---|---|---|')
    for r in cli:
      p(f"| {r['case']} | {r['wall_s']:.2f} | {r['structure_s']:.3f} | {r['run_with_compile_s']:.2f} | "
        f"{r['output_s']:.3f} | {r['steps']} | {r['converged']}, {r['valid']} |")
  if saves:
    p('')
    p('What a scene skips (time per step, or per sweep point):')
    p('')
    p('| saving | with (ms) | without (ms) | factor |')
    p('|---|---|---|---|')
    for r in saves:
      p(f"| {r['saving']} | {r['with_s'] * 1e3:.3g} | {r['without_s'] * 1e3:.3g} | "
        f"{r['without_s'] / r['with_s']:.2f} |")
  return '\n'.join(lines)


def main():
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument('--quick', action='store_true', help='N <= 1000, fewer repeats')
  ap.add_argument('--sizes', type=int, nargs='*', help='override the sizes')
  ap.add_argument('--json', help='write every measurement here')
  ap.add_argument('--skip-startup', action='store_true')
  ap.add_argument('--skip-savings', action='store_true')
  ap.add_argument('--worker', type=int, help=argparse.SUPPRESS)
  ap.add_argument('--models', default='durian,morse_witten', help=argparse.SUPPRESS)
  ap.add_argument('--savings-worker', action='store_true', help=argparse.SUPPRESS)
  ap.add_argument('--fcc-worker', type=int, help=argparse.SUPPRESS)
  ap.add_argument('--fcc-scaling', type=int, nargs='*', metavar='M',
                  help='only the scaling on fcc crystals of 4 M^3 bubbles (e.g. 6 10 15 22)')
  args = ap.parse_args()
  if args.fcc_scaling is not None:
    return fcc_scaling(args.fcc_scaling or [6, 10, 15, 22])
  if args.worker:
    return worker(args.worker, args.quick, args.models.split(','))
  if args.fcc_worker:
    return fcc_worker(args.fcc_worker, args.quick)
  if args.savings_worker:
    savings(args.quick)
    return
  sizes = args.sizes or ([13, 1000] if args.quick else [13, 1000, 10_000, 100_000])
  rows, rss = [], {}
  flags = ['--quick'] if args.quick else []
  for n in sizes:
    # jax-md's baseline in a process of its own (its eval_shape cache trips
    # over a second neighbour list's array-valued static field)
    for models in ('durian,morse_witten', 'jax_md'):
      if n == 13 and models == 'jax_md':
        continue
      t = time.perf_counter()
      for d in _worker_records(['--worker', str(n), '--models', models] + flags):
        if 'peak_rss_bytes' in d:
          rss[(n, models)] = d['peak_rss_bytes']
        else:
          rows.append(d)
      print(f'N={n} {models}: {time.perf_counter() - t:.0f} s', file=sys.stderr, flush=True)
  for n in sizes:
    if n >= 100_000:
      # Morse-Witten at 10^5: an fcc crystal (30^3 cells, 108000 bubbles) with
      # small random displacements (a 1000-step Durian relaxation of a random
      # packing of 10^5 bubbles leaves overlaps without a Morse-Witten solution)
      for d in _worker_records(['--fcc-worker', '30'] + flags):
        if 'peak_rss_bytes' in d:
          rss[(d['n'], 'fcc')] = d['peak_rss_bytes']
        else:
          rows.append(d)
  start, cli = ([], []) if args.skip_startup else startup(args.quick)
  saves = []
  if not args.skip_savings:
    saves = _worker_records(['--savings-worker'] + flags)
  print(report(rows, rss, start, cli, saves))
  if args.json:
    Path(args.json).write_text(json.dumps(dict(rows=rows, rss={str(k): v for k, v in rss.items()}, startup=start, cli=cli,
                                               savings=saves, machine=machine()), indent=1))


if __name__ == '__main__':
  main()
