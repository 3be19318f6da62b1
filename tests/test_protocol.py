"""The interaction protocol: a third model, written here without touching the
package (Hertzian soft spheres), runs through Scene, the minimisers and the
analysis; energies take jax-md's strain (see test_strain.py)."""
from typing import Annotated

import numpy as np
import pytest
import jax.numpy as jnp
from jax_md import smap, space as jmd_space
from msgspec import Meta
from scipy.optimize import brentq

from foam_md import contacts, durian, structures
from foam_md.external import HarmonicCage
from foam_md.interaction import stateless
from foam_md.models import ModelParts, value_and_grad_report
from foam_md.schema import Params
from foam_md.scene import Scene


class Hertz(Params, tag='hertz', tag_field='name', kw_only=True):
  """Hertzian spheres: energy (2k/5) delta^(5/2), force k delta^(3/2)."""
  k: Annotated[float, Meta(gt=0)] = 1.0
  force_threshold: float = 1.0
  default_dt = 0.1

  def interaction_range(self, radii):
    return 2. * float(np.max(radii))

  def build(self, space, radii, walls, neighbors, free):
    assert neighbors is None and not walls  # enough for this test
    radii = jnp.asarray(radii)
    metric = jmd_space.canonicalize_displacement_or_metric(space.displacement)
    pair = lambda dr, sigma, **kw: 0.4 * self.k * jnp.maximum(sigma - dr, 0.) ** 2.5
    energy = smap.pair(pair, metric, sigma=(jnp.add, radii), ignore_unused_parameters=True)
    energy_fn = lambda R, neighbor=None, **kw: energy(R, **kw)
    i, j = contacts.all_pairs(len(radii))

    def report(R, neighbor=None, **kw):
      # the Durian report with its exponent is the Hertzian one
      return durian.contact_forces(space.displacement, R, radii, i, j, (), self.k, 2.5, **kw)
    interaction = stateless(energy_fn, uses_neighbor=True)
    return ModelParts(None, interaction, value_and_grad_report(energy_fn, report),
                      interaction, None)


def test_a_third_model_runs_through_scene_minimiser_and_analysis():
  # two unit bubbles at +-r in the cage k_p (r - r0)^2: k (2 - 2r)^(3/2) = 2 k_p (r - r0)
  r0 = 0.6
  scene = Scene(structures.bubble_pair(2.0).positions, 1.0, model=Hertz(k=2.0),
                externals=[HarmonicCage(r0=r0)])
  r_star = brentq(lambda r: 2.0 * (2 - 2 * r) ** 1.5 - 2 * (r - r0), r0, 1.)
  for method in ('fire', 'descent', 'overdamped'):
    result = scene.equilibrate(method=method, force_tol=1e-12)
    assert result.converged
    np.testing.assert_allclose(np.abs(np.asarray(result.position)[:, 0]), r_star, atol=1e-11)
  report = scene.analyse(result.position)
  assert report.valid and len(report.contacts) == 1
  contact = report.contacts[0]
  assert contact['force'] == pytest.approx(2.0 * (2 - 2 * r_star) ** 1.5, rel=1e-10)
  assert report.energy['contacts'] == pytest.approx(0.8 * (2 - 2 * r_star) ** 2.5, rel=1e-10)
  assert scene.describe()['model'] == 'hertz'
  assert scene.describe()['model_parameters'] == {'k': 2.0, 'force_threshold': 1.0}


def test_model_parameters_are_checked_by_their_struct():
  from foam_md.errors import FoamInputError
  with pytest.raises(FoamInputError, match=r'hertz\.k: must be > 0, got -1'):
    Hertz(k=-1.)
