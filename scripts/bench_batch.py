"""Batched r0 sweeps (``[sweep] batch``): one batch of all points against the
batched sweep's parts of at most ``BATCH_POINTS`` (issue 23: one batch's time grew
faster than its point count). A Durian pair in a harmonic cage, float64; each
row runs after a warm-up of the same batch size (compile excluded), in one
process, so the ratio compares like with like.

    python scripts/bench_batch.py [points ...]    # default 250 1000 2000
"""
import sys
import time

import jax
import numpy as np

jax.config.update('jax_enable_x64', True)

from foam_md.app.jobs import BATCH_POINTS  # noqa: E402
from foam_md.external import HarmonicCage  # noqa: E402
from foam_md.scene import Scene  # noqa: E402

SETTINGS = dict(force_tol=1e-10, max_steps=100_000)


def timed(scene, r0):
  scene.equilibrate_batch(**SETTINGS, r0=r0)  # warm-up: compiles this batch size
  t = time.perf_counter()
  results = scene.equilibrate_batch(**SETTINGS, r0=r0)
  return time.perf_counter() - t, results


def main(counts):
  scene = Scene([[-1., 0., 0.], [1., 0., 0.]], 1.0, externals=[HarmonicCage(r0=0.7)])
  print(f'| points | one batch (s) | parts of <= {BATCH_POINTS} (s) | ratio | max position difference |')
  print('|---|---|---|---|---|')
  for n in counts:
    r0 = np.linspace(0.3, 0.9, n)
    whole, one = timed(scene, r0)
    parts = -(-n // BATCH_POINTS)
    size = -(-n // parts)
    t, split = 0., []
    for start in range(0, n, size):
      part = r0[start:start + size]
      dt, results = timed(scene, np.concatenate([part, np.repeat(part[-1:], size - len(part))]))
      t += dt
      split += results[:len(part)]
    # programs of two batch sizes: the same minimisation up to round-off
    diff = max(float(np.max(np.abs(a.position - b.position))) for a, b in zip(one, split))
    print(f'| {n} | {whole:.2f} | {t:.2f} | {whole / t:.2f} | {diff:.1e} |', flush=True)


if __name__ == '__main__':
  main([int(a) for a in sys.argv[1:]] or [250, 1000, 2000])
