"""Import jax-md's submodules without running its package initialiser.

``jax_md/__init__.py`` imports every submodule (``energy`` pulls in flax,
ml_collections and e3nn; ``rigid_body`` runs ~120 small XLA compilations), which
costs about 6 s on a 2-core machine. foam_md uses only ``space``, ``partition``,
``smap``, ``minimize``, ``simulate``, ``quantity`` and ``dataclasses``, so before
the first ``import jax_md`` we register the package object without executing its
``__init__``; submodules then load on demand (also through attribute access,
``jax_md.energy``), so user code that imports jax_md afterwards keeps working.
If jax_md was imported already, nothing is changed.
"""
import importlib
import importlib.util
import sys


def install() -> None:
  if 'jax_md' in sys.modules:
    return
  spec = importlib.util.find_spec('jax_md')
  if spec is None or spec.submodule_search_locations is None:
    return  # let the ordinary import raise its own error
  package = importlib.util.module_from_spec(spec)

  def __getattr__(name):
    if name.startswith('__'):
      raise AttributeError(name)
    try:
      return importlib.import_module(f'jax_md.{name}')
    except ModuleNotFoundError as error:
      raise AttributeError(f"module 'jax_md' has no attribute {name!r}") from error

  package.__getattr__ = __getattr__
  sys.modules['jax_md'] = package
