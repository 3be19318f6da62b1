"""Process-wide JAX switches of a run: float64 and the persistent compilation
cache, set by ``foam-md run`` (:mod:`foam_md.app.cli`) and by each Dask
worker's task (:mod:`foam_md.app.tasks`) before any JAX array exists."""
import os
from pathlib import Path


def use_float64(enable: bool) -> None:
  """Make float64 JAX's default float type for this whole process
  (``jax_enable_x64``), or float32 with ``enable=False``.

  Accuracy runs need float64 (the Morse-Witten solve resolves 1e-12 in it,
  about 1e-5 in float32), and a config asks for float32 by
  ``[equilibrate] float32``. The switch is process-wide and must come before
  any JAX array exists, so the command sets it right after reading the config
  and before the runner builds anything; Python users set it themselves.
  """
  import jax
  jax.config.update('jax_enable_x64', enable)


def enable_compilation_cache() -> None:
  """Keep compiled XLA programs on disk for this whole process, JAX's
  persistent compilation cache, so that repeating a scene of the same shape
  skips most compile time (seconds per program on a small CPU).

  The cache lives in ``~/.cache/foam_md/jax``; ``FOAM_MD_CACHE=DIR`` moves it
  and ``FOAM_MD_CACHE=off`` leaves JAX's setting alone. Programs compiling in
  under 0.2 s are not stored (reading them back costs about as much).
  """
  where = os.environ.get('FOAM_MD_CACHE', str(Path.home() / '.cache' / 'foam_md' / 'jax'))
  if where.lower() in ('off', '0', 'no', ''):
    return
  import jax
  jax.config.update('jax_compilation_cache_dir', where)
  jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.2)
