"""The documentation site builds with Sphinx, every warning an error, and its
API reference documents every public module.

The build runs on a copy of docs/ and examples/ (sphinx-gallery writes its
pages next to the sources) with ``plot_gallery=0``: the gallery pages are made
without running the examples, which tests/test_examples.py runs.
"""
import pkgutil
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import foam_md

ROOT = Path(__file__).resolve().parent.parent


def public_modules():
  return sorted(m.name for m in pkgutil.walk_packages(foam_md.__path__, 'foam_md.')
                if not any(part.startswith('_') for part in m.name.split('.')))


def test_the_api_reference_has_every_public_module():
  documented = re.findall(r'^\.\. automodule:: (foam_md\.\S+)$', (ROOT / 'docs' / 'api.md').read_text(),
                          flags=re.M)
  assert sorted(documented) == public_modules()


def test_every_page_is_in_a_toctree():
  index = (ROOT / 'docs' / 'index.md').read_text()
  pages = sorted(str(p.relative_to(ROOT / 'docs').with_suffix(''))
                 for p in (ROOT / 'docs').rglob('*.md') if '_build' not in p.parts)
  assert [p for p in pages if p not in index and p != 'index'] == []


def test_the_site_builds_with_warnings_as_errors(tmp_path):
  pytest.importorskip('sphinx', reason='the docs extra is not installed')
  for part in ('docs', 'examples'):
    shutil.copytree(ROOT / part, tmp_path / part,
                    ignore=shutil.ignore_patterns('_build', 'auto_examples', 'sg_execution_times.rst'))
  shutil.copy(ROOT / 'CHANGELOG.md', tmp_path)
  out = tmp_path / 'html'
  build = subprocess.run([sys.executable, '-m', 'sphinx', '-W', '--keep-going', '-b', 'html', '-q',
                          '-D', 'plot_gallery=0', str(tmp_path / 'docs'), str(out)],
                         capture_output=True, text=True)
  assert build.returncode == 0, build.stderr[-5000:]
  for page in ('index', 'getting_started', 'guide/scenes', 'physics', 'validation', 'api', 'config',
               'auto_examples/index', 'auto_examples/plot_two_bubbles', 'citing'):
    assert (out / f'{page}.html').is_file(), page
  api = (out / 'api.html').read_text()
  # autodoc found the docstrings (not just the headings)
  assert 'FoamCalculator' in api and 'relax_at_pressure' in api and 'Scene' in api


def _commands(markdown, heading):
  """The lines of the first code block under ``## heading`` of a Markdown text."""
  section = markdown.split(f'\n## {heading}\n', 1)[1].split('\n## ', 1)[0]
  block = section.split('```', 2)[1]
  return [line.strip() for line in block.splitlines()[1:] if line.strip() and not line.startswith('#')]


def test_the_readmes_install_and_test_commands_are_what_ci_runs():
  readme = (ROOT / 'README.md').read_text()
  ci = [line.strip() for line in (ROOT / '.ci' / 'run').read_text().splitlines()]
  for heading in ('Install', 'Test'):
    commands = _commands(readme, heading)
    assert commands and all(command in ci for command in commands), (heading, commands)


def test_the_readmes_links_to_the_docs_exist():
  readme = (ROOT / 'README.md').read_text()
  links = re.findall(r'\]\(((?!https?:)[^)#]+)', readme)
  assert links and [link for link in links if not (ROOT / link).exists()] == []
