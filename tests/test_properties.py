"""Property-based contract of ``foam-md run`` (issue 13, "Reliability").

Every config, valid or not, ends in one of two ways:

- exit 2 with exactly one stderr line ``foam-md: error: ...`` naming the key
  (or the bubble, or the file), no traceback, nothing written; or
- a run (exit 0 or 1) whose ``results.json`` holds only finite numbers and
  whose ``valid`` is true only for a physical state (no centre beyond a wall,
  contact forces >= 0), ``converged`` only below ``force_tol``, and whose
  exit status follows converged / valid as the README states.

Configs are generated as Python data and written as TOML by a small writer
below (it writes ``nan``, ``inf`` and integers of any size, which a library
writer would refuse). Runs call ``foam_md.app.cli.main`` in this process: JAX
bakes radii, spring constants and tolerances into the compiled program, so
each new value costs a compilation (2-3 s Durian, ~10 s Morse-Witten on 2
cores); the valid runs therefore draw those from a few values and vary
positions, separations, displacements and step counts freely (inputs of the
program, no recompilation). Sizes that could abort or exhaust the process
(10^12 bubbles, 2^63 - 1 steps) run in a child process with a memory limit.
"""
import itertools
import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest
from hypothesis.errors import InvalidArgument
from hypothesis import HealthCheck, Phase, given, note, settings, strategies as st

from foam_md.app import cli

ERROR_PREFIX = 'foam-md: error: '
# capsys and the session folder are reused across examples on purpose: each
# example reads its own output back with readouterr() and writes its own files
COMMON = dict(deadline=None, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                     HealthCheck.data_too_large])
# a failing run is reported as drawn: shrinking a run would compile program after program
NO_SHRINK = dict(COMMON, phases=[Phase.explicit, Phase.generate])
RAN = []  # (family, exit status) of every valid example that got to run; see the last test
_serial = itertools.count()


# -- TOML writer -----------------------------------------------------------------

class Raw(str):
  """A value written into the TOML text as it is (e.g. a bare word)."""


def toml_value(value) -> str:
  if isinstance(value, Raw):
    return str(value)
  if isinstance(value, bool):
    return 'true' if value else 'false'
  if isinstance(value, int):
    return str(value)
  if isinstance(value, float):
    if math.isnan(value):
      return 'nan'
    if math.isinf(value):
      return 'inf' if value > 0 else '-inf'
    return repr(value)
  if isinstance(value, str):
    return json.dumps(value, ensure_ascii=False)  # a TOML basic string (\uXXXX escapes)
  if isinstance(value, (list, tuple)):
    return '[' + ', '.join(toml_value(v) for v in value) + ']'
  if isinstance(value, dict):
    return '{' + ', '.join(f'{k} = {toml_value(v)}' for k, v in value.items()) + '}'
  raise TypeError(value)


def to_toml(cfg: dict) -> str:
  """TOML text of ``{table: {key: value}}``; ``external`` is a list of tables."""
  lines = [f'{k} = {toml_value(v)}' for k, v in cfg.items() if not isinstance(v, (dict, list))]
  for table, body in cfg.items():
    if isinstance(body, list):
      for item in body:
        lines.append(f'[[{table}]]')
        lines += [f'{k} = {toml_value(v)}' for k, v in item.items()]
    elif isinstance(body, dict):
      lines.append(f'[{table}]')
      lines += [f'{k} = {toml_value(v)}' for k, v in body.items()]
  return '\n'.join(lines) + '\n'


# -- running foam-md and checking the contract ----------------------------------

@pytest.fixture(scope='module')
def workdir(tmp_path_factory):
  # one compilation cache for every run of this file: a program compiled for
  # one example is read back by the next example of the same shape and values
  path = tmp_path_factory.mktemp('properties')
  old = os.environ.get('FOAM_MD_CACHE')
  os.environ['FOAM_MD_CACHE'] = str(path / 'cache')
  yield path
  if old is None:
    os.environ.pop('FOAM_MD_CACHE', None)
  else:
    os.environ['FOAM_MD_CACHE'] = old


class Outcome:
  def __init__(self, code, out, err, outdir, config, text):
    self.code, self.out, self.err, self.outdir, self.config, self.text = (
        code, out, err, outdir, config, text)


def run_cli(text, workdir, capsys) -> Outcome:
  """``foam-md run`` on ``text`` (str or bytes) in this process."""
  n = next(_serial)
  config = workdir / f'c{n}.toml'
  config.write_bytes(text if isinstance(text, bytes) else text.encode())
  outdir = workdir / f'run{n}'
  try:
    note(f'config {config}:\n{text if isinstance(text, str) else text!r}')
  except InvalidArgument:  # not inside a hypothesis test
    pass
  capsys.readouterr()
  try:
    code = cli.main(['run', str(config), '--out', str(outdir)])
  except Exception as error:  # the contract: no traceback, ever
    pytest.fail(f'foam-md run raised {type(error).__name__}: {error}\nconfig:\n{text}')
  finally:
    # a float32 config switches the whole process; the other tests (and
    # conftest's check) need float64 back
    jax.config.update('jax_enable_x64', True)
  captured = capsys.readouterr()
  return Outcome(code, captured.out, captured.err, outdir, config, text)


def check_error(o: Outcome, names) -> None:
  """Exit 2, one stderr line naming one of ``names``, nothing written."""
  names = [names] if isinstance(names, str) else list(names)
  assert o.code == 2, f'exit {o.code}, not 2 (stderr {o.err!r}) for\n{o.text}'
  assert 'Traceback' not in o.err, o.err
  lines = o.err.splitlines()
  assert len(lines) == 1, f'{len(lines)} stderr lines, not 1: {o.err!r}'
  assert lines[0].startswith(ERROR_PREFIX), lines[0]
  assert any(name in lines[0] for name in names), f'{lines[0]!r} names none of {names}'
  assert not o.outdir.exists() or not any(o.outdir.iterdir()), \
      f'bad input wrote {sorted(p.name for p in o.outdir.iterdir())}'


# keys of results.json that are null by meaning (free space has no box,
# pressure or liquid fraction; a valid state no reason); inside `config` and
# `model_parameters` null is an unset optional key
NULLABLE = {'box', 'validity_reason', 'stop_reason', 'config_path', 'pressure',
            'liquid_fraction', 'interrupted', 'signal', 'stress',
            'mean_q4', 'mean_q6'}  # a cluster of surface bubbles only has no mean order
# per-bubble lists where null marks a bubble without a value (a surface
# bubble has no Steinhardt order parameters)
NULLABLE_ITEMS = {'q4', 'q6', 'w4', 'w6'}
OPTIONAL_TREES = {'config', 'model_parameters'}


def non_finite(value, where='$', nullable=False):
  """Paths in ``value`` (parsed JSON) holding NaN, inf, or null where a
  number belongs."""
  if value is None:
    return [] if nullable else [where]
  if isinstance(value, float):
    return [] if math.isfinite(value) else [f'{where} = {value}']
  if isinstance(value, dict):
    return [p for k, v in value.items()
            for p in non_finite(v, f'{where}.{k}',
                                nullable or k in OPTIONAL_TREES or k in NULLABLE)]
  if isinstance(value, list):
    return [p for i, v in enumerate(value)
            for p in non_finite(v, f'{where}[{i}]',
                                (nullable and where.startswith('$.config'))
                                or where.rsplit('.', 1)[-1] in NULLABLE_ITEMS)]
  return []


def check_state(point: dict, walls: list, where: str) -> None:
  """A state marked valid is physical."""
  positions = np.asarray(point['positions'], float)
  if not point['valid']:
    return
  for w, wall in enumerate(walls):
    s = positions @ np.asarray(wall['normal'], float) - float(wall['offset'])
    assert (s > 0).all(), (f'{where}: valid, but bubbles {np.flatnonzero(s <= 0).tolist()} '
                           f'are beyond wall {w} (n.x - offset = {s.min():.4g})')
  for c in point.get('contacts', []):
    assert c['force'] >= 0, f'{where}: valid, but contact {c} has a negative force'


def check_run(o: Outcome) -> dict:
  """A run: exit 0 or 1, finite results, valid only when physical."""
  assert o.code in (0, 1), f'exit {o.code}; stderr {o.err!r}'
  assert 'Traceback' not in o.err, o.err
  text = (o.outdir / 'results.json').read_text()
  results = json.loads(text)  # json reads NaN and Infinity too: found below
  bad = non_finite(results)
  assert not bad, f'results.json holds non-finite numbers or null at {bad[:8]}'
  n = results['n_bubbles']
  assert np.shape(results['positions']) == (n, 3)
  assert len(results['radii']) == n
  check_state(results, results['walls'], 'results')
  for i, point in enumerate(results.get('sweep', [])):
    check_state(point, results['walls'], f'sweep[{i}]')
  if results['box'] is not None:  # periodic: both are numbers
    assert isinstance(results['pressure'], float) and isinstance(results['liquid_fraction'], float)
  eq = results['config']['equilibrate']
  force_tol = eq['force_tol'] if eq['force_tol'] is not None else (
      1e-5 if eq['float32'] else 1e-10)
  if results['converged'] and 'sweep' not in results:
    assert results['max_force'] <= force_tol, \
        f'converged with max force {results["max_force"]:.3g} > force_tol {force_tol:g}'
  done = results['converged'] or eq['max_steps'] == 0
  expected = 0 if done and results['valid'] else 1
  assert o.code == expected, (f'exit {o.code} but converged={results["converged"]}, '
                              f'valid={results["valid"]}, max_steps={eq["max_steps"]}')
  history = (o.outdir / 'history.csv').read_text().splitlines()
  for row in history[1:]:
    numbers = [float(x) for x in row.split(',') if x != '']
    assert all(math.isfinite(x) for x in numbers), f'history.csv row {row!r} is not finite'
  return results


def check_either(o: Outcome, names) -> None:
  """An extreme but legal value: a one-line error naming it, or a sound run."""
  if o.code == 2:
    check_error(o, names)
  else:
    check_run(o)


# -- valid configs -----------------------------------------------------------------

def small(lo, hi):
  return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


def vector(scale):
  return st.tuples(small(-scale, scale), small(-scale, scale), small(-scale, scale))


@st.composite
def equilibrate(draw, methods=('fire',), dts=(None,), force_tols=(1e-8,)):
  """``[equilibrate]`` with a few program-changing values and free step counts."""
  eq = {'method': draw(st.sampled_from(methods)),
        'force_tol': draw(st.sampled_from(force_tols)),
        'max_steps': draw(st.sampled_from([0, 1, 7]) | st.integers(100, 2000)),
        'chunk': 100}
  dt = draw(st.sampled_from(dts))
  if dt is not None:
    eq['dt' if eq['method'] != 'descent' else 'step'] = dt
  return eq


@st.composite
def durian_pair(draw):
  # integers where floats go (radii = 1, k = 1, r0 = 1) must be accepted;
  # the same values as floats compile to the same program
  return {'model': {'name': 'durian', 'k': draw(st.sampled_from([1, 1.0]))},
          'structure': {'kind': 'pair', 'separation': draw(small(1.2, 2.6)),
                        'radii': draw(st.sampled_from([1, 1.0]))},
          'external': [{'kind': 'harmonic_cage', 'r0': draw(st.sampled_from([1, 1.0])),
                        'k': 1.0}],
          'equilibrate': draw(equilibrate(methods=('fire', 'descent', 'overdamped'))),
          'output': {'trajectory': False}}


@st.composite
def durian_bubble_below_lid(draw):
  # the case: buoyancy presses a bubble through the lid; a result that
  # ends with its centre beyond the lid must not be valid
  z = draw(small(-1.5, 0.5))
  return {'model': {'name': 'durian'},
          'structure': {'kind': 'positions', 'positions': [[draw(small(-1, 1)), 0.0, z]]},
          'external': [{'kind': 'gravity', 'bond_number': draw(st.sampled_from([0.07, 2.0]))},
                       {'kind': 'wall', 'normal': [0.0, 0.0, -1.0], 'offset': -1.0}],
          'equilibrate': draw(equilibrate()),
          'output': {'trajectory': False}}


@st.composite
def durian_three_in_a_cage_beside_a_wall(draw):
  # a wall of random orientation, placed just behind the bubble furthest out
  positions = np.array([draw(vector(1.5)) for _ in range(3)])
  normal = np.array(draw(vector(1.0).filter(lambda v: np.linalg.norm(v) > 0.3)))
  normal /= np.linalg.norm(normal)
  offset = float((positions @ normal).min()) - draw(small(0.05, 1.0))
  return {'model': {'name': 'durian'},
          'structure': {'kind': 'positions', 'positions': positions.tolist()},
          'external': [{'kind': 'harmonic_cage', 'r0': 0.5, 'k': 1.0},
                       {'kind': 'wall', 'normal': normal.tolist(), 'offset': offset}],
          'equilibrate': draw(equilibrate(dts=(None, 2.0))),
          'output': {'trajectory': False}}


@st.composite
def durian_tiny_cluster(draw):
  # dt = 2 is the divergent FIRE start on a caged cluster
  return {'model': {'name': 'durian'},
          'structure': {'kind': 'fcc_cluster', 'shells': 1, 'n_bubbles': 4,
                        'liquid_fraction': 0.2,
                        'displace': [[draw(st.integers(0, 3)), *draw(vector(0.3))]]},
          'external': [{'kind': 'harmonic_cage', 'r0': 1.0, 'k': 1.0}],
          'equilibrate': draw(equilibrate(dts=(None, 2.0))),
          'output': {'trajectory': False}}


@st.composite
def durian_periodic_pair(draw):
  # periodic: pressure and liquid fraction must be numbers (two bubbles in a
  # box: a crystal small enough has a cell narrower than the contact range)
  x, y, z = draw(vector(3.0))
  return {'model': {'name': 'durian'},
          'structure': {'kind': 'positions', 'box': [6.0, 6.0, 6.0],
                        'positions': [[x, y, z], [x + draw(small(1.2, 2.6)), y, z]]},
          'equilibrate': {**draw(equilibrate()), 'neighbor_list': False},
          'output': {'trajectory': draw(st.booleans()), 'frame_every': 50}}


@st.composite
def morse_witten_pair(draw):
  return {'model': {'name': 'morse_witten'},
          'structure': {'kind': 'pair', 'separation': draw(small(1.5, 2.5))},
          'external': [{'kind': 'harmonic_cage', 'r0': 0.9, 'k': 1.0}],
          'equilibrate': draw(equilibrate(force_tols=(1e-8,))),
          'output': {'trajectory': False}}


FAMILIES = {'durian pair': (durian_pair(), 6),
            'durian bubble below a lid': (durian_bubble_below_lid(), 5),
            'durian three bubbles beside a wall': (durian_three_in_a_cage_beside_a_wall(), 4),
            'durian tiny cluster': (durian_tiny_cluster(), 4),
            'durian periodic pair': (durian_periodic_pair(), 3),
            'morse-witten pair': (morse_witten_pair(), 4)}


def _valid_runs(family):
  strategy, examples = FAMILIES[family]

  @settings(max_examples=examples, **NO_SHRINK)
  @given(cfg=strategy)
  def test(cfg, workdir, capsys):
    o = run_cli(to_toml(cfg), workdir, capsys)
    assert o.code != 2, f'a valid config was refused: {o.err!r}'
    RAN.append((family, o.code))
    check_run(o)
  return test


@pytest.mark.parametrize('family', list(FAMILIES))
def test_valid_configs_run_to_finite_results_valid_only_when_physical(family, workdir, capsys):
  _valid_runs(family)(workdir=workdir, capsys=capsys)


def test_a_single_morse_witten_bubble_without_walls_runs(workdir, capsys):
  # a valid scene the issue saw crash (a TypeError in a gather): no contacts at all
  cfg = {'model': {'name': 'morse_witten'},
         'structure': {'kind': 'positions', 'positions': [[0.0, 0.0, 0.0]]},
         'equilibrate': {'max_steps': 100, 'chunk': 100}, 'output': {'trajectory': False}}
  check_run(run_cli(to_toml(cfg), workdir, capsys))


# -- malformed configs ----------------------------------------------------------------

def base_pair():
  return {'model': {'name': 'durian', 'k': 1.0, 'alpha': 2.0, 'force_threshold': 0.5},
          'structure': {'kind': 'pair', 'separation': 2.0, 'radii': 1.0},
          'external': [{'kind': 'harmonic_cage', 'r0': 1.0, 'k': 1.0, 'center': [0.0, 0.0, 0.0]}],
          'equilibrate': {'method': 'fire', 'force_tol': 1e-8, 'max_steps': 200, 'chunk': 100,
                          'dt': 0.1, 'neighbor_list': False, 'skin': 0.2, 'float32': False,
                          'prerelax': 'auto'},
          'output': {'trajectory': False, 'frame_every': 10}}


def base_positions():
  return {'model': {'name': 'durian'},
          'structure': {'kind': 'positions', 'positions': [[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]],
                        'radii': [1.0, 1.0], 'fixed': [0], 'displace': [[1, 0.0, 0.0, 0.0]]},
          'external': [{'kind': 'wall', 'normal': [0.0, 0.0, 1.0], 'offset': -3.0},
                       {'kind': 'gravity', 'bond_number': 0.0, 'up': [0.0, 0.0, 1.0]}],
          'equilibrate': {'max_steps': 200, 'chunk': 100},
          'output': {'trajectory': False}}


def base_morse_witten():
  cfg = base_pair()
  cfg['model'] = {'name': 'morse_witten', 'margin': 0.2, 'tol': 1e-12, 'max_iterations': 50,
                  'force_threshold': 0.5, 'step_tol': 1e-3}
  return cfg


def base_structure(kind):
  """A config whose [structure] is of ``kind`` (with every key it takes)."""
  cfg = base_pair()
  cfg['structure'] = {
      'pair': {'kind': 'pair', 'separation': 2.0, 'radii': [1.0, 1.0]},
      'positions': {'kind': 'positions', 'positions': [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]],
                    'box': [6.0, 6.0, 6.0], 'radii': 1.0},
      'fcc_cluster': {'kind': 'fcc_cluster', 'liquid_fraction': 0.2, 'shells': 1, 'n_bubbles': 4,
                      'fixed': 'outer', 'displace': [[0, 0.1, 0.0, 0.0]]},
      'hcp_cluster': {'kind': 'hcp_cluster', 'spacing': 1.9, 'shells': 1, 'n_bubbles': 4},
      'fcc_crystal': {'kind': 'fcc_crystal', 'liquid_fraction': 0.2, 'repeat': [1, 1, 1]},
      'hcp_crystal': {'kind': 'hcp_crystal', 'liquid_fraction': 0.2, 'repeat': [1, 1, 1]},
      'random': {'kind': 'random', 'n_bubbles': 4, 'liquid_fraction': 0.3,
                 'polydispersity': 0.1, 'seed': 0},
      'file': {'kind': 'file', 'path': 'structure.extxyz', 'index': -1},
  }[kind]
  if kind in ('fcc_crystal', 'hcp_crystal', 'random', 'positions'):
    cfg['external'] = []
  return cfg


# what may go where: a value class per key, with the values that must be refused
NOT_A_NUMBER = ['wide', True, [1.0], {'a': 1.0}]
NON_FINITE = [math.nan, math.inf, -math.inf]
BAD = {
    'positive': NOT_A_NUMBER + NON_FINITE + [0, 0.0, -1, -1.0, -1e-300, -1e308],
    'nonnegative': NOT_A_NUMBER + NON_FINITE + [-1, -1e-300, -1e308],
    'real': NOT_A_NUMBER + NON_FINITE,
    'alpha': NOT_A_NUMBER + NON_FINITE + [1, 1.0, 0.5, 0, -2],
    'fraction': NOT_A_NUMBER + NON_FINITE + [0, 0.0, 1, 1.0, 1.5, -0.1],
    'count': ['3', 2.5, 1.0, True, [3], 0, -1, -2**63],
    'integer': ['3', 2.5, True, [1]],
    'vector': [[1.0, 2.0], [1.0, 2.0, 3.0, 4.0], ['a', 'b', 'c'], [math.nan, 0.0, 0.0],
               [0.0, math.inf, 0.0], 5.0, 'up', [[1.0, 0.0, 0.0]]],
    'direction': [[0.0, 0.0, 0.0], [0, 0, 0], [1.0, 2.0], [math.nan, 0.0, 1.0], 'up'],
    'bool': ['yes', 1, 0, 1.0, [True]],
    'auto': ['yes', 'sometimes', 1, 2.5],
    'enum': ['bogus', 1, True, ''],
    'string': [1, True, [1.0]],
    'radii': NOT_A_NUMBER[:2] + NON_FINITE + [0, -1.0, -0.5, [1.0, -0.5], [1.0, math.nan],
                                               [1.0, 0.0], [1.0, 1.0, 1.0], []],
    'positions': [[], [[0.0, 0.0]], [[math.nan, 0.0, 0.0], [2.0, 0.0, 0.0]],
                  [[0.0, 0.0, 0.0], [math.inf, 0.0, 0.0]], 'here', [[0.0, 'a', 0.0]]],
    'box': [[6.0, 6.0], [-6.0, 6.0, 6.0], [0.0, 6.0, 6.0], [math.inf, 6.0, 6.0], 'big',
            [[6.0, 0.0, 0.0], 6.0, 6.0]],
    'repeat': [[1, 1], [0, 1, 1], [-1, 1, 1], [1.5, 1, 1], 'many'],
    'fixed': ['inner', [99], [-5], [0.5], True],
    'displace': [[[99, 0.0, 0.0, 0.0]], [[0, 0.0, 0.0]], [[0, math.nan, 0.0, 0.0]],
                 [[0.5, 0.0, 0.0, 0.0]], 'left'],
    'sweep': [[], [-0.1], [math.nan], 'all', [0.5, 'x']],
}
# (base, table, key, value class); external tables by index
KEYS = [
    ('pair', 'model', 'name', 'enum'), ('pair', 'model', 'k', 'positive'),
    ('pair', 'model', 'alpha', 'alpha'), ('pair', 'model', 'force_threshold', 'positive'),
    ('mw', 'model', 'margin', 'nonnegative'), ('mw', 'model', 'tol', 'positive'),
    ('mw', 'model', 'max_iterations', 'count'), ('mw', 'model', 'force_threshold', 'positive'),
    ('mw', 'model', 'step_tol', 'nonnegative'),
    ('pair', 'structure', 'kind', 'enum'), ('pair', 'structure', 'separation', 'positive'),
    ('pair', 'structure', 'radii', 'radii'),
    ('positions', 'structure', 'positions', 'positions'), ('positions', 'structure', 'box', 'box'),
    ('positions', 'structure', 'fixed', 'fixed'),
    ('positions', 'structure', 'displace', 'displace'),
    ('fcc_cluster', 'structure', 'liquid_fraction', 'fraction'),
    ('fcc_cluster', 'structure', 'shells', 'count'),
    ('fcc_cluster', 'structure', 'n_bubbles', 'count'),
    ('hcp_cluster', 'structure', 'spacing', 'positive'),
    ('fcc_crystal', 'structure', 'repeat', 'repeat'),
    ('hcp_crystal', 'structure', 'liquid_fraction', 'fraction'),
    ('random', 'structure', 'n_bubbles', 'count'),
    ('random', 'structure', 'liquid_fraction', 'fraction'),
    ('random', 'structure', 'polydispersity', 'nonnegative'),
    ('random', 'structure', 'seed', 'integer'),
    ('file', 'structure', 'path', 'string'), ('file', 'structure', 'index', 'integer'),
    ('pair', 'external[0]', 'kind', 'enum'), ('pair', 'external[0]', 'r0', 'nonnegative'),
    ('pair', 'external[0]', 'k', 'positive'), ('pair', 'external[0]', 'center', 'vector'),
    ('positions', 'external[0]', 'normal', 'direction'),
    ('positions', 'external[0]', 'offset', 'real'),
    ('positions', 'external[1]', 'bond_number', 'nonnegative'),
    ('positions', 'external[1]', 'up', 'direction'),
    ('pair', 'equilibrate', 'method', 'enum'), ('pair', 'equilibrate', 'force_tol', 'positive'),
    ('pair', 'equilibrate', 'max_steps', 'integer'), ('pair', 'equilibrate', 'chunk', 'count'),
    ('pair', 'equilibrate', 'dt', 'positive'), ('pair', 'equilibrate', 'step', 'positive'),
    ('pair', 'equilibrate', 'neighbor_list', 'auto'), ('pair', 'equilibrate', 'skin', 'positive'),
    ('pair', 'equilibrate', 'float32', 'bool'), ('pair', 'equilibrate', 'prerelax', 'auto'),
    ('pair', 'sweep', 'r0', 'sweep'), ('fcc_cluster', 'sweep', 'liquid_fraction', 'sweep'),
    ('pair', 'sweep', 'batch', 'bool'),
    ('pair', 'output', 'trajectory', 'bool'), ('pair', 'output', 'frame_every', 'count'),
]
assert all(value_class in BAD for *_, value_class in KEYS)


def make_base(name):
  return {'pair': base_pair, 'mw': base_morse_witten,
          'positions': base_positions}.get(name, lambda: base_structure(name))()


def table_of(cfg, table):
  """The dict of ``table`` in ``cfg`` (``external[i]`` by index), created if missing."""
  if table.startswith('external['):
    return cfg['external'][int(table[9:-1])]
  return cfg.setdefault(table, {})


def names_for(table, key, value=None):
  """Ways an error line may name ``table.key``: the dotted key, and for a
  per-bubble value the bubble (``structure.radii: bubble 1 ...`` has both)."""
  names = [f'{table}.{key}']
  if key in ('positions', 'radii', 'displace', 'fixed'):
    names.append('bubble')
  return names


@st.composite
def bad_value_config(draw, tables):
  base, table, key, value_class = draw(st.sampled_from([k for k in KEYS if k[1] in tables
                                                         or k[1].split('[')[0] in tables]))
  value = draw(st.sampled_from(BAD[value_class]))
  cfg = make_base(base)
  if table == 'sweep' and key == 'batch':
    cfg['sweep'] = {'r0': [0.9, 1.0]}
  table_of(cfg, table)[key] = value
  return cfg, names_for(table, key, value)


@st.composite
def unknown_key_config(draw):
  base = draw(st.sampled_from(['pair', 'mw', 'positions', 'random', 'fcc_crystal', 'file']))
  cfg = make_base(base)
  tables = [t for t in ('model', 'structure', 'equilibrate', 'output', 'sweep')] + [
      f'external[{i}]' for i in range(len(cfg['external']))]
  table = draw(st.sampled_from(tables))
  # a typo, or a key of another model / structure kind / external kind
  key = draw(st.sampled_from(['radius', 'forcetol', 'Kind', 'k2', 'margin', 'alpha', 'repeat',
                              'separation', 'normal', 'bond_number', 'seed', 'spacing',
                              'max_iterations', 'r0', 'index', 'box']))
  current = table_of(cfg, table)
  if key in current:
    key += '_'
  current[key] = 1.0
  if table == 'sweep' and key == 'r0':
    key = 'r0_'
    del current['r0']
    current[key] = 1.0
  return cfg, [f'{table}.{key}']


@st.composite
def missing_key_config(draw):
  cases = [('pair', 'model', 'name', ['model.name']),
           ('pair', 'structure', 'kind', ['structure.kind']),
           ('positions', 'structure', 'positions', ['structure.positions']),
           ('random', 'structure', 'n_bubbles', ['structure.n_bubbles']),
           ('random', 'structure', 'liquid_fraction', ['structure.liquid_fraction']),
           ('fcc_crystal', 'structure', 'liquid_fraction', ['structure.liquid_fraction']),
           ('file', 'structure', 'path', ['structure.path']),
           ('positions', 'external[0]', 'normal', ['external[0].normal']),
           ('positions', 'external[1]', 'bond_number', ['external[1].bond_number']),
           ('pair', 'external[0]', 'kind', ['external[0].kind', 'external[0]']),
           ('pair', None, 'model', ['model']), ('pair', None, 'structure', ['structure'])]
  base, table, key, names = draw(st.sampled_from(cases))
  cfg = make_base(base)
  del (cfg if table is None else table_of(cfg, table))[key]
  return cfg, names


@pytest.fixture(scope='module')
def structure_file(workdir):
  import ase
  import ase.io
  atoms = ase.Atoms('X2', positions=[[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
  atoms.arrays['radius'] = np.array([1.0, 1.0])
  ase.io.write(workdir / 'structure.extxyz', atoms, format='extxyz')
  return workdir / 'structure.extxyz'


def _check_malformed(cfg, names, workdir, capsys):
  o = run_cli(to_toml(cfg), workdir, capsys)
  check_error(o, names)


@settings(max_examples=80, **COMMON)
@given(case=bad_value_config(('model', 'external')))
def test_bad_values_in_model_and_external_tables_are_one_line_errors(case, workdir, capsys,
                                                                     structure_file):
  _check_malformed(*case, workdir, capsys)


@settings(max_examples=100, **COMMON)
@given(case=bad_value_config(('structure',)))
def test_bad_values_in_the_structure_table_are_one_line_errors(case, workdir, capsys,
                                                               structure_file):
  _check_malformed(*case, workdir, capsys)


@settings(max_examples=80, **COMMON)
@given(case=bad_value_config(('equilibrate', 'sweep', 'output')))
def test_bad_values_in_equilibrate_sweep_and_output_are_one_line_errors(case, workdir, capsys,
                                                                        structure_file):
  _check_malformed(*case, workdir, capsys)


@settings(max_examples=50, **COMMON)
@given(case=unknown_key_config())
def test_unknown_keys_and_keys_of_another_kind_are_one_line_errors(case, workdir, capsys,
                                                                   structure_file):
  _check_malformed(*case, workdir, capsys)


@settings(max_examples=25, **COMMON)
@given(case=missing_key_config())
def test_missing_keys_and_tables_are_one_line_errors(case, workdir, capsys, structure_file):
  _check_malformed(*case, workdir, capsys)


@settings(max_examples=20, **COMMON)
@given(table=st.sampled_from(['solver', 'models', 'Model', 'outputs', 'externals', 'run']))
def test_unknown_tables_are_one_line_errors(table, workdir, capsys):
  cfg = base_pair()
  cfg[table] = {'x': 1}
  _check_malformed(cfg, [table], workdir, capsys)


@settings(max_examples=30, **COMMON)
@given(junk=st.sampled_from([b'\xff', b'\xfe\xff', b'\xc3\x28', b'\x80abc', b'\xe9t\xe9']),
       where=st.sampled_from(['comment', 'string', 'start']),
       binary=st.binary(min_size=1, max_size=64))
def test_bytes_that_are_not_utf8_are_one_line_errors_naming_the_file(junk, where, binary,
                                                                    workdir, capsys):
  text = to_toml(base_pair()).encode()
  data = {'comment': text + b'# ' + junk + b'\n',
          'string': text.replace(b'"durian"', b'"dur' + junk + b'ian"'),
          'start': junk + text}[where]
  o = run_cli(data, workdir, capsys)
  check_error(o, [o.config.name])
  # any binary file: refused in one line, whatever its bytes decode to
  o = run_cli(b'\x00' + binary, workdir, capsys)
  check_error(o, [o.config.name])


@settings(max_examples=30, **NO_SHRINK)
@given(bubble=st.integers(0, 1), depth=small(0.0, 3.0),
       normal=vector(1.0).filter(lambda v: np.linalg.norm(v) > 0.3))
def test_a_bubble_starting_behind_a_wall_is_a_one_line_error_naming_it(bubble, depth, normal,
                                                                       workdir, capsys):
  cfg = base_positions()
  positions = np.asarray(cfg['structure']['positions'])
  n = np.asarray(normal) / np.linalg.norm(normal)
  # the plane passes `depth` in front of the chosen bubble (on it for depth 0)
  offset = float(positions[bubble] @ n + depth)
  cfg['external'] = [{'kind': 'wall', 'normal': list(normal), 'offset': offset}]
  # the first bubble behind the plane is the one to be named
  first = int(np.flatnonzero(positions @ n - offset <= 0)[0])
  _check_malformed(cfg, [f'bubble {first}'], workdir, capsys)


def test_structure_files_that_cannot_be_used_are_one_line_errors_naming_the_file(
    workdir, capsys, structure_file):
  (workdir / 'adir').mkdir(exist_ok=True)
  (workdir / 'garbage.extxyz').write_text('this is not\na structure file\n')
  (workdir / 'empty.xyz').write_text('')
  cases = [('missing.extxyz', -1, 'missing.extxyz'), ('adir', -1, 'adir'),
           ('garbage.extxyz', -1, 'garbage.extxyz'), ('empty.xyz', -1, 'empty.xyz'),
           ('structure.extxyz', 5, 'structure.extxyz'), ('structure.extxyz', -7, 'structure')]
  for path, index, name in cases:
    cfg = base_structure('file')
    cfg['structure'].update(path=path, index=index)
    o = run_cli(to_toml(cfg), workdir, capsys)
    check_error(o, [name, 'structure.index', 'structure.path'])
  # a config path that is a directory
  o = run_cli('', workdir, capsys)
  o.config.unlink()
  o.config.mkdir()
  capsys.readouterr()
  code = cli.main(['run', str(o.config), '--out', str(workdir / 'dir-run')])
  o.code, o.err, o.outdir = code, capsys.readouterr().err, workdir / 'dir-run'
  check_error(o, [o.config.name])


# -- extreme values that are legal, and integers where floats go --------------------

EXTREME = [  # (base, table, key, value): an error naming the key, or a sound run
    ('positions', 'structure', 'positions', [[0.0, 0.0, 0.0], [1e308, 0.0, 0.0]]),
    ('positions', 'structure', 'positions', [[-1e307, 0.0, 0.0], [1e307, 0.0, 0.0]]),
    ('pair', 'structure', 'separation', 1e308),
    ('pair', 'structure', 'radii', 1e308),
    ('pair', 'structure', 'radii', 1e-300),
    ('pair', 'external[0]', 'k', 1e308),
    ('pair', 'external[0]', 'r0', 1e308),
    ('pair', 'external[0]', 'center', [1e308, 0.0, 0.0]),
    ('positions', 'external[1]', 'bond_number', 1e308),
    ('positions', 'external[0]', 'offset', -1e308),
    ('pair', 'equilibrate', 'dt', 1e308),
    ('pair', 'equilibrate', 'dt', 1),
    ('pair', 'model', 'k', 1e308),
    ('pair', 'equilibrate', 'force_tol', 1e308),
]


@pytest.mark.parametrize('base, table, key, value', EXTREME,
                         ids=[f'{t}.{k}={v!r}'[:40] for _, t, k, v in EXTREME])
def test_extreme_legal_values_end_in_an_error_naming_the_key_or_a_finite_run(
    base, table, key, value, workdir, capsys):
  cfg = make_base(base)
  table_of(cfg, table)[key] = value
  check_either(run_cli(to_toml(cfg), workdir, capsys), names_for(table, key))


INTEGRAL = [('model', 'k', 1), ('model', 'alpha', 2), ('external[0]', 'r0', 1),
            ('external[0]', 'k', 1), ('external[0]', 'center', [0, 0, 0]),
            ('structure', 'separation', 2), ('structure', 'radii', 1),
            ('equilibrate', 'skin', 1)]


@settings(max_examples=12, **NO_SHRINK)
@given(changes=st.lists(st.sampled_from(INTEGRAL), min_size=1, max_size=4,
                         unique_by=lambda change: change[:2]))
def test_integers_where_floats_go_are_accepted(changes, workdir, capsys):
  # the same values as the base's floats: once coerced, the same program
  cfg = base_pair()
  for table, key, value in changes:
    table_of(cfg, table)[key] = value
  o = run_cli(to_toml(cfg), workdir, capsys)
  assert o.code != 2, f'integers where floats go were refused: {o.err!r}'
  check_run(o)


# -- sizes that reach C++, jit or memory: in a child process ---------------------------

HUGE = [  # (base, table, key, value, must be refused)
    ('fcc_cluster', 'structure', 'n_bubbles', 10**12, True),
    ('fcc_cluster', 'structure', 'shells', 100000, True),
    ('random', 'structure', 'n_bubbles', 10**12, True),
    ('fcc_crystal', 'structure', 'repeat', [1000, 1000, 1000], True),
    ('fcc_crystal', 'structure', 'repeat', [2**62, 1, 1], True),
    ('mw', 'model', 'max_iterations', 10**20, True),
    ('mw', 'model', 'max_iterations', 2**63 - 1, False),
    ('pair', 'equilibrate', 'max_steps', 2**63 - 1, False),
    ('pair', 'equilibrate', 'max_steps', 10**20, True),
    ('pair', 'equilibrate', 'chunk', 2**63 - 1, False),
    ('pair', 'output', 'frame_every', 2**63 - 1, False),
    ('random', 'structure', 'seed', -1, False),
    ('random', 'structure', 'seed', 2**64, False),
]

# runs each config with foam-md's main in one process, printing one JSON line
# per case; a case that kills the process (a C++ abort) is seen by the parent,
# which restarts the child after it. Memory is capped so that a config that
# allocates terabytes fails here instead of swapping the machine.
CHILD = textwrap.dedent('''
    import io, json, resource, signal, sys, contextlib, os
    resource.setrlimit(resource.RLIMIT_AS, (12 * 2**30, 12 * 2**30))
    def alarm(*_):
      raise TimeoutError('took longer than 60 s')
    signal.signal(signal.SIGALRM, alarm)
    from foam_md.app import cli
    for line in sys.stdin:
      case = json.loads(line)
      err, out = io.StringIO(), io.StringIO()
      signal.alarm(60)
      try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
          code = cli.main(['run', case['config'], '--out', case['out']])
      except BaseException as error:
        code = 'raised ' + type(error).__name__ + ': ' + str(error)[:300]
      signal.alarm(0)
      print(json.dumps({'code': code, 'err': err.getvalue()}), flush=True)
''')


def run_children(configs, outs, workdir):
  """``(exit status or crash text, stderr)`` of each config, run in child
  processes (a new one after a crash)."""
  results, start = [], 0
  while start < len(configs):
    lines = ''.join(json.dumps({'config': str(c), 'out': str(o)}) + '\n'
                    for c, o in zip(configs[start:], outs[start:]))
    proc = subprocess.run([sys.executable, '-c', CHILD], input=lines, capture_output=True,
                          text=True, timeout=600, env=dict(os.environ), cwd=workdir)
    done = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith('{')]
    results += [(d['code'], d['err']) for d in done]
    start += len(done)
    if start < len(configs):  # the child died on configs[start]
      results.append((f'the process died with status {proc.returncode}: '
                      f'{proc.stderr.strip().splitlines()[-1:] }', proc.stderr))
      start += 1
  return results


def test_sizes_beyond_memory_or_integer_range_are_one_line_errors(workdir, capsys):
  configs, outs = [], []
  for n, (base, table, key, value, _) in enumerate(HUGE):
    cfg = make_base(base)
    table_of(cfg, table)[key] = value
    if key == 'shells':  # n_bubbles would cap the cluster
      del cfg['structure']['n_bubbles']
    configs.append(workdir / f'huge{n}.toml')
    configs[-1].write_text(to_toml(cfg))
    outs.append(workdir / f'huge-run{n}')
  failures = []
  for (base, table, key, value, refuse), config, out, (code, err) in zip(
      HUGE, configs, outs, run_children(configs, outs, workdir)):
    o = Outcome(code, '', err, out, config, config.read_text())
    try:
      if not isinstance(code, int):
        raise AssertionError(code)
      (check_error if refuse else check_either)(o, names_for(table, key))
    except AssertionError as error:
      failures.append(f'{table}.{key} = {value}: {str(error).splitlines()[0]}')
  assert not failures, '\n'.join(failures)


# -- the command line: arguments, --out states, what the file system refuses ---------------

def run_argv(argv, capsys):
  """``cli.main(argv)`` in this process: (exit status, stdout, stderr), never a traceback."""
  capsys.readouterr()
  try:
    code = cli.main(argv)
  except Exception as error:  # the contract: no traceback, ever
    pytest.fail(f'foam-md {" ".join(map(str, argv))} raised {type(error).__name__}: {error}')
  finally:
    jax.config.update('jax_enable_x64', True)
  captured = capsys.readouterr()
  return code, captured.out, captured.err


def one_error_line(err: str, names) -> str:
  lines = err.splitlines()
  assert 'Traceback' not in err and len(lines) == 1, err
  assert lines[0].startswith(ERROR_PREFIX), lines[0]
  assert any(str(name) in lines[0] for name in names), (lines[0], names)
  return lines[0]


def snapshot(path):
  """Every file below ``path`` (or ``path`` itself) with its bytes: what must not change."""
  path = Path(path)
  if path.is_file():
    return {path: path.read_bytes()}
  return {f: f.read_bytes() for f in sorted(path.rglob('*')) if f.is_file()} if path.is_dir() else {}


OUT_STATES = ('missing', 'nested missing', 'empty folder', 'folder with outputs',
              'regular file', 'below a regular file')


@settings(max_examples=8, **NO_SHRINK)
@given(state=st.sampled_from(OUT_STATES), force=st.booleans())
def test_every_out_state_runs_or_is_one_line_naming_the_path(state, force, workdir, capsys):
  n = next(_serial)
  config = workdir / f'out-states{n}.toml'
  config.write_text(to_toml(base_pair()))
  root = workdir / f'out-state{n}'
  root.mkdir()
  out = {'missing': root / 'run', 'nested missing': root / 'a' / 'b' / 'run',
         'empty folder': root / 'run', 'folder with outputs': root / 'run',
         'regular file': root / 'run', 'below a regular file': root / 'run' / 'inner'}[state]
  if state == 'empty folder':
    out.mkdir()
  elif state == 'folder with outputs':
    out.mkdir()
    (out / 'results.json').write_text('{"keep": true}')
    (out / 'history.csv').write_text('keep')
  elif state in ('regular file', 'below a regular file'):
    (root / 'run').write_text('keep')
  before, listing = snapshot(root), sorted(root.rglob('*'))
  code, _, err = run_argv(['run', str(config), '--out', str(out), '--quiet']
                          + (['--force'] if force else []), capsys)
  refused = state in ('regular file', 'below a regular file') or (
      state == 'folder with outputs' and not force)
  if refused:
    assert code == 2, (state, force, code, err)
    one_error_line(err, [root / 'run'])
    assert snapshot(root) == before and sorted(root.rglob('*')) == listing  # nothing written
  else:
    assert code == 0, (state, force, code, err)
    results = json.loads((out / 'results.json').read_text())
    assert results['converged'] and results['valid']


@settings(max_examples=15, **COMMON)
@given(name=st.one_of(
    st.text(st.characters(codec='utf-8', exclude_categories=('Cs',)), max_size=12).map(
        lambda stem: stem + '.extxyz'),
    st.integers(250, 400).map(lambda k: 'x' * k + '.gsd'),
    st.sampled_from(['a\0b.extxyz', '../up.extxyz', 'sub/t.extxyz', '.extxyz', 't.xyz', ' .gsd'])))
def test_trajectory_names_run_or_are_one_line_errors(name, workdir, capsys):
  cfg = base_pair()
  cfg['output']['trajectory'] = name
  o = run_cli(to_toml(cfg), workdir, capsys)
  if o.code == 2:
    check_error(o, ['output.trajectory', str(o.outdir)])
  else:
    assert o.code == 0, o.err
    assert (o.outdir / name).is_file() and len(os.fsencode(name)) <= 255


@settings(max_examples=12, **COMMON)
@given(argument=st.one_of(
    st.tuples(st.just('--workers'), st.one_of(st.integers(-10**6, 0),
                                              st.integers(len(os.sched_getaffinity(0)) + 1,
                                                          10**6))),
    st.tuples(st.just('--scheduler'), st.one_of(
        st.text(st.characters(codec='ascii', exclude_characters='\0'), max_size=20).filter(
            lambda a: '://' not in a),
        st.sampled_from(['tcp://host', 'tcp://:', 'tcp://host:port', 'ftp://host:21', '://x:1'])))))
def test_cluster_arguments_out_of_range_or_malformed_are_one_line_errors(argument, workdir,
                                                                         capsys):
  n = next(_serial)
  cfg = base_pair()
  cfg['sweep'] = {'r0': [0.9, 1.0]}
  config = workdir / f'cluster{n}.toml'
  config.write_text(to_toml(cfg))
  out = workdir / f'cluster-run{n}'
  flag, value = argument
  code, _, err = run_argv(['run', str(config), '--out', str(out), flag, str(value)], capsys)
  assert code == 2, (argument, err)
  one_error_line(err, [flag])
  assert not out.exists()


# -- damaged run directories: plot, render and export ---------------------------------------

@pytest.fixture(scope='module')
def good_run(workdir):
  cfg = base_pair()
  cfg['output'] = {'trajectory': True}
  cfg['structure']['separation'] = 1.9
  config = workdir / 'good.toml'
  config.write_text(to_toml(cfg))
  out = workdir / 'good-run'
  assert cli.main(['run', str(config), '--out', str(out), '--quiet']) == 0
  return out


RUN_FILES = ('results.json', 'history.csv', 'trajectory.extxyz')


@st.composite
def damage(draw):
  """(file, how, argument) of one damage to a run directory."""
  name = draw(st.sampled_from(RUN_FILES))
  how = draw(st.sampled_from(['delete', 'truncate', 'number', 'bytes', 'empty']))
  if how == 'truncate':
    return name, how, draw(st.floats(0., 1.))
  if how == 'number':
    return name, how, (draw(st.integers(0, 10**6)),
                       draw(st.sampled_from(['nan', 'inf', '-inf', '1e999', 'x', '-1', '0'])))
  if how == 'bytes':
    return name, how, draw(st.binary(min_size=1, max_size=64))
  return name, how, None


def damaged_copy(good, where, case):
  import re
  where.mkdir()
  for f in good.iterdir():
    if f.is_file():
      (where / f.name).write_bytes(f.read_bytes())
  name, how, arg = case
  path = where / name
  data = path.read_bytes()
  if how == 'delete':
    path.unlink()
  elif how == 'empty':
    path.write_bytes(b'')
  elif how == 'truncate':
    path.write_bytes(data[:int(arg * len(data))])
  elif how == 'bytes':
    path.write_bytes(arg)
  else:  # one number of the file replaced
    text = data.decode()
    numbers = list(re.finditer(r'-?\d+\.?\d*(?:e[-+]?\d+)?', text))
    match = numbers[arg[0] % len(numbers)]
    path.write_text(text[:match.start()] + arg[1] + text[match.end():])


@settings(max_examples=15, **NO_SHRINK)
@given(case=damage(), command=st.sampled_from(['plot', 'render', 'export']))
def test_damaged_run_directories_are_read_back_or_one_line_naming_the_file(case, command, good_run,
                                                                           workdir, capsys):
  n = next(_serial)
  run = workdir / f'damaged{n}'
  damaged_copy(good_run, run, case)
  note(f'{case}')
  out = {'plot': workdir / f'plots{n}', 'render': workdir / f'picture{n}.png',
         'export': workdir / f'mesh{n}.ply'}[command]
  argv = {'plot': ['plot', str(run), '--out', str(out)],
          'render': ['render', str(run), '--out', str(out), '--backend', 'matplotlib',
                     '--subdivisions', '1'],
          'export': ['export', str(run), '--out', str(out), '--subdivisions', '1']}[command]
  code, _, err = run_argv(argv, capsys)
  if code == 2:
    one_error_line(err, [run])
    assert not out.exists() or (out.is_dir() and not any(out.iterdir())), \
        f'{command} refused the run but wrote {out}'
  else:
    assert code == 0, (case, command, code, err)
    assert out.exists()


# -- the valid examples did run ------------------------------------------------------------

def test_enough_valid_examples_ran():
  # generated valid configs are worth little if they never get to run:
  # require most of the drawn examples (fewer if a family test failed first)
  ran = {family: sum(1 for f, _ in RAN if f == family) for family in FAMILIES}
  assert sum(ran.values()) >= 20 and all(ran.values()), ran
