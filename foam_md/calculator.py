"""ASE calculator for foam_md energies, so ASE's optimisers and tools work.

    atoms = structures.fcc_cluster(0.2)
    atoms.calc = FoamCalculator(MorseWitten())
    BFGS(atoms).run(fmax=1e-8)

Radii come from the per-atom array ``radius`` (1 where absent), the box from
the cell when ``pbc`` is set. Fixed bubbles are ASE constraints (``FixAtoms``),
which ASE applies itself: the calculator returns the full forces. Energies in
gamma R0^2, forces in gamma R0, lengths in R0 (ASE's eV and Angstrom labels
stand for these units).
"""
import numpy as np
from ase.calculators.calculator import Calculator, all_changes

from foam_md import bubbles
from foam_md.models import Durian
from foam_md.scene import Scene


class FoamCalculator(Calculator):
  """Energy and forces of a foam_md model (:mod:`foam_md.models`).

  Args:
    model: the interaction (default :class:`~foam_md.models.Durian`).
    externals: cages, fields and walls as for :class:`~foam_md.scene.Scene`.
    neighbor_list: ``'auto'``, True or False.

  After a calculation, ``results['valid']`` tells whether the Morse-Witten
  contact solve stayed inside the model's range (always True for Durian).
  """
  implemented_properties = ['energy', 'free_energy', 'forces']

  def __init__(self, model=None, externals=(), neighbor_list='auto', **kwargs):
    super().__init__(**kwargs)
    self.model, self.externals, self.neighbor_list = model or Durian(), tuple(externals), neighbor_list
    self._scene, self._key = None, None

  def _scene_for(self, atoms):
    positions, radii, box = bubbles.to_arrays(atoms)
    key = (len(atoms), radii.tobytes(), None if box is None else box.tobytes())
    if key != self._key:
      self._scene = Scene(positions, radii, box, self.model, self.externals,
                          neighbor_list=self.neighbor_list)
      self._key = key
    return self._scene, positions

  def calculate(self, atoms=None, properties=('energy',), system_changes=all_changes):
    super().calculate(atoms, properties, system_changes)
    scene, positions = self._scene_for(self.atoms)
    e_contacts, e_external, forces, report = scene.evaluate(positions)
    energy = float(e_contacts + e_external)
    self.results = {'energy': energy, 'free_energy': energy,
                    'forces': np.asarray(forces, dtype=float),
                    'valid': bool(report.validity(scene.radii)[0])}
