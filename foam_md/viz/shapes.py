"""Bubble surfaces as triangle meshes, for pictures and 3D export.

A Durian bubble is a sphere. A Morse-Witten bubble of radius R pressed by
contact forces f_c along unit directions n_c (from its centre towards the
contact) has the surface (physics.md)

  r(n) = R - sum_c f_c G(angle(n, n_c)),

which dips to minus infinity at each contact. The capped surface replaces the
dip by the flat facet of the contact, the plane at distance R + x_c from the
centre along n_c, where x_c is the facet displacement (taken from the run, or
computed from the forces with `facet_displacements`).

Construction. Every vertex of an icosphere is a direction u and sits at r(u) u
from the shape origin, so the mesh is star-shaped: it is watertight and free of
self-intersection as long as every spherical triangle keeps its orientation
and r > 0.

  1. Facets. Along a great circle leaving n_c the height z = r(u) u.n_c rises
     out of the dip to a maximum, where the free surface is parallel to the
     facet (the rim, at theta_c ~ sqrt(f/2pi) to leading order); where the
     height beyond the maximum still exceeds the facet plane, the facet goes on
     to where it drops below. Vertices inside the rim go onto the facet plane.
     A vertex only looks at its nearest contact, within half the angle to that
     contact's nearest neighbour.
  2. Crisp rims. Of every mesh edge that crosses a rim, the end nearer to the
     rim moves along its great circle onto it; a triangle that the moves
     would flip or squash gets its vertices back. The facet is then a flat
     polygon with its corners on the rim.
  3. Every point stays on the inner side of every facet plane, so bubbles in
     contact do not cross each other's film.
  4. Volume. Morse-Witten has no l=0 part, so the raw surface has the sphere's
     volume up to the capping and the discretisation. The free (non-facet)
     surface is scaled radially by the factor that makes the enclosed volume
     4/3 pi R^3. `info['volume_correction']` is that factor relative to the one
     a contact-free icosphere of the same resolution needs
     (`info['discretization_correction']`): the part the shape itself needs.
  5. Centre. There is no l=1 part either, but the capping moves the centroid a
     little. The mesh is placed with its volume centroid at the bubble's
     position, while each facet plane stays at R + x_c from the position: the
     free surface is measured from the shape origin, position -
     `info['centroid_shift']` (solved by fixed-point iteration). So the two
     facets of a contact coincide exactly when x_i + x_j = -delta, whatever
     the shift.

Where the free surface stays below the facet plane even at its maximum
(crowded bubbles: fcc at f = 0.5 by up to 0.006 R), the rim is a small step.
`capped=False` gives the raw surface, clipped to r >= R/2 so it stays
star-shaped.
"""
import functools
import operator
from pathlib import Path

import numpy as np
import trimesh

from foam_md.cell import Cell
from foam_md.errors import FoamInputError
from foam_md.physics import green, green_slope, single_contact_displacement
from foam_md.walls import across

# A snapped triangle must keep this fraction of its spherical orientation.
_MIN_ORIENTATION = 0.2
# Floor of r / R: keeps the surface star-shaped for any force.
_MIN_RADIUS = 0.5
_MAX_SUBDIVISIONS = 7
_EXPORT_TYPES = {'.ply': 'ply', '.obj': 'obj', '.glb': 'glb', '.gltf': 'gltf'}


def facet_displacements(radius, directions, forces):
  """Facet displacements x [k] of one bubble (physics.md), lengths in R0.

  x_c = (f_c / 24pi) [5 + 6 ln(f_c / (8 pi R))] - sum_{c' != c} G(theta_cc') f_c'.

  Args:
    radius: bubble radius R.
    directions: [k, 3] contact directions from the centre (normalised here).
    forces: [k] contact forces >= 0 in gamma R0; a zero force adds nothing.
  """
  radius, directions, forces = _contacts(radius, directions, forces)
  coupling = green(directions @ directions.T)
  np.fill_diagonal(coupling, 0.0)
  # (a contact without force has no self term: f ln f -> 0)
  return single_contact_displacement(forces, radius) - coupling @ forces


def bubble_mesh(center, radius, directions, forces, displacements=None, subdivisions=4, capped=True):
  """Triangle mesh of one bubble with volume 4/3 pi R^3 and centroid `center`.

  Args:
    center: [3] bubble position.
    radius: bubble radius R.
    directions: [k, 3] contact directions from the centre towards the contacts.
    forces: [k] contact forces >= 0; contacts with zero force are ignored.
    displacements: [k] facet displacements x (facet plane at R + x along the
      direction); computed from the forces when None.
    subdivisions: icosphere subdivisions, 0 to 7 (4: 2562 vertices).
    capped: flat facets at the contacts; False gives the raw singular surface.

  Returns:
    (mesh, info): a trimesh.Trimesh and a dict with 'volume_correction' (radial
    scale of the free surface relative to that of a plain icosphere, minus 1),
    'discretization_correction' (that of the plain icosphere, minus 1),
    'centroid_shift' ([3], centroid minus the origin the Morse-Witten surface
    is measured from), 'displacements' ([k] x used) and 'face_facet' ([faces]
    index of the contact whose facet each face lies on, -1 elsewhere).
  """
  center = _vector(center, 'center')
  radius, directions, forces = _contacts(radius, directions, forces)
  if displacements is None:
    displacements = facet_displacements(radius, directions, forces)
  else:
    displacements = _array(displacements, 'displacements', (len(forces),))
  units, faces, edges, unit_volume = _icosphere(subdivisions)
  pressed = np.flatnonzero(forces > 0)
  normals, loads = directions[pressed], forces[pressed]
  heights = radius + displacements[pressed]
  if capped and np.any(heights < _MIN_RADIUS * radius):
    c = pressed[np.argmin(heights)]
    raise FoamInputError(
        f'contact {c}: facet displacement {displacements[c]:.4g} puts the facet closer than R/2 '
        'to the centre; forces this large are far outside the Morse-Witten model')
  target = 4.0 / 3.0 * np.pi * radius**3
  sphere_scale = (4.0 / 3.0 * np.pi / unit_volume) ** (1.0 / 3.0)
  if capped:
    dirs, label = _facet_layout(units, faces, edges, normals, loads, heights, radius, sphere_scale)
    planes = normals
  else:
    dirs, label = units, np.full(len(units), -1)
    planes, heights = np.zeros((0, 3)), np.zeros(0)

  vertices, shift, scale = _centred_surface(dirs, faces, label, planes, heights, normals, loads,
                                            radius, target, sphere_scale, iterate=capped)
  mesh = trimesh.Trimesh(vertices + (center - shift), faces, process=False)
  info = {
      'volume_correction': scale / sphere_scale - 1.0,
      'discretization_correction': sphere_scale - 1.0,
      'centroid_shift': shift,
      'displacements': displacements,
      'face_facet': _face_facets(label, faces, pressed),
  }
  return mesh, info


def _centred_surface(dirs, faces, label, planes, heights, directions, forces, radius, target,
                     sphere_scale, iterate):
  """Vertices of the volume-fitted surface, with its centroid found.

  The facets stay pinned to the bubble position while the centroid is put
  there: the planes [p, 3] are placed relative to the shape origin at
  ``heights + planes @ shift``, which moves the centroid again, so this
  iterates (up to 50 times, to 1e-13 R) when ``iterate``; once otherwise (no
  planes: the shift does not change the surface).

  Returns:
    (vertices [m, 3] relative to the shape origin, shift [3] (centroid minus
    origin), scale (radial scale of the free surface from ``_fit_volume``)).
  """
  shift = np.zeros(3)
  for _ in range(50):
    radii, scale = _fit_volume(dirs, faces, label, planes, heights + planes @ shift,
                               directions, forces, radius, target, sphere_scale)
    vertices = radii[:, None] * dirs
    new_shift = _centroid(vertices, faces)
    converged = np.linalg.norm(new_shift - shift) <= 1e-13 * radius
    shift = new_shift
    if converged or not iterate:
      break
  return vertices, shift, scale


def _face_facets(label, faces, pressed):
  """[F] index of the contact whose facet each face lies on, -1 elsewhere.

  A face is on a facet when all three of its vertices carry that facet's
  label (an index into ``pressed``, the contacts with force; -1 free surface).
  """
  face_label = label[faces]
  on_facet = (face_label[:, 0] >= 0) & (face_label == face_label[:, :1]).all(axis=1)
  # Map labels to contact indices; label -1 picks the appended -1.
  return np.where(on_facet, np.append(pressed, -1)[face_label[:, 0]], -1)


def _icosphere(subdivisions):
  """Unit icosphere: directions [m, 3], faces [F, 3], edges [E, 2], volume."""
  try:
    level = operator.index(subdivisions)
  except TypeError:
    level = None
  if level is None or isinstance(subdivisions, bool) or not 0 <= level <= _MAX_SUBDIVISIONS:
    raise FoamInputError(f'bad resolution: subdivisions must be an integer 0 to {_MAX_SUBDIVISIONS}, '
                         f'got {subdivisions!r}')
  return _unit_icosphere(level)


@functools.lru_cache(maxsize=None)
def _unit_icosphere(level):
  sphere = trimesh.creation.icosphere(subdivisions=level, radius=1.0)
  units = sphere.vertices / np.linalg.norm(sphere.vertices, axis=1, keepdims=True)
  faces = np.asarray(sphere.faces)
  edges = np.asarray(sphere.edges_unique)
  volume = float(np.sum(_orientation(units, faces)) / 6.0)
  units.setflags(write=False)
  faces.setflags(write=False)
  edges.setflags(write=False)
  return units, faces, edges, volume


def _orientation(dirs, faces):
  """a . (b x c) per face: positive while the triangle faces outwards."""
  a, b, c = dirs[faces[:, 0]], dirs[faces[:, 1]], dirs[faces[:, 2]]
  return np.einsum('ij,ij->i', a, np.cross(b, c))


def _centroid(vertices, faces):
  """Volume centroid of a closed mesh, from tetrahedra on the origin."""
  tri = vertices[faces]
  volumes = np.einsum('ij,ij->i', tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))
  return (volumes[:, None] * tri.sum(axis=1)).sum(axis=0) / (4.0 * volumes.sum())


def _free_surface(dirs, directions, forces, radius):
  """Morse-Witten r(u) [m] of the uncapped surface."""
  return radius - green(dirs @ directions.T) @ forces


def _facet_layout(units, faces, edges, normals, forces, heights, radius, scale):
  """Vertex directions with rims snapped, and the facet each vertex lies on.

  Returns (dirs [m, 3], label [m]) with label the index into `normals` of the
  vertex's facet, -1 on the free surface.
  """
  label = np.full(len(units), -1)
  if len(normals) == 0:
    return units, label
  cosines = units @ normals.T
  near = np.argmax(cosines, axis=1)
  theta = np.arccos(np.clip(cosines[np.arange(len(units)), near], -1, 1))
  # A facet stays in its own cell around the contact, and well inside the
  # hemisphere facing it.
  gaps = np.arccos(np.clip(normals @ normals.T, -1, 1))
  np.fill_diagonal(gaps, np.inf)
  limit = np.minimum(0.5 * gaps.min(axis=1), 1.4)[near]
  cand = np.flatnonzero((theta > 1e-9) & (theta < limit))
  axis = normals[near[cand]]
  away = units[cand] - np.cos(theta[cand])[:, None] * axis
  away /= np.linalg.norm(away, axis=1, keepdims=True)
  rim = _rim_angle(axis, away, limit[cand], normals, forces, heights[near[cand]], radius, scale)

  # A vertex at the contact point is always inside its facet (and has no
  # great circle to move along).
  inside = theta <= 1e-9
  inside[cand] = theta[cand] < rim
  offset = np.full(len(units), np.inf)
  offset[cand] = np.abs(theta[cand] - rim)
  a, b = edges.T
  crossing = inside[a] != inside[b]
  snapped = np.isin(cand, np.where(offset[a] <= offset[b], a, b)[crossing])
  dirs = np.array(units)
  t = rim[snapped][:, None]
  dirs[cand[snapped]] = np.cos(t) * axis[snapped] + np.sin(t) * away[snapped]
  reference = _orientation(units, faces)
  while True:
    squashed = _orientation(dirs, faces) < _MIN_ORIENTATION * reference
    revert = np.isin(cand, faces[squashed]) & snapped
    if not revert.any():
      break
    snapped &= ~revert
    dirs[cand[revert]] = units[cand[revert]]
  inside[cand[snapped]] = True
  label[inside] = near[inside]
  return dirs, label


def _rim_angle(axis, away, limit, normals, forces, height, radius, scale):
  """Angle from the contact to the facet rim along each great circle [p].

  Along u(t) = cos t axis + sin t away the facet reaches as far as the free
  surface rises towards the plane (dz/dt > 0, the dip) or lies beyond it.
  """
  def in_facet(t):
    u = np.cos(t)[:, None] * axis + np.sin(t)[:, None] * away
    du = -np.sin(t)[:, None] * axis + np.cos(t)[:, None] * away
    cosines = u @ normals.T
    r = radius - green(cosines) @ forces
    dr = -(green_slope(cosines) * (du @ normals.T)) @ forces
    rising = dr * np.cos(t) - r * np.sin(t) > 0
    return rising | (scale * r * np.cos(t) > height)

  lo, hi = np.zeros_like(limit), np.array(limit)
  for _ in range(48):
    mid = 0.5 * (lo + hi)
    inside = in_facet(mid)
    lo, hi = np.where(inside, mid, lo), np.where(inside, hi, mid)
  return lo


def _fit_volume(dirs, faces, label, planes, heights, directions, forces, radius, target, scale):
  """Radii [m] whose mesh encloses `target`, and the free-surface scale used.

  `planes` [p, 3] and `heights` [p] are the facet planes (none when uncapped);
  `directions` and `forces` shape the free surface.
  """
  free = _free_surface(dirs, directions, forces, radius)
  cosines = dirs @ planes.T
  # Distance along each direction to each facet plane (inf facing away).
  reach = np.where(cosines > 0, heights / np.where(cosines > 0, cosines, 1.0), np.inf)
  # Column of inf so that label -1 (free surface) picks no plane.
  reach = np.concatenate([reach, np.full((len(dirs), 1), np.inf)], axis=1)
  own = reach[np.arange(len(dirs)), label]
  nearest_plane = reach.min(axis=1)

  def radii_at(s):
    r = np.where(label >= 0, own, s * free)
    return np.maximum(np.minimum(r, nearest_plane), _MIN_RADIUS * radius)

  def volume(s):
    return np.sum(_orientation(radii_at(s)[:, None] * dirs, faces)) / 6.0

  # Secant on V(s) from the uniform-scaling guess; V is monotone in s.
  s0, v0 = scale, volume(scale)
  s1 = s0 * (target / v0) ** (1.0 / 3.0)
  for _ in range(30):
    v1 = volume(s1)
    if abs(v1 - target) <= 1e-13 * target or v1 == v0:
      break
    s0, v0, s1 = s1, v1, s1 + (target - v1) * (s1 - s0) / (v1 - v0)
  if not (s1 > 0 and abs(volume(s1) - target) <= 1e-9 * target):
    raise FoamInputError('no radial scaling restores the bubble volume; the forces are far '
                         'outside the Morse-Witten model')
  return radii_at(s1), s1


def scene_meshes(results, subdivisions=4, capped=True):
  """One mesh per bubble of a results.json dictionary, in bubble order.

  A bubble is flattened where its contacts carry facet data, the facet
  displacement ``x_i`` / ``x_j`` a model reports (Morse-Witten's; zero-force
  contacts ignored), into the shapes of `bubble_mesh`; a model that reports
  none (Durian, a user's own soft spheres) draws spheres. No model is
  named here: a user's own model draws as its contacts say.
  Each mesh has metadata 'name' ('bubble_<i>'), 'fixed', 'volume_correction'
  and the face attribute 'facet' (see `bubble_mesh`'s 'face_facet').
  """
  positions, radii, fixed = _scene(results)
  touching = [[] for _ in radii]
  for k, contact in enumerate(_list(results, 'contacts')):
    i, j, direction, force, x_i, x_j = _contact(contact, k, len(radii))
    if force <= 0:
      continue
    if x_i is not None:
      touching[i].append((direction, force, x_i))
    if j is not None and x_j is not None:
      touching[j].append((-direction, force, x_j))
  meshes = []
  for i, (position, radius, contacts) in enumerate(zip(positions, radii, touching)):
    directions = np.array([c[0] for c in contacts]).reshape(-1, 3)
    forces = np.array([c[1] for c in contacts], dtype=float)
    given = [c[2] for c in contacts]
    displacements = None if any(x is None for x in given) else np.array(given, dtype=float)
    try:
      mesh, info = bubble_mesh(position, radius, directions, forces, displacements, subdivisions, capped)
    except FoamInputError as error:
      raise FoamInputError(f'bubble {i}: {error}') from None
    mesh.metadata.update(name=f'bubble_{i}', fixed=bool(fixed[i]),
                         volume_correction=float(info['volume_correction']))
    mesh.face_attributes['facet'] = info['face_facet']
    meshes.append(mesh)
  return meshes


def tube_meshes(results, sections=64, rings=2):
  """One open tube mesh per cylindrical wall of a results.json dictionary
  (``walls`` entries of kind 'cylinder'), named 'cylinder_<k>' (k: the wall's
  index). A tube spans the periodic box along its axis, or the bubbles' extent
  along it (plus a radius at each end) in free space; ``sections`` vertices
  around it on each of ``rings`` rings along it (>= 2)."""
  positions, radii, _ = _scene(results)
  meshes = []
  for k, wall in enumerate(_list(results, 'walls')):
    if not isinstance(wall, dict) or wall.get('kind') != 'cylinder':
      continue
    try:
      radius = float(wall['radius'])
      axis = _vector(wall['axis'], 'axis')
      center = _vector(wall['center'], 'center')
    except (KeyError, TypeError):
      raise FoamInputError(f"results: wall {k} needs 'radius', 'axis' [3] and 'center' [3]") from None
    axis = axis / np.linalg.norm(axis)
    t = (positions - center) @ axis
    lo, hi = t.min() - radii.max(), t.max() + radii.max()
    box = results.get('box')
    if box is not None:
      t = (Cell(box).corners() - center) @ axis
      lo, hi = t.min(), t.max()
    a = across(axis)
    b = np.cross(axis, a)
    phi = 2. * np.pi * np.arange(sections) / sections
    ring = radius * (np.cos(phi)[:, None] * a + np.sin(phi)[:, None] * b)
    vertices = np.concatenate([center + ring + t * axis for t in np.linspace(lo, hi, rings)])
    p, q = np.arange(sections), (np.arange(sections) + 1) % sections
    band = np.concatenate([np.stack([p, q, p + sections], 1), np.stack([q, q + sections, p + sections], 1)])
    faces = np.concatenate([band + r * sections for r in range(rings - 1)])
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    mesh.metadata['name'] = f'cylinder_{k}'
    meshes.append(mesh)
  return meshes


def export_scene(results, path, overwrite=False, **kw):
  """Write the bubbles of a results.json dictionary as PLY, OBJ, glTF or GLB.

  The format follows the extension. The scene has one node and geometry per
  bubble named 'bubble_<i>', then one per cylindrical wall named
  'cylinder_<k>' (`tube_meshes`; PLY has no names: its bubbles are the
  connected components, in order, then the tubes). `kw` goes to
  `scene_meshes` (subdivisions, capped).
  Refuses to replace an existing file unless overwrite=True. Returns the path.
  """
  path = Path(path)
  file_type = _EXPORT_TYPES.get(path.suffix.lower())
  if file_type is None:
    raise FoamInputError(f'{path}: unknown export format {path.suffix!r}; use one of {sorted(_EXPORT_TYPES)}')
  if path.exists() and not overwrite:
    raise FoamInputError(f'{path}: file exists; use --force (overwrite=True in Python) to replace it')
  scene = trimesh.Scene()
  for mesh in scene_meshes(results, **kw) + tube_meshes(results):
    name = mesh.metadata['name']
    scene.add_geometry(mesh, node_name=name, geom_name=name)
  if file_type == 'gltf':
    # One self-contained file instead of a .gltf beside loose buffer files.
    data = next(iter(trimesh.exchange.gltf.export_gltf(scene, embed_buffers=True).values()))
  else:
    data = scene.export(file_type=file_type)
  if isinstance(data, str):
    data = data.encode()
  path.parent.mkdir(parents=True, exist_ok=True)
  with open(path, 'wb' if overwrite else 'xb') as stream:
    stream.write(data)
  return path


def _scene(results):
  """(positions [n, 3], radii [n], fixed [n]) of a results dictionary."""
  if not isinstance(results, dict):
    raise FoamInputError(f'results must be a dictionary as in results.json, got {type(results).__name__}')
  radii = _array(_key(results, 'radii'), 'radii', (-1,))
  positions = _array(_key(results, 'positions'), 'positions', (len(radii), 3))
  fixed = results.get('fixed')
  fixed = np.zeros(len(radii), dtype=bool) if fixed is None else fixed
  if len(fixed) != len(radii):
    raise FoamInputError(f"results: 'fixed' has {len(fixed)} entries for {len(radii)} bubbles")
  return positions, radii, np.asarray(fixed, dtype=bool)


def _contact(contact, k, n):
  """(i, j or None, direction [3], force, x_i, x_j) of one results contact."""
  try:
    i = operator.index(contact['i'])
    j = operator.index(contact['j']) if 'j' in contact else None
    direction = _vector(contact['direction'], 'direction')
    force = float(contact['force'])
  except (KeyError, TypeError) as error:
    raise FoamInputError(f'results: contact {k} lacks or has a bad {error}') from None
  if not all(0 <= b < n for b in (i, j) if b is not None):
    raise FoamInputError(f'results: contact {k} names a bubble outside 0..{n - 1}')
  return i, j, direction, force, contact.get('x_i'), contact.get('x_j')


def _key(results, key):
  if key not in results:
    raise FoamInputError(f'results: missing key {key!r}')
  return results[key]


def _list(results, key):
  value = results.get(key) or []
  if not isinstance(value, list):
    raise FoamInputError(f'results: {key!r} must be a list')
  return value


def _array(value, name, shape):
  try:
    array = np.asarray(value, dtype=float)
  except (TypeError, ValueError):
    raise FoamInputError(f'{name}: not numbers') from None
  if len(shape) == 2 and array.size == 0:
    array = array.reshape(0, shape[1])
  if array.ndim != len(shape) or any(s not in (-1, a) for s, a in zip(shape, array.shape)):
    raise FoamInputError(f'{name}: expected shape {shape}, got {array.shape}')
  if not np.all(np.isfinite(array)):
    raise FoamInputError(f'{name}: not finite')
  return array


def _vector(value, name):
  return _array(value, name, (3,))


def _contacts(radius, directions, forces):
  """Validated (R, unit directions [k, 3], forces [k])."""
  radius = float(_array(radius, 'radius', ()))
  if radius <= 0:
    raise FoamInputError(f'radius must be positive, got {radius}')
  forces = _array(forces, 'forces', (-1,))
  directions = _array(directions, 'directions', (len(forces), 3))
  if np.any(forces < 0):
    raise FoamInputError('forces must be >= 0 (compressive)')
  lengths = np.linalg.norm(directions, axis=1, keepdims=True)
  if np.any(lengths == 0):
    raise FoamInputError('directions: zero vector')
  return radius, directions / lengths, forces
