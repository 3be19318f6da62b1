"""Cost of the elastic moduli against the relaxation they follow (issue 10, Speed).

A random polydisperse foam (``--n`` bubbles, polydispersity 0.1, liquid
fraction ``--liquid-fraction``) is relaxed as a run does it: Durian from the
random start; Morse-Witten from the Durian pre-relaxation of
``foam_md.app.jobs.start_positions`` (its time is listed apart). Both relax
to the model's default force tolerance (``Scene.equilibrate``), then their
moduli are computed (``foam_md.mechanics.moduli``). Each step runs
``--repeat`` times: the first call compiles, the later ones reuse the
compiled program (the best is listed). Prints a table with the ratio
moduli / relaxation.

    python scripts/bench_moduli.py [--n 1000] [--liquid-fraction 0.2] [--models durian,morse_witten]
    python scripts/bench_moduli.py --n 4000 --state end.npy    # a relaxed state, no relaxation
    python scripts/bench_moduli.py --n 10000 --state end.npy --no-colamd --repeat 1

Morse-Witten rows also give the moduli with SuperLU's default column
ordering (COLAMD, before issue 20) beside the symmetric minimum-degree
ordering ``mechanics.moduli`` uses now, in the same process, with the
largest relative difference of the moduli. ``--state``: the Morse-Witten
end state of ``scripts/bench_equilibrium.py`` at this ``--n`` (its foam:
liquid fraction 0.3, ``--save-dir``), whose moduli are timed without
relaxing (the relaxation's time is that script's).
"""
import argparse
import functools
import time
import types

import numpy as np
import jax

jax.config.update('jax_enable_x64', True)

from foam_md import bubbles, mechanics, precision, structures
from foam_md.models import Durian, MorseWitten
from foam_md.app.jobs import PRERELAX_FORCE_TOL, PRERELAX_MAX_STEPS
from foam_md.scene import Scene

MODELS = {'durian': Durian, 'morse_witten': MorseWitten}


def timed(fn):
  start = time.perf_counter()
  out = fn()
  return out, time.perf_counter() - start


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('--n', type=int, default=1000)
  parser.add_argument('--liquid-fraction', type=float, default=0.2)
  parser.add_argument('--polydispersity', type=float, default=0.1)
  parser.add_argument('--seed', type=int, default=0)
  parser.add_argument('--models', default='durian,morse_witten')
  parser.add_argument('--repeat', type=int, default=2)
  parser.add_argument('--state', help="a relaxed Morse-Witten state of bench_equilibrium's foam")
  parser.add_argument('--no-colamd', action='store_true',
                      help='with --state: time the moduli alone, without the COLAMD comparison '
                           '(for foams on the iterative route, where both would be MINRES)')
  args = parser.parse_args()
  if args.state:
    return from_state(args)

  atoms = structures.random_packing(args.n, args.liquid_fraction, args.polydispersity,
                                    seed=args.seed)
  R, radii, box = bubbles.to_arrays(atoms)
  print(f'{args.n} bubbles, liquid fraction {args.liquid_fraction}, polydispersity '
        f'{args.polydispersity}, seed {args.seed}', flush=True)
  pre = Scene(R, radii, box, Durian())
  pre_times = []
  for _ in range(args.repeat):
    start, t = timed(lambda: pre.equilibrate(
        force_tol=PRERELAX_FORCE_TOL[np.dtype(precision.default_dtype())],
        max_steps=PRERELAX_MAX_STEPS))
    pre_times.append(t)
  t_pre = min(pre_times)
  print(f'Durian pre-relaxation: {start.steps} steps, {pre_times} s (the first with compilation)',
        flush=True)
  rows = []
  for name in args.models.split(','):
    model = MODELS[name]()
    # Durian relaxes from the random start; Morse-Witten, whose contact
    # equations have no solution there, from the Durian pre-relaxation
    origin = R if name == 'durian' else np.asarray(start.position)
    scene = Scene(origin, radii, box, model)
    relax, mod = [], []
    for _ in range(args.repeat):
      result, t = timed(scene.equilibrate)
      relax.append(t)
    for _ in range(args.repeat):
      m, t = timed(functools.partial(mechanics.moduli, scene, result.position, result.neighbor))
      mod.append(t)
    if name == 'morse_witten':
      _, _, t_colamd, diff = compare_lu(scene, result.position, result.neighbor, args.repeat)
      print(f'morse_witten moduli with COLAMD (before issue 20): {t_colamd:.1f} s CPU (best), '
            f'largest relative difference {diff:.1e}', flush=True)
    analysis = scene.analyse(result.position, result.neighbor)
    # a Morse-Witten run's relaxation includes its Durian pre-relaxation
    whole = min(relax) + (0. if name == 'durian' else t_pre)
    rows.append((name, result.steps, relax, mod, whole))
    print(f'{name}: {result.steps} steps (converged {result.converged}, valid {analysis.valid}, '
          f'max force {result.max_force:.1e}, Z {analysis.contact_number:.3f}); '
          f'B {m.bulk:.4g} G {m.shear:.4g}, CG converged {m.converged}, '
          f'{len(m.rattlers)} rattlers; relax {relax} s, moduli {mod} s', flush=True)
  print()
  print('| model | relaxation steps | relax 1st (s) | relax best (s) | moduli 1st (s) '
        '| moduli best (s) | ratio 1st | ratio best | ratio to the whole relaxation, best |')
  print('|---|---|---|---|---|---|---|---|---|')
  for name, steps, relax, mod, whole in rows:
    print(f'| {name} | {steps} | {relax[0]:.1f} | {min(relax):.1f} | {mod[0]:.1f} '
          f'| {min(mod):.1f} | {mod[0] / relax[0]:.2f} | {min(mod) / min(relax):.2f} '
          f'| {min(mod) / whole:.2f} |')
  print(f'(1st: with compilation; best: compiled; ratio = moduli / relaxation; the Morse-Witten '
        f'relaxation starts from the Durian pre-relaxation, {t_pre:.1f} s more (best), which the '
        f'last column adds)')


def with_colamd(fn):
  """``fn()`` with ``mechanics``' sparse LU on SuperLU's default ordering
  (COLAMD, non-symmetric mode): the factorisation before issue 20."""
  real = mechanics.sparse_linalg
  mechanics.sparse_linalg = types.SimpleNamespace(splu=lambda A, **unused: real.splu(A))
  try:
    return fn()
  finally:
    mechanics.sparse_linalg = real


def compare_lu(scene, R, neighbor, repeat):
  """``(moduli, best CPU s now, best CPU s with COLAMD, largest relative
  difference)``: the two factorisations alternated ``repeat`` times, after
  a first call that compiles the local Hessians."""
  mechanics.moduli(scene, R, neighbor)
  now, before = [], []
  for _ in range(repeat):
    c = time.process_time()
    m = mechanics.moduli(scene, R, neighbor)
    now.append(time.process_time() - c)
    c = time.process_time()
    m0 = with_colamd(lambda: mechanics.moduli(scene, R, neighbor))
    before.append(time.process_time() - c)
  diff = float(np.abs(m.voigt - m0.voigt).max() / np.abs(m0.voigt).max())
  return m, min(now), min(before), diff


def from_state(args):
  """The moduli of a saved relaxed state, both factorisations."""
  import resource
  import sys
  from pathlib import Path
  sys.path.insert(0, str(Path(__file__).resolve().parent))
  from bench_equilibrium import foam_config
  from foam_md.app import jobs
  scene = jobs.build_scene(foam_config(MorseWitten(), args.n))
  R = jax.numpy.asarray(np.load(args.state))
  neighbor = scene.allocate(R)
  if args.no_colamd:
    return time_moduli(scene, R, neighbor, args.repeat)
  m, now, before, diff = compare_lu(scene, R, neighbor, args.repeat)
  print('| N | moduli CPU, symmetric ordering (s) | moduli CPU, COLAMD (s) | ratio | '
        'largest relative difference | converged | B | G | peak RSS (MB) |')
  print('|---|---|---|---|---|---|---|---|---|')
  print(f'| {args.n} | {now:.1f} | {before:.1f} | {before / now:.2f} | {diff:.1e} | '
        f'{m.converged} | {m.bulk:.5g} | {m.shear:.5g} | '
        f'{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} |')
  return 0


def time_moduli(scene, R, neighbor, repeat):
  """CPU and wall seconds of ``repeat`` calls of the moduli at ``R`` (the
  first compiles the local Hessians), and the route they took."""
  import resource
  route = 'LU'
  real = mechanics._minres

  def minres(*args):
    nonlocal route
    route = 'MINRES'
    return real(*args)
  mechanics._minres = minres
  print('| N | call | route | CPU (s) | wall (s) | converged | B | G | peak RSS (MB) |')
  print('|---|---|---|---|---|---|---|---|---|')
  try:
    for call in range(repeat):
      c, w = time.process_time(), time.perf_counter()
      m = mechanics.moduli(scene, R, neighbor)
      print(f'| {len(R)} | {"first (compiles)" if call == 0 else call + 1} | {route} | '
            f'{time.process_time() - c:.1f} | {time.perf_counter() - w:.1f} | {m.converged} | '
            f'{m.bulk:.6g} | {m.shear:.6g} | '
            f'{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} |', flush=True)
  finally:
    mechanics._minres = real
  return 0


if __name__ == '__main__':
  main()
