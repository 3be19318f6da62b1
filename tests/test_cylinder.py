"""The cylindrical wall (foam_md.walls.Cylinder) for both models.

A bubble pressed radially against the tube by a known body force sits at the
overlap of the single-contact law (Durian: k delta = F; Morse-Witten: the
flat-wall law x = -delta of docs/physics.md); contact forces are the
derivatives of the energy (finite differences), and bad tubes are refused.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foam_md import analytic, physics
from foam_md import durian as durian_lib
from foam_md import morse_witten as mw
from foam_md.app.config import loads
from foam_md.errors import FoamInputError
from foam_md.external import Gravity
from foam_md.models import Durian, MorseWitten
from foam_md.scene import Scene
from foam_md.space import free_space
from foam_md.walls import Cylinder, Wall

# an oblique tube off the origin, and a body force across it
AXIS = np.array([1., 2., 2.]) / 3.
CENTER = np.array([0.3, -0.2, 0.1])
ACROSS = np.cross(AXIS, [0., 0., 1.]) / np.linalg.norm(np.cross(AXIS, [0., 0., 1.]))
TUBE = Cylinder(radius=1.9, axis=tuple(3. * AXIS), center=tuple(CENTER))
BOND = 0.01
PUSH = 4. * np.pi / 3. * BOND  # the body force on a bubble of radius 1


def _pressed(model):
  """The relaxed distance from the axis of one bubble (R = 1) pushed across the tube."""
  start = CENTER + 0.5 * AXIS + 0.4 * ACROSS
  scene = Scene(start[None], 1.0, model=model,
                externals=[TUBE, Gravity(bond_number=BOND, up=tuple(ACROSS))])
  result = scene.equilibrate(force_tol=1e-12 if isinstance(model, Durian) else None)
  assert result.converged
  d = np.asarray(result.position[0]) - CENTER
  along = d @ AXIS
  rho = np.linalg.norm(d - along * AXIS)
  # it slid nowhere along the axis and sits on the line of the push
  assert abs(along - 0.5) < 1e-12
  np.testing.assert_allclose((d - along * AXIS) / rho, ACROSS, atol=1e-12)
  return scene, result, rho


def test_durian_bubble_pressed_against_cylinder():
  model = Durian(k=0.5)
  scene, result, rho = _pressed(model)
  delta = 1. + rho - TUBE.radius
  assert abs(delta - PUSH / model.k) < 1e-10
  report = scene.analyse(result.position)
  (contact,) = report.contacts
  assert contact['wall'] == 0 and 'j' not in contact
  assert abs(contact['force'] - PUSH) < 1e-10
  np.testing.assert_allclose(contact['direction'], ACROSS, atol=1e-12)
  assert scene.describe()['walls'] == [TUBE.describe()]
  assert scene.describe()['walls'][0]['kind'] == 'cylinder'


@pytest.fixture(scope='module')
def mw_pressed():
  return _pressed(MorseWitten())


def test_morse_witten_bubble_pressed_against_cylinder(mw_pressed):
  scene, result, rho = mw_pressed
  delta = 1. + rho - TUBE.radius
  # the flat-wall law on the tangent plane: the facet moves in by delta
  assert abs(delta + physics.single_contact_displacement(PUSH, 1.)) < 1e-9
  # to the net-force tolerance of the run
  assert abs(analytic.single_contact_force(-delta) - PUSH) < 1e-8 * PUSH
  (contact,) = scene.analyse(result.position).contacts
  assert contact['wall'] == 0 and abs(contact['x_i'] + delta) < 1e-12
  assert abs(contact['force'] - PUSH) < 1e-8 * PUSH


# three bubbles in the tube: two touch each other, all three the wall
RADII = np.array([1.0, 0.8, 1.1])
R_FD = (CENTER + np.array([0.0, 1.2, 3.5])[:, None] * AXIS
        + np.array([[0.93, 0.0, 0.0], [0.3, -1.12, 0.0], [-0.86, 0.0, 0.0]]) @ np.stack(
            [ACROSS, np.cross(AXIS, ACROSS), AXIS]))


@pytest.mark.parametrize('model', ['durian', 'morse_witten'])
def test_forces_are_energy_derivatives(model):
  space = free_space()
  if model == 'durian':
    energy_fn = durian_lib.durian(space.displacement, RADII, walls=[TUBE])
  else:
    energy_fn, solve_fn = mw.morse_witten(space.displacement, RADII, walls=[TUBE])
    sol = jax.jit(solve_fn)(jnp.asarray(R_FD))
    assert bool(sol.valid)
    wall = np.asarray(sol.contacts.wall) >= 0
    assert np.all(np.asarray(sol.force)[wall] > 0)  # every bubble presses on the tube
    assert np.sum(np.asarray(sol.force)[~wall] > 0) == 1
  R = jnp.asarray(R_FD)
  grad = np.asarray(jax.jit(jax.grad(energy_fn))(R))
  assert np.abs(grad).max() > 1e-2
  # central differences, every coordinate of every bubble, in one vmapped call
  h = 1e-5
  steps = h * np.eye(9).reshape(9, 3, 3)
  e = np.asarray(jax.jit(jax.vmap(energy_fn))(jnp.concatenate([R + steps, R - steps])))
  fd = ((e[:9] - e[9:]) / (2 * h)).reshape(3, 3)
  np.testing.assert_allclose(grad, fd, rtol=0, atol=1e-8)


def test_bubble_on_the_axis_has_finite_forces():
  energy_fn = durian_lib.durian(free_space().displacement, [1.0], walls=[TUBE])
  on_axis = jnp.asarray(CENTER)[None]
  assert np.all(np.isfinite(np.asarray(jax.jit(jax.grad(energy_fn))(on_axis))))
  narrow = Cylinder(radius=1.0, axis=tuple(AXIS), center=tuple(CENTER))
  energy_fn = durian_lib.durian(free_space().displacement, [1.0], walls=[narrow])
  assert np.all(np.asarray(jax.jit(jax.grad(energy_fn))(on_axis)) == 0.)


def test_bad_cylinders():
  with pytest.raises(FoamInputError, match='narrower than bubble 1'):
    Scene([[0., 0., 0.], [0., 0., 3.]], [1.0, 1.5], externals=[Cylinder(radius=1.2)])
  with pytest.raises(FoamInputError, match=r'bubble 1 starts outside cylinder 1 \(centre 2'):
    Scene([[0., 0., 0.], [2., 0., 3.]], 1.0,
          externals=[Wall((0., 0., 1.), -5.), Cylinder(radius=1.5)])
  with pytest.raises(FoamInputError, match='axis: must not be the zero vector'):
    Cylinder(radius=2., axis=(0., 0., 0.))
  with pytest.raises(FoamInputError, match='lateral box side x = 4.5 is too narrow'):
    Scene([[2.25, 3., 0.5]], 1.0, box=[4.5, 6., 6.],
          externals=[Cylinder(radius=1.5, center=(2.25, 3., 0.))])
  with pytest.raises(FoamInputError, match='crosses the box face across y'):
    Scene([[3., 2., 0.5]], 1.0, box=[8., 8., 6.], externals=[Cylinder(radius=1.5, center=(3., 1., 0.))])
  with pytest.raises(FoamInputError, match='orthorhombic box'):
    Scene([[3., 3., 0.5]], 1.0, box=[8., 8., 6.],
          externals=[Cylinder(radius=1.5, axis=(1., 1., 0.), center=(3., 3., 0.))])
  text = '[model]\nname = "durian"\n[structure]\nkind = "pair"\n[[external]]\nkind = "cylinder"\n'
  with pytest.raises(FoamInputError, match=r'external\[0\].radius: missing'):
    loads(text)
  with pytest.raises(FoamInputError, match=r'external\[0\].radius: must be > 0'):
    loads(text + 'radius = -1\n')
  assert loads(text + 'radius = 2\n').external == (Cylinder(radius=2.),)


def test_tube_in_render_and_export(tmp_path, mw_pressed):
  import json

  import trimesh

  from foam_md.viz.render import render_path
  from foam_md.viz.shapes import export_scene
  scene, result, _ = mw_pressed
  results = {**scene.describe(), 'positions': np.asarray(result.position).tolist(),
             **scene.analyse(result.position).to_json()}
  path = export_scene(results, tmp_path / 'tube.glb')
  exported = trimesh.load(path)
  assert sorted(exported.geometry) == ['bubble_0', 'cylinder_0']
  tube = exported.geometry['cylinder_0']
  d = tube.vertices - CENTER
  rho = np.linalg.norm(d - (d @ AXIS)[:, None] * AXIS, axis=1)
  np.testing.assert_allclose(rho, TUBE.radius, rtol=1e-6)
  # it covers the bubble along the axis
  t = d @ AXIS
  assert t.min() <= 0.5 - 1. and t.max() >= 0.5 + 1.
  (tmp_path / 'results.json').write_text(json.dumps(results))
  image = render_path(tmp_path / 'results.json', tmp_path / 'tube.png', backend='matplotlib',
                      size=(200, 200))
  assert image.stat().st_size > 1000
