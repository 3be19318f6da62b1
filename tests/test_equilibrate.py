"""The run loop: convergence to analytic equilibria, fixed bubbles, neighbour-list
and energy-state overflow redo (single and batched), history records, frames
recorded inside chunks, observers, interrupted runs keep their frames."""
import numpy as np
import jax.numpy as jnp
import pytest
import ase.io

from foam_md import bubbles, structures

from foam_md.io import trajectory as trajectories
from foam_md.equilibrate import Equilibrator
from foam_md.observers import Observer
from foam_md.external import HarmonicCage
from foam_md.interaction import stateless
from foam_md.minimize import METHODS
from foam_md.models import Durian, MorseWitten
from foam_md.scene import Scene


@pytest.fixture(scope='module')
def durian_pair_scene():
  # two unit bubbles in the cage k_p = 1: r* = (k_p r0 + k_D) / (k_p + k_D)
  return Scene(structures.bubble_pair(2.0).positions, 1.0, model=Durian(),
               externals=[HarmonicCage(r0=0.9)])


@pytest.mark.parametrize('method', METHODS)
def test_methods_reach_the_analytic_durian_equilibrium(durian_pair_scene, method):
  for r0 in (0.6, 0.9):
    result = durian_pair_scene.equilibrate(method=method, force_tol=1e-12, r0=r0)
    assert result.converged and result.max_force <= 1e-12
    r = np.abs(np.asarray(result.position)[:, 0])
    np.testing.assert_allclose(r, (r0 + 0.5) / 1.5, atol=1e-11)


@pytest.fixture(scope='module')
def fcc_cell():
  atoms = structures.fcc_cluster(0.2)
  R = atoms.positions.copy()
  R[0] += [0.08, 0.05, -0.03]
  return R


@pytest.mark.parametrize('method', METHODS)
def test_fixed_bubbles_never_move(fcc_cell, method):
  scene = Scene(fcc_cell, 1.0, model=Durian(), fixed='outer')
  frames = []
  result = scene.equilibrate(method=method, chunk=20,
                             observers=[lambda report: frames.append(np.asarray(report.position))])
  assert result.converged
  for R in frames:
    np.testing.assert_array_equal(R[1:], fcc_cell[1:])
  np.testing.assert_allclose(np.asarray(result.position)[0], 0., atol=1e-9)


def test_history_records_every_step_and_logged_energies(fcc_cell):
  scene = Scene(fcc_cell, 1.0, model=Durian(), fixed='outer')
  result = scene.equilibrate(chunk=25)
  h = result.history
  assert h.step[0] == 0 and h.step[-1] == result.steps == len(h.step) - 1
  assert h.max_force[-1] == result.max_force
  logged = ~np.isnan(h.energy)
  assert logged[0] and logged[-1] and logged.sum() == 1 + int(np.ceil(result.steps / 25))
  # the logged energy is the energy at that step
  assert h.energy[-1] == pytest.approx(float(scene.energy_fn(result.position)), abs=1e-15)
  assert np.all(h.mean_force <= h.max_force + 1e-18)


def test_max_steps_zero_evaluates_only(fcc_cell):
  scene = Scene(fcc_cell, 1.0, model=Durian(), fixed='outer')
  result = scene.equilibrate(max_steps=0)
  assert result.steps == 0 and not result.converged
  np.testing.assert_array_equal(np.asarray(result.position), fcc_cell)
  F = scene.forces(fcc_cell)
  assert result.max_force == pytest.approx(np.linalg.norm(F, axis=1).max(), rel=1e-14)


def test_neighbor_list_overflow_is_redone_not_silent():
  # a dilute cloud pulled together by a cage: the list allocated at the start
  # is far too small for the compact ball at the end
  rng = np.random.default_rng(3)
  R = rng.uniform(-12., 12., size=(80, 3))
  radii = rng.uniform(0.9, 1.1, size=80)
  cage = [HarmonicCage(r0=0., k=0.05)]
  scene = Scene(R, radii, None, Durian(), cage, neighbor_list=True)
  result = scene.equilibrate(chunk=100)
  assert result.reallocations >= 1 and result.converged
  # no pair was missed: the all-pairs forces vanish at the final state too
  all_pairs = Scene(R, radii, None, Durian(), cage, neighbor_list=False)
  F = all_pairs.forces(result.position)
  assert np.linalg.norm(F, axis=1).max() < 1e-9
  assert all_pairs.analyse(result.position).energy['total'] == pytest.approx(result.energy, rel=1e-12)
  assert len(all_pairs.analyse(result.position).contacts) > 150


def test_neighbor_list_and_all_pairs_reach_the_same_crystal():
  atoms = structures.fcc_crystal(0.2, (3, 3, 3))
  R, radii, box = bubbles.to_arrays(atoms)
  R = R + np.random.default_rng(0).normal(scale=0.03, size=R.shape)
  results = [Scene(R, radii, box, Durian(), neighbor_list=nl).equilibrate()
             for nl in (True, False)]
  assert all(r.converged for r in results)
  np.testing.assert_allclose(np.asarray(results[0].position), np.asarray(results[1].position),
                             atol=1e-8)
  assert results[0].energy == pytest.approx(results[1].energy, rel=1e-12)


def _write_frames(writer):
  def write(report):
    for frame in report.frames:
      writer.write(frame.step, frame.position, frame.force, frame.energy)
  return write


def test_interrupted_run_keeps_written_frames(tmp_path, fcc_cell):
  scene = Scene(fcc_cell, 1.0, model=Durian(), fixed='outer')
  writer = trajectories.TrajectoryWriter(tmp_path / 'trajectory.extxyz', scene.to_atoms())
  write = _write_frames(writer)

  def write_then_stop(report):
    write(report)
    if writer.frames == 3:
      raise KeyboardInterrupt

  with pytest.raises(KeyboardInterrupt):
    scene.equilibrate(chunk=5, observers=[write_then_stop])
  frames = ase.io.read(tmp_path / 'trajectory.extxyz', index=':')
  assert [f.info['step'] for f in frames] == [0, 5, 10]
  np.testing.assert_array_equal(frames[0].arrays['radius'], np.ones(13))
  np.testing.assert_array_equal(frames[0].arrays['fixed'], np.arange(13) > 0)


def test_frames_are_recorded_inside_a_chunk_at_their_own_steps(fcc_cell):
  # a frame every 3 steps while the chunk is 10 steps long: the cadence of
  # the trajectory does not set the compiled chunk
  scene = Scene(fcc_cell, 1.0, model=Durian(), fixed='outer')
  frames, chunk_ends = [], []

  def collect(report):
    frames.extend(report.frames)
    chunk_ends.append(report.steps)
  result = scene.equilibrate(chunk=10, record_every=3, max_steps=25, observers=[collect])
  assert chunk_ends == [0, 10, 20, 25] and result.steps == 25
  assert [f.step for f in frames] == [0, 3, 6, 9, 10, 12, 15, 18, 20, 21, 24, 25]
  # each frame is the state a run of that many steps ends in
  for frame in frames[1:6]:
    alone = scene.equilibrate(max_steps=frame.step)
    np.testing.assert_allclose(frame.position, np.asarray(alone.position), atol=1e-14)
    np.testing.assert_allclose(frame.force, scene.forces(alone.position), atol=1e-15)
    assert frame.energy == pytest.approx(alone.energy, rel=1e-14)


def test_observers_run_at_their_own_interval_and_can_stop_a_run(fcc_cell):
  scene = Scene(fcc_cell, 1.0, model=Durian(), fixed='outer')
  seen = []

  def every_50(report):
    seen.append(report.steps)

  def stop_at_60(report):
    return 'asked to stop' if report.steps >= 60 else None
  result = scene.equilibrate(chunk=20, max_steps=1000, method='descent',
                             observers=[Observer(every_50, interval=50), stop_at_60])
  # called at step 0 and at the first chunk end at or after 50
  assert seen == [0, 60] and result.steps == 60 and result.stop_reason == 'asked to stop'
  assert not result.converged


def test_morse_witten_slot_table_regrows_when_contacts_form():
  # an open 13-bubble cluster squeezed by a cage: at the start no pair is a
  # candidate (slot table of 4 per bubble), at the end the centre has 12
  # contacts. Each overflow redoes its chunk with a bigger table; the run ends
  # where a solve from scratch at every step (no energy state) ends.
  R = structures.fcc_cluster(0.2).positions * 1.15
  scene = Scene(R, 1.0, model=MorseWitten(), externals=[HarmonicCage(r0=1.9)],
                neighbor_list=True)
  assert scene.parts.minimised.init(jnp.asarray(R), scene.allocate()).capacity[0] == 4
  result = scene.equilibrate(chunk=50)
  assert result.converged and result.reallocations >= 2 and result.stop_reason is None
  # a second run starts with the table the first one grew to: no redo
  again = scene.equilibrate(chunk=50)
  assert again.reallocations == 0 and again.steps == result.steps
  np.testing.assert_allclose(np.asarray(again.position), np.asarray(result.position), atol=1e-13)
  report = scene.analyse(result.position)
  assert report.valid and max(sum(c['i'] == b or c.get('j') == b for c in report.contacts)
                              for b in range(13)) == 12
  # the energy solved from scratch at every step, as a stateless interaction
  plain = Scene(R, 1.0, model=MorseWitten(), externals=[HarmonicCage(r0=1.9)])
  cold = Equilibrator(stateless(plain.energy_fn, uses_neighbor=True), plain.space.shift,
                      plain.radii, chunk=50, dt=0.05).run(R)
  assert cold.converged
  np.testing.assert_allclose(np.asarray(result.position), np.asarray(cold.position), atol=1e-9)


def test_batched_morse_witten_runs_match_their_own_runs():
  # one vmapped chunk for two cage radii, from an open cluster whose slot
  # table (4 per bubble at the start) must grow for both points
  R = structures.fcc_cluster(0.2).positions * 1.15
  scene = Scene(R, 1.0, model=MorseWitten(), externals=[HarmonicCage(r0=1.9)])
  r0 = np.array([1.9, 2.0])
  batch = scene.equilibrate_batch(chunk=50, r0=r0)
  for result, r in zip(batch, r0):
    own = scene.equilibrate(chunk=50, r0=r)
    assert result.converged and own.converged and result.reallocations >= 1
    assert result.steps == own.steps
    np.testing.assert_allclose(np.asarray(result.position), np.asarray(own.position), atol=1e-12)


@pytest.mark.parametrize('neighbor_list', [False, True])
def test_durian_minimiser_skips_pairs_of_fixed_bubbles(neighbor_list):
  # the 13-cell with 12 fixed bubbles: the minimiser's energy has the 12
  # pairs of the free centre (not all 78), plus the fixed pairs' constant; it
  # takes the same steps as the full energy and reports the full energy
  R = structures.fcc_cluster(0.2).positions.copy()
  R[0] += [0.08, 0.05, -0.03]
  scene = Scene(R, 1.0, model=Durian(), fixed='outer', neighbor_list=neighbor_list)
  moving = scene.parts.minimised_neighbor_fn
  if neighbor_list:
    assert int(np.sum(moving.allocate(jnp.asarray(R)).idx[1] < 13)) == 12
  reference = Equilibrator(scene.interaction, scene.space.shift, scene.radii, scene.free,
                           force_tol=1e-12, neighbor_fn=scene.neighbor_fn, dt=0.1).run(R)
  result = scene.equilibrate(force_tol=1e-12)
  assert result.converged and result.steps == reference.steps
  np.testing.assert_allclose(np.asarray(result.position), np.asarray(reference.position),
                             atol=1e-14)
  assert result.energy == pytest.approx(reference.energy, rel=1e-13)
  assert result.energy == pytest.approx(scene.analyse(result.position).energy['total'], rel=1e-13)
  state = scene.parts.minimised.init(jnp.asarray(R), moving.allocate(jnp.asarray(R)) if moving else None)
  assert float(state.energy) > 0


def test_a_diverging_run_stops_at_its_last_good_state():
  # FIRE with dt = 2 (dt_max = 8) on springs of stiffness ~1 is unstable:
  # the run stops within a few steps, its state finite, not converged
  R = structures.fcc_cluster(0.2).positions
  scene = Scene(R, 1.0, model=Durian(), externals=[HarmonicCage(r0=0.5)])
  result = scene.equilibrate(dt=2.0, max_steps=1000)
  assert not result.converged and 0 < result.steps < 100
  assert result.stop_reason.startswith('diverging')
  assert np.isfinite(np.asarray(result.position)).all() and np.isfinite(result.max_force)
  # a step that gives non-finite forces is not taken: the start is kept
  blown = scene.equilibrate(dt=1e308, max_steps=1000)
  assert blown.steps == 0 and blown.stop_reason == 'the forces are not finite'
  np.testing.assert_array_equal(np.asarray(blown.position), R)


def test_a_bubble_pushed_through_a_wall_is_not_a_valid_state():
  # Durian springs are unbounded: buoyancy Bo = 2 (force 8 pi / 3) pushes the
  # bubble's centre 16.8 - 1 R beyond the lid, where the spring k delta
  # balances it; converged, but not a physical state
  from foam_md.external import Gravity
  from foam_md.walls import Wall
  scene = Scene([[0., 0., 0.]], 1.0, model=Durian(),
                externals=[Gravity(bond_number=2.), Wall((0., 0., -1.), -1.)])
  result = scene.equilibrate()
  assert result.converged
  assert np.asarray(result.position)[0, 2] == pytest.approx(8 * np.pi / 3 / 0.5, rel=1e-9)
  report = scene.analyse(result.position)
  assert not report.valid and report.invalid_bubbles == [0]
  assert report.validity_reason.startswith('bubble 0 is beyond wall 0')


def test_a_morse_witten_run_stops_before_the_step_that_leaves_its_range():
  # a stiff cage squeezes the pair past the convexity bound (f = 4.02): the
  # run keeps the last state with a solution instead of an absurd one
  scene = Scene(structures.bubble_pair(2.0).positions, 1.0, model=MorseWitten(),
                externals=[HarmonicCage(r0=0.3, k=10.)])
  result = scene.equilibrate(max_steps=5000, chunk=50)
  assert not result.converged and result.steps > 0
  assert result.stop_reason.startswith("stopped before the step that leaves the model's range")
  report = scene.analyse(result.position)
  assert report.valid and 1. < report.contacts[0]['force'] < 4.02
