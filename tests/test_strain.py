"""Energies take jax-md's strain: ``jax_md.quantity.stress`` of a relaxed foam
against central differences of the energy of the affinely deformed box, for
both models, in a cubic and a triclinic box. For Morse-Witten the stress is the
derivative of the energy, non-central terms from the Green's function
included; only its trace equals the contact virial."""
import numpy as np
import pytest
import jax
import jax.numpy as jnp
from jax_md import quantity, space as jmd_space

from foam_md import bubbles, durian, morse_witten, structures
from foam_md.models import Durian, MorseWitten
from foam_md.scene import Scene


def _relaxed(atoms, model, seed):
  R, radii, box = bubbles.to_arrays(atoms)
  R = R + np.random.default_rng(seed).normal(scale=0.04, size=R.shape)
  # Durian springs first: a random start overlaps past the Morse-Witten range
  R = Scene(R, radii, box, Durian()).equilibrate(force_tol=1e-6).position
  scene = Scene(R, radii, box, model)
  result = scene.equilibrate(force_tol=1e-10)
  assert result.converged and not scene.uses_neighbor_list
  return scene, np.asarray(result.position)


SYSTEMS = {
    # (atoms, its box is orthorhombic)
    'cubic': (lambda: structures.random_packing(40, 0.28, 0.05, seed=2), True),
    'triclinic': (lambda: structures.hcp_crystal(0.2, (3, 3, 2)), False),
}


@pytest.mark.parametrize('model', [Durian(), MorseWitten()], ids=['durian', 'morse_witten'])
@pytest.mark.parametrize('system', list(SYSTEMS))
def test_stress_is_the_strain_derivative_of_the_energy(model, system):
  build, orthorhombic = SYSTEMS[system]
  scene, R = _relaxed(build(), model, seed=len(system))
  assert scene.space.orthorhombic == orthorhombic
  radii, cell = scene.radii, scene.space.box
  stress = np.asarray(quantity.stress(scene.energy_fn, jnp.asarray(R), scene.space.side))
  # reference: the energy of the deformed box (rows a -> (I + e) a) with the
  # positions carried along, in periodic_general space with the box traced
  displacement, _ = jmd_space.periodic_general(jnp.asarray(cell.T), fractional_coordinates=False)
  if isinstance(model, Durian):
    energy = durian.durian(displacement, radii)
  else:
    energy = morse_witten.morse_witten(displacement, radii)[0]
  energy = jax.jit(energy)
  volume = abs(np.linalg.det(cell))
  h = 1e-6
  reference = np.zeros((3, 3))
  for a in range(3):
    for b in range(3):
      values = []
      for sign in (1., -1.):
        F = np.eye(3)
        F[a, b] += sign * h
        values.append(float(energy(jnp.asarray(R @ F.T), box=jnp.asarray(F @ cell.T))))
      reference[a, b] = -(values[0] - values[1]) / (2 * h) / volume
  scale = np.abs(reference).max()
  assert scale > 1e-3  # a compressed foam
  np.testing.assert_allclose(stress, reference, atol=2e-7 * scale)
  np.testing.assert_allclose(stress, stress.T, atol=1e-10 * scale)
  # the trace is the contact virial pressure the analysis reports
  pressure = scene.analyse(R).pressure
  assert np.trace(stress) / 3 == pytest.approx(pressure, rel=1e-9)
