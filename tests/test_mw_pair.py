"""The pairwise Morse-Witten contact law (foam_md.morse_witten.pair): forces
against the single-contact Lambert W law and the fcc crystal, energies
against quadrature and their derivatives against finite differences."""
import numpy as np
import jax
import jax.numpy as jnp
import pytest
from scipy.integrate import quad

from foam_md import analytic, structures
from foam_md.external import HarmonicCage
from foam_md.models import MorseWittenPairs
from foam_md.morse_witten import pair
from foam_md.scene import Scene

force = jax.jit(pair.facet_force)
energy = jax.jit(pair.facet_energy)
energy_slope = jax.jit(jax.vmap(jax.grad(pair.facet_energy), (0, None, None)))
stiffness = jax.jit(jax.vmap(jax.grad(pair.facet_force), (0, None, None)))
curvature = jax.jit(jax.vmap(jax.grad(jax.grad(pair.facet_energy)), (0, None, None)))


def _log_range(R, coupling):
  """Displacements across the logarithmic branch, up to its switch."""
  x_s = float(pair._switch(R, coupling)[0])
  return x_s * np.geomspace(1e-9, 1., 40)


@pytest.mark.parametrize('R', [0.8, 1., 1.3])
def test_facet_force_is_the_single_contact_law(R):
  x = _log_range(R, 0.)
  ref = analytic.single_contact_force(-x, R)
  assert np.max(np.abs(np.asarray(force(x, R, 0.)) / ref - 1.)) < 1e-13


def test_pair_force_is_the_two_bubble_law():
  for overlap in (1e-6, 1e-3, 0.02, 0.1, 0.3):
    for R1, R2 in ((1., 1.), (0.85, 1.2)):
      ref = analytic.pair_force(overlap, R1, R2)
      assert abs(float(pair.pair_force(overlap, R1, R2)) / ref - 1.) < 1e-12, (overlap, R1, R2)


@pytest.mark.parametrize('phi', [0.24, 0.22, 0.2])
def test_fcc_coupling_gives_the_crystal_force(phi):
  # with every contact's coupling sum the crystal's, the law is the crystal's
  # contact equation (physics.md item 4), below the switch (force 0.21)
  overlap = 2. - structures.nn_distance(phi)
  ref = analytic.fcc(phi).force
  assert abs(float(pair.pair_force(overlap, 1., 1., analytic.FCC_COUPLING)) / ref - 1.) < 1e-11


@pytest.mark.parametrize('coupling', [0., analytic.FCC_COUPLING])
def test_energy_is_the_integral_of_the_force(coupling):
  R = 1.1
  x_s = float(pair._switch(R, coupling)[0])
  f = lambda x: float(force(x, R, coupling))
  for x in (1e-4 * x_s, 0.3 * x_s, x_s, 1.7 * x_s, 5. * x_s):
    # the logarithmic branch in u = ln x (f ~ x / ln(1/x) at 0)
    top = np.log(min(x, x_s))
    ref = quad(lambda u: f(np.exp(u)) * np.exp(u), top - 60., top, epsabs=0., epsrel=1e-13,
               limit=200)[0]
    if x > x_s:
      ref += quad(f, x_s, x, epsabs=1e-16, epsrel=1e-13)[0]
    assert abs(float(energy(x, R, coupling)) / ref - 1.) < 1e-10, (coupling, x)


@pytest.mark.parametrize('coupling', [0., analytic.FCC_COUPLING])
def test_derivatives_against_finite_differences(coupling):
  R, h = 0.95, 1e-7
  x_s = float(pair._switch(R, coupling)[0])
  x = np.concatenate([_log_range(R, coupling)[5:-1], x_s * np.array([1.3, 4.])])
  # dU/dx is the force
  np.testing.assert_allclose(energy_slope(x, R, coupling), force(x, R, coupling), rtol=1e-13)
  fd = (np.asarray(force(x + h * x, R, coupling)) - np.asarray(force(x - h * x, R, coupling))) / (2 * h * x)
  np.testing.assert_allclose(stiffness(x, R, coupling), fd, rtol=1e-6)
  np.testing.assert_allclose(curvature(x, R, coupling), fd, rtol=1e-6)


def test_switch_is_continuous_and_everything_finite():
  for coupling in (0., analytic.FCC_COUPLING):
    x_s = float(pair._switch(1., coupling)[0])
    for fn in (force, energy, stiffness):
      below, above = (float(fn(x_s * (1. - 1e-12), 1., coupling)),
                      float(fn(x_s * (1. + 1e-12), 1., coupling))) if fn is not stiffness else (
          float(fn(jnp.array([x_s * (1. - 1e-12)]), 1., coupling)[0]),
          float(fn(jnp.array([x_s * (1. + 1e-12)]), 1., coupling)[0]))
      assert abs(below - above) <= 1e-9 * abs(above), (fn, coupling, below, above)
  x = jnp.array([-1., 0., 1e-300, 1e-30, 3., 1e3])
  for fn in (force, energy):
    values = np.asarray(fn(x, 1., 0.))
    assert np.all(np.isfinite(values)) and values[0] == values[1] == 0.
  assert np.all(np.isfinite(np.asarray(stiffness(x, 1., 0.))))


def test_two_bubbles_in_a_cage_relax_to_the_lambert_w_balance():
  # each bubble's only contact: the pair law with no coupling is exact
  # (physics.md item 3), here through the model, a scene and FIRE
  for r0 in (0.9, 0.99):
    scene = Scene(np.array([[-0.95, 0., 0.], [0.95, 0., 0.]]), 1., model=MorseWittenPairs(),
                  externals=[HarmonicCage(center=(0., 0., 0.), r0=r0, k=1.)])
    result = scene.equilibrate(force_tol=1e-12, max_steps=20_000)
    assert result.converged
    r = 0.5 * float(np.linalg.norm(np.diff(np.asarray(result.position), axis=0)))
    assert abs(r - analytic.morse_witten_cage(r0).position) < 1e-11, (r0, r)
