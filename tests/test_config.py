"""Configs as typed data: every shipped config decodes, defaults are the
documented ones, every error is one line naming the key, the same structs
serve TOML and Python, and [output] frame_every records frames without
changing the chunk length."""
import json
from pathlib import Path

import msgspec
import numpy as np
import pytest
import ase.io

from foam_md.app import cli, config
from foam_md.app.config import Config, Equilibrate, FccCluster, Output, Pair, Sweep
from foam_md.errors import FoamInputError
from foam_md.external import Gravity, HarmonicCage
from foam_md.models import Durian, MorseWitten
from foam_md.walls import Wall

CONFIGS = Path(__file__).resolve().parent.parent / 'configs'
MINIMAL = '[model]\nname = "durian"\n[structure]\nkind = "pair"\n'
PAIR = MINIMAL + '[[external]]\nkind = "harmonic_cage"\nr0 = 0.7\n'


@pytest.mark.parametrize('path', sorted(CONFIGS.glob('*.toml')), ids=lambda p: p.stem)
def test_every_shipped_config_decodes_and_round_trips(path):
  cfg = config.load(path)
  assert isinstance(cfg, Config)
  # what results.json records decodes back to the same config
  assert msgspec.convert(msgspec.to_builtins(cfg), Config) == cfg


def test_defaults_are_the_documented_ones():
  cfg = config.loads(MINIMAL)
  assert cfg.model == Durian() and (cfg.model.k, cfg.model.alpha) == (0.5, 2.0)
  assert cfg.model.force_threshold == 0.5
  assert cfg.structure == Pair() and (cfg.structure.separation, cfg.structure.radii) == (2.0, 1.0)
  assert (cfg.structure.fixed, cfg.structure.displace) == (None, None)
  assert cfg.external == ()
  assert cfg.equilibrate == Equilibrate(
      method='fire', force_tol=None, max_steps=100_000, chunk=500, dt=None, step=None,
      neighbor_list='auto', skin=0.2, float32=False, prerelax='auto')
  assert cfg.sweep == Sweep(r0=None, liquid_fraction=None, batch=False)
  assert cfg.sweep.parameter is None and cfg.sweep.values == []
  assert cfg.output == Output(trajectory=True, frame_every=None)
  mw = MorseWitten()
  assert (mw.margin, mw.tol, mw.max_iterations, mw.force_threshold, mw.step_tol) == (
      0.2, None, 50, 0.5, 1e-3)
  assert (HarmonicCage().r0, HarmonicCage().k, HarmonicCage().center) == (1.0, 1.0, (0, 0, 0))
  assert Wall((0., 0., 2.)).offset == 0.0 and Wall((0., 0., 2.)).normal == (0., 0., 1.)
  assert Gravity(bond_number=0.1).up == (0., 0., 1.)
  kinds = {'fcc_cluster': {'shells': 1, 'n_bubbles': None, 'spacing': None},
           'fcc_crystal': {'repeat': (1, 1, 1)},
           'random': {'polydispersity': 0.0, 'seed': 0},
           'file': {'index': -1}}
  extra = {'fcc_crystal': 'liquid_fraction = 0.2\n',
           'random': 'n_bubbles = 4\nliquid_fraction = 0.3\n', 'file': 'path = "x.extxyz"\n'}
  for kind, defaults in kinds.items():
    s = config.loads(MINIMAL.replace('"pair"', f'"{kind}"\n' + extra.get(kind, ''))).structure
    assert {key: getattr(s, key) for key in defaults} == defaults, kind
  # a cluster given neither spacing nor liquid fraction is built at 0.2
  np.testing.assert_array_equal(FccCluster().build().positions,
                                FccCluster(liquid_fraction=0.2).build().positions)


def test_a_toml_integer_reaches_the_run_as_a_float(tmp_path):
  cfg = config.loads(PAIR + '[equilibrate]\ndt = 1\nskin = 1\n')
  assert type(cfg.equilibrate.dt) is float and type(cfg.equilibrate.skin) is float
  assert type(Equilibrate(dt=1).dt) is float  # the same from Python
  from foam_md.app.runner import run_config
  results = run_config(cfg, tmp_path / 'run', log=lambda *_: None)
  assert type(results['config']['equilibrate']['dt']) is float


ERRORS = [
    ('unknown key', MINIMAL + 'radius = 2.0\n',
     'structure.radius: unknown key (known: radii, fixed, displace, separation)'),
    ('unknown table', MINIMAL + '[solver]\nx = 1\n', 'solver: unknown table'),
    ('missing table', '[structure]\nkind = "pair"\n', '[model]: missing table'),
    ('missing tag', '[model]\n[structure]\nkind = "pair"\n', 'model.name: missing'),
    ('missing key', MINIMAL.replace('"pair"', '"random"\nliquid_fraction = 0.3'),
     'structure.n_bubbles: missing (needed for kind = "random")'),
    ('missing key of an external', MINIMAL + '[[external]]\nkind = "gravity"\n',
     'external[0].bond_number: missing (needed for kind = "gravity")'),
    ('wrong type', MINIMAL + '[equilibrate]\nchunk = 2.5\n',
     'equilibrate.chunk: expected an integer, got 2.5'),
    ('wrong type of a table', 'sweep = 3\n' + MINIMAL, 'sweep: expected a table, got 3'),
    ('out of range', MINIMAL.replace('"durian"', '"durian"\nk = -1'),
     'model.k: must be > 0, got -1'),
    ('out of range in a list', PAIR + '[sweep]\nliquid_fraction = [0.2, 1.5]\n',
     'sweep.liquid_fraction[1]: must be < 1, got 1.5'),
    ('not finite', PAIR.replace('r0 = 0.7', 'r0 = 0.7\ncenter = [0.0, inf, 0.0]'),
     'external[0].center[1]: expected a finite number, got inf'),
    ('wrong length', MINIMAL.replace('"pair"', '"fcc_crystal"\nliquid_fraction = 0.2\n'
                                     'repeat = [2, 2]'),
     'structure.repeat: expected a list of length 3, got [2, 2]'),
    ('unknown tag', MINIMAL.replace('"pair"', '"bcc_crystal"'),
     "structure.kind: unknown value 'bcc_crystal' (use one of positions, fcc_cluster"),
    ('unknown value', MINIMAL + '[equilibrate]\nneighbor_list = "yes"\n',
     "equilibrate.neighbor_list: unknown value 'yes' (use one of true, false, auto)"),
    ('key of another model', MINIMAL.replace('"durian"', '"durian"\nmargin = 0.1'),
     'model.margin: not a key of model "durian" (use alpha, force_threshold, k)'),
    ('rule of a struct', MINIMAL + '[[external]]\nkind = "wall"\nnormal = [0.0, 0.0, 0.0]\n',
     'external[0].normal: must not be the zero vector'),
    ('rule across tables', MINIMAL + '[sweep]\nr0 = [0.5]\n',
     'sweep.r0: needs an [[external]] of kind "harmonic_cage"'),
    ('radii list of a lattice', MINIMAL.replace('"pair"', '"fcc_cluster"\nradii = [1.0, 1.0]'),
     'structure.radii: a list of radii needs kind = "positions" or "pair", not "fcc_cluster"'),
    ('radii count', MINIMAL + 'radii = [1.0, 1.0, 1.0]\n',
     'structure.radii: 3 radii for 2 bubbles'),
    ('bad TOML', '[model\n', 'scene.toml: not valid TOML'),
    # magnitudes that overflow: lengths within 1e6 R0, other numbers within 1e12
    ('huge position', MINIMAL.replace('"pair"', '"positions"\npositions = [[0, 0, 0], [1e308, 0, 0]]'),
     'structure.positions[1][0]: must be at most 1e+06 R0 (a length) in magnitude, got 1e+308'),
    ('huge separation', MINIMAL + 'separation = 1e308\n',
     'structure.separation: must be at most 1e+06 R0'),
    ('huge radius', MINIMAL + 'radii = 1e308\n', 'structure.radii: must be at most 1e+06 R0'),
    ('tiny radius', MINIMAL + 'radii = 1e-300\n', 'structure.radii: bubble 0 has radius 1e-300'),
    ('huge box', MINIMAL.replace('"pair"', '"positions"\npositions = [[0, 0, 0]]\n'
                                 'box = [1e308, 10, 10]'), 'structure.box[0]: must be at most 1e+06'),
    ('negative box side', MINIMAL.replace('"pair"', '"positions"\npositions = [[0, 0, 0]]\n'
                                          'box = [-6, 6, 6]'),
     'structure.box: sides must be > 0, got [-6.0, 6.0, 6.0]'),
    ('flat cell', MINIMAL.replace('"pair"', '"positions"\npositions = [[0, 0, 0]]\n'
                                  'box = [[6, 0, 0], [0, 6, 0], [6, 6, 0]]'),
     'structure.box: the cell [[6.0, 0.0, 0.0], [0.0, 6.0, 0.0], [6.0, 6.0, 0.0]] has zero volume'),
    ('huge cage k', PAIR + 'k = 1e308\n', 'external[0].k: must be at most 1e+12 in magnitude'),
    ('huge Bond number', MINIMAL + '[[external]]\nkind = "gravity"\nbond_number = 1e308\n',
     'external[0].bond_number: must be at most 1e+12'),
    ('huge exponent', MINIMAL.replace('"durian"', '"durian"\nalpha = 1e6'),
     'model.alpha: must be <= 10, got 1000000.0'),
    # counts within int32 with room for a sum (what jit and XLA take)
    ('huge iteration count', MINIMAL.replace('"durian"', '"morse_witten"\n'
                                             'max_iterations = 100000000000000000000'),
     'model.max_iterations: must be at most 1e+09 in magnitude (int32), got 100000000000000000000'),
    ('huge step count', MINIMAL + '[equilibrate]\nmax_steps = 9223372036854775807\n',
     'equilibrate.max_steps: must be at most 1e+09'),
    ('huge chunk', MINIMAL + '[equilibrate]\nchunk = 9223372036854775807\n',
     'equilibrate.chunk: must be <= 1e+06, got 9223372036854775807'),
    ('negative seed', MINIMAL.replace('"pair"', '"random"\nn_bubbles = 4\nliquid_fraction = 0.3\n'
                                      'seed = -1'), 'structure.seed: must be >= 0, got -1'),
    # sizes that do not fit, refused before anything is allocated
    ('too many bubbles', MINIMAL.replace('"pair"', '"fcc_cluster"\nn_bubbles = 1000000000000'),
     'structure.n_bubbles: must be at most 1e+09'),
    ('too many repeats', MINIMAL.replace('"pair"', '"fcc_crystal"\nliquid_fraction = 0.2\n'
                                         'repeat = [1000, 1000, 1000]'),
     'structure.repeat: makes about 4e+09 bubbles; at most 1e+07 bubbles fit in memory'),
    ('too many shells', MINIMAL.replace('"pair"', '"fcc_cluster"\nshells = 100000'),
     'structure.shells: makes about 6e+15 bubbles'),
    ('too much memory', MINIMAL.replace('"durian"', '"morse_witten"').replace(
        '"pair"', '"random"\nn_bubbles = 9000000\nliquid_fraction = 0.2'),
     'structure.n_bubbles: a run of 9e+06 bubbles would need about 503 GiB; at most 256 GiB'),
    ('too many frames a chunk', MINIMAL.replace('"pair"', '"random"\nn_bubbles = 1000000\n'
                                                'liquid_fraction = 0.2') +
     '[equilibrate]\nchunk = 1000000\n[output]\nframe_every = 1\n',
     'output.frame_every: 1000001 frames a chunk of 1e+06 bubbles would need about'),
    ('huge cell list', MINIMAL.replace('"pair"', '"positions"\npositions = [[0, 0, 0]]\n'
                                       'box = [1e6, 1e6, 1e6]') +
     '[equilibrate]\nneighbor_list = true\n',
     'structure.box: a cell list of 9.39e+16 cells would need about 5.6e+09 GiB'),
    ('all pairs of many bubbles', MINIMAL.replace('"pair"', '"random"\nn_bubbles = 1000000\n'
                                                  'liquid_fraction = 0.2') +
     '[equilibrate]\nneighbor_list = false\n', 'a run of 1e+06 bubbles would need about 5.96e+04 GiB'),
    # tolerances the Morse-Witten contact solve cannot reach, in both precisions
    ('unreachable force tolerance', MINIMAL.replace('"durian"', '"morse_witten"') +
     '[equilibrate]\nforce_tol = 1e-12\n',
     'equilibrate.force_tol: 1e-12 is below what a Morse-Witten solve to model.tol (default in '
     'float64) = 1e-12 resolves; use equilibrate.force_tol >= 1e-11 (10 x model.tol)'),
    ('unreachable force tolerance, float32', MINIMAL.replace('"durian"', '"morse_witten"') +
     '[equilibrate]\nforce_tol = 1e-5\nfloat32 = true\n',
     'model.tol (default in float32) = 1e-05 resolves; use equilibrate.force_tol >= 0.0001'),
    ('unreachable force tolerance, given tol', MINIMAL.replace('"durian"', '"morse_witten"\n'
                                                               'tol = 1e-8') +
     '[equilibrate]\nforce_tol = 1e-8\n', 'solve to model.tol = 1e-08 resolves'),
]


@pytest.mark.parametrize('text,message', [e[1:] for e in ERRORS], ids=[e[0] for e in ERRORS])
def test_each_error_is_one_line_naming_the_key(tmp_path, text, message):
  path = tmp_path / 'scene.toml'
  path.write_text(text)
  with pytest.raises(FoamInputError) as error:
    config.load(path)
  assert message in str(error.value) and '\n' not in str(error.value)


def test_a_reachable_tolerance_is_accepted_and_the_default_adapts():
  mw = MINIMAL.replace('"durian"', '"morse_witten"')
  config.loads(mw + '[equilibrate]\nforce_tol = 1e-11\n')
  config.loads(mw.replace('"morse_witten"', '"morse_witten"\ntol = 1e-13') +
               '[equilibrate]\nforce_tol = 1e-12\n')
  config.loads(MINIMAL + '[equilibrate]\nforce_tol = 1e-14\n')  # Durian has no solve
  # without a force_tol, a Morse-Witten run takes the solve's floor where it
  # is above the precision's default (float32: 10 x 1e-5); Durian the default
  model = config.loads(mw).model
  assert model.default_force_tol(np.float32) == pytest.approx(1e-4)
  assert model.default_force_tol(np.float64) == pytest.approx(1e-10)
  assert config.loads(MINIMAL).model.default_force_tol(np.float32) == pytest.approx(1e-5)


def test_a_directory_is_not_a_config_file(tmp_path, capsys):
  assert cli.main(['run', str(tmp_path)]) == 2
  assert capsys.readouterr().err.strip() == f'foam-md: error: {tmp_path}: is a directory, not a config file'
  path = tmp_path / 'scene.toml'
  path.write_text(MINIMAL.replace('"pair"', f'"file"\npath = "{tmp_path}"'))
  with pytest.raises(FoamInputError, match='structure.path: .* is a directory, not a structure file'):
    config.load(path).structure.build()


def test_a_binary_file_is_one_line(tmp_path, capsys):
  path = tmp_path / 'scene.toml'
  path.write_bytes(b'\x89PNG\r\n\x1a\n\x00\x00')
  assert cli.main(['run', str(path), '--out', str(tmp_path / 'run')]) == 2
  err = capsys.readouterr().err
  assert err.strip() == f'foam-md: error: {path}: not a UTF-8 text file (byte 0 is 0x89)'
  assert not (tmp_path / 'run').exists()


def test_the_same_structs_serve_toml_and_python():
  with pytest.raises(FoamInputError, match=r'^morse_witten\.margin: must be >= 0, got -1$'):
    MorseWitten(margin=-1)
  with pytest.raises(FoamInputError, match=r'^model\.margin: must be >= 0, got -1$'):
    config.loads(MINIMAL.replace('"durian"', '"morse_witten"\nmargin = -1'))
  with pytest.raises(FoamInputError, match=r'^sweep\.r0\[1\]: must be >= 0, got -1$'):
    Sweep(r0=[0.5, -1])
  with pytest.raises(FoamInputError, match=r"^equilibrate\.method: unknown value 'bfgs'"):
    Equilibrate(method='bfgs')
  built = Config(model=Durian(), structure=Pair(), external=[HarmonicCage(r0=0.7)],
                 sweep=Sweep(r0=0.5))
  assert built == config.loads(PAIR + '[sweep]\nr0 = 0.5\n')
  assert built.external == (HarmonicCage(r0=0.7),) and built.sweep.r0 == [0.5]


def test_frame_every_records_frames_without_changing_the_chunk(tmp_path, capsys):
  path = tmp_path / 'scene.toml'
  path.write_text(PAIR + '[equilibrate]\nforce_tol = 1e-12\nchunk = 20\n'
                  '[output]\nframe_every = 5\n')
  out = tmp_path / 'run'
  assert cli.main(['run', str(path), '--out', str(out), '--quiet']) == 0
  steps = json.loads((out / 'results.json').read_text())['steps']
  assert steps > 40
  frames = [a.info['step'] for a in ase.io.read(out / 'trajectory.extxyz', index=':')]
  expected = list(range(0, steps + 1, 5))
  assert frames == expected + ([steps] if steps % 5 else [])
  # energies are evaluated at each chunk's end: the chunks are 20 steps long
  history = np.genfromtxt(out / 'history.csv', delimiter=',', names=True)
  logged = history['step'][np.isfinite(history['energy'])].astype(int).tolist()
  assert logged == list(range(0, steps, 20)) + [steps]


def test_an_evaluation_exits_0_and_says_so(tmp_path, capsys):
  path = tmp_path / 'scene.toml'
  path.write_text(PAIR + '[equilibrate]\nmax_steps = 0\n')
  assert cli.main(['run', str(path), '--out', str(tmp_path / 'run')]) == 0
  out = capsys.readouterr().out
  assert 'durian, 2 bubbles: evaluated, max force' in out and 'NOT converged' not in out
  results = json.loads((tmp_path / 'run' / 'results.json').read_text())
  assert results['steps'] == 0 and not results['converged'] and results['valid']
  assert results['config_path'] == str(path) and results['config']['equilibrate']['max_steps'] == 0
  # a run that stops short of converging is a failure
  path.write_text(PAIR + '[equilibrate]\nmax_steps = 3\n')
  assert cli.main(['run', str(path), '--out', str(tmp_path / 'short')]) == 1
  assert 'NOT converged in 3 steps' in capsys.readouterr().out
