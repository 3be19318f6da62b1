"""Stress tests: edge cases of the contact solve (touching, vanishing and huge
overlaps, extreme radius ratios, float32) and random configurations from
hypothesis. Whatever the input, energies, gradients and forces must be finite
and a state the model cannot describe must be flagged (``valid`` False).

Each system is jitted once per module; hypothesis reuses one compiled function
with fixed shapes.
"""
import numpy as np
import pytest
import jax
import jax.numpy as jnp
from hypothesis import HealthCheck, given, settings, strategies as st
from hypothesis.extra import numpy as hnp

from foam_md import analytic, bubbles, durian, morse_witten as mw, physics, space, structures

FREE = space.free_space()
FLAGS = ('at_limit', 'negative_curvature', 'overflow', 'edge_force')


def analysis(energy_fn, solve_fn):
  def run(R):
    e, g = jax.value_and_grad(energy_fn)(R)
    return solve_fn(R), e, g
  return jax.jit(run)


def assert_all_finite(sol, e, g):
  assert np.isfinite(float(e)), f'energy {float(e)}'
  assert np.all(np.isfinite(np.asarray(g))), 'gradient not finite'
  for name in ('force', 'bubble_energy', 'max_residual', 'residual', 'x_i', 'x_j'):
    a = np.asarray(getattr(sol, name))
    bad = ~np.isfinite(a)
    assert not bad.any(), (f'{name}: {bad.sum()} of {bad.size} entries not finite '
                           f'({np.sum(bad & np.asarray(sol.contacts.mask)) if a.ndim else 0} '
                           f'of them candidate contacts)')


def kkt_report(R, sol):
  """(KKT residual, lowest curvature, largest force) of the solved forces,
  computed in NumPy from the positions (every pair, candidate or not) and the
  physics.md formulas, independent of the solver's flags: with g = dPhi/df,
  max(|f g| for f > 0, |g| for f > 0, -g for f = 0), and the lowest
  eigenvalue of the Hessian of Phi on the carrying contacts (the sum over
  bubbles of psi''(f_c) delta_cc' + G(theta_cc'))."""
  R = np.asarray(R)
  n = len(R)
  F = force_matrix(sol, n)
  gap, f = reference_gap(R, F)        # gap = -g
  g = -gap
  carrying = f > 0
  kkt = max(np.max(np.abs(g[carrying]), initial=0.), np.max(np.abs(f * g), initial=0.),
            np.max(-g[~carrying], initial=0.))
  # Hessian of Phi on the carrying contacts: each contact gets psi'' from
  # both of its bubbles, pairs of contacts of one bubble couple through G
  i, j = np.triu_indices(n, 1)
  active = np.flatnonzero(carrying)
  H = np.zeros((len(active), len(active)))
  for b in range(n):
    own = [k for k, c in enumerate(active) if b in (i[c], j[c])]
    if not own:
      continue
    other = [j[active[k]] if i[active[k]] == b else i[active[k]] for k in own]
    u = R[other] - R[b]
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-300)
    Hb = physics.green(u @ u.T)
    fb = f[active[own]]
    np.fill_diagonal(Hb, (np.log(8 * np.pi / fb) - 11 / 6) / (4 * np.pi))
    H[np.ix_(own, own)] += Hb
  curvature = np.linalg.eigvalsh(H).min() if len(active) else np.inf
  return kkt, curvature, np.max(f, initial=0.)


def assert_valid_iff_kkt(R, sol, tol=1e-11):
  """valid <=> the forces solve the model: KKT residual <= tol, convex at
  the solution, below the convexity cap (all pairs are candidates here, so
  no overflow)."""
  kkt, curvature, f_max = kkt_report(R, sol)
  solved = kkt <= tol and curvature > 0 and f_max < physics.CONVEXITY_LIMIT * (1 - 1e-7)
  assert bool(sol.valid) == solved, (bool(sol.valid), kkt, curvature, f_max)
  return kkt, f_max


def pair_positions(d, axis=(0.6, 0., 0.8)):
  axis = np.asarray(axis)
  return jnp.asarray(np.stack([-0.5 * d * axis, 0.5 * d * axis]))


@pytest.fixture(scope='module')
def pair_run():
  return analysis(*mw.morse_witten(FREE.displacement, np.ones(2)))


# ------------------------------------------------------------- touching
def test_touching_bubbles(pair_run):
  for d in (2., 2. + 1e-12, 2. + 1e-6):
    sol, e, g = pair_run(pair_positions(d, axis=(1., 0., 0.)))
    assert_all_finite(sol, e, g)
    assert bool(sol.valid) and bool(sol.contacts.mask[0])
    assert float(sol.force[0]) == 0. and float(e) == 0.
    assert np.max(np.abs(np.asarray(g))) == 0.
  # Durian, harmonic and Hertz: zero force and a finite gradient at contact
  for alpha in (2., 2.5):
    energy = durian.durian(FREE.displacement, np.ones(2), alpha=alpha)
    e, g = jax.value_and_grad(energy)(pair_positions(2.))
    assert float(e) == 0. and np.all(np.isfinite(np.asarray(g)))
    assert np.max(np.abs(np.asarray(g))) == 0.


def test_force_vanishes_continuously(pair_run):
  # overlap -> 0+: f -> 0 along the Lambert W law (x = -delta/2 per bubble)
  deltas = np.concatenate([10. ** -np.arange(1., 15.), [0., -1e-12, -1e-3, -0.05, -0.2]])
  forces = []
  for delta in deltas:
    sol, e, g = pair_run(pair_positions(2. - delta))
    assert_all_finite(sol, e, g)
    assert bool(sol.valid), (delta, {k: bool(getattr(sol, k)) for k in FLAGS})
    f = float(sol.force[0])
    f_law = analytic.single_contact_force(-delta / 2) if delta > 0 else 0.
    # the solver guarantees |x_i + x_j + delta| <= 1e-12, i.e. |df| <~ 1e-13
    assert abs(f - f_law) <= 1e-9 * f_law + 1e-12, (delta, f, f_law)
    # the gradient is the contact force along the centre line, equal and opposite
    np.testing.assert_allclose(np.linalg.norm(np.asarray(g), axis=1), f, rtol=1e-9,
                               atol=1e-12)
    assert float(e) >= 0.
    forces.append(f)
  forces = np.array(forces)
  positive = deltas > 0
  assert np.all(np.diff(forces[positive]) <= 0)      # decreasing with the overlap
  assert forces[positive][-1] < 1e-12 and np.all(forces[~positive] == 0.)
  # where the residual tolerance is negligible the law holds to 1e-9 relative
  big = deltas >= 1e-2
  np.testing.assert_allclose(forces[big], analytic.single_contact_force(-deltas[big] / 2),
                             rtol=1e-9)


def test_nearly_coincident_bubbles(pair_run):
  for d in (0., 1e-12, 1e-9, 1e-6, 1e-3, 0.3):
    sol, e, g = pair_run(pair_positions(d))
    assert_all_finite(sol, e, g)
    assert not bool(sol.valid) and bool(sol.at_limit), d
    # independently: the cap force leaves closure far from satisfied
    kkt, _, f_max = kkt_report(pair_positions(d), sol)
    assert kkt > 0.1 and f_max == pytest.approx(physics.CONVEXITY_LIMIT, rel=1e-5), (d, kkt)
    assert 0. < float(sol.force[0]) <= physics.CONVEXITY_LIMIT


# --------------------------------------------------------- radius ratios
# one compiled system for both tests: pair (0, 1) is 1:10, pair (2, 3) is 10:1,
# bubble 4 is small (0.1); a floor at z = 0. Bubbles not in use are parked far
# above the floor and far from each other.
RATIO_RADII = np.array([1., 10., 10., 1., 0.1])
PARKED = np.array([[0., 0., 100.], [100., 0., 100.], [200., 0., 100.], [300., 0., 100.],
                   [400., 0., 100.]])


@pytest.fixture(scope='module')
def ratio_run():
  from foam_md.walls import Wall
  return analysis(*mw.morse_witten(FREE.displacement, RATIO_RADII,
                                   walls=[Wall((0., 0., 1.), 0.)]))


def ratio_positions(delta):
  # bubble 0 (R=1) left of bubble 1 (R=10); bubbles 2 (R=10), 3 (R=1) 100 away
  d = 11. - delta
  R = PARKED.copy()
  R[:4] = [[0., 0., 50.], [d, 0., 50.], [100., 0., 50.], [100. + d, 0., 50.]]
  return jnp.asarray(R)


def test_radius_ratio_ten(ratio_run):
  for delta in (1e-6, 1e-3, 0.01, 0.05, 0.2, 0.4):
    sol, e, g = ratio_run(ratio_positions(delta))
    assert_all_finite(sol, e, g)
    assert bool(sol.valid), delta
    con = sol.contacts
    m = np.asarray(con.mask)
    pairs = list(zip(np.asarray(con.i)[m], np.asarray(con.j)[m]))
    assert pairs == [(0, 1), (2, 3)]
    f = np.asarray(sol.force)[m]
    f_ref = analytic.pair_force(delta, 1., 10.)
    np.testing.assert_allclose(f, f_ref, rtol=1e-9, atol=1e-12)
    # 1:10 and 10:1 give the same state
    E = np.asarray(sol.bubble_energy)
    np.testing.assert_allclose(E[[3, 2]], E[[0, 1]], rtol=1e-9, atol=1e-20)
    # the big bubble (lower Laplace pressure) gives way more than the small one
    c = np.flatnonzero(m)[0]
    x_small, x_big = float(sol.x_i[c]), float(sol.x_j[c])
    assert x_big < x_small < 0 and abs(x_small + x_big + delta) < 1e-12
    assert abs(x_small - physics.single_contact_displacement(f_ref, 1.)) < 1e-9
    assert abs(x_big - physics.single_contact_displacement(f_ref, 10.)) < 1e-9
  # overlaps that the small bubble cannot take: flagged, still finite
  for delta in (1.5, 3., 8.):
    sol, e, g = ratio_run(ratio_positions(delta))
    assert_all_finite(sol, e, g)
    assert not bool(sol.valid) and bool(sol.at_limit), delta


def test_scale_covariance_on_a_wall(ratio_run):
  # lengths and forces scale with R, energies with R^2: a bubble of radius R
  # pressed into a wall by R * delta1 carries R * f1(delta1), f1 the unit law
  on_floor = [4, 0, 1]
  radii = RATIO_RADII[on_floor]   # 0.1, 1, 10
  for delta1 in (0.01, 0.05, 0.1, 0.15):
    R = PARKED.copy()
    R[on_floor] = [[100. * b, 0., r * (1 - delta1)] for b, r in enumerate(radii)]
    sol, e, g = ratio_run(jnp.asarray(R))
    assert_all_finite(sol, e, g)
    f1 = analytic.single_contact_force(-delta1)
    m = np.asarray(sol.contacts.mask)
    assert np.array_equal(np.asarray(sol.contacts.i)[m], [0, 1, 4])
    force = np.asarray(sol.force)[m][[2, 0, 1]]
    # (every bubble is as deformed as a unit bubble with force f1 < 0.7)
    np.testing.assert_allclose(force, radii * f1, rtol=1e-9)
    np.testing.assert_allclose(np.asarray(sol.bubble_energy)[on_floor],
                               radii ** 2 * physics.self_energy(f1),
                               rtol=1e-9)
    assert bool(sol.valid), (delta1, {k: bool(getattr(sol, k)) for k in FLAGS})


# --------------------------------------------------------------- float32
def _float32_run(displacement, radii, R):
  """Factory, trace and run with x64 switched off. x64 is on for the session
  and foam_md casts radii with dtype=float (float64 under x64), so float32
  inputs alone would be promoted to float64 and test nothing."""
  with jax.enable_x64(False):
    run = analysis(*mw.morse_witten(displacement, radii))
    sol, e, g = run(jnp.asarray(R, dtype=jnp.float32))
    assert e.dtype == jnp.float32 and g.dtype == jnp.float32
    assert sol.force.dtype == jnp.float32 and sol.x_i.dtype == jnp.float32
    return jax.tree_util.tree_map(np.asarray, (sol, e, g))


def test_float32_fcc_crystal():
  R, radii, box = bubbles.to_arrays(structures.fcc_crystal(0.2, (2, 2, 2)))
  with jax.enable_x64(False):
    displacement = space.periodic_space(box).displacement
  sol, e, g = _float32_run(displacement, radii, R)
  assert np.isfinite(float(e)) and np.all(np.isfinite(g))
  assert np.all(np.isfinite(sol.force)) and np.all(np.isfinite(sol.bubble_energy))
  assert bool(sol.valid) and float(sol.max_residual) <= 1e-5
  f_ref, e_ref, _ = analytic.fcc(0.2)
  assert abs(e_ref - 0.0157911486529) < 1e-12   # float64 value of physics.md item 4
  assert abs(float(e) / len(R) - e_ref) < 1e-4 * e_ref
  np.testing.assert_allclose(sol.bubble_energy, e_ref, rtol=1e-4)
  carrying = sol.contacts.mask & (sol.force > 0)
  assert carrying.sum() == 32 * 6
  np.testing.assert_allclose(sol.force[carrying], f_ref, rtol=1e-4)
  assert np.max(np.abs(g)) < 1e-4
  # no NaN anywhere in the returned state (float64 gives finite values here)
  assert_all_finite(sol, e, g)


def test_float32_open_candidate_contact():
  # bubbles 0-1 overlap by 0.05; bubbles 0-2 have a gap of 0.05, inside the
  # candidate margin, so that contact is a candidate with zero force
  R = np.array([[0., 0., 0.], [1.95, 0., 0.], [-2.05, 0., 0.]])
  sol, e, g = _float32_run(FREE.displacement, np.ones(3), R)
  f_ref = analytic.single_contact_force(-0.025)
  assert_all_finite(sol, e, g)
  np.testing.assert_allclose(sol.force[sol.contacts.mask], [f_ref, 0.], rtol=1e-4, atol=1e-6)
  assert bool(sol.valid), {k: bool(getattr(sol, k)) for k in ('converged',) + FLAGS}
  assert abs(float(e) - 2 * physics.self_energy(f_ref)) < 1e-4 * float(e)


# ---------------------------------------------------- random configurations
N_RANDOM = 8


@pytest.fixture(scope='module')
def random_run():
  energy_fn, solve_fn = mw.morse_witten(FREE.displacement, np.ones(N_RANDOM))
  return analysis(energy_fn, solve_fn)


def reference_gap(R, force_matrix):
  """-dPhi/df = x_i + x_j + delta for every pair, from the forces, in NumPy
  (independent of foam_md's contact bookkeeping)."""
  n = len(R)
  i, j = np.triu_indices(n, 1)
  dR = R[j] - R[i]
  d = np.linalg.norm(dR, axis=1)
  u = dR / np.where(d > 0, d, 1.)[:, None]
  f = force_matrix[i, j]
  x = np.zeros(len(i) * 2)
  for b in range(n):
    own = np.flatnonzero((i == b) | (j == b))
    v = u[own] * np.where(i[own] == b, 1., -1.)[:, None]
    G = physics.green(v @ v.T)
    np.fill_diagonal(G, 0.)
    fb = f[own]
    xb = physics.single_contact_displacement(fb) - G @ fb
    x[np.where(i[own] == b, own, own + len(i))] = xb
  return x[:len(i)] + x[len(i):] + 2. - d, f


def force_matrix(sol, n):
  con = sol.contacts
  m = np.asarray(con.mask)
  F = np.zeros((n, n))
  F[np.asarray(con.i)[m], np.asarray(con.j)[m]] = np.asarray(sol.force)[m]
  return F


CUBE = np.array([[a, b, c] for a in (0., 1.) for b in (0., 1.) for c in (0., 1.)])
ACCURATE = {'valid_with_contacts': 0, 'accurate': 0, 'examples': 0}


def _check_random(random_run, R, perm):
  sol, e, g = random_run(jnp.asarray(R))
  assert_all_finite(sol, e, g)
  force = np.asarray(sol.force)
  assert np.all(force >= 0)
  assert np.max(np.abs(np.asarray(g).sum(0))) <= 1e-9 * max(1., np.max(np.abs(g)))
  # valid exactly when the forces solve the model (NumPy, every pair)
  kkt, f_max = assert_valid_iff_kkt(R, sol)
  if bool(sol.valid):
    assert float(sol.max_residual) <= 1e-12
    assert float(e) >= 0.
    assert abs(float(e) - float(np.sum(sol.bubble_energy))) <= 1e-10 * max(float(e), 1e-12)
  # the same foam with the bubbles in another order
  perm = np.asarray(perm)
  sol_p, e_p, g_p = random_run(jnp.asarray(R[perm]))
  assert_all_finite(sol_p, e_p, g_p)
  assert bool(sol_p.valid) == bool(sol.valid)
  if bool(sol.valid):
    assert abs(float(e_p) - float(e)) <= 1e-10 * float(e) + 1e-15
    np.testing.assert_allclose(np.asarray(sol_p.bubble_energy), np.asarray(sol.bubble_energy)[perm],
                               rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(np.asarray(g_p), np.asarray(g)[perm], rtol=0,
                               atol=1e-9 * max(1., np.max(np.abs(g))))
  return sol, f_max


RANDOM_SETTINGS = dict(deadline=None, derandomize=True, database=None,
                       suppress_health_check=[HealthCheck.function_scoped_fixture,
                                              HealthCheck.too_slow])


@settings(max_examples=30, **RANDOM_SETTINGS)
@given(jitter=hnp.arrays(np.float64, (N_RANDOM, 3), elements=st.floats(-0.06, 0.06)),
       spacing=st.floats(1.86, 2.02),
       perm=st.permutations(range(N_RANDOM)))
def _accurate_configurations(random_run, jitter, spacing, perm):
  # a jittered 2x2x2 cube of bubbles in the model's accurate range
  sol, f_max = _check_random(random_run, CUBE * spacing + jitter, perm)
  ACCURATE['examples'] += 1
  if bool(sol.valid) and f_max > 0:
    ACCURATE['valid_with_contacts'] += 1
    ACCURATE['accurate'] += f_max <= 0.8


def test_random_configurations_in_the_accurate_range(random_run):
  ACCURATE.update(valid_with_contacts=0, accurate=0, examples=0)
  _accurate_configurations(random_run)
  # the strategy must reach what it is about: valid states, with contacts,
  # forces in 0 < f <= 0.8
  assert ACCURATE['examples'] >= 30 and ACCURATE['valid_with_contacts'] >= 25, ACCURATE
  assert ACCURATE['accurate'] >= 20, ACCURATE


@settings(max_examples=8, **RANDOM_SETTINGS)
@given(jitter=hnp.arrays(np.float64, (N_RANDOM, 3), elements=st.floats(-0.3, 0.3)),
       spacing=st.floats(0., 2.4),
       perm=st.permutations(range(N_RANDOM)))
def test_random_configurations_far_outside(random_run, jitter, spacing, perm):
  # from coincident to barely touching: finite, and flagged exactly when the
  # forces do not solve the model
  _check_random(random_run, CUBE * spacing + jitter, perm)
