"""Default tolerances by floating-point precision, stated once.

float64 resolves the Morse-Witten contact residual to 1e-12 and net forces to
1e-10; float32 (eps 1.2e-7) to about 1e-5 for both.
"""
import numpy as np

SOLVE_TOL = {np.dtype(np.float64): 1e-12, np.dtype(np.float32): 1e-5}
FORCE_TOL = {np.dtype(np.float64): 1e-10, np.dtype(np.float32): 1e-5}


def solve_tol(dtype) -> float:
  """Default Morse-Witten residual tolerance ``|x_i + x_j + delta|``."""
  return SOLVE_TOL[np.dtype(dtype)]


def force_tol(dtype) -> float:
  """Default convergence threshold on the largest net force of a free bubble."""
  return FORCE_TOL[np.dtype(dtype)]


def default_dtype():
  """The dtype JAX makes floats in now (float64 with ``jax_enable_x64``)."""
  import jax.numpy as jnp
  return jnp.zeros(()).dtype


# A Morse-Witten net force is resolved only to a few times the contact solve's
# residual tolerance (3-7e-12 for a 1e-12 solve in float64, ~1e-4 for 1e-5 in
# float32): a force tolerance below this factor times the solve tolerance is
# never met, and a run spends its whole budget.
MW_FORCE_TOL_FACTOR = 10.0


def mw_force_tol_floor(solve_tol: float) -> float:
  """The smallest Morse-Witten force tolerance a solve to ``solve_tol`` reaches."""
  return MW_FORCE_TOL_FACTOR * solve_tol
