"""Summary plots of a run: net-force convergence and the structure before and after.

Like Figs 4.1/4.2 of the original study: the initial structure top left, the
final one top right, the net force against step below. Drawn with
matplotlib's Agg canvas, so no display is needed.
"""
import csv
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PatchCollection
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Patch

from foam_md.errors import FoamInputError
from foam_md.render import FIXED_COLOUR, FREE_COLOUR, read_frame

_HISTORY = 'history.csv'
_TRAJECTORY = 'trajectory.extxyz'


def plot_run(run_dir, out_dir=None, overwrite=False):
  """Write convergence.png, structure.png and summary.png for a run directory.

  convergence.png needs history.csv, structure.png trajectory.extxyz (first
  and last frame, bubbles to scale in the x-y projection), summary.png both;
  plots whose data is missing are skipped.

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
  has_trajectory = (run / _TRAJECTORY).is_file()
  if not (has_history or has_trajectory):
    raise FoamInputError(f'{run}: no {_HISTORY} or {_TRAJECTORY} to plot')
  names = [n for n, wanted in (('convergence.png', has_history), ('structure.png', has_trajectory),
                               ('summary.png', has_history and has_trajectory)) if wanted]
  existing = [str(out / n) for n in names if (out / n).exists()]
  if existing and not overwrite:
    raise FoamInputError(f'{", ".join(existing)}: file exists; use --force '
                         '(overwrite=True in Python) to replace them')
  history = read_history(run / _HISTORY) if has_history else None
  frames = (read_frame(run / _TRAJECTORY, 0), read_frame(run / _TRAJECTORY, -1)) if has_trajectory else None
  out.mkdir(parents=True, exist_ok=True)

  paths = []
  for name in names:
    if name == 'convergence.png':
      fig = _figure((6.4, 4.2))
      _draw_convergence(fig.add_subplot(), history)
    elif name == 'structure.png':
      fig = _figure((10, 5))
      _draw_structures(fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2), frames)
    else:
      fig = _figure((10, 9))
      grid = fig.add_gridspec(2, 2, height_ratios=(1.2, 1))
      _draw_structures(fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[0, 1]), frames)
      _draw_convergence(fig.add_subplot(grid[1, :]), history)
    fig.savefig(out / name, dpi=120)
    paths.append(out / name)
  return paths


def read_history(path):
  """Columns of a history.csv as float arrays [rows].

  Returns {'step', 'max_force', 'mean_force', 'energy'}; energy is NaN on rows
  where it was not logged.
  """
  path = Path(path)
  with open(path, newline='') as stream:
    reader = csv.DictReader(stream)
    missing = {'step', 'max_force', 'mean_force'} - set(reader.fieldnames or ())
    if missing:
      raise FoamInputError(f'{path}: not a history.csv (missing column {", ".join(sorted(missing))})')
    rows = []
    for line, row in enumerate(reader, start=2):
      try:
        rows.append([float(row[k]) for k in ('step', 'max_force', 'mean_force')]
                    + [float(row.get('energy') or 'nan')])
      except (TypeError, ValueError):
        raise FoamInputError(f'{path}, line {line}: not a number') from None
  if not rows:
    raise FoamInputError(f'{path}: no rows')
  columns = np.array(rows).T
  return dict(zip(('step', 'max_force', 'mean_force', 'energy'), columns))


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
