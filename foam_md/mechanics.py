"""Mechanics of a relaxed foam: contact number, rattlers, elastic moduli.

- :func:`rattlers` and :func:`contact_number`: bubbles with fewer than 4
  force-carrying contacts (3 + 1: a bubble needs 4 to be held in 3D) are
  rattlers, removed recursively, and ``Z`` is the mean number of
  force-carrying contacts per remaining bubble. A wall contact counts for its
  bubble; walls and fixed bubbles are never removed (they do not move).
- :func:`moduli`: the elastic modulus tensor of a relaxed periodic foam,
  ``C_ijkl`` exactly as ``jax_md.elasticity.athermal_moduli`` defines it (the
  second derivative of the energy density under the box deformation
  ``I + e``, the non-affine relaxation included through the Hessian, tethered
  as jax-md tethers it). Durian: ``athermal_moduli`` on its pair energy.
  Morse-Witten: the same definition from the exact sparse Hessian of its
  energy (:mod:`foam_md.morse_witten.hessian`: the forces' response to the
  geometry included) over the active forces, the positions and the six
  strains, solved for the six strain directions by SciPy's sparse LU or,
  for large foams (:data:`ITERATIVE_ABOVE`), by MINRES with a block
  preconditioner (PyAMG on the positions' block). jax-md's route (CG over Hessian-vector products, each of which
  solves the forces' response again) gives the same numbers about 60 times
  slower at 1000 bubbles.

Rattlers carry no force, so they add only zero modes to the Hessian: they are
taken out of the non-affine relaxation (their positions are held in the
reference frame, i.e. they follow the strain affinely) rather than tethered,
so the non-affine solve sees no spurious soft modes and a rattler's contacts of zero
force contribute nothing. The remaining zero modes (rigid translations) do
not couple to the strain; jax-md's tether (:data:`TETHER`) keeps the solve regular.

Units: moduli in gamma / R0 (energy gamma R0^2 per volume R0^3).
"""
import functools
import weakref
from dataclasses import dataclass

import numpy as np
import jax
import jax.numpy as jnp
from jax_md import elasticity
from scipy import sparse
from scipy.sparse import linalg as sparse_linalg

from foam_md.errors import FoamInputError
from foam_md.morse_witten import hessian as mw_hessian

# a bubble needs d + 1 = 4 force-carrying contacts to be held in 3D
MIN_CONTACTS = 4
# a state counts as relaxed when its largest net force is below this times
# the mean force of its force-carrying contacts: the moduli are the second
# derivatives at mechanical equilibrium, and a residual force F changes them
# by about F / f relative
RELAXED = 1e-5
# residual (2-norm, relative) of jax-md's CG solve of the non-affine response
CG_TOL = 1e-10
# the sparse solve of the non-affine response (LU or MINRES) counts as
# converged when one step of iterative refinement changes the moduli by less
# than this relative to their largest entry (a nearly singular Hessian fails
# it; the LU's backward error is small even then)
LU_TOL = 1e-8
# the non-affine solve of a Morse-Witten foam: SciPy's sparse LU up to this
# many unknowns (active forces and positions), above it MINRES with a block
# preconditioner. Measured (docs/benchmarks.md, issue 20): the LU is 5.6x
# faster at 7145 unknowns (N = 1000) and 2.4x at 28623 (N = 4000, 101 s),
# but its fill grows as unknowns^1.7 (157 million entries, 4.6 GB, at 4000):
# at N = 10^4 it would need ~9 GB, MINRES's memory stays that of K
ITERATIVE_ABOVE = 60_000
# MINRES's relative residual for the response, and for the refinement step
# that judges it (the correction needs only its size)
MINRES_TOL = 1e-12
REFINEMENT_TOL = 1e-6
MINRES_ITERATIONS = 20_000
# jax-md's tether of the non-affine solve (athermal_moduli's default): keeps
# the rigid translations of a periodic foam from making the Hessian singular
TETHER = 1e-10
# Voigt order xx, yy, zz, yz, xz, xy (no Mandel factors)
VOIGT = ((0, 0), (1, 1), (2, 2), (1, 2), (0, 2), (0, 1))
# the strain of each Voigt component (a shear moves both off-diagonal
# entries, as in jax-md's strain list), and the factor w_a w_b between the
# energy's second derivative per volume in two of them and C_ab
STRAIN_BASIS = np.zeros((6, 3, 3))
for _a, (_i, _j) in enumerate(VOIGT):
  STRAIN_BASIS[_a, _i, _j] = STRAIN_BASIS[_a, _j, _i] = 1.
STRAIN_WEIGHT = np.where(np.arange(6) < 3, 1., 2.)


def force_contacts(report, min_force: float = 0.):
  """``(i, j)`` ``[m]`` of the force-carrying contacts of a model's report
  (force above ``min_force``; ``j = -1`` for a wall contact)."""
  con = report.contacts
  carrying = np.asarray(con.mask) & (np.asarray(report.force) > min_force)
  j = np.where(np.asarray(con.wall) >= 0, -1, np.asarray(con.j))
  return np.asarray(con.i)[carrying], j[carrying]


def rattlers(i, j, n: int, fixed=None, min_contacts: int = MIN_CONTACTS) -> np.ndarray:
  """``[n]`` bool: the rattlers of force-carrying contacts ``(i[m], j[m])``.

  A bubble with fewer than ``min_contacts`` contacts is a rattler; it is
  removed with its contacts, which may leave its neighbours below the bound
  in turn, until no bubble is. ``j < 0`` marks a wall contact (counted for
  ``i``; walls are never removed); ``fixed`` ``[n]`` bool marks bubbles that
  never move and are never rattlers.
  """
  i, j = np.asarray(i, int), np.asarray(j, int)
  wall = j < 0
  keep = np.ones(n, bool)
  held = np.zeros(n, bool) if fixed is None else np.asarray(fixed, bool)
  while True:
    alive = keep[i] & (wall | keep[np.where(wall, 0, j)])
    count = np.bincount(i[alive], minlength=n) + np.bincount(j[alive & ~wall], minlength=n)
    drop = keep & ~held & (count < min_contacts)
    if not drop.any():
      return ~keep
    keep &= ~drop


def contact_number(i, j, n: int, rattler=None) -> float:
  """Mean number of force-carrying contacts per non-rattler bubble, among
  contacts ``(i[m], j[m])`` (``j < 0``: wall, counted once) whose bubbles are
  not rattlers; a pair counts for both bubbles. 0 when every bubble is a
  rattler. ``rattler`` ``[n]`` defaults to :func:`rattlers`."""
  i, j = np.asarray(i, int), np.asarray(j, int)
  rattler = rattlers(i, j, n) if rattler is None else np.asarray(rattler, bool)
  wall = j < 0
  alive = ~rattler[i] & (wall | ~rattler[np.where(wall, 0, j)])
  members = int(np.sum(~rattler))
  if members == 0:
    return 0.
  return float(np.sum(np.where(wall[alive], 1, 2)) / members)


def voigt(C) -> np.ndarray:
  """``[6, 6]`` Voigt matrix (order :data:`VOIGT`) of ``C`` ``[3, 3, 3, 3]``."""
  C = np.asarray(C)
  return np.array([[C[a + b] for b in VOIGT] for a in VOIGT])


def tensor(voigt_matrix) -> np.ndarray:
  """``C`` ``[3, 3, 3, 3]`` (minor and major symmetries) of a Voigt matrix
  ``[6, 6]`` (order :data:`VOIGT`): the inverse of :func:`voigt`."""
  C = np.zeros((3, 3, 3, 3))
  for a, (i, j) in enumerate(VOIGT):
    for b, (k, l) in enumerate(VOIGT):
      for p, q in {(i, j), (j, i)}:
        for r, t in {(k, l), (l, k)}:
          C[p, q, r, t] = voigt_matrix[a, b]
  return C


@dataclass(frozen=True)
class Moduli:
  """Elastic moduli of a relaxed periodic foam (gamma / R0).

  Attributes:
    voigt: ``[6, 6]`` C_ijkl in the Voigt order xx, yy, zz, yz, xz, xy (no
      Mandel factors), ``jax_md.elasticity.athermal_moduli``'s definition.
    bulk, shear: the orientation-averaged bulk and shear moduli
      (``jax_md.elasticity.extract_isotropic_moduli``).
    converged: the solve of the non-affine response reached its tolerance
      (Durian: jax-md's CG residual, :data:`CG_TOL`; Morse-Witten: a step
      of iterative refinement of the LU solve changes the moduli by less
      than :data:`LU_TOL`).
    rattlers: indices of the bubbles left out of the non-affine relaxation.
  """
  voigt: np.ndarray
  bulk: float
  shear: float
  converged: bool
  rattlers: list

  def to_json(self) -> dict:
    """``results.json["moduli"]``."""
    return {'voigt': self.voigt.tolist(), 'bulk': self.bulk, 'shear': self.shear,
            'converged': self.converged, 'rattlers': self.rattlers}


def check_scene(scene, where: str = 'moduli'):
  """Raise (one line, named ``where``: a config names its key,
  ``analysis.moduli``) unless ``scene`` has moduli to compute: a periodic
  box without walls, external fields or fixed bubbles."""
  if not scene.space.periodic:
    raise FoamInputError(f'{where}: the scene is in free space; elastic moduli need a periodic box')
  if scene.externals:
    raise FoamInputError(f'{where}: the scene has walls or external fields; elastic moduli are '
                         'those of a bulk periodic foam, without them')
  if not np.all(scene.free):
    raise FoamInputError(f'{where}: the scene has fixed bubbles; elastic moduli are those of a '
                         'foam whose bubbles all relax')


def moduli(scene, R, neighbor=None, relaxed: float = RELAXED, cg_tol: float = CG_TOL,
           **energy_kwargs) -> Moduli:
  """The elastic moduli of ``scene`` at relaxed positions ``R`` ``[n, 3]``.

  Args:
    scene: a periodic :class:`~foam_md.scene.Scene` without walls, external
      fields or fixed bubbles.
    R: positions of a relaxed state; neighbor: its neighbour list (None: the
      scene allocates one where it uses lists).
    relaxed: the state must have its largest net force below ``relaxed``
      times the mean contact force (:data:`RELAXED`).
    cg_tol: tolerance of jax-md's CG solve of the non-affine response
      (:data:`CG_TOL`; Durian, whose moduli go through jax-md).
    energy_kwargs: traced parameters of the energy.
  Raises:
    FoamInputError: a free-space scene, walls, fields or fixed bubbles, a
      state outside the model's validity, or a state that is not relaxed.
  """
  check_scene(scene)
  if 'perturbation' in energy_kwargs:
    raise FoamInputError('moduli: perturbation is the strain the moduli differentiate in; '
                         'deform the box instead (a Scene of the deformed box)')
  R = jnp.asarray(R)
  if neighbor is None:
    neighbor = scene.allocate(R)
  evaluation = scene.evaluate(R, neighbor, **energy_kwargs)
  report = evaluation.report
  valid, reason, _ = report.validity(scene.radii)
  if not valid:
    raise FoamInputError(f'moduli: the state is outside the {scene.model.where} range: {reason}')
  i, j = force_contacts(report)
  rattler = rattlers(i, j, scene.n)
  force = np.asarray(report.force)[np.asarray(report.contacts.mask) & (np.asarray(report.force) > 0)]
  net = float(np.max(np.linalg.norm(evaluation.forces, axis=1)))
  scale = float(np.mean(force)) if force.size else 0.
  if not net <= relaxed * scale:
    raise FoamInputError(
        f'moduli: the state is not relaxed: largest net force {net:.3g} is above {relaxed:g} x '
        f'the mean contact force {scale:.3g}; equilibrate to a smaller force_tol first')
  members = np.flatnonzero(~rattler)
  if members.size == 0:
    # no force-carrying network: the foam is not jammed and has no rigidity
    return Moduli(np.zeros((6, 6)), 0., 0., True, np.flatnonzero(rattler).tolist())
  if scene.parts.local_hessians is None:
    C, converged = _athermal_moduli(scene, R, neighbor, jnp.asarray(members), cg_tol,
                                    energy_kwargs)
  else:
    C, converged = _sparse_moduli(scene, R, report, members, energy_kwargs)
  C = np.asarray(C)
  if not np.all(np.isfinite(C)):
    raise FoamInputError('moduli: the non-affine response has no finite solution '
                         '(the Hessian of the non-rattler bubbles is singular)')
  iso = elasticity.extract_isotropic_moduli(jnp.asarray(C))
  return Moduli(voigt(C), float(iso['B']), float(iso['G']), bool(converged),
                np.flatnonzero(rattler).tolist())


# per scene, the jitted moduli programs (one per rattler count and tolerance,
# or per slot count)
_COMPILED = weakref.WeakKeyDictionary()


def _athermal_moduli(scene, R, neighbor, members, cg_tol, kwargs):
  """``(C [3, 3, 3, 3], converged)`` by ``athermal_moduli`` over the
  positions of ``members`` (the others held)."""
  key = (cg_tol, members.shape[0])
  cache = _COMPILED.setdefault(scene, {})
  if key not in cache:
    def emt(R, members, neighbor, kwargs):
      def energy(Rm, **kw):
        return scene.energy_fn(R.at[members].set(Rm), **kw)
      calculate = elasticity.athermal_moduli(energy, tether_strength=TETHER, cg_tol=cg_tol,
                                             check_convergence=True)
      return calculate(R[members], scene.space.side, neighbor=neighbor, **kwargs)
    cache[key] = jax.jit(emt)
  kw = {k: jnp.asarray(v) for k, v in kwargs.items()}
  return cache[key](R, members, neighbor, kw)


def _sparse_moduli(scene, R, report, members, kwargs):
  """``(C [3, 3, 3, 3], converged)`` from the scene's sparse joint Hessian
  ``[[K, B], [B^T, E]]`` over ``z`` = (active forces, positions of
  ``members``) and the six strains: ``C_ab = (E - B^T K^-1 B)_ab / (w_a w_b
  V)``, the Schur complement that eliminates the forces (the exact energy
  Hessian) and then the positions (the non-affine relaxation)."""
  con, force = report.contacts, np.asarray(report.force)
  n, c = scene.n, force.shape[0]
  # slots rounded up to a multiple of 4: states of one scene share compilations
  k = -(-max(mw_hessian.most_active(con, force, n), 1) // 4) * 4
  cache = _COMPILED.setdefault(scene, {})
  if ('local', k) not in cache:
    cache['local', k] = jax.jit(functools.partial(scene.parts.local_hessians, k=k))
  kw = {key: jnp.asarray(v) for key, v in kwargs.items()}
  blocks, index = cache['local', k](jnp.asarray(R), jax.tree_util.tree_map(jnp.asarray, con),
                                    jnp.asarray(force), jnp.asarray(STRAIN_BASIS), **kw)
  H = mw_hessian.joint_hessian(blocks, index, c + 3 * n + 6)
  active = np.flatnonzero(mw_hessian.active(con, force))
  positions = (c + 3 * members[:, None] + np.arange(3)).ravel()
  z = np.concatenate([active, positions])
  strain = c + 3 * n + np.arange(6)
  rows = H[z]
  K = rows[:, z] + sparse.diags(np.r_[np.zeros(active.size), np.full(positions.size, TETHER)])
  B = rows[:, strain].toarray()
  solve = (_factorised(K) if z.size <= ITERATIVE_ABOVE else _minres(K.tocsr(), active.size))
  if solve is None:  # exactly singular
    return np.full((3, 3, 3, 3), np.nan), False
  X, solved = solve(B, MINRES_TOL)
  M = H[strain][:, strain].toarray() - B.T @ X
  # judged on the moduli, not on X: the translations (tethered) make X
  # uncertain along directions that add nothing to them
  correction, refined = solve(B - K @ X, REFINEMENT_TOL)
  change = np.abs(B.T @ correction).max()
  C = tensor(M / (np.outer(STRAIN_WEIGHT, STRAIN_WEIGHT) * scene.space.volume))
  return C, bool(solved and refined and change <= LU_TOL * np.abs(M).max())


def _factorised(K):
  """``solve(B, tol) -> (X, True)`` by SciPy's sparse LU of ``K``, or None
  where ``K`` is exactly singular."""
  try:
    # K is symmetric: a minimum-degree ordering of K + K^T with diagonal
    # pivots preferred fills 0.65x of COLAMD's and factorises 2.3x faster at
    # N = 1000 (docs/benchmarks.md, issue 20)
    lu = sparse_linalg.splu(K.tocsc(), permc_spec='MMD_AT_PLUS_A', diag_pivot_thresh=0.1,
                            options=dict(SymmetricMode=True))
  except RuntimeError:
    return None
  return lambda B, tol: (lu.solve(B), True)


def _minres(K, n_forces: int):
  """``solve(B, tol) -> (X, converged)``: SciPy's MINRES on the saddle
  system ``K = [[A, C], [C^T, D]]`` (``A``: the ``n_forces`` active forces,
  negative definite; ``D``: the positions) column by column, to the relative
  residual ``tol``, preconditioned by the positive definite block diagonal
  ``[-diag(A), S0]``, with ``S0 = D - C^T diag(A)^-1 C`` the energy Hessian
  of the diagonal force response, applied by one V-cycle of PyAMG's
  smoothed aggregation (the rigid translations as its near-null space)."""
  import pyamg
  A_diag = K.diagonal()[:n_forces]
  C, D = K[:n_forces, n_forces:], K[n_forces:, n_forces:]
  S0 = (D - C.T @ sparse.diags(1. / A_diag) @ C).tocsr()
  translations = np.kron(np.ones((S0.shape[0] // 3, 1)), np.eye(3))
  cycle = pyamg.smoothed_aggregation_solver(S0, B=translations,
                                            symmetry='symmetric').aspreconditioner()

  def precondition(v):
    return np.concatenate([v[:n_forces] / -A_diag, cycle @ v[n_forces:]])
  M = sparse_linalg.LinearOperator(K.shape, matvec=precondition, dtype=K.dtype)

  def solve(B, tol):
    columns, infos = zip(*(sparse_linalg.minres(K, b, M=M, rtol=tol, maxiter=MINRES_ITERATIONS)
                           for b in B.T))
    return np.stack(columns, axis=1), not any(infos)
  return solve
