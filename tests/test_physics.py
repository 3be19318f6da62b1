"""The model formulas (foam_md.physics) and the analytic laws built on them
(foam_md.analytic), against literal numbers and independent computations
(quadrature, automatic differentiation, Lambert W inverses). Every formula is
checked with xp=numpy and xp=jax.numpy."""
import numpy as np
import pytest
import jax
import jax.numpy as jnp
from scipy import integrate
from scipy.optimize import minimize_scalar
from scipy.special import eval_legendre

from foam_md import analytic, physics

PI = np.pi
F = np.array([1e-6, 0.01, 0.1, 0.5, 1.5])   # forces for the psi family
R = 1.3                                       # a radius != 1


@pytest.mark.parametrize('xp', [np, jnp])
def test_green_function_values(xp):
  deg = np.array([60., 90., 120., 180.])
  G = np.asarray(physics.green(xp.cos(xp.deg2rad(xp.asarray(deg))), xp))
  np.testing.assert_allclose(G[[0, 2]], [-0.0376815, 0.0018164], rtol=0, atol=5e-8)
  np.testing.assert_allclose(G[[1, 3]], [-1 / (8 * PI), 5 / (24 * PI)], rtol=1e-14)
  assert np.isfinite(float(physics.green(1., xp)))
  # clipped: cosines a rounding error outside [-1, 1] give the end values
  assert float(physics.green(1. + 1e-12, xp)) == float(physics.green(1., xp))


def test_green_function_legendre_coefficients():
  # G = sum_{l >= 2} (2l + 1) / (4 pi (l - 1)(l + 2)) P_l: no l=0 part (volume
  # kept), no l=1 part (centre kept)
  for l in range(7):
    coefficient = integrate.quad(lambda c: physics.green(c) * eval_legendre(l, c), -1, 1,
                                 limit=200)[0]
    expected = 1 / (2 * PI * (l - 1) * (l + 2)) if l >= 2 else 0.
    assert abs(coefficient - expected) < 1e-10, l


def test_green_slope_and_bulge():
  # (inside (-1, 1): at the ends jax.grad of the clip halves the slope)
  c = np.linspace(-0.999, 0.999, 301)
  slope = jax.jit(jax.vmap(jax.grad(lambda c: physics.green(c, jnp))))(jnp.asarray(c))
  np.testing.assert_allclose(physics.green_slope(c), np.asarray(slope), rtol=1e-12, atol=1e-15)
  # the largest bulge -min G, from a derivative-free minimiser, with 0.1 % to spare
  res = minimize_scalar(physics.green, bounds=(-1, 1), method='bounded', options={'xatol': 1e-10})
  assert 0.2 < res.x < 0.3
  assert abs(physics.MAX_BULGE / -res.fun - 1.001) < 1e-9


def test_numpy_and_jax_agree():
  c = np.linspace(-1, 0.999999, 301)
  for fn, x, rest in ((physics.green, c, ()), (physics.green_slope, c, ()), (physics.psi, F, (R,)),
                      (physics.dpsi, F, (R,)), (physics.d2psi, F, (R,)),
                      (physics.single_contact_displacement, F, (R,)),
                      (physics.self_energy, F, (R,))):
    np.testing.assert_allclose(np.asarray(fn(jnp.asarray(x), *rest, xp=jnp)), fn(x, *rest),
                               rtol=1e-13, atol=1e-16, err_msg=fn.__name__)


def test_single_contact_potential_derivatives():
  # psi' = dpsi, psi'' = d2psi (float64, R != 1), by automatic differentiation
  f = jnp.asarray(F)
  d_psi, d_dpsi = jax.jit(lambda f: (jax.grad(lambda f: jnp.sum(physics.psi(f, R, jnp)))(f),
                                     jax.grad(lambda f: jnp.sum(physics.dpsi(f, R, jnp)))(f)))(f)
  np.testing.assert_allclose(np.asarray(d_psi), physics.dpsi(F, R), rtol=1e-13)
  np.testing.assert_allclose(np.asarray(d_dpsi), physics.d2psi(F, R), rtol=1e-13)
  # psi and the energy's self term differ by f^2 / 8pi (the -1/3 and -4/3)
  np.testing.assert_allclose(physics.psi(F, R) - physics.self_energy(F, R), F ** 2 / (8 * PI),
                             rtol=1e-12)
  for xp in (np, jnp):
    for fn in (physics.psi, physics.dpsi, physics.single_contact_displacement, physics.self_energy):
      assert float(fn(xp.asarray(0.), 1., xp)) == 0., fn.__name__
  # convexity bound 8 pi R e^{-11/6}
  assert abs(physics.CONVEXITY_LIMIT - 4.0182) < 1e-4
  assert abs(float(physics.d2psi(physics.CONVEXITY_LIMIT, 1.))) < 1e-14


def test_zero_force_floor_keeps_float32():
  # the floor sqrt(tiny) follows the array's dtype: finite in float32 too
  for xp in (np, jnp):
    f = xp.asarray([0., 1e-30, 0.1], dtype=xp.float32)
    for fn in (physics.psi, physics.dpsi, physics.d2psi):
      value = fn(f, 1., xp)
      assert value.dtype == np.float32 and np.all(np.isfinite(np.asarray(value))), fn.__name__


def test_single_contact_law_inverts():
  # the Lambert W force of a displacement gives that displacement back
  x = physics.single_contact_displacement(F, R)
  np.testing.assert_allclose(analytic.single_contact_force(x, R), F, rtol=1e-12)
  # two plates: x = h - 1 = (f / 4pi) ln(f / 8pi)
  for h in (0.999, 0.95, 0.9):
    f = analytic.two_plates(h).force
    assert abs(h - 1 - f / (4 * PI) * np.log(f / (8 * PI))) < 1e-15


def test_crystal_coupling_sum():
  assert abs(analytic.FCC_COUPLING - (-0.1567232)) < 5e-8


def test_durian_cage_closed_form():
  r0 = np.array([0.5, 0.9, 0.99, 1.05])
  cage = analytic.durian_cage(r0, k_p=1., k_d=0.5)
  touching = r0 < 1
  np.testing.assert_allclose(cage.position[touching], (r0[touching] + 0.5) / 1.5, rtol=1e-15)
  np.testing.assert_allclose(cage.energy, np.where(touching, 4 / 9 * (1 - r0) ** 2, 0.),
                             rtol=1e-12)
  # apart, r* lies between 1 and r0: one of the equilibria
  assert 1 < cage.position[~touching] < r0[~touching] and cage.force[~touching] == 0
