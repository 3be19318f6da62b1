"""The run loop: a compiled chunk of steps and a host generator.

:class:`ChunkRunner` is the loop, for any stepper (a minimiser here, a flow
in time in :mod:`foam_md.flow`); :class:`Equilibrator` compiles one chunk program for an
:class:`~foam_md.interaction.Interaction`: up to ``chunk`` steps of a
minimiser (:mod:`foam_md.minimize`) in a ``lax.while_loop`` that stops early
on convergence (largest net force on a free bubble below ``force_tol``), on
an overflow, or before a step that is not sound (non-finite forces, a
divergence, leaving the model's range: ``STOP_REASONS``; the chunk keeps the
last good state). :meth:`Equilibrator.irun` runs chunks from the host and
yields a :class:`~foam_md.observers.Report` after each, as ASE's
``Dynamics.irun`` does;
:meth:`Equilibrator.run` drives it with observers attached at their own
intervals (a trajectory writer, a progress bar, a stop condition) and returns
a :class:`Result`. Frames for a trajectory are recorded inside the chunk every
``record_every`` steps, so the trajectory cadence does not set the chunk
length.

Overflow, one policy for single and batched runs: when the neighbour list's
buffer or the energy state's capacity (the Morse-Witten slot table) runs out
during a chunk, the chunk (with the host's rebuild: its part since the last
rebuild) is redone from its start with a re-allocated list
and a state grown by :func:`~foam_md.interaction.next_capacity`; an overflow is
never silent. A new run starts with at least the capacity the last run grew
to, and with the last list updated to its positions (no recompilation).

Neighbour lists: with a :class:`~foam_md.neighbors.HostRebuild` (periodic
orthorhombic boxes) the chunk does not rebuild its list: a program call stops
after the step that made the list stale, the host rebuilds it (SciPy's
``cKDTree``, several times cheaper than jax-md's cell-list search) and the
next call goes on with the rest of the chunk's steps, so reports, frames and
history rows come at the same steps as with jax-md's rebuild inside the
chunk (the other spaces). A rebuilt list that overflows is re-allocated
before any step uses it.

Devices: a chunk is one XLA program with no host callback or transfer inside
(``tests/test_sharding.py`` reads it), so it runs unchanged on a GPU; the
host reads its outputs once per chunk (and at each host rebuild). :meth:`Equilibrator.run_batch` shards
its batch across the devices of the process (``jax.sharding``).
"""
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable, Iterator, Optional, Sequence

import numpy as np
import jax
import jax.numpy as jnp
from jax import lax

from foam_md import precision
from foam_md.errors import FoamInputError
from foam_md.interaction import Interaction, next_capacity, stack
from foam_md.minimize import force_function, method as minimizer_method, stepper
from foam_md.neighbors import ListKeeper
from foam_md.observers import Frame, Report, as_observer, progress_bar

# redoing a chunk more often than this means the structure is exploding
MAX_REGROWTHS = 10


@dataclass(frozen=True)
class History:
  """Per-step record (numpy arrays of equal length ``[steps + 1]``, from step 0).

  ``max_force`` and ``mean_force`` are the largest and mean net force on a free
  bubble after the step; ``energy`` is NaN except at the end of each chunk."""
  step: np.ndarray
  max_force: np.ndarray
  mean_force: np.ndarray
  energy: np.ndarray


@dataclass(frozen=True)
class Result:
  """Outcome of a run. ``position`` ``[n, 3]``; ``steps`` taken; ``max_force``
  and ``energy`` at the end; ``neighbor`` the final neighbour list (or None);
  ``reallocations`` of the neighbour list or of the energy state;
  ``stop_reason`` why a run stopped before converging or using its budget;
  ``rebuilds`` of the neighbour list during the run (its searches, when a
  bubble moved more than half the skin: inside the chunks, or on the host
  between them)."""
  position: jnp.ndarray
  converged: bool
  steps: int
  max_force: float
  energy: float
  history: History
  neighbor: object
  reallocations: int
  stop_reason: Optional[str] = None
  rebuilds: int = 0


@dataclass
class _Run:
  """Host bookkeeping of one run (single, or one member of a batch)."""
  rows: list = field(default_factory=list)
  steps: int = 0
  max_force: float = np.inf
  energy: float = np.nan
  reason: Optional[str] = None
  rebuilds: int = 0
  done: bool = False


def compile_in_parallel(lowered: Sequence) -> None:
  """Compile lowered jitted programs (``jax.jit(f).lower(...)``) at once, one
  thread each. XLA compiles outside the GIL, and a jitted call with the same
  arguments then reuses the executable, so a cold run waits for the slowest
  program instead of the sum of them (docs/benchmarks.md, "Cold start")."""
  with ThreadPoolExecutor(max(len(lowered), 1)) as pool:
    list(pool.map(lambda program: program.compile(), lowered))


def _max_capacity(a, b):
  if isinstance(a, tuple):
    return tuple(_max_capacity(x, y) for x, y in zip(a, b))
  return None if a is None else max(a, b)


# Why a chunk stopped before its budget, besides convergence and overflow
# (the chunk then returns the last good state): the codes of STOP_REASONS.
NOT_FINITE, DIVERGING, LEFT_RANGE = 1, 2, 3
STOP_REASONS = {
    NOT_FINITE: 'the forces are not finite',
    DIVERGING: 'diverging: the largest net force grew a millionfold over the start '
               '(the time step is too large for the stiffest contacts; lower dt)',
    LEFT_RANGE: "stopped before the step that leaves the model's range of validity "
                '(the contact equations lose their physical solution there)',
}
# a minimiser whose largest force grows this much over the start's has gone unstable
DIVERGENCE_FACTOR = 1e6


def default_record(state):
  """What a minimiser's frame holds: ``(position, force, energy, extra)``
  (no extra)."""
  return state.position, state.force, state.energy, ()


def _chunk_program(step_fn, free, radii, chunk, done_fn, divergence_floor, record_every,
                   use_nbr, stale_fn=None, record_fn=default_record):
  """``run_chunk(state, nbr, budget, start, reference, kwargs) -> (state, nbr,
  k, max force, mean force, hist [chunk, 2], frames, stop code, rebuilds,
  done)``: up to ``budget`` steps from ``state`` (a fresh state first
  evaluates its force: the run's start, not a step), stopping early once
  ``done_fn(state, max force)`` (a minimiser: converged; a flow: its time
  is up). ``reference``: the start's largest force (the divergence test's
  scale, at least ``divergence_floor``). A step that gives non-finite
  forces, diverges, or leaves the model's range (from inside it) is not
  taken. Frames are ``(step, *record_fn(state))`` every ``record_every``
  steps. With ``stale_fn(R, nbr) -> bool`` the list is not rebuilt inside:
  the program stops after the step that made it stale, ``rebuilds`` then 1
  (the host's rebuild is due); without, ``rebuilds`` counts jax-md's."""
  slots = 0 if record_every is None else chunk // record_every + 1

  def stats(F):
    norm = jnp.linalg.norm(F, axis=1)
    n_free = jnp.maximum(jnp.sum(free), 1)
    return jnp.max(jnp.where(free, norm, 0.)), jnp.sum(jnp.where(free, norm, 0.)) / n_free

  def overflow(state, nbr):
    over = state.energy_state.overflow
    return over | (nbr.did_buffer_overflow != 0) if use_nbr else over

  def stop_code(started, state, new, maxf, reference):
    finite = jnp.isfinite(maxf) & jnp.all(jnp.isfinite(new.position))
    diverging = maxf > DIVERGENCE_FACTOR * jnp.maximum(reference, divergence_floor)
    left = new.energy_state.out_of_range & ~state.energy_state.out_of_range
    code = jnp.where(diverging, DIVERGING, jnp.where(left, LEFT_RANGE, 0))
    return jnp.where(~finite, NOT_FINITE, jnp.where(started, 0, code))

  def run_chunk(state, nbr, budget, start, reference, kwargs):
    def cond(carry):
      state, nbr, k, maxf, _, _, code, rebuilds = carry
      going = (k < budget) & ~done_fn(state, maxf) & ~overflow(state, nbr)
      if stale_fn is not None:
        going = going & (rebuilds == 0)
      return (state.fresh | going) & (code == 0)

    def body(carry):
      state, nbr, k, maxf_old, hist, frames, _, rebuilds = carry
      started = state.fresh
      new = step_fn(state, neighbor=nbr, **kwargs)
      if stale_fn is not None:
        new_nbr, rebuilt = nbr, stale_fn(new.position, nbr)
      else:
        new_nbr = nbr.update(new.position) if use_nbr else nbr
        # jax-md moves the reference positions only when it rebuilds the list
        rebuilt = (jnp.any(new_nbr.reference_position != nbr.reference_position) if use_nbr
                   else False)
      maxf, meanf = stats(new.force)
      code = stop_code(started, state, new, maxf, jnp.where(started, maxf, reference))
      take = code == 0
      state, nbr = jax.tree_util.tree_map(lambda a, b: jnp.where(take, a, b),
                                          (new, new_nbr), (state, nbr))
      stepped = take & ~started
      hist = hist.at[jnp.where(stepped, k, chunk)].set(jnp.stack([maxf, meanf]), mode='drop')
      if slots:
        step = start + k + 1
        # the multiples of record_every in (start, step], counted from 0
        slot = jnp.where((step % record_every == 0) & stepped,
                         step // record_every - start // record_every - 1, slots)
        frames = jax.tree_util.tree_map(
            lambda buf, x: buf.at[slot].set(x, mode='drop'), frames,
            (step,) + tuple(record_fn(state)))
      return (state, nbr, k + jnp.where(stepped, 1, 0), jnp.where(take, maxf, maxf_old), hist,
              frames, code, rebuilds + jnp.where(take & rebuilt, 1, 0))

    maxf0 = stats(state.force)[0]
    hist = jnp.zeros((chunk, 2), radii.dtype)
    frames = (-jnp.ones(slots, jnp.int32),) + jax.tree_util.tree_map(
        lambda x: jnp.zeros((slots,) + x.shape, x.dtype), tuple(jax.eval_shape(record_fn, state)))
    state, nbr, k, maxf, hist, frames, code, rebuilds = lax.while_loop(
        cond, body, (state, nbr, 0, maxf0, hist, frames, 0, 0))
    return (state, nbr, k, maxf, stats(state.force)[1], hist, frames, code, rebuilds,
            done_fn(state, maxf))
  return run_chunk


class ChunkRunner:
  """The host loop of a compiled chunk program: neighbour lists (jax-md's
  rebuild inside, or the host's between calls), overflow regrowth, reports
  and observers. :class:`Equilibrator` runs a minimiser on it and
  :class:`foam_md.flow.FlowRunner` a flow in time.

  Args:
    interaction: the energy (:class:`~foam_md.interaction.Interaction`).
    fresh: ``fresh(R, energy_state) -> state``, a state whose first step
      evaluates the forces at ``R`` (the run's start); step_fn:
      ``step_fn(state, neighbor=None, **kwargs) -> state``. A state has
      ``position`` ``[n, 3]``, ``force`` ``[n, 3]``, ``energy``,
      ``energy_state`` and ``fresh``.
    radii: ``[n]`` bubble radii. free: ``[n]`` bool (default all free).
    chunk: steps per compiled chunk.
    done_fn: ``done_fn(state, max force) -> bool``, traced: the run is over.
    divergence_floor: the smallest start force the divergence test scales by.
    neighbor_fn, record_every, neighbor_rebuild: as :class:`Equilibrator`.
    record_fn: ``record_fn(state) -> (position, force, energy, extra)`` of a
      frame, traced (default :func:`default_record`); ``extra`` (a pytree)
      becomes the frame's ``record``.
  """

  def __init__(self, interaction: Interaction, fresh: Callable, step_fn: Callable, radii,
               free=None, chunk: int = 500, done_fn: Optional[Callable] = None,
               divergence_floor: float = 0., neighbor_fn=None,
               record_every: Optional[int] = None, neighbor_rebuild=None,
               record_fn: Callable = default_record):
    radii = jnp.asarray(radii)
    n = radii.shape[0]
    free = jnp.ones(n, bool) if free is None else jnp.asarray(free, bool)
    if chunk <= 0:
      raise FoamInputError(f'chunk must be > 0, got {chunk}')
    if record_every is not None and record_every <= 0:
      raise FoamInputError(f'record_every must be > 0, got {record_every}')
    self.interaction, self.neighbor_fn, self.chunk = interaction, neighbor_fn, chunk
    self._lists = ListKeeper(neighbor_fn) if neighbor_fn is not None else None
    self._host = neighbor_rebuild if neighbor_fn is not None else None
    self._capacity = None  # the largest the energy state grew to in earlier runs
    self._fresh = fresh
    self._record = jax.jit(record_fn)
    run_chunk = _chunk_program(step_fn, free, radii, chunk, done_fn, divergence_floor,
                               record_every, neighbor_fn is not None,
                               self._host.stale if self._host is not None else None, record_fn)
    self._run_chunk = jax.jit(run_chunk)
    # a parameter sweep as one batch: every point advances in the same chunk
    # (all pairs only, so the host rebuild never applies to it)
    self._run_chunk_batch = jax.jit(jax.vmap(run_chunk, in_axes=(0, None, 0, 0, 0, 0)))

  # -- host side ------------------------------------------------------------

  def _neighbor(self, R, neighbor):
    """The list for a run from ``R``: the one handed in (updated; it may be
    stale or too small) or the last one updated, re-allocated on overflow;
    with the host's rebuild, rebuilt at ``R``."""
    if self.neighbor_fn is None:
      return None, 0
    if self._host is not None:
      # always rebuilt at the start: the run then depends on R alone, not on
      # where the last run left the list (its reference, its pair order)
      if neighbor is None:
        neighbor = self._lists.last if self._lists.last is not None else self._lists.at(R)
      return self._rebuilt(neighbor, R)
    if neighbor is not None:
      neighbor = neighbor.update(R)
      if not bool(neighbor.did_buffer_overflow):
        return neighbor, 0
      return self._lists.at(R, fresh=True), 1
    return self._lists.at(R), 0

  def _rebuilt(self, neighbor, R):
    """``(list, reallocations)``: ``neighbor`` rebuilt on the host at ``R``
    ``[n, 3]``, or a new allocation (1) when its pairs overflow it."""
    rebuilt = self._host.rebuild(neighbor, R)
    if rebuilt is not None:
      return rebuilt, 0
    rebuilt = self._host.rebuild(self._lists.at(R, fresh=True), R)
    if rebuilt is None:  # jax-md allocates room for more than its own pairs, the same ones
      raise RuntimeError('a neighbour list allocated at these positions cannot hold their pairs')
    return rebuilt, 1

  def lowered(self, R, neighbor=None, **energy_kwargs) -> list:
    """The program a run from ``R`` compiles (its chunk, which also makes
    its start), lowered for :func:`compile_in_parallel`."""
    R = jnp.asarray(R)
    kw = {k: jnp.asarray(v) for k, v in energy_kwargs.items()}
    neighbor, _ = self._neighbor(R, neighbor)
    state = self._fresh(R, self._energy_state(R, neighbor, self._capacity))
    return [self._run_chunk.lower(state, neighbor, self.chunk, 0, 0., kw)]

  def _energy_state(self, R, neighbor, capacity):
    return self.interaction.init(R, neighbor, capacity)

  def _regrow(self, positions, neighbor, old, new, retries):
    """``(neighbor, energy states)`` to redo an overflowed chunk with: a
    re-allocated list if it overflowed, and fresh energy states at
    ``positions`` (a list of the members' positions) with the grown capacity."""
    if retries > MAX_REGROWTHS:
      raise RuntimeError('the neighbour list (or the energy state) overflows however large it '
                         'is made; the structure is exploding')
    if neighbor is not None and bool(jnp.any(neighbor.did_buffer_overflow)):
      capacity = neighbor.idx.shape[-1] if neighbor.idx.ndim == 2 else neighbor.idx.size
      neighbor = self._lists.at(positions[0], fresh=True,
                                extra_capacity=(retries - 1) * capacity // 2)
    grown = next_capacity(new) if bool(jnp.any(new.overflow)) else next_capacity(old)
    states = [self._energy_state(R, neighbor, grown) for R in positions]
    capacity = states[0].capacity
    for s in states[1:]:
      capacity = _max_capacity(capacity, s.capacity)
    if len(states) > 1:
      states = [self._energy_state(R, neighbor, capacity) for R in positions]
    return neighbor, states

  def _chunk_report(self, run: _Run, state, nbr, k, maxf, meanf, hist, frames, realloc,
                    code) -> Report:
    """Book a chunk of ``k`` steps (0: the start) that stopped with ``code``
    (0, or a key of ``STOP_REASONS``) into ``run`` and report it."""
    e = float(state.energy)
    rows = np.column_stack([np.arange(run.steps + 1, run.steps + k + 1), hist[:k],
                            np.full(k, np.nan)])
    if not k:
      rows = np.array([[0, float(maxf), meanf, e]])
    rows[-1, 3] = e
    run.rows.append(rows)
    run.steps += k
    run.max_force, run.energy = float(maxf), e
    if code:
      run.reason = STOP_REASONS[code]
    steps, extras = frames[0], frames[4]
    recorded = [_frame(int(steps[m]), *(x[m] for x in frames[1:4]),
                       jax.tree_util.tree_map(lambda x: x[m], extras))
                for m in range(len(steps)) if steps[m] >= 0]
    if not recorded or recorded[-1].step != run.steps:
      last = jax.tree_util.tree_map(np.asarray, self._record(state))
      recorded.append(_frame(run.steps, *last))
    return Report(run.steps, k, state.position, state.force, e, run.max_force, meanf, rows,
                  recorded, nbr, realloc, run.reason)

  def irun(self, R, max_steps: int = 100_000, neighbor=None, **energy_kwargs) -> Iterator[Report]:
    """Equilibrate from positions ``R`` ``[n, 3]``, yielding a :class:`Report`
    at step 0 and after each chunk, until converged, out of steps or the
    forces are not finite (or the caller stops iterating)."""
    return self._chunks(_Run(), R, max_steps, neighbor, **energy_kwargs)

  def _chunks(self, run: _Run, R, max_steps, neighbor, **energy_kwargs) -> Iterator[Report]:
    """:meth:`irun`, booking the run into ``run``."""
    if max_steps < 0:
      raise FoamInputError(f'max_steps must be >= 0, got {max_steps}')
    R = jnp.asarray(R)
    kw = {k: jnp.asarray(v) for k, v in energy_kwargs.items()}
    neighbor, reallocations = self._neighbor(R, neighbor)
    state = self._fresh(R, self._energy_state(R, neighbor, self._capacity))
    reference = 0.
    while state.fresh or (run.steps < max_steps and not run.done and run.reason is None):
      # a fresh state's chunk of 0 steps evaluates the start
      budget = 0 if state.fresh else min(self.chunk, max_steps - run.steps)
      if not state.fresh:
        state = self._prepare(state, neighbor, kw)
      new_state, neighbor, k, maxf, meanf, hist, frames, code, rebuilds, grown, done = (
          self._chunk(state, neighbor, budget, run.steps, reference, kw))
      run.done = done
      reallocations += grown
      run.rebuilds += rebuilds
      start_failed = bool(new_state.fresh)  # the start itself gave non-finite forces
      state = new_state.set(fresh=jnp.zeros((), bool)) if start_failed else new_state
      self._capacity = state.energy_state.capacity
      if self._lists is not None:
        self._lists.keep(neighbor)
      report = self._chunk_report(run, state, neighbor, k, np.inf if start_failed else maxf,
                                  meanf, hist, frames, reallocations, code)
      if report.steps == 0:
        reference = report.max_force
      yield report

  def _chunk(self, state, neighbor, budget, start, reference, kw):
    """Up to ``budget`` steps from ``state`` after step ``start``: program
    calls, each redone from its start on an overflow (with a re-allocated
    list or a grown energy state), and with a host rebuild of the list
    after a call that made it stale. Returns ``(state, neighbor, k, max
    force, mean force, hist [k, 2], frames, stop code, rebuilds,
    reallocations, done)``."""
    k, hists, frames, rebuilds, reallocations, retries = 0, [], [], 0, 0, 0
    while True:
      out = self._run_chunk(state, neighbor, budget - k, start + k, reference, kw)
      new_state, new_nbr = out[0], out[1]
      nbr_over = neighbor is not None and bool(new_nbr.did_buffer_overflow)
      if nbr_over or bool(new_state.energy_state.overflow):
        retries += 1
        neighbor, (estate,) = self._regrow([state.position], new_nbr if nbr_over else neighbor,
                                           state.energy_state, new_state.energy_state, retries)
        state = state.set(energy_state=estate)
        reallocations += 1
        continue
      retries, state, neighbor = 0, new_state, new_nbr
      taken, code, rebuilt = int(out[2]), int(out[7]), int(out[8])
      k += taken
      hists.append(np.asarray(out[5])[:taken])
      # the recorded frames fill the first slots: only those leave the device
      recorded = int(np.sum(np.asarray(out[6][0]) >= 0))
      frames.append(jax.tree_util.tree_map(lambda x: np.asarray(x[:recorded]), out[6]))
      rebuilds += rebuilt
      if self._host is None or not rebuilt:
        break
      neighbor, grown = self._rebuilt(neighbor, state.position)
      reallocations += grown
      if k >= budget or code or bool(out[9]):
        break
    return (state, neighbor, k, out[3], float(out[4]), np.concatenate(hists),
            jax.tree_util.tree_map(lambda *f: np.concatenate(f), *frames), code, rebuilds,
            reallocations, bool(out[9]))

  def _prepare(self, state, neighbor, kw):
    """The state a chunk starts from (after the run's start): as it is; a
    flow sets its time step here."""
    return state

  def run(self, R, max_steps: int = 100_000, neighbor=None, observers: Sequence = (),
          progress: Optional[bool] = None, **energy_kwargs) -> Result:
    """Run from positions ``R`` ``[n, 3]`` (see :meth:`irun`) to the end
    (converged: ``done_fn`` held), the step budget or a stop.

    Args:
      max_steps: step budget; 0 evaluates the forces only.
      neighbor: an allocated neighbour list (else the last one, updated).
      observers: :class:`Observer` (or plain ``fn(report)``, called after
        every chunk); a returned string stops the run as its ``stop_reason``.
      progress: show a tqdm bar (default: when stderr is a terminal and the
        run is longer than 10 chunks).
      energy_kwargs: traced parameters passed to the energy.
    """
    observers = [as_observer(o) for o in observers]
    if progress or (progress is None and max_steps > 10 * self.chunk):
      observers.append(progress_bar(max_steps))
    due = [0] * len(observers)
    reason, rows, run = None, [], _Run()
    for report in self._chunks(run, R, max_steps, neighbor, **energy_kwargs):
      rows.append(report.history)
      for m, o in enumerate(observers):
        if report.steps >= due[m]:
          due[m] = (report.steps // o.interval + 1) * o.interval
          reason = reason or o.fn(report)
      if reason is not None:
        break
    reason = report.stop_reason or reason
    return Result(report.position, run.done, report.steps,
                  report.max_force, report.energy, _history(rows), report.neighbor,
                  report.reallocations, reason, run.rebuilds)


class Equilibrator(ChunkRunner):
  """Compiled minimiser for one interaction, reusable across runs and parameters.

  Args:
    interaction: the energy (:class:`~foam_md.interaction.Interaction`).
    shift_fn: jax-md shift function.
    radii: ``[n]`` bubble radii.
    free: ``[n]`` bool, False for fixed bubbles (default all free).
    method: ``'fire'``, ``'descent'`` or ``'overdamped'``.
    force_tol: convergence threshold on the largest net force on a free
      bubble (default ``precision.force_tol``).
    chunk: steps per compiled chunk.
    neighbor_fn: jax-md neighbour list function, or None for all pairs.
    dt: FIRE initial step / overdamped time step; step: descent step factor.
    record_every: record a frame every this many steps (None: none inside
      a chunk; every report still carries the chunk's last state).
    neighbor_rebuild: a :class:`~foam_md.neighbors.HostRebuild` for
      ``neighbor_fn``'s lists: the host rebuilds them between program calls
      (None: jax-md rebuilds them inside the chunk).

  Keyword arguments of :meth:`run` beyond its own are traced energy
  parameters (e.g. a cage's ``r0``): changing their values does not
  recompile, so a parameter sweep compiles once.
  """

  def __init__(self, interaction: Interaction, shift_fn: Callable, radii, free=None,
               method: str = 'fire', force_tol: Optional[float] = None, chunk: int = 500,
               neighbor_fn=None, dt: Optional[float] = None, step: Optional[float] = None,
               record_every: Optional[int] = None, neighbor_rebuild=None):
    radii = jnp.asarray(radii)
    free = jnp.ones(radii.shape[0], bool) if free is None else jnp.asarray(free, bool)
    self.force_tol = precision.force_tol(radii.dtype) if force_tol is None else force_tol
    fresh, step_fn = stepper(minimizer_method(method, shift_fn, radii, dt, step),
                             force_function(interaction, free))
    tol = self.force_tol
    super().__init__(interaction, fresh, step_fn, radii, free, chunk,
                     lambda state, maxf: maxf <= tol, tol, neighbor_fn, record_every,
                     neighbor_rebuild)

  def run_batch(self, R, max_steps: int = 100_000, stop_fn: Optional[Callable] = None,
                devices: Optional[Sequence] = None, **batched_kwargs) -> list:
    """Equilibrate from ``R`` ``[n, 3]`` once per value of the traced energy
    parameters, all points at once: ``batched_kwargs`` are ``[b]`` arrays (e.g.
    ``r0=[0.5, 0.7, 0.9]``) and one compiled, vmapped chunk advances the ``b``
    runs together (a point that converged, or that ``stop_fn(R, **point
    kwargs) -> reason`` stopped, takes no more steps). All pairs only.

    With several ``devices`` (default: this process's, ``jax.local_devices()``)
    the batch axis is sharded across them (a ``NamedSharding`` over a 1-d
    mesh), the batch padded to a multiple of their number with copies of its
    last point, which take no steps. Returns one :class:`Result` per point."""
    if self.neighbor_fn is not None:
      raise FoamInputError('a batched sweep needs all pairs: this scene uses a neighbour list')
    if max_steps < 0:
      raise FoamInputError(f'max_steps must be >= 0, got {max_steps}')
    kw = {k: jnp.asarray(v) for k, v in batched_kwargs.items()}
    sizes = {v.shape for v in kw.values()}
    if len(sizes) != 1 or len(next(iter(sizes))) != 1:
      raise FoamInputError('batched parameters must be 1-d arrays of one length, got shapes '
                           + ', '.join(f'{k} {v.shape}' for k, v in kw.items()))
    points = next(iter(sizes))[0]
    place, b = _batch_placement(points, devices)
    kw = {k: jnp.concatenate([v, jnp.repeat(v[-1:], b - points)]) for k, v in kw.items()}
    real = np.arange(b) < points
    R = jnp.asarray(R)

    def member(tree, m):
      return jax.tree_util.tree_map(lambda x: x[m], tree)
    state = stack([self._fresh(R, self._energy_state(R, None, self._capacity))] * b)
    runs = [_Run() for _ in range(b)]
    reallocations, retries, reference = np.zeros(b, int), 0, np.zeros(b)

    def active():
      return real & np.array([r.steps < max_steps and not r.max_force <= self.force_tol
                              and r.reason is None for r in runs])
    while bool(np.any(state.fresh)) or active().any():
      starts = np.array([r.steps for r in runs])
      budget = np.where(active() & ~np.asarray(state.fresh),
                        np.minimum(self.chunk, max_steps - starts), 0)
      out = self._run_chunk_batch(*place((state, None, budget, starts, reference, kw)))
      new_state = out[0]
      over = np.asarray(new_state.energy_state.overflow)
      if over.any():
        retries += 1
        _, states = self._regrow([member(state.position, m) for m in range(b)], None,
                                 state.energy_state, new_state.energy_state, retries)
        state = state.set(energy_state=stack(states))
        reallocations += over
        continue
      retries, started = 0, np.asarray(state.fresh)
      failed = np.asarray(new_state.fresh)  # starts that gave non-finite forces
      state = new_state.set(fresh=jnp.zeros(b, bool))
      # the points' records from one host copy: an eager slice of each device
      # array per point costs ~0.3 ms, most of a large batch's time
      host = jax.tree_util.tree_map(np.asarray, state)
      k, maxf, meanf, hist = (np.asarray(x) for x in out[2:6])
      frames, codes = jax.tree_util.tree_map(np.asarray, out[6]), np.asarray(out[7])
      for m in np.flatnonzero(k | started):
        self._chunk_report(runs[m], member(host, m), None, int(k[m]),
                           np.inf if failed[m] else maxf[m], float(meanf[m]), hist[m],
                           member(frames, m), 0, int(codes[m]))
        if started[m]:
          reference[m] = runs[m].max_force
        elif runs[m].reason is None and stop_fn is not None and real[m]:
          runs[m].reason = stop_fn(host.position[m], **{key: v[m] for key, v in kw.items()})
    self._capacity = state.energy_state.capacity
    positions = np.asarray(state.position)
    return [Result(positions[m], bool(r.max_force <= self.force_tol), r.steps,
                   r.max_force, r.energy, _history(r.rows), None, int(reallocations[m]), r.reason)
            for m, r in enumerate(runs[:points])]


def _batch_placement(points: int, devices: Optional[Sequence]):
  """``(place, b)``: ``place(tree)`` puts the leaves of a batch (leading axis
  ``b``, ``points`` padded to a multiple of the devices' number) on
  ``devices``, sharded along that axis; one device: as they are."""
  devices = jax.local_devices() if devices is None else list(devices)
  if len(devices) == 1:
    return (lambda tree: tree), points
  mesh = jax.sharding.Mesh(np.asarray(devices), ('batch',))
  sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec('batch'))
  b = -(-points // len(devices)) * len(devices)
  return (lambda tree: jax.device_put(tree, sharding)), b


def _frame(step, position, force, energy, extra) -> Frame:
  return Frame(step, np.asarray(position), np.asarray(force), float(energy),
               None if extra == () else extra)


def _history(rows):
  table = np.concatenate(rows)
  return History(table[:, 0].astype(int), table[:, 1], table[:, 2], table[:, 3])
