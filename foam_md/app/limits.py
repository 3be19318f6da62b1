"""What fits: the magnitudes a run can represent and the memory it needs.

A config is checked against these before anything is built or allocated, so
that a number that would overflow, or a scene too large for the machine, is
a one-line error naming its key instead of a NaN, a traceback or an abort.
"""
import math

from foam_md.errors import FoamInputError
from foam_md import neighbors

# Representable ranges, so that no sum, difference or product a run forms
# (k r^2, Bo R^3, |R_i - R_j|^2) overflows float64, or float32 for forces of
# physical size: lengths (coordinates, radii, box sides, moves, cage radii and
# centres, wall offsets, skin) within LENGTH_MAX R0 in magnitude and radii at
# least LENGTH_MIN R0; every other number within PARAMETER_MAX in magnitude;
# (the Durian exponent's bound, 10, is on foam_md.models.Durian.alpha);
# integers (counts, indices, the seed) at most COUNT_MAX in magnitude, so that
# a count, and a step counter plus a chunk, fit int32, what jit and jax-md's
# loops take (a larger count reaches XLA's C++ and aborts the process).
LENGTH_MAX = 1e6
LENGTH_MIN = 1e-6
PARAMETER_MAX = 1e12
COUNT_MAX = 10**9
LENGTH_KEYS = frozenset({'positions', 'box', 'radii', 'separation', 'spacing', 'displace', 'r0',
                         'center', 'offset', 'skin'})
# Sizes that fit: at most MAX_BUBBLES bubbles, and a run's memory, estimated
# from the bubble count (the model's bytes_per_bubble: positions, forces, FIRE
# state, the neighbour list, the Morse-Witten slot table and its Newton blocks,
# with jit's temporaries), all pairs (PAIR_BYTES a pair, without a neighbour list)
# or a periodic cell list (CELL_BYTES a cell, with one), at most
# MEMORY_MAX bytes; both are rough upper estimates.
MAX_BUBBLES = 10**7
CELL_BYTES = 64
PAIR_BYTES = 64  # all pairs: [n, n] displacements, distances and masks
MEMORY_MAX = 256 * 2**30
# A compiled chunk's recorded frames take FRAME_BYTES a bubble (position,
# force); foam_md.scene.CHUNK_MAX bounds its steps.
FRAME_BYTES = 56


def check_magnitudes(value, where, key):
  """Raise for the first number of ``value`` (plain data of a table, nested
  lists and tables; ``key`` the name it sits under) beyond the representable
  ranges above."""
  if isinstance(value, dict):
    for k, v in value.items():
      check_magnitudes(v, f'{where}.{k}', k)
  elif isinstance(value, (list, tuple)):
    for n, v in enumerate(value):
      check_magnitudes(v, f'{where}[{n}]', key)
  elif isinstance(value, bool):
    return
  elif isinstance(value, int):
    if abs(value) > COUNT_MAX:
      raise FoamInputError(f'{where}: must be at most {COUNT_MAX:.0e} in magnitude (int32), '
                           f'got {value}')
  elif isinstance(value, float):
    bound, what = ((LENGTH_MAX, ' R0 (a length)') if key in LENGTH_KEYS else (PARAMETER_MAX, ''))
    if abs(value) > bound:
      raise FoamInputError(f'{where}: must be at most {bound:g}{what} in magnitude, '
                           f'got {value:g}')


def check_size(cfg, n: int, box_sides, key: str) -> None:
  """Refuse a scene of ``n`` bubbles (a :class:`foam_md.app.config.Config` ``cfg``; (periodic box sides ``box_sides`` in R0,
  or None) whose run would not fit: above MAX_BUBBLES, or above MEMORY_MAX
  bytes by the estimate above. ``key`` names what sets the size."""
  if n > MAX_BUBBLES:
    raise FoamInputError(f'{key}: makes about {n:.3g} bubbles; at most {MAX_BUBBLES:.0e} '
                         'bubbles fit in memory')
  memory = n * cfg.model.bytes_per_bubble
  eq = cfg.equilibrate
  listed = neighbors.wanted(n, eq.neighbor_list)
  if not listed:
    memory += n * n * PAIR_BYTES
  elif box_sides is not None:
    s = cfg.structure
    radius = max(s.radii) if isinstance(s.radii, list) else s.radii
    cell = cfg.model.interaction_range([radius]) + eq.skin
    cells = math.prod(max(1., side / cell) for side in box_sides)
    if cells * CELL_BYTES > MEMORY_MAX:
      raise FoamInputError(f'structure.box: a cell list of {cells:.3g} cells would need about '
                           f'{cells * CELL_BYTES / 2**30:.3g} GiB; at most '
                           f'{MEMORY_MAX / 2**30:g} GiB (neighbor_list = false avoids it)')
    memory += cells * CELL_BYTES
  if memory > MEMORY_MAX:
    raise FoamInputError(f'{key}: a run of {n:.3g} bubbles would need about '
                         f'{memory / 2**30:.3g} GiB; at most {MEMORY_MAX / 2**30:g} GiB')
  every = cfg.output.frame_every
  if cfg.output.trajectory and every is not None:
    frames = (eq.chunk // every + 1) * n * FRAME_BYTES
    if frames > MEMORY_MAX:
      raise FoamInputError(f'output.frame_every: {eq.chunk // every + 1} frames a chunk of '
                           f'{n:.3g} bubbles would need about {frames / 2**30:.3g} GiB; at most '
                           f'{MEMORY_MAX / 2**30:g} GiB (raise frame_every or lower '
                           'equilibrate.chunk)')
