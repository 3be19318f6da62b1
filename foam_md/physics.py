"""The Morse-Witten formulas, each written once.

Units: surface tension gamma = 1 and reference radius R0 = 1, so lengths are in
R0, forces in gamma R0 and energies in gamma R0^2. A bubble of radius R pressed
by compressive contact forces f_c along the unit directions n_c has the surface
r(n) = R - sum_c f_c G(n . n_c), with G the Green's function below; the facet of
contact c sits at R + x_c from the centre, with

    x_c = (f_c / 24 pi) [5 + 6 ln(f_c / (8 pi R))] - sum_{c' != c} G(n_c . n_c') f_c'.

The contact forces of a foam minimise Phi(f) = sum psi(f_c; R) + (1/2) f.G.f -
f.delta over f >= 0 (see ``foam_md.morse_witten``); the derivation of every
formula here is in ``docs/physics.md``.

Arguments shared by the functions::

  cos_theta: cosines of the angle from a contact direction, any shape.
  f: contact forces >= 0 (gamma R0), any shape.
  R: bubble radius (R0), broadcast against ``f``.
  xp: the array module, NumPy (the default, for the mesh code of
    ``foam_md.viz.shapes`` and the references of ``foam_md.analytic``) or
    ``jax.numpy`` (the differentiable solver); this module imports no JAX.

Each returns an array of the broadcast shape of its array arguments.
"""
import numpy as np

PI = np.pi
# psi'' > 0 requires f < 8 pi R exp(-11/6) = 4.02 R: past it Phi is not convex
CONVEXITY_LIMIT = 8. * PI * np.exp(-11. / 6.)
# Contact forces (gamma R0) above this are outside the accurate range of the
# weak-deformation model (the default force_threshold of a scene).
ACCURATE_FORCE = 0.5
# G is singular at c = 1 (the contact point itself): 1 - c is clamped here
_GAP_FLOOR = 1e-15


def green(cos_theta, xp=np):
  """Green's function of a bubble: the inward surface displacement per unit force.

  ``G(c) = -(1/4pi) [1/2 + (4/3) c + c ln((1 - c)/2)]`` with ``c = cos(theta)``
  the cosine of the angle from the force. G has no l = 0 and no l = 1 part
  (volume and centre are kept). ``c`` is capped at 1 and ``1 - c`` floored
  at 1e-15, so the contact point gives a large finite value. G is analytic
  through c = -1 and is not clipped there: opposite contacts (every relaxed
  crystal has them) sit at c = -1 up to round-off, and a clip would zero the
  derivatives of G there (the exact Hessian needs dG/dc).

  Returns:
    G, in R0 per gamma R0 (i.e. 1/gamma).
  """
  c = xp.minimum(cos_theta, 1.)
  return -(0.5 + (4. / 3.) * c + c * xp.log(xp.maximum(1. - c, _GAP_FLOOR) / 2.)) / (4. * PI)


def green_slope(cos_theta, xp=np):
  """dG/dc of `green`, with the same cap and floor.

  ``dG/dc = -(1/4pi) [4/3 + ln((1 - c)/2) - c / (1 - c)]``.

  Returns:
    dG/dc, in 1/gamma.
  """
  c = xp.minimum(cos_theta, 1.)
  gap = xp.maximum(1. - c, _GAP_FLOOR)
  return -(4. / 3. + xp.log(gap / 2.) - c / gap) / (4. * PI)


def log_ratio(f, R, xp=np):
  """``ln(8 pi R / f)``, the logarithm of every formula below; finite at f = 0.

  psi, dpsi and the energies multiply it by f (d2psi needs it only large), so
  at f = 0 it only has to be finite: f is floored at sqrt(tiny) of its floating
  dtype, which keeps 8 pi R / f finite in float32 and float64 alike.

  Returns:
    The logarithm, in ``f``'s floating dtype.
  """
  # a Python 0. (weak in NumPy 2 and JAX) keeps a float32 array's dtype; the
  # type float would promote a NumPy float32 array to float64
  floor = np.sqrt(xp.finfo(xp.result_type(f, 0.)).tiny)
  return xp.log(8. * PI * R / xp.maximum(f, floor))


def psi(f, R=1., xp=np):
  """Single-contact potential of Phi: ``psi(f; R) = (f^2/8pi) (ln(8 pi R/f) - 1/3)``.

  Returns:
    psi, in gamma R0^2 (0 at f = 0).
  """
  return f ** 2 / (8. * PI) * (log_ratio(f, R, xp) - 1. / 3.)


def dpsi(f, R=1., xp=np):
  """``dpsi/df = (f/4pi) (ln(8 pi R/f) - 5/6)``: the facet's own displacement, negated.

  Returns:
    dpsi/df, in R0 (0 at f = 0).
  """
  return f / (4. * PI) * (log_ratio(f, R, xp) - 5. / 6.)


def d2psi(f, R=1., xp=np):
  """``d2psi/df2 = (ln(8 pi R/f) - 11/6) / 4pi``; positive below `CONVEXITY_LIMIT` R.

  Returns:
    d2psi/df2, in 1/gamma (large but finite at f = 0).
  """
  return (log_ratio(f, R, xp) - 11. / 6.) / (4. * PI)


def single_contact_displacement(f, R=1., xp=np):
  """Displacement of a facet by its own force: ``x = (f/4pi) (5/6 + ln(f/8 pi R))``.

  This is ``-dpsi``, the ``(f/24pi) [5 + 6 ln(f/8piR)]`` term of x_c; alone it
  is the facet of a bubble with one contact balanced by a body force.

  Returns:
    x, in R0 (negative: the facet moves in; 0 at f = 0).
  """
  return -dpsi(f, R, xp)


def self_energy(f, R=1., xp=np):
  """A contact's own term in the bubble energy: ``(f^2/8pi) (ln(8 pi R/f) - 4/3)``.

  The energy of bubble i (eq. 9 of the original study) is the sum of these over
  its contacts plus ``(1/2) sum_{c != c'} G(n_c . n_c') f_c f_c'``.

  Returns:
    Energy, in gamma R0^2 (0 at f = 0).
  """
  return f ** 2 / (8. * PI) * (log_ratio(f, R, xp) - 4. / 3.)


# The largest outward bulge per unit force, -min G (at cos(theta) ~ 0.25, in
# 1/gamma): a pair whose gap exceeds MAX_BULGE times the forces on its two
# bubbles cannot touch. The grid maximum gets 0.1 % to spare.
MAX_BULGE = 1.001 * float(-np.min(green(np.linspace(-1., 1. - 1e-9, 200001))))
