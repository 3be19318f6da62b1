"""One protocol for every energy of a scene: an ``(init, apply)`` pair.

As optax's ``GradientTransformation`` is a pair ``(init, update)`` with an
empty state for stateless transformations, an :class:`Interaction` is

- ``init(R, neighbor=None, capacity=None) -> state``, called on the host: it
  sizes whatever the state holds from the data, as ``neighbor_fn.allocate``
  sizes a neighbour list, and is at least ``capacity`` large (a capacity an
  earlier state reached, see :func:`next_capacity`);
- ``apply(R, state, neighbor=None, **kwargs) -> (energy, state)``, traced: the
  energy (gamma R0^2) at positions ``R`` ``[n, 3]`` and the state to hand to
  the next call. ``kwargs`` are traced parameters (a cage's ``r0``) and reach
  the displacement function, so jax-md's ``perturbation`` and ``box`` work.

A state is a pytree with ``overflow`` (traced bool: it ran out of capacity,
redo the work with a larger one), ``capacity`` (host int, a tuple of ints
for a state with several sizes, or None for a state without one) and
``out_of_range`` (traced bool: the last evaluation
left the model's range of validity, e.g. the Morse-Witten contact equations
lost their solution; a run stops at the step where that happens). Durian and the external fields have an empty state; the
Morse-Witten state holds the last contact forces and the slot table
(:class:`foam_md.morse_witten.MorseWittenState`).
"""
import functools
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
from jax_md import dataclasses


class Interaction(NamedTuple):
  """An energy with a state carried from call to call (see the module docstring)."""
  init: Callable
  apply: Callable


class Unbounded:
  """Mixin of states that hold nothing sized and have no range of
  validity: never overflow, no capacity, never out of range."""

  @property
  def overflow(self):
    return jnp.zeros((), bool)

  @property
  def out_of_range(self):
    return jnp.zeros((), bool)

  @property
  def capacity(self):
    return None


@dataclasses.dataclass
class EmptyState(Unbounded):
  """The state of an energy that carries nothing."""


@dataclasses.dataclass
class States:
  """The states of the terms of an interaction made by :func:`combine`, in order."""
  parts: tuple

  @property
  def overflow(self):
    # elementwise, so that a batch of states keeps one flag per member
    return functools.reduce(jnp.logical_or, [p.overflow for p in self.parts])

  @property
  def out_of_range(self):
    return functools.reduce(jnp.logical_or, [p.out_of_range for p in self.parts])

  @property
  def capacity(self):
    return tuple(p.capacity for p in self.parts)


def stateless(energy_fn: Callable, uses_neighbor: bool = False) -> Interaction:
  """The :class:`Interaction` of a plain ``energy_fn(R, **kwargs)`` (or
  ``energy_fn(R, neighbor, **kwargs)`` with ``uses_neighbor``)."""
  def init(R=None, neighbor=None, capacity=None):
    return EmptyState()

  def apply(R, state, neighbor=None, **kwargs):
    energy = energy_fn(R, neighbor, **kwargs) if uses_neighbor else energy_fn(R, **kwargs)
    return energy, state
  return Interaction(init, apply)


def combine(*terms: Interaction) -> Interaction:
  """The sum of interactions; its state is :class:`States` of theirs (all
  terms see the same neighbour list)."""
  if len(terms) == 1:
    return terms[0]

  def init(R, neighbor=None, capacity=None):
    capacity = capacity or (None,) * len(terms)
    return States(tuple(t.init(R, neighbor, c) for t, c in zip(terms, capacity)))

  def apply(R, state, neighbor=None, **kwargs):
    total, parts = jnp.zeros((), R.dtype), []
    for term, part in zip(terms, state.parts):
      energy, part = term.apply(R, part, neighbor, **kwargs)
      total, parts = total + energy, parts + [part]
    return total, States(tuple(parts))
  return Interaction(init, apply)


def energy_function(interaction: Interaction, state) -> Callable:
  """``energy_fn(R, neighbor=None, **kwargs)`` at a fixed ``state`` (the
  energy for ``jax.grad``, ``jax_md.quantity.stress`` and analysis)."""
  def energy_fn(R, neighbor=None, **kwargs):
    return interaction.apply(R, state, neighbor, **kwargs)[0]
  return energy_fn


def next_capacity(state) -> Optional[object]:
  """The capacity a fresh state needs after ``state`` (host): the same, or
  a quarter more (at least 4) for each part that overflowed (in a batch of
  states: that overflowed in any member)."""
  if isinstance(state, States):
    return tuple(next_capacity(p) for p in state.parts)
  capacity = state.capacity
  if capacity is None or not bool(jnp.any(state.overflow)):
    return capacity
  if isinstance(capacity, tuple):  # a state with several sizes grows them all
    return tuple(c + max(4, c // 4) for c in capacity)
  return capacity + max(4, capacity // 4)


def stack(states: list):
  """One batched pytree from equal-shaped states (leading axis ``[b]``)."""
  return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *states)
