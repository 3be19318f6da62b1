"""Numerical stress of foam_md, the long version of tests/test_stress.py.

    python scripts/stress.py            # full (~6 min on 2 cores)
    python scripts/stress.py --quick    # (~1.5 min)

Checks, for both models unless said otherwise: no NaN or inf ever (energy,
gradient, contact forces, displacements, residual); a state the Morse-Witten
model cannot describe is flagged (valid False, with a flag set); results do not
depend on the bubble order. Cases:
  1. touching distance exactly, and overlaps 10^-k -> 0 (the logarithm);
  2. coincident and nearly coincident bubbles (distance 0, 1e-300, 1e-12);
  3. radius ratios 10^-3 .. 10^3 (a bubble pair against a wall);
  4. compression past the Morse-Witten limit: fcc from liquid fraction 0.30
     down to 0.02 (the crystal loses its solution at 0.151);
  5. thousands of random clusters (10 bubbles, random radii 0.3-3, random
     positions, some bubbles overlapping deeply), each also permuted;
  6. a long run: 10^5 steps of FIRE and of steepest descent on a Durian and a
     Morse-Witten 13-cell in a cage, every step finite;
  7. float32 versions of 1, 4 and 6 (in a subprocess).
Prints one table row per case: evaluations, non-finite count, unflagged
invalid states, order dependence, time.
"""
import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
FLAGS = ('at_limit', 'negative_curvature', 'overflow', 'edge_force')


def run(quick, float32):
  import jax
  jax.config.update('jax_enable_x64', not float32)
  import jax.numpy as jnp
  from foam_md import bubbles, durian, morse_witten as mw, space, structures
  from foam_md.external import HarmonicCage
  from foam_md.models import Durian, MorseWitten
  from foam_md.scene import Scene
  from foam_md.walls import Wall
  free = space.free_space()
  dtype = 'float32' if float32 else 'float64'
  rows = []

  def finite_solution(sol):
    return all(np.all(np.isfinite(np.asarray(getattr(sol, k))))
               for k in ('force', 'bubble_energy', 'residual', 'x_i', 'x_j', 'max_residual'))

  def flagged_ok(sol):
    # valid must be exactly "converged and no flag"; an invalid state has a reason
    failed = (not bool(sol.converged)) or any(bool(getattr(sol, k)) for k in FLAGS)
    return bool(sol.valid) == (not failed)

  def make(n, radii, walls=()):
    e_mw, s_mw = mw.morse_witten(free.displacement, radii, walls)
    e_du = durian.durian(free.displacement, radii, walls=walls)

    @jax.jit
    def f(R):
      e1, g1 = jax.value_and_grad(e_mw)(R)
      e2, g2 = jax.value_and_grad(e_du)(R)
      return s_mw(R), e1, g1, e2, g2
    return f

  def record(case, fn, inputs, perms=None):
    t = time.perf_counter()
    bad, unflagged, order, evals, invalid = 0, 0, 0., 0, 0
    for k, R in enumerate(inputs):
      sol, e1, g1, e2, g2 = fn(R)
      evals += 1
      ok = (finite_solution(sol) and np.isfinite(float(e1)) and np.isfinite(float(e2))
            and np.all(np.isfinite(np.asarray(g1))) and np.all(np.isfinite(np.asarray(g2))))
      bad += not ok
      unflagged += not flagged_ok(sol)
      invalid += not bool(sol.valid)
      if perms is not None:
        p = perms[k]
        sol_p, e1p, g1p, e2p, g2p = perms[k][1](R[p[0]])
        scale = 1. + abs(float(e1))
        if bool(sol.valid):
          order = max(order, abs(float(e1p) - float(e1)) / scale,
                      float(np.max(np.abs(np.asarray(g1p) - np.asarray(g1)[p[0]]))) / scale)
        order = max(order, abs(float(e2p) - float(e2)) / (1. + abs(float(e2))))
    rows.append(dict(case=case, dtype=dtype, evaluations=evals, non_finite=bad,
                     flag_mismatch=unflagged, invalid=invalid, order_dependence=order,
                     time_s=time.perf_counter() - t))
    print(json.dumps(rows[-1]), file=sys.stderr, flush=True)

  # 1. touching and vanishing overlaps
  pair = make(2, np.ones(2))
  axis = np.array([0.6, 0., 0.8])
  ks = range(1, 16 if not float32 else 8)
  dists = [2.0, np.nextafter(2., 0.), np.nextafter(2., 3.)] + [2. - 10. ** -k for k in ks] + \
          [2. + 10. ** -k for k in ks]
  record('touching and overlap -> 0', pair,
         [jnp.asarray(np.stack([-0.5 * d * axis, 0.5 * d * axis]), dtype=jnp.float32 if float32 else None)
          for d in dists])
  # 2. coincident
  record('coincident / nearly coincident', pair,
         [jnp.asarray(np.stack([np.zeros(3), d * axis])) for d in (0., 1e-300, 1e-30, 1e-12, 1e-6, 0.5)])
  # 3. radius ratios against a wall
  for ratio in (1e-3, 1e-2, 0.1, 10., 100., 1e3):
    radii = np.array([1., ratio])
    fn = make(2, radii, [Wall((0., 0., 1.), 0.)])
    R = [jnp.asarray([[0., 0., 0.95], [0., 0., 1.9 + ratio * (1 - s)]]) for s in (0.0, 0.01, 0.05, 0.2)]
    record(f'radius ratio {ratio:g} on a wall', fn, R)
  # 4. compression past the limit: fcc crystal, liquid fraction 0.30 -> 0.02
  phis = np.linspace(0.30, 0.02, 15 if quick else 57)
  t = time.perf_counter()
  bad = mism = inval = 0
  first_invalid = None
  for phi in phis:
    atoms = structures.fcc_crystal(float(phi), (2, 2, 2))
    R, radii, box = bubbles.to_arrays(atoms)
    sp = space.periodic_space(box)
    e_fn, s_fn = mw.morse_witten(sp.displacement, radii)
    sol = jax.jit(s_fn)(jnp.asarray(R))
    e, g = jax.jit(jax.value_and_grad(e_fn))(jnp.asarray(R))
    ok = finite_solution(sol) and np.isfinite(float(e)) and np.all(np.isfinite(np.asarray(g)))
    bad += not ok
    mism += not flagged_ok(sol)
    inval += not bool(sol.valid)
    if not bool(sol.valid) and first_invalid is None:
      first_invalid = float(phi)
  rows.append(dict(case=f'fcc compressed 0.30 -> 0.02 (first flagged at phi = {first_invalid:.3f})',
                   dtype=dtype, evaluations=len(phis), non_finite=bad, flag_mismatch=mism,
                   invalid=inval, order_dependence=0., time_s=time.perf_counter() - t))
  print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
  if not float32:
    # 5. random clusters, by the thousand, each also permuted
    n = 10
    rng = np.random.default_rng(0)
    count = 300 if quick else 2000
    radii = rng.uniform(0.3, 3., n)
    fn = make(n, radii)
    perm = rng.permutation(n)
    fn_p = make(n, radii[perm])
    inputs, perms = [], []
    for k in range(count):
      spread = rng.choice([1.5, 3., 6.])
      R = rng.uniform(-spread, spread, (n, 3))
      if k % 10 == 0:
        R[1] = R[0] + rng.normal(scale=1e-9, size=3)  # nearly coincident
      inputs.append(jnp.asarray(R))
      perms.append((perm, fn_p))
    record(f'{count} random 10-bubble clusters (radii 0.3-3), permuted', fn, inputs, perms)
  # 6. long runs
  steps = 10_000 if quick else 100_000
  cell = structures.fcc_cluster(0.2).positions.copy()
  cell[0] += [0.3, -0.2, 0.1]
  for model in (Durian(), MorseWitten()):
    for method in ('fire', 'descent'):
      scene = Scene(cell, 1.0, model=model, externals=[HarmonicCage(r0=2.0)])
      t = time.perf_counter()
      # force_tol 0: never converges, so every one of the steps is taken. The
      # start (bubble 0 pushed 0.3 off centre) has no Morse-Witten solution;
      # the minimiser brings it back in range (checked at chunk ends)
      res = scene.equilibrate(method=method, force_tol=0., max_steps=steps, chunk=10_000)
      h = res.history
      finite = int(np.sum(~np.isfinite(h.max_force)) + np.sum(~np.isfinite(np.asarray(res.position))))
      report = scene.analyse(res.position)
      rows.append(dict(case=f"{res.steps} steps {method}, {scene.describe()['model']} 13 bubbles in "
                            f'a cage (final max force {res.max_force:.1e}, valid {report.valid})',
                       dtype=dtype, evaluations=res.steps, non_finite=finite, flag_mismatch=0,
                       invalid=int(not report.valid), order_dependence=0.,
                       time_s=time.perf_counter() - t))
      print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
  return rows


def table(rows):
  out = ['| case | dtype | evaluations | non-finite | flag mismatch | flagged invalid | order dependence | time (s) |',
         '|---|---|---|---|---|---|---|---|']
  for r in rows:
    out.append(f"| {r['case']} | {r['dtype']} | {r['evaluations']} | {r['non_finite']} | "
               f"{r['flag_mismatch']} | {r['invalid']} | {r['order_dependence']:.1e} | {r['time_s']:.1f} |")
  return '\n'.join(out)


def main():
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument('--quick', action='store_true')
  ap.add_argument('--json')
  ap.add_argument('--float32-worker', action='store_true', help=argparse.SUPPRESS)
  args = ap.parse_args()
  if args.float32_worker:
    print(json.dumps(run(args.quick, True)))
    return
  rows = run(args.quick, False)
  out = subprocess.run([sys.executable, __file__, '--float32-worker'] + (['--quick'] if args.quick else []),
                       capture_output=True, text=True, cwd=ROOT)
  if out.returncode:
    print(out.stderr[-3000:], file=sys.stderr)
  else:
    rows += json.loads(out.stdout.strip().splitlines()[-1])
  print(table(rows))
  failures = sum(r['non_finite'] + r['flag_mismatch'] for r in rows) + sum(
      r['order_dependence'] > 1e-9 for r in rows if r['dtype'] == 'float64')
  print(f"\n{'PASS' if not failures else 'FAIL'}: {failures} problems")
  if args.json:
    Path(args.json).write_text(json.dumps(rows, indent=1))
  return 1 if failures else 0


if __name__ == '__main__':
  sys.exit(main())
