"""The host's neighbour-list rebuild (foam_md.neighbors.HostRebuild, SciPy's
cKDTree between chunks) against jax-md's own cell-list list: the same pairs
(and a brute-force minimum-image reference), jax-md's staleness criterion,
the same FIRE trajectory, frames and history, and a re-allocation on
overflow."""
import numpy as np
import pytest
import jax
import jax.numpy as jnp

from foam_md import structures
from foam_md.models import MorseWitten
from foam_md.neighbors import NeighborPolicy
from foam_md.scene import Scene
from foam_md.space import make_space

CUTOFF, SKIN = 2.2, 0.2


def pair_set(neighbor):
  idx = np.asarray(neighbor.idx)
  n = neighbor.reference_position.shape[0]
  return set(map(tuple, idx[:, idx[0] < n].T))


def brute_force_pairs(R, side, cutoff):
  """Pairs i < j closer than ``cutoff`` in the minimum image (numpy, all pairs)."""
  d = R[:, None, :] - R[None, :, :]
  d -= side * np.round(d / side)
  i, j = np.nonzero(np.triu(np.sum(d * d, axis=-1) < cutoff ** 2, k=1))
  return set(zip(i.tolist(), j.tolist()))


@pytest.fixture(scope='module')
def box_lists():
  side = np.array([9.0, 9.0, 9.0])
  space = make_space(side)
  policy = NeighborPolicy.for_space(space, CUTOFF, SKIN)
  return side, policy.neighbor_fn(space, CUTOFF), policy.host_rebuild(space)


def random_positions(side, n, seed):
  rng = np.random.default_rng(seed)
  R = rng.uniform(0., 1., (n, 3)) * side
  # pairs across each face and an edge, closer than the cutoff only through it
  R[:6] = [[0.05, 4.0, 4.0], [8.5, 4.2, 4.1], [3.0, 0.3, 6.0], [3.3, 8.0, 6.2],
           [0.1, 0.2, 0.3], [8.8, 8.9, 8.7]]
  return R


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_host_pairs_are_jax_mds_cell_list_pairs(box_lists, seed):
  side, neighbor_fn, host = box_lists
  R = jnp.asarray(random_positions(side, 250, seed))
  allocated = neighbor_fn.allocate(R)
  rebuilt = host.rebuild(allocated, R)
  expected = brute_force_pairs(np.asarray(R), side, CUTOFF + SKIN)
  assert pair_set(allocated) == pair_set(rebuilt) == expected
  assert {(0, 1), (2, 3), (4, 5)} <= expected  # the pairs across the boundary
  # jax-md's OrderedSparse layout: i < j, sorted by (j, i), padded with n
  idx, m = np.asarray(rebuilt.idx), len(expected)
  assert rebuilt.idx.shape == allocated.idx.shape and rebuilt.idx.dtype == allocated.idx.dtype
  assert np.all(idx[0, :m] < idx[1, :m]) and np.all(idx[:, m:] == 250)
  assert np.all(np.diff(idx[1, :m] * 250 + idx[0, :m]) > 0)
  np.testing.assert_array_equal(np.asarray(rebuilt.reference_position), np.asarray(R))
  assert not bool(rebuilt.did_buffer_overflow)


def test_stale_is_jax_mds_rebuild_criterion(box_lists):
  side, neighbor_fn, host = box_lists
  R = jnp.asarray(random_positions(side, 250, 3))
  neighbor = host.rebuild(neighbor_fn.allocate(R), R)
  stale, update = jax.jit(host.stale), jax.jit(lambda nbr, R: nbr.update(R))
  # bubble 7 moved by just under and just over half the skin, and across the
  # boundary by the periodic image of a small step
  for moved, expected in ((0.0999, False), (0.1001, True)):
    R2 = R.at[7, 1].add(moved)
    rebuilt = bool(np.any(np.asarray(update(neighbor, R2).reference_position) != np.asarray(R)))
    assert bool(stale(R2, neighbor)) == rebuilt == expected
  R2 = R.at[0, 0].set(side[0] - 0.01)  # from x = 0.05 to its image 0.06 away
  assert not bool(stale(R2, neighbor))


def test_a_rebuild_beyond_the_capacity_asks_for_an_allocation(box_lists):
  side, neighbor_fn, host = box_lists
  R = random_positions(side, 250, 4)
  neighbor = neighbor_fn.allocate(jnp.asarray(R))
  squeezed = jnp.asarray(R / 2.0)  # 8 times denser in one corner
  assert len(brute_force_pairs(np.asarray(squeezed), side, CUTOFF + SKIN)) > neighbor.idx.shape[1]
  assert host.rebuild(neighbor, squeezed) is None


# ------------------------------------------------------------- runs

@pytest.fixture(scope='module')
def packing_scenes():
  """The same periodic Durian packing (100 bubbles, a cell list) with the
  host's rebuild (the default) and with jax-md's inside the chunks."""
  atoms = structures.random_packing(100, 0.3, 0.1, 0)
  host, jaxmd = (Scene.from_atoms(atoms, neighbor_list=True) for _ in range(2))
  jaxmd._neighbor_rebuild = None
  assert host._neighbor_rebuild is not None
  return host, jaxmd


def test_the_run_is_jax_mds_run(packing_scenes):
  host, jaxmd = packing_scenes
  runs, frames = [], []
  for scene in (host, jaxmd):
    recorded = []
    runs.append(scene.equilibrate(max_steps=400, chunk=60, record_every=7,
                                  observers=[lambda report, into=recorded: into.extend(report.frames)]))
    frames.append(recorded)
  # the two runs did rebuild their lists on different sides
  assert host.equilibrator(chunk=60, record_every=7)._host is not None
  assert jaxmd.equilibrator(chunk=60, record_every=7)._host is None
  a, b = runs
  assert a.steps == b.steps == 400 and a.rebuilds == b.rebuilds > 10
  assert a.reallocations == b.reallocations == 0
  np.testing.assert_allclose(np.asarray(a.position), np.asarray(b.position), rtol=0, atol=1e-10)
  assert a.energy == pytest.approx(b.energy, rel=1e-12)
  np.testing.assert_array_equal(a.history.step, np.arange(401))
  np.testing.assert_array_equal(a.history.step, b.history.step)
  np.testing.assert_allclose(a.history.max_force, b.history.max_force, rtol=1e-8)
  # the energy is known at the chunk ends only, as with jax-md's rebuild
  ends = [0, 60, 120, 180, 240, 300, 360, 400]
  assert np.flatnonzero(~np.isnan(a.history.energy)).tolist() == ends
  np.testing.assert_array_equal(np.isnan(a.history.energy), np.isnan(b.history.energy))
  # frames every 7 steps and at the chunk ends, though the program calls end
  # at every rebuild
  steps = [f.step for f in frames[0]]
  assert steps == [f.step for f in frames[1]] == sorted(set(range(0, 401, 7)) | set(ends))
  for x, y in zip(*frames):
    np.testing.assert_allclose(x.position, y.position, rtol=0, atol=1e-10)
    np.testing.assert_allclose(x.force, y.force, rtol=0, atol=1e-8)
  # the final list holds the pairs of its reference positions
  nbr = a.neighbor
  side = np.diag(host.space.box)
  assert pair_set(nbr) == brute_force_pairs(np.asarray(nbr.reference_position), side,
                                            host.cutoff + host.skin)


def test_a_start_list_too_small_is_reallocated(packing_scenes):
  host, _ = packing_scenes
  eq = host.equilibrator(chunk=60)
  R = jnp.asarray(host.positions)
  full = host.allocate(R)
  small = full.set(idx=full.idx[:, :50], max_occupancy=50)  # as if allocated where few touch
  short = eq.run(R, max_steps=100, neighbor=small)
  plain = eq.run(R, max_steps=100)
  assert short.reallocations == 1 and plain.reallocations == 0
  assert short.neighbor.idx.shape[1] > 50
  np.testing.assert_array_equal(np.asarray(short.position), np.asarray(plain.position))


def test_morse_witten_runs_as_with_jax_mds_rebuild():
  # from a Durian-relaxed packing (as jobs.start_positions), with a small
  # skin for rebuilds in few steps and every solve to tol, so that the warm
  # starts (matching contacts by their index in the list: another order after
  # jax-md's rebuild) leave no trace; 120 bubbles: a box wide enough for a
  # cell list
  atoms = structures.random_packing(120, 0.3, 0.1, 0)
  R = Scene.from_atoms(atoms).equilibrate(force_tol=1e-6).position
  host, jaxmd = (Scene.from_atoms(atoms, model=MorseWitten(step_tol=0.), skin=0.02)
                 for _ in range(2))
  jaxmd._neighbor_rebuild = None
  assert host._neighbor_rebuild is not None
  # the equilibrators alone: the scene's range check would compile an evaluation
  a, b = (s.equilibrator(chunk=30).run(R, max_steps=60) for s in (host, jaxmd))
  assert a.stop_reason is None and b.stop_reason is None
  assert a.steps == b.steps == 60 and a.rebuilds == b.rebuilds > 5
  np.testing.assert_allclose(np.asarray(a.position), np.asarray(b.position), rtol=0, atol=1e-9)
  assert a.energy == pytest.approx(b.energy, rel=1e-10)
