"""The package passes ``ruff check`` with the rules of pyproject.toml
(``[tool.ruff.lint]``: unused and undefined names, B020, mccabe complexity
at most 12); a function over the limit carries ``# noqa: C901`` and a
comment saying why."""
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_passes():
  done = subprocess.run([sys.executable, '-m', 'ruff', 'check', '--no-cache', 'foam_md'],
                        cwd=ROOT, capture_output=True, text=True)
  assert done.returncode == 0, done.stdout + done.stderr


def test_every_complexity_exemption_says_why():
  for path in (ROOT / 'foam_md').rglob('*.py'):
    lines = path.read_text().splitlines()
    for n, line in enumerate(lines):
      if re.search(r'#\s*noqa:\s*C901', line):
        reason = line.split('C901', 1)[1].strip(' ()') or lines[n - 1].strip()
        assert len(reason) > 10, f'{path.name}:{n + 1}: a C901 exemption without a reason'
