"""The shipped scenes (configs/) run end to end, each against numbers derived
here from the physics (docs/physics.md), not from the run itself.

(test_cli.py runs mw_fcc_fixed_cage and durian_fcc_harmonic_cage for their
symmetry; the cage cell's force balance is checked here.) Each config runs
once, through foam_md.app.runner.run_config, in float64 (conftest.py).
"""
import csv
from pathlib import Path

import numpy as np
import pytest

from foam_md import analytic

from foam_md.app import config
from foam_md.app.jobs import build_scene
from foam_md.app.runner import run_config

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


def test_column_zigzag_durian_matches_the_analytic_zigzag(shipped):
  # 8 bubbles at spacing 1.15 in the tube R_c = 1.8: each at the zigzag's
  # amplitude from the axis, one wall contact and two pair contacts of
  # analytic.durian_zigzag; the axial stress is the column's axial force over
  # the box's cross-section (stress_zz = -(L/V) dE/dL)
  results, _ = shipped('column_zigzag_durian')
  converged_and_valid(results)
  zigzag = analytic.durian_zigzag(1.8, 1.15)
  R = np.array(results['positions'])
  np.testing.assert_allclose(np.hypot(R[:, 0] - 3.5, R[:, 1] - 3.5), zigzag.amplitude, rtol=1e-9)
  forces = contact_forces(results)
  walls = sorted(i for i, j, wall in forces if wall is not None)
  pairs = sorted(tuple(sorted((i, j))) for i, j, wall in forces if wall is None)
  assert walls == list(range(8))
  assert pairs == sorted(tuple(sorted((m, (m + 1) % 8))) for m in range(8))
  for (i, j, wall), f in forces.items():
    assert f == pytest.approx(zigzag.wall_force if wall is not None else zigzag.pair_force,
                              rel=1e-8), (i, j, wall)
  assert results['stress'][2][2] == pytest.approx(zigzag.axial_force / 7.0 ** 2, rel=1e-8)
  assert results['column_structure']['kind'] == 'zigzag'


def net_contact_forces(results):
  # the force of each contact on its bubbles: direction points from i to j
  # (or to the wall), so i gets -f direction and j +f direction
  F = np.zeros((results['n_bubbles'], 3))
  for c in results['contacts']:
    push = c['force'] * np.array(c['direction'])
    F[c['i']] -= push
    if 'j' in c:
      F[c['j']] += push
  return F


def test_column_pistons_durian_force_balance(shipped):
  # no field, so each bubble's contacts balance (to the converged residual),
  # the tube pushes only across the axis, and so the two pistons carry equal
  # and opposite axial forces
  results, _ = shipped('column_pistons_durian')
  converged_and_valid(results)
  assert results['max_force'] < 1e-9
  np.testing.assert_allclose(net_contact_forces(results), 0., atol=results['max_force'] * 1.01)
  piston = {1: np.zeros(3), 2: np.zeros(3)}
  for c in results['contacts']:
    if c.get('wall') == 0:
      assert c['direction'][2] == 0.
    elif 'wall' in c:
      piston[c['wall']] += c['force'] * np.array(c['direction'])   # on the piston
  assert piston[1][2] < -0.01 and piston[2][2] > 0.01    # squeezed: pushed outward
  np.testing.assert_allclose(piston[1] + piston[2], 0., atol=1e-8 * piston[2][2])
  z = np.array(results['positions'])[:, 2]
  assert z.min() > 0 and z.max() < 7.3


def test_column_mw_pressure_reaches_the_axial_stress(shipped):
  # the barostat's axial stress stress_zz = 0.004 (pressure_tol 1e-8); walls do
  # not move with the strain, so the trace of the stress is the pair virial
  # sum f d / V (docs/physics.md); its zz part equals sum f d_z^2 / d / V up to
  # the non-central terms of the Green's function (order f ~ 0.1: 1 %)
  results, _ = shipped('column_mw_pressure')
  converged_and_valid(results)
  assert results['pressure_axis'] == 'z'
  assert results['pressure_reached'] == pytest.approx(0.004, rel=1e-8)
  stress = np.array(results['stress'])
  assert stress[2, 2] == results['pressure_reached']
  box = np.array(results['box'])
  np.testing.assert_allclose(box[:2, :2], np.diag([8.8, 8.8]), rtol=1e-14)
  assert box[2, 2] != 9.0
  V = abs(np.linalg.det(box))
  pairs = [c for c in results['contacts'] if 'j' in c]
  virial = sum(c['force'] * c['distance'] for c in pairs) / V
  assert np.trace(stress) == pytest.approx(virial, rel=1e-9)
  virial_zz = sum(c['force'] * c['distance'] * c['direction'][2] ** 2 for c in pairs) / V
  assert virial_zz == pytest.approx(0.004, rel=1e-2)
  assert results['column_structure']['name']


def test_durian_random_shear_path_stress_is_the_energy_slope(shipped):
  # path_stress = (1/V) dU/dA = -stress_xy (docs/physics.md): at every step
  # the central difference of the energy under the affine shear F(A +- h) of
  # the step's relaxed positions (a relaxed state's non-affine response adds
  # nothing to the first derivative). The step-to-step sweep energies cannot
  # serve: every 1 % step makes or breaks contacts (rearranged), several are
  # plastic drops. h = 1e-6: truncation h^2 E''' / 6 V ~ 1e-14, round-off
  # ~ n_c eps E / (2 h V) ~ 1e-12 (483 contacts, E ~ 1.4, V = 536), tolerance 1e-10
  # against path stresses of 3e-5 .. 3e-3.
  results, out = shipped('durian_random_shear')
  converged_and_valid(results)
  assert sum(results['structure_order']['counts'].values()) == len(results['radii'])
  scene = build_scene(config.load(CONFIGS / 'durian_random_shear.toml'))
  points = results['sweep']
  np.testing.assert_allclose([p['strain'] for p in points], np.arange(21) * 0.01, atol=1e-15)
  V = abs(np.linalg.det(np.array(points[0]['box'])))
  assert V == pytest.approx(100 * 4 * PI / 3 * np.mean(np.array(results['radii']) ** 3) / 0.8,
                            rel=1e-12)

  def shear(a):
    return np.array([[1., a, 0.], [0., 1., 0.], [0., 0., 1.]])

  h = 1e-6
  for p in points:
    assert p['converged'] and p['valid'], p['strain']
    A, stress = p['strain'], np.array(p['stress'])
    np.testing.assert_allclose(stress, stress.T, rtol=0, atol=1e-12 * np.abs(stress).max())
    assert p['path_stress'] == pytest.approx(-stress[0, 1], rel=1e-14)
    np.testing.assert_allclose(np.array(p['box']), V ** (1 / 3) * shear(A).T, rtol=1e-12, atol=1e-14)
    R = np.array(p['positions']) @ np.linalg.inv(shear(A)).T   # in the scene's box
    energy = [float(scene.evaluate(R, perturbation=shear(a)).contact_energy)
              for a in (A - h, A, A + h)]
    assert energy[1] == pytest.approx(p['energy']['total'], rel=1e-12), A
    assert (energy[2] - energy[0]) / (2 * h * V) == pytest.approx(p['path_stress'], abs=1e-10), A
  assert max(p['path_stress'] for p in points) > 2e-3   # sheared well past linear response
  assert len(read_sweep_csv(out)) == 21


def test_mw_fcc_pressure_reaches_the_fcc_crystal(shipped):
  # relaxed at the osmotic pressure of analytic.fcc(0.2): the box of 32 bubbles
  # at gas fraction 0.8, every contact force and the energy per bubble of the
  # analytic crystal, and cubic moduli (C11, C12, C44; zero off the blocks)
  results, _ = shipped('mw_fcc_pressure')
  converged_and_valid(results)
  crystal = analytic.fcc(0.2)
  assert results['liquid_fraction'] == pytest.approx(0.2, abs=1e-8)
  assert results['pressure_reached'] == pytest.approx(crystal.pressure, rel=1e-8)
  side = (32 * 4 * PI / 3 / 0.8) ** (1 / 3)
  np.testing.assert_allclose(results['box'], side * np.eye(3), rtol=1e-8, atol=1e-12)
  forces = np.array(list(contact_forces(results).values()))
  assert len(forces) == 32 * 12 // 2
  np.testing.assert_allclose(forces, crystal.force, rtol=1e-7)
  assert results['energy']['contacts'] / 32 == pytest.approx(crystal.energy, rel=1e-7)
  C = np.array(results['moduli']['voigt'])
  C11, C12, C44 = C[0, 0], C[0, 1], C[3, 3]
  assert C11 > C12 > 0 and C44 > 0
  tol = 1e-6 * C11
  np.testing.assert_allclose(np.diag(C)[:3], C11, rtol=1e-6)
  np.testing.assert_allclose(C[[0, 0, 1], [1, 2, 2]], C12, rtol=1e-6)
  np.testing.assert_allclose(C[[1, 2, 2], [0, 0, 1]], C12, rtol=1e-6)
  np.testing.assert_allclose(np.diag(C)[3:], C44, rtol=1e-6)
  off = np.ones((6, 6), bool)
  off[:3, :3] = False
  off[np.arange(3, 6), np.arange(3, 6)] = False
  np.testing.assert_allclose(C[off], 0., atol=tol)
  assert results['moduli']['bulk'] == pytest.approx((C11 + 2 * C12) / 3, rel=1e-6)
  assert results['moduli']['converged']
  # the state at the pressure is still the fcc crystal, bubble by bubble
  assert results['structure_order']['counts']['fcc'] == 32
