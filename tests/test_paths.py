"""Paths no other test takes: the CLI's exit status 1 and stop_reason, the
Durian pre-relaxation, --force on render and export, neighbour-list overflow
in a periodic cell list, a stale neighbor= argument, the regrowth limit,
float32 runs (scene, minimiser, CLI), the liquid-fraction sweep and sweep.csv,
and the pressure of periodic scenes; each against numbers derived here.
"""
import csv
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax_md import dataclasses

from foam_md import analytic, bubbles, minimize, space, structures

from foam_md.app import cli, config
from foam_md.equilibrate import MAX_REGROWTHS, STOP_REASONS, Equilibrator, LEFT_RANGE
from foam_md.external import HarmonicCage
from foam_md.interaction import Interaction
from foam_md.models import Durian, MorseWitten
from foam_md.app.jobs import start_positions
from foam_md.app.runner import run_config
from foam_md.scene import Scene

PAIR = """
[model]
name = "{model}"

[structure]
kind = "pair"
separation = {separation}

[[external]]
kind = "harmonic_cage"
r0 = {r0}
k = {k}
"""
# Durian pair in the cage k_p (r - r0)^2: r* = (k_p r0 + k_D)/(k_p + k_D), k_D = 1/2
DURIAN_R = lambda r0, k=1.: (k * r0 + 0.5) / (k + 0.5)


def pair_config(model='durian', separation=2.0, r0=0.7, k=1.0, equilibrate=''):
  return PAIR.format(model=model, separation=separation, r0=r0, k=k) + \
      ('\n[equilibrate]\n' + equilibrate if equilibrate else '')


def cli_run(tmp_path, capsys, text, name='run', extra=()):
  path = tmp_path / f'{name}.toml'
  path.write_text(text)
  out = tmp_path / name
  code = cli.main(['run', str(path), '--out', str(out), '--quiet', *extra])
  captured = capsys.readouterr()
  results = json.loads((out / 'results.json').read_text()) if (out / 'results.json').exists() else None
  return code, results, captured


@pytest.fixture(autouse=True)
def _no_disk_cache(monkeypatch):
  # cli.main turns on JAX's persistent cache; keep the tests off ~/.cache
  monkeypatch.setenv('FOAM_MD_CACHE', 'off')


def test_status_1_for_a_run_out_of_steps(tmp_path, capsys):
  code, results, captured = cli_run(tmp_path, capsys, pair_config(equilibrate='max_steps = 3'))
  assert code == 1, captured.err
  assert not results['converged'] and results['valid'] and results['steps'] == 3
  assert results['max_force'] > 1e-3


def test_stop_reason_and_status_1_when_a_run_leaves_the_model(tmp_path, capsys):
  # mw_pressed_pair's cage (k = 5, f* = 2) from touching bubbles: FIRE's first
  # steps overshoot past where the contact equations have a physical
  # solution; the run stops there, before that step, with its reason
  code, results, captured = cli_run(
      tmp_path, capsys, pair_config('morse_witten', 2.0, 0.52983, 5.0, 'force_tol = 1e-10'))
  assert code == 1, captured
  assert results['stop_reason'] == STOP_REASONS[LEFT_RANGE]
  assert not results['converged']
  # the state reported is the last good one: valid, finite
  assert results['valid'] and np.all(np.isfinite(results['positions']))


def test_prerelax_brings_a_deep_overlap_into_the_model():
  # a Morse-Witten pair overlapping by 1.2 R, far outside the model: the
  # runner's start is the Durian r* (within the pre-relaxation tolerance)
  text = pair_config('morse_witten', 0.8, 0.7, 1.0, 'prerelax = true\nforce_tol = 1e-10')
  cfg = config.loads(text)
  lines = []
  scene = Scene(np.array([[-0.4, 0., 0.], [0.4, 0., 0.]]), 1.0, model=MorseWitten(),
                externals=[HarmonicCage(r0=0.7)])
  R = start_positions(scene, cfg, log=lines.append)
  assert len(lines) == 1 and lines[0].startswith('pre-relaxed with Durian springs')
  np.testing.assert_allclose(np.abs(R[:, 0]), DURIAN_R(0.7), atol=1e-7)
  np.testing.assert_array_equal(scene.positions, [[-0.4, 0., 0.], [0.4, 0., 0.]])
  # off: the start is kept; "auto" pre-relaxes random packings only
  for setting in ('false', '"auto"'):
    off = config.loads(text.replace('prerelax = true', f'prerelax = {setting}'))
    assert start_positions(scene, off, log=lines.append) is scene.positions
  assert len(lines) == 1


def test_force_replaces_render_and_export_outputs(tmp_path, capsys):
  code, _, _ = cli_run(tmp_path, capsys, pair_config('durian'))
  assert code == 0
  run = tmp_path / 'run'
  for command, name, magic in (('render', 'pair.png', b'\x89PNG'), ('export', 'pair.glb', b'glTF')):
    out = tmp_path / name
    out.write_bytes(b'keep')
    argv = [command, str(run), '--out', str(out)] + (['--backend', 'matplotlib'] if command == 'render' else [])
    assert cli.main(argv + ['--subdivisions', '1']) == 2
    err = capsys.readouterr().err
    assert 'exists' in err and '--force' in err and len(err.strip().splitlines()) == 1, err
    assert out.read_bytes() == b'keep'
    assert cli.main(argv + ['--subdivisions', '1', '--force']) == 0, capsys.readouterr().err
    assert out.read_bytes().startswith(magic)


def test_periodic_cell_list_overflow_and_a_stale_neighbor_argument():
  # the cage cell of durian_fcc_harmonic_cage (shell at 1.92, see
  # test_scenes.py) in a periodic box with a cell list; the run is handed a
  # stale list, allocated for a dilute gas filling the box, whose cells
  # overflow at the compact cell: it must be replaced, not used
  side = 10.
  centre = np.full(3, side / 2)
  R = structures.fcc_cluster(0.2).positions + centre
  R = R + np.random.default_rng(0).normal(scale=0.03, size=R.shape) * (np.arange(13) > 0)[:, None]
  cage = [HarmonicCage(r0=1.9, center=(side / 2,) * 3)]
  scene = Scene(R, 1.0, [side] * 3, Durian(), cage, neighbor_list=True)
  from foam_md.neighbors import NeighborPolicy
  policy = NeighborPolicy.for_space(scene.space, scene.cutoff, scene.skin)
  assert policy.kwargs['disable_cell_list'] is False     # a cell list
  dilute = np.random.default_rng(1).uniform(0.5, side - 0.5, size=R.shape)
  stale = scene.allocate(dilute)
  assert bool(stale.update(jnp.asarray(R)).did_buffer_overflow)
  eq = scene.equilibrator()
  with_stale = eq.run(R, neighbor=stale)
  plain = eq.run(R)
  assert with_stale.converged and plain.converged and with_stale.reallocations >= 1
  np.testing.assert_allclose(np.asarray(with_stale.position), np.asarray(plain.position), atol=1e-12)
  # no pair was missed: all-pairs forces vanish at the end, same energy
  reference = Scene(R, 1.0, [side] * 3, Durian(), cage, neighbor_list=False)
  end = np.asarray(with_stale.position)
  assert np.linalg.norm(reference.forces(end), axis=1).max() < 1e-9
  assert reference.analyse(end).energy['total'] == pytest.approx(with_stale.energy, rel=1e-12)
  r = np.linalg.norm(end[1:] - end[0], axis=1)
  assert np.all(r > 1.9) and len(reference.analyse(end).contacts) >= 12


@dataclasses.dataclass
class AlwaysFull:
  """A state that never has room: overflow every time, whatever its capacity
  (a traced leaf, so that growing it does not recompile the chunk)."""
  capacity: jnp.ndarray

  @property
  def overflow(self):
    return jnp.ones((), bool)

  @property
  def out_of_range(self):
    return jnp.zeros((), bool)


def test_regrowth_gives_up_after_the_limit():
  sizes = []

  def init(R, neighbor=None, capacity=None):
    sizes.append(capacity)
    return AlwaysFull(8 if capacity is None else capacity)

  def apply(R, state, neighbor=None, **kwargs):
    return 0.5 * jnp.sum(R ** 2), state
  eq = Equilibrator(Interaction(init, apply), space.free_space().shift, jnp.ones(2))
  with pytest.raises(RuntimeError, match='overflows however large'):
    eq.run(jnp.array([[1., 0., 0.], [-1., 0., 0.]]))
  grown = [int(s) for s in sizes if s is not None]
  assert len(grown) == MAX_REGROWTHS == 10
  assert all(b > a for a, b in zip(grown, grown[1:]))   # it really grew each time


# ------------------------------------------------------------------ float32
def _float32_pair(model, r0=0.7):
  return Scene(structures.bubble_pair(2.0).positions, 1.0, model=model,
               externals=[HarmonicCage(r0=r0)])


def test_float32_scene_runs():
  method = 'fire'
  with jax.enable_x64(False):
    # (force_tol 1e-5 in float32 over a stiffness of 3: |r - r*| <~ 4e-6)
    # (Morse-Witten in float32: test_float32_cli)
    for model, r_star, tol in ((Durian(), 0.8, 5e-6),):
      result = _float32_pair(model).equilibrate(method=method)
      R = np.asarray(result.position)
      assert result.position.dtype == jnp.float32 and result.converged, (model, result.stop_reason)
      np.testing.assert_allclose(np.abs(R[:, 0]), r_star, rtol=0, atol=tol)
  assert abs(DURIAN_R(0.7) - 0.8) < 1e-15 and abs(analytic.morse_witten_cage(0.7).position - 0.89615) < 1e-5


def test_float32_minimiser_jax_md_style():
  # the FIRE minimiser of foam_md.minimize stepped by hand (lax.fori_loop)
  with jax.enable_x64(False):
    scene = _float32_pair(Durian())
    force_fn = minimize.force_function(scene._minimised, scene.free)
    init_fn, apply_fn = minimize.minimizer('fire', force_fn, scene.space.shift, jnp.asarray(scene.radii))
    R0 = jnp.asarray(scene.positions, jnp.float32)
    state = init_fn(R0, scene._minimised.init(R0))
    state = jax.jit(lambda s: jax.lax.fori_loop(0, 2000, lambda i, s: apply_fn(s), s))(state)
    R = np.asarray(state.position)
    assert R.dtype == np.float32
    np.testing.assert_allclose(np.abs(R[:, 0]), 0.8, rtol=0, atol=5e-6)


def test_float32_cli(tmp_path, capsys):
  try:
    with jax.enable_x64(False):
      code, results, captured = cli_run(tmp_path, capsys, pair_config(
          'morse_witten', equilibrate='float32 = true'))
  finally:
    # cli.main sets jax_enable_x64 for the whole process (cli.use_float64):
    # restore the session's float64 for conftest.py's guard and later tests
    jax.config.update('jax_enable_x64', True)
  assert code == 0, captured.err
  assert captured.err == '', captured.err    # no dtype warnings
  r = abs(results['positions'][1][0])
  assert r == pytest.approx(analytic.morse_witten_cage(0.7).position, abs=1e-4)
  assert results['max_force'] <= 1e-4 and results['converged'] and results['valid']


# --------------------------------------------- sweeps, periodic pressure
def durian_fcc_pressure(phi, n=32):
  # 6 contacts per bubble, each f = k_D (2 - d), k_D = 1/2: P = sum_c f_c d_c / (3V)
  d = structures.nn_distance(phi)
  volume = n / 4 * (np.sqrt(2) * d) ** 3     # 4 bubbles per cubic cell of side sqrt(2) d
  return 6 * n * 0.5 * max(2 - d, 0.) * d / (3 * volume), d, volume


def test_liquid_fraction_sweep_and_sweep_csv(tmp_path):
  # a Durian fcc crystal (32 bubbles) at three liquid fractions (the last,
  # 0.3, past fcc's unjamming at 1 - pi/sqrt(18) = 0.26: no contacts), each in
  # equilibrium where it starts: the virial pressure, and the energy of
  # 6 N contacts of (k_D/2) delta^2 each (k_D = 1/2, delta = 2 - d)
  text = ('[model]\nname = "durian"\n[structure]\nkind = "fcc_crystal"\nrepeat = [2, 2, 2]\n'
          '[sweep]\nliquid_fraction = [0.15, 0.2, 0.3]\n')
  results = run_config(config.loads(text), tmp_path / 'run', log=lambda *_: None)
  assert results['converged'] and results['valid']
  points = results['sweep']
  assert [p['liquid_fraction'] for p in points] == [0.15, 0.2, 0.3]
  with open(tmp_path / 'run' / 'sweep.csv') as stream:
    rows = list(csv.DictReader(stream))
  assert [float(row['liquid_fraction']) for row in rows] == [0.15, 0.2, 0.3]
  for p, row in zip(points, rows):
    pressure, d, _ = durian_fcc_pressure(p['liquid_fraction'])
    assert p['converged'] and p['valid']
    assert p['energy']['total'] == pytest.approx(32 * 6 * 0.25 * max(2 - d, 0.) ** 2, rel=1e-10)
    assert p['pressure'] == pytest.approx(pressure, rel=1e-10)
    assert float(row['pressure']) == pytest.approx(pressure, rel=1e-10)
    assert float(row['energy_total']) == pytest.approx(p['energy']['total'], rel=1e-12)
  assert points[0]['pressure'] > points[1]['pressure'] > 0 == points[2]['pressure']


def test_pressure_of_periodic_scenes():
  # Scene.analyse of fcc crystals: Durian against the formula above,
  # Morse-Witten against foam_md.analytic.fcc (physics.md item 4)
  phi = 0.2
  R, radii, box = bubbles.to_arrays(structures.fcc_crystal(phi, (2, 2, 2)))
  pressure, d, volume = durian_fcc_pressure(phi)
  assert abs(np.linalg.det(box)) == pytest.approx(volume, rel=1e-12)
  assert Scene(R, radii, box, Durian()).analyse(R).pressure == pytest.approx(pressure, rel=1e-12)
  mw = Scene(R, radii, box, MorseWitten()).analyse(R)
  assert mw.valid
  assert mw.pressure == pytest.approx(analytic.fcc(phi).pressure, rel=1e-9)
  assert mw.energy['total'] / 32 == pytest.approx(analytic.fcc(phi).energy, rel=1e-9)
