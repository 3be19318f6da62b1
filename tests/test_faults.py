"""Runs killed at random moments leave a trajectory that reads back whole
(issue 13, "Reliability": a torn trajectory; issue 12: in both formats,
extended XYZ and GSD).

`foam-md run` runs in a child process on a scene that writes a frame every
step (300 bubbles of a random Durian packing: a frame is ~45 kB, several
buffers' worth, so a frame written line by line reaches the file in pieces).
Each kill comes after a seeded random delay, at the next moment the file is
seen growing: inside a burst of writes, where a torn frame would be made
(killed at a purely random moment, 4 kills of a writer that tears missed it).
Every run of a test shares one compilation cache, so only the first compiles.
"""
import json
import math
import os
import random
import signal
import subprocess
import sys
import time

import ase.io
import gsd.hoomd
import numpy as np
import pytest

from foam_md.io.trajectory import read_trajectory

N_BUBBLES = 300
SCENE = f"""
[model]
name = "durian"

[structure]
kind = "random"
n_bubbles = {N_BUBBLES}
liquid_fraction = 0.2
seed = 3

[equilibrate]
# all pairs: 300 bubbles need no neighbour list (and jax-md's list warns on stderr)
neighbor_list = false
# never reached: the run goes on writing frames until it is killed
force_tol = 1e-15
max_steps = 20000
chunk = 100

[output]
frame_every = 1
"""


@pytest.fixture(scope='module')
def scene(tmp_path_factory):
  path = tmp_path_factory.mktemp('faults')
  (path / 'scene.toml').write_text(SCENE)
  (path / 'gsd.toml').write_text(SCENE + 'trajectory = "trajectory.gsd"\n')
  return path


def start(scene, name, config='scene.toml'):
  env = dict(os.environ, FOAM_MD_CACHE=str(scene / 'cache'))
  out = scene / name
  proc = subprocess.Popen([sys.executable, '-m', 'foam_md.app.cli', 'run', str(scene / config),
                           '--out', str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          text=True, env=env)
  return proc, out


def wait_for_frames(proc, path, timeout=120.0):
  """Return once ``path`` exists and has grown after its first write (the run
  is past compiling and writing frames as it goes)."""
  t0, first = time.monotonic(), None
  while time.monotonic() - t0 < timeout:
    if proc.poll() is not None:
      pytest.fail(f'the run ended (status {proc.returncode}) before it was killed: '
                  f'{proc.communicate()[1][-2000:]}')
    size = path.stat().st_size if path.exists() else 0
    if size and first is None:
      first = size
    elif first is not None and size > first:
      return
    time.sleep(0.02)
  proc.kill()
  pytest.fail(f'{path} did not grow within {timeout} s')


def kill_while_writing(proc, path, delay, sig):
  """Send ``sig`` ``delay`` seconds on, as soon as ``path`` is seen growing."""
  time.sleep(delay)
  size, t0 = path.stat().st_size, time.monotonic()
  while path.stat().st_size == size and time.monotonic() - t0 < 10 and proc.poll() is None:
    time.sleep(0.001)
  proc.send_signal(sig)


def check_trajectory(path):
  """Every frame in the file reads back whole; returns the frames."""
  text = path.read_text()
  started = text.count('step=')  # each frame's comment line carries its step
  try:
    frames = ase.io.read(path, ':', format='extxyz')
  except Exception as error:
    tail = text.splitlines()[-3:]
    pytest.fail(f'ase.io.read fails on the trajectory ({started} frames started, '
                f'{len(text)} bytes; last lines {tail}): {type(error).__name__}: {error}')
  assert len(frames) == started, f'{len(frames)} frames read of {started} written'
  assert frames, 'no frame was written'
  steps = [atoms.info['step'] for atoms in frames]
  # a frame is recorded at step 0, each step, and again at each chunk's end
  # (the same step twice at most)
  assert all(b >= a for a, b in zip(steps, steps[1:])), f'steps go back: {steps[:20]}...'
  assert steps[-1] > 0
  for n, atoms in enumerate(frames):
    assert len(atoms) == N_BUBBLES, f'frame {n} (step {steps[n]}) has {len(atoms)} bubbles'
    assert np.isfinite(atoms.positions).all(), f'frame {n} has non-finite positions'
    assert 'radius' in atoms.arrays, f'frame {n} has no radius array'
    assert (atoms.arrays['radius'] > 0).all()
  return frames


def test_a_run_killed_at_random_moments_leaves_a_trajectory_that_reads_back_whole(scene):
  rng = random.Random(13)  # the moments are drawn, but the same each time
  for kill in range(4):
    proc, out = start(scene, f'killed{kill}')
    wait_for_frames(proc, out / 'trajectory.extxyz')
    kill_while_writing(proc, out / 'trajectory.extxyz', rng.uniform(0.0, 1.0), signal.SIGKILL)
    proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGKILL, f'the run ended by itself ({proc.returncode})'
    check_trajectory(out / 'trajectory.extxyz')


def check_gsd_trajectory(path):
  """Every frame of a GSD file reads back whole, none lost in between;
  returns the frames."""
  # the appender outlives the run by the frame it was writing: wait for it
  size, t0 = -1, time.monotonic()
  while path.stat().st_size != size and time.monotonic() - t0 < 30:
    size = path.stat().st_size
    time.sleep(0.5)
  with gsd.hoomd.open(path) as trajectory:
    n = len(trajectory)
    for k in range(n):
      for chunk in ('log/foam_md/energy', 'log/foam_md/max_force', 'log/foam_md/cell',
                    'log/particles/foam_md/force'):
        assert trajectory.file.chunk_exists(frame=k, name=chunk), f'frame {k} lacks {chunk}'
  frames = read_trajectory(path)
  assert len(frames) == n > 0
  steps = [atoms.info['step'] for atoms in frames]
  assert all(b >= a for a, b in zip(steps, steps[1:])), f'steps go back: {steps[:20]}...'
  # a frame every step: each step from 0 to the last is there
  assert set(steps) == set(range(steps[-1] + 1)), 'frames are missing'
  assert steps[-1] > 0
  for n, atoms in enumerate(frames):
    assert len(atoms) == N_BUBBLES, f'frame {n} (step {steps[n]}) has {len(atoms)} bubbles'
    assert np.isfinite(atoms.positions).all(), f'frame {n} has non-finite positions'
    assert (atoms.arrays['radius'] > 0).all()
    assert np.isfinite(atoms.info['energy']) and np.isfinite(atoms.get_forces()).all()
  return frames


def test_a_gsd_run_killed_at_random_moments_leaves_a_trajectory_that_reads_back_whole(scene):
  rng = random.Random(12)
  for kill in range(2):
    proc, out = start(scene, f'gsd_killed{kill}', 'gsd.toml')
    wait_for_frames(proc, out / 'trajectory.gsd')
    kill_while_writing(proc, out / 'trajectory.gsd', rng.uniform(0.0, 1.0), signal.SIGKILL)
    proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGKILL, f'the run ended by itself ({proc.returncode})'
    check_gsd_trajectory(out / 'trajectory.gsd')
    assert not (out / 'trajectory.extxyz').exists()


def test_sigint_ends_a_run_with_one_line_and_writes_results_and_history(scene):
  proc, out = start(scene, 'interrupted')
  wait_for_frames(proc, out / 'trajectory.extxyz')
  kill_while_writing(proc, out / 'trajectory.extxyz', random.Random(7).uniform(0.2, 1.0),
                     signal.SIGINT)
  try:
    _, err = proc.communicate(timeout=60)
  except subprocess.TimeoutExpired:
    proc.kill()
    pytest.fail('the run did not end within 60 s of SIGINT')
  assert 'Traceback' not in err, err[-3000:]
  lines = err.splitlines()
  assert len(lines) == 1, f'{len(lines)} stderr lines, not 1: {err[-3000:]!r}'
  # interrupted is not "did what was asked", and not bad input
  assert proc.returncode not in (0, 2), proc.returncode
  results_path = out / 'results.json'
  assert results_path.exists(), f'no results.json after SIGINT (files: ' \
      f'{sorted(p.name for p in out.iterdir())})'
  results = json.loads(results_path.read_text())
  assert results.get('interrupted') is True or \
      'interrupt' in str(results.get('stop_reason') or '').lower(), \
      f'results.json is not marked interrupted: interrupted={results.get("interrupted")!r}, ' \
      f'stop_reason={results.get("stop_reason")!r}'
  assert not results['converged']
  assert np.isfinite(np.asarray(results['positions'], float)).all()
  assert math.isfinite(results['max_force'])
  history = (out / 'history.csv').read_text().splitlines()
  assert history[0] == 'step,max_force,mean_force,energy' and len(history) > 1
  frames = check_trajectory(out / 'trajectory.extxyz')
  # the run stopped where the results say: no frame past the last step
  assert frames[-1].info['step'] <= results['steps'] + 1
