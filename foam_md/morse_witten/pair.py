"""A pairwise contact law with Morse-Witten's stiffness: the pre-relaxation's.

Every contact is treated as if it were its bubbles' only one, with an
optional mean-field share of the Green's coupling: each facet moves by its
own single-contact displacement plus ``coupling`` times its force (the sum
``sum_{c' != c} G f_c'`` of :mod:`foam_md.physics` with every ``f_c' = f_c``;
the fcc crystal's is ``analytic.FCC_COUPLING = -0.157``, 0 leaves a lone
contact). A facet pressed in by ``x > 0`` then carries the force that solves

    x = (f / 4 pi) [ln(8 pi R / f) - a],    a = 5/6 - 4 pi coupling,

and stores ``U1(x) = int_0^x f = (f^2 / 8 pi) [ln(8 pi R / f) - a - 1/2]``
(the Legendre transform of the one-sided ``psi``). A pair of overlap
``delta`` closes it with both facets: ``delta = 2 x(f; sqrt(R_i R_j))``
exactly, so its energy is ``2 U1(delta / 2)`` at the geometric mean radius
(with ``coupling = 0`` the force is ``analytic.pair_force``); a wall contact
stores ``U1(delta)`` (``analytic.single_contact_force``). The law is
logarithmic: soft at small forces, 2-5 times stiffer than Durian's springs
(k_D = 1/2) at forces 0.01-0.3. Past the force ``f_s`` where the facet's
compliance ``dx/df`` falls to ``1 / 4 pi`` (``f_s = 8 pi R e^(-2 - a)``: 1.48 R
without coupling, below the convexity limit of every coupling) the force
grows linearly with that stiffness, so the deep overlaps of a random packing
stay finite.

A pair energy of this kind needs no contact solve (jax-md's ``smap``); a
step costs about 3 Durian steps (the logarithms and the inversion at every
pair). As a start for Morse-Witten runs it is measured against Durian's
springs in docs/benchmarks.md (issue 20).
"""
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
from jax_md import partition, smap, space as jmd_space

from foam_md import physics
from foam_md.walls import Boundary, wall_distances

PI = physics.PI
# the linear continuation starts where ln(8 pi R / f) - a = T_SWITCH
# (compliance (T_SWITCH - 1) / 4 pi per facet)
T_SWITCH = 2.
# Newton iterations on t - ln t = B from t = B + ln B (B >= 2 - ln 2 on the
# logarithmic branch): round-off in float64 after 5 (tests/test_mw_pair.py)
NEWTON_ITERATIONS = 6


def _exponent(coupling):
  return 5. / 6. - 4. * PI * coupling


def _switch(R, coupling):
  """``(x_s, f_s, k_s)``: the facet displacement, force and stiffness where
  the logarithmic law hands over to the linear one."""
  f_s = 8. * PI * R * jnp.exp(-T_SWITCH - _exponent(coupling))
  return f_s * T_SWITCH / (4. * PI), f_s, 4. * PI / (T_SWITCH - 1.)


@jax.custom_jvp
def _log_branch(x, R, coupling):
  """``(f, t)`` on the logarithmic branch, ``0 < x <= x_s``: ``t = ln(8 pi R
  / f) - a`` solves ``t - ln t = B = ln(8 pi R / 4 pi x) - a``."""
  b = jnp.log(2. * R / x) - _exponent(coupling)
  t = b + jnp.log(b)
  for _ in range(NEWTON_ITERATIONS):
    t = t - (t - jnp.log(t) - b) / (1. - 1. / t)
  return 8. * PI * R * jnp.exp(-_exponent(coupling) - t), t


@_log_branch.defjvp
def _log_branch_jvp(primals, tangents):
  x, R, coupling = primals
  dx, dR, dc = tangents
  f, t = _log_branch(x, R, coupling)
  # x = (f/4pi) t(f, R): 4 pi dx = (t - 1) df + (f / R) dR + 4 pi f dc
  df = (4. * PI * dx - f / R * dR - 4. * PI * f * dc) / (t - 1.)
  dt = (4. * PI * dx - t * df) / f
  return (f, t), (df, dt)


def facet_force(x, R=1., coupling=0.):
  """Force ``f(x)`` (gamma R0) of a facet pressed in by ``x`` (R0, any
  shape; 0 for ``x <= 0``) on a bubble of radius ``R`` (module docstring),
  with exact derivatives of every order."""
  x_s, f_s, k_s = _switch(R, coupling)
  inside = (x > 0.) & (x <= x_s)
  f, _ = _log_branch(jnp.where(inside, x, 0.5 * x_s), R, coupling)
  return jnp.where(x <= 0., 0., jnp.where(inside, f, f_s + k_s * (x - x_s)))


def facet_energy(x, R=1., coupling=0.):
  """``U1(x) = int_0^x facet_force`` (gamma R0^2), any shape; 0 for ``x <= 0``."""
  x_s, f_s, k_s = _switch(R, coupling)
  inside = (x > 0.) & (x <= x_s)
  x_log = jnp.where(inside, x, 0.5 * x_s)
  f, t = _log_branch(x_log, R, coupling)
  # (f^2 / 8 pi)(t - 1/2), t = ln(8 pi R / f) - a: its derivative through
  # _log_branch's tangents is f exactly
  log_part = f ** 2 / (8. * PI) * (t - 0.5)
  u_s = f_s ** 2 / (8. * PI) * (T_SWITCH - 0.5)
  past = x - x_s
  return jnp.where(x <= 0., 0., jnp.where(inside, log_part,
                                          u_s + f_s * past + 0.5 * k_s * past ** 2))


def pair_energy(dr, sigma, R_mean, coupling=0., **unused_kwargs):
  """Energy of pairs at distances ``dr`` with ``sigma = R_i + R_j`` and the
  geometric mean radius ``R_mean = sqrt(R_i R_j)``: ``2 U1((sigma - dr) / 2)``."""
  return 2. * facet_energy(0.5 * (sigma - dr), R_mean, coupling)


def pair_force(overlap, R_i, R_j, coupling=0.):
  """Force of pair contacts of overlap ``overlap`` (any shape)."""
  return facet_force(0.5 * overlap, jnp.sqrt(R_i * R_j), coupling)


def _wall_energy(radii, walls, coupling):
  if not walls:
    return lambda R: 0.

  def energy(R):
    return jnp.sum(facet_energy(radii[:, None] - wall_distances(R, walls), radii[:, None],
                                coupling))
  return energy


def _geometric_mean(a, b):
  return jnp.sqrt(a * b)


def mw_pair(displacement: Callable, radii, coupling: float = 0.,
            walls: Sequence[Boundary] = ()) -> Callable:
  """The pair law's energy over all pairs (``smap.pair``), as
  :func:`foam_md.durian.durian`: ``energy_fn(R, **kwargs)``, ``R`` ``[n, 3]``."""
  radii = jnp.asarray(radii, dtype=float)
  metric = jmd_space.canonicalize_displacement_or_metric(displacement)
  pairs = smap.pair(pair_energy, metric, sigma=(jnp.add, radii),
                    R_mean=(_geometric_mean, radii), coupling=coupling,
                    ignore_unused_parameters=True)
  walls_fn = _wall_energy(radii, walls, coupling)
  return lambda R, **kwargs: pairs(R, **kwargs) + walls_fn(R)


def mw_pair_neighbor_list(displacement: Callable, box, radii, coupling: float = 0.,
                          walls: Sequence[Boundary] = (), dr_threshold: float = 0.2,
                          **neighbor_kwargs):
  """The pair law on a jax-md neighbour list (cutoff ``2 max(R)``), as
  :func:`foam_md.durian.durian_neighbor_list`: ``(neighbor_fn,
  energy_fn(R, neighbor, **kwargs))``."""
  radii = jnp.asarray(radii, dtype=float)
  neighbor_kwargs.setdefault('format', partition.OrderedSparse)
  neighbor_fn = partition.neighbor_list(displacement, box, 2. * float(jnp.max(radii)),
                                        dr_threshold, **neighbor_kwargs)
  pairs = smap.pair_neighbor_list(
      pair_energy, jmd_space.canonicalize_displacement_or_metric(displacement),
      sigma=(jnp.add, radii), R_mean=(_geometric_mean, radii), coupling=coupling,
      ignore_unused_parameters=True)
  walls_fn = _wall_energy(radii, walls, coupling)
  return neighbor_fn, lambda R, neighbor, **kwargs: pairs(R, neighbor, **kwargs) + walls_fn(R)
