"""Typed parameters: msgspec structs that validate themselves.

A parameter's type, default and range are written once, as a field of a
:class:`Params` struct with ``Annotated[float, Meta(gt=0)]`` style
constraints. msgspec checks them when a config file is decoded
(``msgspec.toml.decode(..., type=Config)``); msgspec does not check them when
the struct is built in Python, so :meth:`Params.__post_init__` applies the
same constraints, read from the annotations, and raises
:class:`~foam_md.errors.FoamInputError` naming the field. The same struct is
the Python API object and what ``results.json`` records (``to_dict``).
"""
import functools
import math

import msgspec
import numpy as np

from foam_md.errors import FoamInputError

_BOUNDS = (('gt', lambda v, b: v > b, '>'), ('ge', lambda v, b: v >= b, '>='),
           ('lt', lambda v, b: v < b, '<'), ('le', lambda v, b: v <= b, '<='))


@functools.cache
def _constraints(cls):
  """``{field: [(op, bound)]}`` from the ``Meta`` annotations of ``cls``."""
  out = {}
  for field in msgspec.inspect.type_info(cls).fields:
    types = getattr(field.type, 'types', (field.type,))  # unions: every member
    for t in types:
      bounds = [(symbol, test, getattr(t, name)) for name, test, symbol in _BOUNDS
                if getattr(t, name, None) is not None]
      if bounds:
        out[field.name] = bounds
  return out


def check_number(where: str, value, bounds=()):
  """Raise unless ``value`` is a finite real number within ``bounds``."""
  if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
    raise FoamInputError(f'{where}: expected a finite number, got {value!r}')
  for symbol, test, bound in bounds:
    if not test(value, bound):
      raise FoamInputError(f'{where}: must be {symbol} {bound:g}, got {value:g}')


def check_vector(where: str, value, nonzero: bool = False):
  """Raise unless ``value`` is 3 finite numbers (not all zero with ``nonzero``)."""
  v = np.asarray(value, dtype=object)
  if v.shape != (3,):
    raise FoamInputError(f'{where}: expected 3 numbers, got {list(value)!r}')
  for x in value:
    check_number(where, x)
  if nonzero and not any(value):
    raise FoamInputError(f'{where}: must not be the zero vector')


class Params(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
  """Base of foam_md's parameter structs (see the module docstring)."""

  def __post_init__(self):
    for field, bounds in _constraints(type(self)).items():
      value = getattr(self, field)
      if value is not None:
        check_number(f'{self.where}.{field}', value, bounds)

  @property
  def where(self) -> str:
    """How error messages name this struct (its config table and kind)."""
    tag = msgspec.inspect.type_info(type(self)).tag
    return f'{type(self).__name__}' if tag is None else f'{tag}'

  def replace(self, **changes):
    return msgspec.structs.replace(self, **changes)

  def to_dict(self) -> dict:
    """Plain-Python fields (with the tag, for tagged structs)."""
    return msgspec.to_builtins(self)
