"""Bubble meshes: volume, centroid, facets and export (foam_md.viz.shapes)."""
import json

import numpy as np
import pytest
import trimesh

from foam_md import analytic, physics

from foam_md.viz import shapes
from foam_md.errors import FoamInputError

FCC = np.array([[1, 1, 0], [1, -1, 0], [-1, 1, 0], [-1, -1, 0], [1, 0, 1], [1, 0, -1],
                [-1, 0, 1], [-1, 0, -1], [0, 1, 1], [0, 1, -1], [0, -1, 1], [0, -1, -1]]) / np.sqrt(2)
CONTACTS = {
    'free': np.zeros((0, 3)),
    'wall': np.array([[0, 0, 1.0]]),
    'plates': np.array([[0, 0, 1.0], [0, 0, -1.0]]),
    'fcc': FCC,
}
CENTRE = np.array([0.3, -1.2, 2.0])
FORCES = (0.1, 0.3, 0.5)


def star_orientation(mesh, origin):
  """a . (b x c) of every face seen from origin: all > 0 for a star-shaped mesh."""
  tri = mesh.vertices[mesh.faces] - origin
  return np.einsum('ij,ij->i', tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))


def facet_vertices(mesh, info, c):
  return mesh.vertices[np.unique(mesh.faces[info['face_facet'] == c])]


def green_reference(c):
  """G from physics.md, written out here (not foam_md.physics.green):
  -(1/4pi) [1/2 + (4/3) cos + cos ln(sin^2(theta/2))], sin^2(theta/2) = (1 - cos)/2."""
  c = np.asarray(c, dtype=float)
  with np.errstate(divide='ignore', invalid='ignore'):
    return -(0.5 + 4 / 3 * c + c * np.log((1 - c) / 2)) / (4 * np.pi)


def test_green_reference_values():
  # physics.md: G(60) = -0.0376815, G(90) = -1/8pi, G(120) = 0.0018164, G(180) = 5/24pi
  np.testing.assert_allclose(green_reference(np.cos(np.radians([60, 90, 120, 180]))),
                             [-0.0376815, -1 / (8 * np.pi), 0.0018164, 5 / (24 * np.pi)],
                             rtol=0, atol=5e-8)


SKEW = np.array([[1.0, 0, 0], [0, 0.6, 0.8]])


@pytest.mark.parametrize('capped', [True, False])
@pytest.mark.parametrize('case', ['wall', 'plates', 'fcc', 'skew'])
@pytest.mark.parametrize('f', FORCES)
def test_free_surface_is_the_closed_form(case, f, capped):
  # every free-surface vertex at s r(u) u from the shape origin, with
  # r(u) = R - sum_c f_c G(u . n_c) and s the one radial volume scale; a
  # flipped, doubled or missing Green's function fails at 1e-12
  directions = SKEW if case == 'skew' else CONTACTS[case]
  radius, forces = 1.3, np.full(len(directions), f)
  mesh, info = shapes.bubble_mesh(CENTRE, radius, directions, forces, capped=capped, subdivisions=3)
  origin = CENTRE - info['centroid_shift']
  scale = (1 + info['volume_correction']) * (1 + info['discretization_correction'])
  assert abs(scale - 1) < 0.02
  v = mesh.vertices - origin
  r = np.linalg.norm(v, axis=1)
  on_facet = np.zeros(len(v), bool)
  on_facet[np.unique(mesh.faces[info['face_facet'] >= 0])] = True
  assert on_facet.any() == capped
  closed_form = scale * (radius - green_reference((v / r[:, None]) @ directions.T) @ forces)
  free = ~on_facet
  exact = np.abs(r - closed_form) <= 1e-12
  # the only others: the raw surface's vertices at the contact points, where
  # r(u) is singular (foam_md floors 1 - cos at 1e-15, and clips r at R/2)
  singular = free & ~exact
  assert np.all(np.max((v[singular] / r[singular, None]) @ directions.T, axis=1) > 1 - 1e-12)
  assert singular.sum() <= (0 if capped else len(directions))
  assert (free & exact).sum() >= 400
  # pinned facets: at R + x_c from the bubble's position along n_c
  heights = radius + info['displacements']
  for c, n in enumerate(directions):
    if capped:
      np.testing.assert_allclose(facet_vertices(mesh, info, c) @ n - CENTRE @ n, heights[c],
                                 rtol=0, atol=1e-9)


def test_facet_displacements_match_analytic_cases():
  # (the Lambert W laws of foam_md.analytic invert the displacements)
  for f in FORCES:
    single = shapes.facet_displacements(1.0, [[0, 0, 1]], [f])
    np.testing.assert_allclose(analytic.single_contact_force(single), [f], rtol=1e-12)
    plates = shapes.facet_displacements(1.0, CONTACTS['plates'], [f, f])
    np.testing.assert_allclose(analytic.two_plates(1 + plates).force, f, rtol=1e-12)
    s = -0.1567232
    fcc = physics.single_contact_displacement(f) - s * f
    np.testing.assert_allclose(shapes.facet_displacements(1.0, FCC, np.full(12, f)), fcc, atol=1e-7)
  # A contact without force adds nothing, to itself or the others.
  np.testing.assert_allclose(shapes.facet_displacements(1.0, CONTACTS['plates'], [0.3, 0.0])[0],
                             physics.single_contact_displacement(0.3))


@pytest.mark.parametrize('case', CONTACTS)
@pytest.mark.parametrize('f', FORCES)
def test_mesh_is_closed_with_sphere_volume_and_centroid(case, f):
  directions = CONTACTS[case]
  mesh, info = shapes.bubble_mesh(CENTRE, 1.0, directions, np.full(len(directions), f))
  assert mesh.is_watertight and mesh.is_winding_consistent
  assert mesh.volume == pytest.approx(4 / 3 * np.pi, rel=1e-3)
  np.testing.assert_allclose(mesh.center_mass, CENTRE, atol=1e-6)
  assert abs(info['volume_correction']) < 0.01
  assert np.all(star_orientation(mesh, CENTRE - info['centroid_shift']) > 0)


@pytest.mark.parametrize('case', ['wall', 'plates', 'fcc'])
@pytest.mark.parametrize('f', FORCES)
def test_facets_are_flat_at_their_displacement(case, f):
  directions = CONTACTS[case]
  mesh, info = shapes.bubble_mesh(CENTRE, 1.0, directions, np.full(len(directions), f))
  rim = np.sqrt(f / (2 * np.pi))  # leading-order facet angle
  for c, (n, x) in enumerate(zip(directions, info['displacements'])):
    heights = facet_vertices(mesh, info, c) @ n - CENTRE @ n
    # Flat, and where the plane of R + x from the final centre lies.
    assert np.ptp(heights) < 1e-6
    np.testing.assert_allclose(heights, 1 + x, rtol=0, atol=1e-9)
    # The whole core of the facet is on it, and no point of the bubble
    # crosses the plane.
    all_heights = (mesh.vertices - CENTRE) @ n
    core = (mesh.vertices - CENTRE) @ n > np.cos(0.8 * rim) * np.linalg.norm(mesh.vertices - CENTRE, axis=1)
    assert core.sum() >= 1
    np.testing.assert_allclose(all_heights[core], 1 + x, atol=1e-6)
    assert all_heights.max() <= 1 + x + 1e-9


@pytest.mark.parametrize('f', FORCES)
def test_facets_of_a_pressed_pair_coincide(f):
  # Two identical bubbles pressed with force f: x_i = x_j = x, delta = -2x.
  x = physics.single_contact_displacement(f)
  up = np.array([0, 0, 1.0])
  lower, lower_info = shapes.bubble_mesh(-(1 + x) * up, 1.0, [up], [f], [x])
  upper, upper_info = shapes.bubble_mesh((1 + x) * up, 1.0, [-up], [f], [x])
  for mesh, info in ((lower, lower_info), (upper, upper_info)):
    assert np.abs(facet_vertices(mesh, info, 0)[:, 2]).max() < 1e-9
  # The capping moves each centroid by a few 1e-4 to 1e-3 R, towards the film;
  # placing the meshes by centroid alone would open the film by twice that.
  shift = lower_info['centroid_shift'] @ up
  assert 0 < shift < 0.005
  np.testing.assert_allclose(upper_info['centroid_shift'] @ up, -shift, atol=1e-9)


def test_facets_of_unequal_bubbles_coincide():
  radii, f = (1.0, 1.4), 0.3
  x_i, x_j = (physics.single_contact_displacement(f, r) for r in radii)
  distance = sum(radii) + x_i + x_j  # closure x_i + x_j = -delta
  n = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
  small, small_info = shapes.bubble_mesh(CENTRE, radii[0], [n], [f])
  big, big_info = shapes.bubble_mesh(CENTRE + distance * n, radii[1], [-n], [f])
  film = CENTRE @ n + radii[0] + x_i
  for mesh, info, radius in ((small, small_info, radii[0]), (big, big_info, radii[1])):
    assert np.abs(facet_vertices(mesh, info, 0) @ n - film).max() < 1e-9
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * radius**3, rel=1e-3)


def test_uncapped_surface_keeps_the_dip_above_half_radius():
  mesh, info = shapes.bubble_mesh(CENTRE, 1.0, FCC, np.full(12, 0.5), capped=False)
  origin = CENTRE - info['centroid_shift']
  distances = np.linalg.norm(mesh.vertices - origin, axis=1)
  assert mesh.is_watertight and np.all(star_orientation(mesh, origin) > 0)
  assert mesh.volume == pytest.approx(4 / 3 * np.pi, rel=1e-3)
  assert distances.min() >= 0.5 - 1e-12
  assert distances.min() < 1 + info['displacements'].min()
  assert np.all(info['face_facet'] == -1)


def test_zero_force_contacts_are_ignored():
  plain, _ = shapes.bubble_mesh(CENTRE, 1.0, [[0, 0, 1]], [0.3])
  extra, info = shapes.bubble_mesh(CENTRE, 1.0, [[0, 0, 1], [1, 0, 0]], [0.3, 0.0])
  np.testing.assert_allclose(extra.vertices, plain.vertices, atol=1e-12)
  assert not np.any(info['face_facet'] == 1)


F = 0.3
X = physics.single_contact_displacement(F)


def pair_results(model='morse_witten'):
  """Two bubbles pressed together and one on a wall; a Durian run's contacts
  carry no facet data (x_i, x_j)."""
  f, x = F, X
  facets = model != 'durian'
  return {
      'model': model, 'n_bubbles': 3,
      'positions': [[0, 0, -(1 + x)], [4, 0, -(1 + x)], [4, 0, 1 + x]],
      'radii': [1.0, 1.0, 1.0], 'box': None, 'fixed': [False, False, True],
      'walls': [{'normal': [0, 0, -1], 'offset': 0.0}],
      'contacts': [
          {'i': 0, 'wall': 0, 'force': f, 'overlap': -x, 'direction': [0, 0, 1],
           **({'x_i': x} if facets else {})},
          {'i': 1, 'j': 2, 'force': f, 'overlap': -2 * x, 'direction': [0, 0, 1],
           **({'x_i': x, 'x_j': x} if facets else {})},
          {'i': 0, 'j': 1, 'force': 0.0, 'overlap': -2.0, 'direction': [1, 0, 0],
           **({'x_i': 0.0, 'x_j': 0.0} if facets else {})},
      ],
  }


def test_scene_meshes_names_shapes_and_fixed():
  results = pair_results()
  meshes = shapes.scene_meshes(results, subdivisions=3)
  assert [m.metadata['name'] for m in meshes] == ['bubble_0', 'bubble_1', 'bubble_2']
  assert [m.metadata['fixed'] for m in meshes] == [False, False, True]
  # Every bubble here has one facet, on the wall or on the shared film at z = 0.
  for mesh in meshes:
    facet = mesh.vertices[np.unique(mesh.faces[mesh.face_attributes['facet'] >= 0])]
    assert len(facet) and np.abs(facet[:, 2]).max() < 1e-9
  # Without facet data x the displacements come from the forces: the same here.
  for mesh, (position, contacts) in zip(meshes, [
      ([0, 0, -(1 + X)], [[0, 0, 1]]), ([4, 0, -(1 + X)], [[0, 0, 1]]),
      ([4, 0, 1 + X], [[0, 0, -1]])]):
    computed, _ = shapes.bubble_mesh(position, 1.0, np.array(contacts, float), np.array([F]),
                                     None, 3)
    np.testing.assert_allclose(computed.vertices, mesh.vertices, atol=1e-9)


def test_a_model_of_any_name_draws_as_its_contacts_say():
  # the meshes follow the contacts' facet data, not the model's name
  for given, own in zip(shapes.scene_meshes(pair_results(), subdivisions=2),
                        shapes.scene_meshes(pair_results('my_model'), subdivisions=2)):
    np.testing.assert_array_equal(own.vertices, given.vertices)


def test_durian_bubbles_are_spheres():
  meshes = shapes.scene_meshes(pair_results('durian'), subdivisions=3)
  for mesh, centre in zip(meshes, pair_results()['positions']):
    distances = np.linalg.norm(mesh.vertices - centre, axis=1)
    assert np.ptp(distances) < 1e-12
    assert mesh.volume == pytest.approx(4 / 3 * np.pi, rel=1e-3)


@pytest.mark.parametrize('suffix', ['.ply', '.obj', '.glb', '.gltf'])
def test_export_roundtrip(tmp_path, suffix):
  path = shapes.export_scene(pair_results(), tmp_path / f'foam{suffix}', subdivisions=2)
  # Unprocessed: the two facets of the pressed pair coincide exactly, and
  # merging vertices would weld those bubbles into one.
  loaded = trimesh.load(path, process=False)
  if isinstance(loaded, trimesh.Scene):
    assert sorted(loaded.geometry) == ['bubble_0', 'bubble_1', 'bubble_2']
    assert sorted(loaded.graph.nodes_geometry) == ['bubble_0', 'bubble_1', 'bubble_2']
  else:  # PLY and OBJ load as one mesh; each bubble is a closed component
    assert len(loaded.split(only_watertight=True)) == 3
  if suffix == '.obj':
    assert [line.split()[1] for line in path.read_text().splitlines() if line.startswith('o ')] == \
        ['bubble_0', 'bubble_1', 'bubble_2']
  assert sorted(p.name for p in tmp_path.iterdir()) == [f'foam{suffix}']
  # vertex by vertex (and face by face) against the meshes that were written
  expected = shapes.scene_meshes(pair_results(), subdivisions=2)
  if isinstance(loaded, trimesh.Scene):
    for mesh in expected:
      name = mesh.metadata['name']
      transform, geometry = loaded.graph[name]
      got = trimesh.transform_points(loaded.geometry[geometry].vertices, transform)
      np.testing.assert_allclose(got, mesh.vertices, rtol=0, atol=1e-6)   # float32 buffers
      np.testing.assert_array_equal(loaded.geometry[geometry].faces, mesh.faces)
  else:
    offsets = np.cumsum([0] + [len(m.vertices) for m in expected])
    assert len(loaded.vertices) == offsets[-1]
    tol = 1e-6 if suffix == '.ply' else 1e-7
    for k, mesh in enumerate(expected):
      np.testing.assert_allclose(loaded.vertices[offsets[k]:offsets[k + 1]], mesh.vertices,
                                 rtol=0, atol=tol)
    np.testing.assert_array_equal(loaded.faces, np.concatenate(
        [m.faces + offsets[k] for k, m in enumerate(expected)]))


def test_export_refuses_to_overwrite_and_unknown_formats(tmp_path):
  path = tmp_path / 'foam.glb'
  path.write_bytes(b'keep')
  with pytest.raises(FoamInputError, match='exists'):
    shapes.export_scene(pair_results(), path)
  assert path.read_bytes() == b'keep'
  shapes.export_scene(pair_results(), path, overwrite=True, subdivisions=1)
  assert len(trimesh.load(path).geometry) == 3
  with pytest.raises(FoamInputError, match='unknown export format'):
    shapes.export_scene(pair_results(), tmp_path / 'foam.stl')


@pytest.mark.parametrize('subdivisions', [-1, 8, 2.5, 'a', True, None])
def test_bad_resolution(subdivisions):
  with pytest.raises(FoamInputError, match='bad resolution'):
    shapes.bubble_mesh(CENTRE, 1.0, [[0, 0, 1]], [0.1], subdivisions=subdivisions)


@pytest.mark.parametrize('args, message', [
    ((CENTRE, 1.0, [[0, 0, 1]], [-0.1]), 'forces must be >= 0'),
    ((CENTRE, 1.0, [[0, 0, 1]], [0.1, 0.2]), 'directions: expected shape'),
    ((CENTRE, 1.0, [[0, 0, 0]], [0.1]), 'zero vector'),
    ((CENTRE, 0.0, [[0, 0, 1]], [0.1]), 'radius must be positive'),
    ((CENTRE[:2], 1.0, [[0, 0, 1]], [0.1]), 'center'),
    ((CENTRE, 1.0, [[0, 0, 1]], [np.nan]), 'not finite'),
    ((CENTRE, 1.0, [[0, 0, 1]], [0.1], [-0.6]), 'closer than R/2'),
])
def test_bad_bubble_input(args, message):
  with pytest.raises(FoamInputError, match=message):
    shapes.bubble_mesh(*args)


def test_bad_results():
  results = pair_results()
  del results['radii']
  with pytest.raises(FoamInputError, match="missing key 'radii'"):
    shapes.scene_meshes(results)
  bad = pair_results()
  bad['contacts'][1]['j'] = 7
  with pytest.raises(FoamInputError, match='contact 1 names a bubble outside'):
    shapes.scene_meshes(bad)
  bad = json.loads(json.dumps(pair_results()))
  del bad['contacts'][0]['direction']
  with pytest.raises(FoamInputError, match='contact 0'):
    shapes.scene_meshes(bad)
