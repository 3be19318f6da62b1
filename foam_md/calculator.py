"""ASE calculator for foam_md energies, so ASE's optimisers and cell tools work.

    atoms = structures.fcc_cluster(0.2)
    atoms.calc = FoamCalculator(MorseWitten())
    BFGS(atoms).run(fmax=1e-8)

    crystal = structures.fcc_crystal(0.25, (2, 2, 2))
    crystal.calc = FoamCalculator(Durian())
    FIRE(FrechetCellFilter(crystal, scalar_pressure=0.05)).run(fmax=1e-8)  # box and bubbles

Radii come from the per-atom array ``radius`` (1 where absent), the box from
the cell when ``pbc`` is set. Fixed bubbles are ASE constraints (``FixAtoms``),
which ASE applies itself: the calculator returns the full forces. Energies in
gamma R0^2, forces in gamma R0, stresses in gamma / R0, lengths in R0 (ASE's
eV and Angstrom labels stand for these units).

A periodic scene is built (and compiled) once, for the first cell; a later
cell is that box deformed, ``F = (cell0^-1 cell)^T``, evaluated as the traced
``perturbation`` of the same program (:class:`foam_md.deform.Deformable`, as
the barostat and strain paths do), so a cell filter's every step does not
compile anew.
"""
import numpy as np
from ase.calculators.calculator import Calculator, all_changes
from ase.stress import full_3x3_to_voigt_6_stress

from foam_md import bubbles
from foam_md.deform import Deformable
from foam_md.models import Durian
from foam_md.scene import Scene


class FoamCalculator(Calculator):
  """Energy, forces and stress of a foam_md model (:mod:`foam_md.models`).

  Args:
    model: the interaction (default :class:`~foam_md.models.Durian`).
    externals: cages, fields and walls as for :class:`~foam_md.scene.Scene`
      (in a periodic cell, fields, and walls that a change of the cell does not
      map onto themselves, work in the first cell only: another cell is a
      :class:`~foam_md.errors.FoamInputError`).
    neighbor_list: ``'auto'``, True or False.

  After a calculation, ``results['valid']`` tells whether the Morse-Witten
  contact solve stayed inside the model's range (always True for Durian).
  ``results['stress']`` (periodic cells only) is ASE's: ``(1/V) dE/de`` in
  Voigt order xx, yy, zz, yz, xz, xy, tension positive, that is minus
  :meth:`Scene.stress <foam_md.scene.Scene.stress>` (whose trace / 3 is the
  osmotic pressure); ASE's ``FrechetCellFilter(atoms, scalar_pressure=p)``
  then relaxes box and bubbles to the osmotic pressure ``p``.
  """
  implemented_properties = ['energy', 'free_energy', 'forces', 'stress']

  def __init__(self, model=None, externals=(), neighbor_list='auto', **kwargs):
    super().__init__(**kwargs)
    self.model, self.externals, self.neighbor_list = model or Durian(), tuple(externals), neighbor_list
    self._body, self._key = None, None

  def _deformable(self, atoms):
    """The compiled body of these bubbles: a :class:`Deformable` periodic
    scene (its first cell the reference) or a free-space :class:`Scene`."""
    positions, radii, box = bubbles.to_arrays(atoms)
    key = (len(atoms), radii.tobytes(), box is None)
    if key != self._key:
      scene = Scene(positions, radii, box, self.model, self.externals,
                    neighbor_list=self.neighbor_list)
      self._body = scene if box is None else Deformable(scene)
      self._key = key
    return self._body, positions, box

  def calculate(self, atoms=None, properties=('energy',), system_changes=all_changes):
    super().calculate(atoms, properties, system_changes)
    body, positions, box = self._deformable(self.atoms)
    if box is None:
      ev = body.evaluate(positions)
      forces, stress, scene = ev.forces, None, body
    elif np.array_equal(box, body.base.space.box):  # the first cell: fields and walls work
      # (P = I, traced like any later cell's, so the program compiles once)
      scene, P = body.base, np.eye(3)
      ev = scene.evaluate(positions, perturbation=P)
      forces, stress = ev.forces, scene.stress(positions, perturbation=P)
    else:
      F = np.linalg.solve(body.base.space.box, box).T  # this cell = F (first cell)
      body.check(F, 'FoamCalculator')
      P, scene = body.perturbation(F), body.scene  # P: of the (maybe shrunk) reference
      R = positions @ np.linalg.inv(P).T
      ev = scene.evaluate(R, perturbation=P)
      forces = ev.forces @ np.linalg.inv(P)  # the minimiser's gradient is P^T f
      stress = scene.stress(R, perturbation=P)
    energy = float(ev.contact_energy + ev.external_energy)
    self.results = {'energy': energy, 'free_energy': energy,
                    'forces': np.asarray(forces, dtype=float),
                    'valid': bool(ev.report.validity(scene.radii)[0])}
    if stress is not None:
      self.results['stress'] = full_3x3_to_voigt_6_stress(-np.asarray(stress, float))
