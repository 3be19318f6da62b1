"""Cold start of `foam-md run CONFIG`: every cache empty, against `import jax_md`.

Each measurement is a fresh Python process with the compilation cache off
(FOAM_MD_CACHE=off, no JAX cache directory), so nothing compiled earlier is
reused. Prints the wall time of the whole process, the compile seconds of
every jitted program (JAX's backend_compile events) and, in the same
environment, the time of `python -c "import jax_md"`. `--baseline DIR` runs
the same in another checkout of foam_md (e.g. `git worktree add /tmp/old REV`)
for a before/after table.

    python scripts/bench_cold_start.py configs/mw_fcc_fixed_cage.toml --repeat 3
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

# the child: run the CLI in-process and report the compile events
CHILD = r'''
import json, sys, tempfile, time
t0 = time.perf_counter()
from collections import defaultdict
import jax.monitoring
compiles = defaultdict(float)
def listen(event, duration, **kw):
  if event.endswith('backend_compile_duration'):
    compiles[kw.get('fun_name', '?')] += duration
jax.monitoring.register_event_duration_secs_listener(listen)
import foam_md.app.cli
code = foam_md.app.cli.main(['run', sys.argv[1], '--out', tempfile.mkdtemp(), '--force', '--quiet'])
print(json.dumps({'exit': code, 'wall': time.perf_counter() - t0, 'compiles': compiles}))
'''


def _env(checkout):
  env = {k: v for k, v in os.environ.items() if not k.startswith('JAX_COMPILATION_CACHE')}
  env.update(FOAM_MD_CACHE='off', PYTHONPATH=str(checkout))
  return env


def cold_run(config, checkout):
  out = subprocess.run([sys.executable, '-c', CHILD, str(Path(config).resolve())],
                       capture_output=True, text=True, env=_env(checkout), cwd=checkout,
                       check=True)
  return json.loads(out.stdout.strip().splitlines()[-1])


def import_jax_md(checkout):
  t = time.perf_counter()
  subprocess.run([sys.executable, '-c', 'import jax_md'], env=_env(checkout), check=True)
  return time.perf_counter() - t


def main():
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument('config')
  p.add_argument('--repeat', type=int, default=3)
  p.add_argument('--baseline', help='another foam_md checkout to measure the same way')
  args = p.parse_args()
  here = Path(__file__).resolve().parent.parent
  checkouts = [('this checkout', here)] + ([('baseline', Path(args.baseline))]
                                           if args.baseline else [])
  print('| checkout | wall (s), median of %d | compile sum (s) | import jax_md (s) |' % args.repeat)
  print('|---|---|---|---|')
  programs = {}
  for label, checkout in checkouts:
    runs = [cold_run(args.config, checkout) for _ in range(args.repeat)]
    imports = [import_jax_md(checkout) for _ in range(args.repeat)]
    walls = [r['wall'] for r in runs]
    best = min(runs, key=lambda r: r['wall'])
    programs[label] = best['compiles']
    print(f"| {label} | {statistics.median(walls):.2f} ({min(walls):.2f}-{max(walls):.2f}) | "
          f"{sum(best['compiles'].values()):.2f} | {statistics.median(imports):.2f} |")
  print('\ncompile seconds per jitted program (fastest run of each checkout):\n')
  print('| program | ' + ' | '.join(programs) + ' |')
  print('|---|' + '---|' * len(programs))
  names = sorted({n for c in programs.values() for n in c},
                 key=lambda n: -max(c.get(n, 0.) for c in programs.values()))
  for name in names:
    values = [programs[label].get(name) for label in programs]
    if max(v or 0. for v in values) >= 0.05:
      print(f'| {name} | ' + ' | '.join('-' if v is None else f'{v:.2f}' for v in values) + ' |')


if __name__ == '__main__':
  main()
