"""Columns of bubbles in a cylinder: the zigzag closed form, the axial
pressure, and the structure identification of foam_md.columnar."""
import numpy as np
import pytest
from scipy.optimize import fsolve

from foam_md import analytic, columnar
from foam_md.errors import FoamInputError
from foam_md.models import Durian, MorseWitten
from foam_md.scene import Scene
from foam_md.walls import Cylinder

# a compressed planar zigzag: tube radius 1.8 (D/d = 1.8), axial spacing 1.15
R_TUBE, SPACING, PER_PERIOD = 1.8, 1.15, 4
WIDTH = 7.0
TUBE = Cylinder(radius=R_TUBE, center=(WIDTH / 2, WIDTH / 2, 0.))


def zigzag_start(amplitude, rng):
  m = np.arange(PER_PERIOD)
  x = WIDTH / 2 + (-1.) ** m * amplitude + 0.02 * rng.standard_normal(PER_PERIOD)
  z = (m + 0.5) * SPACING + 0.03 * rng.standard_normal(PER_PERIOD)
  return np.stack([x, np.full(PER_PERIOD, WIDTH / 2), z], axis=1)


STRETCH = 1.04  # the scenes' box is this much longer than the zigzag's period


@pytest.fixture(scope='module', params=['durian', 'morse_witten'])
def zigzag(request):
  """``(scene, start, closed form, equilibrate settings)``: one scene per model
  whose compiled relaxation (the box length a traced perturbation) serves the
  fixed-period and the fixed-force tests."""
  model, exact = {'durian': (Durian(), analytic.durian_zigzag),
                  'morse_witten': (MorseWitten(), analytic.morse_witten_zigzag)}[request.param]
  start = zigzag_start(0.78, np.random.default_rng(2)) * [1, 1, STRETCH]
  scene = Scene(start, 1.0, model=model, box=[WIDTH, WIDTH, STRETCH * PER_PERIOD * SPACING],
                externals=[TUBE])
  settings = {'force_tol': 1e-12} if isinstance(model, Durian) else {}
  return scene, start, exact(R_TUBE, SPACING), settings


def test_zigzag_in_cylinder_closed_form(zigzag):
  # the period fixed at PER_PERIOD * SPACING: the amplitude and all forces are the closed form's
  from foam_md.deform import Deformable
  scene, start, ref, settings = zigzag
  state = Deformable(scene, start, axis=2, **settings).relax(np.diag([1., 1., 1. / STRETCH]))
  assert state.result.converged and state.analysis.valid
  R = state.positions
  assert abs(state.box[2, 2] - PER_PERIOD * SPACING) < 1e-12
  np.testing.assert_allclose(np.abs(R[:, 0] - WIDTH / 2), ref.amplitude, rtol=0, atol=1e-8)
  np.testing.assert_allclose(R[:, 1], WIDTH / 2, rtol=0, atol=1e-12)  # stays planar
  contacts = state.analysis.contacts
  wall = [c['force'] for c in contacts if 'wall' in c]
  pair = [c['force'] for c in contacts if 'j' in c]
  assert len(wall) == PER_PERIOD and len(pair) == PER_PERIOD  # no next-nearest contact
  np.testing.assert_allclose(wall, ref.wall_force, rtol=1e-8)
  np.testing.assert_allclose(pair, ref.pair_force, rtol=1e-8)
  # the axial stress times the box's cross-section is the column's axial force
  assert abs(state.stress[2, 2] * WIDTH ** 2 - ref.axial_force) < 1e-8 * ref.axial_force


def test_zigzag_at_axial_force(zigzag):
  # E + F L is least at the period where the zigzag carries the axial force F
  from foam_md.barostat import relax_at_pressure
  scene, start, ref, settings = zigzag
  out = relax_at_pressure(scene, start, axis=2, force=ref.axial_force, **settings)
  assert out.converged and out.valid
  assert abs(out.state.box[2, 2] - PER_PERIOD * SPACING) < 1e-7
  R = out.state.positions
  np.testing.assert_allclose(np.abs(R[:, 0] - WIDTH / 2), ref.amplitude, rtol=0, atol=1e-7)
  s = columnar.column_structure({'positions': R.tolist(), 'box': out.state.box.tolist(),
                                 'walls': [TUBE.describe()], 'contacts': out.state.analysis.contacts})
  assert s['kind'] == 'zigzag'


# ====================================================== structure identification

AXIS_TUBE = Cylinder(radius=2.5, axis=(1., 1., 0.), center=(1., -2., 3.))


def touching(positions, slack=1e-6):
  d = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
  i, j = np.nonzero(np.triu(d < 2. + slack, 1))
  return np.stack([i, j], axis=1)


def uniform_helix(bonds, rho, guess):
  """(twist, rise) of a single-start helix of unit spheres whose bonds k -> k + p
  (p in ``bonds``, two of them) have length 2, at distance ``rho`` from the axis."""
  def chords(v):
    return [2 * rho ** 2 * (1 - np.cos(p * v[0])) + (p * v[1]) ** 2 - 4. for p in bonds]
  v, _, ok, msg = fsolve(chords, guess, full_output=True, xtol=1e-14)
  assert ok == 1, msg
  return v


def identify(positions, pairs=None, period=None):
  pairs = touching(positions) if pairs is None else pairs
  return columnar.identify(positions, pairs, AXIS_TUBE, period)


def test_zigzag_and_chain():
  zig = columnar.helix(20, np.pi, 1.15, 0.81, AXIS_TUBE)
  assert identify(zig, touching(zig, 0.05)).kind == 'zigzag'
  chain = columnar.helix(10, 0., 2., 0., AXIS_TUBE)
  assert identify(chain).kind == 'chain'


def test_uniform_321():
  # (3,2,1): bonds k+1, k+2 and k+3 all of length 2: the three equations fix rho too
  def chords(v):
    twist, rise, rho = v
    return [2 * rho ** 2 * (1 - np.cos(p * twist)) + (p * rise) ** 2 - 4. for p in (1, 2, 3)]
  twist, rise, rho = fsolve(chords, [2.0, 0.5, 1.04], xtol=1e-14)
  assert abs(1. + rho - 2.039) < 1e-3  # D/d of (3,2,1) in Mughal et al. 2012
  column = columnar.helix(30, twist, rise, rho, AXIS_TUBE)
  s = identify(column)
  assert (s.kind, s.indices, s.name) == ('uniform', (3, 2, 1), '(3,2,1)')
  assert sorted(f['count'] for f in s.families) == [1, 2, 3]
  assert abs(s.density - 1. / rise) < 1e-9
  # jitter the centres, keep the contacts: still (3,2,1)
  jittered = column + 0.03 * np.random.default_rng(0).standard_normal(column.shape)
  assert identify(jittered, touching(column)).indices == (3, 2, 1)
  # lose every other contact along the 2-helices: a (3,2_,1) line slip
  pairs = touching(column)
  two = np.flatnonzero(pairs[:, 1] - pairs[:, 0] == 2)
  s = identify(column, np.delete(pairs, two[::2], axis=0))
  assert (s.kind, s.indices, s.lost, s.name) == ('line_slip', (3, 2, 1), 1, '(3,2_,1) line slip')


def test_220_and_211():
  # (2,2,0): pairs across the axis (rho = 1, D/d = 2), layers turned by 90 degrees
  column = columnar.helix(24, np.pi / 2, np.sqrt(2.), 1., AXIS_TUBE, starts=2)
  s = identify(column)
  assert (s.kind, s.indices) == ('uniform', (2, 2, 0))
  # (2,1,1): the twisted zigzag touching k +- 1 and k +- 2, the third family lost
  twist, rise = uniform_helix((1, 2), 0.9, [2.6, 0.9])
  column = columnar.helix(30, twist, rise, 0.9, AXIS_TUBE)
  s = identify(column)
  assert (s.kind, s.indices, s.name) == ('line_slip', (2, 1, 1), '(2,1,1_) line slip')


def test_periodic_column_and_disorder():
  # a commensurate (3,2,1)-like helix in a periodic box: 3 turns in 16 bubbles
  n, rise = 16, 0.55
  column = columnar.helix(n, 2 * np.pi * 5 / n, rise, 1.04, AXIS_TUBE)
  pairs = np.array([(k, (k + p) % n) for k in range(n) for p in (1, 2, 3)])
  s = identify(column, pairs, period=n * rise)
  assert s.indices == (3, 2, 1) and s.kind == 'uniform'
  rng = np.random.default_rng(3)
  mess = columnar.helix(30, 0., 0.6, 1.0, AXIS_TUBE) + 0.4 * rng.standard_normal((30, 3))
  assert identify(mess, touching(mess, 0.3)).kind == 'disordered'


def periodic_touching(R, period, slack=1e-6):
  dz = R[None, :, 2] - R[:, None, 2]
  dz -= period * np.round(dz / period)
  d = np.sqrt(np.sum((R[None, :, :2] - R[:, None, :2]) ** 2, axis=-1) + dz ** 2)
  i, j = np.nonzero(np.triu(d < 2. + slack, 1))
  return np.stack([i, j], axis=1)


def test_uniform_packings_of_hard_spheres():
  # (n, n, 0): rings of n spheres touching round the tube, D/d = 1 + 1/sin(pi/n)
  for k in (2, 3, 4, 5):
    assert abs(columnar.uniform_packing(k, k, 0)[0] - (1. + 1. / np.sin(np.pi / k))) < 1e-9
  # (3,2,1): the helix of test_uniform_321, solved another way
  def chords(v):
    twist, rise, rho = v
    return [2 * rho ** 2 * (1 - np.cos(p * twist)) + (p * rise) ** 2 - 4. for p in (1, 2, 3)]
  rho = fsolve(chords, [2.0, 0.5, 1.04], xtol=1e-14)[2]
  assert abs(columnar.uniform_packing(3, 2, 1)[0] - (1. + rho)) < 1e-9
  with pytest.raises(FoamInputError, match=r'\(2,1,1\): no uniform packing'):
    columnar.uniform_packing(2, 1, 1)  # six contacts would need k, k+1 to touch twice
  # the periodic approximants are what they are built as
  for t in [(2, 2, 0), (3, 2, 1), (3, 3, 0), (4, 2, 2), (4, 3, 1)]:
    ratio = columnar.uniform_packing(*t)[0]
    tube = Cylinder(radius=ratio, center=(5., 5., 0.))
    R, period, shear = columnar.lattice_column(*t, tube, min_period=5.5)
    assert period >= 5.5 and abs(shear) < 0.03
    s = columnar.identify(R, periodic_touching(R, period, 2e-2), tube, period)
    assert (s.kind, s.indices) == ('uniform', t), t
  tube = Cylinder(radius=1.93, center=(5., 5., 0.))
  R, period = columnar.twisted_zigzag(tube, min_period=5.5)
  s = columnar.identify(R, periodic_touching(R, period, 2e-2), tube, period)
  assert s.name == '(2,1,1_) line slip'


def test_column_structure_in_results_and_summary(zigzag):
  # what the runner writes: results.json's column_structure and the summary line's end
  from foam_md.deform import Deformable
  from foam_md.app.runner import summary_line
  scene, start, _, settings = zigzag
  state = Deformable(scene, start, axis=2, **settings).relax(np.diag([1., 1., 1. / STRETCH]))
  results = {**scene.describe(), **state.to_json(), 'converged': True,
             'steps': int(state.result.steps)}
  assert results['walls'][0]['kind'] == 'cylinder'
  # the runner's compute (the state's own walls) and the reader's (results.json's)
  structure = columnar.state_structure(state.positions, state.box, scene.walls,
                                       results['contacts'])
  assert columnar.column_structure(results) == structure
  assert structure['kind'] == 'zigzag'
  assert structure['density'] == pytest.approx(1. / SPACING, rel=1e-12)
  assert summary_line({**results, 'column_structure': structure}).endswith(', column zigzag')
  assert columnar.column_structure({'walls': [], 'positions': []}) is None
