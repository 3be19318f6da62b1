"""The Morse-Witten solve's data layout against the plain formulas.

The minimiser's solve runs on the contacts of its slot table only (``[m]``
entries gathered from the neighbour list), and evaluates the Green's function
on the couples of used slots (``[e]``) with a hand-written derivative of the
coupling energy. These tests hold each piece to what it replaces: the dense
``[n, k, k]`` formula and JAX's own derivative of it, the solve from scratch
on the whole list, and the overflow flag when ``m`` or ``e`` runs out.
"""
import numpy as np
import jax
import jax.numpy as jnp

from foam_md import bubbles, morse_witten as mw, physics, structures
from foam_md.models import Durian, MorseWitten
from foam_md.morse_witten import problem as problem_lib
from foam_md.morse_witten.slots import _couples
from foam_md.scene import Scene

K = 6


def _slots(rows=5, seed=0):
  """Used slots ``[rows, K]`` (0 to ``K`` a row, rank-contiguous as in
  ``build_slots``), random unit directions ``[rows, K, 3]`` and forces on them."""
  rng = np.random.default_rng(seed)
  used = rng.integers(0, K + 1, rows)
  used[0], used[1] = K, 1  # a full row and a row without a couple
  valid = np.arange(K)[None, :] < used[:, None]
  u = rng.normal(size=(rows, K, 3))
  u /= np.linalg.norm(u, axis=-1, keepdims=True)
  f = np.where(valid, rng.uniform(0.01, 0.3, (rows, K)), 0.)
  return valid, jnp.asarray(u), jnp.asarray(f)


def _dense_coupling(u, f, valid):
  """1/2 f.G.f with G on every pair of distinct used slots (the formula)."""
  k = valid.shape[1]
  use = valid[:, :, None] & valid[:, None, :] & ~np.eye(k, dtype=bool)
  G = jnp.where(use, physics.green(jnp.einsum('nkd,nld->nkl', u, u), xp=jnp), 0.)
  return 0.5 * jnp.einsum('nk,nkl,nl->', f, G, f), G


def test_couples_list_every_pair_of_used_slots_once():
  valid, _, _ = _slots()
  rows, k = valid.shape
  entry, couple_of, overflow = _couples(jnp.asarray(valid), 200)
  entry, couple_of = np.asarray(entry), np.asarray(couple_of)
  want = {(r, a, b) for r in range(rows) for a in range(k) for b in range(a + 1, k)
          if valid[r, a] and valid[r, b]}
  listed = entry[entry < rows * k * k]
  got = {(int(t) // (k * k), int(t) // k % k, int(t) % k) for t in listed}
  assert got == want and len(listed) == len(want) and not bool(overflow)
  # each block entry of a couple (both orders) names that couple, the rest none
  for number, t in enumerate(listed):
    r, a, b = int(t) // (k * k), int(t) // k % k, int(t) % k
    assert couple_of[r, a, b] == number and couple_of[r, b, a] == number
  assert np.sum(couple_of < len(listed)) == 2 * len(want)
  # one couple fewer than needed: flagged
  assert bool(_couples(jnp.asarray(valid), len(want) - 1)[2])


def test_coupling_energy_and_its_derivatives_match_the_dense_formula():
  valid, u, f = _slots(seed=1)
  rows, k = valid.shape
  entry, couple_of, _ = _couples(jnp.asarray(valid), rows * k * k)
  slots = mw.Slots(*[None] * 5, entry, couple_of, None)
  value, G = _dense_coupling(u, f, valid)
  np.testing.assert_allclose(problem_lib._couple_green(u, slots), G, rtol=1e-14, atol=0)
  assert abs(float(problem_lib.coupling_energy(u, f, slots)) - float(value)) < 1e-14
  rng = np.random.default_rng(2)
  du, df = jnp.asarray(rng.normal(size=u.shape)), jnp.asarray(rng.normal(size=f.shape) * valid)
  mine = jax.jvp(lambda u, f: problem_lib.coupling_energy(u, f, slots), (u, f), (du, df))
  dense = jax.jvp(lambda u, f: _dense_coupling(u, f, valid)[0], (u, f), (du, df))
  np.testing.assert_allclose(mine, dense, rtol=1e-13)
  # reverse mode (the minimiser's forces) and second derivatives (moduli)
  g_mine = jax.grad(problem_lib.coupling_energy, argnums=(0, 1))(u, f, slots)
  g_dense = jax.grad(lambda u, f: _dense_coupling(u, f, valid)[0], argnums=(0, 1))(u, f)
  for a, b in zip(g_mine, g_dense):
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)
  h_mine = jax.hessian(lambda u: problem_lib.coupling_energy(u, f, slots))(u)
  h_dense = jax.hessian(lambda u: _dense_coupling(u, f, valid)[0])(u)
  np.testing.assert_allclose(h_mine, h_dense, rtol=1e-11, atol=1e-13)


def _packing():
  """A relaxed (Durian) periodic packing of 64 bubbles, its Morse-Witten
  scene's parts (the minimiser's interaction, the analysis's evaluation)
  and neighbour list."""
  R, radii, box = bubbles.to_arrays(structures.random_packing(64, 0.2, polydispersity=0.1, seed=0))
  R = Scene(R, radii, box, Durian(), neighbor_list=True).equilibrate(force_tol=1e-8).position
  scene = Scene(R, radii, box, MorseWitten(), neighbor_list=True)
  return jnp.asarray(R), scene.parts, scene.allocate(jnp.asarray(R))


def test_minimiser_state_gives_the_energy_and_forces_of_a_solve_from_scratch():
  R, parts, nbr = _packing()
  interaction = parts.minimised
  state = interaction.init(R, nbr)
  k, m, e = state.capacity
  c = nbr.idx.shape[1]
  assert m < c

  @jax.jit
  def step(R, state):
    (energy, new), grad = jax.value_and_grad(
        lambda R: interaction.apply(R, state, neighbor=nbr, force_scale=0.), has_aux=True)(R)
    return energy, grad, new
  energy, grad, state = step(R, state)
  assert not bool(state.overflow) and not bool(state.out_of_range)
  e_ref, g_ref, sol = jax.jit(lambda R: parts.evaluate(R, nbr))(R)
  assert bool(sol.valid) and np.sum(np.asarray(sol.force) > 0) > 80
  assert abs(float(energy) - float(e_ref)) < 1e-12 * abs(float(e_ref))
  np.testing.assert_allclose(grad, g_ref, rtol=0, atol=1e-11)
  # the state's forces put back in the order of the list are the solve's
  np.testing.assert_allclose(state.list_forces(c), jnp.where(sol.contacts.mask, sol.force, 0.),
                             rtol=0, atol=1e-10)
  # a warm step from those forces to a nearby state: the same again
  moved = R + 1e-3 * jax.random.normal(jax.random.PRNGKey(0), R.shape)
  energy, grad, _ = step(moved, state)
  e_ref, g_ref, _ = jax.jit(lambda R: parts.evaluate(R, nbr))(moved)
  assert abs(float(energy) - float(e_ref)) < 1e-12 * abs(float(e_ref))
  np.testing.assert_allclose(grad, g_ref, rtol=0, atol=1e-11)


def test_table_with_too_few_entries_or_couples_is_flagged():
  R, parts, nbr = _packing()
  interaction = parts.minimised
  # sized where the bubbles are far apart: hardly any contact, so few
  # entries and couples; the same slots per bubble as the packing's
  sparse = interaction.init(R * 1.3, nbr, capacity=(interaction.init(R, nbr).capacity[0], 0, 0))
  _, state = jax.jit(lambda R, s: interaction.apply(R, s, neighbor=nbr))(R, sparse)
  assert bool(state.overflow)
  _, state = jax.jit(lambda R, s: interaction.apply(R, s, neighbor=nbr))(
      R, interaction.init(R, nbr))
  assert not bool(state.overflow)
