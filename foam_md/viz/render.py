"""Pictures of foams: deformed bubbles in 3D, or a 2D cross-section.

`render_path` draws a run's bubbles (shapes from `foam_md.viz.shapes`) translucent
and lit, facets darker with their rims outlined, fixed bubbles in another
colour, walls as translucent planes (cylinders as tubes) and a periodic box
as lines. No display and no GPU are needed.

Backends::

  'pyvista'     VTK off-screen. VTK >= 9.4 chooses an OpenGL window at run
                time: X, then EGL, then OSMesa. With a software EGL (Mesa
                llvmpipe: Debian packages libegl1, libegl-mesa0,
                libgl1-mesa-dri) it renders without X or Xvfb. Where no route
                works VTK crashes the process, so each process first probes
                it in a subprocess (about 2 s, once) and then opens the window
                class the probe found directly.
  'matplotlib'  mplot3d polygons; slower for big foams but always works.
  'auto'        pyvista when it renders here, else matplotlib (with a
                warning naming the reason); matplotlib for formats pyvista
                does not write (pdf, svg, ...).

A cross-section (a plane cutting the meshes, with the walls as lines and a
dotted sphere of the same volume around each centre) is drawn with matplotlib.
"""
import functools
import importlib.util
import json
import os
import subprocess
import sys
import warnings
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import trimesh
from matplotlib.collections import LineCollection
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.image import imsave
from matplotlib.patches import Circle
from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

from foam_md.cell import Cell
from foam_md.errors import FoamInputError
from foam_md.io.trajectory import READ_FORMATS, read_trajectory
from foam_md.viz.shapes import scene_meshes, tube_meshes

FREE_COLOUR = '#6fa8dc'
FIXED_COLOUR = '#e69138'
WALL_COLOUR = '#8c8c8c'
# Translucent walls (planes) and tubes (cylinders), in both backends.
WALL_OPACITY = 0.25
TUBE_OPACITY = 0.15
# The matplotlib fallback sorts whole triangles by their mean depth (the
# painter's algorithm): a wall is cut into this many squares a side (a tube
# into this many bands along its axis), so that
# each piece is sorted against the bubble faces right behind or before it
# (two triangles a wall put its middle's depth on all of it: a lid was drawn
# behind the top half of the bubble under it).
WALL_DIVISIONS = 48
# Facets are drawn in their bubble's colour times this.
_FACET_SHADE = 0.6
_BACKENDS = ('auto', 'pyvista', 'matplotlib')
_PYVISTA_FORMATS = ('.png', '.jpg', '.jpeg', '.tif', '.tiff')
_OPTIONS = {'size': (900, 900), 'opacity': 0.45, 'elev': 25.0, 'azim': -60.0, 'title': None}
_PROBE = """
import pyvista
plotter = pyvista.Plotter(off_screen=True, window_size=(64, 64))
plotter.add_mesh(pyvista.Sphere(), color='red')
image = plotter.screenshot(None, return_img=True)
print(plotter.render_window.GetClassName(), float(image.std()))
plotter.close()
"""


def render_path(source, out, backend='auto', subdivisions=3, capped=True, overwrite=False,
                cross_section=None, **kw):
  """Draw the bubbles of a run into an image file.

  Args:
    source: a results.json, a run directory holding one, or a trajectory
      .extxyz or .gsd (its last frame; contacts and walls from a results.json beside
      it give deformed shapes, else spheres).
    out: image path; the format follows the extension (pyvista: png, jpg,
      tif; matplotlib: anything matplotlib writes, e.g. png, pdf, svg).
    backend: 'auto', 'pyvista' or 'matplotlib'.
    subdivisions: icosphere subdivisions of each bubble.
    capped: flat facets (True) or the raw singular Morse-Witten surface.
    overwrite: replace an existing `out`.
    cross_section: (normal [3], offset) of a plane normal . r = offset: draw
      the 2D section through that plane instead, seen from the side the
      normal points to.
    **kw: size ((width, height) pixels), opacity (of the bubbles), elev and
      azim (view angles in degrees, as matplotlib's view_init), title.

  Returns:
    `out` as a Path.
  """
  out = Path(out)
  options = _checked_options(out, backend, cross_section, overwrite, kw)
  scene = load_scene(source)
  with naming(scene, out):
    meshes = scene_meshes(scene, subdivisions=subdivisions, capped=capped)
    if not meshes:
      raise FoamInputError(f'{source}: no bubbles to draw')
    walls = _walls(scene)
    out.parent.mkdir(parents=True, exist_ok=True)
    if cross_section is not None:
      _draw_section(meshes, walls, out, cross_section, options)
    else:
      _draw_3d(scene, meshes, walls, out, backend, options)
  return out


def _checked_options(out, backend, cross_section, overwrite, kw):
  """The drawing options `_OPTIONS` updated by `kw`, once the request is valid.

  Checks everything that needs no loading (backend, option names, the format
  of `out` for the backend, an existing `out`), so a bad request fails before
  the meshes are built.
  """
  if backend not in _BACKENDS:
    raise FoamInputError(f'unknown backend {backend!r}; use one of {", ".join(_BACKENDS)}')
  unknown = sorted(set(kw) - set(_OPTIONS))
  if unknown:
    raise FoamInputError(f'unknown render option(s) {", ".join(unknown)}; known: {", ".join(_OPTIONS)}')
  suffix = out.suffix.lower()
  if suffix.lstrip('.') not in Figure().canvas.get_supported_filetypes():
    raise FoamInputError(f'{out}: unsupported image format {out.suffix!r}')
  if cross_section is not None and backend == 'pyvista':
    raise FoamInputError("cross-sections are drawn with matplotlib; use backend='auto' or 'matplotlib'")
  if backend == 'pyvista' and suffix not in _PYVISTA_FORMATS:
    raise FoamInputError(f'{out}: pyvista writes {", ".join(_PYVISTA_FORMATS)}, not {out.suffix!r}')
  if out.exists() and not overwrite:
    raise FoamInputError(f'{out}: file exists; use --force (overwrite=True in Python) to replace it')
  return {**_OPTIONS, **kw}


def _draw_3d(scene, meshes, walls, out, backend, options):
  """Draw the 3D picture with `backend`; 'auto' falls back to matplotlib."""
  if backend == 'matplotlib' or out.suffix.lower() not in _PYVISTA_FORMATS:
    _draw_matplotlib(scene, meshes, walls, out, options)
  elif backend == 'pyvista':
    usable, reason = pyvista_status()
    if not usable:
      raise FoamInputError(f"backend 'pyvista' cannot render here: {reason}; use backend='matplotlib'")
    _draw_pyvista(scene, meshes, walls, out, options)
  else:
    usable, reason = pyvista_status()
    if usable:
      try:
        _draw_pyvista(scene, meshes, walls, out, options)
        return
      except Exception as error:  # any VTK failure: the fallback is the point of 'auto'
        reason = f'{type(error).__name__}: {error}'
    # stacklevel 3: the warning names the caller of render_path.
    warnings.warn(f'pyvista not used ({reason}); drawing with matplotlib', stacklevel=3)
    _draw_matplotlib(scene, meshes, walls, out, options)


def load_scene(source):
  """Results dictionary (as in results.json) of a results.json, run directory or trajectory.

  A trajectory gives its last frame's positions, radii, fixed flags and box;
  model, contacts and walls come from a results.json in the same directory
  (without one the bubbles are drawn as spheres).
  """
  path = Path(source)
  if path.is_dir():
    path = path / 'results.json'
    if not path.is_file():
      raise FoamInputError(f'{source}: no results.json in this directory')
  elif not path.exists():
    raise FoamInputError(f'{path}: file missing')
  suffix = path.suffix.lower()
  if suffix == '.json':
    return {**_read_results(path), 'source': str(path)}
  if suffix not in READ_FORMATS:
    raise FoamInputError(f'{path}: not a results.json or trajectory (.extxyz, .gsd)')
  frame = read_frame(path, -1)
  # spheres: no facet data
  scene = {'model': None, 'contacts': [], 'walls': [], **frame, 'source': str(path)}
  beside = path.with_name('results.json')
  if beside.is_file():
    results = _read_results(beside)
    if len(results['radii']) != len(frame['radii']):
      raise FoamInputError(f'{beside}: {len(results["radii"])} bubbles, but {path} has '
                           f'{len(frame["radii"])}')
    # what can still be wrong (walls, contacts) comes from the results.json
    scene.update(model=results['model'], contacts=results.get('contacts') or [],
                 walls=results.get('walls') or [], source=str(beside))
  return scene


@contextmanager
def naming(scene: dict, out):
  """Errors in the content of a scene of :func:`load_scene` (a wall, a
  contact, a bubble the meshes cannot take) name the file it came from
  (``scene['source']``) instead of "results"; those on the output file
  ``out`` name it already."""
  try:
    yield
  except FoamInputError as error:
    source = scene.get('source') if isinstance(scene, dict) else None
    if source is None or str(error).startswith((source, str(out))):
      raise
    raise FoamInputError(f'{source}: {str(error).removeprefix("results: ")}') from None


def read_frame(path, index):
  """One frame of a trajectory (.extxyz or .gsd, :func:`foam_md.io.trajectory.read_trajectory`)
  as a dictionary.

  Returns {'positions' [n, 3], 'radii' [n], 'fixed' [n] bool, 'box' (3x3
  lattice vectors or None), 'step'}.
  """
  atoms = read_trajectory(path, index)
  return {
      'positions': atoms.positions,
      'radii': atoms.arrays['radius'],
      'fixed': atoms.arrays['fixed'],
      'box': atoms.cell.array if atoms.pbc.any() else None,
      'step': atoms.info.get('step', index),
  }


@functools.lru_cache(maxsize=None)
def pyvista_status():
  """(usable, reason): whether pyvista renders off-screen in this process.

  Probes in a subprocess because VTK crashes its process where no OpenGL
  route (X, EGL, OSMesa) works. On success, points VTK straight at the window
  class that worked (VTK_DEFAULT_OPENGL_WINDOW, unless set), which skips the
  failing X attempt and its warning on machines without a display.
  """
  if importlib.util.find_spec('pyvista') is None:
    return False, 'pyvista is not installed (pip install pyvista)'
  try:
    probe = subprocess.run([sys.executable, '-c', _PROBE], capture_output=True, text=True, timeout=120)
  except subprocess.TimeoutExpired:
    return False, 'the off-screen test render did not finish in 120 s'
  if probe.returncode < 0:
    return False, (f'VTK crashed opening an off-screen window (signal {-probe.returncode}): it needs '
                   'EGL (apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri) '
                   'or OSMesa (apt-get install libosmesa6)')
  if probe.returncode != 0:
    last = probe.stderr.strip().splitlines()[-1:] or ['no message']
    return False, f'the off-screen test render failed: {last[0]}'
  window, std = probe.stdout.split()[-2:]
  if float(std) == 0:
    return False, f'the off-screen test render ({window}) came out blank'
  os.environ.setdefault('VTK_DEFAULT_OPENGL_WINDOW', window)
  return True, f'renders with {window}'


def _read_results(path):
  try:
    results = json.loads(path.read_text())
  except (UnicodeDecodeError, json.JSONDecodeError) as error:
    raise FoamInputError(f'{path}: not a results.json ({error})') from None
  missing = [k for k in ('model', 'positions', 'radii') if not isinstance(results, dict) or k not in results]
  if missing:
    raise FoamInputError(f'{path}: not a results.json (missing {", ".join(missing)})')
  return results


def _walls(scene):
  """[(unit normal [3], offset)] of the scene's walls."""
  walls = []
  for k, wall in enumerate(scene.get('walls') or []):
    if isinstance(wall, dict) and wall.get('kind') == 'cylinder':
      continue  # drawn as a tube (_tubes)
    try:
      normal = np.asarray(wall['normal'], dtype=float).reshape(3)
      offset = float(wall['offset'])
    except (KeyError, TypeError, ValueError):
      raise FoamInputError(f"results: wall {k} needs 'normal' [3] and 'offset'") from None
    length = np.linalg.norm(normal)
    if not length > 0:
      raise FoamInputError(f'results: wall {k} has a zero normal')
    walls.append((normal / length, offset / length))
  return walls


def _tubes(scene, rings=2):
  """Triangles ``[t, 3, 3]`` of the scene's cylindrical walls (translucent
  tubes), ``rings - 1`` bands along each."""
  tubes = tube_meshes(scene, rings=rings)
  return np.concatenate([m.vertices[m.faces] for m in tubes]) if tubes else np.zeros((0, 3, 3))


def _parts(meshes):
  """Faces grouped for drawing, and the facet rims.

  Returns ({group: triangles [f, 3, 3]} for the groups 'free', 'fixed',
  'free facet' and 'fixed facet' that have faces, and rims [s, 2, 3]).
  """
  groups = {}
  rims = []
  for mesh in meshes:
    facet = mesh.face_attributes['facet']
    kind = 'fixed' if mesh.metadata['fixed'] else 'free'
    for name, mask in ((kind, facet < 0), (f'{kind} facet', facet >= 0)):
      groups.setdefault(name, []).append(mesh.vertices[mesh.faces[mask]])
    pairs = mesh.face_adjacency
    rim = (facet[pairs[:, 0]] != facet[pairs[:, 1]]) & (facet[pairs].max(axis=1) >= 0)
    rims.append(mesh.vertices[mesh.face_adjacency_edges[rim]])
  parts = {k: np.concatenate(v) for k, v in groups.items()}
  return {k: t for k, t in parts.items() if len(t)}, np.concatenate(rims)


def _colour(group):
  base = np.array(to_rgb(FIXED_COLOUR if group.startswith('fixed') else FREE_COLOUR))
  return base * _FACET_SHADE if group.endswith('facet') else base


def _opacity(group, options):
  # Facets a little more opaque than the free surface, so they stand out.
  return min(1.0, options['opacity'] + 0.3) if group.endswith('facet') else options['opacity']


def _frame(meshes):
  """(centre [3], extent) of the scene's bounding box."""
  points = np.concatenate([m.vertices for m in meshes])
  lo, hi = points.min(axis=0), points.max(axis=0)
  return 0.5 * (lo + hi), float(np.max(hi - lo))


def _view(elev, azim):
  """Unit vector from the scene towards the camera (matplotlib's convention)."""
  e, a = np.radians(elev), np.radians(azim)
  return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


def _square(normal, offset, centre, size):
  """[4, 3] corners of a square of the plane normal . r = offset around centre."""
  middle = centre - (normal @ centre - offset) * normal
  a = np.cross(normal, [1.0, 0, 0] if abs(normal[0]) < 0.9 else [0, 1.0, 0])
  a /= np.linalg.norm(a)
  b = np.cross(normal, a)
  return middle + 0.5 * size * np.array([a + b, a - b, -a - b, -a + b])


def _grid_triangles(corners, n):
  """Triangles ``[2 n^2, 3, 3]`` tiling the parallelogram of ``corners``
  ``[4, 3]`` (in order around it) in ``n x n`` cells."""
  t = np.linspace(0., 1., n + 1)
  a, b = corners[1] - corners[0], corners[3] - corners[0]
  grid = corners[0] + t[:, None, None] * a + t[None, :, None] * b  # [n + 1, n + 1, 3]
  p, q, r, s = grid[:-1, :-1], grid[1:, :-1], grid[1:, 1:], grid[:-1, 1:]
  return np.concatenate([np.stack([p, q, r], -2).reshape(-1, 3, 3),
                         np.stack([p, r, s], -2).reshape(-1, 3, 3)])


def _box_edges(box):
  """[12, 2, 3] edges of the cell spanned by the rows of box."""
  corners = Cell(box).corners()
  pairs = [(p, q) for p in range(8) for q in range(p + 1, 8) if bin(p ^ q).count('1') == 1]
  return corners[np.array(pairs)]


def _draw_pyvista(scene, meshes, walls, out, options):
  import pyvista  # optional dependency, probed by pyvista_status

  parts, rims = _parts(meshes)
  centre, extent = _frame(meshes)
  plotter = pyvista.Plotter(off_screen=True, window_size=list(options['size']))
  try:
    plotter.set_background('white')
    # Translucent surfaces blend in the right order only with depth peeling,
    # which draws nothing under the default multisampling on Mesa's llvmpipe;
    # supersampling works with it.
    plotter.enable_anti_aliasing('ssaa')
    plotter.enable_depth_peeling()
    for group, triangles in parts.items():
      cells = np.hstack([np.full((len(triangles), 1), 3), np.arange(3 * len(triangles)).reshape(-1, 3)])
      plotter.add_mesh(pyvista.PolyData(triangles.reshape(-1, 3), cells.ravel()), color=_colour(group),
                       opacity=_opacity(group, options), smooth_shading=False, specular=0.3)
    if len(rims):
      lines = np.hstack([np.full((len(rims), 1), 2), np.arange(2 * len(rims)).reshape(-1, 2)]).ravel()
      plotter.add_mesh(pyvista.PolyData(rims.reshape(-1, 3), lines=lines), color='black', line_width=1.5)
    for normal, offset in walls:
      plane = pyvista.PolyData(_square(normal, offset, centre, 1.1 * extent), [4, 0, 1, 2, 3])
      plotter.add_mesh(plane, color=WALL_COLOUR, opacity=WALL_OPACITY)
    tube = _tubes(scene)
    if len(tube):
      cells = np.hstack([np.full((len(tube), 1), 3), np.arange(3 * len(tube)).reshape(-1, 3)])
      plotter.add_mesh(pyvista.PolyData(tube.reshape(-1, 3), cells.ravel()), color=WALL_COLOUR,
                       opacity=TUBE_OPACITY, smooth_shading=True)
    if scene.get('box') is not None:
      edges = _box_edges(scene['box'])
      lines = np.hstack([np.full((12, 1), 2), np.arange(24).reshape(-1, 2)]).ravel()
      plotter.add_mesh(pyvista.PolyData(edges.reshape(-1, 3), lines=lines), color=(0.3, 0.3, 0.3), line_width=1)
    view = _view(options['elev'], options['azim'])
    plotter.camera.focal_point = centre
    plotter.camera.position = centre + 3 * extent * view
    plotter.camera.up = (0, 0, 1) if abs(view[2]) < 0.99 else (0, 1, 0)
    plotter.reset_camera()
    if options['title']:
      plotter.add_title(options['title'], font_size=10, color='black')
    image = plotter.screenshot(None, return_img=True)
  finally:
    plotter.close()
  if image.std() == 0:
    raise RuntimeError('pyvista produced a blank image')
  imsave(out, image)


def _draw_matplotlib(scene, meshes, walls, out, options):
  parts, rims = _parts(meshes)
  centre, extent = _frame(meshes)
  width, height = options['size']
  fig = Figure(figsize=(width / 100, height / 100), dpi=100)
  ax = fig.add_subplot(projection='3d')
  view = _view(options['elev'], options['azim'])
  # Light from the camera, a little from above; both sides lit alike since
  # the bubbles are seen through.
  light = view + np.array([0, 0, 0.6])
  light /= np.linalg.norm(light)
  polygons, colours = [], []
  for group, triangles in parts.items():
    normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    shade = 0.35 + 0.65 * np.abs(normals @ light)
    colours.append(np.column_stack([shade[:, None] * _colour(group),
                                    np.full(len(shade), _opacity(group, options))]))
    polygons.append(triangles)
  for normal, offset in walls:
    # Triangles (mplot3d (3.11) pads a ragged polygon list with garbage), small
    # ones, so that the depth sort puts each piece where it belongs
    triangles = _grid_triangles(_square(normal, offset, centre, 1.1 * extent), WALL_DIVISIONS)
    polygons.append(triangles)
    colours.append(np.tile([*to_rgb(WALL_COLOUR), WALL_OPACITY], (len(triangles), 1)))
  tube = _tubes(scene, rings=WALL_DIVISIONS + 1)  # short bands, depth-sorted each
  polygons.append(tube)
  colours.append(np.tile([*to_rgb(WALL_COLOUR), TUBE_OPACITY], (len(tube), 1)))
  # One collection, so that mplot3d depth-sorts walls and bubbles together
  # (pyvista blends in true depth order per pixel, by depth peeling).
  ax.add_collection3d(Poly3DCollection(np.concatenate(polygons), facecolors=np.concatenate(colours),
                                       linewidths=0))
  if len(rims):
    ax.add_collection3d(Line3DCollection(rims, colors='black', linewidths=0.6))
  if scene.get('box') is not None:
    ax.add_collection3d(Line3DCollection(_box_edges(scene['box']), colors='0.3', linewidths=0.8))
  half = 0.55 * extent
  ax.set(xlim=(centre[0] - half, centre[0] + half), ylim=(centre[1] - half, centre[1] + half),
         zlim=(centre[2] - half, centre[2] + half))
  ax.set_box_aspect((1, 1, 1), zoom=1.35)
  ax.view_init(options['elev'], options['azim'])
  ax.set_axis_off()
  if options['title']:
    ax.set_title(options['title'])
  fig.savefig(out)


def _draw_section(meshes, walls, out, plane, options):
  try:
    normal = np.asarray(plane[0], dtype=float).reshape(3)
    offset = float(plane[1])
  except (TypeError, ValueError, IndexError):
    raise FoamInputError('cross_section must be (normal [3], offset)') from None
  length = np.linalg.norm(normal)
  if not length > 0:
    raise FoamInputError('cross_section: zero normal')
  normal, offset = normal / length, offset / length
  up = np.array([0, 0, 1.0]) if abs(normal[2]) < 0.9 else np.array([0, 1.0, 0])
  v = up - (up @ normal) * normal
  v /= np.linalg.norm(v)
  u = np.cross(v, normal)
  basis = np.stack([u, v], axis=1)

  width, height = options['size']
  fig = Figure(figsize=(width / 100, height / 100), dpi=100)
  ax = fig.add_subplot()
  drawn = False
  for mesh in meshes:
    segments, faces = trimesh.intersections.mesh_plane(mesh, normal, offset * normal, return_faces=True)
    if len(segments) == 0:
      continue
    drawn = True
    flat = segments @ basis
    on_facet = mesh.face_attributes['facet'][faces] >= 0
    colour = FIXED_COLOUR if mesh.metadata['fixed'] else FREE_COLOUR
    ax.add_collection(LineCollection(flat[~on_facet], colors=colour, linewidths=1.8, zorder=2))
    ax.add_collection(LineCollection(flat[on_facet], colors='black', linewidths=2.4, zorder=3))
    # The sphere of the same volume around the same centroid, as in the
    # original study's Fig. 2.2b.
    radius = (3 * mesh.volume / (4 * np.pi)) ** (1 / 3)
    centre = mesh.center_mass
    depth = centre @ normal - offset
    if abs(depth) < radius:
      ax.add_patch(Circle(centre @ basis, np.sqrt(radius**2 - depth**2), fill=False, linestyle=':',
                          color='black', linewidth=0.8))
  if not drawn:
    raise FoamInputError('cross_section: the plane misses every bubble')
  ax.autoscale_view()
  ax.set_aspect('equal')
  label = 'wall'
  for wall_normal, wall_offset in walls:
    along = np.cross(normal, wall_normal)
    if np.linalg.norm(along) < 1e-9:
      continue  # wall parallel to the section
    point = np.linalg.solve(np.stack([normal, wall_normal, along]), [offset, wall_offset, 0.0])
    ax.axline(point @ basis, (point + along) @ basis, color=WALL_COLOUR, linewidth=3, label=label, zorder=1)
    label = None
  ax.set_xlabel('in-plane coordinate (R0)')
  ax.set_ylabel('in-plane coordinate (R0)')
  if label is None:
    ax.legend(loc='upper right')
  if options['title']:
    ax.set_title(options['title'])
  fig.savefig(out)
