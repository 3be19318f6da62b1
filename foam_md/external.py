"""External potentials acting on bubble centres: cages and fields.

Each term is a :class:`~foam_md.schema.Params` struct (the Python API object,
the ``[[external]]`` table of a config, and what ``results.json`` records)
whose :meth:`build` gives a stateless :class:`~foam_md.interaction.Interaction`.
The energies are in gamma R0^2. Parameters named in an energy can be
overridden as keyword arguments at call time (e.g. ``r0`` in a sweep under
``jax.vmap``). Fixed bubbles are not a potential: the minimisers take a mask.
Walls (:class:`foam_md.walls.Wall`) are contacts of the bubble model, not
potentials.
"""
from typing import Annotated, Callable

import jax.numpy as jnp
from jax_md import space as jmd_space
from msgspec import Meta

from foam_md.interaction import Interaction, stateless
from foam_md.schema import Params, check_nonzero

Vector = tuple[float, float, float]


def harmonic_cage(displacement: Callable, center=(0., 0., 0.), r0: float = 1.0,
                  k: float = 1.0) -> Callable:
  """Harmonic cage of eq. 8 of the original study, summed over bubbles::

      V = sum_i k (|r_i - c| - r0)^2  for |r_i - c| > r0, else 0.

  Args:
    displacement: jax-md displacement function.
    center: cage centre ``[3]``.
    r0: radius of the flat bottom (half the potential width).
    k: stiffness k_p (energy per length^2, gamma).
  Returns:
    ``energy_fn(R, r0=r0, k=k, center=center, **kwargs)``.
  """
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
  Returns:
    ``energy_fn(R, bond_number=bond_number, **kwargs)``.
  """
  up = jnp.asarray(up, dtype=float)
  up = up / jnp.linalg.norm(up)
  weight = (4. * jnp.pi / 3.) * jnp.asarray(radii) ** 3

  def energy_fn(R, bond_number=bond_number, **kwargs):
    return -bond_number * jnp.sum(weight * (R @ up))

  return energy_fn


class HarmonicCage(Params, tag='harmonic_cage', tag_field='kind', kw_only=True):
  """Cage ``V = k (|r - center| - r0)^2`` outside radius ``r0`` (eq. 8 of the
  original study)."""
  r0: Annotated[float, Meta(ge=0)] = 1.0
  k: Annotated[float, Meta(gt=0)] = 1.0
  center: Vector = (0., 0., 0.)

  def build(self, space, radii) -> Interaction:
    return stateless(harmonic_cage(space.displacement, self.center, self.r0, self.k))


class Gravity(Params, tag='gravity', tag_field='kind', kw_only=True):
  """Buoyancy ``(4 pi / 3) Bo R^3`` along ``up`` on each bubble."""
  bond_number: Annotated[float, Meta(ge=0)]
  up: Vector = (0., 0., 1.)

  def __post_init__(self):
    super().__post_init__()
    check_nonzero(f'{self.where}.up', self.up)

  def build(self, space, radii) -> Interaction:
    return stateless(gravity(radii, self.bond_number, self.up))
