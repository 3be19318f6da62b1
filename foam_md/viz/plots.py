"""Summary plots of a run: net-force convergence and the structure before and after.

Like Figs 4.1/4.2 of the original study: the initial structure top left, the
final one top right, the net force against step below. Drawn with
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
from foam_md.io.tables import read_history
from foam_md.viz.render import FIXED_COLOUR, FREE_COLOUR, read_frame

_HISTORY = 'history.csv'
_SWEEP = 'sweep.csv'


def plot_run(run_dir, out_dir=None, overwrite=False):
  """Write convergence.png, structure.png, summary.png, stress_strain.png and
  order.png for a run directory.

  convergence.png needs history.csv, structure.png the run's trajectory
  (:func:`foam_md.io.trajectory.find_trajectory`: .extxyz or .gsd; first and last
  frame, bubbles to scale in the x-y projection), summary.png both,
  stress_strain.png the sweep.csv of a strain path (``[deform] mode``),
  order.png the ``structure_order`` of results.json (q6 against q4 of each
  bubble by class, with the ideal lattices' values, and the coordination
  histogram); plots whose data is missing are skipped.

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
  names = [n for n, wanted in (('convergence.png', has_history), ('structure.png', has_trajectory),
                               ('summary.png', has_history and has_trajectory),
                               ('stress_strain.png', path is not None),
                               ('order.png', structure_order is not None)) if wanted]
  existing = [str(out / n) for n in names if (out / n).exists()]
  if existing and not overwrite:
    raise FoamInputError(f'{", ".join(existing)}: file exists; use --force '
                         '(overwrite=True in Python) to replace them')
  history = read_history(run / _HISTORY) if has_history else None
  frames = (read_frame(trajectory, 0), read_frame(trajectory, -1)) if has_trajectory else None
  out.mkdir(parents=True, exist_ok=True)

  paths = []
  for name in names:
    if name == 'convergence.png':
      fig = _figure((6.4, 4.2))
      _draw_convergence(fig.add_subplot(), history)
    elif name == 'stress_strain.png':
      fig = _figure((6.4, 4.2))
      _draw_stress_strain(fig.add_subplot(), path)
    elif name == 'structure.png':
      fig = _figure((10, 5))
      _draw_structures(fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2), frames)
    elif name == 'order.png':
      fig = _figure((10, 4.5))
      _draw_order(fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2), structure_order)
    else:
      fig = _figure((10, 9))
      grid = fig.add_gridspec(2, 2, height_ratios=(1.2, 1))
      _draw_structures(fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[0, 1]), frames)
      _draw_convergence(fig.add_subplot(grid[1, :]), history)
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


def _read_order(run):
  """The ``structure_order`` of a run's results.json, or None."""
  try:
    found = json.loads((run / 'results.json').read_text()).get('structure_order')
  except (OSError, ValueError, AttributeError):
    return None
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
