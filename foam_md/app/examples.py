"""The example scenes shipped with foam_md: ``foam-md examples`` and ``example:NAME``.

The scenes are the TOML configs of the checkout's ``configs/`` directory, the
one place they are written: tests, scripts and the documentation read them
there, and a wheel carries the same files as ``foam_md/examples/*.toml``
(``package-dir`` in ``pyproject.toml``), so a user with only the wheel can run
one. :func:`directory` finds whichever of the two this foam_md has.

    foam-md examples                          # list the scenes
    foam-md examples mw_tower [DEST]          # copy one out (never over a file)
    foam-md run example:mw_fcc_fixed_cage     # run one where it is
"""
import re
from pathlib import Path

from foam_md.errors import FoamInputError

PREFIX = 'example:'
_PACKAGE = Path(__file__).resolve().parent.parent


def directory() -> Path:
  """The folder of the shipped scenes: ``foam_md/examples`` in an installed
  wheel, the checkout's ``configs/`` otherwise."""
  shipped = _PACKAGE / 'examples'
  return shipped if shipped.is_dir() else _PACKAGE.parent / 'configs'


def names() -> list[str]:
  """The names of the shipped scenes, sorted (file names without ``.toml``)."""
  return sorted(p.stem for p in directory().glob('*.toml'))


def path(name: str) -> Path:
  """The file of the shipped scene ``name``; an unknown name is a
  :class:`~foam_md.errors.FoamInputError` listing the known ones."""
  found = directory() / f'{name}.toml'
  if name not in names():
    raise FoamInputError(f'examples: no example scene "{name}"; the examples are '
                         f'{", ".join(names())}')
  return found


def resolve(config: str) -> str:
  """A config argument as a file path: ``example:NAME`` is the shipped scene
  NAME, anything else is returned as it is."""
  return str(path(config[len(PREFIX):])) if config.startswith(PREFIX) else config


def summary(name: str, width: int = 90) -> str:
  """The first sentence of the comment that opens the scene's file, cut to
  ``width`` characters."""
  lines = []
  for line in path(name).read_text().splitlines():
    if not line.startswith('#'):
      break
    lines.append(line.lstrip('#').strip())
  sentence = re.split(r'(?<=\.)\s(?=[A-Z])', ' '.join(lines), maxsplit=1)[0]
  return sentence if len(sentence) <= width else sentence[:width - 3] + '...'


def copy(name: str, dest=None) -> Path:
  """Copy the shipped scene ``name`` to ``dest`` (a file, or a folder to put
  ``NAME.toml`` in; default the current folder) and return the new file.

  An existing file is never overwritten: it is a
  :class:`~foam_md.errors.FoamInputError` and nothing is written.
  """
  source = path(name)
  target = Path(dest) if dest is not None else Path.cwd()
  if target.is_dir():
    target = target / source.name
  if not target.parent.is_dir():
    raise FoamInputError(f'examples: {target.parent}: no such folder')
  try:
    with open(target, 'xb') as out:  # 'x': fails, writing nothing, if the file exists
      out.write(source.read_bytes())
  except FileExistsError:
    raise FoamInputError(f'examples: {target} exists; not overwritten') from None
  except OSError as error:
    raise FoamInputError(f'examples: cannot write {target} ({error.strerror})') from None
  return target


def command(args) -> int:
  """``foam-md examples [NAME [DEST]]``: list the scenes, or copy one out."""
  if args.name is None:
    width = max(map(len, names()))
    for name in names():
      print(f'{name:<{width}}  {summary(name)}')
    print(f'(in {directory()}; run one with foam-md run {PREFIX}NAME, '
          f'copy one with foam-md examples NAME [DEST])')
    return 0
  print(f'wrote {copy(args.name, args.dest)}')
  return 0
