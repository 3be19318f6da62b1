"""Phase diagram of columnar foams: structure against D/d and axial pressure.

    python scripts/phase_diagram.py --quick     # 3 ratios, 1 pressure (minutes)
    python scripts/phase_diagram.py             # the full sweep (docs/columnar.md)

For each model (Durian, Morse-Witten), each D/d (cylinder over bubble
diameter) and each axial pressure p, a column of ``--bubbles`` equal bubbles
(R = 1) periodic along the tube's axis is relaxed at the axial force ``F = p
pi R_c^2`` (``foam_md.barostat.relax_at_pressure``: the period relaxes with
the bubbles, minimising the enthalpy ``H = E + F L``) from several starts:
random columns of ``--bubbles`` bubbles, the planar zigzag (D/d < 2), and
periodic approximants of the uniform hard-sphere columns nearest in D/d
(``foam_md.columnar.lattice_column``: as many bubbles per period as make the
twist nearly commensurate). Each start is taken through the pressures in
increasing order, each from the last one's state. The state of lowest
enthalpy per bubble is kept and its structure named from its contact network
(``foam_md.columnar.identify``). Writes to ``--out`` (default
docs/columnar/):

- ``phase_diagram.json``: every point (model, D/d, p, H/N, L/N, structure,
  valid, the start that won) and the timings;
- ``phase_diagram.png``: D/d against p, one panel per model, coloured by structure,
  with the low-pressure hard-sphere sequence of Mughal et al. (2012) beside it;
- ``structure_<model>_<name>.png``: a rendered picture of each structure
  found (Morse-Witten bubbles deformed, in a translucent tube), and the
  results.json dictionaries they were drawn from.

One scene (one compilation) serves every pressure of a start, and the
random starts of a D/d share one: the cylinder radius and the bubble count
are constants of the compiled energy, so a D/d sweep cannot be one vmapped
program.
"""
import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

# The uniform hard-sphere columns (Mughal et al. 2012, PRE 85 051305): the
# D/d at which each is the densest packing, computed here
# (foam_md.columnar.uniform_packing); the planar zigzag is densest up to
# 1 + sqrt(3)/2, and line slips fill the D/d between the uniform ones.
UNIFORM = [(2, 2, 0), (3, 2, 1), (3, 3, 0), (4, 2, 2), (4, 3, 1), (4, 4, 0), (5, 3, 2),
           (5, 4, 1), (5, 5, 0)]
ZIGZAG_LIMIT = 1. + np.sqrt(3.) / 2.


def hard_sphere_sequence():
  """``[(D/d, name)]`` of the uniform hard-sphere columns, by D/d."""
  from foam_md.columnar import uniform_packing
  rows = [(ZIGZAG_LIMIT, 'zigzag (up to)')]
  rows += [(uniform_packing(*t)[0], '(%d,%d,%d)' % t) for t in UNIFORM]
  return sorted(rows)


def parse():
  p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  p.add_argument('--quick', action='store_true', help='3 ratios, 1 pressure, 1 random start')
  p.add_argument('--ratios', type=float, nargs='+')
  p.add_argument('--pressures', type=float, nargs='+')
  p.add_argument('--models', nargs='+', default=['durian', 'morse_witten'])
  p.add_argument('--bubbles', type=int, default=12, help='bubbles per period')
  p.add_argument('--seeds', type=int, default=1, help='random starts per point')
  p.add_argument('--lattices', type=int, default=2,
                 help='approximants of the uniform columns nearest in D/d, as starts')
  p.add_argument('--reach', type=float, default=0.15,
                 help='largest D/d distance of a uniform column used as a start')
  p.add_argument('--min-period', type=float, default=5.5,
                 help='shortest box along the axis (R0; twice the interaction range at least)')
  p.add_argument('--out', type=Path, default=ROOT / 'docs' / 'columnar')
  p.add_argument('--force-tol', type=float, default=1e-9, help='of every relaxation (gamma R0)')
  p.add_argument('--pressure-tol', type=float, default=1e-6, help='relative, of the axial force')
  p.add_argument('--tag', default='', help='appended to the output names (runs split by D/d)')
  p.add_argument('--no-pictures', action='store_true')
  p.add_argument('--plot', type=Path, nargs='+', metavar='JSON',
                 help='only draw the figure from these phase_diagram*.json files')
  args = p.parse_args()
  if args.ratios is None:
    # a 0.1 grid and the D/d of four uniform hard-sphere columns
    grid = list(np.round(np.arange(1.5, 2.65, 0.1), 3)) + [2.0392, 2.1547, 2.2247, 2.4142, 2.7013]
    args.ratios = [1.6, 2.0, 2.4] if args.quick else sorted(grid)
  if args.pressures is None:
    args.pressures = [3e-4] if args.quick else [1e-4, 1e-3, 1e-2]
  return args


def start_period(n, ratio, fraction=0.4):
  """A period at which ``n`` unit spheres fill ``fraction`` of the tube."""
  return n * (4. / 3.) / (fraction * ratio ** 2)


def stretched(positions, period_from, period_to):
  out = np.array(positions, float)
  out[:, 2] = np.mod(out[:, 2], period_from) * period_to / period_from
  return out


def candidates(ratio, model, args):
  """``[(label, positions [N, 3], period)]``: the starts at ``ratio``: random
  columns of ``--bubbles`` bubbles, and periodic approximants of the uniform
  hard-sphere columns whose D/d is within ``--reach`` of it (and the planar
  zigzag below D/d = 2), each in a box at least ``--min-period`` long."""
  from foam_md import columnar
  tube, _ = columnar.column_tube(ratio, model)
  n = args.bubbles
  period = start_period(n, ratio)
  out = [(f'random {s}', columnar.random_column(n, tube, period, seed=s), period)
         for s in range(args.seeds)]
  if ratio < 2.:
    amplitude = max(ratio - 1., 0.05)
    rise = np.sqrt(max(4. - 4. * amplitude ** 2, 1.))
    out.append(('zigzag', columnar.helix(n, np.pi, rise, amplitude, tube), n * rise))
  if ZIGZAG_LIMIT < ratio < 2.:
    R, L = columnar.twisted_zigzag(tube, max_bubbles=32, min_period=args.min_period)
    out.append(('twisted zigzag', R, L))
  near = sorted(UNIFORM, key=lambda t: abs(columnar.uniform_packing(*t)[0] - ratio))
  for t in near[:args.lattices]:
    if abs(columnar.uniform_packing(*t)[0] - ratio) <= args.reach:
      R, L, _ = columnar.lattice_column(*t, tube, max_bubbles=32, min_period=args.min_period)
      out.append(('(%d,%d,%d) lattice' % t, R, L))
  return out


def results_of(scene, out):
  """A results.json dictionary of a relaxed state (for identify and the pictures)."""
  return {**scene.describe(), **out.to_json()}


def sweep(args, log, save=lambda points, timings: None):
  """Every (model, D/d, pressure) point: each start relaxed at the pressures
  in turn (each pressure's start is the last one's state), the lowest
  enthalpy per bubble kept."""
  import jax
  jax.config.update('jax_enable_x64', True)
  from foam_md import barostat, columnar
  from foam_md.errors import FoamInputError
  from foam_md.models import Durian, MorseWitten
  models = {'durian': Durian(), 'morse_witten': MorseWitten()}
  points, examples, timings = [], {}, {}
  for name in args.models:
    model = models[name]
    t_model = time.perf_counter()
    for ratio in args.ratios:
      t = time.perf_counter()
      best = {}  # pressure -> (H/N, label, scene, PressureState)
      scenes = {}
      for label, R, period in candidates(ratio, model, args):
        key = (len(R), round(period, 9))
        if key not in scenes:  # random starts share one scene (one compilation)
          scenes[key] = columnar.column_scene(len(R), ratio, period, model=model, positions=R)
        scene = scenes[key]
        start = R
        for pressure in args.pressures:
          force = pressure * np.pi * ratio ** 2
          try:
            out = barostat.relax_at_pressure(scene, start, axis=2, force=force,
                                             pressure_tol=args.pressure_tol,
                                             force_tol=args.force_tol)
          except (FoamInputError, ValueError) as error:
            # the box got too short for its bubbles, or the pressure search
            # lost its bracket (the structure changed on the way)
            log(f'{name} D/d = {ratio:.4f} p = {pressure:g} from {label}: {error}')
            break
          if not out.valid:
            break  # a higher pressure will not bring it back
          L = out.state.box[2, 2]
          h = (out.state.analysis.energy['total'] + force * L) / scene.n
          if pressure not in best or h < best[pressure][0] - 1e-12:
            best[pressure] = (h, label, scene, out)
          start = stretched(out.state.positions, L, period)
      for pressure in args.pressures:
        if pressure not in best:
          points.append({'model': name, 'ratio': ratio, 'pressure': pressure, 'valid': False})
          log(f'{name} D/d = {ratio:.4f} p = {pressure:g}: no valid state')
          continue
        h, label, scene, out = best[pressure]
        results = results_of(scene, out)
        structure = columnar.column_structure(results)
        L = float(out.state.box[2, 2])
        points.append({'model': name, 'ratio': ratio, 'pressure': pressure, 'valid': True,
                       'enthalpy_per_bubble': h, 'length_per_bubble': L / scene.n,
                       'bubbles': scene.n, 'structure': structure['name'],
                       'kind': structure['kind'], 'indices': structure['indices'],
                       'start': label, 'max_force': out.state.max_force,
                       'converged': out.converged, 'hard_spheres': hard_sphere_expectation(ratio)})
        examples.setdefault((name, structure['name']), results)
        log(f'{name} D/d = {ratio:.4f} p = {pressure:g}: {structure["name"]} '
            f'(H/N {h:.6g}, L/N {L / scene.n:.4f}, {scene.n} bubbles, from {label}, '
            f'converged {out.converged}; hard spheres: {hard_sphere_expectation(ratio)})')
      timings[f'{name} D/d={ratio:.4f}'] = time.perf_counter() - t
      save(points, timings)  # a run cut short keeps the finished D/d
    timings[name] = time.perf_counter() - t_model
  return points, examples, timings


MARKERS = {'uniform': 'o', 'line_slip': '^', 'zigzag': 's', 'chain': 'D', 'disordered': 'X'}


def plot(points, path, args):
  """D/d against p, a panel per model: colour by the lattice (l, m, n),
  marker by kind (uniform, line slip, zigzag, disordered)."""
  import matplotlib
  matplotlib.use('Agg')
  import matplotlib.pyplot as plt
  valid = [p for p in points if p['valid']]

  def family(p):
    return tuple(p['indices']) if p['indices'] else p['kind']
  families = sorted({family(p) for p in valid}, key=str)
  cmap = plt.get_cmap('tab20')
  colour = {f: ('0.6' if f == 'disordered' else cmap(k % 20)) for k, f in enumerate(families)}
  models = list(dict.fromkeys(m for m in args.models if any(p['model'] == m for p in points)))
  fig, axes = plt.subplots(1, len(models) + 1, figsize=(4.2 * (len(models) + 1), 6.),
                           sharey=True, gridspec_kw={'width_ratios': [3] * len(models) + [1.6]},
                           layout='constrained')
  for ax, model in zip(axes, models):
    for p in (q for q in points if q['model'] == model):
      if p['valid']:
        ax.scatter(p['pressure'], p['ratio'], s=80, color=colour[family(p)],
                   marker=MARKERS[p['kind']], edgecolors='k', linewidths=0.4)
      else:
        ax.scatter(p['pressure'], p['ratio'], marker='x', color='r')
    ax.set_xscale('log')
    ax.set_xlabel('axial pressure p = F / (pi R_c^2)  (gamma / R0)')
    ax.set_title({'durian': 'Durian', 'morse_witten': 'Morse-Witten'}[model])
  axes[0].set_ylabel('D / d')
  ratios = [p['ratio'] for p in points]
  lo, hi = min(ratios) - 0.05, max(ratios) + 0.05
  axes[0].set_ylim(lo, hi)
  ref = axes[-1]
  for ratio, label in hard_sphere_sequence():
    if lo <= ratio <= hi:
      ref.axhline(ratio, color='k', linewidth=0.8)
      ref.text(0.03, ratio, f'{label} {ratio:.4f}', fontsize=7, va='bottom')
  ref.set_xticks([])
  ref.set_title('densest hard spheres\n(Mughal et al. 2012)', fontsize=9)
  names = {}
  for p in valid:
    names.setdefault(p['structure'], p)
  handles = [plt.Line2D([], [], marker=MARKERS[p['kind']], linestyle='', color=colour[family(p)],
                        markeredgecolor='k', label=name) for name, p in sorted(names.items())]
  fig.legend(handles=handles, loc='outside lower center', ncol=min(len(handles), 5), fontsize=8)
  fig.savefig(path, dpi=130)
  plt.close(fig)


def pictures(examples, out, log):
  from foam_md.viz.render import render_path
  made = []
  for (model, name), results in sorted(examples.items()):
    slug = ''.join(c if c.isalnum() else '_' for c in name).strip('_')
    stem = out / f'structure_{model}_{slug}'
    # one period, the tube around it, no box
    stem.with_suffix('.json').write_text(json.dumps({**results, 'box': None}))
    try:
      render_path(stem.with_suffix('.json'), stem.with_suffix('.png'), backend='auto',
                  overwrite=True, size=(420, 640), elev=8, azim=30,
                  title=f'{model}: {name}')
      made.append(stem.with_suffix('.png').name)
    except Exception as error:  # a picture must not lose the sweep
      log(f'picture of {model} {name} failed: {error}')
  return made


def hard_sphere_expectation(ratio):
  """The densest hard-sphere column at ``ratio``: a uniform structure at its
  D/d, the zigzag below 1 + sqrt(3)/2, else the line slips between two."""
  rows = hard_sphere_sequence()
  for value, name in rows[1:]:
    if abs(ratio - value) < 5e-4:
      return name
  if ratio <= ZIGZAG_LIMIT:
    return 'zigzag'
  below = [name for value, name in rows if value < ratio][-1]
  above = [name for value, name in rows if value > ratio]
  return f'line slips between {below.split()[0]} and {above[0] if above else "..."}'


def main():
  args = parse()
  args.out.mkdir(parents=True, exist_ok=True)
  t0 = time.perf_counter()

  def log(line):
    print(f'[{time.perf_counter() - t0:7.1f} s] {line}', flush=True)
  if args.plot:
    runs = [json.loads(Path(f).read_text()) for f in args.plot]
    args.models = [m for r in runs for m in r['models']]
    plot([p for r in runs for p in r['points']], args.out / 'phase_diagram.png', args)
    log(f'drew {args.out / "phase_diagram.png"}')
    return
  stem = 'phase_diagram' + ('_quick' if args.quick else '') + (
      '' if len(args.models) == 2 else '_' + '_'.join(args.models)) + args.tag
  name = f'{stem}.json'

  def save(points, timings, made=()):
    (args.out / name).write_text(json.dumps(
        {'models': args.models, 'bubbles_per_period': args.bubbles, 'ratios': args.ratios,
         'pressures': args.pressures, 'seeds': args.seeds, 'points': points,
         'pictures': list(made), 'timings_s': timings}, indent=1))
  points, examples, timings = sweep(args, log, save)
  plot(points, args.out / f'{stem}.png', args)
  made = [] if args.no_pictures else pictures(examples, args.out, log)
  timings['total'] = time.perf_counter() - t0
  save(points, timings, made)
  log(f'done in {timings["total"]:.1f} s: {args.out / name}')


if __name__ == '__main__':
  main()
