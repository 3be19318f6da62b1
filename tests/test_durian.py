"""Accuracy tests of the Durian model (foam_md.durian) against analytic results.

Every energy function is built and jitted once per module (JAX compilation
dominates the run time); parameter sweeps go through ``jax.vmap``.
"""
import numpy as np
import jax
import jax.numpy as jnp
from scipy.optimize import minimize_scalar

from foam_md import analytic, bubbles, durian, external, space, structures
from foam_md.walls import Wall

K_D = 0.5   # default Durian spring constant gamma / 2
K_P = 1.0   # cage stiffness of physics.md result 3
FREE = space.free_space()


def random_cluster(n, seed, polydispersity=0.2, spread=1.1):
  """Polydisperse free-space cluster with many (moderate) overlaps."""
  rng = np.random.default_rng(seed)
  radii = rng.uniform(1 - polydispersity, 1 + polydispersity, n)
  positions = rng.uniform(-spread, spread, (n, 3)) * n ** (1 / 3)
  return positions, radii


def numpy_pair_forces(positions, radii, k, alpha, box=None):
  """Independent reference: F_i = sum_j k delta_ij^(alpha-1) (r_i - r_j)/|r_i - r_j|."""
  n = len(positions)
  forces = np.zeros_like(positions)
  energy = 0.
  for a in range(n):
    for b in range(a + 1, n):
      dR = positions[a] - positions[b]
      if box is not None:
        dR -= box * np.round(dR / box)
      d = np.linalg.norm(dR)
      delta = radii[a] + radii[b] - d
      if delta > 0:
        energy += k / alpha * delta ** alpha
        f = k * delta ** (alpha - 1) * dR / d
        forces[a] += f
        forces[b] -= f
  return energy, forces


# ---------------------------------------------------------------- two bubbles
PAIR_ENERGY = durian.durian(FREE.displacement, np.ones(2), k=K_D)
CAGE = external.harmonic_cage(FREE.displacement, r0=0.9, k=K_P)


def _pair_positions(r):
  zero = jnp.zeros_like(r)
  return jnp.array([[-r, zero, zero], [r, zero, zero]])


def _cage_total(R, r0):
  return PAIR_ENERGY(R) + CAGE(R, r0=r0)


_cage_grad = jax.jit(jax.vmap(jax.grad(_cage_total), in_axes=(0, 0)))
_cage_energy_1d = jax.jit(lambda r, r0: _cage_total(_pair_positions(r), r0))


@jax.jit
@jax.vmap
def _cage_newton(r0):
  # Newton on the 1D net force (the energy is piecewise quadratic in r)
  d_e = jax.grad(lambda r: _cage_total(_pair_positions(r), r0))
  dd_e = jax.grad(d_e)
  r = 0.5 * (r0 + 1.)
  for _ in range(5):
    r = r - d_e(r) / dd_e(r)
  return r


R0_SWEEP = np.array([0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99])


def test_two_bubble_cage_equilibrium_analytic():
  r_newton = np.asarray(_cage_newton(jnp.asarray(R0_SWEEP)))
  cage = analytic.durian_cage(R0_SWEEP, K_P, K_D)
  r_exact = cage.position
  # physics.md item 3, written out here: r* = (k_p r0 + k_D)/(k_p + k_D)
  np.testing.assert_allclose(r_exact, (K_P * R0_SWEEP + K_D) / (K_P + K_D), rtol=0, atol=1e-15)
  assert (K_P, K_D) == (1., 0.5) and abs(r_exact[R0_SWEEP == 0.7][0] - 0.8) < 1e-15   # 0.7 -> 0.8
  np.testing.assert_allclose(r_newton, r_exact, rtol=0, atol=1e-12)
  # an independent minimiser (Brent, no derivatives) on the same 1D energy
  for r0, r_ref in zip(R0_SWEEP, r_exact):
    res = minimize_scalar(lambda r: float(_cage_energy_1d(r, r0)), bounds=(r0, 1.),
                          method='bounded', options={'xatol': 1e-12})
    assert abs(res.x - r_ref) < 1e-7
  # at the analytic positions the full 6-component gradient vanishes
  R = jax.vmap(_pair_positions)(jnp.asarray(r_exact))
  grad = np.asarray(_cage_grad(R, jnp.asarray(R0_SWEEP)))
  assert np.max(np.abs(grad)) < 1e-12
  # overlap energy (4/9)(1 - r0)^2 and contact force k_D delta = 2 k_p (r - r0)
  overlap_energy = np.asarray(jax.vmap(PAIR_ENERGY)(R))
  np.testing.assert_allclose(overlap_energy, cage.energy, rtol=1e-12, atol=1e-15)
  force = np.asarray(durian.contact_force(2. - 2. * r_exact, K_D))
  np.testing.assert_allclose(force, 2 * K_P * (r_exact - R0_SWEEP), rtol=1e-12)
  # and the pair force alone is k_D delta along the centre line, outwards
  pair_grad = np.asarray(jax.vmap(jax.grad(PAIR_ENERGY))(R))
  np.testing.assert_allclose(-pair_grad[:, 1, 0], force, rtol=1e-12)
  np.testing.assert_allclose(-pair_grad[:, 0, 0], -force, rtol=1e-12)
  assert np.max(np.abs(pair_grad[:, :, 1:])) == 0.


# -------------------------------------------------------- polydisperse cluster
CLUSTER_R, CLUSTER_RADII = random_cluster(10, seed=3)
CLUSTER_ENERGY = durian.durian(FREE.displacement, CLUSTER_RADII, k=0.7)
_cluster_value_and_grad = jax.jit(jax.value_and_grad(CLUSTER_ENERGY))
_cluster_energies = jax.jit(jax.vmap(CLUSTER_ENERGY))


def test_cluster_has_overlaps():
  e_ref, _ = numpy_pair_forces(CLUSTER_R, CLUSTER_RADII, 0.7, 2.)
  i, j = np.triu_indices(len(CLUSTER_R), 1)
  overlap = CLUSTER_RADII[i] + CLUSTER_RADII[j] - np.linalg.norm(
      CLUSTER_R[i] - CLUSTER_R[j], axis=1)
  assert np.sum(overlap > 0) >= 8 and e_ref > 0


def test_forces_match_pairwise_reference_and_finite_differences():
  e, g = _cluster_value_and_grad(jnp.asarray(CLUSTER_R))
  e_ref, f_ref = numpy_pair_forces(CLUSTER_R, CLUSTER_RADII, 0.7, 2.)
  assert abs(float(e) - e_ref) < 1e-12 * e_ref
  np.testing.assert_allclose(-np.asarray(g), f_ref, rtol=0, atol=1e-12)
  # central differences of the energy in every coordinate
  h = 1e-6
  n = CLUSTER_R.size
  steps = (h * np.eye(n)).reshape(n, *CLUSTER_R.shape)
  plus = np.asarray(_cluster_energies(jnp.asarray(CLUSTER_R + steps)))
  minus = np.asarray(_cluster_energies(jnp.asarray(CLUSTER_R - steps)))
  fd = ((plus - minus) / (2 * h)).reshape(CLUSTER_R.shape)
  np.testing.assert_allclose(np.asarray(g), fd, rtol=0, atol=1e-8 * np.max(np.abs(fd)))
  # no external terms: forces sum to zero and the torque vanishes
  assert np.max(np.abs(np.sum(g, axis=0))) < 1e-13
  assert np.max(np.abs(np.sum(np.cross(CLUSTER_R, -np.asarray(g)), axis=0))) < 1e-12


# ---------------------------------------------------------------- walls
WALL_RADII = np.array([1.0, 1.3])
WALL = Wall((1., 2., -2.), 0.4)   # normal (1, 2, -2)/3, plane n.x = 0.4
WALL_ENERGY = durian.durian(FREE.displacement, WALL_RADII, k=K_D, walls=[WALL])
WALL_N = np.array([1., 2., -2.]) / 3.


@jax.jit
@jax.vmap
def _wall_sweep(s):
  # two bubbles far apart along the wall (t orthogonal to n), both at distance s
  t = jnp.array([2., -1., 0.]) / jnp.sqrt(5.)
  R = jnp.stack([0.4 * WALL_N + s * WALL_N, 0.4 * WALL_N + s * WALL_N + 10. * t])
  return jax.value_and_grad(WALL_ENERGY)(R)


def test_wall_contact_energy_and_force():
  s = np.array([0.3, 0.7, 0.95, 0.999, 1.0, 1.1, 1.25, 1.4])
  energy, grad = _wall_sweep(jnp.asarray(s))
  delta = WALL_RADII[None, :] - s[:, None]
  expected = np.sum(K_D / 2 * np.maximum(delta, 0) ** 2, axis=1)
  np.testing.assert_allclose(np.asarray(energy), expected, rtol=1e-12, atol=1e-15)
  # force k delta along the normal, into the allowed region
  force = -np.asarray(grad)
  expected_force = K_D * np.maximum(delta, 0)[..., None] * WALL_N
  np.testing.assert_allclose(force, expected_force, rtol=0, atol=1e-13)
  # physics.md form for a unit bubble: (k/2)(1 - s)^2 while s < 1, else 0
  unit = K_D / 2 * np.maximum(1 - s, 0) ** 2
  big = K_D / 2 * np.maximum(1.3 - s, 0) ** 2
  np.testing.assert_allclose(np.asarray(energy), unit + big, rtol=1e-12, atol=1e-15)


# ----------------------------------------------------------------- alpha = 5/2
HERTZ_K = 0.8
HERTZ_ENERGY = durian.durian(FREE.displacement, np.array([0.7, 1.2]), k=HERTZ_K, alpha=2.5)


@jax.jit
@jax.vmap
def _hertz_sweep(d):
  R = jnp.array([[0., 0., 0.], [d, 0., 0.]]) @ jnp.array(
      [[0., 0.6, 0.8], [1., 0., 0.], [0., 0.8, -0.6]])  # along a tilted axis
  return jax.value_and_grad(HERTZ_ENERGY)(R)


def test_hertz_exponent():
  d = np.array([0.5, 1.0, 1.5, 1.8, 1.89, 1.9, 2.1])
  delta = 1.9 - d
  energy, grad = _hertz_sweep(jnp.asarray(d))
  expected = HERTZ_K / 2.5 * np.maximum(delta, 0) ** 2.5
  np.testing.assert_allclose(np.asarray(energy), expected, rtol=1e-12, atol=1e-15)
  # |force| = k delta^(3/2) = contact_force(delta, k, 5/2), equal and opposite
  force = np.linalg.norm(np.asarray(grad)[:, 1], axis=1)
  np.testing.assert_allclose(force, HERTZ_K * np.maximum(delta, 0) ** 1.5, rtol=1e-12,
                             atol=1e-15)
  np.testing.assert_allclose(
      force, np.asarray(durian.contact_force(jnp.asarray(delta), HERTZ_K, 2.5)), rtol=1e-12)
  np.testing.assert_allclose(np.asarray(grad)[:, 0], -np.asarray(grad)[:, 1], atol=1e-15)


# ------------------------------------------------- periodic crystals and images
FCC_PHI = 0.2
FCC = structures.fcc_crystal(FCC_PHI, (2, 2, 2))
FCC_R, FCC_RADII, FCC_BOX = bubbles.to_arrays(FCC)
FCC_SPACE = space.periodic_space(FCC_BOX)
FCC_ENERGY = jax.jit(durian.durian(FCC_SPACE.displacement, FCC_RADII, k=K_D))
FCC_DELTA = 2. - structures.nn_distance(FCC_PHI)
PER_BUBBLE = 6 * K_D / 2 * FCC_DELTA ** 2   # 12 contacts, each shared by two


def test_fcc_energy_counts_every_image():
  e = float(FCC_ENERGY(jnp.asarray(FCC_R)))
  # half the bubbles have contacts only through the periodic boundary
  assert abs(e - len(FCC_R) * PER_BUBBLE) < 1e-12 * e
  grad = jax.jit(jax.grad(FCC_ENERGY))(jnp.asarray(FCC_R))
  assert np.max(np.abs(np.asarray(grad))) < 1e-13


def test_fcc_every_bubble_same_share_and_translation_invariance():
  R = jnp.asarray(FCC_R)
  rng = np.random.default_rng(7)
  # moving one bubble by the same small vector costs the same for every bubble
  u = jnp.asarray(rng.normal(size=3) * 0.03)
  moved = jax.jit(jax.vmap(lambda i: FCC_ENERGY(R.at[i].add(u))))(jnp.arange(len(FCC_R)))
  moved = np.asarray(moved) - len(FCC_R) * PER_BUBBLE
  assert moved.min() > 1e-6
  np.testing.assert_allclose(moved, moved[0], rtol=1e-9)
  # rigid translation by a random vector, wrapped back into the box
  e0 = float(FCC_ENERGY(R))
  for _ in range(3):
    shift = jnp.asarray(rng.uniform(-5, 5, 3))
    R_shift = FCC_SPACE.shift(R, jnp.broadcast_to(shift, R.shape))
    assert np.all(np.asarray(R_shift) >= 0) and np.all(np.asarray(R_shift) < np.diag(FCC_BOX))
    assert abs(float(FCC_ENERGY(R_shift)) - e0) < 1e-12 * e0
    # unwrapped positions (outside the box) give the same energy too
    assert abs(float(FCC_ENERGY(R + shift)) - e0) < 1e-12 * e0


def test_fcc_and_hcp_same_energy_at_same_spacing():
  # pairwise additivity: both have 12 neighbours at d, none in the next shells
  hcp = structures.hcp_crystal(FCC_PHI, (3, 3, 2))
  R, radii, box = bubbles.to_arrays(hcp)
  hcp_space = space.periodic_space(box)
  # the triclinic cell must be wide enough for the minimum image convention
  assert np.min(hcp_space.perpendicular_widths()) / 2 > 2.
  energy = durian.durian(hcp_space.displacement, radii, k=K_D)
  e = float(jax.jit(energy)(jnp.asarray(R)))
  assert abs(e / len(R) - PER_BUBBLE) < 1e-12 * PER_BUBBLE


# ---------------------------------------------------------- neighbour list path
def test_neighbor_list_equals_all_pairs():
  atoms = structures.random_packing(64, 0.2, polydispersity=0.2, seed=11)
  R, radii, box = bubbles.to_arrays(atoms)
  side = np.diag(box)
  assert 2 * radii.max() < side.min() / 2  # minimum image is exact
  periodic = space.periodic_space(box)
  all_pairs = durian.durian(periodic.displacement, radii, k=K_D)
  neighbor_fn, nl_energy = durian.durian_neighbor_list(
      periodic.displacement, periodic.side, radii, k=K_D, disable_cell_list=True)
  R = jnp.asarray(R)
  nbr = neighbor_fn.allocate(R)
  e_all, g_all = jax.jit(jax.value_and_grad(all_pairs))(R)
  e_nl, g_nl = jax.jit(jax.value_and_grad(nl_energy))(R, nbr)
  assert not nbr.did_buffer_overflow
  e_ref, f_ref = numpy_pair_forces(np.asarray(R), radii, K_D, 2., box=side)
  assert e_ref > 1.
  assert abs(float(e_all) - e_ref) < 1e-12 * e_ref
  assert abs(float(e_nl) - e_ref) < 1e-12 * e_ref
  np.testing.assert_allclose(np.asarray(g_nl), np.asarray(g_all), rtol=0, atol=1e-12)
  np.testing.assert_allclose(-np.asarray(g_all), f_ref, rtol=0, atol=1e-12)


def test_cell_list_neighbor_list_on_fcc_108():
  # a box wide enough for jax-md's cell list (3 cells per side): the default path
  atoms = structures.fcc_crystal(FCC_PHI, (3, 3, 3))
  R, radii, box = bubbles.to_arrays(atoms)
  periodic = space.periodic_space(box)
  neighbor_fn, energy_fn = durian.durian_neighbor_list(
      periodic.displacement, periodic.side, radii, k=K_D)
  R = jnp.asarray(R)
  nbr = neighbor_fn.allocate(R)
  assert not nbr.did_buffer_overflow
  e, g = jax.jit(jax.value_and_grad(energy_fn))(R, nbr)
  assert abs(float(e) - 108 * PER_BUBBLE) < 1e-12 * float(e)
  assert np.max(np.abs(np.asarray(g))) < 1e-13
  # after a small random displacement, an update of the list still matches all pairs
  rng = np.random.default_rng(4)
  R2 = periodic.shift(R, jnp.asarray(rng.normal(size=R.shape) * 0.03))
  nbr = nbr.update(R2)
  e2 = float(jax.jit(energy_fn)(R2, nbr))
  e_ref, _ = numpy_pair_forces(np.asarray(R2), radii, K_D, 2., box=np.diag(box))
  assert abs(e2 - e_ref) < 1e-12 * e_ref and abs(e2 - float(e)) > 1e-4
