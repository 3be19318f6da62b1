"""Speed of foam_md.flow: a dynamics step against a FIRE step of the same scene.

    python scripts/bench_flow.py                 # N = 100, 300 (a few minutes on 2 cores)
    python scripts/bench_flow.py --sizes 1000    # the flow-curve size
    python scripts/bench_flow.py --steps 200 --sizes 100 --models durian

For each model and size: a relaxed random periodic packing (liquid fraction
0.25, polydispersity 0.1), then the wall time per step (best of 3 runs of
``--steps`` and of twice as many steps after a first, compiling run: the
difference over ``--steps``) of FIRE (``Scene.equilibrate``
with a force tolerance it never reaches) and of a steady shear at rate 1e-3
with each drag law (fixed dt: half the stability bound of the start, the
``dt`` column), all in this process; the ratio is the flow step over the
FIRE step. The last column estimates the wall time of a 10-rate flow curve
of strain 2 per rate (rates 0.02 / 2^k) at that size from the mean-field
step, at most 1e-3 strain per step. Float64.
"""
import argparse
import time

import jax

jax.config.update('jax_enable_x64', True)

import numpy as np  # noqa: E402

from foam_md import bubbles, flow, structures  # noqa: E402
from foam_md.models import Durian, MorseWitten  # noqa: E402
from foam_md.scene import Scene  # noqa: E402

MODELS = {'durian': Durian, 'morse_witten': MorseWitten}
LIQUID_FRACTION = 0.25


def best_of(fn, repeat=3):
  fn()  # compiles
  best = np.inf
  for _ in range(repeat):
    t = time.perf_counter()
    fn()
    best = min(best, time.perf_counter() - t)
  return best


def per_step(run, steps):
  """Wall time per step: the best time of ``2 steps`` less that of
  ``steps``, over ``steps`` (what a run costs besides, its start, the
  bound's estimate, compiled-program calls, drops out)."""
  return (best_of(lambda: run(2 * steps)) - best_of(lambda: run(steps))) / steps


def relaxed(name, n):
  R, radii, box = bubbles.to_arrays(structures.random_packing(n, LIQUID_FRACTION, 0.1, seed=1))
  scene = Scene(R, radii, box, MODELS[name]())
  if name == 'morse_witten':
    # Durian first: a random start overlaps far beyond Morse-Witten's range
    R = Scene(R, radii, box, Durian()).equilibrate(force_tol=1e-8).position
  result = scene.equilibrate(R, force_tol=1e-8)
  return scene, np.asarray(result.position)


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('--sizes', type=int, nargs='+', default=[100, 300])
  parser.add_argument('--models', nargs='+', default=['durian', 'morse_witten'])
  parser.add_argument('--steps', type=int, default=200)
  args = parser.parse_args()
  steps = args.steps
  rows = []
  for name in args.models:
    for n in args.sizes:
      scene, R = relaxed(name, n)
      fire = per_step(lambda k: scene.equilibrate(R, force_tol=1e-30, max_steps=k, chunk=k),
                      steps)
      times = {}
      probe = flow.FlowSettings(mode='steady', rate=1e-3, duration=1.)
      runner = flow.flow_runner(scene, probe)
      dt = 0.5 * runner.start_bound(runner.reference(R), probe.traced())
      for drag in ('mean_field', 'contact'):
        settings = flow.FlowSettings(mode='steady', rate=1e-3, duration=1., dt=dt, drag=drag,
                                     record_every=steps, chunk=2 * steps)
        times[drag] = per_step(lambda k: flow.run(scene, settings.replace(duration=k * dt), R),
                               steps)
      # 10 rates, strain 2 each: rates 0.02 / 2^k, steps of 1e-3 strain at most
      curve_steps = sum(2. / min(1e-3, 0.02 / 2 ** k * dt) for k in range(10))
      rows.append((name, n, scene.uses_neighbor_list, dt, fire, times['mean_field'],
                   times['contact'], curve_steps * times['mean_field'] / 60.))
  print(f'{"model":<13} {"N":>6} {"list":>5} {"dt":>7} {"FIRE ms":>9} {"mean-field ms":>14} {"ratio":>6} '
        f'{"contact ms":>11} {"ratio":>6} {"10-rate curve min":>18}')
  for name, n, nl, dt, fire, mf, cd, curve in rows:
    print(f'{name:<13} {n:>6} {str(nl):>5} {dt:>7.4f} {1e3 * fire:>9.3f} {1e3 * mf:>14.3f} {mf / fire:>6.2f} '
          f'{1e3 * cd:>11.3f} {cd / fire:>6.2f} {curve:>18.1f}')


if __name__ == '__main__':
  main()
