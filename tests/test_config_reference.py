"""docs/config.md is the current output of scripts/config_reference.py (the
reference of every config key, generated from the msgspec schema)."""
import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _script():
  spec = importlib.util.spec_from_file_location('config_reference',
                                                ROOT / 'scripts' / 'config_reference.py')
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


def test_the_config_reference_is_current():
  script = _script()
  assert (ROOT / 'docs' / 'config.md').read_text() == script.render(), (
      'docs/config.md is stale: run python scripts/config_reference.py')


def test_the_reference_states_each_schema_default():
  from foam_md.app.config import Equilibrate
  text = (ROOT / 'docs' / 'config.md').read_text()
  # one row per key, with the default its struct field gives
  assert f'| `max_steps` | integer (>= 0) | `{Equilibrate().max_steps}` |' in text
  assert '| `positions` | list of 3 number (length >= 1) | *required* |' in text
