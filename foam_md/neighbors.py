"""Neighbour lists that keep one static structure from run to run.

``jax_md.partition`` puts a new cell-list object into every list it
allocates, and that object is part of the list's static pytree structure, so a
jitted function that takes a freshly allocated list compiles again. A
:class:`ListKeeper` hands out the last list updated to the new positions
(``NeighborList.update``, which keeps the structure) and allocates only when
that overflows; a run, a sweep point and an analysis then share compilations.
"""
import jax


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
    self.last = self.neighbor_fn.allocate(R, extra_capacity=extra_capacity)
    return self.last

  def keep(self, neighbor):
    """Make ``neighbor`` (a list of this ``neighbor_fn``) the one to update."""
    self.last = neighbor
