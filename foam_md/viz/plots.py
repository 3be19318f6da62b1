"""Summary plots of a run: net-force convergence and the structure before and after.

Like Figs 4.1/4.2 of the original study: the initial structure top left, the
final one top right, the net force against step below. A flow's run
(``[flow]``, :mod:`foam_md.flow`) adds its stress against strain, its flow
curve with the Herschel-Bulkley fit, G' and G'' against omega, and the
non-affine bubble velocities of its last two frames. Drawn with
matplotlib's Agg canvas, so no display is needed.
"""
import csv
import json
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PatchCollection
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Patch

from foam_md.errors import FoamInputError
from foam_md.io.trajectory import find_trajectory
from foam_md.io.tables import read_flow, read_history
from foam_md.viz.render import FIXED_COLOUR, FREE_COLOUR, read_frame

_HISTORY = 'history.csv'
_SWEEP = 'sweep.csv'
_FLOW = 'flow.csv'


def plot_run(run_dir, out_dir=None, overwrite=False):
  """Write convergence.png, structure.png, summary.png, stress_strain.png and
  order.png for a run directory.

  convergence.png needs history.csv, structure.png the run's trajectory
  (:func:`foam_md.io.trajectory.find_trajectory`: .extxyz or .gsd; first and last
  frame, bubbles to scale in the x-y projection), summary.png both,
  stress_strain.png the sweep.csv of a strain path (``[deform] mode``),
  order.png the ``structure_order`` of results.json (q6 against q4 of each
  bubble by class, with the ideal lattices' values, and the coordination
  histogram); a flow's flow_stress.png its flow.csv (:func:`draw_flow_stress`),
  flow_curve.png and flow_moduli.png the ``curve`` and ``moduli_curve`` of
  a swept flow's results.json (:func:`draw_flow_curve`, :func:`draw_moduli`),
  flow_velocity.png its flow.csv and last two trajectory frames
  (:func:`nonaffine_velocities`); plots whose data is missing are skipped.

  Args:
    run_dir: directory written by a simulation.
    out_dir: where to write (default: run_dir).
    overwrite: replace existing plots; otherwise an existing one is an error
      and nothing is written.

  Returns:
    the paths written, as a list of Path.
  """
  run = Path(run_dir)
  if not run.is_dir():
    raise FoamInputError(f'{run}: run directory missing')
  out = Path(out_dir) if out_dir is not None else run
  has_history = (run / _HISTORY).is_file()
  trajectory = find_trajectory(run)
  has_trajectory = trajectory is not None
  structure_order = _read_order(run)
  if not (has_history or has_trajectory):
    raise FoamInputError(f'{run}: no {_HISTORY} or trajectory.extxyz (or .gsd) to plot')
  path = read_path(run / _SWEEP) if (run / _SWEEP).is_file() else None
  flow_plots = _flow_plots(run, trajectory)
  names = [n for n, wanted in (('convergence.png', has_history), ('structure.png', has_trajectory),
                               ('summary.png', has_history and has_trajectory),
                               ('stress_strain.png', path is not None),
                               ('order.png', structure_order is not None)) if wanted]
  names += list(flow_plots)
  existing = [str(out / n) for n in names if (out / n).exists()]
  if existing and not overwrite:
    raise FoamInputError(f'{", ".join(existing)}: file exists; use --force '
                         '(overwrite=True in Python) to replace them')
  history = read_history(run / _HISTORY) if has_history else None
  frames = (read_frame(trajectory, 0), read_frame(trajectory, -1)) if has_trajectory else None
  out.mkdir(parents=True, exist_ok=True)

  def summary(fig):
    grid = fig.add_gridspec(2, 2, height_ratios=(1.2, 1))
    _draw_structures(fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[0, 1]), frames)
    _draw_convergence(fig.add_subplot(grid[1, :]), history)
  # name -> (figure size, what draws it)
  plots = {'convergence.png': ((6.4, 4.2), lambda fig: _draw_convergence(fig.add_subplot(),
                                                                         history)),
           'stress_strain.png': ((6.4, 4.2), lambda fig: _draw_stress_strain(fig.add_subplot(),
                                                                             path)),
           'structure.png': ((10, 5), lambda fig: _draw_structures(
               fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2), frames)),
           'order.png': ((10, 4.5), lambda fig: _draw_order(
               fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2), structure_order)),
           'summary.png': ((10, 9), summary), **flow_plots}
  paths = []
  for name in names:
    size, draw = plots[name]
    fig = _figure(size)
    draw(fig)
    fig.savefig(out / name, dpi=120)
    paths.append(out / name)
  return paths


def read_path(path):
  """Columns ``strain``, ``path_stress`` and ``pressure`` of a strain path's
  sweep.csv as float arrays (NaN where empty) and ``rearranged`` as bool
  (the contact network changed since the last step; False where empty or
  absent), or None for another sweep."""
  with open(path, newline='') as stream:
    reader = csv.DictReader(stream)
    if not {'strain', 'path_stress', 'pressure'} <= set(reader.fieldnames or ()):
      return None
    rows = [[float(row[k] or 'nan') for k in ('strain', 'path_stress', 'pressure')]
            + [row.get('rearranged') == 'True'] for row in reader]
  if not rows:
    return None
  columns = np.array(rows, float).T
  return {**dict(zip(('strain', 'path_stress', 'pressure'), columns)),
          'rearranged': columns[3].astype(bool)}


def _draw_stress_strain(ax, path):
  ax.plot(path['strain'], path['path_stress'], 'o-', label=r'$(1/V)\,\partial U/\partial A$')
  moved = path['rearranged']
  if moved.any():
    ax.plot(path['strain'][moved], path['path_stress'][moved], 'o', mfc='none', mec='k', ms=9,
            label='contacts rearranged')
  ax.plot(path['strain'], path['pressure'], 's--', label='pressure')
  ax.set_xlabel('strain amplitude $A$')
  ax.set_ylabel(r'stress ($\gamma / R_0$)')
  ax.grid(True, alpha=0.3)
  ax.legend()


def _figure(size):
  fig = Figure(figsize=size, layout='constrained')
  FigureCanvasAgg(fig)
  return fig


def _draw_convergence(ax, history):
  for key, label in (('max_force', 'largest net force'), ('mean_force', 'mean net force')):
    # Exact zeros (a converged or empty system) have no place on a log axis.
    values = np.where(history[key] > 0, history[key], np.nan)
    ax.plot(history['step'], values, label=label)
  ax.set_yscale('log')
  ax.set_xlabel('step')
  ax.set_ylabel(r'net force ($\gamma R_0$)')
  ax.grid(True, which='both', alpha=0.3)
  ax.legend()


def _draw_structures(initial_ax, final_ax, frames):
  """Both frames in the x-y projection, on the same axis limits."""
  lo = np.min([(f['positions'] - f['radii'][:, None]).min(axis=0) for f in frames], axis=0)
  hi = np.max([(f['positions'] + f['radii'][:, None]).max(axis=0) for f in frames], axis=0)
  margin = 0.05 * np.max(hi - lo)
  for ax, frame, title in ((initial_ax, frames[0], 'initial'), (final_ax, frames[1], 'final')):
    # Lower bubbles first, so the ones nearer the viewer (larger z) lie on top.
    order = np.argsort(frame['positions'][:, 2])
    circles = [Circle(frame['positions'][i, :2], frame['radii'][i]) for i in order]
    colours = np.where(frame['fixed'][order], FIXED_COLOUR, FREE_COLOUR)
    ax.add_collection(PatchCollection(circles, facecolors=colours, edgecolors='0.2', linewidths=0.6,
                                      alpha=0.45))
    ax.set(xlim=(lo[0] - margin, hi[0] + margin), ylim=(lo[1] - margin, hi[1] + margin),
           xlabel=r'x ($R_0$)', ylabel=r'y ($R_0$)', title=f'{title} (step {frame["step"]})')
    ax.set_aspect('equal')
  final_ax.legend(handles=[Patch(color=FREE_COLOUR, label='free'), Patch(color=FIXED_COLOUR, label='fixed')],
                  loc='upper right')


def _read_results(run) -> dict:
  """A run's results.json ({} where it is missing or unreadable)."""
  try:
    found = json.loads((run / 'results.json').read_text())
  except (OSError, ValueError):
    return {}
  return found if isinstance(found, dict) else {}


def _read_order(run):
  """The ``structure_order`` of a run's results.json, or None."""
  found = _read_results(run).get('structure_order')
  return found if isinstance(found, dict) and 'class' in found else None


def _draw_order(order_ax, coordination_ax, structure_order):
  from foam_md.order import CLASSES, reference_order  # freud only where it is drawn

  q4 = np.array([np.nan if v is None else v for v in structure_order['q4']], dtype=float)
  q6 = np.array([np.nan if v is None else v for v in structure_order['q6']], dtype=float)
  classes = np.array(structure_order['class'])
  colours = dict(zip(CLASSES, ('tab:blue', 'tab:orange', 'tab:green', '0.5')))
  for name in CLASSES[:-1]:  # surface bubbles have no order parameters
    mine = classes == name
    order_ax.scatter(q4[mine], q6[mine], s=12, alpha=0.6, color=colours[name],
                     label=f'{name} ({int(mine.sum())})')
  for name, reference in reference_order().items():
    order_ax.scatter(*reference[:2], marker='*', s=160, color=colours[name], edgecolors='black',
                     zorder=3)
    order_ax.annotate(f'ideal {name}', reference[:2], textcoords='offset points', xytext=(6, 6))
  order_ax.set(xlabel=r'$\bar q_4$', ylabel=r'$\bar q_6$',
               title='bond order (Voronoi-weighted, averaged)')
  order_ax.legend(loc='lower right', fontsize='small')
  z = np.asarray(structure_order['coordination'], dtype=int)
  values, counts = np.unique(z, return_counts=True)
  coordination_ax.bar(values, counts, color=FREE_COLOUR, edgecolor='0.2')
  coordination_ax.set(xlabel='contacts per bubble', ylabel='bubbles',
                      title=f'coordination (mean {z.mean():.3g})' if len(z) else 'coordination')


# -- a flow's pictures ----------------------------------------------------------

def _flow_plane(flow_results) -> tuple:
  """``(a, b)`` axis indices of the flow's plane (its settings, or of its
  first sweep point; ``"xy"`` where unknown)."""
  settings = flow_results.get('settings') or (flow_results.get('points') or [{}])[0].get(
      'settings', {})
  plane = settings.get('plane', 'xy')
  return 'xyz'.index(plane[0]), 'xyz'.index(plane[1])


def _runs_of(table) -> list:
  """``(label value or None, row mask)`` for each flow of a flow.csv (a sweep's one a value)."""
  label = next(iter(table))
  if label in ('step',):
    return [(None, np.ones(len(table['time']), bool))]
  values = table[label]
  return [(v, values == v) for v in dict.fromkeys(values.tolist())]


def draw_flow_stress(ax, table, flow_results) -> list:
  """The total shear stress ``shear_stress`` against the imposed strain
  (against time for a relaxation, whose strain is fixed) of each flow in
  ``table`` (:func:`foam_md.io.tables.read_flow`), and the contact part
  of the single flow's; returns the lines drawn."""
  relaxation = (flow_results.get('settings') or {}).get('mode') == 'relaxation'
  x = 'time' if relaxation else 'strain'
  label = next(iter(table))
  a, b = _flow_plane(flow_results)
  component = 'xx yy zz yz xz xy'.split()[[(0, 0), (1, 1), (2, 2), (1, 2), (0, 2), (0, 1)].index(
      (min(a, b), max(a, b)))]
  lines = []
  for value, rows in _runs_of(table):
    name = 'total' if value is None else f'{label} = {value:.4g}'
    lines += ax.plot(table[x][rows], table['shear_stress'][rows], label=name)
    if value is None:
      lines += ax.plot(table[x][rows], table[f'contact_stress_{component}'][rows], '--',
                       label='contact part')
  ax.set_xlabel(r'time ($\tau$)' if relaxation else r'strain $\gamma$')
  ax.set_ylabel(r'shear stress $\sigma$ ($\gamma / R_0$)')
  ax.grid(True, alpha=0.3)
  ax.legend(fontsize='small')
  return lines


def draw_flow_curve(ax, curve) -> list:
  """The steady shear stress against rate of a ``curve``
  (``results.json["flow"]["curve"]``) on log axes, with error bars, and
  its Herschel-Bulkley fit; returns the lines drawn (data, then fit)."""
  rates, stress = np.asarray(curve['rates'], float), np.asarray(curve['stress'], float)
  error = np.asarray([np.nan if e is None else e for e in curve['error']], float)
  bars = ax.errorbar(rates, stress, yerr=error, fmt='o', label='steady state')
  lines = [bars.lines[0]]
  fit = curve.get('herschel_bulkley')
  if fit is not None:
    r = np.geomspace(rates.min(), rates.max(), 100)
    lines += ax.plot(r, fit['yield_stress'] + fit['consistency'] * r ** fit['exponent'],
                     label=(rf"HB: $\sigma_y$ = {fit['yield_stress']:.3g}, K = "
                            rf"{fit['consistency']:.3g}, n = {fit['exponent']:.3g}"))
  ax.set(xscale='log', yscale='log', xlabel=r'shear rate $\dot\gamma$ ($1/\tau$)',
         ylabel=r'shear stress $\sigma$ ($\gamma / R_0$)')
  ax.grid(True, which='both', alpha=0.3)
  ax.legend(fontsize='small')
  return lines


def draw_moduli(ax, moduli) -> list:
  """G' and G'' against omega of a ``moduli_curve``
  (``results.json["flow"]["moduli_curve"]``) on log axes; returns the two lines."""
  omega = np.asarray(moduli['frequency'], float)
  lines = []
  for key, label in (('storage', "$G'$"), ('loss', "$G''$")):
    values = np.asarray([np.nan if v is None else v for v in moduli[key]], float)
    lines += ax.plot(omega, np.where(values > 0, values, np.nan), 'o-', label=label)
  ax.set(xscale='log', yscale='log', xlabel=r'$\omega$ (rad$/\tau$)',
         ylabel=r'modulus ($\gamma / R_0$)')
  ax.grid(True, which='both', alpha=0.3)
  ax.legend()
  return lines


def _flow_plots(run, trajectory) -> dict:
  """The pictures of a flow's run directory that its files allow, name ->
  (figure size, what draws it); {} for another run."""
  if not (run / _FLOW).is_file():
    return {}
  table = read_flow(run / _FLOW)
  results = _read_results(run).get('flow') or {}
  curve, moduli = results.get('curve'), results.get('moduli_curve')
  plots = {'flow_stress.png': ((6.4, 4.2), lambda fig: draw_flow_stress(fig.add_subplot(),
                                                                        table, results))}
  if curve is not None:
    plots['flow_curve.png'] = ((6.4, 4.2), lambda fig: draw_flow_curve(fig.add_subplot(), curve))
  if moduli is not None:
    plots['flow_moduli.png'] = ((6.4, 4.2), lambda fig: draw_moduli(fig.add_subplot(), moduli))
  if trajectory is not None and len(read_trajectory_steps(trajectory)) > 1:
    plots['flow_velocity.png'] = ((6.4, 5.6), lambda fig: draw_velocities(
        fig.add_subplot(), nonaffine_velocities(trajectory, table, results)))
  return plots


def read_trajectory_steps(trajectory) -> list:
  """The step of every frame of a trajectory."""
  from foam_md.io.trajectory import read_trajectory
  return [atoms.info.get('step') for atoms in read_trajectory(trajectory, ':')]


def nonaffine_velocities(trajectory, table, flow_results) -> dict:
  """The non-affine velocities of the last two frames of a flow's
  trajectory: ``(r1 - r0 - (gamma1 - gamma0) r0_b e_a) / (t1 - t0)`` with
  the strains and times of flow.csv's rows at the frames' steps (the last
  flow of a sweep); a bubble that crossed the box (a periodic image, or
  the sheared boundary) between them is left out (NaN).

  Returns ``{'positions' [n, 3] (the later frame's), 'velocities' [n, 3],
  'radii' [n], 'box' [3, 3], 'time', 'step'}``."""
  first, last = read_frame(trajectory, -2), read_frame(trajectory, -1)
  a, b = _flow_plane(flow_results)
  _, rows = _runs_of(table)[-1]
  steps = table['step'][rows]
  at = {s: k for k, s in enumerate(steps.astype(int).tolist())}
  if first['step'] not in at or last['step'] not in at or last['step'] <= first['step']:
    raise FoamInputError(f'{trajectory}: its last two frames (steps {first["step"]}, '
                         f'{last["step"]}) are not consecutive records of flow.csv')
  i, j = at[first['step']], at[last['step']]
  time, strain = table['time'][rows], table['strain'][rows]
  move = last['positions'] - first['positions']
  move[:, a] -= (strain[j] - strain[i]) * first['positions'][:, b]
  lengths = np.linalg.norm(last['box'], axis=1)
  crossed = np.any(np.abs(move) > 0.25 * lengths, axis=1)
  velocities = np.where(crossed[:, None], np.nan, move / (time[j] - time[i]))
  return {'positions': last['positions'], 'velocities': velocities, 'radii': last['radii'],
          'box': last['box'], 'time': float(time[j]), 'step': last['step'], 'axes': (a, b)}


def draw_velocities(ax, field) -> object:
  """Bubbles (x-y of the flow's plane) and a quiver of their non-affine
  velocities (:func:`nonaffine_velocities`); returns the quiver."""
  a, b = field['axes']
  R, v = field['positions'], field['velocities']
  circles = [Circle((R[k, a], R[k, b]), field['radii'][k]) for k in range(len(R))]
  ax.add_collection(PatchCollection(circles, facecolors=FREE_COLOUR, edgecolors='0.2',
                                    linewidths=0.5, alpha=0.3))
  quiver = ax.quiver(R[:, a], R[:, b], v[:, a], v[:, b], np.linalg.norm(v, axis=1),
                     angles='xy', cmap='viridis')
  ax.figure.colorbar(quiver, ax=ax, label=r'$|v - u|$ ($R_0 / \tau$)')
  names = 'xyz'
  ax.set(xlabel=f'{names[a]} ($R_0$)', ylabel=f'{names[b]} ($R_0$)',
         title=f'non-affine velocities at time {field["time"]:.4g} (step {field["step"]})')
  ax.set_aspect('equal')
  ax.autoscale_view()
  return quiver
