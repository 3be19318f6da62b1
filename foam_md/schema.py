"""Typed parameters: msgspec structs that validate themselves.

A parameter's type, default and range are written once, as a field of a
:class:`Params` struct with ``Annotated[float, Meta(gt=0)]`` style
constraints. msgspec checks them when a config file is decoded
(``msgspec.toml.decode(..., type=Config)``); msgspec does not check them when
the struct is built in Python, so :meth:`Params.__post_init__` runs every
field through ``msgspec.convert`` against its annotation, and raises
:class:`~foam_md.errors.FoamInputError` naming the field. The same struct is
the Python API object and what ``results.json`` records (``to_dict``).
:func:`message` turns msgspec's errors into one line in the project's words
(``model.k: must be > 0, got -1`` for "Expected `float` > 0.0 - at `$.model.k`").
"""
import functools
import math
import re
import typing

import msgspec
import msgspec.inspect as mi
import numpy as np

from foam_md.errors import FoamInputError

@functools.cache
def _hints(cls) -> dict:
  return typing.get_type_hints(cls, include_extras=True)


def _non_finite(value, where):
  """``(where, number)`` of the first NaN or infinity in ``value`` (nested
  lists), or None."""
  if isinstance(value, float):
    return None if math.isfinite(value) else (where, value)
  for n, x in enumerate(value if isinstance(value, (list, tuple)) else ()):
    found = _non_finite(x, f'{where}[{n}]')
    if found:
      return found
  return None


def _builtin(value):
  """NumPy numbers and arrays as Python ones (msgspec takes only those)."""
  if isinstance(value, (np.ndarray, np.generic)):
    return value.tolist()
  if isinstance(value, (list, tuple)):
    return type(value)(_builtin(v) for v in value)
  return value


def check_nonzero(where: str, vector) -> None:
  """Raise if ``vector`` (already checked finite) is the zero vector."""
  if not any(vector):
    raise FoamInputError(f'{where}: must not be the zero vector')


class Params(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
  """Base of foam_md's parameter structs (see the module docstring). Built
  in Python, each field gets the checks msgspec applies when decoding
  (types, ranges, also of list items; a struct passes as it is, it checked
  itself) and is stored as msgspec converts it (``dt = 1`` becomes 1.0);
  every number must be finite."""

  def __post_init__(self):
    for name, hint in _hints(type(self)).items():
      value, where = _builtin(getattr(self, name)), f'{self.where}.{name}'.lstrip('.')
      try:
        msgspec.structs.force_setattr(self, name, msgspec.convert(value, hint))
      except msgspec.ValidationError as error:
        raise FoamInputError(message(error, hint, value, where)) from None
      bad = _non_finite(getattr(self, name), where)
      if bad:
        raise FoamInputError(f'{bad[0]}: expected a finite number, got {bad[1]!r}')

  @property
  def tag(self):
    """The struct's msgspec tag (its ``kind`` or ``name``), None if untagged."""
    return self.__struct_config__.tag

  @property
  def where(self) -> str:
    """How error messages name this struct: its tag (a config table may
    name itself with a class attribute ``where``)."""
    return f'{type(self).__name__}' if self.tag is None else f'{self.tag}'

  def replace(self, **changes):
    return msgspec.structs.replace(self, **changes)

  def to_dict(self) -> dict:
    """Plain-Python fields (with the tag, for tagged structs)."""
    return msgspec.to_builtins(self)


# -- msgspec's errors in the project's words -----------------------------------

_TYPE_WORDS = {'float': 'a finite number', 'int': 'an integer', 'str': 'a string',
               'bool': 'true or false', 'array': 'a list', 'object': 'a table'}


def _pick(t, value):
  """The member of a union type ``t`` that would decode ``value`` (tables by tag)."""
  if not isinstance(t, mi.UnionType):
    return t
  for member in t.types:
    if isinstance(value, dict) and isinstance(member, mi.StructType) and (
        member.tag is None or value.get(member.tag_field) == member.tag):
      return member
    if isinstance(value, list) and isinstance(member, (mi.ListType, mi.TupleType,
                                                       mi.VarTupleType)):
      return member
  return t


def _walk(t, value, segments):
  """``(type, value)`` at ``segments`` (keys and indices) below ``t``; the
  type is the declared one (a union is not resolved at the last step)."""
  for segment in segments:
    t = _pick(t, value)
    if isinstance(t, mi.StructType):
      t = next((f.type for f in t.fields if f.encode_name == segment), None)
    elif isinstance(t, mi.TupleType):
      t = t.item_types[segment]
    else:
      t = getattr(t, 'item_type', None)
    try:
      value = value[segment]
    except (KeyError, IndexError, TypeError):
      value = None
  return t, value


def _choices(t) -> list:
  """What a value of type ``t`` may be: the tags of a union of tables, the
  values of a literal, true and false, a list."""
  if isinstance(t, mi.UnionType):
    return [c for member in t.types for c in _choices(member)]
  if isinstance(t, mi.StructType):
    return [t.tag] if t.tag is not None else []
  if isinstance(t, mi.LiteralType):
    return list(t.values)
  if isinstance(t, mi.BoolType):
    return ['true', 'false']
  return ['a list'] if isinstance(t, (mi.ListType, mi.VarTupleType)) else []


def _key_message(where, missing, key, t, value):
  """A table's unknown or missing ``key``."""
  table = _pick(t, value)
  keys = [f.encode_name for f in table.fields] if isinstance(table, mi.StructType) else []
  if not where:
    return (f'[{key}]: missing table' if missing
            else f'{key}: unknown table (known: {", ".join(keys)})')
  kind = f'{table.tag_field} = "{table.tag}"' if getattr(table, 'tag', None) else None
  if missing:
    return f'{where}.{key}: missing' + (f' (needed for {kind})' if kind and key != table.tag_field
                                        else '')
  others = {f.encode_name for m in getattr(t, 'types', ()) if isinstance(m, mi.StructType)
            for f in m.fields}
  if kind and key in others:
    owner = {'name': 'model'}.get(table.tag_field, table.tag_field)  # [model] is tagged by name
    return (f'{where}.{key}: not a key of {owner} "{table.tag}" '
            f'(use {", ".join(sorted(keys))})')
  return f'{where}.{key}: unknown key (known: {", ".join(keys)})'


def message(error, root_type, root, prefix: str = '') -> str:
  """One line naming the key for a msgspec ``error`` raised while decoding
  ``root`` (plain data) as ``root_type``; ``prefix`` names ``root``."""
  text, _, path = str(error).partition(' - at `$')
  segments = [int(i) if i else k for k, i in re.findall(r'\.(\w+)|\[(\d+)\]', path.rstrip('`'))]
  where = prefix + ''.join(f'[{s}]' if isinstance(s, int) else f'.{s}' for s in segments)
  where = where.lstrip('.')
  t, value = _walk(mi.type_info(root_type), root, segments)
  if m := re.fullmatch(r'Object (contains unknown|missing required) field `(\w+)`', text):
    return _key_message(where, m[1] == 'missing required', m[2], t, value)
  if m := re.fullmatch(r'Invalid (enum )?value (.*)', text):
    # a bad tag is checked against the union of its table, a bad literal against its own type
    choices = _choices(t if m[1] else _walk(mi.type_info(root_type), root, segments[:-1])[0])
    return f'{where}: unknown value {m[2]} (use one of {", ".join(map(str, choices))})'
  if m := re.fullmatch(r'Expected `\w+` (>=|<=|>|<) (\S+)', text):
    return f'{where}: must be {m[1]} {float(m[2]):g}, got {value!r}'
  if m := re.match(r'Expected `([^`]*)`( of length [^,]*)?', text):
    words = ' or '.join(_TYPE_WORDS.get(w, w) for w in m[1].split(' | '))
    return f'{where}: expected {words}{m[2] or ""}, got {value!r}'
  # raised by a struct's __post_init__, named by its own tag ("wall.normal: ..."):
  # name it by where it sits in the config
  if where and re.match(r'\w+[.:\[]', text):
    return re.sub(r'^\w+', lambda _: where, text, count=1)
  return f'{where}: {text}' if where else text
