"""One bubble squeezed between two parallel plates: exact shape against Morse-Witten.

A bubble of volume 4/3 pi (R0 = 1, gamma = 1, no gravity) between the plates
z = +-h (h < 1) has an exact equilibrium shape: a flat circular facet of radius
``a`` on each plate (a wetting film, contact angle 0) and between them an
axisymmetric surface of constant mean curvature (a piece of a Delaunay
unduloid) with Laplace pressure ``p``, tangent to the plates at the facet rims.

Exact solve. Let psi be the angle between the profile's tangent and the plate,
running from 0 at the facet rim (r = a, z = h) to pi/2 at the equator (z = 0),
and s the arc length from the rim. Young-Laplace with gamma = 1 reads

    dpsi/ds + sin(psi)/r = p,    dr/ds = cos(psi),    dz/ds = -sin(psi),

and has the first integral r sin(psi) - (p/2) r^2 = -(p/2) a^2 (vertical force
balance across any horizontal cut: the plate pushes with p pi a^2). It gives r
as a function of psi,

    r(psi) = sin(psi)/p + sqrt(sin(psi)^2/p^2 + a^2),

so the half height, half volume and free area are quadratures over
psi in [0, pi/2] with ds = dpsi / (p - sin(psi)/r). The shape depends on p and
a only through c = p a up to a scale 1/p; for given h the shape parameter c is
the root of height^3 / volume = h^3 / (4/3 pi) (brentq), then the scale fixes
h. The surface energy counts the free surface and both facets (each facet is
the gas side of a wetting film; that is what makes the contact angle 0):

    E_exact = A_free + 2 pi a^2 - 4 pi,     F_exact = -(1/2) dE/dh = p pi a^2.

Morse-Witten (two opposite contacts on one bubble, walls x = h - 1;
``foam_md.analytic.two_plates``):

    h - 1 = (f/4pi) ln(f/8pi)  <=>  f = 4 pi (h - 1) / W_{-1}((h - 1)/2),
    E_MW = (f^2/4pi) (ln(8pi/f) - 1/2),   dE_MW/dh = -2 f.

Run ``python scripts/plates_table.py`` for the table in docs/physics.md
(``--package`` also evaluates foam_md's Scene with two walls at each h; takes
a JAX compilation). tests/test_plates_exact.py imports this module.
"""
import argparse
from dataclasses import dataclass

import numpy as np
from scipy.integrate import quad
from scipy.optimize import brentq

from foam_md import analytic

VOLUME = 4. * np.pi / 3.
_QUAD = dict(epsabs=0., epsrel=1e-13, limit=400)


def _unit_shape(c):
  """Half height, half volume, half free area of the profile with p = 1, a = c."""
  def r(t):
    s = np.sin(t)
    return s + np.sqrt(s * s + c * c)

  def ds(t):  # ds / dpsi
    return 1. / (1. - np.sin(t) / r(t))

  pts = [min(c, 1.)] if 0. < c < 1. else None  # the rim region psi ~ c
  half = lambda g: quad(g, 0., np.pi / 2, points=pts, **_QUAD)[0]
  height = half(lambda t: np.sin(t) * ds(t))
  volume = half(lambda t: np.pi * r(t) ** 2 * np.sin(t) * ds(t))
  area = half(lambda t: 2. * np.pi * r(t) * ds(t))
  return height, volume, area


@dataclass(frozen=True)
class PlateShape:
  h: float          # half distance between the plates
  p: float          # Laplace pressure (mean curvature sum)
  a: float          # facet radius
  area_free: float  # free (curved) surface area
  volume: float     # enclosed volume (4/3 pi by construction)

  @property
  def area(self):
    """Total bubble area: free surface plus the two facets."""
    return self.area_free + 2. * np.pi * self.a ** 2

  @property
  def energy(self):
    """Excess surface energy A - 4 pi (gamma = 1)."""
    return self.area - 4. * np.pi

  @property
  def force(self):
    """Force on each plate: Laplace pressure times facet area."""
    return self.p * np.pi * self.a ** 2

  @property
  def equator_radius(self):
    """Radius at z = 0, from b - (p/2) b^2 = -(p/2) a^2."""
    return (1. + np.sqrt(1. + (self.p * self.a) ** 2)) / self.p


def exact_plates(h):
  """Exact shape of the unit bubble between plates at z = +-h, 0 < h <= 1."""
  h = float(h)
  if not 0. < h <= 1.:
    raise ValueError(f'half gap h must be in (0, 1], got {h}')
  if h == 1.:
    return PlateShape(1., 2., 0., 4. * np.pi, VOLUME)
  target = h ** 3 / VOLUME

  def mismatch(c):
    height, volume, _ = _unit_shape(c)
    return height ** 3 / (2. * volume) - target

  hi = 1.
  while mismatch(hi) > 0.:
    hi *= 2.
  c = brentq(mismatch, 0., hi, xtol=1e-16, rtol=4 * np.finfo(float).eps, maxiter=200)
  height, volume, area = _unit_shape(c)
  scale = h / height  # = 1/p
  return PlateShape(h, 1. / scale, c * scale, 2. * area * scale ** 2, 2. * volume * scale ** 3)


def mw_plates(h):
  """Morse-Witten force on each plate and energy (``analytic.two_plates``);
  from h = 1 on the plates do not press the bubble: both 0."""
  if h >= 1.:
    return 0., 0.
  f, energy, _ = analytic.two_plates(h)
  return float(f), float(energy)


def package_plates(h):
  """foam_md's Morse-Witten force and energy for the bubble between two walls."""
  import jax
  jax.config.update('jax_enable_x64', True)
  from foam_md.models import MorseWitten
  from foam_md.scene import Scene
  from foam_md.walls import Wall
  scene = Scene([[0., 0., 0.]], 1.0, model=MorseWitten(),
                externals=[Wall((0, 0, 1), -h), Wall((0, 0, -1), -h)])
  rep = scene.analyse([[0., 0., 0.]])
  forces = [c['force'] for c in rep.contacts]
  return forces, rep.energy['total'], rep.valid


COMPRESSIONS = (0.001, 0.005, 0.01, 0.02, 0.05, 0.1, 0.15, 0.2, 0.3)


def table(compressions=COMPRESSIONS):
  rows = []
  for d in compressions:
    h = 1. - d
    ex = exact_plates(h)
    fm, em = mw_plates(h)
    rows.append(dict(compression=d, a=ex.a, p=ex.p, f_exact=ex.force, f_mw=fm,
                     f_err=fm / ex.force - 1., e_exact=ex.energy, e_mw=em,
                     e_err=em / ex.energy - 1.))
  return rows


def main():
  ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  ap.add_argument('--package', action='store_true',
                  help="also evaluate foam_md's Scene with two walls")
  args = ap.parse_args()
  print('| 1 - h | facet a | p | F exact | F MW | F error | E exact | E MW | E error |')
  print('|---|---|---|---|---|---|---|---|---|')
  for r in table():
    print(f"| {r['compression']:g} | {r['a']:.4f} | {r['p']:.5f} | {r['f_exact']:.6g} | "
          f"{r['f_mw']:.6g} | {100 * r['f_err']:+.2f} % | {r['e_exact']:.6g} | "
          f"{r['e_mw']:.6g} | {100 * r['e_err']:+.2f} % |")
  if args.package:
    print('\nfoam_md Scene (two walls) against the Morse-Witten formula:')
    for d in COMPRESSIONS:
      forces, energy, valid = package_plates(1. - d)
      f_law, e_law = mw_plates(1. - d)
      print(f'  1 - h = {d:g}: forces {forces}, energy {energy:.10g} (formula '
            f'{f_law:.10g}, {e_law:.10g}), valid {valid}')


if __name__ == '__main__':
  main()
