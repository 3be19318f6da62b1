"""Second derivatives and elastic moduli.

- The Morse-Witten energy's Hessian (implicit derivative of the contact
  solve at its active set) against central differences of its forces, in a
  free cluster and a periodic crystal, by every route jax-md uses.
- Rattlers and the contact number on hand-built contact lists where the
  answer is known, and Z = 12 in fcc.
- ``mechanics.moduli`` against finite differences of the relaxed stress (a
  small random foam, both models) and, on fcc, against references written
  here: a lattice sum for Durian, differences of the exact stress for
  Morse-Witten; bulk and shear moduli against the Voigt formulas.
"""
import functools

import numpy as np
import pytest
import jax
import jax.numpy as jnp
from jax_md import space as jmd_space

from foam_md import bubbles, mechanics, morse_witten, structures
from foam_md.errors import FoamInputError
from foam_md.morse_witten import hessian as mw_hessian
from foam_md.models import Durian, MorseWitten
from foam_md.scene import Scene
from foam_md.walls import Wall

MODELS = {'durian': Durian(), 'morse_witten': MorseWitten()}
# the Voigt strains of jax-md (symmetric, engineering shear: e_yz = e_zy = 1)
VOIGT_STRAINS = np.zeros((6, 3, 3))
for _a, (_i, _j) in enumerate(mechanics.VOIGT):
  VOIGT_STRAINS[_a, _i, _j] = VOIGT_STRAINS[_a, _j, _i] = 1.
# the energy's second derivative in (gamma_a, gamma_b) is w_a w_b V C_ab
WEIGHT = np.array([1., 1., 1., 2., 2., 2.])


# -- the exact Morse-Witten Hessian -----------------------------------------

def _cluster():
  """13 bubbles of an fcc cluster, jittered, and one free bubble far away
  (no contacts: its rows of the Hessian are zero)."""
  R, radii, _ = bubbles.to_arrays(structures.fcc_cluster(0.2))
  R = R + np.random.default_rng(3).normal(scale=0.02, size=R.shape)
  R = np.vstack([R, [[12., 0., 0.]]])
  return jmd_space.free()[0], R, np.append(radii, 1.)


def _crystal():
  """A periodic fcc crystal (exactly opposite contacts: G at cos = -1)."""
  R, radii, box = bubbles.to_arrays(structures.fcc_crystal(0.22, (2, 2, 2)))
  return jmd_space.periodic(jnp.asarray(np.diag(box)))[0], R, radii


class Hessians:
  """The Morse-Witten functions of a system and jitted derivatives of its
  energy, shared by the tests."""

  def __init__(self, displacement, R, radii):
    self.displacement, self.radii = displacement, jnp.asarray(radii)
    self.fns = morse_witten.morse_witten_functions(displacement, radii)
    self.R = jnp.asarray(R)
    energy = self.fns.energy_fn
    self.grad = jax.jit(jax.grad(energy))
    self.hvp = jax.jit(lambda R, v: jax.jvp(jax.grad(energy), (R,), (v,))[1])
    self.evaluate = jax.jit(self.fns.evaluate)


@functools.cache
def _system(name):
  return Hessians(*{'cluster': _cluster, 'crystal': _crystal}[name]())


@pytest.fixture(scope='module', params=['cluster', 'crystal'])
def system(request):
  return _system(request.param)


def test_hessian_vector_products_match_differences_of_the_forces(system):
  R = system.R
  rng = np.random.default_rng(0)
  h = 1e-5
  for _ in range(3):
    v = jnp.asarray(rng.normal(size=R.shape))
    reference = (np.asarray(system.grad(R + h * v)) - np.asarray(system.grad(R - h * v))) / (2 * h)
    scale = np.abs(reference).max()
    assert scale > 1e-2
    np.testing.assert_allclose(system.hvp(R, v), reference, atol=1e-6 * scale)


def test_reverse_over_reverse_and_jax_hessian():
  """jacfwd(jacrev) (``jax.hessian``, what ``athermal_moduli`` uses) and
  reverse over reverse (the implicit solve transposed) give the same
  symmetric Hessian; the far bubble's rows vanish."""
  system = _system('cluster')
  R, energy = system.R, system.fns.energy_fn
  H = np.asarray(jax.jit(jax.hessian(energy))(R)).reshape(R.size, R.size)
  v = jnp.asarray(np.random.default_rng(2).normal(size=R.shape))
  hv = np.asarray(system.hvp(R, v)).ravel()
  scale = np.abs(hv).max()
  np.testing.assert_allclose(H @ np.asarray(v).ravel(), hv, atol=1e-10 * scale)
  np.testing.assert_allclose(H, H.T, atol=1e-10 * np.abs(H).max())
  assert np.all(H[-3:] == 0.)
  reverse = jax.jit(lambda R, v: jax.vjp(jax.grad(energy), R)[1](v)[0])
  np.testing.assert_allclose(np.asarray(reverse(R, v)).ravel(), hv, atol=1e-10 * scale)


def test_forces_are_the_envelope_ones_and_the_hessian_is_not(system):
  """The exact energy's forces are those of the envelope theorem (the
  analysis's ``-Phi(stop_gradient(f*))``). Holding the forces in the
  second derivative instead misses their response to the geometry, a large
  softening."""
  R, fns = system.R, system.fns
  _, envelope_grad, solution = system.evaluate(R)
  assert solution.valid
  np.testing.assert_allclose(system.grad(R), envelope_grad, rtol=0,
                             atol=1e-14 * np.abs(envelope_grad).max())
  v = jnp.asarray(np.random.default_rng(1).normal(size=R.shape))
  exact = np.asarray(system.hvp(R, v))
  # the analysis's gradient differentiated: the forces held at f*
  held = jax.jit(lambda R, v: jax.jvp(lambda R: fns.evaluate(R)[1], (R,), (v,))[1])
  assert np.abs(exact - np.asarray(held(R, v))).max() > 0.1 * np.abs(exact).max()


def test_sparse_joint_hessian_eliminated_is_the_exact_hessian(system):
  """The moduli's route (``morse_witten.hessian``: local Hessians of -Phi
  over forces, positions and strains, summed into one sparse matrix) with
  its active forces eliminated (a dense Schur complement here) is the
  Hessian of the implicit derivative of the solve, ``jax.jvp`` of
  ``jax.grad`` of the energy."""
  R, n = system.R, system.R.shape[0]
  _, _, solution = system.evaluate(R)
  con, force = solution.contacts, solution.force
  k = mw_hessian.most_active(con, force, n)
  local = jax.jit(functools.partial(mw_hessian.local_hessians, system.displacement, k=k))
  blocks, index = local(system.radii, R, con, force, jnp.asarray(mechanics.STRAIN_BASIS))
  c = force.shape[0]
  H = mw_hessian.joint_hessian(blocks, index, c + 3 * n + 6).toarray()
  active = np.flatnonzero(np.asarray(con.mask) & (np.asarray(force) > 0))
  positions = c + np.arange(3 * n)
  A = H[np.ix_(active, active)]
  coupling = H[np.ix_(active, positions)]
  hessian = H[np.ix_(positions, positions)] - coupling.T @ np.linalg.solve(A, coupling)
  for seed in (1, 2):
    v = jnp.asarray(np.random.default_rng(seed).normal(size=R.shape))
    exact = np.asarray(system.hvp(R, v)).ravel()
    np.testing.assert_allclose(hessian @ np.asarray(v).ravel(), exact,
                               atol=1e-10 * np.abs(exact).max())


# -- rattlers and the contact number ----------------------------------------

def test_rattlers_are_removed_recursively():
  # bubbles 0-4 are a clique (4 contacts each); 5 touches 0, 1, 2 and 6; 6
  # touches 5, 3, 4: 6 has 3 contacts and goes first, then 5 is left with 3
  clique = [(a, b) for a in range(5) for b in range(a + 1, 5)]
  pairs = np.array(clique + [(0, 5), (1, 5), (2, 5), (5, 6), (3, 6), (4, 6)])
  i, j = pairs.T
  rattler = mechanics.rattlers(i, j, 8)
  assert np.flatnonzero(rattler).tolist() == [5, 6, 7]  # 7 has no contact
  assert mechanics.contact_number(i, j, 8) == 4.
  # the same with 6 on a wall: 4 contacts, it and 5 stay; the wall contact counts once
  i_wall, j_wall = np.append(i, 6), np.append(j, -1)
  assert np.flatnonzero(mechanics.rattlers(i_wall, j_wall, 7)).tolist() == []
  assert mechanics.contact_number(i_wall, j_wall, 7) == pytest.approx((2 * 16 + 1) / 7)
  # a chain: every bubble is a rattler, Z of nobody is 0
  chain = np.array([(0, 1), (1, 2), (2, 3)]).T
  assert mechanics.rattlers(*chain, 4).all() and mechanics.contact_number(*chain, 4) == 0.
  # a fixed bubble is never removed, but its contacts do not hold a free one
  assert np.flatnonzero(mechanics.rattlers(*chain, 4, fixed=[True, False, False, False])
                        ).tolist() == [1, 2, 3]


# -- moduli --------------------------------------------------------------------

def _strain_derivative(scene):
  """``(R, P) -> dU/dgamma [6]`` at ``perturbation = P + sum gamma_a S_a``:
  the (unnormalised) stress in the Voigt strains, first derivatives only."""
  strains = jnp.asarray(VOIGT_STRAINS)
  return jax.jit(jax.grad(lambda g, R, P: scene.energy_fn(
      R, perturbation=P + jnp.einsum('a,aij->ij', g, strains)))).__call__


def _voigt_from_differences(rows, volume):
  M = np.asarray(rows)
  np.testing.assert_allclose(M, M.T, atol=1e-6 * np.abs(M).max())
  return M / (volume * np.outer(WEIGHT, WEIGHT))


def _random_foam():
  R, radii, box = bubbles.to_arrays(structures.random_packing(40, 0.28, 0.05, seed=2))
  return Scene(R, radii, box, Durian()).equilibrate(force_tol=1e-6).position, radii, box


def _hcp():
  """hcp (a triclinic cell): its bubbles are not centres of inversion, so
  strains relax non-affinely, and all contacts carry large forces."""
  return bubbles.to_arrays(structures.hcp_crystal(0.22, (3, 3, 2)))


@pytest.fixture(scope='module', params=[('durian', _random_foam), ('morse_witten', _hcp)],
                ids=['durian-random', 'morse_witten-hcp'])
def relaxed_foam(request):
  name, build = request.param
  R, radii, box = build()
  scene = Scene(R, radii, box, MODELS[name])
  result = scene.equilibrate(force_tol=1e-10)
  assert result.converged and not scene.uses_neighbor_list
  return scene, np.asarray(result.position)


def test_moduli_are_differences_of_the_relaxed_stress(relaxed_foam):
  """C from the Hessian against the stress of states relaxed at strains
  +-h (every strain direction): the non-affine relaxation included. The
  states have no contact about to open or close under the strain (the
  random foam's smallest overlap is 2e-4: at h = 1e-4 a contact opens and
  the differences see the kink; a random Morse-Witten foam has contacts of
  nearly zero force at the edge of closing)."""
  scene, R = relaxed_foam
  m = mechanics.moduli(scene, R)
  assert m.converged and m.rattlers == []
  stress = _strain_derivative(scene)
  # as tight as each model resolves: the stress error is force_tol / h
  force_tol = 1e-12 if isinstance(scene.model, Durian) else 1e-11
  h, rows = 1e-5, []
  for a in range(6):
    sides = []
    for sign in (1., -1.):
      P = jnp.asarray(np.eye(3) + sign * h * VOIGT_STRAINS[a])
      relaxed = scene.equilibrate(R, force_tol=force_tol, perturbation=P)
      assert relaxed.converged
      sides.append(np.asarray(stress(jnp.zeros(6), jnp.asarray(relaxed.position), P)))
    rows.append((sides[0] - sides[1]) / (2 * h))
  reference = _voigt_from_differences(rows, scene.space.volume)
  np.testing.assert_allclose(m.voigt, reference, atol=1e-5 * np.abs(reference).max())
  # the affine part alone is stiffer: the test sees the relaxation
  assert np.abs(m.voigt - reference).max() < 1e-3 * np.abs(m.voigt - _affine(scene, R)).max()


def _affine(scene, R):
  stress = _strain_derivative(scene)
  h, rows = 1e-5, []
  for a in range(6):
    P = [jnp.asarray(np.eye(3) + s * h * VOIGT_STRAINS[a]) for s in (1., -1.)]
    rows.append((np.asarray(stress(jnp.zeros(6), jnp.asarray(R), P[0]))
                 - np.asarray(stress(jnp.zeros(6), jnp.asarray(R), P[1]))) / (2 * h))
  return np.asarray(rows) / (scene.space.volume * np.outer(WEIGHT, WEIGHT))


FCC_PHI = 0.2


@functools.cache
def _fcc(name):
  R, radii, box = bubbles.to_arrays(structures.fcc_crystal(FCC_PHI, (2, 2, 2)))
  scene = Scene(R, radii, box, MODELS[name])
  return scene, R, mechanics.moduli(scene, R)


def _check_voigt_averages(m):
  C = m.voigt
  normal, off = np.trace(C[:3, :3]), C[0, 1] + C[0, 2] + C[1, 2]
  assert m.bulk == pytest.approx((normal + 2 * off) / 9, rel=1e-12)
  assert m.shear == pytest.approx((normal - off + 3 * np.trace(C[3:, 3:])) / 15, rel=1e-12)


def _cubic(C):
  """C of a cubic crystal in its axes: C11, C12, C44, and no other entry."""
  c11, c12, c44 = C[0, 0], C[0, 1], C[3, 3]
  expected = np.zeros((6, 6))
  expected[:3, :3] = c12
  expected[np.arange(3), np.arange(3)] = c11
  expected[np.arange(3, 6), np.arange(3, 6)] = c44
  np.testing.assert_allclose(C, expected, atol=1e-10 * np.abs(C).max())
  return c11, c12, c44


def test_fcc_durian_moduli_are_the_lattice_sum():
  """Every bubble is a centre of inversion: no non-affine relaxation, and
  C is the sum over contacts of the pair energy's second derivative in the
  strain, ``phi'' n n n n d^2 + (phi'/d) (delta_ac r_b r_d - n n n n d^2)``
  (minor-symmetrised), over the volume."""
  m = _fcc('durian')[2]
  d, k = structures.nn_distance(FCC_PHI), Durian().k
  f = k * (2. - d)  # phi' = -f, phi'' = k
  vectors = np.array([v for v in np.ndindex(3, 3, 3) if sum(abs(np.array(v) - 1)) == 2]) - 1.
  vectors = vectors * d / np.sqrt(2.)
  assert len(vectors) == 12
  born = np.zeros((3, 3, 3, 3))
  eye = np.eye(3)
  for r in vectors:
    n = r / d
    nnnn = np.einsum('a,b,c,d->abcd', n, n, n, n) * d * d
    born += 0.5 * ((k + f / d) * nnnn - (f / d) * np.einsum('ac,b,d->abcd', eye, r, r))
  C = 0.25 * (born + born.transpose(1, 0, 2, 3) + born.transpose(0, 1, 3, 2)
              + born.transpose(1, 0, 3, 2))
  volume_per_bubble = (np.sqrt(2.) * d) ** 3 / 4.
  reference = mechanics.voigt(C / volume_per_bubble)
  np.testing.assert_allclose(m.voigt, reference, atol=1e-9 * np.abs(reference).max())
  _cubic(m.voigt)
  _check_voigt_averages(m)


def test_fcc_morse_witten_moduli_are_differences_of_the_exact_stress():
  """Without non-affine relaxation C is the strain derivative of the
  stress at affinely strained positions; the stress (a first derivative,
  the envelope theorem) re-solves the contacts at each strain."""
  scene, R, m = _fcc('morse_witten')
  assert np.abs(scene.forces(R)).max() < 1e-12
  reference = _affine(scene, R)
  np.testing.assert_allclose(m.voigt, reference, atol=2e-7 * np.abs(reference).max())
  c11, c12, c44 = _cubic(m.voigt)
  assert c11 > c12 > 0 and c44 > 0
  _check_voigt_averages(m)


def test_fcc_contact_number_is_12():
  for name in MODELS:
    scene, R, m = _fcc(name)
    a = scene.analyse(R)
    assert a.contact_number == 12. and a.rattlers == [] and m.rattlers == []
    assert a.to_json()['contact_number'] == 12.


def test_moduli_refuse_what_they_cannot_compute():
  scene, R, _ = _fcc('durian')
  R_free, radii, _ = bubbles.to_arrays(structures.fcc_cluster(0.2))
  cases = [
      (Scene(R_free, radii, None, Durian()), R_free, 'free space'),
      (Scene(R, scene.radii, scene.space.box, Durian(), fixed=[0]), R, 'fixed bubbles'),
      (Scene(R, scene.radii, scene.space.box, Durian(),
             externals=[Wall(normal=[0., 0., 1.], offset=-1.)]), R, 'walls'),
      (scene, R + np.random.default_rng(0).normal(scale=0.01, size=R.shape), 'not relaxed'),
  ]
  for bad_scene, bad_R, words in cases:
    with pytest.raises(FoamInputError, match=words) as error:
      mechanics.moduli(bad_scene, bad_R)
    assert '\n' not in str(error.value)
  with pytest.raises(FoamInputError, match='perturbation'):
    mechanics.moduli(scene, R, perturbation=np.eye(3))


@functools.cache
def _random_morse_witten_foam():
  R, radii, box = _random_foam()
  scene = Scene(R, radii, box, MorseWitten())
  result = scene.equilibrate(force_tol=1e-10)
  assert result.converged and scene.analyse(result.position).valid
  return scene, np.asarray(result.position)


def test_morse_witten_moduli_are_jax_mds_on_the_exact_energy():
  """The sparse LU route of ``mechanics.moduli`` against jax-md's own:
  ``athermal_moduli`` (CG over Hessian-vector products of the energy, each
  through the solve's implicit derivative) on the same members, the
  rattlers held."""
  from jax_md import elasticity
  scene, R = _random_morse_witten_foam()
  m = mechanics.moduli(scene, R)
  assert m.converged
  members = np.setdiff1d(np.arange(scene.n), m.rattlers)
  full = jnp.asarray(R)

  def energy(Rm, **kw):
    return scene.energy_fn(full.at[members].set(Rm), **kw)
  C, converged = jax.jit(lambda Rm: elasticity.athermal_moduli(
      energy, cg_tol=1e-12, check_convergence=True)(Rm, scene.space.side))(full[members])
  assert converged
  reference = mechanics.voigt(C)
  np.testing.assert_allclose(m.voigt, reference, atol=1e-8 * np.abs(reference).max())
  assert m.shear > 0 and m.bulk > 0


def test_morse_witten_moduli_by_minres_are_the_lu_ones(monkeypatch):
  """The iterative route of ``mechanics.moduli`` (MINRES on the joint
  system, block preconditioner with PyAMG), forced at this small size,
  against the sparse LU on the same state; its refinement check passes."""
  scene, R = _random_morse_witten_foam()
  lu = mechanics.moduli(scene, R)
  monkeypatch.setattr(mechanics, 'ITERATIVE_ABOVE', 0)
  iterative = mechanics.moduli(scene, R)
  assert lu.converged and iterative.converged and iterative.rattlers == lu.rattlers
  np.testing.assert_allclose(iterative.voigt, lu.voigt, rtol=0,
                             atol=1e-9 * np.abs(lu.voigt).max())


def test_minres_that_cannot_converge_is_not_reported_converged(monkeypatch):
  scene, R = _random_morse_witten_foam()
  monkeypatch.setattr(mechanics, 'ITERATIVE_ABOVE', 0)
  monkeypatch.setattr(mechanics, 'MINRES_ITERATIONS', 3)
  assert not mechanics.moduli(scene, R).converged
