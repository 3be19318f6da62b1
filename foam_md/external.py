"""External potentials acting on bubble centres: cages and fields.

Each factory returns ``energy_fn(R, **kwargs) -> scalar`` (energy in gamma R0^2)
and a scene adds only the terms it declares. Parameters named in the factory can
be overridden as keyword arguments at call time (e.g. ``r0`` in a sweep under
``jax.vmap``). Fixed bubbles are not a potential: the minimisers take a mask.
"""
from typing import Callable

import jax.numpy as jnp
from jax_md import space as jmd_space

from foam_md.errors import FoamInputError


def harmonic_cage(displacement: Callable, center=(0., 0., 0.), r0: float = 1.0,
                  k: float = 1.0) -> Callable:
  """Harmonic cage of eq. 8 of the original study, summed over bubbles:

      V = sum_i k (|r_i - c| - r0)^2  for |r_i - c| > r0, else 0.

  Args:
    displacement: jax-md displacement function.
    center: cage centre ``[3]``.
    r0: radius of the flat bottom (half the potential width).
    k: stiffness k_p (energy per length^2, gamma).
  """
  if r0 < 0:
    raise FoamInputError(f'harmonic_cage r0 must be >= 0, got {r0}')
  if k <= 0:
    raise FoamInputError(f'harmonic_cage k must be > 0, got {k}')
  center = jnp.asarray(center, dtype=float)

  def energy_fn(R, r0=r0, k=k, center=center, **kwargs):
    dR = jmd_space.map_bond(lambda a, b: displacement(a, b, **kwargs))(
        R, jnp.broadcast_to(center, R.shape))
    r = jmd_space.distance(dR)
    stretch = jnp.maximum(r - r0, 0.)
    return jnp.sum(k * stretch ** 2)

  return energy_fn


def gravity(radii, bond_number: float, up=(0., 0., 1.)) -> Callable:
  """Buoyancy: each bubble feels the upward force (4 pi / 3) Bo R_i^3 along
  ``up``, so V = -sum_i (4 pi / 3) Bo R_i^3 (r_i . up). Close the top with a
  wall (a lid) to hold the bubbles.

  Args:
    radii: ``[n]`` bubble radii.
    bond_number: Bo = rho g R0^2 / gamma (>= 0).
    up: direction of buoyancy ``[3]``.
  """
  if bond_number < 0:
    raise FoamInputError(f'gravity bond_number must be >= 0, got {bond_number}')
  up = jnp.asarray(up, dtype=float)
  up = up / jnp.linalg.norm(up)
  weight = (4. * jnp.pi / 3.) * jnp.asarray(radii) ** 3

  def energy_fn(R, bond_number=bond_number, **kwargs):
    return -bond_number * jnp.sum(weight * (R @ up))

  return energy_fn


def sum_energies(*energy_fns: Callable) -> Callable:
  """``energy_fn(R, **kwargs)`` summing the given terms (0 when none)."""
  def energy_fn(R, **kwargs):
    total = jnp.zeros((), R.dtype)
    for fn in energy_fns:
      total = total + fn(R, **kwargs)
    return total
  return energy_fn
