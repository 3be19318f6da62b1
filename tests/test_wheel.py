"""foam_md installs without a checkout: the wheel and sdist that ``python -m
build`` makes, installed (not editable) into a fresh virtual environment, run
``foam-md --version`` and a shipped example scene from the wheel's own files.

Kept offline and cheap: the build runs without isolation (setuptools, wheel
and build come with the test extra), the wheel is installed with ``--no-deps``,
and the heavy dependencies (jax, jax-md, ase, ...) are those of this test's
environment, made visible to the new one by a ``.pth`` file that lists this
environment's site-packages. A path line in a ``.pth`` file only adds the
folder to ``sys.path``; it does not run that folder's own ``.pth`` files, so
an editable install of the checkout there stays invisible, and the test checks
that the foam_md imported is the wheel's.
"""
import json
import os
import subprocess
import sys
import sysconfig
import tarfile
import tomllib
import zipfile
from pathlib import Path

import pytest

import foam_md
from foam_md.app import examples

ROOT = Path(__file__).resolve().parent.parent


def _packages_in_checkout():
  # every folder of foam_md with an __init__.py, as a dotted name
  return sorted('.'.join(p.parent.relative_to(ROOT).parts) for p in (ROOT / 'foam_md').rglob('__init__.py'))


@pytest.fixture(scope='module')
def installed(tmp_path_factory):
  tmp = tmp_path_factory.mktemp('wheel')
  dist = tmp / 'dist'
  subprocess.run([sys.executable, '-m', 'build', '--no-isolation', '--outdir', str(dist), str(ROOT)],
                 check=True, capture_output=True, text=True)
  wheel, = dist.glob('foam_md-*.whl')
  sdist, = dist.glob('foam_md-*.tar.gz')
  env = {k: v for k, v in os.environ.items() if k != 'PYTHONPATH'}  # no checkout on the path
  venv = tmp / 'venv'
  subprocess.run([sys.executable, '-m', 'venv', '--without-pip', str(venv)], check=True)
  python = venv / 'bin' / 'python'
  subprocess.run([sys.executable, '-m', 'pip', '--python', str(python), 'install', '--quiet',
                  '--no-deps', '--no-index', str(wheel)], env=env, check=True, capture_output=True,
                 text=True)
  site = subprocess.run([str(python), '-c', 'import sysconfig; print(sysconfig.get_paths()["purelib"])'],
                        check=True, capture_output=True, text=True).stdout.strip()
  (Path(site) / 'test_environment.pth').write_text(sysconfig.get_paths()['purelib'] + '\n')
  work = tmp / 'work'
  work.mkdir()

  def run(*argv, check=True):
    return subprocess.run([str(argv[0] if Path(argv[0]).is_absolute() else venv / 'bin' / argv[0]),
                           *argv[1:]], cwd=work, env=env, capture_output=True, text=True, check=check)
  return dict(wheel=wheel, sdist=sdist, venv=venv, site=Path(site), work=work, run=run)


def test_the_wheel_carries_every_package_and_the_example_scenes(installed):
  names = zipfile.ZipFile(installed['wheel']).namelist()
  packages = sorted({'.'.join(Path(n).parent.parts) for n in names if n.endswith('/__init__.py')})
  assert packages == _packages_in_checkout()  # pyproject's explicit package list is complete
  shipped = sorted(Path(n).stem for n in names if n.startswith('foam_md/examples/'))
  assert shipped == examples.names() and 'mw_fcc_fixed_cage' in shipped
  assert 'foam_md-%s.dist-info/licenses/LICENSE' % foam_md.__version__ in names
  # the sdist has the configs/ the wheel's examples come from, and the citation
  members = tarfile.open(installed['sdist']).getnames()
  root = f'foam_md-{foam_md.__version__}'
  for name in ('configs/mw_fcc_fixed_cage.toml', 'CITATION.cff', 'CHANGELOG.md', 'LICENSE',
               'examples/plot_fcc_cell.py'):
    assert f'{root}/{name}' in members, name


def test_installed_foam_md_is_the_wheels_and_reports_its_version(installed):
  where = installed['run']('python', '-c', 'import foam_md; print(foam_md.__file__)').stdout.strip()
  assert Path(where).parent == installed['site'] / 'foam_md'
  version = installed['run']('foam-md', '--version').stdout.strip()
  assert version == f'foam-md {foam_md.__version__}'
  # pyproject reads the version from foam_md.__version__, not a copy of its own
  assert 'version' not in tomllib.loads((ROOT / 'pyproject.toml').read_text())['project']


def test_a_shipped_example_runs_from_the_wheel(installed):
  run, work = installed['run'], installed['work']
  listing = run('foam-md', 'examples').stdout
  assert all(name in listing for name in examples.names())
  assert str(installed['site'] / 'foam_md' / 'examples') in listing
  done = run('foam-md', 'run', 'example:mw_fcc_fixed_cage', '--out', 'cell', '--quiet')
  results = json.loads((work / 'cell' / 'results.json').read_text())
  assert results['converged'] and results['valid'] and results['n_bubbles'] == 13
  # the centre returns to the origin of the fixed 12 (Fig. 4.1 of the original study)
  assert max(abs(x) for x in results['positions'][0]) < 1e-8
  assert done.stdout == ''
  copied = run('foam-md', 'examples', 'mw_tower', 'tower.toml')
  assert copied.returncode == 0
  assert (work / 'tower.toml').read_bytes() == (ROOT / 'configs' / 'mw_tower.toml').read_bytes()
  again = run('foam-md', 'examples', 'mw_tower', 'tower.toml', check=False)
  assert again.returncode == 2 and again.stderr.count('\n') == 1
  assert again.stderr.startswith('foam-md: error: examples:') and 'not overwritten' in again.stderr
