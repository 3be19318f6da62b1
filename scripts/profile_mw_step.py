"""Where a Morse-Witten minimiser step spends its time, part by part.

    python scripts/profile_mw_step.py --n 1000

Builds the benchmark foam (scripts/bench_equilibrium.py), pre-relaxes it
with the pair law and runs ``--steps`` Morse-Witten FIRE steps, then times
(best CPU seconds of ``--repeat`` calls, each part jitted alone) at that
state: the contact geometry, the slot table, the Green's-function table, the
warm solve of one step (from the forces of a nearby state, to the step's
tolerance), the gradient of the energy at fixed forces, the whole
interaction step with its gradient, and a Durian step for scale. Prints a
Markdown table; the slot capacity and the candidates per bubble beside it.
"""
import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _best(fn, repeat):
  import jax
  jax.block_until_ready(fn())
  best = float('inf')
  for _ in range(repeat):
    c = time.process_time()
    jax.block_until_ready(fn())
    best = min(best, time.process_time() - c)
  return best


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  p.add_argument('--n', type=int, default=1000)
  p.add_argument('--steps', type=int, default=300)
  p.add_argument('--repeat', type=int, default=20)
  args = p.parse_args(argv)
  import jax
  jax.config.update('jax_enable_x64', True)
  import jax.numpy as jnp
  import numpy as np
  from bench_equilibrium import foam_config
  from foam_md import contacts as contacts_lib
  from foam_md.app import jobs
  from foam_md.models import Durian, MorseWitten, MorseWittenPairs
  from foam_md.morse_witten import newton
  from foam_md.morse_witten.problem import contact_problem
  from foam_md.morse_witten.slots import build_slots
  from foam_md.scene import Scene

  model = MorseWitten()
  scene = jobs.build_scene(foam_config(model, args.n))
  pre = Scene(scene.positions, scene.radii, scene.space.box, MorseWittenPairs(), (), None,
              scene.uses_neighbor_list, scene.skin)
  R = np.asarray(pre.equilibrate(force_tol=1e-8, max_steps=20_000, progress=False).position)
  R = np.asarray(scene.equilibrate(R, force_tol=1e-10, max_steps=args.steps,
                                   progress=False).position)
  R = jnp.asarray(R)
  radii = jnp.asarray(scene.radii)
  n = args.n
  nbr = scene.allocate(R)
  disp = scene.space.displacement
  margin = model.margin

  def geometry(R):
    i, j = contacts_lib.neighbor_pairs(nbr)
    return contacts_lib.all_contacts(disp, R, radii, i, j, (), margin)
  con = jax.jit(geometry)(R)
  counts = np.bincount(np.concatenate([np.asarray(con.i)[np.asarray(con.mask)],
                                       np.asarray(con.j)[np.asarray(con.mask)]]), minlength=n)
  state = scene.parts.minimised.init(R, nbr)
  k = state.capacity

  def slots_of(con):
    return build_slots(con, n, k)
  slots = jax.jit(slots_of)(con)
  problem_fn = jax.jit(lambda con, slots: contact_problem(con, slots, radii))
  problem = problem_fn(con, slots)
  f_star = newton.solve(problem, problem.initial_guess(), 1e-12, 50, 200).force
  # a nearby state: the last step's forces at positions moved by a FIRE-sized step
  moved = R + 1e-4 * jax.random.normal(jax.random.PRNGKey(0), R.shape)
  con2 = jax.jit(geometry)(moved)
  problem2 = problem_fn(con2, slots)
  warm = jax.jit(lambda p, f: newton.solve(p, f, 1e-9, 50, 200))
  res = warm(problem2, f_star)

  def value_grad(R, f):
    def energy(R):
      return -contact_problem(geometry(R), slots, radii).value(f)
    return jax.grad(energy)(R)
  grad_fn = jax.jit(value_grad)
  interaction = scene.parts.minimised
  state = jax.jit(interaction.apply)(R, state, neighbor=nbr, force_scale=1e-6)[1]

  @jax.jit
  def step(R, state):
    (e, new), g = jax.value_and_grad(lambda R: interaction.apply(R, state, neighbor=nbr,
                                                                 force_scale=1e-6),
                                     has_aux=True)(R)
    return g
  durian = Scene(scene.positions, scene.radii, scene.space.box, Durian(), (), None,
                 scene.uses_neighbor_list, scene.skin)
  d_energy = durian.parts.minimised
  d_nbr = durian.allocate(R)
  d_state = d_energy.init(R, d_nbr)
  d_step = jax.jit(jax.grad(lambda R: d_energy.apply(R, d_state, neighbor=d_nbr)[0]))
  hvp = jax.jit(lambda p, f, v: p.hvp(p.diag(f), v))

  rows = [
      ('contact geometry', _best(lambda: jax.jit(geometry)(moved).overlap, args.repeat)),
      ('slot table (rebuilt only when the candidates change)',
       _best(lambda: jax.jit(slots_of)(con2).contact, args.repeat)),
      ("Green's-function table [n, k, k]", _best(lambda: problem_fn(con2, slots).G, args.repeat)),
      ('one Hessian-vector product of the solve', _best(lambda: hvp(problem2, f_star, f_star),
                                                        args.repeat)),
      (f'warm solve to 1e-9 ({int(res.iterations)} Newton, {int(res.cg_iterations)} CG)',
       _best(lambda: warm(problem2, f_star).force, args.repeat)),
      ('gradient at fixed forces (geometry, table, backward)',
       _best(lambda: grad_fn(moved, f_star), args.repeat)),
      ('whole step: interaction + gradient, solve to 1e-9',
       _best(lambda: step(moved, state), args.repeat)),
      ('Durian step (gradient)', _best(lambda: d_step(moved), args.repeat)),
  ]
  print(f'N = {n}, slot capacity k = {k}, candidates per bubble: mean {counts.mean():.1f}, '
        f'max {counts.max()}, force-carrying contacts per bubble '
        f'{2 * float(np.sum(np.asarray(f_star) > 0)) / n:.1f}')
  print('| part | CPU ms |')
  print('|---|---|')
  for name, seconds in rows:
    print(f'| {name} | {1e3 * seconds:.2f} |')
  return 0


if __name__ == '__main__':
  sys.exit(main())
