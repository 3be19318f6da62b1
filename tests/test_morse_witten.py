"""Accuracy tests of the Morse-Witten model (foam_md.morse_witten).

References are independent of the solver: the analytic results of
``foam_md.analytic`` (Lambert W laws, crystal and capillary equations solved
with SciPy) and a dense NumPy/SciPy implementation of the convex problem
min_{f>=0} Phi(f) (``RefProblem`` below), both built on the formulas of
``foam_md.physics`` (which tests/test_physics.py checks).

Compilation dominates the run time, so every system is built and jitted once per
module (lazily, in module-scoped fixtures) and one jitted function returns the
solve, the energy and its gradient together. Sweeps over liquid fraction or
capillary spacing reuse one compiled function by passing the periodic box as a
traced keyword argument (jax-md's ``periodic_general`` with real coordinates
takes ``box=`` and rescales the minimum image accordingly).
"""
import numpy as np
import pytest
import jax
import jax.numpy as jnp
from jax_md import space as jmd_space
from scipy.optimize import brentq, minimize
from scipy.spatial.transform import Rotation

from foam_md import analytic, bubbles, external, morse_witten as mw, physics, space, structures
from foam_md.walls import Wall

PI = np.pi
FREE = space.free_space()
TOL = 1e-12   # float64 solver tolerance on |x_i + x_j + delta|


# =========================================================== NumPy reference
class RefProblem:
  """Phi(f) = sum psi + 1/2 f.K.f - f.delta over ALL bubble pairs (and walls),
  dense, with the minimum image of an orthorhombic box. Contacts are ordered as
  ``np.triu_indices(n, 1)`` followed by (bubble, wall) bubble-major."""

  def __init__(self, R, radii, box=None, walls=()):
    R, radii = np.asarray(R, float), np.asarray(radii, float)
    n = len(R)
    i, j = np.triu_indices(n, 1)
    dR = R[j] - R[i]
    if box is not None:
      dR -= box * np.round(dR / box)
    d = np.linalg.norm(dR, axis=1)
    bi, bj, dirs, delta = list(i), list(j), list(dR / d[:, None]), list(radii[i] + radii[j] - d)
    for b in range(n):
      for w, (normal, offset) in enumerate(walls):
        normal = np.asarray(normal, float) / np.linalg.norm(normal)
        bi.append(b), bj.append(-1 - w), dirs.append(-normal)
        delta.append(radii[b] - (R[b] @ normal - offset))
    self.n, self.i, self.j = n, np.array(bi), np.array(bj)
    self.dir, self.delta = np.array(dirs), np.array(delta)
    self.pair = self.j >= 0
    self.Ri = radii[self.i]
    self.Rj = np.where(self.pair, radii[np.maximum(self.j, 0)], 1.)
    m = len(self.i)
    self.K = np.zeros((m, m))
    self.members = []
    for b in range(n):
      idx = np.flatnonzero((self.i == b) | (self.j == b))
      first = self.i[idx] == b
      v = self.dir[idx] * np.where(first, 1., -1.)[:, None]
      Gb = physics.green(v @ v.T)
      np.fill_diagonal(Gb, 0.)
      self.K[np.ix_(idx, idx)] += Gb
      self.members.append((idx, first, Gb, radii[b]))

  def value(self, f):
    return (np.sum(physics.psi(f, self.Ri) + np.where(self.pair, physics.psi(f, self.Rj), 0.))
            + 0.5 * f @ self.K @ f - f @ self.delta)

  def grad(self, f):
    """dPhi/df_c = -(x_ic + x_jc + delta_c)."""
    return (physics.dpsi(f, self.Ri) + np.where(self.pair, physics.dpsi(f, self.Rj), 0.)
            + self.K @ f - self.delta)

  def hess(self, f):
    return (np.diag(physics.d2psi(f, self.Ri) + np.where(self.pair, physics.d2psi(f, self.Rj), 0.))
            + self.K)

  def solve(self):
    """L-BFGS-B with bounds f >= 0, then dense projected Newton on the support."""
    m = len(self.delta)
    res = minimize(self.value, np.maximum(self.delta, 0.), jac=self.grad, method='L-BFGS-B',
                   bounds=[(0., None)] * m,
                   options=dict(maxiter=20000, maxfun=40000, ftol=0., gtol=1e-13, maxcor=30))
    f = res.x
    for _ in range(30):
      g = self.grad(f)
      if np.max(np.abs(f - np.maximum(f - g, 0.))) < 1e-15:
        break
      free = (f > 0) | (g < 0)
      step = np.linalg.solve(self.hess(np.where(free, f, 1.))[np.ix_(free, free)], -g[free])
      t, phi0 = 1., self.value(f)
      while True:
        trial = f.copy()
        trial[free] = np.maximum(f[free] + t * step, 0.)
        if self.value(trial) <= phi0 + 1e-14 * abs(phi0) or t < 1e-10:
          break
        t *= 0.5
      f = trial
    return f

  def bubble_energy(self, f):
    """E_i of eq. 9."""
    E = np.zeros(self.n)
    for b, (idx, _, Gb, Rb) in enumerate(self.members):
      fb = f[idx]
      E[b] = np.sum(physics.self_energy(fb, Rb)) + 0.5 * fb @ Gb @ fb
    return E


# ================================================================== helpers
def assert_good(sol, tol=TOL):
  assert bool(sol.valid), flags(sol)
  assert bool(sol.converged) and float(sol.max_residual) <= tol
  assert np.all(np.isfinite(np.asarray(sol.force)))


def flags(sol):
  return {k: bool(getattr(sol, k)) for k in
          ('valid', 'converged', 'at_limit', 'negative_curvature', 'overflow', 'edge_force')}


def pair_force_matrix(sol, n):
  """Dense [n, n] upper-triangular matrix of bubble-pair forces."""
  con = sol.contacts
  m = np.asarray(con.mask) & (np.asarray(con.wall) < 0)
  F = np.zeros((n, n))
  i, j = np.asarray(con.i)[m], np.asarray(con.j)[m]
  F[np.minimum(i, j), np.maximum(i, j)] += np.asarray(sol.force)[m]
  return F


def reference_force_matrix(ref, f):
  F = np.zeros((ref.n, ref.n))
  F[ref.i[ref.pair], ref.j[ref.pair]] = f[ref.pair]
  return F


def analysis(energy_fn, solve_fn, gradient=True):
  """One jitted function: (Solution, energy, gradient); without the gradient
  the energy is the sum of the solution's bubble energies (one solve, compiles
  faster). Sweeps loop over it in Python: a vmapped solve compiles slower than
  the few calls take."""
  def run(R, **kwargs):
    if not gradient:
      sol = solve_fn(R, **kwargs)
      return sol, jnp.sum(sol.bubble_energy), None
    e, g = jax.value_and_grad(energy_fn)(R, **kwargs)
    return solve_fn(R, **kwargs), e, g
  return jax.jit(run)


def pick(tree, s):
  return jax.tree_util.tree_map(lambda a: a[s], tree)


def stack(results):
  return jax.tree_util.tree_map(lambda *a: np.stack([np.asarray(x) for x in a]), *results)


def general_periodic(box_diagonal):
  """Periodic displacement that accepts a traced ``box=`` keyword (real coordinates)."""
  displacement, _ = jmd_space.periodic_general(jnp.diag(jnp.asarray(box_diagonal, float)),
                                               fractional_coordinates=False)
  return displacement


# ============================================ single contact against a wall
# One compiled system serves the wall, buoyancy, cage and coincident-bubble
# tests: bubbles 0, 1 (R = 1) and 2 (R = 1.7) above a floor. Unused bubbles
# are parked far away, out of reach of everything.
FLOOR = Wall((0., 0., 1.), 0.)
SHARED_RADII = np.array([1.0, 1.0, 1.7])
WALL_BUBBLES = [0, 2]           # the two bubbles of the wall tests
WALL_RADII = SHARED_RADII[WALL_BUBBLES]
PARK = np.array([[50., 50., 20.], [-50., 50., 20.], [50., -50., 20.]])


@pytest.fixture(scope='module')
def shared_system():
  energy_fn, solve_fn = mw.morse_witten(FREE.displacement, SHARED_RADII, walls=[FLOOR])
  run = analysis(energy_fn, solve_fn)
  return run, lambda Rs: stack([run(R) for R in Rs])


def _floor_positions(delta):
  # bubbles 0 and 2 10 apart (no pair contact), each at height R_b - delta_b
  out = []
  for d0, d1 in delta:
    R = PARK.copy()
    R[0] = [0., 0., WALL_RADII[0] - d0]
    R[2] = [10., 0., WALL_RADII[1] - d1]
    out.append(R)
  return np.stack(out)


def test_single_wall_contact_lambert_w(shared_system):
  _, run = shared_system
  delta = np.array([[1e-4, 0.1], [1e-3, 0.06], [0.01, 0.03], [0.03, 0.01], [0.06, 1e-3],
                    [0.1, 1e-4], [-0.05, 0.02], [0., 0.05]])
  sol, energy, grad = run(jnp.asarray(_floor_positions(delta)))
  con = sol.contacts
  for s in range(len(delta)):
    wall = np.asarray(con.wall[s]) >= 0
    assert np.all(np.asarray(con.mask[s])[~wall] == False)  # noqa: E712 (no pair candidate)
    assert np.array_equal(np.asarray(con.mask[s])[wall], [True, False, True])  # 1 is parked
    assert bool(sol.valid[s]) and float(sol.max_residual[s]) <= TOL
    f = np.asarray(sol.force[s])[wall][WALL_BUBBLES]
    x_i = np.asarray(sol.x_i[s])[wall][WALL_BUBBLES]
    for b, bubble in enumerate(WALL_BUBBLES):
      x = -delta[s, b]
      R = WALL_RADII[b]
      f_law = analytic.single_contact_force(x, R) if x < 0 else 0.
      assert abs(f[b] - f_law) <= 1e-10 * f_law + 1e-13, (s, b, f[b], f_law)
      if f_law > 0:
        # the facet moved by exactly -delta, and the law holds with foam_md's own helper
        assert abs(x_i[b] - x) < 1e-12
        assert abs(float(physics.single_contact_displacement(f[b], R)) - x) < 1e-12
      e_law = physics.self_energy(f_law, R)
      assert abs(float(sol.bubble_energy[s, bubble]) - e_law) <= 1e-9 * e_law + 1e-16
      # envelope theorem: the wall pushes the bubble up with force f, nothing sideways
      np.testing.assert_allclose(-np.asarray(grad[s, bubble]), [0., 0., f_law], rtol=0,
                                 atol=1e-10 * f_law + 1e-13)
    assert float(sol.bubble_energy[s, 1]) == 0. and np.all(np.asarray(grad[s, 1]) == 0.)
    assert abs(float(energy[s]) - float(jnp.sum(sol.bubble_energy[s]))) < 1e-14


def test_buoyant_bubble_against_wall(shared_system):
  # body force (4pi/3) Bo R^3 towards the wall; equilibrium from the net force
  run, _ = shared_system
  weight = external.gravity(SHARED_RADII, 0.01, up=(0., 0., -1.))
  weight_grad = jax.jit(jax.grad(weight))

  def net_force(R, bo):
    return -(run(R)[2] + weight_grad(R, bond_number=bo))

  for bo in (0.002, 0.01, 0.03):
    for b in range(2):
      R0 = jnp.asarray(_floor_positions([[0.01, 0.01]])[0])

      def fz(h):
        bubble = WALL_BUBBLES[b]
        return float(net_force(R0.at[bubble, 2].set(h), bo)[bubble, 2])
      h = brentq(fz, WALL_RADII[b] - 0.3, WALL_RADII[b] + 0.05, xtol=1e-15, rtol=1e-15)
      f = 4 * PI / 3 * bo * WALL_RADII[b] ** 3
      x = physics.single_contact_displacement(f, WALL_RADII[b])
      assert abs((h - WALL_RADII[b]) - x) < 1e-11, (bo, b)
      assert abs(analytic.single_contact_force(h - WALL_RADII[b], WALL_RADII[b]) - f) < 1e-9 * f


# ================================================================ two plates
PLATE_H = 0.95
PLATES = [Wall((0., 0., 1.), -PLATE_H), Wall((0., 0., -1.), -PLATE_H)]
PLATE_RADII = np.array([1.0, 0.955, 0.97, 1.02, 1.05])


def two_opposite_contacts(d1, d2, R):
  """Forces of two contacts at 180 degrees on one bubble (overlaps d1, d2):
  x_self(f1) - G(180) f2 = -d1 and vice versa, with complementarity."""
  G180 = physics.green(-1.)
  big = 0 if d1 >= d2 else 1
  f_big = analytic.single_contact_force(-max(d1, d2), R) if max(d1, d2) > 0 else 0.
  # the other facet recedes by G(180) f_big; it stays open while that exceeds its overlap
  if min(d1, d2) <= G180 * f_big:
    return (f_big, 0.) if big == 0 else (0., f_big)
  # both closed: x_self(f) = x  <=>  f = single_contact_force(x); a contraction (G(180) small)
  f1 = f2 = f_big
  for _ in range(200):
    f1, f2 = (analytic.single_contact_force(G180 * f2 - d1, R),
              analytic.single_contact_force(G180 * f1 - d2, R))
  assert abs(physics.single_contact_displacement(f1, R) - G180 * f2 + d1) < 1e-15
  assert abs(physics.single_contact_displacement(f2, R) - G180 * f1 + d2) < 1e-15
  return f1, f2


def test_bubbles_between_two_plates():
  energy_fn, solve_fn = mw.morse_witten(FREE.displacement, PLATE_RADII, walls=PLATES)
  run_one = analysis(energy_fn, solve_fn)
  run = lambda Rs: stack([run_one(R) for R in Rs])
  n = len(PLATE_RADII)
  z = np.array([0., 0.002, -0.01, 0.015])
  R = np.zeros((len(z), n, 3))
  R[:, :, 0] = 10. * np.arange(n)
  R[:, :, 2] = z[:, None]
  sol, energy, grad = run(jnp.asarray(R))
  opened_with_overlap = 0
  for s in range(len(z)):
    assert_good(pick(sol, s))
    con = sol.contacts
    wall = np.asarray(con.wall[s])
    assert not np.any(np.asarray(con.mask[s])[wall < 0])
    f = np.asarray(sol.force[s])
    f_low, f_up = f[wall == 0], f[wall == 1]   # bubble-major order
    for b, Rb in enumerate(PLATE_RADII):
      d_low, d_up = Rb - (PLATE_H + z[s]), Rb - (PLATE_H - z[s])
      if z[s] == 0.:
        f_law, e_law, _ = analytic.two_plates(PLATE_H, Rb)
        assert abs(f_low[b] - f_law) < 1e-10 * f_law and abs(f_up[b] - f_law) < 1e-10 * f_law
        assert abs(float(sol.bubble_energy[s, b]) - e_law) < 1e-9 * e_law
      ref = two_opposite_contacts(d_low, d_up, Rb)
      np.testing.assert_allclose([f_low[b], f_up[b]], ref, rtol=1e-9, atol=1e-15)
      opened_with_overlap += int(min(d_low, d_up) > 0 and min(ref) == 0)
      # envelope theorem: the force on the bubble is f_low - f_up along z
      np.testing.assert_allclose(-np.asarray(grad[s, b]), [0., 0., f_low[b] - f_up[b]],
                                 rtol=0, atol=1e-11)
  # the back of a bubble recedes by G(180) f: a contact can open although the
  # sphere still overlaps the plate
  assert opened_with_overlap >= 1


def test_plates_energy_derivative_from_periodic_chain():
  # a periodic train of bubbles spaced 2h along z is the two-plate problem with
  # x = h - 1 (each bubble has two identical contacts at 180 degrees); the box
  # length is a traced argument, so dE/dh comes from jax.grad through the box
  n = 3
  displacement = general_periodic([30., 30., 6.])
  energy_fn, _ = mw.morse_witten(displacement, np.ones(n))

  def chain(h):
    R = jnp.zeros((n, 3)).at[:, 2].set(2. * h * jnp.arange(n))
    return R, jnp.diag(jnp.array([30., 30., 2. * h * n]))

  def per_bubble(h):
    R, box = chain(h)
    return energy_fn(R, box=box) / n
  run_one = jax.jit(jax.value_and_grad(per_bubble))

  h = np.array([0.999, 0.99, 0.97, 0.95, 0.92, 0.9])
  for s, hs in enumerate(h):
    e, de_dh = run_one(hs)
    f_law, e_law, de_dh_law = analytic.two_plates(hs)
    assert abs(float(e) - e_law) < 1e-10 * e_law
    assert abs(float(de_dh) - de_dh_law) < 1e-10 * f_law


# ======================================================= two bubbles in a cage
K_P = 1.0


CAGE_CENTER = np.array([0., 0., 20.])


@pytest.fixture(scope='module')
def pair_system(shared_system):
  # bubbles 0 and 1 of the shared system in a cage far above the floor
  run, _ = shared_system
  cage = external.harmonic_cage(FREE.displacement, center=CAGE_CENTER, r0=0.9, k=K_P)
  cage_grad = jax.jit(lambda R, r0: jax.grad(cage)(R, r0=r0).at[2].set(0.))
  return dict(analysis=run, total_grad=lambda R, r0: run(R)[2] + cage_grad(R, r0))


def _pair(r):
  return jnp.asarray(np.concatenate([[CAGE_CENTER - [r, 0., 0.], CAGE_CENTER + [r, 0., 0.]],
                                     PARK[2:]]))


def test_two_bubbles_in_cage(pair_system):
  grad = pair_system['total_grad']
  # physics.md item 3: the Lambert W balance solved once and rounded to 7
  # digits (our own numbers, not a published table): a regression anchor
  rounded_ref = {0.5: 0.8476162, 0.9: 0.9580289, 0.99: 0.9947104}
  for r0 in (0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99):
    # equilibrium of the foam_md energy + cage: net force on bubble 1 along x
    r = brentq(lambda r: float(grad(_pair(r), r0)[1, 0]), r0 + 1e-9, 1. - 1e-12,
               xtol=1e-15, rtol=1e-15)
    r_ref = analytic.morse_witten_cage(r0, K_P).position
    assert abs(r - r_ref) < 1e-8, (r0, r, r_ref)
    if r0 in rounded_ref:
      assert abs(r - rounded_ref[r0]) < 6e-8, (r0, r)
    # at the Lambert W positions the net force on both bubbles vanishes
    g = np.asarray(grad(_pair(r_ref), r0))
    assert np.max(np.abs(g)) < 1e-11, (r0, np.max(np.abs(g)))   # solver tol 1e-12
    sol, _, _ = pair_system['analysis'](_pair(r))
    assert_good(sol)
    m = np.asarray(sol.contacts.mask)
    assert m[0] and m.sum() == 1    # the (0, 1) contact only
    assert abs(float(sol.force[0]) - 2 * K_P * (r - r0)) < 1e-9
    # each facet moves by half the overlap (identical surroundings)
    assert abs(float(sol.x_i[0]) - (r - 1)) < 1e-12 and abs(float(sol.x_j[0]) - (r - 1)) < 1e-12


def test_coincident_bubbles_are_finite_and_flagged(pair_system):
  for centre in (CAGE_CENTER, [0.3, -0.2, 5.]):
    R = np.concatenate([[centre, centre], PARK[2:]])
    sol, e, g = pair_system['analysis'](jnp.asarray(R))
    assert np.isfinite(float(e)) and np.all(np.isfinite(np.asarray(g)))
    assert np.all(np.isfinite(np.asarray(sol.force)))
    assert np.all(np.isfinite(np.asarray(sol.bubble_energy)))
    assert not bool(sol.valid) and bool(sol.at_limit)


# ============================================================== fcc crystals
@pytest.fixture(scope='module')
def fcc_sweep():
  """fcc 2x2x2 (32 bubbles, all pairs) with the box as a traced argument."""
  atoms = structures.fcc_crystal(0.2, (2, 2, 2))
  R, radii, box = bubbles.to_arrays(atoms)
  frac = jnp.asarray(R @ np.linalg.inv(box))
  energy_fn, solve_fn = mw.morse_witten(general_periodic(np.diag(box)), radii)

  @jax.jit
  def run(side):
    box = jnp.diag(side)
    # dilate by s and displace by u: dU/ds gives the pressure, dU/du the forces
    energy_of = lambda s, u: energy_fn(frac @ (s * box) + u, box=s * box)
    e, (de_ds, g) = jax.value_and_grad(energy_of, argnums=(0, 1))(1., jnp.zeros(frac.shape))
    return solve_fn(frac @ box, box=box), e, de_ds, g

  def at(phi):
    side = np.sqrt(2) * 2 * structures.nn_distance(phi) * np.ones(3)
    return run(jnp.asarray(side)) + (np.prod(side),)
  return at


@pytest.mark.parametrize('phi', [0.24, 0.21, 0.2, 0.19, 0.17])
def test_fcc_energy_and_pressure(fcc_sweep, phi):
  sol, e, de_ds, g, volume = fcc_sweep(phi)
  assert_good(sol)
  f_ref, e_ref, p_ref = analytic.fcc(phi)
  if phi == 0.2:   # physics.md item 4, and the hand-checked float64 values
    assert abs(f_ref - 0.1297936) < 5e-8 and abs(e_ref - 0.0157911) < 5e-8
    assert abs(f_ref - 0.12979359060999) < 1e-13 and abs(e_ref - 0.0157911486529) < 1e-13
  con = sol.contacts
  force = np.asarray(sol.force)
  carrying = np.asarray(con.mask) & (force > 0)
  assert carrying.sum() == 32 * 6   # half of them through the periodic boundary
  np.testing.assert_allclose(force[carrying], f_ref, rtol=1e-9)
  np.testing.assert_allclose(np.asarray(sol.bubble_energy), e_ref, rtol=1e-9)
  assert abs(float(e) / 32 - e_ref) < 1e-9 * e_ref
  # virial sum_c f_c d_c / 3V and the thermodynamic -dU/dV (affine dilation)
  virial = np.sum(force * np.asarray(con.distance)) / (3 * volume)
  assert abs(virial - p_ref) < 1e-9 * p_ref
  assert abs(-float(de_ds) / (3 * volume) - p_ref) < 1e-9 * p_ref
  assert np.max(np.abs(np.asarray(g))) < 1e-12


def test_fcc_surface_evolver_comparison(fcc_sweep):
  # Surface Evolver fcc pressures, Hoehler & Cohen-Addad 2017 (Soft Matter 13,
  # 1371), table 2: gas fraction 0.79 -> 0.07, 0.81 -> 0.13, 0.83 -> 0.20
  # (two digits). physics.md states the deviation: Morse-Witten gives 0.0721,
  # 0.1260, 0.2079, i.e. within 4 % of Surface Evolver at these forces.
  evolver = {0.21: 0.07, 0.19: 0.13, 0.17: 0.20}
  # physics.md's Morse-Witten column: this model's own solves, rounded to 4 digits
  ours_rounded = {0.21: 0.0721, 0.19: 0.1260, 0.17: 0.2079}
  for phi, p_se in evolver.items():
    sol, _, de_ds, _, volume = fcc_sweep(phi)
    assert_good(sol)
    p = -float(de_ds) / (3 * volume)
    assert abs(p / p_se - 1) < 0.04, (1 - phi, p, p_se)
    # and the stated deviation is what the model gives (as rounded in physics.md)
    assert abs(p - ours_rounded[phi]) < 5e-5, (phi, p)
    assert abs(p - analytic.fcc(phi).pressure) < 1e-9 * p


def test_fcc_validity_limit(fcc_sweep):
  for phi in (0.16, 0.155):
    sol, *_ = fcc_sweep(phi)
    assert_good(sol)
    assert abs(float(np.max(sol.force)) - analytic.fcc(phi).force) < 1e-9
  for phi in (0.15, 0.14, 0.1):
    sol, e, de_ds, g, _ = fcc_sweep(phi)
    assert not bool(sol.valid), phi
    assert bool(sol.at_limit | sol.negative_curvature | ~sol.converged)
    for a in (e, de_ds, g, sol.force, sol.bubble_energy, sol.x_i, sol.x_j, sol.residual):
      assert np.all(np.isfinite(np.asarray(a))), phi


def test_hcp_differs_from_fcc():
  # same 12 neighbours at the same distance, different angles: not pairwise
  phi = 0.2
  atoms = structures.hcp_crystal(phi, (3, 3, 2))
  R, radii, box = bubbles.to_arrays(atoms)
  periodic = space.periodic_space(box)
  assert np.min(periodic.perpendicular_widths()) / 2 > 2.1
  energy_fn, solve_fn = mw.morse_witten(periodic.displacement, radii)
  sol, e, _ = analysis(energy_fn, solve_fn, gradient=False)(jnp.asarray(R))
  assert_good(sol)
  # reference: two kinds of contact (6 in the basal plane, 6 out of it), whose
  # forces solve all 12 contact equations of a bubble
  ref = analytic.hcp(phi)
  inplane = np.abs(ref.directions[:, 2]) < 1e-9
  assert inplane.sum() == 6
  coupling = physics.green(ref.directions @ ref.directions.T)
  np.fill_diagonal(coupling, 0.)
  np.testing.assert_allclose(physics.single_contact_displacement(ref.force) - coupling @ ref.force,
                             structures.nn_distance(phi) / 2 - 1, rtol=0, atol=1e-15)
  f_in, f_out = ref.force[inplane][0], ref.force[~inplane][0]
  e_ref = ref.energy
  np.testing.assert_allclose(np.asarray(sol.bubble_energy), e_ref, rtol=1e-9)
  assert abs(float(e) / len(R) - e_ref) < 1e-9 * e_ref
  # each bubble pair's contact is in-plane or not: compare both kinds of force
  con = sol.contacts
  force = np.asarray(sol.force)
  carrying = np.asarray(con.mask) & (force > 0)
  assert carrying.sum() == len(R) * 6
  basal = np.abs(np.asarray(con.direction)[:, 2]) < 1e-9
  np.testing.assert_allclose(force[carrying & basal], f_in, rtol=1e-9)
  np.testing.assert_allclose(force[carrying & ~basal], f_out, rtol=1e-9)
  # hcp is measurably different from fcc at the same spacing
  e_fcc = analytic.fcc(phi).energy
  assert (e_fcc - e_ref) / e_fcc > 1e-3


# ========================================================= square capillary
X_WALL = -0.05
CAPILLARY = [Wall((1., 0., 0.), -(1 + X_WALL)), Wall((-1., 0., 0.), -(1 + X_WALL)),
             Wall((0., 1., 0.), -(1 + X_WALL)), Wall((0., -1., 0.), -(1 + X_WALL))]


@pytest.fixture(scope='module')
def capillary():
  n = 4
  energy_fn, solve_fn = mw.morse_witten(general_periodic([30., 30., 8.]), np.ones(n),
                                        walls=CAPILLARY)

  def train(x_a):
    L = 2 * (1 + x_a)
    R = jnp.zeros((n, 3)).at[:, 2].set(L * jnp.arange(n))
    return R, jnp.diag(jnp.array([30., 30., n * L]))

  @jax.jit
  def run(x_a, f_init):
    R, box = train(x_a)
    return solve_fn(R, f_init=f_init, box=box)
  return run


def _capillary_forces(sol):
  con = sol.contacts
  m, wall = np.asarray(con.mask), np.asarray(con.wall) >= 0
  force = np.asarray(sol.force)
  return force[m & wall], force[m & ~wall]


def test_square_capillary(capillary):
  run = capillary
  zeros = jnp.zeros(6 + 16)
  # physics.md item 6: this model's solves rounded to 5 digits (the geometry is
  # Ginot et al. 2019's; these are not their numbers): a regression anchor
  rounded_ref = {-0.02: (0.19326, 0.11920), 0.01: (0.16293, 0.02970)}
  for x_a in (-0.02, 0.01):
    sol = run(x_a, zeros)
    assert_good(sol)
    f_wall, f_axial = _capillary_forces(sol)
    assert len(f_wall) == 16 and len(f_axial) == 4   # 4 pairs along the periodic train
    np.testing.assert_allclose(f_wall, rounded_ref[x_a][0], rtol=0, atol=5e-6)
    np.testing.assert_allclose(f_axial, rounded_ref[x_a][1], rtol=0, atol=5e-6)
    fw, fa, _ = analytic.square_capillary(x_a)
    np.testing.assert_allclose(f_wall, fw, rtol=1e-9)
    np.testing.assert_allclose(f_axial, fa, rtol=1e-9)
  # x_a = +0.01: the spheres do not touch, yet the axial contact carries force
  sol = run(0.01, zeros)
  assert np.all(np.asarray(sol.contacts.overlap)[np.asarray(sol.contacts.wall) < 0][
      np.asarray(sol.contacts.mask)[np.asarray(sol.contacts.wall) < 0]] < 0)


def test_capillary_contacts_open_and_close(capillary):
  run = capillary
  x_close = analytic.square_capillary(0.).closing_spacing
  assert 0.024 < x_close < 0.025
  sweep = [-0.02, 0., 0.01, 0.02, x_close - 1e-4, x_close + 1e-4, 0.03, 0.045]
  cold = {}
  for x_a in sweep:
    sol = run(x_a, jnp.zeros(22))
    assert_good(sol)
    fw, fa, _ = analytic.square_capillary(x_a)
    f_wall, f_axial = _capillary_forces(sol)
    np.testing.assert_allclose(f_wall, fw, rtol=1e-9)
    np.testing.assert_allclose(f_axial, fa, rtol=1e-9, atol=1e-14)
    assert (f_axial > 0).all() == (x_a < x_close)
    # complementarity: an open contact has a non-negative gap
    con = sol.contacts
    m = np.asarray(con.mask)
    gap = -(np.asarray(sol.x_i) + np.asarray(sol.x_j) + np.asarray(con.overlap))
    force = np.asarray(sol.force)
    assert np.all(gap[m & (force == 0)] >= -1e-12)
    assert np.all(np.abs(gap[m & (force > 0)]) <= 1e-12)
    if x_a > x_close:
      assert np.all(gap[m & (np.asarray(con.wall) < 0)] > 0)
    cold[x_a] = np.asarray(sol.force)
  # warm starts from a state where the axial contacts are open (closed) reach
  # the same forces when they must close (open)
  for x_from, x_to in ((0.045, -0.02), (-0.02, 0.045), (0.03, 0.01), (0.01, 0.03)):
    warm = run(x_to, jnp.asarray(cold[x_from]))
    assert_good(warm)
    np.testing.assert_allclose(np.asarray(warm.force), cold[x_to], rtol=0, atol=1e-10)


@pytest.mark.parametrize('margin', [None, 0.1])
def test_contact_beyond_candidate_margin_is_not_silently_dropped(margin):
  # Walls at x_w = -0.10 (f_wall ~ 0.4, inside the model's accurate range) bulge
  # each bubble's axial facets out by f_wall / 2pi ~ 0.064, so the axial
  # contacts stay closed up to x_a = 0.0637. With margin 0.1 (gap < 0.1) the
  # candidates end at x_a = 0.05: beyond it the solve must flag the state
  # (edge_force), not return a wrong state as valid. With the default margin
  # (0.2, candidates up to x_a = 0.1) the contact is a candidate throughout
  # and every state is valid and right.
  x_w = -0.10
  walls = [Wall((1., 0., 0.), -(1 + x_w)), Wall((-1., 0., 0.), -(1 + x_w)),
           Wall((0., 1., 0.), -(1 + x_w)), Wall((0., -1., 0.), -(1 + x_w))]
  n = 4
  kw = {} if margin is None else {'margin': margin}
  _, solve_fn = mw.morse_witten(general_periodic([30., 30., 8.]), np.ones(n), walls=walls, **kw)

  @jax.jit
  def run(x_a):
    L = 2 * (1 + x_a)
    R = jnp.zeros((n, 3)).at[:, 2].set(L * jnp.arange(n))
    return solve_fn(R, box=jnp.diag(jnp.array([30., 30., n * L])))

  x_close = analytic.square_capillary(0., x_w).closing_spacing
  assert 0.063 < x_close < 0.064
  # controls: well inside the margin, and open beyond the closing spacing
  assert bool(run(0.03).valid) and bool(run(0.065).valid)
  flagged = []
  for x_a in (0.03, 0.044, 0.051, 0.055, 0.06, 0.065):
    sol = run(x_a)
    fw, fa, _ = analytic.square_capillary(x_a, x_w)
    f_wall, f_axial = _capillary_forces(sol)
    beyond = margin is not None and 0.05 < x_a < x_close
    if beyond:
      # the closed axial contact is not a candidate: flagged, by edge_force
      assert not bool(sol.valid) and bool(sol.edge_force), x_a
      assert bool(sol.converged) and not bool(sol.at_limit)
      flagged.append(x_a)
      continue
    assert bool(sol.valid), (margin, x_a)
    assert float(sol.max_residual) <= TOL
    np.testing.assert_allclose(f_wall, fw, rtol=1e-9)
    if fa > 0:
      assert len(f_axial) == n
      np.testing.assert_allclose(f_axial, fa, rtol=1e-9)
    else:
      assert np.all(f_axial == 0)
  assert flagged == ([] if margin is None else [0.051, 0.055, 0.06])


# =========================================== random clusters vs dense SciPy
N_CLUSTER = 16


def lognormal_radii(n, seed, polydispersity=0.2):
  rng = np.random.default_rng(seed)
  sigma = np.sqrt(np.log1p(polydispersity ** 2))
  radii = rng.lognormal(-0.5 * sigma ** 2, sigma, n)
  return radii / radii.mean()


def durian_relax(R, radii, box=None, squeeze=0., cage_radius=None):
  """Harmonic soft-sphere relaxation in NumPy (optionally in a cage), so that
  random configurations have moderate overlaps."""
  n = len(R)
  i, j = np.triu_indices(n, 1)

  def energy(x):
    R = x.reshape(n, 3)
    dR = R[j] - R[i]
    if box is not None:
      dR -= box * np.round(dR / box)
    d = np.linalg.norm(dR, axis=1)
    overlap = np.maximum(radii[i] + radii[j] - d, 0)
    gd = -0.5 * overlap[:, None] * dR / d[:, None]
    g = np.zeros_like(R)
    np.add.at(g, j, gd)
    np.add.at(g, i, -gd)
    e = 0.25 * np.sum(overlap ** 2)
    if squeeze:
      r = np.linalg.norm(R, axis=1)
      out = np.maximum(r + radii - cage_radius, 0)
      e += squeeze * np.sum(out ** 2)
      g += 2 * squeeze * out[:, None] * R / r[:, None]
    return e, g.ravel()
  res = minimize(energy, R.ravel(), jac=True, method='L-BFGS-B',
                 options=dict(maxiter=10000, gtol=1e-10))
  return res.x.reshape(n, 3)


CLUSTER_RADII = lognormal_radii(N_CLUSTER, 100)


def compressed_cluster(seed):
  rng = np.random.default_rng(seed)
  cage_radius = (np.sum(CLUSTER_RADII ** 3) / 0.64) ** (1 / 3)
  return durian_relax(rng.normal(size=(N_CLUSTER, 3)) * 1.5, CLUSTER_RADII, squeeze=0.3,
                      cage_radius=cage_radius)


@pytest.fixture(scope='module')
def cluster_system():
  energy_fn, solve_fn = mw.morse_witten(FREE.displacement, CLUSTER_RADII)
  return dict(analysis=analysis(energy_fn, solve_fn),
              configs={s: compressed_cluster(s) for s in (0, 3, 4)})


def compare_with_reference(sol, e, ref, n):
  f_ref = ref.solve()
  # the reference solution is itself a KKT point to round-off
  g_ref = ref.grad(f_ref)
  assert np.max(np.abs(f_ref - np.maximum(f_ref - g_ref, 0))) < 1e-13
  np.testing.assert_allclose(pair_force_matrix(sol, n), reference_force_matrix(ref, f_ref),
                             rtol=0, atol=1e-8)
  np.testing.assert_allclose(np.asarray(sol.bubble_energy), ref.bubble_energy(f_ref),
                             rtol=0, atol=1e-10)
  assert abs(float(e) + ref.value(f_ref)) < 1e-10 * abs(ref.value(f_ref))
  assert abs(float(e) - np.sum(ref.bubble_energy(f_ref))) < 1e-10 * float(e)
  # foam_md's forces put into the reference's equations: residual and
  # complementarity (open contacts have x_i + x_j + delta <= 0)
  F = pair_force_matrix(sol, n)
  f_md = F[ref.i, ref.j]
  g_md = ref.grad(f_md)
  assert np.max(np.abs(g_md[f_md > 0])) < 1e-11
  assert np.min(g_md[f_md == 0]) > -1e-11
  # foam_md's own displacements agree with the reference ones
  con = sol.contacts
  m = np.asarray(con.mask) & (np.asarray(sol.force) > 0)
  gap = np.asarray(sol.x_i) + np.asarray(sol.x_j) + np.asarray(con.overlap)
  assert np.max(np.abs(gap[m])) <= 1e-12
  return f_ref


@pytest.mark.parametrize('seed', [0, 3, 4])
def test_random_cluster_against_dense_scipy_solve(cluster_system, seed):
  R = cluster_system['configs'][seed]
  sol, e, g = cluster_system['analysis'](jnp.asarray(R))
  assert_good(sol)
  ref = RefProblem(R, CLUSTER_RADII)
  f_ref = compare_with_reference(sol, e, ref, N_CLUSTER)
  assert np.sum(f_ref > 0) >= 35 and f_ref.max() > 0.3
  if seed == 3:
    # non-pairwise signature: a pair whose spheres do not overlap carries force
    assert np.any((ref.delta < 0) & (f_ref > 1e-6))


def test_random_periodic_packing_against_dense_scipy_solve():
  # a relaxed polydisperse packing, solved on the neighbour-list path
  atoms = structures.random_packing(32, 0.25, polydispersity=0.2, seed=0)
  R, radii, box = bubbles.to_arrays(atoms)
  side = np.diag(box)
  R = np.mod(durian_relax(R, radii, box=side), side)
  # minimum image exact for every candidate pair
  assert 2 * radii.max() * 1.05 < side.min() / 2
  periodic = space.periodic_space(box)
  neighbor_fn, energy_fn, solve_fn = mw.morse_witten_neighbor_list(
      periodic.displacement, periodic.side, radii, disable_cell_list=True)
  nbr = neighbor_fn.allocate(jnp.asarray(R))
  sol, e, g = analysis(energy_fn, solve_fn)(jnp.asarray(R), neighbor=nbr)
  assert_good(sol)
  ref = RefProblem(R, radii, box=side)
  f_ref = compare_with_reference(sol, e, ref, len(R))
  assert np.sum(f_ref > 0) > 100
  assert np.max(np.abs(np.asarray(g).sum(0))) < 1e-12


def test_energy_gradient_against_finite_differences(cluster_system):
  R = cluster_system['configs'][3]
  _, e, g = cluster_system['analysis'](jnp.asarray(R))
  g = np.asarray(g)
  h = 1e-5
  m = R.size
  steps = (h * np.eye(m)).reshape(m, *R.shape)
  # (the compiled analysis function is reused: more calls, one compilation less)
  energy = lambda R: float(cluster_system['analysis'](jnp.asarray(R))[1])
  plus = np.array([energy(R + step) for step in steps])
  minus = np.array([energy(R - step) for step in steps])
  fd = ((plus - minus) / (2 * h)).reshape(R.shape)
  scale = np.max(np.abs(g))
  assert scale > 0.1
  np.testing.assert_allclose(g, fd, rtol=0, atol=1e-6 * scale)


def test_free_cluster_total_force_and_torque_vanish(cluster_system):
  for seed, R in cluster_system['configs'].items():
    _, _, g = cluster_system['analysis'](jnp.asarray(R))
    g = np.asarray(g)
    assert np.max(np.abs(g)) > 0.1
    assert np.max(np.abs(g.sum(0))) < 1e-12, seed
    assert np.max(np.abs(np.cross(R, g).sum(0))) < 1e-12, seed


def test_rotation_invariance(cluster_system):
  R = cluster_system['configs'][0]
  sol, e, g = cluster_system['analysis'](jnp.asarray(R))
  Q = Rotation.random(rng=np.random.default_rng(5)).as_matrix()
  shift = np.array([3., -1., 2.])
  sol_r, e_r, g_r = cluster_system['analysis'](jnp.asarray(R @ Q.T + shift))
  assert_good(sol_r)
  assert abs(float(e_r) - float(e)) < 1e-12 * float(e)
  np.testing.assert_allclose(np.asarray(g_r), np.asarray(g) @ Q.T, rtol=0, atol=1e-12)
  np.testing.assert_allclose(np.asarray(sol_r.bubble_energy), np.asarray(sol.bubble_energy),
                             rtol=0, atol=1e-13)
  np.testing.assert_allclose(pair_force_matrix(sol_r, N_CLUSTER), pair_force_matrix(sol, N_CLUSTER),
                             rtol=0, atol=1e-11)


def test_permutation_invariance(cluster_system):
  R = cluster_system['configs'][4]
  sol, e, g = cluster_system['analysis'](jnp.asarray(R))
  perm = np.random.default_rng(2).permutation(N_CLUSTER)
  energy_fn, solve_fn = mw.morse_witten(FREE.displacement, CLUSTER_RADII[perm])
  sol_p, e_p, g_p = analysis(energy_fn, solve_fn)(jnp.asarray(R[perm]))
  assert_good(sol_p)
  assert abs(float(e_p) - float(e)) < 1e-12 * float(e)
  np.testing.assert_allclose(np.asarray(sol_p.bubble_energy), np.asarray(sol.bubble_energy)[perm],
                             rtol=0, atol=1e-13)
  np.testing.assert_allclose(np.asarray(g_p), np.asarray(g)[perm], rtol=0, atol=1e-12)
  F = pair_force_matrix(sol, N_CLUSTER)
  F = F + F.T
  F_p = pair_force_matrix(sol_p, N_CLUSTER)
  np.testing.assert_allclose(F_p + F_p.T, F[np.ix_(perm, perm)], rtol=0, atol=1e-11)


# ================================================================ overflow
def test_more_candidates_than_slots_is_flagged():
  atoms = structures.fcc_cluster(0.2)   # centre bubble with 12 neighbours
  R = atoms.positions
  energy_fn, solve_fn = mw.morse_witten(FREE.displacement, np.ones(len(R)), max_contacts=6)
  run = analysis(energy_fn, solve_fn, gradient=False)
  sol, e, _ = run(jnp.asarray(R))
  assert bool(sol.overflow) and not bool(sol.valid)
  assert np.isfinite(float(e)) and np.all(np.isfinite(np.asarray(sol.force)))
  # control: without the centre, each shell bubble has 4 neighbours, which fit
  R_shell = R.copy()
  R_shell[0] = [50., 0., 0.]
  sol, e, _ = run(jnp.asarray(R_shell))
  assert not bool(sol.overflow)
  assert_good(sol)
  ref = RefProblem(R_shell, np.ones(len(R)))
  np.testing.assert_allclose(pair_force_matrix(sol, len(R)),
                             reference_force_matrix(ref, ref.solve()), rtol=0, atol=1e-8)
