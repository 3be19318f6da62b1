"""Equilibration: move the free bubbles until the net forces vanish.

Three methods, each a jax-md style ``(init_fn, apply_fn)`` pair:

- ``fire`` (default): jax-md's FIRE (``jax_md.minimize.fire_descent``).
- ``descent``: the original study's steepest descent. All bubbles move at once
  (simultaneous update: sequential updates rippled through symmetric
  structures) by ``step * F_i``, the displacement capped at ``0.1 R_i``.
- ``overdamped``: overdamped dynamics ``dr/dt = F / gamma`` at zero temperature,
  jax-md's ``simulate.brownian`` with ``kT = 0``.

The run is converged when the largest net force on a free bubble is below
``force_tol``. Steps run in jitted chunks (``lax.while_loop``) that stop early
on convergence; between chunks the host records the history, evaluates the
energy (only there, to save work), calls ``on_chunk`` (e.g. to write a
trajectory frame) and advances a progress bar. With a neighbour list the list
is updated every step; when its buffer overflows, the chunk is redone from the
last good state with a re-allocated list, so an overflow is never silent.

An energy function may carry ``energy_fn.warm_start = (init_state(R,
neighbor), energy(R, neighbor, state, **kwargs) -> (energy, state))``: the
same energy with a state handed from each evaluation to the next. The
Morse-Witten energies have it (the state is the contact forces, so each step's
contact solve starts from the last step's forces: a few Newton iterations
instead of a solve from scratch), and the minimisers here use it. A dict state
with a ``'force_scale'`` entry gets the largest net force on a free bubble
stored there after each evaluation, so that the energy can solve the next
step only as accurately as its forces need (Morse-Witten's ``step_tol``).
The state is made on the host: ``init_state(R, neighbor, grow=None)`` may
size its arrays from the data (as a neighbour list does; it holds nothing
else of ``R``) and from an earlier state ``grow``. A dict state whose
``'overflow'`` entry turns True ran out of capacity: the chunk is redone from
the last good state with ``init_state(R, neighbor, grow=that state)``, as for
a neighbour list; a new run starts with ``grow`` = the last run's final state.
"""
import sys
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
import jax
import jax.numpy as jnp
from jax import lax
from jax_md import dataclasses, minimize, simulate

from foam_md.errors import FoamInputError
from foam_md.neighbors import ListKeeper

METHODS = ('fire', 'descent', 'overdamped')


@dataclasses.dataclass
class DescentState:
  """State of the descent and overdamped methods: positions ``[n, 3]`` and the
  masked net forces ``[n, 3]`` at them."""
  position: jnp.ndarray
  force: jnp.ndarray


@dataclass(frozen=True)
class History:
  """Per-step record (numpy arrays of equal length ``[steps]``).

  ``max_force`` and ``mean_force`` are the largest and mean net force on a free
  bubble after the step; ``energy`` is NaN except at the logged steps."""
  step: np.ndarray
  max_force: np.ndarray
  mean_force: np.ndarray
  energy: np.ndarray


@dataclass(frozen=True)
class Result:
  """Outcome of :func:`equilibrate`. ``position`` ``[n, 3]``; ``steps`` taken;
  ``max_force`` at the end; ``energy`` at the end; ``neighbor`` the final
  neighbour list (or None); ``reallocations`` of the neighbour list or of
  the energy state (the Morse-Witten slot table); ``stop_reason`` why a run
  stopped before converging or using its budget (None otherwise)."""
  position: jnp.ndarray
  converged: bool
  steps: int
  max_force: float
  energy: float
  history: History
  neighbor: object
  reallocations: int
  stop_reason: Optional[str] = None


def masked_force_fn(energy_fn: Callable, free) -> Callable:
  """``force_fn(R, **kwargs) = -grad energy`` with fixed bubbles' rows zeroed."""
  free = jnp.asarray(free)[:, None]
  grad = jax.grad(energy_fn)

  def force_fn(R, **kwargs):
    return jnp.where(free, -grad(R, **kwargs), 0.)
  return force_fn


def descent(force_fn: Callable, shift_fn: Callable, radii, step: float = 0.1,
            max_move: float = 0.1):
  """The original study's simultaneous steepest descent: each bubble moves by
  ``step F_i``, at most ``max_move R_i`` (the study's cap is 0.1 R).

  ``force_fn(R, warm, **kwargs) -> (F, warm)`` threads an energy state (``()``
  for energies without one); states are ``(DescentState, warm)``."""
  cap = max_move * jnp.asarray(radii)[:, None]

  def init_fn(R, warm, **kwargs):
    F, warm = force_fn(R, warm, **kwargs)
    return DescentState(R, F), warm

  def apply_fn(states, **kwargs):
    state, warm = states
    F = state.force
    norm = jnp.linalg.norm(F, axis=1, keepdims=True)
    move = step * F * jnp.minimum(1., cap / jnp.maximum(step * norm, 1e-300))
    R = shift_fn(state.position, move)
    F, warm = force_fn(R, warm, **kwargs)
    return DescentState(R, F), warm
  return init_fn, apply_fn


def overdamped(force_fn: Callable, shift_fn: Callable, dt: float = 0.1,
               gamma: float = 1.0):
  """Zero-temperature overdamped dynamics via ``jax_md.simulate.brownian``
  (one force evaluation per step: brownian is handed the force already known
  at its position). ``force_fn`` and the energy state as in :func:`descent`;
  states are ``((DescentState, brownian state), warm)``."""
  init, apply = simulate.brownian(lambda R, _known_force=None, **kwargs: _known_force,
                                  shift_fn, dt, kT=0., gamma=gamma)
  key = jax.random.PRNGKey(0)

  def init_fn(R, warm, **kwargs):
    s = init(key, R)
    F, warm = force_fn(s.position, warm, **kwargs)
    return (DescentState(s.position, F), s), warm

  def apply_fn(states, **kwargs):
    (known, s), warm = states
    s = apply(s, _known_force=known.force, **kwargs)
    F, warm = force_fn(s.position, warm, **kwargs)
    return (DescentState(s.position, F), s), warm
  return init_fn, apply_fn


def _stateful(method, force_fn, shift_fn, radii, dt, step):
  """``(init_fn(R, warm), apply_fn, observe)`` of the descent or overdamped
  method for ``force_fn(R, warm, **kwargs) -> (F, warm)``."""
  if method == 'descent':
    init_fn, apply_fn = descent(force_fn, shift_fn, radii, step=step or 0.1)
    return init_fn, apply_fn, lambda s: (s[0].position, s[0].force)
  if method == 'overdamped':
    init_fn, apply_fn = overdamped(force_fn, shift_fn, dt=dt or 0.1)
    return init_fn, apply_fn, lambda s: (s[0][0].position, s[0][0].force)
  raise FoamInputError(f"unknown equilibration method {method!r}; use one of {', '.join(METHODS)}")


def minimizer(method: str, force_fn: Callable, shift_fn: Callable, radii,
              dt: Optional[float] = None, step: Optional[float] = None):
  """``(init_fn, apply_fn, observe)`` for a method name and a plain
  ``force_fn(R, **kwargs)``; ``observe(state)`` returns ``(position, force)``."""
  if method == 'fire':
    init_fn, apply_fn = minimize.fire_descent(force_fn, shift_fn,
                                              dt_start=dt or 0.1, dt_max=4 * (dt or 0.1))
    return init_fn, apply_fn, lambda s: (s.position, s.force)
  init_fn, apply_fn, observe = _stateful(
      method, lambda R, warm, **kwargs: (force_fn(R, **kwargs), warm), shift_fn, radii, dt, step)
  return lambda R, **kwargs: init_fn(R, (), **kwargs), apply_fn, observe


def _fire_with_state(force_fn, shift_fn, dt_start=0.1, dt_max=0.4, n_min=5, f_inc=1.1,
                     f_dec=0.5, alpha_start=0.1, f_alpha=0.99):
  """jax-md's FIRE (``minimize.fire_descent``: the same velocity-Verlet step
  and FIRE update, operation by operation) for ``force_fn(R, state, **kwargs)
  -> (F, state)``. States are ``(FireDescentState, energy state)``."""
  from jax_md import util
  dt_start, dt_max, n_min, f_inc, f_dec, alpha_start, f_alpha = util.static_cast(
      dt_start, dt_max, n_min, f_inc, f_dec, alpha_start, f_alpha)

  def init_fn(R, warm, **kwargs):
    F, warm = force_fn(R, warm, **kwargs)
    mass = 1.0
    return minimize.FireDescentState(R, jnp.zeros_like(R), F, mass, dt_start, alpha_start,
                                     jnp.zeros((), jnp.int32)), warm

  def apply_fn(states, **kwargs):
    state, warm = states
    R, P, F, M, dt, alpha, n_pos = dataclasses.unpack(state)
    # simulate.velocity_verlet
    dt_vv = util.f32(dt)
    dt_2 = util.f32(dt_vv / 2)
    P = P + dt_2 * F
    R = shift_fn(R, dt_vv * P / M, **kwargs)
    F, warm = force_fn(R, warm, **kwargs)
    P = P + dt_2 * F
    # minimize.fire_descent
    F_norm = jnp.sqrt(jnp.sum(F ** 2) + 1e-6)
    P_norm = jnp.sqrt(jnp.sum(P ** 2))
    F_dot_P = jnp.sum(F * P)
    P = P + alpha * (F * P_norm / F_norm - P)
    n_pos = jnp.where(F_dot_P >= 0, n_pos + 1, 0)
    dt_choice = jnp.array([dt * f_inc, dt_max])
    dt = jnp.where(F_dot_P > 0, jnp.where(n_pos > n_min, jnp.min(dt_choice), dt), dt)
    dt = jnp.where(F_dot_P < 0, dt * f_dec, dt)
    alpha = jnp.where(F_dot_P > 0, jnp.where(n_pos > n_min, alpha * f_alpha, alpha), alpha)
    alpha = jnp.where(F_dot_P < 0, alpha_start, alpha)
    P = (F_dot_P >= 0) * P
    return minimize.FireDescentState(R, P, F, M, dt, alpha, n_pos), warm
  return init_fn, apply_fn


def _warm_start_minimizer(method, warm_start, free, shift_fn, radii, dt, step, use_nbr):
  """The minimiser of ``method`` for an energy that carries a state from one
  evaluation to the next (``energy_fn.warm_start``, e.g. the Morse-Witten
  contact forces, so that each contact solve starts from the last one): the
  same steps as :func:`minimizer`, with the state threaded through. Returns
  ``(init_fn(R, warm), apply_fn, observe, energy_of)`` on states
  ``(minimiser state, energy state)``."""
  _, energy_state = warm_start
  free = jnp.asarray(free)[:, None]

  def energy_s(R, neighbor, warm, **kwargs):
    return energy_state(R, neighbor if use_nbr else None, warm, **kwargs)

  def force_fn(R, warm, neighbor=None, **kwargs):
    grad, warm = jax.grad(lambda R: energy_s(R, neighbor, warm, **kwargs), has_aux=True)(R)
    F = jnp.where(free, -grad, 0.)
    if isinstance(warm, dict) and 'force_scale' in warm:
      warm = {**warm, 'force_scale': jnp.max(jnp.linalg.norm(F, axis=1))}
    return F, warm

  if method == 'fire':
    m_init, m_apply = _fire_with_state(force_fn, shift_fn, dt_start=dt or 0.1,
                                       dt_max=4 * (dt or 0.1))
    observe = lambda states: (states[0].position, states[0].force)
  else:
    m_init, m_apply, observe = _stateful(method, force_fn, shift_fn, radii, dt, step)

  def init_fn(R, warm, neighbor=None, **kwargs):
    return m_init(R, warm, neighbor=neighbor, **kwargs)

  def apply_fn(states, neighbor=None, **kwargs):
    return m_apply(states, neighbor=neighbor, **kwargs)

  def energy_of(states, neighbor, **kwargs):
    return energy_s(observe(states)[0], neighbor, states[1], **kwargs)[0]
  return init_fn, apply_fn, observe, energy_of


def _progress(total, enabled):
  if enabled is None:
    enabled = sys.stderr.isatty()
  if not enabled:
    return None
  from tqdm import tqdm
  return tqdm(total=total, unit='step', leave=False)


class Equilibrator:
  """Compiled minimiser for one energy, reusable across runs and parameters.

  Args:
    energy_fn: ``energy_fn(R, **kwargs)``, or ``energy_fn(R, neighbor,
      **kwargs)`` when ``neighbor_fn`` is given.
    shift_fn: jax-md shift function.
    radii: ``[n]`` bubble radii.
    free: ``[n]`` bool, False for fixed bubbles (default all free).
    method: ``'fire'``, ``'descent'`` or ``'overdamped'``.
    force_tol: convergence threshold on the largest net force on a free
      bubble (default 1e-10 in float64, 1e-5 in float32).
    chunk: steps per jitted chunk (and between ``on_chunk`` calls).
    neighbor_fn: jax-md neighbour list function, or None for all pairs.
    dt: FIRE initial step / overdamped time step; step: descent step factor.

  Keyword arguments of :meth:`run` beyond its own are traced energy
  parameters (e.g. a cage's ``r0``): changing their values does not
  recompile, so a parameter sweep compiles once.
  """

  def __init__(self, energy_fn: Callable, shift_fn: Callable, radii, free=None,
               method: str = 'fire', force_tol: Optional[float] = None,
               chunk: int = 500, neighbor_fn=None, dt: Optional[float] = None,
               step: Optional[float] = None):
    radii = jnp.asarray(radii)
    n = radii.shape[0]
    free = jnp.ones(n, bool) if free is None else jnp.asarray(free, bool)
    if force_tol is None:
      force_tol = 1e-10 if radii.dtype == jnp.float64 else 1e-5
    if chunk <= 0:
      raise FoamInputError(f'chunk must be > 0, got {chunk}')
    self.neighbor_fn, self.chunk, self.force_tol = neighbor_fn, chunk, force_tol
    # lists for new runs keep the structure of the last one (no recompilation),
    # and energy states at least the capacity the last run grew to
    self._lists = ListKeeper(neighbor_fn) if neighbor_fn is not None else None
    self._last_warm = None
    use_nbr = neighbor_fn is not None

    def energy(R, neighbor=None, **kwargs):
      return energy_fn(R, neighbor, **kwargs) if use_nbr else energy_fn(R, **kwargs)

    warm_start = getattr(energy_fn, 'warm_start', None)
    self.warm_start = warm_start
    if warm_start is None:
      force_fn = masked_force_fn(energy, free)
      plain_init, apply_fn, observe = minimizer(method, force_fn, shift_fn, radii, dt, step)

      def init_fn(R, warm, **kwargs):
        return plain_init(R, **kwargs)

      def energy_of(state, nbr, **kwargs):
        return energy(observe(state)[0], nbr, **kwargs)
    else:
      # the energy carries state between evaluations (Morse-Witten: the contact
      # forces, so that each step's solve starts from the last one)
      init_fn, apply_fn, observe, energy_of = _warm_start_minimizer(
          method, warm_start, free, shift_fn, radii, dt, step, use_nbr)
    self._observe = observe
    self._use_nbr = use_nbr

    def stats(F):
      norm = jnp.linalg.norm(F, axis=1)
      n_free = jnp.maximum(jnp.sum(free), 1)
      return jnp.max(jnp.where(free, norm, 0.)), jnp.sum(jnp.where(free, norm, 0.)) / n_free

    def overflow(state, nbr):
      over = (nbr.did_buffer_overflow != 0) if use_nbr else jnp.zeros((), bool)
      return (over | _warm_overflow(state[1])) if warm_start is not None else over

    def run_chunk(state, nbr, budget, kwargs):
      def cond(carry):
        state, nbr, k, maxf, hist = carry
        return (k < budget) & (maxf > force_tol) & ~overflow(state, nbr)

      def body(carry):
        state, nbr, k, _, hist = carry
        state = apply_fn(state, neighbor=nbr, **kwargs)
        position, F = observe(state)
        if use_nbr:
          nbr = nbr.update(position)
        maxf, meanf = stats(F)
        hist = hist.at[k].set(jnp.stack([maxf, meanf]))
        return state, nbr, k + 1, maxf, hist

      maxf0 = stats(observe(state)[1])[0]
      hist = jnp.zeros((chunk, 2), radii.dtype)
      state, nbr, k, maxf, hist = lax.while_loop(cond, body, (state, nbr, 0, maxf0, hist))
      # the energy is evaluated once per chunk, inside the same compilation
      return state, nbr, k, maxf, hist, energy_of(state, nbr, **kwargs)

    def init(R, nbr, warm, kwargs):
      state = init_fn(R, warm, neighbor=nbr, **kwargs)
      return state, stats(observe(state)[1]), energy_of(state, nbr, **kwargs)

    self._run_chunk = jax.jit(run_chunk)
    self._init = jax.jit(init)
    # a parameter sweep as one batch: every point advances in the same chunk
    self._run_chunk_batch = jax.jit(jax.vmap(run_chunk, in_axes=(0, None, 0, 0)))
    self._init_batch = jax.jit(jax.vmap(init, in_axes=(None, None, 0, 0)))

  def _new_warm(self, R, neighbor, grow=None):
    """A fresh energy state at ``R`` (``()`` for an energy without one);
    ``grow``: an earlier state, whose capacity the new one keeps (and
    exceeds, if it overflowed)."""
    if self.warm_start is None:
      return ()
    nbr = neighbor if self._use_nbr else None
    if grow is None:
      return self.warm_start[0](R, nbr)
    return self.warm_start[0](R, nbr, grow=grow)

  def run(self, R, max_steps: int = 100_000, neighbor=None,
          on_chunk: Optional[Callable] = None, progress: Optional[bool] = None,
          stop_fn: Optional[Callable] = None, **energy_kwargs) -> Result:
    """Equilibrate from positions ``R`` ``[n, 3]``.

    Args:
      max_steps: step budget; 0 evaluates the forces only.
      neighbor: an allocated neighbour list (allocated from ``R`` if None).
      on_chunk: ``on_chunk(step, R, F, energy)`` after each chunk, host side.
      progress: show a tqdm bar (default: when stderr is a terminal).
      stop_fn: ``stop_fn(R, neighbor) -> None or a reason`` after each chunk;
        a reason ends the run (e.g. the model left its range of validity).
      energy_kwargs: traced parameters passed to the energy function.
    """
    if max_steps < 0:
      raise FoamInputError(f'max_steps must be >= 0, got {max_steps}')
    R = jnp.asarray(R)
    kw = {k: jnp.asarray(v) for k, v in energy_kwargs.items()}
    reallocations = 0
    if self.neighbor_fn is not None:
      if neighbor is not None:
        # a list handed in may be stale or too small for R
        neighbor = neighbor.update(R)
        if bool(neighbor.did_buffer_overflow):
          neighbor, reallocations = None, 1
      if neighbor is None:
        neighbor = self._lists.at(R)
    observe, chunk = self._observe, self.chunk
    warm = self._new_warm(R, neighbor, self._last_warm)
    state, (max_force, mean_force), e = self._init(R, neighbor, warm, kw)
    max_force, mean_force, e = float(max_force), float(mean_force), float(e)
    position, F = observe(state)
    steps, retries = 0, 0
    records = [np.array([[0, max_force, mean_force, e]])]
    if on_chunk is not None:
      on_chunk(0, position, F, e)
    bar = _progress(max_steps, progress if max_steps > 10 * chunk else False)
    stop_reason = None
    while steps < max_steps and not max_force <= self.force_tol and stop_reason is None:
      budget = min(chunk, max_steps - steps)
      new_state, new_nbr, k, maxf, hist, e = self._run_chunk(state, neighbor, budget, kw)
      nbr_over = self.neighbor_fn is not None and bool(new_nbr.did_buffer_overflow)
      warm_over = self.warm_start is not None and bool(_warm_overflow(new_state[1]))
      if nbr_over or warm_over:
        # redo the chunk from the last good state with a bigger list (or
        # energy state); a chunk that overflows again gets ever more capacity
        retries += 1
        if retries > 10:
          raise RuntimeError('the neighbour list (or the energy state) overflows however '
                             'large it is made; the structure is exploding')
        position = observe(state)[0]
        if nbr_over:
          capacity = neighbor.idx.shape[-1] if neighbor.idx.ndim == 2 else neighbor.idx.size
          neighbor = self._lists.at(position, fresh=True,
                                    extra_capacity=(retries - 1) * capacity // 2)
        if self.warm_start is not None:
          # the energy state has the list's size; after its own overflow it grows
          state = (state[0], self._new_warm(position, neighbor,
                                            new_state[1] if warm_over else state[1]))
        reallocations += 1
        continue
      retries = 0
      state, neighbor, k = new_state, new_nbr, int(k)
      if not np.isfinite(float(maxf)):
        stop_reason = 'the forces are not finite'
      steps += k
      max_force = float(maxf)
      position, F = observe(state)
      e = float(e)
      records.append(_history_rows(steps - k, k, np.asarray(hist), e))
      if on_chunk is not None:
        on_chunk(steps, position, F, e)
      if stop_fn is not None:
        stop_reason = stop_fn(position, neighbor)
      if bar is not None:
        bar.update(k)
        bar.set_postfix(max_force=f'{max_force:.2e}')
    if bar is not None:
      bar.close()
    if self._lists is not None:
      self._lists.keep(neighbor)
    if self.warm_start is not None:
      self._last_warm = state[1]
    return Result(position, bool(max_force <= self.force_tol), steps, max_force, e,
                  _history(records), neighbor, reallocations, stop_reason)


  def run_batch(self, R, max_steps: int = 100_000, stop_fn: Optional[Callable] = None,
                **batched_kwargs) -> list:
    """Equilibrate from ``R`` ``[n, 3]`` once per value of the traced energy
    parameters, all points at once: ``batched_kwargs`` are ``[b]`` arrays (e.g.
    ``r0=[0.5, 0.7, 0.9]``) and one compiled, vmapped chunk advances the ``b``
    runs together (a point that converged, or that ``stop_fn(R) -> reason``
    stopped, takes no more steps). All pairs only (no neighbour list).
    Returns one :class:`Result` per point."""
    if self.neighbor_fn is not None:
      raise FoamInputError('a batched sweep needs all pairs: this scene uses a neighbour list')
    if max_steps < 0:
      raise FoamInputError(f'max_steps must be >= 0, got {max_steps}')
    kw = {k: jnp.asarray(v) for k, v in batched_kwargs.items()}
    sizes = {v.shape for v in kw.values()}
    if len(sizes) != 1 or len(next(iter(sizes))) != 1:
      raise FoamInputError('batched parameters must be 1-d arrays of one length, got shapes '
                           + ', '.join(f'{k} {v.shape}' for k, v in kw.items()))
    b = next(iter(sizes))[0]
    R = jnp.asarray(R)

    def stack(states):
      return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *states)

    def member(tree, m):
      return jax.tree_util.tree_map(lambda x: x[m], tree)
    warm = stack([self._new_warm(R, None)] * b)
    state, (maxf, meanf), e = self._init_batch(R, None, warm, kw)
    maxf, meanf, e = np.asarray(maxf), np.asarray(meanf), np.asarray(e)
    steps, reallocations = np.zeros(b, int), np.zeros(b, int)
    records = [[np.array([[0, maxf[m], meanf[m], e[m]]])] for m in range(b)]
    reasons = [None] * b
    retries = 0

    def active():
      return (steps < max_steps) & ~(maxf <= self.force_tol) & np.array([r is None for r in reasons])
    while active().any():
      budget = np.where(active(), np.minimum(self.chunk, max_steps - steps), 0)
      new_state, _, k, new_maxf, hist, new_e = self._run_chunk_batch(state, None, budget, kw)
      over = (np.asarray(_warm_overflow(new_state[1])) if self.warm_start is not None
              else np.zeros(b, bool))
      if over.any():
        retries += 1
        if retries > 10:
          raise RuntimeError('the energy state overflows however large it is made; '
                             'the structure is exploding')
        # a fresh state carries nothing of R but its size, so the batch takes
        # the largest of its members' grown states for all of them
        grown = [self._new_warm(self._observe(member(state, m))[0], None, member(new_state[1], m))
                 for m in np.flatnonzero(over)]
        largest = max(grown, key=lambda g: sum(x.size for x in jax.tree_util.tree_leaves(g)))
        state = (state[0], stack([largest] * b))
        reallocations += over
        continue
      retries = 0
      state, k, maxf, e = new_state, np.asarray(k), np.asarray(new_maxf), np.asarray(new_e)
      hist = np.asarray(hist)
      for m in np.flatnonzero(k):
        records[m].append(_history_rows(steps[m], k[m], hist[m], e[m]))
        if not np.isfinite(maxf[m]):
          reasons[m] = 'the forces are not finite'
        elif stop_fn is not None:
          reasons[m] = stop_fn(self._observe(member(state, m))[0],
                               **{key: v[m] for key, v in kw.items()})
      steps += k
    results = []
    for m in range(b):
      results.append(Result(self._observe(member(state, m))[0], bool(maxf[m] <= self.force_tol),
                            int(steps[m]), float(maxf[m]), float(e[m]), _history(records[m]),
                            None, int(reallocations[m]), reasons[m]))
    return results


def _history_rows(start, k, hist, energy):
  """``[k, 4]`` history rows (step, max force, mean force, energy) of a
  chunk of ``k`` steps after step ``start``: ``hist`` ``[chunk, 2]``, the
  energy only at its last step."""
  rows = np.column_stack([np.arange(start + 1, start + k + 1), hist[:k], np.full(k, np.nan)])
  rows[-1, 3] = energy
  return rows


def _history(records):
  table = np.concatenate(records)
  return History(table[:, 0].astype(int), table[:, 1], table[:, 2], table[:, 3])


def _warm_overflow(warm):
  if isinstance(warm, dict) and 'overflow' in warm:
    return warm['overflow']
  return jnp.zeros((), bool)


def equilibrate(energy_fn: Callable, shift_fn: Callable, R, radii, free=None,
                method: str = 'fire', force_tol: Optional[float] = None,
                max_steps: int = 100_000, chunk: int = 500, neighbor_fn=None,
                neighbor=None, dt: Optional[float] = None, step: Optional[float] = None,
                on_chunk: Optional[Callable] = None, progress: Optional[bool] = None,
                **energy_kwargs) -> Result:
  """One-shot :class:`Equilibrator` run (compiles each call; build an
  Equilibrator to reuse the compilation)."""
  return Equilibrator(energy_fn, shift_fn, radii, free, method, force_tol, chunk,
                      neighbor_fn, dt, step).run(R, max_steps, neighbor, on_chunk,
                                                 progress, **energy_kwargs)
