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
"""
import argparse
import functools
import time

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
  args = parser.parse_args()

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


if __name__ == '__main__':
  main()
