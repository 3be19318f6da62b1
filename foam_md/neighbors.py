"""Neighbour lists that keep one static structure from run to run.

``jax_md.partition`` puts a new cell-list object into every list it
allocates, and that object is part of the list's static pytree structure, so a
jitted function that takes a freshly allocated list compiles again. A
:class:`ListKeeper` hands out the last list updated to the new positions
(``NeighborList.update``, which keeps the structure) and allocates only when
that overflows; a run, a sweep point and an analysis then share compilations.

A :class:`HostRebuild` rebuilds such a list on the host with SciPy's
``cKDTree`` (periodic orthorhombic boxes): the same pairs as jax-md's
cell-list search, several times cheaper (docs/benchmarks.md, "The
neighbour-list rebuild on the host"), between the compiled chunks of a run.
"""
import warnings
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import jax
import jax.numpy as jnp
from jax import lax
from jax_md import partition
from jax_md import space as jmd_space
from scipy.spatial import cKDTree


# Above this many bubbles a neighbour list beats all pairs (and keeps the
# Morse-Witten slot table small): a scene's neighbor_list = 'auto'.
ALL_PAIRS_MAX = 64


def wanted(n: int, setting) -> bool:
  """Whether a scene of ``n`` bubbles uses a neighbour list for its
  ``neighbor_list`` setting (True, False or ``'auto'``)."""
  return n > ALL_PAIRS_MAX if setting == 'auto' else bool(setting)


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

  def host_rebuild(self, space) -> Optional['HostRebuild']:
    """The host's rebuild of this policy's lists, where they use a cell list
    (periodic orthorhombic boxes) and JAX computes on the CPU; None
    elsewhere: free space, triclinic cells and small boxes keep jax-md's own
    rebuild (they are small or rare, and cKDTree's periodic box is
    orthorhombic only), and so do accelerators, where jax-md's search runs
    in parallel on the device and the host's would add a transfer each way
    every ~20 steps."""
    if self.kwargs['disable_cell_list'] or jax.default_backend() != 'cpu':
      return None
    return HostRebuild(space.displacement, self.box, self.kwargs['dr_threshold'])


class HostRebuild:
  """Rebuilds a jax-md ``OrderedSparse`` cell-list neighbour list on the host.

  jax-md's rebuild (a cell-list search over 27 cells and a compaction of all
  candidates, inside the compiled step) costs 20-60 us CPU a bubble; SciPy's
  ``cKDTree`` finds the same pairs for ~5, transfers included. A run's
  program call then stops when :meth:`stale` says the list must be rebuilt
  (jax-md's own criterion) and the host calls :meth:`rebuild` before the
  next call.

  Args:
    displacement: the periodic space's jax-md displacement.
    side: box lengths ``[3]`` (the list's box).
    skin: the list's ``dr_threshold``.
  """

  def __init__(self, displacement, side, skin: float):
    self.side = np.asarray(side)
    metric = jax.vmap(lambda a, b: jmd_space.square_distance(displacement(a, b)))
    # jax-md's threshold, computed as jax-md does (in float32)
    threshold_sq = (lax.stop_gradient(skin) / jnp.float32(2)) ** 2
    self._moved_too_far = lambda R, reference: jnp.any(metric(R, reference) > threshold_sq)

  def stale(self, R, neighbor):
    """Traced: whether a bubble of ``R`` ``[n, 3]`` moved more than half the
    skin since ``neighbor`` was built (jax-md rebuilds the list then)."""
    return self._moved_too_far(R, neighbor.reference_position)

  def pairs(self, R, cutoff) -> np.ndarray:
    """``[2, m]`` int32: the pairs ``i < j`` of ``R`` ``[n, 3]`` (numpy) closer
    than ``cutoff`` (the list's cutoff plus skin, jax-md's ``cell_size``) in
    the minimum image, sorted by ``(j, i)`` (jax-md's order is by ``j``, then
    by cell; a fixed order lets Morse-Witten's warm start match contacts by
    index).
    Distances are the ones jax-md compares (its periodic displacement, in
    the dtype of ``R``), so a pair at the cutoff falls on the same side up
    to rounding (such a pair lies beyond the interaction range anyway)."""
    R = np.asarray(R)
    side = self.side.astype(R.dtype)
    wrapped = np.mod(R, side)
    # np.mod rounds a tiny negative coordinate up to the side itself
    wrapped = np.where(wrapped >= side, 0., wrapped)
    tree = cKDTree(wrapped, boxsize=side)
    # a slightly wider query, then jax-md's own test (strict, in R's dtype)
    i, j = tree.query_pairs(cutoff * (1. + 1e-5), output_type='ndarray').T
    dR = R[i] - R[j]
    dR += side * 0.5
    np.mod(dR, side, out=dR)
    dR -= 0.5 * side
    dR *= dR
    close = np.sum(dR, axis=1) < R.dtype.type(cutoff ** 2)
    # one int64 key a pair: sorting it is ~8 times quicker than a lexsort
    key = j[close].astype(np.int64) * R.shape[0] + i[close]
    key.sort()
    return np.stack([key % R.shape[0], key // R.shape[0]]).astype(np.int32)

  def rebuild(self, neighbor, R) -> Optional[partition.NeighborList]:
    """``neighbor`` (a jax-md cell-list list of this box) rebuilt at ``R``
    ``[n, 3]``: the pairs of :meth:`pairs` padded with ``n`` to its capacity,
    ``R`` its reference positions; None when they overflow that capacity
    (the caller re-allocates)."""
    n, capacity = R.shape[0], neighbor.idx.shape[1]
    pairs = self.pairs(R, neighbor.cell_size)
    if pairs.shape[1] > capacity:
      return None
    idx = np.full((2, capacity), n, np.int32)
    idx[:, :pairs.shape[1]] = pairs
    return neighbor.set(idx=jnp.asarray(idx, neighbor.idx.dtype), reference_position=R,
                        error=partition.PartitionError(jnp.zeros((), jnp.uint8)))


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
