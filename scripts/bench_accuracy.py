"""Run time against error for every knob that trades one for the other.

    python scripts/bench_accuracy.py                 # table + bench_accuracy.png (~4 min)
    python scripts/bench_accuracy.py --quick         # fewer settings (~1.5 min)
    python scripts/bench_accuracy.py --png out.png --json out.json

Knobs and references (errors against the exact results of foam_md.analytic):
  * Morse-Witten solve tolerance ``tol`` and Newton iteration bound: energy per
    bubble of a periodic fcc crystal at liquid fraction 0.2 against the
    analytic crystal equation (solved with SciPy to 1e-15).
  * equilibration force tolerance ``force_tol``: two Morse-Witten bubbles in
    the harmonic cage (k_p = 1, r0 = 0.9) against the Lambert W position r*.
  * minimiser (FIRE, the original steepest descent, overdamped): same scene.
  * Morse-Witten ``step_tol`` (solve tolerance of a minimiser step relative
    to the last net force): a displaced fcc crystal relaxed to force_tol
    1e-10, energy per bubble against the analytic crystal.
  * float32 against float64: both scenes, in a float32 subprocess.
  * neighbour-list skin: a 1000-bubble Durian random packing relaxed to
    force_tol 1e-8, energy against a run with a tight force tolerance.
Wall times are after compilation (a warm-up run first); the default settings
are marked with *.
"""
import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from foam_md import analytic

ROOT = Path(__file__).resolve().parent.parent


def _time(fn, repeat=3):
  fn()
  best = float('inf')
  for _ in range(repeat):
    t = time.perf_counter()
    out = fn()
    best = min(best, time.perf_counter() - t)
  return best, out


def run_all(quick, float32=False):
  import jax
  jax.config.update('jax_enable_x64', not float32)
  import jax.numpy as jnp
  from foam_md import bubbles, structures
  from foam_md.external import HarmonicCage
  from foam_md.models import Durian, MorseWitten
  from foam_md.morse_witten import morse_witten
  from foam_md.scene import Scene
  from foam_md.space import periodic_space
  rows = []
  label = 'float32' if float32 else 'float64'
  # --- Morse-Witten solve tolerance and iterations: fcc crystal energy
  e_ref = analytic.fcc(0.2).energy
  R, radii, box = bubbles.to_arrays(structures.fcc_crystal(0.2, (2, 2, 2)))
  Rj = jnp.asarray(R)

  def solve(model):
    """The contact solve alone (as a scene of ``model`` makes it), its best
    time and its fcc energy per bubble."""
    _, solve_fn = morse_witten(periodic_space(box).displacement, radii, margin=model.margin,
                               tol=model.tol, max_iterations=model.max_iterations)
    solve_fn = jax.jit(solve_fn)
    t, sol = _time(lambda: jax.block_until_ready(solve_fn(Rj)))
    return t, sol, float(jnp.sum(sol.bubble_energy)) / len(R)
  tols = [1e-4, 1e-6, 1e-8, 1e-10, 1e-12] if not float32 else [1e-3, 1e-4, 1e-5, 1e-6]
  if quick:
    tols = tols[::2]
  default_tol = 1e-5 if float32 else 1e-12
  for tol in tols:
    t, sol, e = solve(MorseWitten(tol=tol))
    rows.append(dict(knob='MW solve tol', setting=f'{tol:g}', dtype=label, time_s=t,
                     error=abs(e - e_ref) / e_ref, error_kind='rel. fcc energy',
                     default=tol == default_tol, note=f'{int(sol.iterations)} Newton its'))
  for its in ([1, 2, 3, 5, 50] if not quick else [2, 50]):
    t, sol, e = solve(MorseWitten(max_iterations=its))
    rows.append(dict(knob='MW Newton iterations', setting=str(its), dtype=label, time_s=t,
                     error=abs(e - e_ref) / e_ref, error_kind='rel. fcc energy',
                     default=its == 50, note=f'valid={bool(sol.valid)}'))
  # --- equilibration force tolerance, minimiser: two bubbles in the cage
  r_ref = analytic.morse_witten_cage(0.9).position
  pair = structures.bubble_pair(2.0).positions
  scene = Scene(pair, 1.0, model=MorseWitten(), externals=[HarmonicCage(r0=0.9)])
  ftols = [1e-2, 1e-4, 1e-6, 1e-8, 1e-10, 1e-12] if not float32 else [1e-2, 1e-3, 1e-4, 1e-5]
  if quick:
    ftols = ftols[::2]
  default_ftol = 1e-5 if float32 else 1e-10
  for ftol in ftols:
    t, res = _time(lambda: scene.equilibrate(force_tol=ftol))
    r = float(np.mean(np.abs(np.asarray(res.position)[:, 0])))
    rows.append(dict(knob='force_tol', setting=f'{ftol:g}', dtype=label, time_s=t,
                     error=abs(r - r_ref), error_kind='|r - r*| (Lambert W)', default=ftol == default_ftol,
                     note=f'{res.steps} steps'))
  for method in ('fire', 'descent', 'overdamped'):
    t, res = _time(lambda: scene.equilibrate(method=method, force_tol=default_ftol, max_steps=20000),
                   repeat=1 if method != 'fire' else 3)
    r = float(np.mean(np.abs(np.asarray(res.position)[:, 0])))
    rows.append(dict(knob='minimiser', setting=method, dtype=label, time_s=t, error=abs(r - r_ref),
                     error_kind='|r - r*| (Lambert W)', default=method == 'fire',
                     note=f'{res.steps} steps, converged={res.converged}'))
  if float32:
    return rows
  # --- Morse-Witten step tolerance: a displaced fcc crystal relaxed back to
  # force_tol 1e-10, energy per bubble against the analytic crystal
  R, radii, box = bubbles.to_arrays(structures.fcc_crystal(0.2, (2, 2, 2)))
  R = R + np.random.default_rng(1).normal(scale=0.02, size=R.shape)
  for step_tol in ([0., 1e-3, 1e-1] if quick else [0., 1e-4, 1e-3, 1e-2, 1e-1]):
    scene = Scene(R, radii, box, MorseWitten(step_tol=step_tol))
    t, res = _time(lambda: scene.equilibrate(), repeat=1 if quick else 2)
    e = scene.analyse(res.position).energy['contacts'] / len(R)
    rows.append(dict(knob='MW step_tol', setting=f'{step_tol:g}', dtype=label, time_s=t,
                     error=abs(e - e_ref) / e_ref, error_kind='rel. fcc energy after relaxing',
                     default=step_tol == 1e-3,
                     note=f'{res.steps} FIRE steps, converged={res.converged}'))
  # --- neighbour-list skin: Durian random packing
  n = 300 if quick else 1000
  R, radii, box = bubbles.to_arrays(structures.random_packing(n, 0.2, 0.1, seed=3))
  tight = Scene(R, radii, box, Durian()).equilibrate(force_tol=1e-12, max_steps=200000)
  for skin in ([0.05, 0.2, 0.8] if quick else [0.05, 0.1, 0.2, 0.4, 0.8]):
    sc = Scene(R, radii, box, Durian(), skin=skin)
    t, res = _time(lambda: sc.equilibrate(force_tol=1e-8, max_steps=200000), repeat=1)
    rows.append(dict(knob='skin', setting=f'{skin:g}', dtype=label, time_s=t,
                     error=abs(res.energy - tight.energy) / abs(tight.energy),
                     error_kind='rel. energy vs tight run', default=skin == 0.2,
                     note=f'{res.steps} steps, {res.reallocations} reallocations'))
  return rows


def plot(rows, path):
  import matplotlib
  matplotlib.use('Agg')
  import matplotlib.pyplot as plt
  knobs = list(dict.fromkeys(r['knob'] for r in rows))
  fig, axes = plt.subplots(1, len(knobs), figsize=(3.6 * len(knobs), 3.4))
  for ax, knob in zip(np.atleast_1d(axes), knobs):
    for dtype, marker in (('float64', 'o'), ('float32', 's')):
      sel = [r for r in rows if r['knob'] == knob and r['dtype'] == dtype]
      if not sel:
        continue
      x = [r['time_s'] * 1e3 for r in sel]
      y = [max(r['error'], 1e-17) for r in sel]
      ax.plot(x, y, marker, label=dtype, ls='-' if knob not in ('minimiser', 'skin') else '')
      for r, xi, yi in zip(sel, x, y):
        ax.annotate(r['setting'] + ('*' if r['default'] else ''), (xi, yi), fontsize=7,
                    xytext=(3, 3), textcoords='offset points')
    ax.set_xscale('log')
    ax.set_yscale('log')
    ax.set_xlabel('wall time (ms)')
    ax.set_ylabel(sel[0]['error_kind'] if sel else 'error')
    ax.set_title(knob)
    ax.legend(fontsize=7)
  fig.tight_layout()
  fig.savefig(path, dpi=120)


def table(rows):
  out = ['| knob | setting | dtype | wall time (ms) | error | error against | note |',
         '|---|---|---|---|---|---|---|']
  for r in rows:
    out.append(f"| {r['knob']} | {r['setting']}{' *' if r['default'] else ''} | {r['dtype']} | "
               f"{r['time_s'] * 1e3:.3g} | {r['error']:.2e} | {r['error_kind']} | {r['note']} |")
  return '\n'.join(out)


def main():
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument('--quick', action='store_true')
  ap.add_argument('--png', default=str(ROOT / 'docs' / 'bench_accuracy.png'))
  ap.add_argument('--json')
  ap.add_argument('--float32-worker', action='store_true', help=argparse.SUPPRESS)
  args = ap.parse_args()
  if args.float32_worker:
    print(json.dumps(run_all(args.quick, float32=True)))
    return
  rows = run_all(args.quick)
  out = subprocess.run([sys.executable, __file__, '--float32-worker'] + (['--quick'] if args.quick else []),
                       capture_output=True, text=True, cwd=ROOT)
  if out.returncode:
    print(out.stderr[-3000:], file=sys.stderr)
  else:
    rows += json.loads(out.stdout.strip().splitlines()[-1])
  rows.sort(key=lambda r: (r['knob'], r['dtype']))
  print(table(rows))
  Path(args.png).parent.mkdir(parents=True, exist_ok=True)
  plot(rows, args.png)
  print(f'\nwrote {args.png}')
  if args.json:
    Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == '__main__':
  main()
