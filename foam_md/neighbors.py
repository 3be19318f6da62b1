"""Neighbour lists that keep one static structure from run to run.

``jax_md.partition`` puts a new cell-list object into every list it
allocates, and that object is part of the list's static pytree structure, so a
jitted function that takes a freshly allocated list compiles again. A
:class:`ListKeeper` hands out the last list updated to the new positions
(``NeighborList.update``, which keeps the structure) and allocates only when
that overflows; a run, a sweep point and an analysis then share compilations.
"""
import warnings
from dataclasses import dataclass, field

import numpy as np
import jax
from jax_md import partition


# Above this many bubbles a neighbour list beats all pairs (and keeps the
# Morse-Witten slot table small): a scene's neighbor_list = 'auto'.
ALL_PAIRS_MAX = 64


@dataclass(frozen=True)
class NeighborPolicy:
  """How a scene's neighbour lists are made: jax-md ``OrderedSparse`` lists
  with skin ``skin`` (``dr_threshold``), cell lists where the box allows
  them (periodic, orthorhombic, at least 3 cells of ``cutoff + skin``) and
  ``capacity_multiplier`` 1.5.

  Attributes:
    box: what ``partition.neighbor_list`` takes as its box (1 in free space).
    kwargs: the other ``partition.neighbor_list`` arguments.
  """
  box: object
  kwargs: dict = field(default_factory=dict)

  @classmethod
  def for_space(cls, space, cutoff: float, skin: float) -> 'NeighborPolicy':
    box = space.side if space.periodic else 1.
    cell_list_ok = (space.periodic and space.orthorhombic
                    and np.diag(space.box).min() >= 3 * (cutoff + skin))
    return cls(box, dict(dr_threshold=skin, disable_cell_list=not cell_list_ok,
                         capacity_multiplier=1.5))

  def neighbor_fn(self, space, cutoff: float, **extra):
    """A jax-md neighbour list function with this policy and ``cutoff``
    (a Python float: jax-md keeps it as the list's static cell size, and an
    array there breaks the comparison of two lists' pytree structure)."""
    kwargs = {'format': partition.OrderedSparse, **self.kwargs, **extra}
    skin = kwargs.pop('dr_threshold')
    return partition.neighbor_list(space.displacement, self.box, float(cutoff), skin, **kwargs)


class ListKeeper:
  """Neighbour lists of one ``neighbor_fn`` at new positions.

  ``at(R)`` returns the last list rebuilt at ``R`` ``[n, 3]``, or a new
  allocation when there is none, it overflows, or ``fresh`` asks for one
  (with ``extra_capacity``: after an overflow).
  """

  def __init__(self, neighbor_fn):
    self.neighbor_fn = neighbor_fn
    self.last = None
    self._update = jax.jit(lambda neighbor, R: neighbor.update(R))

  def at(self, R, fresh: bool = False, extra_capacity: int = 0):
    if self.last is not None and not fresh:
      neighbor = self._update(self.last, R)
      if not bool(neighbor.did_buffer_overflow):
        return neighbor
    with warnings.catch_warnings():
      # jax-md's allocation scatters int64 indices into an int32 buffer
      # (docs/upstream-jax-md-scatter.md has the reproducer); not ours to fix
      warnings.filterwarnings('ignore', 'scatter inputs have incompatible types', FutureWarning)
      self.last = self.neighbor_fn.allocate(R, extra_capacity=extra_capacity)
    return self.last

  def keep(self, neighbor):
    """Make ``neighbor`` (a list of this ``neighbor_fn``) the one to update."""
    self.last = neighbor
