"""Results analysis: contacts, energies, pressure and validity of a state.

:func:`analyse` turns a scene's evaluation at positions ``R`` (energies,
forces and the model's contact report) into an :class:`Analysis`, whose
:meth:`Analysis.to_json` is the per-state part of ``results.json``. It knows
nothing of a particular model: the report gives the contacts ``[c]``, their
forces, per-contact extra fields (Morse-Witten facet displacements), extra
results (per-bubble energies, solver statistics) and its validity.
"""
from dataclasses import dataclass, field
from typing import NamedTuple, Optional

import numpy as np

from foam_md import bubbles, mechanics
from foam_md.walls import beyond_walls


class Evaluation(NamedTuple):
  """A scene evaluated at one configuration (numpy): ``contact_energy``,
  ``external_energy`` (gamma R0^2), net ``forces`` ``[n, 3]`` (fixed bubbles'
  rows zeroed) and the model's contact ``report``."""
  contact_energy: np.ndarray
  external_energy: np.ndarray
  forces: np.ndarray
  report: object


@dataclass(frozen=True)
class Analysis:
  """Contacts, energies, pressure and validity of one state.

  Attributes:
    valid: the state is a solution of the model (always for Durian);
      validity_reason: one line why not; invalid_bubbles: the bubbles concerned.
    contacts: one dict per force-carrying contact: ``i``, ``j`` or ``wall``,
      ``force``, ``overlap``, ``distance``, ``direction`` and the model's fields.
    outside_accurate_range: indices into ``contacts`` of forces above the
      model's ``force_threshold``.
    energy: ``{'total', 'contacts', 'external'}`` (gamma R0^2).
    pressure: contact virial ``sum_c f_c d_c / 3V`` of the bubble pairs
      (gamma / R0; None in free space); liquid_fraction (None in free space).
    extra: the model's own results (Morse-Witten: ``bubble_energies``, ``solver``).
    stress: the stress tensor ``[3, 3]`` as nested lists (gamma / R0,
      :meth:`foam_md.scene.Scene.stress`; trace / 3 = pressure), None in free
      space or where it is not finite.
    contact_number: Z, mean force-carrying contacts per non-rattler bubble;
      rattlers: the bubbles with fewer than 4, removed recursively
      (:mod:`foam_md.mechanics`).
  """
  valid: bool
  validity_reason: Optional[str]
  invalid_bubbles: list
  contacts: list
  outside_accurate_range: list
  energy: dict
  pressure: Optional[float]
  liquid_fraction: Optional[float]
  extra: dict = field(default_factory=dict)
  stress: Optional[list] = None
  contact_number: float = 0.
  rattlers: list = field(default_factory=list)

  def to_json(self) -> dict:
    out = {'valid': self.valid, 'validity_reason': self.validity_reason,
           'invalid_bubbles': self.invalid_bubbles}
    out.update(self.extra)
    out.update(contacts=self.contacts, outside_accurate_range=self.outside_accurate_range,
               energy=self.energy, pressure=self.pressure, stress=self.stress,
               liquid_fraction=self.liquid_fraction, contact_number=self.contact_number,
               rattlers=self.rattlers)
    return out


def contact_records(report) -> list:
  """One dict per contact of ``report`` that carries force."""
  con, force = report.contacts, report.force
  records = []
  for c in np.flatnonzero(con.mask & (force > 0)):
    rec = {'i': int(con.i[c])}
    if con.wall[c] >= 0:
      rec['wall'] = int(con.wall[c])
    else:
      rec['j'] = int(con.j[c])
    rec.update(force=float(force[c]), overlap=float(con.overlap[c]),
               distance=float(con.distance[c]), direction=con.direction[c].tolist())
    rec.update(report.contact_fields(c))
    records.append(rec)
  return records


def physical(evaluation: Evaluation, positions, walls) -> tuple:
  """``(valid, reason, bubbles)`` of what makes any model's state
  unphysical: a number that is not finite, a bubble centre beyond a wall."""
  numbers = [np.asarray(positions), evaluation.forces, evaluation.contact_energy,
             evaluation.external_energy, evaluation.report.force]
  if not all(np.all(np.isfinite(x)) for x in numbers):
    bad = np.flatnonzero(~np.all(np.isfinite(np.asarray(positions)), axis=1)
                         | ~np.all(np.isfinite(evaluation.forces), axis=1))
    return False, 'the state is not finite', sorted(int(b) for b in bad)
  beyond = beyond_walls(positions, walls)
  if beyond:
    i, w, s = beyond[0]
    return (False, f'bubble {i} is beyond wall {w} (centre {-s:.4g} behind its plane)',
            sorted({b for b, _, _ in beyond}))
  return True, None, []


def analyse(evaluation: Evaluation, positions, radii, space, walls,
            force_threshold: float, stress=None, fixed=None) -> Analysis:
  """The :class:`Analysis` of an evaluation of bubbles at ``positions``
  ``[n, 3]`` with ``radii`` ``[n]`` in ``space`` (:class:`foam_md.space.Space`)
  with ``walls``: valid when the state is physical (:func:`physical`) and the
  model's report says it is a solution of the model. ``stress``: its stress
  tensor ``[3, 3]`` (or None); ``fixed`` ``[n]``: bubbles that never move
  (never rattlers)."""
  report = evaluation.report
  valid, reason, invalid_bubbles = physical(evaluation, positions, walls)
  if valid:
    valid, reason, invalid_bubbles = report.validity(radii)
  records = contact_records(report)
  for rec in records:
    if 'wall' in rec:  # the wall named: "wall" or "cylinder" (results["walls"][k] has the rest)
      rec['wall_kind'] = walls[rec['wall']].tag
  i, j = mechanics.force_contacts(report)
  rattler = mechanics.rattlers(i, j, len(radii), fixed)
  # + 0. turns the -0. of a foam without contacts (-Phi at f = 0) into 0.
  e_contacts = float(evaluation.contact_energy) + 0.
  e_external = float(evaluation.external_energy) + 0.
  pressure = liquid_fraction = None
  if space.periodic:
    con, force = report.contacts, report.force
    pair = (con.wall < 0) & con.mask & (force > 0)
    pressure = float(np.sum(force[pair] * con.distance[pair]) / (3. * space.volume))
    liquid_fraction = float(bubbles.liquid_fraction(radii, space.box))
  return Analysis(bool(valid), reason, invalid_bubbles, records,
                  [m for m, r in enumerate(records) if r['force'] > force_threshold],
                  {'total': e_contacts + e_external, 'contacts': e_contacts,
                   'external': e_external},
                  pressure, liquid_fraction, report.extra(),
                  np.asarray(stress).tolist() if stress is not None and np.all(np.isfinite(stress))
                  else None,
                  mechanics.contact_number(i, j, len(radii), rattler),
                  np.flatnonzero(rattler).tolist())
