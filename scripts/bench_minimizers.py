"""Force evaluations to equilibrium: foam_md's FIRE against other minimisers.

    python scripts/bench_minimizers.py                    # N = 1000, seeds 0 1 2
    python scripts/bench_minimizers.py --n 300 --seeds 0 --methods fire lbfgs

What a relaxation costs is its number of force evaluations times the cost of
one; this script measures the first factor on the benchmark's random foam
(``scripts/bench_equilibrium.py``: Durian, liquid fraction 0.3, lognormal radii
of spread 0.1, periodic), from the packing to a largest net force of 1e-10,
for minimisers of well-kept libraries, none written here:

- ``fire``: foam_md's run (jax-md's FIRE, ``Scene.equilibrate``).
- ``fire2``: ASE's ``FIRE2`` (FIRE 2.0, Guenole et al. 2020) on
  :class:`foam_md.calculator.FoamCalculator`, with FIRE's time steps (0.1,
  at most 0.4) and ``maxstep`` lifted (ASE's caps the whole system's
  displacement at 0.2 a step). At N = 1000 it did not relax this foam either
  way: 12000 evaluations left the largest force at 2.6e-2, and 30000 with
  ASE's defaults (steps up to 1.0) at 1e-2.
- ``precon_fire``: ASE's ``PreconFIRE`` with its ``Exp`` preconditioner (a
  graph Laplacian of the bubbles' neighbours, Packwood et al. 2016) on the
  same calculator, without its Armijo test (two energies a step). It is
  slow here (the preconditioner is rebuilt in Python). jax-md's
  ``precon_fire_descent`` builds a dense ``[n, n]`` graph: 80 GB at 10^5
  bubbles.
- ``lbfgs``, ``cg``: SciPy's L-BFGS-B and nonlinear CG on the jitted energy and
  gradient; ``newton``: SciPy's ``trust-krylov`` with jitted Hessian-vector
  products (``jax.jvp`` of the gradient), each product counted as one
  evaluation.

Per method and seed: the evaluations until the largest net force first fell
below 1e-4, 1e-7 and 1e-10 ('-': not within the budget, or the method stopped
first: the energy-based line searches of SciPy and ASE cannot resolve the
energy change of a step once the force is ~1e-8, 1e-16 of the energy), the
last largest force, the energy there and the CPU seconds. Seeds give
different packings; each method ends in a local minimum of its own.
"""
import argparse
import time

TOLS = (1e-4, 1e-7, 1e-10)


class Counter:
  """Evaluations and the largest net force after each, with the first
  evaluation at which it fell below each of :data:`TOLS`."""

  def __init__(self):
    self.n, self.first, self.last, self.energy = 0, {}, None, None

  def add(self, max_force, energy, evaluations=1):
    self.n += evaluations
    self.last, self.energy = max_force, energy
    for tol in TOLS:
      if max_force < tol and tol not in self.first:
        self.first[tol] = self.n

  def done(self):
    return TOLS[-1] in self.first


class Converged(Exception):
  """Raised from a callback to stop a SciPy minimiser at the tolerance."""


def packing(n, seed):
  from foam_md.app import jobs
  from foam_md.models import Durian
  from bench_equilibrium import foam_config
  return jobs.build_scene(foam_config(Durian(), n, seed))


def run_fire(scene, budget, counter):
  import numpy as np
  result = scene.equilibrate(force_tol=TOLS[-1], max_steps=budget, progress=False)
  # a step's force is its one evaluation; a run to a tolerance stops at the
  # first step whose largest force is at most that (its history's step)
  history = result.history
  for tol in TOLS:
    reached = np.flatnonzero(history.max_force <= tol)
    if reached.size:
      counter.first[tol] = int(history.step[reached[0]])
  counter.n, counter.last, counter.energy = int(result.steps), result.max_force, float(result.energy)


def run_ase(scene, budget, counter, name):
  import numpy as np
  from ase.optimize import FIRE2
  from ase.optimize.precon import Exp, PreconFIRE
  from foam_md.calculator import FoamCalculator
  atoms = scene.to_atoms()
  calc = FoamCalculator(scene.model)
  calculate = calc.calculate

  def counted(*args, **kwargs):
    calculate(*args, **kwargs)
    F = calc.results['forces']
    counter.add(float(np.linalg.norm(F, axis=1).max()), calc.results['energy'])
  calc.calculate = counted
  atoms.calc = calc
  if name == 'fire2':
    dyn = FIRE2(atoms, logfile=None, dt=0.1, dtmax=0.4, maxstep=1e9)
  else:
    dyn = PreconFIRE(atoms, precon=Exp(), logfile=None, use_armijo=False)
  for _ in dyn.irun(fmax=TOLS[-1], steps=budget):
    if counter.n >= budget:
      break


def run_scipy(scene, budget, counter, name):
  import numpy as np
  import jax
  import jax.numpy as jnp
  import scipy.optimize
  from foam_md.durian import durian
  n = scene.n
  # all pairs: SciPy's steps may move bubbles past any neighbour list's skin
  energy = durian(scene.space.displacement, scene.radii, k=scene.model.k, alpha=scene.model.alpha)
  value_and_grad = jax.jit(jax.value_and_grad(lambda x: energy(jnp.reshape(x, (n, 3)))))
  hvp = jax.jit(lambda x, v: jax.jvp(jax.grad(lambda y: energy(jnp.reshape(y, (n, 3)))),
                                     (x,), (v,))[1])

  def fun(x):
    e, g = value_and_grad(jnp.asarray(x))
    g = np.asarray(g)
    counter.add(float(np.linalg.norm(g.reshape(n, 3), axis=1).max()), float(e))
    return float(e), g

  def hessp(x, v):
    counter.n += 1
    return np.asarray(hvp(jnp.asarray(x), jnp.asarray(v)))

  def callback(*args):
    if counter.done() or counter.n >= budget:
      raise Converged
  x0 = np.asarray(scene.positions).ravel()
  options = {'lbfgs': ('L-BFGS-B', dict(maxiter=budget, maxfun=budget, ftol=0., gtol=1e-14)),
             'cg': ('CG', dict(maxiter=budget, gtol=1e-14)),
             'newton': ('trust-krylov', dict(maxiter=budget, gtol=1e-14))}[name]
  try:
    scipy.optimize.minimize(fun, x0, jac=True, hessp=hessp if name == 'newton' else None,
                            method=options[0], callback=callback, options=options[1])
  except Converged:
    pass


METHODS = ('fire', 'fire2', 'precon_fire', 'lbfgs', 'cg', 'newton')


def main():
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument('--n', type=int, default=1000)
  p.add_argument('--seeds', type=int, nargs='+', default=[0, 1, 2])
  p.add_argument('--methods', nargs='+', default=list(METHODS), choices=METHODS)
  p.add_argument('--budget', type=int, default=12_000, help='evaluations per run at most')
  args = p.parse_args()
  import jax
  jax.config.update('jax_enable_x64', True)
  print(f'N = {args.n}, Durian, liquid fraction 0.3, force evaluations to a largest net force of')
  print('| seed | method | to 1e-4 | to 1e-7 | to 1e-10 | evaluations | last max force | energy | CPU (s) |')
  print('|---|---|---|---|---|---|---|---|---|')
  for seed in args.seeds:
    scene = packing(args.n, seed)
    for name in args.methods:
      counter, cpu = Counter(), time.process_time()
      if name == 'fire':
        run_fire(scene, args.budget, counter)
      elif name in ('fire2', 'precon_fire'):
        run_ase(scene, args.budget, counter, name)
      else:
        run_scipy(scene, args.budget, counter, name)
      marks = ' | '.join(str(counter.first.get(tol, '-')) for tol in TOLS)
      print(f'| {seed} | {name} | {marks} | {counter.n} | {counter.last:.2e} | '
            f'{counter.energy:.6f} | {time.process_time() - cpu:.1f} |', flush=True)


if __name__ == '__main__':
  main()
