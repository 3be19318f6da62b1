"""Where a Morse-Witten minimiser step spends its time, part by part.

    python scripts/profile_mw_step.py --n 1000
    python scripts/profile_mw_step.py --n 1000 --state END.npy --trace

Builds the benchmark foam (scripts/bench_equilibrium.py), pre-relaxes it
with Durian springs (as a run does) and runs ``--steps`` Morse-Witten FIRE
steps, or takes the positions of ``--state`` (a saved end state of
``bench_equilibrium.py --save-dir``). Then times, at a state moved from there
by a FIRE-sized step (best of ``--repeat`` calls, each part jitted alone,
CPU and wall milliseconds): the contact geometry, the slot table with its
couples, the Green's-function blocks, one Hessian-vector product, the warm
solve of one step (from the forces of the unmoved state, to the tolerance of
a step at a largest force of ``--force-scale``), the gradient of the energy
at fixed forces, the whole interaction step with its gradient, and a Durian
step for scale. Prints a Markdown table, with the slot capacity ``(k, m, e)``
and the candidates per bubble. ``--trace``: also the XLA operations that
take the most time in the whole step (JAX's profiler; exclusive time).
"""
import argparse
import collections
import glob
import gzip
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _best(fn, repeat):
  """Best ``(CPU, wall)`` seconds of ``repeat`` calls of ``fn`` after one."""
  import jax
  jax.block_until_ready(fn())
  cpu = wall = float('inf')
  for _ in range(repeat):
    c, w = time.process_time(), time.perf_counter()
    jax.block_until_ready(fn())
    cpu, wall = min(cpu, time.process_time() - c), min(wall, time.perf_counter() - w)
  return cpu, wall


def _top_operations(fn, calls, count=15):
  """``[(name, exclusive microseconds per call)]`` of the XLA operations of
  ``calls`` calls of ``fn`` under JAX's profiler (its Perfetto trace)."""
  import jax
  jax.block_until_ready(fn())
  with tempfile.TemporaryDirectory() as folder:
    with jax.profiler.trace(folder, create_perfetto_trace=True):
      for _ in range(calls):
        jax.block_until_ready(fn())
    (path,) = glob.glob(f'{folder}/**/*.trace.json.gz', recursive=True)
    with gzip.open(path) as handle:
      events = [e for e in json.load(handle)['traceEvents'] if e.get('ph') == 'X']
  threads = collections.defaultdict(list)
  for e in events:
    threads[e['pid'], e['tid']].append(e)
  exclusive = collections.Counter()
  for timeline in threads.values():
    timeline.sort(key=lambda e: (e['ts'], -e['dur']))
    stack = []
    for e in timeline:
      while stack and stack[-1]['ts'] + stack[-1]['dur'] <= e['ts']:
        stack.pop()
      if stack:
        exclusive[stack[-1]['name']] -= e['dur']
      exclusive[e['name']] += e['dur']
      stack.append(e)
  # the runtime's own frames (dispatch, waits) are not operations
  ops = [(name, t / calls) for name, t in exclusive.most_common()
         if not name.startswith(('$', 'Pjit', 'Thunk', 'Common', 'Slinky'))]
  return ops[:count]


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  p.add_argument('--n', type=int, default=1000)
  p.add_argument('--steps', type=int, default=300)
  p.add_argument('--state', help='positions [n, 3] (.npy) to profile at, instead of a relaxation')
  p.add_argument('--force-scale', type=float, default=1e-5)
  p.add_argument('--repeat', type=int, default=20)
  p.add_argument('--trace', action='store_true')
  args = p.parse_args(argv)
  import jax
  jax.config.update('jax_enable_x64', True)
  import jax.numpy as jnp
  import numpy as np
  from bench_equilibrium import foam_config
  from foam_md import contacts as contacts_lib
  from foam_md.app import jobs
  from foam_md.models import Durian, MorseWitten
  from foam_md.morse_witten import newton
  from foam_md.morse_witten.problem import contact_problem
  from foam_md.morse_witten.slots import build_slots
  from foam_md.scene import Scene

  model = MorseWitten()
  scene = jobs.build_scene(foam_config(model, args.n))
  durian = Scene(scene.positions, scene.radii, scene.space.box, Durian(), (), None,
                 scene.uses_neighbor_list, scene.skin)
  if args.state:
    R = np.load(args.state)
  else:
    R = np.asarray(durian.equilibrate(force_tol=jobs.PRERELAX_FORCE_TOL[np.dtype(np.float64)],
                                      progress=False).position)
    R = np.asarray(scene.equilibrate(R, force_tol=1e-10, max_steps=args.steps,
                                     progress=False).position)
  R = jnp.asarray(R)
  radii = jnp.asarray(scene.radii)
  n = args.n
  nbr = scene.allocate(R)
  disp = scene.space.displacement
  interaction = scene.parts.minimised
  state = interaction.init(R, nbr)
  apply = jax.jit(lambda R, s: interaction.apply(R, s, neighbor=nbr, force_scale=1e-12))
  state = apply(R, state)[1]
  k, m, e = state.capacity
  entry = jnp.arange(m) < jnp.sum(state.in_table)

  def geometry(R):
    i, j = contacts_lib.neighbor_pairs(nbr)
    return contacts_lib.all_contacts(disp, R, radii, i, j, (), model.margin)

  def table(R):
    """The state's [m] entries of the list at R."""
    sub = jax.tree_util.tree_map(lambda a: a[state.index], geometry(R))
    return sub.set(mask=sub.mask & entry)

  def problem_at(R):
    return contact_problem(table(R), state.slots, radii)
  moved = R + 1e-4 * jax.random.normal(jax.random.PRNGKey(0), R.shape)
  geometry_fn, table_fn, problem_fn = jax.jit(geometry), jax.jit(table), jax.jit(problem_at)
  slots_fn = jax.jit(lambda con: build_slots(con.set(mask=entry), n, k, e))
  problem = problem_fn(moved)
  tol = max(model.step_tol * args.force_scale, 1e-12)
  warm = jax.jit(lambda p, f: newton.solve(p, f, tol, 50, 200))
  res = warm(problem, state.force)
  hvp = jax.jit(lambda p, f, v: p.hvp(p.diag(f), v))
  grad_fn = jax.jit(jax.grad(lambda R: -problem_at(R).value(state.force)))

  @jax.jit
  def step(R):
    return jax.grad(lambda R: interaction.apply(R, state, neighbor=nbr,
                                                force_scale=args.force_scale)[0])(R)
  d_energy = durian.parts.minimised
  d_nbr = durian.allocate(R)
  d_state = d_energy.init(R, d_nbr)
  d_step = jax.jit(jax.grad(lambda R: d_energy.apply(R, d_state, neighbor=d_nbr)[0]))
  con = geometry_fn(R)
  counts = np.bincount(np.concatenate([np.asarray(con.i)[np.asarray(con.mask)],
                                       np.asarray(con.j)[np.asarray(con.mask)]]), minlength=n)
  rows = [
      ('contact geometry [c]', _best(lambda: geometry_fn(moved).overlap, args.repeat)),
      ('the table entries gathered [m]', _best(lambda: table_fn(moved).overlap, args.repeat)),
      ('slot table and couples (rebuilt only when the candidates change)',
       _best(lambda: slots_fn(table_fn(moved)).couple_of, args.repeat)),
      ("problem: geometry, gather, Green's-function blocks [n, k, k] from the couples [e]",
       _best(lambda: problem_fn(moved).G, args.repeat)),
      ('one Hessian-vector product of the solve',
       _best(lambda: hvp(problem, state.force, state.force), args.repeat)),
      (f'warm solve to {tol:g} ({int(res.iterations)} Newton, {int(res.cg_iterations)} CG)',
       _best(lambda: warm(problem, state.force).force, args.repeat)),
      ('gradient at fixed forces (geometry, blocks, derivative)',
       _best(lambda: grad_fn(moved), args.repeat)),
      (f'whole step: interaction + gradient, solve to {tol:g}',
       _best(lambda: step(moved), args.repeat)),
      ('Durian step (gradient)', _best(lambda: d_step(moved), args.repeat)),
  ]
  print(f'N = {n}, capacity (k, m, e) = {(k, m, e)}, list pairs c = {con.i.shape[0]}, '
        f'candidates per bubble: mean {counts.mean():.1f}, max {counts.max()}, force-carrying '
        f'contacts per bubble {2 * float(np.sum(np.asarray(state.force) > 0)) / n:.1f}')
  print('| part | CPU ms | wall ms |')
  print('|---|---|---|')
  for name, (cpu, wall) in rows:
    print(f'| {name} | {1e3 * cpu:.2f} | {1e3 * wall:.2f} |')
  if args.trace:
    print()
    print('| XLA operation of the whole step | exclusive us per step |')
    print('|---|---|')
    for name, us in _top_operations(lambda: step(moved), args.repeat):
      print(f'| {name} | {us:.0f} |')
  return 0


if __name__ == '__main__':
  sys.exit(main())
