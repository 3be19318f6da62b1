"""GSD trajectories (foam_md.io.trajectory, foam_md.io.gsd): HOOMD's schema, read back by gsd.hoomd
and by foam_md's reader, chosen by the extension of ``[output] trajectory``;
render and plot read them like extended XYZ."""
import json

import gsd.hoomd
import numpy as np
import pytest

from foam_md import bubbles
from foam_md.cell import Cell, hoomd_box, hoomd_lattice

from foam_md.app import cli, config

from foam_md.io import trajectory as trajectories

from foam_md.viz import plots, render
from foam_md.errors import FoamInputError

N = 12
RNG = np.random.default_rng(12)
# a general triclinic cell (no row along x, none in the x-y plane) and a
# left-handed one: both must be turned into HOOMD's form
TRICLINIC = np.array([[6.0, 0.7, -0.4], [0.9, 5.5, 0.3], [-0.6, 0.5, 7.2]])
CELLS = {'triclinic': TRICLINIC, 'left-handed': TRICLINIC[[1, 0, 2]],
         'orthorhombic': np.diag([6.0, 7.0, 8.0]), 'free space': None}


def frames_of(cell, count=3):
  """``count`` frames of N bubbles in ``cell``: positions partly outside the
  cell (the wrap into HOOMD's box must be undone), some bubbles fixed."""
  radii = RNG.uniform(0.7, 1.3, N)
  fixed = RNG.random(N) < 0.4
  template = bubbles.from_arrays(RNG.uniform(-4, 12, (N, 3)), radii, cell, fixed=fixed)
  frames = []
  for step in range(count):
    positions = template.positions + RNG.normal(0, 0.5, (N, 3))
    forces = RNG.normal(0, 1e-3, (N, 3))
    frames.append((7 * step, positions, forces, RNG.normal(-5, 1)))
  return template, frames


def write(path, template, frames):
  writer = trajectories.TrajectoryWriter(path, template)
  for frame in frames:
    writer.write(*frame)
  writer.close()


@pytest.mark.parametrize('kind', CELLS)
def test_round_trip_through_foam_md_and_gsd(tmp_path, kind):
  cell = CELLS[kind]
  template, frames = frames_of(cell)
  path = tmp_path / 'trajectory.gsd'
  write(path, template, frames)

  read = trajectories.read_trajectory(path)
  assert len(read) == len(frames)
  for atoms, (step, positions, forces, energy) in zip(read, frames):
    # float64 chunks: exact up to the rounding of the rotation and the wrap
    np.testing.assert_allclose(atoms.positions, positions, rtol=0, atol=1e-12)
    np.testing.assert_allclose(atoms.get_forces(), forces, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(atoms.arrays['radius'], template.arrays['radius'])
    np.testing.assert_array_equal(atoms.arrays['fixed'], template.arrays['fixed'])
    assert atoms.info['step'] == step
    assert atoms.info['energy'] == energy and atoms.get_potential_energy() == energy
    assert atoms.info['max_force'] == np.linalg.norm(forces, axis=1).max()
    if cell is None:
      assert not atoms.pbc.any()
    else:
      assert atoms.pbc.all()
      np.testing.assert_array_equal(atoms.cell.array, cell)
  assert trajectories.read_trajectory(path, -1).info['step'] == frames[-1][0]
  assert [a.info['step'] for a in trajectories.read_trajectory(path, slice(1, None))] == [7, 14]

  # the same file as HOOMD-based programs read it (gsd.hoomd alone)
  with gsd.hoomd.open(path) as trajectory:
    assert len(trajectory) == len(frames)
    for frame, (step, positions, _, energy) in zip(trajectory, frames):
      p = frame.particles
      assert frame.configuration.step == step
      assert p.position.dtype == np.float64
      np.testing.assert_array_equal(p.diameter, 2 * template.arrays['radius'])
      assert p.types == ['free', 'fixed']
      np.testing.assert_array_equal(p.typeid, template.arrays['fixed'].astype(int))
      assert frame.log['foam_md/energy'][0] == energy
      lx, ly, lz, xy, xz, yz = frame.configuration.box
      lattice = np.array([[lx, 0, 0], [xy * ly, ly, 0], [xz * lz, yz * lz, lz]])
      fractional = p.position @ np.linalg.inv(lattice)
      # every bubble inside HOOMD's box, which is centred on the origin
      assert (fractional >= -0.5 - 1e-6).all() and (fractional <= 0.5 + 1e-6).all()
      if cell is None:
        # the box that just encloses the spheres (box in float32: 1e-6)
        r = template.arrays['radius'][:, None]
        np.testing.assert_allclose(np.diag(lattice), np.ptp(np.vstack([positions - r,
                                                                       positions + r]), axis=0),
                                   rtol=1e-6)
        np.testing.assert_allclose(p.position.max(axis=0) - p.position.min(axis=0),
                                   np.ptp(positions, axis=0), rtol=1e-12)
        continue
      # the same lattice up to a rotation (lengths and angles: Gram matrices)
      # and the same fractional coordinates (shifted by half a cell) modulo 1
      np.testing.assert_allclose(lattice @ lattice.T, cell @ cell.T, rtol=0, atol=1e-5)
      original = positions @ np.linalg.inv(cell) - 0.5
      np.testing.assert_allclose(fractional + p.image, original, rtol=0, atol=1e-6)
      assert (p.image != 0).any()  # the wrap was exercised


def test_hoomd_basis_is_upper_triangular_and_orthogonal():
  for cell in CELLS.values():
    if cell is None:
      continue
    q, lattice = Cell(cell).hoomd_basis()
    np.testing.assert_allclose(q @ q.T, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(cell @ q, lattice, atol=1e-14)
    assert lattice[0, 1] == lattice[0, 2] == lattice[1, 2] == 0
    assert (np.diag(lattice) > 0).all()
    assert np.sign(np.linalg.det(q)) == np.sign(np.linalg.det(cell))
    np.testing.assert_allclose(hoomd_lattice(hoomd_box(lattice)), lattice,
                               atol=1e-14)


def test_a_gsd_file_of_another_program_reads_in_hoomds_frame(tmp_path):
  frame = gsd.hoomd.Frame()
  frame.configuration.step = 40
  frame.configuration.box = [4.0, 5.0, 6.0, 0.5, 0.0, 0.0]
  frame.particles.N = 2
  frame.particles.types = ['A', 'fixed']
  frame.particles.typeid = [0, 1]
  frame.particles.position = [[-1.0, 0.0, 0.5], [1.5, 2.0, -2.5]]
  frame.particles.diameter = [1.0, 3.0]
  with gsd.hoomd.open(tmp_path / 'hoomd.gsd', 'w') as trajectory:
    trajectory.append(frame)
  atoms = trajectories.read_trajectory(tmp_path / 'hoomd.gsd', 0)
  lattice = np.array([[4.0, 0, 0], [2.5, 5.0, 0], [0, 0, 6.0]])
  np.testing.assert_array_equal(atoms.cell.array, lattice)
  # the box's corner, not its centre, at the origin
  np.testing.assert_allclose(atoms.positions, np.array(frame.particles.position)
                             + 0.5 * lattice.sum(axis=0), atol=1e-6)
  np.testing.assert_array_equal(atoms.arrays['radius'], [0.5, 1.5])
  np.testing.assert_array_equal(atoms.arrays['fixed'], [False, True])
  assert atoms.info['step'] == 40 and 'energy' not in atoms.info


def test_bad_trajectory_names_and_files(tmp_path):
  for value, name in ((True, 'trajectory.extxyz'), (False, None), ('frames.gsd', 'frames.gsd'),
                      ('x.EXTXYZ', 'x.EXTXYZ')):
    assert config.Output(trajectory=value).trajectory_file == name
  for value, problem in (('runs/t.gsd', 'without a folder'), ('t.dcd', 'must end in'),
                         ('.gsd', 'must end in'), ('..', 'without a folder')):
    with pytest.raises(FoamInputError, match=f'output.trajectory: .*{problem}'):
      config.Output(trajectory=value)
  (tmp_path / 'broken.gsd').write_bytes(b'not a gsd file' * 20)
  with pytest.raises(FoamInputError, match='not a readable GSD trajectory'):
    trajectories.read_trajectory(tmp_path / 'broken.gsd')
  template, frames = frames_of(None, 1)
  write(tmp_path / 'one.gsd', template, frames)
  with pytest.raises(FoamInputError, match='no frame 3 '):
    trajectories.read_trajectory(tmp_path / 'one.gsd', 3)
  (tmp_path / 'frames.dcd').write_bytes(b'')
  with pytest.raises(FoamInputError, match='not a trajectory'):
    trajectories.read_trajectory(tmp_path / 'frames.dcd')


SCENE = """
[model]
name = "durian"

[structure]
kind = "random"
n_bubbles = 16
liquid_fraction = 0.2
seed = 4

[equilibrate]
max_steps = 60
chunk = 20

[output]
trajectory = "{name}"
frame_every = 10
"""


def test_runs_write_gsd_render_and_plot_read_it_and_reruns_refuse(tmp_path, capsys):
  (tmp_path / 'scene.toml').write_text(SCENE.format(name='frames.gsd'))
  out = tmp_path / 'run'
  assert cli.main(['run', str(tmp_path / 'scene.toml'), '--out', str(out), '--quiet']) in (0, 1)
  results = json.loads((out / 'results.json').read_text())
  frames = trajectories.read_trajectory(out / 'frames.gsd')
  steps = [a.info['step'] for a in frames]
  assert steps[0] == 0 and steps[-1] == results['steps'] and set(range(0, 61, 10)) <= set(steps)
  np.testing.assert_allclose(frames[-1].positions, results['positions'], rtol=0, atol=1e-12)
  np.testing.assert_array_equal(frames[-1].arrays['fixed'], results['fixed'])
  assert frames[-1].info['max_force'] == pytest.approx(results['max_force'], rel=1e-12, abs=1e-15)
  assert not (out / 'trajectory.extxyz').exists()
  assert sum(results['structure_order']['counts'].values()) == 16
  # the last frame is the state of results.json
  scene = render.load_scene(out / 'frames.gsd')
  np.testing.assert_array_equal(scene['positions'], frames[-1].positions)
  assert len(scene['contacts']) == len(results['contacts'])
  assert [p.name for p in plots.plot_run(out)][:3] == ['convergence.png', 'structure.png',
                                                       'summary.png']
  capsys.readouterr()
  # a second run into the same directory refuses, naming the trajectory
  assert cli.main(['run', str(tmp_path / 'scene.toml'), '--out', str(out)]) == 2
  assert 'frames.gsd' in capsys.readouterr().err
  (out / 'results.json').unlink()
  for plot in out.glob('*.png'):
    plot.unlink()
  (out / 'history.csv').unlink()
  assert cli.main(['run', str(tmp_path / 'scene.toml'), '--out', str(out)]) == 2
  assert 'already holds frames.gsd' in capsys.readouterr().err
  assert cli.main(['run', str(tmp_path / 'scene.toml'), '--out', str(out), '--force',
                   '--quiet']) in (0, 1)
  # --force replaced the trajectory: one run's frames, not two
  assert len(trajectories.read_trajectory(out / 'frames.gsd')) == len(frames)


def test_a_sweep_writes_one_gsd_frame_per_point_and_structure_order_opts_out(tmp_path):
  text = SCENE.format(name='trajectory.gsd').replace('frame_every = 10',
                                                     'structure_order = false') + \
      '\n[sweep]\nliquid_fraction = [0.2, 0.25]\n'
  (tmp_path / 'scene.toml').write_text(text)
  cfg = config.load(tmp_path / 'scene.toml')
  from foam_md.app.runner import run_config
  results = run_config(cfg, tmp_path / 'run', log=lambda line: None)
  frames = trajectories.read_trajectory(tmp_path / 'run' / 'trajectory.gsd')
  assert len(frames) == 2
  for atoms, point in zip(frames, results['sweep']):
    np.testing.assert_allclose(atoms.positions, point['positions'], rtol=0, atol=1e-12)
  assert 'structure_order' not in results
