"""docs/modules.md lists every module of the package once, and only modules
that exist (the map stays true as modules come and go)."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_module_map_lists_every_module_once():
  modules = set()
  for path in (ROOT / 'foam_md').rglob('*.py'):
    parts = path.relative_to(ROOT).with_suffix('').parts
    if parts[-1] == '__init__':
      continue
    if parts[:2] == ('foam_md', 'morse_witten'):  # listed as one subpackage
      parts = parts[:2]
    modules.add('.'.join(parts))
  text = (ROOT / 'docs' / 'modules.md').read_text()
  rows = re.findall(r'^\| `(foam_md[\w.]*)` \|', text, flags=re.M)
  assert sorted(rows) == sorted(set(rows)), 'a module listed twice'
  assert set(rows) == modules
