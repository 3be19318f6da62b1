"""Scene configuration files (TOML): schema, defaults and validation.

A config has the tables ``[model]``, ``[structure]``, ``[[external]]`` (any
number), ``[equilibrate]``, ``[sweep]`` and ``[output]``; the README lists
every key. :func:`load` returns plain dicts with defaults filled in and raises
:class:`~foam_md.errors.FoamInputError` naming the offending key for an
unknown key, a value of the wrong type or out of range.
"""
import math
import tomllib
from pathlib import Path

from foam_md.errors import FoamInputError

NUMBER = (int, float)
VECTOR = 'vector3'      # three numbers
VECTOR_LIST = 'vectors'  # list of three-number lists
NUMBER_OR_LIST = 'number_or_list'
INT_LIST = 'int_list'

MODELS = ('durian', 'morse_witten')
STRUCTURES = ('positions', 'fcc_cluster', 'hcp_cluster', 'fcc_crystal', 'hcp_crystal',
              'random', 'file', 'pair')
EXTERNALS = ('harmonic_cage', 'wall', 'gravity')
METHODS = ('fire', 'descent', 'overdamped')

SCHEMA = {
    'model': {
        'name': (str, None),
        'k': (NUMBER, 0.5),
        'alpha': (NUMBER, 2.0),
        'margin': (NUMBER, 0.2),
        'tol': (NUMBER, None),
        'max_iterations': (int, 50),
        'force_threshold': (NUMBER, 0.5),
        'step_tol': (NUMBER, 1e-3),
    },
    'structure': {
        'kind': (str, None),
        'positions': (VECTOR_LIST, None),
        'radii': (NUMBER_OR_LIST, 1.0),
        'box': ('box', None),
        'liquid_fraction': (NUMBER, None),
        'spacing': (NUMBER, None),
        'repeat': (INT_LIST, [1, 1, 1]),
        'shells': (int, 1),
        'n_bubbles': (int, None),
        'polydispersity': (NUMBER, 0.0),
        'seed': (int, 0),
        'separation': (NUMBER, 2.0),
        'path': (str, None),
        'index': (int, -1),
        'fixed': ('fixed', None),
        'displace': ('displace', None),
    },
    'external': {
        'kind': (str, None),
        'r0': (NUMBER, 1.0),
        'k': (NUMBER, 1.0),
        'center': (VECTOR, [0.0, 0.0, 0.0]),
        'normal': (VECTOR, None),
        'offset': (NUMBER, 0.0),
        'bond_number': (NUMBER, None),
        'up': (VECTOR, [0.0, 0.0, 1.0]),
    },
    'equilibrate': {
        'method': (str, 'fire'),
        'force_tol': (NUMBER, None),
        'max_steps': (int, 100000),
        'chunk': (int, 500),
        'dt': (NUMBER, None),
        'step': (NUMBER, None),
        'neighbor_list': ('auto_bool', 'auto'),
        'skin': (NUMBER, 0.2),
        'float32': (bool, False),
        'prerelax': ('auto_bool', 'auto'),
    },
    'sweep': {
        'r0': (NUMBER_OR_LIST, None),
        'liquid_fraction': (NUMBER_OR_LIST, None),
        'batch': (bool, False),
    },
    'output': {
        'trajectory': (bool, True),
        'frame_every': (int, None),
    },
}
REQUIRED = {'model': ('name',), 'structure': ('kind',), 'external': ('kind',)}
_COMMON = {'kind', 'radii', 'fixed', 'displace'}
_CLUSTER = _COMMON | {'liquid_fraction', 'spacing', 'shells', 'n_bubbles'}
_CRYSTAL = _COMMON | {'liquid_fraction', 'repeat'}
STRUCTURE_KEYS = {'positions': _COMMON | {'positions', 'box'},
                  'fcc_cluster': _CLUSTER, 'hcp_cluster': _CLUSTER,
                  'fcc_crystal': _CRYSTAL, 'hcp_crystal': _CRYSTAL,
                  'random': _COMMON | {'n_bubbles', 'liquid_fraction', 'polydispersity', 'seed'},
                  'file': _COMMON | {'path', 'index'},
                  'pair': _COMMON | {'separation'}}
# kinds whose structure a liquid fraction defines (a [sweep] can vary it)
LIQUID_FRACTION_KINDS = ('fcc_cluster', 'hcp_cluster', 'fcc_crystal', 'hcp_crystal', 'random')
EXTERNAL_KEYS = {'harmonic_cage': {'kind', 'r0', 'k', 'center'},
                 'wall': {'kind', 'normal', 'offset'},
                 'gravity': {'kind', 'bond_number', 'up'}}


def _is_number(v):
  return isinstance(v, NUMBER) and not isinstance(v, bool)


def _finite_number(v):
  return _is_number(v) and math.isfinite(v)


def _vector(v):
  return isinstance(v, list) and len(v) == 3 and all(_finite_number(x) for x in v)


def _check_type(where, kind, v):
  ok = {
      str: lambda: isinstance(v, str),
      bool: lambda: isinstance(v, bool),
      int: lambda: isinstance(v, int) and not isinstance(v, bool),
      NUMBER: lambda: _finite_number(v),
      VECTOR: lambda: _vector(v),
      VECTOR_LIST: lambda: isinstance(v, list) and len(v) > 0 and all(_vector(x) for x in v),
      NUMBER_OR_LIST: lambda: _finite_number(v) or (
          isinstance(v, list) and len(v) > 0 and all(_finite_number(x) for x in v)),
      INT_LIST: lambda: isinstance(v, list) and len(v) == 3 and all(
          isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in v),
      'box': lambda: _vector(v) or (isinstance(v, list) and len(v) == 3 and all(_vector(x) for x in v)),
      'fixed': lambda: v == 'outer' or (isinstance(v, list) and all(
          isinstance(x, int) and not isinstance(x, bool) for x in v)),
      'displace': lambda: isinstance(v, list) and all(
          isinstance(x, list) and len(x) == 4 and isinstance(x[0], int)
          and all(_finite_number(y) for y in x[1:]) for x in v),
      'auto_bool': lambda: isinstance(v, bool) or v == 'auto',
  }[kind]
  if kind == VECTOR_LIST and isinstance(v, list):
    for n, x in enumerate(v):
      if not _vector(x):
        raise FoamInputError(f'{where}: bubble {n} has position {x!r}; '
                             'expected 3 finite numbers')
  if not ok():
    expected = {str: 'a string', bool: 'true or false', int: 'an integer', NUMBER: 'a finite number',
                VECTOR: 'a list of 3 numbers', VECTOR_LIST: 'a list of [x, y, z] lists',
                NUMBER_OR_LIST: 'a number or a list of numbers',
                INT_LIST: 'a list of 3 positive integers',
                'box': 'a list of 3 lengths or a 3x3 matrix',
                'fixed': '"outer" or a list of bubble indices',
                'displace': 'a list of [bubble, dx, dy, dz]',
                'auto_bool': 'true, false or "auto"'}[kind]
    raise FoamInputError(f'{where}: expected {expected}, got {v!r}')


def _table(name, where, table):
  if not isinstance(table, dict):
    raise FoamInputError(f'{where}: expected a table')
  schema = SCHEMA[name]
  for key in table:
    if key not in schema:
      raise FoamInputError(f'{where}.{key}: unknown key (known: {", ".join(schema)})')
  out = {}
  for key, (kind, default) in schema.items():
    if key in table:
      _check_type(f'{where}.{key}', kind, table[key])
      out[key] = table[key]
    else:
      out[key] = default
  for key in REQUIRED.get(name, ()):
    if key not in table:
      raise FoamInputError(f'{where}.{key}: missing')
  return out


def _choice(where, value, options):
  if value not in options:
    raise FoamInputError(f'{where}: unknown value {value!r} (use one of {", ".join(options)})')


def _positive(where, value, strict=True):
  if value is not None and (value <= 0 if strict else value < 0):
    raise FoamInputError(f'{where}: must be {"> 0" if strict else ">= 0"}, got {value}')


def validate(raw: dict) -> dict:
  """Check a parsed config and fill in defaults (see :data:`SCHEMA`)."""
  for key in raw:
    if key not in SCHEMA:
      raise FoamInputError(f'{key}: unknown table (known: {", ".join(SCHEMA)})')
  for key in ('model', 'structure'):
    if key not in raw:
      raise FoamInputError(f'[{key}]: missing table')
  cfg = {name: _table(name, name, raw.get(name, {}))
         for name in ('model', 'structure', 'equilibrate', 'sweep', 'output')}
  externals = raw.get('external', [])
  if isinstance(externals, dict):
    externals = [externals]
  if not isinstance(externals, list):
    raise FoamInputError('external: expected [[external]] tables')
  cfg['external'] = []
  for n, table in enumerate(externals):
    where = f'external[{n}]'
    ext = _table('external', where, table)
    _choice(f'{where}.kind', ext['kind'], EXTERNALS)
    for key in table:
      if key not in EXTERNAL_KEYS[ext['kind']]:
        raise FoamInputError(f'{where}.{key}: not a key of kind "{ext["kind"]}" '
                             f'(use {", ".join(sorted(EXTERNAL_KEYS[ext["kind"]] - {"kind"}))})')
    if ext['kind'] == 'wall' and table.get('normal') is None:
      raise FoamInputError(f'{where}.normal: missing')
    if ext['kind'] == 'gravity' and table.get('bond_number') is None:
      raise FoamInputError(f'{where}.bond_number: missing')
    _positive(f'{where}.r0', ext['r0'], strict=False)
    _positive(f'{where}.k', ext['k'])
    _positive(f'{where}.bond_number', ext['bond_number'], strict=False)
    cfg['external'].append(ext)

  model = cfg['model']
  _choice('model.name', model['name'], MODELS)
  _positive('model.k', model['k'])
  if model['alpha'] <= 1:
    raise FoamInputError(f'model.alpha: must be > 1, got {model["alpha"]}')
  _positive('model.margin', model['margin'], strict=False)
  _positive('model.tol', model['tol'])
  _positive('model.force_threshold', model['force_threshold'])
  _positive('model.step_tol', model['step_tol'], strict=False)
  _positive('model.max_iterations', model['max_iterations'])
  s = cfg['structure']
  lf = s['liquid_fraction']
  _choice('structure.kind', s['kind'], STRUCTURES)
  for key in raw['structure']:
    if key not in STRUCTURE_KEYS[s['kind']]:
      raise FoamInputError(f'structure.{key}: not a key of kind "{s["kind"]}" (use '
                           f'{", ".join(sorted(STRUCTURE_KEYS[s["kind"]] - {"kind"}))})')
  if s['spacing'] is not None and (lf is not None or cfg['sweep']['liquid_fraction'] is not None):
    raise FoamInputError('structure.spacing: give either spacing or liquid_fraction, not both')
  radii = s['radii'] if isinstance(s['radii'], list) else [s['radii']]
  for n, r in enumerate(radii):
    if r <= 0:
      raise FoamInputError(f'structure.radii: bubble {n} has radius {r}; radii must be > 0')
  if lf is not None and not 0 < lf < 1:
    raise FoamInputError(f'structure.liquid_fraction: must be in (0, 1), got {lf}')
  if s['kind'] == 'positions' and s['positions'] is None:
    raise FoamInputError('structure.positions: missing (needed for kind = "positions")')
  if s['kind'] == 'file' and s['path'] is None:
    raise FoamInputError('structure.path: missing (needed for kind = "file")')
  if s['kind'] in ('fcc_crystal', 'hcp_crystal', 'random') and lf is None \
      and cfg['sweep']['liquid_fraction'] is None:
    raise FoamInputError(f'structure.liquid_fraction: missing (needed for kind = "{s["kind"]}")')
  if s['kind'] == 'random' and s['n_bubbles'] is None:
    raise FoamInputError('structure.n_bubbles: missing (needed for kind = "random")')
  _positive('structure.shells', s['shells'])
  _positive('structure.n_bubbles', s['n_bubbles'])
  _positive('structure.polydispersity', s['polydispersity'], strict=False)
  eq = cfg['equilibrate']
  _choice('equilibrate.method', eq['method'], METHODS)
  _positive('equilibrate.force_tol', eq['force_tol'])
  _positive('equilibrate.max_steps', eq['max_steps'], strict=False)
  _positive('equilibrate.chunk', eq['chunk'])
  _positive('equilibrate.dt', eq['dt'])
  _positive('equilibrate.step', eq['step'])
  _positive('equilibrate.skin', eq['skin'])
  _positive('output.frame_every', cfg['output']['frame_every'])
  sweep = cfg['sweep']
  if sweep['r0'] is not None and not any(e['kind'] == 'harmonic_cage' for e in cfg['external']):
    raise FoamInputError('sweep.r0: needs an [[external]] of kind "harmonic_cage"')
  if sweep['r0'] is not None and sweep['liquid_fraction'] is not None:
    raise FoamInputError('sweep: give one of r0 or liquid_fraction')
  if sweep['batch'] and sweep['r0'] is None:
    raise FoamInputError('sweep.batch: only an r0 sweep runs as one batch')
  for key in ('r0', 'liquid_fraction'):
    if isinstance(sweep[key], (int, float)):
      sweep[key] = [sweep[key]]
  for n, v in enumerate(sweep['r0'] or []):
    if v < 0:
      raise FoamInputError(f'sweep.r0[{n}]: must be >= 0, got {v}')
  for n, v in enumerate(sweep['liquid_fraction'] or []):
    if not 0 < v < 1:
      raise FoamInputError(f'sweep.liquid_fraction[{n}]: must be in (0, 1), got {v}')
  if sweep['liquid_fraction'] is not None and s['kind'] not in LIQUID_FRACTION_KINDS:
    raise FoamInputError(f'sweep.liquid_fraction: kind "{s["kind"]}" has no liquid fraction to '
                         f'vary (use one of {", ".join(LIQUID_FRACTION_KINDS)})')
  if eq['float32'] and eq['force_tol'] is not None and eq['force_tol'] < 1e-6:
    raise FoamInputError(f'equilibrate.force_tol: {eq["force_tol"]} is below what float32 '
                         'reaches; use >= 1e-6 or float32 = false')
  return cfg


def load(path) -> dict:
  """Read and validate a TOML config file."""
  path = Path(path)
  if not path.is_file():
    raise FoamInputError(f'{path}: config file not found')
  try:
    raw = tomllib.loads(path.read_text())
  except tomllib.TOMLDecodeError as error:
    raise FoamInputError(f'{path}: not valid TOML ({error})') from error
  cfg = validate(raw)
  cfg['source'] = str(path)
  return cfg
