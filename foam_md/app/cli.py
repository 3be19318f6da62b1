"""Command line: ``foam-md run | render | export | plot | examples``.

Exit statuses of ``foam-md run``: 0 when the run did what was asked
(converged and valid, or evaluated with ``max_steps = 0`` and valid), 1 when
it did not converge or a state is invalid, 2 for bad input: errors in the
input print one line (``foam-md: error: ...``) without a traceback, and
nothing is written; 130 (SIGINT) or 143 (SIGTERM), 128 + the signal's number
as a shell reports it, for a run stopped by a signal, which still writes
``results.json`` (``interrupted``: true) and ``history.csv`` for what it
did (:class:`foam_md.app.process.Interrupt`); a second signal, or one before the
run starts, ends it with one line and writes nothing more. ``run`` switches
the whole process to float64 (unless the config asks for float32) and on to
a persistent compilation cache (:mod:`foam_md.app.process`). Heavy modules are
imported only by the command that needs them, so ``foam-md --help`` is
instant.
"""
import argparse
import functools
import signal
import sys
import time
from pathlib import Path

from foam_md.errors import FoamInputError


def _run(args):
  from foam_md.app import config, examples, process
  args.config = examples.resolve(args.config)  # example:NAME, a shipped scene
  cfg = config.load(args.config)
  process.use_float64(not cfg.equilibrate.float32)
  process.enable_compilation_cache()
  from foam_md.app import runner, tasks
  out = Path(args.out) if args.out else Path('runs') / Path(args.config).stem
  log = (lambda line: None) if args.quiet else print
  connect = None
  if args.workers is not None or args.scheduler is not None:
    # the cluster starts once the config is checked
    connect = functools.partial(tasks.connect, args.workers, args.scheduler)
  results = runner.run_config(cfg, out, overwrite=args.force, log=log, config_path=args.config,
                              connect=connect, compilation_cache=connect is not None)
  if results['interrupted']:  # the one line of an interruption, as of an error: on stderr
    print(f'foam-md: {results["stop_reason"]}: stopped after {results["steps"]} steps, wrote '
          f'{out}/results.json, history.csv', file=sys.stderr)
  elif not args.quiet:
    t = results['timings']
    print(f'wrote {out}/results.json, history.csv'
          f'{", " + cfg.output.trajectory_file if cfg.output.trajectory_file else ""}'
          f'{", sweep.csv" if "sweep" in results else ""}'
          f'{", flow.csv" if "flow" in results else ""} '
          f'({t["total_in_run"]:.2f} s in the run, {time.perf_counter() - args.t0:.2f} s in all)')
  return exit_status(cfg, results)


def exit_status(cfg, results: dict) -> int:
  """0 when the run did what was asked (converged, or evaluated with
  ``max_steps = 0``) and every state is valid; 128 + the signal number when
  a signal stopped it; 1 otherwise (a flow that did not run to its end:
  it left the model's range, or a relaxation before it)."""
  if results.get('interrupted'):
    return 128 + signal.Signals[results['signal']].value
  done = results['converged'] or (cfg.equilibrate.max_steps == 0 and cfg.flow is None)
  return 0 if done and results['valid'] else 1


def _os_refusals(command):
  """A read-back command (render, export, plot) whose reading or writing the
  operating system refuses (an output below a regular file, an unwritable
  folder, an unreadable file) ends with one line naming the path."""
  @functools.wraps(command)
  def wrapped(args):
    try:
      return command(args)
    except OSError as error:
      where = error.filename if error.filename is not None else args.out
      why = error.strerror or str(error)
      if isinstance(error, FileExistsError) and not Path(where).is_dir():
        why = 'is a file, not a folder'  # met where a folder of the output's path should be
      raise FoamInputError(f'{where}: {why}') from None
  return wrapped


@_os_refusals
def _render(args):
  from foam_md.viz import render
  path = render.render_path(args.source, args.out, backend=args.backend,
                            subdivisions=args.subdivisions, capped=not args.uncapped,
                            overwrite=args.force)
  print(f'wrote {path}')
  return 0


@_os_refusals
def _export(args):
  from foam_md.viz import render, shapes
  scene = render.load_scene(args.source)
  with render.naming(scene, args.out):
    path = shapes.export_scene(scene, args.out, overwrite=args.force,
                               subdivisions=args.subdivisions, capped=not args.uncapped)
  print(f'wrote {path}')
  return 0


@_os_refusals
def _plot(args):
  from foam_md.viz import plots
  paths = plots.plot_run(args.run_dir, args.out, overwrite=args.force)
  print('wrote ' + ', '.join(str(p) for p in paths))
  return 0


def _mesh_command(sub, name, help, out_help, subdivisions, func):
  """A subcommand that builds bubble meshes from a run (render, export)."""
  cmd = sub.add_parser(name, help=help)
  cmd.add_argument('source', help='results.json, a run directory, or a trajectory (.extxyz, .gsd)')
  cmd.add_argument('--out', required=True, help=out_help)
  cmd.add_argument('--subdivisions', type=int, default=subdivisions,
                   help='icosphere subdivisions per bubble')
  cmd.add_argument('--uncapped', action='store_true', help='raw singular Morse-Witten shapes')
  cmd.add_argument('--force', action='store_true', help='overwrite the file')
  cmd.set_defaults(func=func)
  return cmd


def parser():
  from foam_md import __version__
  from foam_md.app import examples
  p = argparse.ArgumentParser(prog='foam-md', description='Wet foams on jax-md.')
  p.add_argument('--version', action='version', version=f'foam-md {__version__}')
  sub = p.add_subparsers(dest='command', required=True)
  run = sub.add_parser('run', help='equilibrate the scene of a TOML config')
  run.add_argument('config', help='scene config (.toml), or example:NAME for a shipped scene')
  run.add_argument('--out', help='run directory (default runs/<config name>)')
  run.add_argument('--force', action='store_true', help='overwrite outputs already there')
  run.add_argument('--quiet', action='store_true', help='print nothing but errors')
  where = run.add_mutually_exclusive_group()
  where.add_argument('--workers', type=int,
                     help="run the sweep's points on a local Dask cluster of this many "
                          'processes (resumable: complete points are skipped)')
  where.add_argument('--scheduler', help="run the sweep's points on the Dask cluster at this "
                                         'address (tcp://host:8786)')
  run.set_defaults(func=_run)
  ren = _mesh_command(sub, 'render', 'draw the bubbles of a results.json or trajectory',
                      'picture file (.png)', 3, _render)
  ren.add_argument('--backend', default='auto', choices=('auto', 'pyvista', 'matplotlib'))
  _mesh_command(sub, 'export', 'bubble meshes of a run as PLY, OBJ, glTF or GLB',
                'mesh file (.ply, .obj, .gltf, .glb)', 4, _export)
  plo = sub.add_parser('plot', help='convergence, structure and stress-strain plots of a run directory')
  plo.add_argument('run_dir')
  plo.add_argument('--out', help='directory for the plots (default: the run directory)')
  plo.add_argument('--force', action='store_true', help='overwrite existing plots')
  plo.set_defaults(func=_plot)
  exa = sub.add_parser('examples', help='list the shipped example scenes, or copy one out')
  exa.add_argument('name', nargs='?', help='the scene to copy')
  exa.add_argument('dest', nargs='?', help='file or folder to copy it to (default: here)')
  exa.set_defaults(func=examples.command)
  return p


def main(argv=None):
  t0 = time.perf_counter()
  args = parser().parse_args(argv)
  args.t0 = t0
  try:
    return args.func(args)
  except FoamInputError as error:
    print(f'foam-md: error: {error}', file=sys.stderr)
    return 2
  except KeyboardInterrupt:
    print('foam-md: interrupted', file=sys.stderr)
    return 128 + signal.SIGINT.value


if __name__ == '__main__':
  sys.exit(main())
