"""Initial bubble configurations: crystals, clusters, pairs and random packings.

Every builder returns bubble ``Atoms`` in the convention of
:mod:`foam_md.bubbles` (symbol 'X', radii in ``arrays['radius']``). Clusters and
pairs live in free space (no cell, ``pbc`` all False); crystals and random
packings are periodic (``pbc`` all True, the rows of the cell are the lattice
vectors).

Lengths are in units of the reference radius R0 = 1. The liquid fraction of a
periodic structure is ``phi = 1 - sum_i (4/3) pi R_i^3 / V`` with V the cell
volume (``bubbles.liquid_fraction``); for a monodisperse fcc or ideal hcp
crystal with nearest-neighbour distance d, ``phi = 1 - 4 pi sqrt(2) R^3 / (3
d^3)``. Any phi in (0, 1) is accepted: above the critical ``phi_c = 1 - pi / (3
sqrt 2) = 0.2595`` the bubbles of a crystal simply do not touch.

This module uses only numpy and ASE, so it can be imported without JAX.
"""
from numbers import Integral

import numpy as np
from ase.build import bulk

from foam_md.bubbles import SYMBOL, from_arrays
from foam_md.errors import FoamInputError

DEFAULT_LIQUID_FRACTION = 0.2
# Ideal hcp: c/a = sqrt(8/3) makes the 6 in-plane and 6 out-of-plane
# neighbours equidistant, so hcp and fcc share the volume per bubble.
HCP_C_OVER_A = np.sqrt(8.0 / 3.0)
# Relative slack for lattice distances that are equal in exact arithmetic;
# far below the relative gap between neighbouring coordination shells.
_SHELL_TOLERANCE = 1e-9


def _finite(value, name):
  try:
    value = float(value)
  except (TypeError, ValueError) as error:
    raise FoamInputError(f'{name} must be a number, got {value!r}') from error
  if not np.isfinite(value):
    raise FoamInputError(f'{name} must be finite, got {value}')
  return value


def _positive_scalar(value, name):
  value = _finite(value, name)
  if value <= 0.0:
    raise FoamInputError(f'{name} must be positive, got {value}')
  return value


def _is_positive_int(value):
  # bool is an Integral; a True repeat or shell count is a mistake, not 1.
  return isinstance(value, Integral) and not isinstance(value, bool) and value >= 1


def _positive_int(value, name):
  if not _is_positive_int(value):
    raise FoamInputError(f'{name} must be a positive integer, got {value!r}')
  return int(value)


def _check_liquid_fraction(liquid_fraction):
  phi = _finite(liquid_fraction, 'liquid fraction')
  if not 0.0 < phi < 1.0:
    raise FoamInputError(f'liquid fraction must lie in (0, 1), got {phi}')
  return phi


def _check_repeat(repeat):
  try:
    repeat = tuple(repeat)
  except TypeError as error:
    raise FoamInputError(
        f'repeat must be three positive integers, got {repeat!r}') from error
  if len(repeat) != 3 or not all(_is_positive_int(m) for m in repeat):
    raise FoamInputError(f'repeat must be three positive integers, got {repeat!r}')
  return tuple(int(m) for m in repeat)


def nn_distance(liquid_fraction, radius=1.0):
  """Nearest-neighbour distance of a monodisperse fcc or ideal hcp crystal.

  Args:
    liquid_fraction: phi in (0, 1).
    radius: bubble radius R (units of R0).

  Returns:
    Centre distance d = R (4 pi sqrt(2) / (3 (1 - phi)))^(1/3), units of R0.
  """
  phi = _check_liquid_fraction(liquid_fraction)
  radius = _positive_scalar(radius, 'radius')
  return radius * (4.0 * np.pi * np.sqrt(2.0) / (3.0 * (1.0 - phi)))**(1.0 / 3.0)


def liquid_fraction_of_crystal(d, radius=1.0):
  """Liquid fraction of a monodisperse fcc or ideal hcp crystal.

  The inverse of ``nn_distance``.

  Args:
    d: nearest-neighbour centre distance (units of R0).
    radius: bubble radius R (units of R0).

  Returns:
    phi = 1 - 4 pi sqrt(2) R^3 / (3 d^3). Raises ``FoamInputError`` where d is so
    small that the spheres would fill more than the whole volume (phi <= 0).
  """
  d = _positive_scalar(d, 'nearest-neighbour distance')
  radius = _positive_scalar(radius, 'radius')
  phi = 1.0 - 4.0 * np.pi * np.sqrt(2.0) * radius**3 / (3.0 * d**3)
  if phi <= 0.0:
    raise FoamInputError(
        f'nearest-neighbour distance {d} is too small for radius {radius}: the '
        f'bubble volume exceeds the crystal volume (liquid fraction {phi})')
  return phi


def _fcc_unit(d):
  """Conventional cubic fcc cell, 4 sites, cube side sqrt(2) d, a site at the origin."""
  return bulk(SYMBOL, 'fcc', a=np.sqrt(2.0) * d, cubic=True)


def _hcp_unit(d):
  """Hexagonal ideal-hcp cell, 2 sites, a = d, c = sqrt(8/3) d, a site at the origin."""
  return bulk(SYMBOL, 'hcp', a=d, c=HCP_C_OVER_A * d)


def _sites_within(unit, cutoff):
  """Lattice sites of ``unit`` within ``cutoff`` of its site at the origin.

  Returns [m, 3] positions sorted by distance from the origin, ties broken by z,
  then y, then x, so the order does not depend on round-off. Row 0 is the origin.
  """
  # A site within the cutoff has fractional coordinate |s_i| <= cutoff |b_i|
  # (b_i the reciprocal vectors without 2 pi); one extra cell covers the basis.
  reach = np.ceil(cutoff * np.linalg.norm(unit.cell.reciprocal(), axis=1))
  reach = reach.astype(int) + 1
  block = unit.repeat(tuple(2 * reach + 1))
  block.translate(-reach @ unit.cell[:])
  positions = block.positions
  distance = np.linalg.norm(positions, axis=1)
  positions, distance = positions[distance <= cutoff], distance[distance <= cutoff]
  # Round the keys so that sites equal up to round-off tie, then fall through
  # to the next key instead of being ordered by noise.
  key = np.round(np.column_stack([positions, distance]) / cutoff, 9)
  order = np.lexsort((key[:, 0], key[:, 1], key[:, 2], key[:, 3]))
  positions = positions[order]
  return positions - positions[0]


def _lattice_cluster(unit_of, liquid_fraction, spacing, radius, shells, n_bubbles):
  if liquid_fraction is not None and spacing is not None:
    raise FoamInputError('give either liquid_fraction or spacing, not both')
  radius = _positive_scalar(radius, 'radius')
  if spacing is None:
    if liquid_fraction is None:
      liquid_fraction = DEFAULT_LIQUID_FRACTION
    spacing = nn_distance(liquid_fraction, radius)
  else:
    spacing = _positive_scalar(spacing, 'spacing')
  unit = unit_of(spacing)
  if n_bubbles is None:
    shells = _positive_int(shells, 'shells')
    sites = _sites_within(unit, shells * spacing * (1.0 + _SHELL_TOLERANCE))
  else:
    n_bubbles = _positive_int(n_bubbles, 'n_bubbles')
    # Sphere holding n sites at d^3 / sqrt(2) per site, plus a margin for the
    # surface; grow it in the rare case that is still too small.
    cutoff = spacing * ((3.0 * n_bubbles / (4.0 * np.pi * np.sqrt(2.0)))**(1 / 3) + 1.0)
    sites = _sites_within(unit, cutoff)
    while len(sites) < n_bubbles:
      cutoff *= 1.5
      sites = _sites_within(unit, cutoff)
    sites = sites[:n_bubbles]
  return from_arrays(sites, radius)


def fcc_cluster(liquid_fraction=None, spacing=None, radius=1.0, shells=1,
                n_bubbles=None):
  """Free-space cluster of fcc sites around a centre bubble.

  With ``shells=1`` this is the 13-bubble cell: the centre and its 12 nearest
  neighbours at distance d on a cuboctahedron. Larger ``shells`` keep every fcc
  site within ``shells * d`` of the centre (a sphere cut, boundary inclusive:
  ``shells=2`` gives 1 + 12 + 6 + 24 + 12 = 55 bubbles). ``n_bubbles``, when
  given, takes precedence over ``shells`` and keeps the ``n_bubbles`` sites
  closest to the centre.

  Args:
    liquid_fraction: phi in (0, 1) of the infinite crystal, which sets d via
      ``nn_distance``. Default 0.2 when neither it nor ``spacing`` is given.
    spacing: nearest-neighbour centre distance d (units of R0); exclusive with
      ``liquid_fraction``.
    radius: radius of every bubble (units of R0).
    shells: positive int, cut-off radius in units of d.
    n_bubbles: positive int or None.

  Returns:
    ``Atoms`` with no cell and pbc False; bubble 0 is the centre, at the origin,
    the rest follow in order of distance from it (ties broken by z, y, x).
  """
  return _lattice_cluster(_fcc_unit, liquid_fraction, spacing, radius, shells,
                          n_bubbles)


def hcp_cluster(liquid_fraction=None, spacing=None, radius=1.0, shells=1,
                n_bubbles=None):
  """Free-space cluster of ideal-hcp sites (c/a = sqrt(8/3)) around a centre bubble.

  With ``shells=1`` this is the 13-bubble cell: the centre and its 12 nearest
  neighbours at distance d on an anticuboctahedron, 6 in the basal plane and 3
  above mirrored by 3 below (fcc has the 3 below rotated by 60 degrees instead).
  The hexagonal c axis is z. Arguments and ordering as in ``fcc_cluster``;
  ``shells=2`` gives 1 + 12 + 6 + 2 + 18 + 12 + 6 = 57 bubbles.

  Returns:
    ``Atoms`` with no cell and pbc False; bubble 0 is the centre, at the origin.
  """
  return _lattice_cluster(_hcp_unit, liquid_fraction, spacing, radius, shells,
                          n_bubbles)


def _crystal(unit, repeat, radius):
  atoms = unit.repeat(repeat)
  atoms.new_array('radius', np.full(len(atoms), radius))
  return atoms


def fcc_crystal(liquid_fraction, repeat=(1, 1, 1), radius=1.0):
  """Periodic monodisperse fcc crystal.

  Args:
    liquid_fraction: phi in (0, 1); sets the nearest-neighbour distance d.
    repeat: three positive ints, copies of the conventional cubic cell.
    radius: radius of every bubble (units of R0).

  Returns:
    ``Atoms`` with pbc True and an orthorhombic cell of sides
    ``sqrt(2) d * repeat``; 4 bubbles per cubic cell.
  """
  phi = _check_liquid_fraction(liquid_fraction)
  repeat = _check_repeat(repeat)
  radius = _positive_scalar(radius, 'radius')
  return _crystal(_fcc_unit(nn_distance(phi, radius)), repeat, radius)


def hcp_crystal(liquid_fraction, repeat=(1, 1, 1), radius=1.0):
  """Periodic monodisperse ideal-hcp crystal (c/a = sqrt(8/3)).

  Args:
    liquid_fraction: phi in (0, 1); sets the nearest-neighbour distance d.
    repeat: three positive ints, copies of the hexagonal cell.
    radius: radius of every bubble (units of R0).

  Returns:
    ``Atoms`` with pbc True and the triclinic hexagonal cell
    ``[[d, 0, 0], [-d/2, sqrt(3) d/2, 0], [0, 0, c]] * repeat`` (rows);
    2 bubbles per hexagonal cell.
  """
  phi = _check_liquid_fraction(liquid_fraction)
  repeat = _check_repeat(repeat)
  radius = _positive_scalar(radius, 'radius')
  return _crystal(_hcp_unit(nn_distance(phi, radius)), repeat, radius)


def bubble_pair(separation=2.0, radius=1.0, axis=(1, 0, 0)):
  """Two bubbles in free space, centred on the origin.

  Args:
    separation: centre distance (units of R0); 2.0 is touching unit bubbles.
    radius: one radius for both bubbles, or a pair (R_0, R_1).
    axis: [3] direction of the centre line; normalised here.

  Returns:
    ``Atoms`` with bubble 0 at ``-separation/2 * axis`` and bubble 1 at
    ``+separation/2 * axis``, no cell, pbc False.
  """
  separation = _positive_scalar(separation, 'separation')
  axis = np.asarray(axis, dtype=np.float64)
  norm = np.linalg.norm(axis) if axis.shape == (3,) else 0.0
  if not np.isfinite(norm) or norm == 0.0:
    raise FoamInputError(
        f'axis must be a finite non-zero [3] vector, got {axis.tolist()}')
  half = 0.5 * separation * axis / norm
  return from_arrays(np.stack([-half, half]), radius)


def random_packing(n, liquid_fraction, polydispersity=0.0, seed=0, radius=1.0):
  """Random, overlapping bubbles in a periodic cube at a given liquid fraction.

  Positions are uniform in the cube, so bubbles overlap; a minimiser is expected
  to relax them. Radii are lognormal with relative standard deviation
  ``polydispersity`` and rescaled so that their mean is exactly ``radius``.
  The cube side is then set so that the total bubble volume is
  ``1 - liquid_fraction`` of the box volume. The same seed gives the same
  structure; fractional positions do not depend on ``polydispersity``.

  Args:
    n: number of bubbles, positive int.
    liquid_fraction: phi in (0, 1).
    polydispersity: relative standard deviation of the radii, >= 0.
    seed: seed for ``numpy.random.default_rng``.
    radius: mean radius (units of R0).

  Returns:
    ``Atoms`` with pbc True and a cubic cell; positions [n, 3] in [0, L).
  """
  n = _positive_int(n, 'n')
  phi = _check_liquid_fraction(liquid_fraction)
  radius = _positive_scalar(radius, 'radius')
  polydispersity = _finite(polydispersity, 'polydispersity')
  if polydispersity < 0.0:
    raise FoamInputError(f'polydispersity must be >= 0, got {polydispersity}')
  rng = np.random.default_rng(seed)
  fractional = rng.uniform(0.0, 1.0, size=(n, 3))
  if polydispersity > 0.0:
    # Lognormal: positive radii, and sigma^2 = ln(1 + p^2) makes the relative
    # standard deviation exactly p (it is invariant under the rescaling below).
    sigma = np.sqrt(np.log1p(polydispersity**2))
    radii = rng.lognormal(-0.5 * sigma**2, sigma, size=n)
    radii *= radius / np.mean(radii)
  else:
    radii = np.full(n, radius)
  side = (np.sum(4.0 / 3.0 * np.pi * radii**3) / (1.0 - phi))**(1.0 / 3.0)
  return from_arrays(fractional * side, radii, box=side)
