"""A bubble between two parallel plates: the exact shape against Morse-Witten.

The exact solver (a constant-mean-curvature profile with flat facets, contact
angle 0, volume 4/3 pi) lives in ``scripts/plates_table.py``, which also prints
the accuracy table of docs/physics.md. Here: (a) the exact solution checks
itself (volume, an independent Young-Laplace integration, force balance
p pi a^2 against -(1/2) dE/dh, the sphere limit), and (b) the Morse-Witten
force and energy of the squeezed bubble (analytic two-plate result) tend to the
exact ones as the compression 1 - h goes to 0. SciPy only; no JAX.
"""
import importlib.util
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from foam_md import analytic

_spec = importlib.util.spec_from_file_location(
    'plates_table', Path(__file__).resolve().parents[1] / 'scripts' / 'plates_table.py')
plates = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(plates)

PI = np.pi
VOLUME = 4. * PI / 3.
COMPRESSIONS = (0.1, 0.05, 0.02, 0.01, 0.005)


@pytest.fixture(scope='module')
def shapes():
  return {d: plates.exact_plates(1. - d) for d in COMPRESSIONS}


# ------------------------------------------------- (a) the exact solution itself

@pytest.mark.parametrize('d', COMPRESSIONS + (0.2, 0.3))
def test_exact_shape_by_direct_integration(d):
  # Integrate the Young-Laplace ODEs in arc length from the facet rim with the
  # solved (p, a), without the first integral the solver uses: the profile must
  # turn vertical (dr/ds = 0) exactly at the mid plane z = 0, at the equator
  # radius of the first integral, enclosing 4/3 pi and the solver's area.
  s = plates.exact_plates(1. - d)

  def rhs(_, y):
    r, z, psi = y[:3]
    return [np.cos(psi), -np.sin(psi), s.p - np.sin(psi) / r,
            PI * r * r * np.sin(psi), 2. * PI * r]

  vertical = lambda _, y: y[2] - PI / 2
  vertical.terminal = True
  sol = solve_ivp(rhs, (0., 10.), [s.a, s.h, 0., 0., 0.], method='DOP853',
                  events=vertical, rtol=1e-13, atol=1e-15)
  r, z, _, half_volume, half_area = sol.y_events[0][0]
  assert abs(z) < 1e-10
  assert r == pytest.approx(s.equator_radius, abs=1e-10)
  assert 2. * half_volume == pytest.approx(VOLUME, abs=1e-10)
  assert 2. * half_area == pytest.approx(s.area_free, abs=1e-10)
  assert s.volume == pytest.approx(VOLUME, abs=1e-12)


@pytest.mark.parametrize('d', (0.005, 0.05, 0.2))
def test_plate_force_is_laplace_pressure_times_facet(d):
  # F = -(1/2) dE/dh (two plates, gap 2h) against the force balance on the
  # plate p pi a^2. Central difference step 1e-3 (1 - h): its error goes as
  # (step / (1 - h))^2, measured 1.3e-5 at 1 - h = 0.005 with step 1e-4, 1.2e-7
  # with step 1e-5.
  h, eps = 1. - d, 1e-3 * d
  e_plus, e_minus = plates.exact_plates(h + eps), plates.exact_plates(h - eps)
  f_fd = -(e_plus.energy - e_minus.energy) / (4. * eps)
  f_balance = plates.exact_plates(h).force
  assert f_fd == pytest.approx(f_balance, rel=1e-6)
  # The facets belong to the energy: the free surface alone does not give the
  # plate force (its area even shrinks as the plates close in).
  f_free = -(e_plus.area_free - e_minus.area_free) / (4. * eps)
  assert f_free < 0.


def test_sphere_limit():
  # h -> 1: the unduloid closes up into the unit sphere, energy and force -> 0
  # (as f^2 ln(1/f) and f); p -> 2.
  s = plates.exact_plates(1.)
  assert (s.energy, s.force, s.a, s.p) == (0., 0., 0., 2.)
  prev = None
  for d in (1e-2, 1e-3, 1e-4):
    s = plates.exact_plates(1. - d)
    assert s.p == pytest.approx(2., abs=3 * d)
    if prev is not None:
      assert 0. < s.force < prev.force / 5 and 0. < s.energy < prev.energy / 50
    prev = s
  assert s.force < 2e-4 and s.energy < 2e-8
  with pytest.raises(ValueError):
    plates.exact_plates(1.01)


# ----------------------------------------- (b) Morse-Witten to leading order

def test_mw_two_plate_law():
  # the formulas compared below (analytic.two_plates): h - 1 = (f/4pi) ln(f/8pi), dE/dh = -2 f
  for d in COMPRESSIONS:
    h = 1. - d
    f = analytic.two_plates(h).force
    assert f / (4 * PI) * np.log(f / (8 * PI)) == pytest.approx(h - 1., rel=1e-12)
    eps = 1e-6
    de = (analytic.two_plates(h + eps).energy - analytic.two_plates(h - eps).energy) / (2 * eps)
    assert de == pytest.approx(-2. * f, rel=1e-6)
  # the script's table: no force or energy once the plates stop pressing (h = 1)
  assert plates.mw_plates(1.) == (0., 0.)
  assert plates.mw_plates(1. - d) == (f, analytic.two_plates(h).energy)


def test_mw_converges_to_exact(shapes):
  # Relative errors of Morse-Witten at fixed compression (negative: MW is
  # softer than the exact bubble). Measured (scripts/plates_table.py):
  #   1 - h   0.1     0.05    0.02    0.01    0.005
  #   force  -5.94%  -2.56%  -0.87%  -0.39%  -0.18%
  #   energy -3.87%  -1.67%  -0.57%  -0.25%  -0.12%
  # i.e. about -0.2 f in the force: the error vanishes linearly (up to logs)
  # with the compression. Bounds: the measured value at 1 - h = 0.005 with
  # ~10 % headroom.
  mw = [analytic.two_plates(1. - d) for d in COMPRESSIONS]
  f_err = [m.force / shapes[d].force - 1. for m, d in zip(mw, COMPRESSIONS)]
  e_err = [m.energy / shapes[d].energy - 1. for m, d in zip(mw, COMPRESSIONS)]
  for err in (f_err, e_err):
    assert all(e < 0. for e in err)
    assert all(abs(b) < abs(a) for a, b in zip(err, err[1:]))
  assert abs(f_err[-1]) < 2.0e-3
  assert abs(e_err[-1]) < 1.3e-3
  # the force error per unit compression stays bounded (measured 0.59 at
  # 1 - h = 0.1 falling to 0.36 at 0.005, slowly, like f / (1 - h) ~ 4 pi / ln(8 pi / f))
  ratios = [abs(e) / d for e, d in zip(f_err, COMPRESSIONS)]
  assert max(ratios) < 0.65 and all(b < a for a, b in zip(ratios, ratios[1:]))
