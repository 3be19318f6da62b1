"""Foams that flow (foam_md.flow) against independent references, in float64.

The systems are small and shared (module-level caches): one relaxed random
Durian foam of 32 bubbles, bubble pairs in a large box for both models, and
free bubbles; every flow of one scene and static settings reuses one
compiled program (rates, amplitudes, b, kT, the run's length are traced).
"""
import functools
import math

import numpy as np
import pytest
import jax.numpy as jnp
from scipy.integrate import solve_ivp

from foam_md import analytic, bubbles, flow, mechanics, rheology, structures
from foam_md.errors import FoamInputError
from foam_md.models import Durian, MorseWitten
from foam_md.scene import Scene
from foam_md.walls import Wall

MODELS = {'durian': Durian(), 'morse_witten': MorseWitten()}


@functools.cache
def _foam():
  """A relaxed random Durian foam of 32 bubbles (box 5.6, wide enough for the
  steady shear's largest tilt)."""
  R, radii, box = bubbles.to_arrays(structures.random_packing(32, 0.25, 0.05, seed=2))
  scene = Scene(R, radii, box, Durian())
  result = scene.equilibrate(force_tol=1e-12)
  assert result.converged
  return scene, np.asarray(result.position)


def _steady(drag, dt, strain, rate=0.01, record_every=10):
  return flow.FlowSettings(mode='steady', rate=rate, strain=strain, drag=drag, dt=dt,
                           record_every=record_every, chunk=500)


@functools.cache
def _steady_run(drag, dt, strain, rate=0.01):
  scene, R = _foam()
  return flow.run(scene, _steady(drag, dt, strain, rate), R)


@pytest.mark.parametrize('drag', ['mean_field', 'contact'])
def test_energy_balance_to_first_order_in_dt(drag):
  """U(t) - U(0) = int V sigma_ab gammadot dt - int D dt over a window of
  strain 0.1 with rearrangements: the residual of the Euler step is first
  order, halving dt halves it, and it is small against the work."""
  residuals = []
  for dt in (0.04, 0.02):
    res = _steady_run(drag, dt, 0.1)
    assert res.completed and res.result.stop_reason is None
    balance = res.energy_balance()
    residuals.append(balance['residual'])
    assert abs(balance['residual']) < 5e-3 * balance['work']
  ratio = residuals[0] / residuals[1]
  print(drag, 'residuals', residuals, 'ratio', ratio)
  assert 1.8 < ratio < 2.2


def test_morse_witten_energy_balance_to_first_order_in_dt():
  """The balance of a Morse-Witten hcp crystal (36 bubbles, every contact
  solved at every step, warm-started) under an oscillatory shear of
  amplitude 0.05, a quarter cycle: first order in dt."""
  scene, R = _hcp('morse_witten')
  residuals = []
  for dt in (0.04, 0.02):
    settings = flow.FlowSettings(mode='oscillatory', amplitude=0.05, frequency=0.05,
                                 cycles=0.25, dt=dt, record_every=50, chunk=1000)
    res = flow.run(scene, settings, R)
    assert res.completed and res.result.stop_reason is None
    balance = res.energy_balance()
    residuals.append(balance['residual'])
    assert abs(balance['residual']) < 5e-3 * balance['work']
  print('morse_witten residuals', residuals, 'work', balance['work'])
  assert 1.8 < residuals[0] / residuals[1] < 2.2


def test_neighbor_lists_flow_as_all_pairs():
  """A steady shear through a remap of a 64-bubble foam on a neighbour list
  (reference box shrunk so that no tilt shortens a distance, lists rebuilt
  on the host) records what the all-pairs scene records."""
  R, radii, box = bubbles.to_arrays(structures.random_packing(64, 0.25, 0.05, seed=4))
  R = Scene(R, radii, box, Durian()).equilibrate(force_tol=1e-10).position
  settings = flow.FlowSettings(mode='steady', rate=0.02, strain=0.7, dt=0.05, record_every=20)
  runs = [flow.run(Scene(R, radii, box, Durian(), neighbor_list=nl), settings, R)
          for nl in (False, True)]
  assert runs[1].result.rebuilds > 0
  for key in ('shear_stress', 'energy', 'work', 'dissipated', 'contacts', 'made', 'broken'):
    np.testing.assert_allclose(getattr(runs[1].records, key), getattr(runs[0].records, key),
                               rtol=1e-9, atol=1e-12)
  np.testing.assert_allclose(runs[1].positions, runs[0].positions, atol=1e-9)


@pytest.mark.parametrize('drag', ['mean_field', 'contact'])
def test_steady_state_power_is_dissipation(drag):
  """At steady state (strain 1 to 5 of a steady shear at rate 0.02) the mean
  power equals the mean dissipation rate: the elastic energy only
  fluctuates (by a few percent of the work over this window at 32 bubbles)."""
  res = _steady_run(drag, 0.04, 5., 0.02)
  r = res.records
  late = r.strain >= 1.
  work = r.work[late][-1] - r.work[late][0]
  dissipated = r.dissipated[late][-1] - r.dissipated[late][0]
  change = r.energy[late][-1] - r.energy[late][0]
  print(drag, 'work', work, 'dissipated', dissipated, 'energy change', change,
        'contact changes', r.made[-1], r.broken[-1])
  assert r.made[-1] > 10 and r.broken[-1] > 10  # it flowed: contacts rearranged
  assert abs(work - dissipated) < 0.05 * work
  assert abs(work - dissipated - change) < 5e-3 * work
  # the recorded power is V sigma_ab gammadot of the recorded stress
  np.testing.assert_allclose(r.power, res.volume * r.shear_stress * 0.02, rtol=1e-12)
  summary = res.summary()
  steady = summary['steady_state']
  assert steady['error'] > 0 and steady['mean'] > 0


def test_flow_csv_and_summary(tmp_path):
  """flow.csv holds the columns of flow.COLUMNS, one row per record, the
  numbers as recorded; the summary is plain JSON (no NaN or infinity)."""
  import csv
  import json
  res = _steady_run('mean_field', 0.04, 0.1)
  from foam_md.io import tables
  tables.write_flow(tmp_path / 'flow.csv', [res.table()])
  with open(tmp_path / 'flow.csv') as f:
    rows = list(csv.reader(f))
  assert tuple(rows[0]) == flow.COLUMNS and len(rows) == len(res.records.time) + 1
  table = res.table()
  for k, name in enumerate(rows[0]):
    np.testing.assert_array_equal([float(row[k]) for row in rows[1:]], table[name])
  np.testing.assert_array_equal(table['stress_xy'], 0.5 * (res.records.stress[:, 0, 1]
                                                           + res.records.stress[:, 1, 0]))
  summary = json.loads(json.dumps(res.summary(), allow_nan=False))
  assert summary['completed'] and summary['steps'] == 250 and summary['records'] == 26
  assert summary['steady_state']['samples'] > 0


def test_contact_stress_is_jax_mds_stress_of_the_deformed_box():
  """The recorded contact stress is -jax_md.quantity.stress (Scene.stress)
  of the real state, at every record, remaps included."""
  scene, _ = _foam()
  res = _steady_run('contact', 0.04, 5., 0.02)
  runner = flow.flow_runner(scene, _steady('contact', 0.04, 5., 0.02))
  # the last record's state: real positions in the deformed cell
  tilt = float(res.records.tilt[-1])
  P = np.asarray(runner._P_of(tilt))
  R_ref = res.positions @ np.linalg.inv(P).T
  np.testing.assert_allclose(res.records.contact_stress[-1],
                             -scene.stress(R_ref, perturbation=P), atol=1e-12)
  assert np.any(np.diff(res.records.tilt) < 0)  # the cell was remapped


def test_contact_drag_velocities_are_a_scipy_solve():
  """The contact drag's non-affine velocities (CG on the device) are the
  minimum-norm solution of the graph-Laplacian system (NumPy's lstsq),
  with the affine drive of the sheared images."""
  scene, R = _foam()
  runner = flow.flow_runner(scene, _steady('contact', 0.04, 0.1))
  R = jnp.asarray(R)
  tilt, gammadot, b = 0.3, 0.05, 2.
  P = runner._P_of(tilt)
  F, state, _, _ = runner._evaluate(R, tilt, runner.interaction.init(R), None, {})
  report = runner._contacts_fn(R, state, None, perturbation=P)
  w, viscous, D = runner._velocities(F, report, gammadot, b)
  con = report.contacts
  carrying = np.asarray(con.mask & (report.force > 0))
  i, j = np.asarray(con.i)[carrying], np.asarray(con.j)[carrying]
  r_ij = np.asarray(con.direction * con.distance[:, None])[carrying]
  n = scene.n
  L = np.zeros((n, n))
  np.add.at(L, (i, i), 1.)
  np.add.at(L, (j, j), 1.)
  np.add.at(L, (i, j), -1.)
  np.add.at(L, (j, i), -1.)
  rhs = np.asarray(F) / b
  Er = np.zeros_like(r_ij)
  Er[:, 0] = r_ij[:, 1]  # plane xy: E r = r_y e_x
  np.add.at(rhs, i, gammadot * Er)
  np.add.at(rhs, j, -gammadot * Er)
  reference = np.linalg.lstsq(L, rhs, rcond=None)[0]
  np.testing.assert_allclose(np.asarray(w), reference, atol=1e-8 * np.abs(reference).max())
  relative = reference[i] - reference[j] - gammadot * Er
  np.testing.assert_allclose(float(D), b * np.sum(relative ** 2), rtol=1e-7)
  np.testing.assert_allclose(np.asarray(viscous), -b * relative.T @ r_ij / scene.space.volume,
                             atol=1e-8 * np.abs(viscous).max())


def _dilute():
  """27 small bubbles far apart: no contact during the run."""
  g = (np.arange(3) + 0.5) * 2.
  R = np.stack(np.meshgrid(g, g, g, indexing='ij'), -1).reshape(-1, 3)
  R = R + np.random.default_rng(0).uniform(-0.3, 0.3, R.shape)
  return Scene(R, 0.2, np.full(3, 6.), Durian())


@pytest.mark.parametrize('drag', ['mean_field', 'contact'])
def test_no_contacts_move_affinely_without_stress(drag):
  """Bubbles without contacts move with the imposed flow: after a strain of
  1.3 (remapped cells) every bubble is at r0 + gamma y0 e_x up to a lattice
  vector of the deformed cell, and the stress and dissipation are zero."""
  scene = _dilute()
  settings = flow.FlowSettings(mode='steady', rate=0.1, strain=1.3, drag=drag, dt=0.1,
                               record_every=10)
  res = flow.run(scene, settings)
  assert res.completed
  expected = scene.positions.copy()
  expected[:, 0] += 1.3 * scene.positions[:, 1]
  frac = (res.positions - expected) @ np.linalg.inv(res.cell)
  np.testing.assert_allclose(frac, np.round(frac), atol=1e-12)
  r = res.records
  assert np.all(r.contacts == 0)
  for value in (r.stress, r.dissipation, r.work, r.energy):
    assert np.all(value == 0.)


# -- two bubbles driven past each other -----------------------------------------

PAIR_BOX = 8.
PAIR_START = np.array([[4. + 1.4, 4. - 0.6, 4.], [4. - 1.4, 4. + 0.6, 4.]])
PAIR_RATE, PAIR_STRAIN = 0.1, 5.


def _pair_force(name, overlap):
  """Magnitude of the pair force at ``overlap`` (independent of the solvers)."""
  if overlap <= 0:
    return 0.
  if name == 'durian':
    return 0.5 * overlap
  return analytic.pair_force(overlap, 1., 1.)


def _pair_reference(name, drag, times):
  """SciPy's solve_ivp of the same equations in real, unwrapped coordinates."""
  def rhs(t, y):
    r = y.reshape(2, 3)
    r12 = r[1] - r[0]
    d = np.linalg.norm(r12)
    f = _pair_force(name, 2. - d)
    F1 = -f * r12 / d
    u = PAIR_RATE * np.array([[r[0, 1], 0., 0.], [r[1, 1], 0., 0.]])
    if drag == 'mean_field' or f == 0.:
      v = u + np.stack([F1, -F1])  # b = 1: v_i = u_i + F_i / b
    else:
      # b (v1 - v2) = F1 and v1 + v2 = u1 + u2 (the pair's mean moves with the flow)
      mean = 0.5 * (u[0] + u[1])
      v = np.stack([mean + 0.5 * F1, mean - 0.5 * F1])
    return v.ravel()
  sol = solve_ivp(rhs, (0., times[-1]), PAIR_START.ravel(), t_eval=times, rtol=1e-11,
                  atol=1e-12, method='DOP853', max_step=0.05)
  return sol.y.T.reshape(-1, 2, 3)


@functools.cache
def _pair_scene(name):
  return Scene(PAIR_START, 1., np.full(3, PAIR_BOX), MODELS[name])


@pytest.mark.parametrize('name', ['durian', 'morse_witten'])
@pytest.mark.parametrize('drag', ['mean_field', 'contact'])
def test_two_bubbles_sheared_past_each_other(name, drag):
  """Two bubbles brought into contact by the shear (mean field: pushed
  apart and past each other) over strain 5 (remapped cells), against
  solve_ivp: the error is the Euler step's, first order (dt and dt / 2)."""
  scene = _pair_scene(name)
  errors = []
  for dt in (0.02, 0.01):
    settings = flow.FlowSettings(mode='steady', rate=PAIR_RATE, strain=PAIR_STRAIN, drag=drag,
                                 dt=dt, record_every=int(round(0.5 / dt)), chunk=500)
    res = flow.run(scene, settings)
    assert res.completed and res.result.stop_reason is None
    # the mean-field pair touches, turns and parts; under contact drag the
    # touching pair has no relative motion but its repulsion along the line
    # of centres (the flow acts on it only through other contacts): it
    # relaxes towards touching and moves with the mean flow
    assert res.records.made[-1] == 1
    assert res.records.broken[-1] == (1 if drag == 'mean_field' else 0)
    # real positions in the deformed cells of the records
    frames = _frames_of(scene, settings)
    reference = _pair_reference(name, drag, res.records.time)
    cells = res.records.cell
    frac = np.einsum('tnk,tkl->tnl', frames - reference, np.linalg.inv(cells))
    off = np.einsum('tnk,tkl->tnl', frac - np.round(frac), cells)  # real, modulo the lattice
    errors.append(np.abs(off).max())
  print(name, drag, 'errors', errors)
  assert errors[1] < 5e-3
  assert 1.6 < errors[0] / errors[1] < 2.4


def _frames_of(scene, settings):
  """The real positions ``[m, 2, 3]`` of a run's records (a second run,
  observed)."""
  seen = {}
  flow.run(scene, settings, observers=[lambda report: seen.update(
      {f.step: f.position for f in report.frames})])
  every = settings.record_every
  last = max(seen)
  return np.stack([seen[k] for k in sorted(seen) if k % every == 0 or k == last])


# -- Lees-Edwards ---------------------------------------------------------------

@pytest.mark.parametrize('drag', ['mean_field', 'contact'])
def test_lees_edwards_boundary_is_seamless(drag):
  """A pair colliding across the sheared boundary evolves exactly as the
  same pair in the middle of the cell: the same contact throughout, the
  same stress and energy at every record through two remaps. Mean field:
  the collision pushes the upper bubble through y = L (it crosses the
  boundary); contact drag: the pair touches through the boundary, its
  relative velocity taken through the sheared image."""
  scene = _pair_scene('durian')
  settings = flow.FlowSettings(mode='steady', rate=PAIR_RATE, strain=2.5, drag=drag, dt=0.02,
                               record_every=5)
  middle = flow.run(scene, settings)
  # mean field: the upper bubble just below y = L; contact: just above (wrapped)
  top = PAIR_BOX - 0.05 if drag == 'mean_field' else PAIR_BOX + 0.05
  across_start = (PAIR_START + np.array([0., top - PAIR_START[1, 1], 0.])) % PAIR_BOX
  across = flow.run(scene, settings, across_start)
  assert across.completed and middle.completed
  y = _frames_of_start(scene, settings, across_start)[:, 1, 1]
  if drag == 'mean_field':
    assert y[0] > PAIR_BOX - 0.1 and y.min() < 0.5  # bubble 1 went through y = L
  else:
    assert np.all(y < 0.5)  # bubble 1 stays above y = 0, bubble 0 below y = L
  for key in ('shear_stress', 'energy', 'contacts', 'made', 'broken'):
    np.testing.assert_allclose(getattr(across.records, key), getattr(middle.records, key),
                               atol=1e-12)
  assert middle.records.contacts.max() == 1 and middle.records.made[-1] == 1
  assert np.sum(np.diff(middle.records.tilt) < 0) == 2  # two remaps


def test_a_remap_changes_nothing():
  """The Lees-Edwards remap (tilt 0.5 + 1e-3 -> -0.5 + 1e-3) moves the
  reference positions and leaves forces, energy and stress as they were."""
  scene = _pair_scene('durian')
  settings = flow.FlowSettings(mode='steady', rate=PAIR_RATE, strain=2.5, drag='contact',
                               dt=0.02, record_every=5)
  runner = flow.flow_runner(scene, settings)
  # a pair touching through the boundary y = L (real separation (0.9, 0.7, 0))
  R = jnp.asarray([[4., 7.6, 4.], [4.55, 0.3, 4.]])
  state = runner.interaction.init(R)
  before = runner._evaluate(R, 0.5 + 1e-3, state, None, {})
  R2, tilt2 = runner._remap(R, 0.5 + 1e-3)
  assert float(tilt2) == pytest.approx(-0.5 + 1e-3)
  assert not np.allclose(np.asarray(R2), np.asarray(R))
  after = runner._evaluate(R2, tilt2, state, None, {})
  assert float(before[2]) > 0  # in contact
  np.testing.assert_allclose(after[2], before[2], rtol=1e-13)
  np.testing.assert_allclose(after[3], before[3], atol=1e-14)
  np.testing.assert_allclose(after[0], before[0], atol=1e-14)


def _frames_of_start(scene, settings, start):
  seen = {}
  flow.run(scene, settings, start, observers=[lambda report: seen.update(
      {f.step: f.position for f in report.frames})])
  return np.stack([seen[k] for k in sorted(seen)])


# -- oscillatory shear ----------------------------------------------------------

@functools.cache
def _hcp(name='durian'):
  """A relaxed hcp crystal of 36 bubbles (triclinic cell): its bubbles are
  not centres of inversion, so a shear relaxes non-affinely; Durian's
  slowest relaxation rate is 0.46 / tau (Hessian eigenvalue / b)."""
  R, radii, box = bubbles.to_arrays(structures.hcp_crystal(0.22, (3, 3, 2)))
  scene = Scene(R, radii, box, MODELS[name])
  result = scene.equilibrate(force_tol=1e-12)
  assert result.converged
  return scene, np.asarray(result.position)


def test_slow_small_oscillation_recovers_the_static_modulus():
  """gamma0 = 1e-4 at omega = 0.01 and 0.005 (50-100 times below the
  slowest relaxation rate), 1 cycle after a quarter: G' is the quasi-static
  simple-shear modulus of the relaxed state (C66 of mechanics.moduli plus
  the pre-stress term, rheology.simple_shear_modulus), and G'' -> 0 in
  proportion to omega (the first order of the relaxation's lag)."""
  scene, R = _hcp()
  m = mechanics.moduli(scene, R)
  static = rheology.simple_shear_modulus(m.voigt, -scene.stress(R), 'xy')
  moduli = []
  for omega in (0.01, 0.005):
    settings = flow.FlowSettings(mode='oscillatory', amplitude=1e-4, frequency=omega,
                                 cycles=1.25, dt=0.4, record_every=10, chunk=2000)
    res = flow.run(scene, settings, R)
    assert res.completed
    r = res.records
    moduli.append(rheology.oscillatory_moduli(r.time, r.shear_stress, omega, 1e-4,
                                              transient_cycles=0.25))
  print("G'", [g.storage for g in moduli], "G''", [g.loss for g in moduli], 'static', static,
        'C66', m.voigt[5, 5])
  assert moduli[1].storage == pytest.approx(static, rel=1e-3)
  assert 0 < moduli[1].loss < 0.05 * static
  assert 1.8 < moduli[0].loss / moduli[1].loss < 2.2


def test_simple_shear_modulus_is_the_quasistatic_slope():
  """rheology.simple_shear_modulus against the slope of the relaxed shear
  stress under simple shear strains +-1e-5 (the pre-stress term included)."""
  scene, R = _foam()
  m = mechanics.moduli(scene, R)
  static = rheology.simple_shear_modulus(m.voigt, -scene.stress(R), 'xy')
  sides = []
  for sign in (1., -1.):
    P = np.eye(3)
    P[0, 1] = sign * 1e-5
    relaxed = scene.equilibrate(R, force_tol=1e-12, perturbation=jnp.asarray(P))
    sides.append(-scene.stress(relaxed.position, perturbation=P)[0, 1])
  slope = (sides[0] - sides[1]) / 2e-5
  assert slope == pytest.approx(static, rel=1e-5)
  assert abs(slope - m.voigt[5, 5]) > 0.1 * abs(slope)  # the pre-stress term matters here


# -- thermal noise --------------------------------------------------------------

def test_free_bubbles_diffuse():
  """Free bubbles' mean-square displacement is 6 (kT / b) t: 8 seeds x 27
  bubbles, |dr|^2 / (2 D t) a chi-square of 3 degrees of freedom, so the
  mean over 216 has relative standard deviation sqrt(2 / (3 x 216)) = 0.056;
  the test allows 4 of them."""
  scene = _dilute()
  kT, b, t = 0.01, 2., 20.
  msd = []
  for seed in range(8):
    settings = flow.FlowSettings(mode='relaxation', amplitude=0., duration=t, kT=kT, b=b,
                                 dt=0.5, seed=seed, record_every=40)
    res = flow.run(scene, settings)
    d = res.positions - scene.positions
    d -= np.round(d / 6.) * 6.
    msd.append(np.sum(d ** 2, axis=1))
  msd = np.concatenate(msd)
  expected = 6. * kT / b * t
  sigma = math.sqrt(2. / (3. * msd.size))
  print('msd', msd.mean(), 'expected', expected, 'relative sd', sigma)
  assert abs(msd.mean() / expected - 1.) < 4. * sigma
  # the seeds give different noise, one seed the same
  again = flow.run(scene, flow.FlowSettings(mode='relaxation', amplitude=0., duration=t, kT=kT,
                                            b=b, dt=0.5, seed=7, record_every=40))
  d = again.positions - scene.positions
  d -= np.round(d / 6.) * 6.
  np.testing.assert_allclose(np.sum(d ** 2, axis=1), msd[-27:], rtol=1e-12)


# -- bad input --------------------------------------------------------------------

@pytest.mark.parametrize('kwargs, words', [
    ({'mode': 'steady', 'rate': -1., 'strain': 1.}, 'flow.rate: must be >= 0'),
    ({'mode': 'steady', 'rate': float('nan'), 'strain': 1.}, 'flow.rate'),
    ({'mode': 'steady', 'rate': 0., 'strain': 1.}, 'flow.rate: a steady shear needs'),
    ({'mode': 'oscillatory', 'amplitude': 0.1, 'frequency': -1., 'cycles': 1.},
     'flow.frequency: must be >= 0'),
    ({'mode': 'oscillatory', 'amplitude': 0.1, 'frequency': float('inf'), 'cycles': 1.},
     'flow.frequency'),
    ({'mode': 'steady', 'rate': 1., 'strain': 1., 'b': -1.}, 'flow.b: must be > 0'),
    ({'mode': 'steady', 'rate': 1., 'strain': 1., 'kT': -0.1}, 'flow.kT: must be >= 0'),
    ({'mode': 'steady', 'rate': 1., 'strain': 1., 'kT': 0.1, 'drag': 'contact'}, 'flow.kT'),
    ({'mode': 'steady', 'rate': 1., 'strain': 1., 'drag': 'stokes'}, 'flow.drag'),
    ({'mode': 'steady', 'rate': 1., 'strain': 1., 'plane': 'xx'}, 'flow.plane'),
    ({'mode': 'steady', 'rate': 1., 'strain': 1., 'plane': 'xw'}, 'flow.plane'),
    ({'mode': 'steady', 'rate': 1.}, 'flow: give one run length'),
    ({'mode': 'steady', 'rate': 1., 'cycles': 2.}, 'flow.cycles: not a run length'),
    ({'mode': 'relaxation', 'amplitude': 0.1, 'strain': 1.}, 'flow.strain: not a run length'),
    ({'mode': 'steady', 'rate': 1., 'strain': 1., 'dt': 0.}, 'flow.dt: must be > 0'),
])
def test_bad_settings_are_one_line_errors(kwargs, words):
  with pytest.raises(FoamInputError) as error:
    flow.FlowSettings(**kwargs)
  assert words in str(error.value) and '\n' not in str(error.value)


def test_scenes_that_cannot_flow_are_refused_before_running():
  settings = flow.FlowSettings(mode='steady', rate=0.1, strain=1.)
  R, radii, _ = bubbles.to_arrays(structures.fcc_cluster(0.2))
  cases = [
      (Scene(R, radii), 'free space'),
      (Scene(PAIR_START, 1., np.full(3, PAIR_BOX), externals=[Wall((0., 0., 1.), 0.5)]),
       'walls'),
      (Scene(PAIR_START, 1., np.full(3, PAIR_BOX), fixed=[0]), 'fixed bubbles'),
      (Scene(PAIR_START, 1., np.full(3, 4.3)), 'box too small'),
  ]
  for scene, words in cases:
    with pytest.raises(FoamInputError) as error:
      flow.run(scene, settings)
    assert words in str(error.value) and '\n' not in str(error.value)


def test_a_time_step_the_stiffest_contact_cannot_hold_is_refused():
  """A fixed dt above the stability bound of the start is refused (one
  line, naming flow.dt and the bound); the adaptive step stays below the
  bound it reports."""
  scene, R = _foam()
  bound = flow.flow_runner(scene, _steady('mean_field', 0.04, 0.1)).start_bound(
      jnp.asarray(R), _steady('mean_field', 0.04, 0.1).traced())
  with pytest.raises(FoamInputError) as error:
    flow.run(scene, _steady('mean_field', 1.5 * bound, 0.1), R)
  assert 'flow.dt' in str(error.value) and f'{bound:.4g}' in str(error.value)
  res = _steady_run('mean_field', 0.04, 0.1)
  assert 0.04 < res.summary()['dt']['smallest_bound'] < 2.
  adaptive = flow.run(scene, _steady('mean_field', None, 0.05), R)
  r = adaptive.records
  assert np.all(r.dt[1:] <= 0.2 * r.dt_bound[1:] * (1 + 1e-12))
  assert adaptive.completed and r.strain[-1] == pytest.approx(0.05, rel=1e-12)
