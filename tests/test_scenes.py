"""The shipped scenes (configs/) run end to end, each against numbers derived
here from the physics (docs/physics.md), not from the run itself.

(test_cli.py runs mw_fcc_fixed_cage and durian_fcc_harmonic_cage for their
symmetry; the cage cell's force balance is checked here.) Each config runs
once, through foam_md.runner.run_config, in float64 (conftest.py).
"""
import csv
from pathlib import Path

import numpy as np
import pytest

from foam_md import analytic, config
from foam_md.runner import run_config

CONFIGS = Path(__file__).resolve().parent.parent / 'configs'
PI = np.pi


def green_180():
  # G(theta = 180 deg) = 5/(24 pi) (physics.md): the coupling of opposite facets
  return 5 / (24 * PI)


def self_displacement(f, R=1.):
  # x = (f/24pi) [5 + 6 ln(f/(8 pi R))], written out from physics.md
  return f / (24 * PI) * (5 + 6 * np.log(f / (8 * PI * R)))


@pytest.fixture(scope='module')
def shipped(tmp_path_factory):
  runs = {}

  def run(name):
    if name not in runs:
      out = tmp_path_factory.mktemp(name) / 'run'
      path = CONFIGS / f'{name}.toml'
      results = run_config(config.load(path), out, log=lambda *_: None, config_path=path)
      runs[name] = results, out
    return runs[name]
  return run


def converged_and_valid(results):
  assert results['converged'], results.get('stop_reason')
  assert results['valid'], results.get('validity_reason')


def contact_forces(results):
  return {(c['i'], c.get('j'), c.get('wall')): c['force'] for c in results['contacts']}


def test_durian_fcc_harmonic_cage_shell_stops_at_1_92(shipped):
  # every outer bubble held by the cage 2 k (r - 1.9) and pressed by the
  # centre with k_D (2 - r), k_D = 1/2 (x12: 6 (2 - r) = 24 (r - 1.9)):
  # r = 1.92, and no outer-outer contact
  results, _ = shipped('durian_fcc_harmonic_cage')
  converged_and_valid(results)
  R = np.array(results['positions'])
  r = np.linalg.norm(R[1:] - R[0], axis=1)
  np.testing.assert_allclose(R[0], 0., atol=1e-9)
  np.testing.assert_allclose(r, 1.92, rtol=0, atol=1e-10)
  outer = np.linalg.norm(R[1:, None] - R[None, 1:], axis=2)[np.triu_indices(12, 1)]
  assert outer.min() > 2.   # all outer-outer pairs apart
  forces = contact_forces(results)
  assert sorted(forces) == [(0, k, None) for k in range(1, 13)]
  np.testing.assert_allclose(list(forces.values()), 0.5 * (2 - 1.92), rtol=1e-8)
  assert results['energy']['contacts'] == pytest.approx(12 * 0.25 * 0.08 ** 2, rel=1e-8)
  assert results['energy']['external'] == pytest.approx(12 * 0.02 ** 2, rel=1e-7)


def test_durian_fcc_fixed_cage_centre_returns(shipped):
  # outer 12 fixed at the fcc spacing d of liquid fraction 0.2: the centre
  # returns to the origin; 12 centre + 24 shell contacts, each k_D (2 - d)
  results, _ = shipped('durian_fcc_fixed_cage')
  converged_and_valid(results)
  R = np.array(results['positions'])
  np.testing.assert_allclose(R[0], 0., atol=1e-10)
  d = 2 * (PI / np.sqrt(18) / 0.8) ** (1 / 3)   # fcc: gas fraction pi/sqrt(18) at d = 2
  np.testing.assert_allclose(np.linalg.norm(R[1:], axis=1), d, rtol=1e-12)
  forces = np.array(list(contact_forces(results).values()))
  assert len(forces) == 36
  np.testing.assert_allclose(forces, 0.5 * (2 - d), rtol=1e-9)
  assert results['energy']['contacts'] == pytest.approx(36 * 0.25 * (2 - d) ** 2, rel=1e-9)


def read_sweep_csv(out):
  with open(out / 'sweep.csv') as stream:
    return list(csv.DictReader(stream))


def test_durian_two_bubble_sweep(shipped):
  # r* = (k_p r0 + k_D)/(k_p + k_D), k_p = 1, k_D = 1/2; overlap energy
  # (4/9)(1 - r0)^2; for r0 > 1 the touching start is an equilibrium
  results, out = shipped('durian_two_bubble_sweep')
  assert results['converged'] and results['valid']
  points = results['sweep']
  assert [p['r0'] for p in points] == [0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95,
                                       0.99, 1.05, 1.1]
  for p in points:
    assert p['converged'] and p['valid']
    r = abs(p['positions'][1][0])
    if p['r0'] < 1:
      assert r == pytest.approx((p['r0'] + 0.5) / 1.5, abs=1e-11)
      assert p['energy']['contacts'] == pytest.approx(4 / 9 * (1 - p['r0']) ** 2, abs=1e-12)
    else:
      assert r == 1. and p['energy']['total'] == 0.
  rows = read_sweep_csv(out)
  assert [float(row['r0']) for row in rows] == [p['r0'] for p in points]


def test_mw_two_bubble_sweep_follows_lambert_w(shipped):
  # f(r* - 1) = 2 k_p (r* - r0), f from the Lambert W law
  results, out = shipped('mw_two_bubble_sweep')
  assert results['converged'] and results['valid']
  for p in results['sweep']:
    assert p['converged'] and p['valid'], p
    r = abs(p['positions'][1][0])
    if p['r0'] < 1:
      assert r == pytest.approx(analytic.morse_witten_cage(p['r0']).position, abs=1e-9), p['r0']
    else:
      assert r == 1.
  rows = read_sweep_csv(out)
  assert len(rows) == 13 and all(row['converged'] in ('True', 'true', '1') for row in rows)


def test_mw_bubble_under_wall(shipped):
  # buoyancy f = (4 pi/3) Bo against the lid z = 1: the facet at R + x(f),
  # so z = -x(f)
  results, _ = shipped('mw_bubble_under_wall')
  converged_and_valid(results)
  f = 4 * PI / 3 * 0.07
  (force,) = contact_forces(results).values()
  assert force == pytest.approx(f, rel=1e-9)
  z = results['positions'][0][2]
  assert z == pytest.approx(-self_displacement(f), abs=1e-10)
  assert 0.084 < z < 0.085
  np.testing.assert_allclose(results['positions'][0][:2], 0., atol=1e-12)


def test_mw_tower(shipped):
  # five bubbles, each buoyed by F_b = (4 pi/3) Bo: the contact below bubble k
  # carries (4, 3, 2, 1) F_b, the lid 5 F_b; the stack follows from the facets
  # x = self(f_c) - G(180) f_opposite of each bubble
  results, _ = shipped('mw_tower')
  converged_and_valid(results)
  F_b = 4 * PI / 3 * 0.02
  forces = contact_forces(results)
  assert forces[(0, None, 0)] == pytest.approx(5 * F_b, rel=1e-9)
  for k, n in enumerate((4, 3, 2, 1)):
    assert forces[(k, k + 1, None)] == pytest.approx(n * F_b, rel=1e-9), k
  above = [5 * F_b, 4 * F_b, 3 * F_b, 2 * F_b, F_b]   # force on each bubble's upper facet
  below = above[1:] + [0.]
  x_up = [self_displacement(a) - green_180() * b for a, b in zip(above, below)]
  x_down = [self_displacement(b) - green_180() * a if b > 0 else None
            for a, b in zip(above, below)]
  z = [1 - (1 + x_up[0])]
  for k in range(4):
    z.append(z[k] - (2 + x_down[k] + x_up[k + 1]))
  R = np.array(results['positions'])
  np.testing.assert_allclose(R[:, 2], z, rtol=0, atol=1e-9)
  np.testing.assert_allclose(R[:, :2], 0., atol=1e-12)


def test_mw_pressed_pair_is_flagged_outside_the_accurate_range(shipped):
  # cage k = 5, r0 = 0.52983: f(r - 1) = 2 k (r - r0) gives f = 2 (to 4 digits
  # of r0), far outside the accurate range (force_threshold 0.5): valid, but
  # listed in outside_accurate_range
  results, _ = shipped('mw_pressed_pair')
  converged_and_valid(results)
  r = abs(results['positions'][1][0])
  cage = analytic.morse_witten_cage(0.52983, 5.)
  assert r == pytest.approx(cage.position, abs=1e-9)
  (force,) = contact_forces(results).values()
  assert force == pytest.approx(cage.force, rel=1e-8) and abs(force - 2) < 1e-3
  assert results['outside_accurate_range'] == [0]


def test_mw_fcc_harmonic_cage_force_balance(shipped):
  # the Morse-Witten cell in the cage r0 = 1.9: centre at the origin, the shell
  # symmetric at r with 2 k (r - 1.9) = f_centre + the radial part of the four
  # shell contacts of each outer bubble (central forces; the non-central terms
  # are of order f^2)
  results, _ = shipped('mw_fcc_harmonic_cage')
  converged_and_valid(results)
  R = np.array(results['positions'])
  np.testing.assert_allclose(R[0], 0., atol=1e-9)
  r = np.linalg.norm(R[1:], axis=1)
  np.testing.assert_allclose(r, r.mean(), rtol=1e-8)
  assert 1.9 < r.mean() < 1.96
  forces = contact_forces(results)
  centre = np.array([forces[(0, k, None)] for k in range(1, 13)])
  np.testing.assert_allclose(centre, centre.mean(), rtol=1e-7)
  for b in range(1, 13):
    u = R[b] / np.linalg.norm(R[b])
    push = forces[(0, b, None)]
    for (i, j, wall), f in forces.items():
      if b in (i, j) and i != 0:
        other = j if i == b else i
        d = R[b] - R[other]
        push += f * (d / np.linalg.norm(d)) @ u
    assert push == pytest.approx(2 * (np.linalg.norm(R[b]) - 1.9), rel=1e-5), b
