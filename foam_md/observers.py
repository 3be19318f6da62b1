"""What a run shows its observers, and the observers foam_md ships.

:meth:`foam_md.equilibrate.Equilibrator.irun` yields a :class:`Report` after
each compiled chunk (and at step 0), holding the :class:`Frame` records the
chunk took every ``record_every`` steps; :meth:`~foam_md.equilibrate.Equilibrator.run`
hands each report to its :class:`Observer` objects, at their own intervals,
as ASE's ``Dynamics.attach(fn, interval)`` does.
"""
import sys
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
import jax.numpy as jnp


@dataclass(frozen=True)
class Frame:
  """One recorded state: ``step``, ``position`` and net ``force`` ``[n, 3]``,
  ``energy``; ``record``: what else the run records (a flow: its
  :class:`foam_md.flow.FlowRecord`, the deformed cell included), or None."""
  step: int
  position: np.ndarray
  force: np.ndarray
  energy: float
  record: Optional[object] = None


@dataclass(frozen=True)
class Report:
  """What :meth:`Equilibrator.irun` yields after each chunk (and at step 0).

  ``steps`` taken so far, ``k`` in this chunk; ``position``/``force`` ``[n,
  3]`` (device arrays) and ``energy``, ``max_force``, ``mean_force`` now;
  ``history`` ``[k, 4]`` rows (step, max force, mean force, energy);
  ``frames`` recorded in the chunk (and its last state); ``neighbor`` the
  current list; ``reallocations`` so far; ``stop_reason`` why the run
  stopped at this chunk, if the chunk itself stopped it (None otherwise)."""
  steps: int
  k: int
  position: jnp.ndarray
  force: jnp.ndarray
  energy: float
  max_force: float
  mean_force: float
  history: np.ndarray
  frames: list
  neighbor: object
  reallocations: int
  stop_reason: Optional[str] = None


@dataclass(frozen=True)
class Observer:
  """``fn(report) -> None or a stop reason``, called at step 0, at the
  first chunk end at or after each multiple of ``interval`` steps."""
  fn: Callable
  interval: int = 1


def progress_bar(total: int) -> Observer:
  """A tqdm bar as an observer (drawn only where stderr is a terminal)."""
  from tqdm import tqdm
  bar = tqdm(total=total, unit='step', leave=False, disable=not sys.stderr.isatty())

  def update(report):
    bar.update(report.k)
    bar.set_postfix(max_force=f'{report.max_force:.2e}')
    if report.steps >= total:
      bar.close()
  return Observer(update)


def as_observer(o) -> Observer:
  """An :class:`Observer` as it is, or a plain ``fn(report)`` called after every chunk."""
  return o if isinstance(o, Observer) else Observer(o)
