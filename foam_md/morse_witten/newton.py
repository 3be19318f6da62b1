"""The projected Newton solve of ``min_{f >= 0} Phi(f)`` for the contact forces.

Projected Newton (Bertsekas 1982): the variables at the bound ``f = 0`` that
want to stay there are held, the others take a Newton step from
preconditioned conjugate gradients on the sparse Hessian ``diag(psi'') + G``,
and an Armijo search along the projected path keeps every iterate feasible.
Newton converges quadratically, so the residual reaches 1e-12 in float64 in a
handful of iterations. We keep our own CG because it must stop on the max-norm
residual (the norm Newton measures) and on non-positive curvature (how a loss
of convexity is detected); ``jax.scipy.sparse.linalg.cg`` does neither, and
lineax's CG has no curvature exit.
"""
from typing import NamedTuple

import jax.numpy as jnp
from jax import lax

# Armijo sufficient-decrease constant, and the most halvings of a line search
ARMIJO = 1e-4
MAX_HALVINGS = 60


class CGState(NamedTuple):
  x: jnp.ndarray
  r: jnp.ndarray
  z: jnp.ndarray
  p: jnp.ndarray
  rz: jnp.ndarray
  iterations: jnp.ndarray
  nonpositive: jnp.ndarray


class NewtonState(NamedTuple):
  f: jnp.ndarray
  phi: jnp.ndarray
  grad: jnp.ndarray
  iterations: jnp.ndarray
  negative_curvature: jnp.ndarray
  cg_iterations: jnp.ndarray


class LineSearchState(NamedTuple):
  t: jnp.ndarray
  f: jnp.ndarray
  phi: jnp.ndarray
  grad: jnp.ndarray
  accepted: jnp.ndarray
  halvings: jnp.ndarray


class SolveResult(NamedTuple):
  """``force`` ``[c]``, projected ``residual`` ``[c]``, Newton and CG
  ``iterations``, and whether non-positive curvature was met."""
  force: jnp.ndarray
  residual: jnp.ndarray
  iterations: jnp.ndarray
  negative_curvature: jnp.ndarray
  cg_iterations: jnp.ndarray


def pcg(matvec, b, inv_diag, tol, atol, maxiter):
  """Jacobi-preconditioned conjugate gradients from ``x = 0`` until
  ``max|r| <= max(tol max|b|, atol)`` (a 2-norm over thousands of contacts
  would ask for several more iterations than the Newton step needs). Stops
  where a search direction has curvature ``p.Ap <= 0``.
  Returns ``(x, iterations, nonpositive curvature met)``."""
  stop = jnp.maximum(tol * jnp.max(jnp.abs(b)), atol)
  z = inv_diag * b

  def cond(s):
    return (jnp.max(jnp.abs(s.r)) > stop) & (s.iterations < maxiter) & ~s.nonpositive

  def body(s):
    Ap = matvec(s.p)
    pAp = jnp.vdot(s.p, Ap)
    bad = ~(pAp > 0)
    alpha = jnp.where(bad, 0., s.rz / jnp.where(bad, 1., pAp))
    x = s.x + alpha * s.p
    r = s.r - alpha * Ap
    z = inv_diag * r
    rz = jnp.vdot(r, z)
    return CGState(x, r, z, z + (rz / s.rz) * s.p, rz, s.iterations + 1, bad)

  start = CGState(jnp.zeros_like(b), b, z, z, jnp.vdot(b, z), jnp.zeros((), jnp.int32),
                  jnp.zeros((), bool))
  s = lax.while_loop(cond, body, start)
  return s.x, s.iterations, s.nonpositive


def solve(problem, f0, tol, max_iterations, cg_iterations) -> SolveResult:
  """Minimise ``problem``'s Phi over ``0 <= f <= f_cap`` from ``f0`` ``[c]``
  until the projected residual is below ``tol`` (or ``max_iterations``)."""
  mask, cap = problem.con.mask, problem.f_cap
  eps = jnp.finfo(f0.dtype).eps

  def projected_residual(f, g):
    return jnp.where(mask, f - jnp.clip(f - g, 0., cap), 0.)

  def cond(s):
    return (jnp.max(jnp.abs(projected_residual(s.f, s.grad))) > tol) & (s.iterations < max_iterations)

  def body(s):
    f, g = s.f, s.grad
    # free variables: positive forces, or zero forces that want to grow;
    # forces at the cap that want to grow stay there
    free = mask & ((f > 0) | (g < 0)) & ~((f >= cap) & (g < 0))
    h_diag = jnp.where(free, problem.diag(f), 1.)

    def matvec(v):
      return jnp.where(free, problem.hvp(h_diag, jnp.where(free, v, 0.)), v)
    rhs = jnp.where(free, -g, 0.)
    # inexact Newton: CG only as far as the step needs (relative residual
    # min(0.01, |g| / 100) keeps the outer convergence quadratic), and never
    # below a tenth of the final tolerance
    g_max = jnp.max(jnp.abs(projected_residual(f, g)))
    d, k_cg, curved_down = pcg(matvec, rhs, 1. / h_diag, jnp.clip(0.01 * g_max, 1e-14, 0.01),
                               0.1 * tol, cg_iterations)
    bad = curved_down | ~jnp.all(jnp.isfinite(d)) | ~(jnp.vdot(g, d) < 0)
    d = jnp.where(bad, rhs / h_diag, d)
    # contacts closing from zero force: start them on the single-contact law
    # (its fixed-point iterations cost more than the rest of a warm Newton
    # step, and most steps close none)
    opening = free & (f <= 0)
    d = lax.cond(jnp.any(opening), lambda: jnp.where(opening, problem.self_law(-g), d), lambda: d)
    # round-off slack of the decrease test: Phi itself is computed to eps
    slack = 10. * eps * (jnp.abs(s.phi) + 1.)

    def ls_cond(ls):
      return ~ls.accepted & (ls.halvings < MAX_HALVINGS)

    def ls_body(ls):
      f_new = jnp.where(mask, jnp.clip(f + ls.t * d, 0., cap), 0.)
      phi, g_new = problem.value_and_grad(f_new)
      ok = phi <= s.phi + ARMIJO * jnp.vdot(g, f_new - f) + slack
      return LineSearchState(ls.t * 0.5, f_new, phi, g_new, ok, ls.halvings + 1)
    # a search that never satisfies Armijo ends on its smallest step, whose
    # residual the outer loop still measures (so it is never reported converged
    # unless it is)
    ls = lax.while_loop(ls_cond, ls_body, LineSearchState(
        jnp.ones((), f.dtype), f, s.phi, g, jnp.zeros((), bool), jnp.zeros((), jnp.int32)))
    return NewtonState(ls.f, ls.phi, ls.grad, s.iterations + 1,
                       s.negative_curvature | curved_down, s.cg_iterations + k_cg)

  zero = jnp.zeros((), jnp.int32)
  phi0, g0 = problem.value_and_grad(f0)
  s = lax.while_loop(cond, body, NewtonState(f0, phi0, g0, zero, jnp.zeros((), bool), zero))
  return SolveResult(s.f, projected_residual(s.f, s.grad), s.iterations, s.negative_curvature,
                     s.cg_iterations)
