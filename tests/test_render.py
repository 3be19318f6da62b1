"""Pictures of runs: render_path backends, cross-sections, plot_run (foam_md.viz.render, foam_md.viz.plots)."""
import importlib.util
import json
import shutil
import warnings

import ase
import ase.io
import numpy as np
import pytest
import trimesh
from matplotlib.colors import rgb_to_hsv, to_rgb
from matplotlib.image import imread

from foam_md.io import tables
from foam_md.viz import plots, render, shapes
from foam_md.physics import single_contact_displacement
from foam_md.errors import FoamInputError


@pytest.fixture
def run_dir(tmp_path):
  """A run: one bubble buoyed against the lid z = 0, and a free bubble pressed
  up against a fixed one, with history and a three-frame trajectory."""
  f = 0.3
  x = single_contact_displacement(f)
  positions = np.array([[0, 0, -(1 + x)], [3, 0, -3.5], [3, 0, -3.5 + 2 * (1 + x)]])
  results = {
      'model': 'morse_witten', 'n_bubbles': 3, 'positions': positions.tolist(),
      'radii': [1.0, 1.0, 1.0], 'box': None, 'fixed': [False, False, True],
      'walls': [{'normal': [0, 0, -1], 'offset': 0.0}],
      'contacts': [
          {'i': 0, 'wall': 0, 'force': f, 'overlap': -x, 'direction': [0, 0, 1], 'x_i': x},
          {'i': 1, 'j': 2, 'force': f, 'overlap': -2 * x, 'direction': [0, 0, 1], 'x_i': x, 'x_j': x},
      ],
  }
  run = tmp_path / 'run'
  run.mkdir()
  (run / 'results.json').write_text(json.dumps(results))
  lines = ['step,max_force,mean_force,energy']
  lines += [f'{s},{0.3 * np.exp(-s / 30)},{0.1 * np.exp(-s / 30)},{0.01 if s % 20 == 0 else ""}'
            for s in range(0, 200, 10)]
  (run / 'history.csv').write_text('\n'.join(lines) + '\n')
  frames = []
  for step, spread in ((0, 0.3), (100, 0.1), (200, 0.0)):
    atoms = ase.Atoms('X3', positions=positions + spread * np.array([[1, 0, -1], [0, 1, 0], [0, 0, 0]]))
    atoms.arrays['radius'] = np.ones(3)
    atoms.arrays['fixed'] = np.array([False, False, True])
    atoms.arrays['forces'] = np.zeros((3, 3))
    atoms.info.update(step=step, energy=0.01, max_force=spread)
    frames.append(atoms)
  ase.io.write(run / 'trajectory.extxyz', frames)
  return run


def assert_picture(path):
  """A real picture: varied pixels and many colours, not a blank canvas."""
  rgb = imread(path)[..., :3]
  assert rgb.std() > 0.02
  codes = np.round(rgb * 255).astype(np.int64) @ [65536, 256, 1]
  assert len(np.unique(codes)) > 50


@pytest.mark.parametrize('source', ['results.json', '.', 'trajectory.extxyz'])
def test_matplotlib_backend(run_dir, tmp_path, source):
  out = render.render_path(run_dir / source, tmp_path / 'foam.png', backend='matplotlib', size=(300, 300))
  assert out == tmp_path / 'foam.png'
  assert_picture(out)


def test_periodic_box_is_drawn(tmp_path):
  results = {'model': 'durian', 'positions': [[1, 1, 1], [2.8, 1, 1]], 'radii': [1.0, 1.0],
             'box': [[4, 0, 0], [0, 4, 0], [0, 0, 4]], 'fixed': [False, False], 'walls': [], 'contacts': []}
  (tmp_path / 'results.json').write_text(json.dumps(results))
  plain = render.render_path(tmp_path, tmp_path / 'plain.png', backend='matplotlib', size=(300, 300))
  results['box'] = None
  (tmp_path / 'results.json').write_text(json.dumps(results))
  boxless = render.render_path(tmp_path, tmp_path / 'boxless.png', backend='matplotlib', size=(300, 300))
  assert_picture(plain)
  assert not np.array_equal(imread(plain), imread(boxless))


def test_trajectory_without_results_draws_spheres(run_dir, tmp_path):
  alone = tmp_path / 'alone'
  alone.mkdir()
  shutil.copy(run_dir / 'trajectory.extxyz', alone)
  scene = render.load_scene(alone / 'trajectory.extxyz')
  assert scene['model'] is None and scene['contacts'] == []
  np.testing.assert_array_equal(scene['fixed'], [False, False, True])
  assert_picture(render.render_path(alone / 'trajectory.extxyz', tmp_path / 'spheres.png',
                                    backend='matplotlib', size=(300, 300)))


def colour_pixels(path):
  """(orange, blue) pixel masks: the fixed and the free bubbles' colours."""
  hsv = rgb_to_hsv(imread(path)[..., :3])
  saturated = hsv[..., 1] > 0.25
  fixed_hue, free_hue = (rgb_to_hsv(np.array(to_rgb(c)))[0] for c in (render.FIXED_COLOUR, render.FREE_COLOUR))
  return (saturated & (np.abs(hsv[..., 0] - fixed_hue) < 0.05),
          saturated & (np.abs(hsv[..., 0] - free_hue) < 0.06))


def test_pyvista_backend(run_dir, tmp_path):
  # CI installs .[all], which has pyvista: skipped only where it is missing,
  # and where it is installed it must render (VTK off-screen, EGL)
  pytest.importorskip('pyvista', reason='pyvista is not installed (extra "render")')
  usable, reason = render.pyvista_status()
  assert usable, f'pyvista is installed but cannot render off-screen: {reason}'
  out = render.render_path(run_dir, tmp_path / 'foam.png', backend='pyvista', size=(300, 300))
  assert_picture(out)
  # what it must show: one fixed bubble (orange) of three, the others free (blue)
  orange, blue = colour_pixels(out)
  assert 0.2 < orange.sum() / (orange.sum() + blue.sum()) < 0.7, (orange.sum(), blue.sum())
  results = json.loads((run_dir / 'results.json').read_text())
  results['fixed'] = [False, False, False]
  (run_dir / 'results.json').write_text(json.dumps(results))
  free = render.render_path(run_dir, tmp_path / 'free.png', backend='pyvista', size=(300, 300))
  orange, blue = colour_pixels(free)
  assert orange.sum() == 0 and blue.sum() > 1000


def test_auto_backend_and_uncapped(run_dir, tmp_path):
  usable, _ = render.pyvista_status()
  with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter('always')
    out = render.render_path(run_dir, tmp_path / 'foam.png', capped=False, size=(300, 300))
  assert_picture(out)
  # It falls back, with a warning, only where pyvista cannot render.
  assert any('pyvista not used' in str(w.message) for w in caught) == (not usable)
  if importlib.util.find_spec('pyvista') is not None:
    assert usable   # installed: auto must use it
  # pyvista writes no PDF, so 'auto' draws that with matplotlib.
  pdf = render.render_path(run_dir, tmp_path / 'foam.pdf', size=(300, 300))
  assert pdf.read_bytes().startswith(b'%PDF')


def test_cross_section_of_bubble_against_wall(run_dir, tmp_path):
  out = render.render_path(run_dir, tmp_path / 'section.png', cross_section=([0, -1, 0], 0.0),
                           subdivisions=4, size=(400, 300))
  assert_picture(out)
  with pytest.raises(FoamInputError, match='misses every bubble'):
    render.render_path(run_dir, tmp_path / 'none.png', cross_section=([0, 1, 0], 5.0))
  with pytest.raises(FoamInputError, match='cross_section must be'):
    render.render_path(run_dir, tmp_path / 'bad.png', cross_section=[0, 1, 0])


def dark_segments(path, min_length=8):
  """Horizontal runs of black pixels, grouped over adjacent rows:
  [(row, first column, last column)], the axes frame left out."""
  dark = imread(path)[..., :3].max(axis=2) < 0.15
  found = []
  for r, row in enumerate(dark):
    edges = np.diff(np.concatenate([[0], row.astype(int), [0]]))
    for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
      if min_length <= b - a < 0.5 * dark.shape[1]:
        if found and found[-1][-1][0] == r - 1 and abs(found[-1][-1][1] - a) <= 1:
          found[-1].append((r, a, b - 1))
        else:
          found.append([(r, a, b - 1)])
  # a drawn line (2.4 pt) is several rows thick; a minus sign in a tick label is not
  return [(np.mean([s[0] for s in g]), min(s[1] for s in g), max(s[2] for s in g))
          for g in found if len(g) >= 2]


def test_cross_section_shows_the_facets_where_they_are(run_dir, tmp_path):
  # section y = 0 (x across, z up): the facet of bubble 0 on the lid z = 0
  # (centred at x = 0) and the film of the pressed pair at
  # z = -3.5 + (1 + x) (centred at x = 3) are straight black segments, the
  # mesh's facet chords, at the right places (found in the pixels)
  out = render.render_path(run_dir, tmp_path / 'section.png', cross_section=([0, -1, 0], 0.0),
                           subdivisions=4, size=(800, 600))
  segments = dark_segments(out)
  assert len(segments) == 2, segments
  (row_lid, a0, b0), (row_film, a1, b1) = sorted(segments)
  scale = ((a1 + b1) / 2 - (a0 + b0) / 2) / 3.0       # pixels per R0, equal aspect
  assert scale > 30
  x = single_contact_displacement(0.3)
  assert (row_film - row_lid) / scale == pytest.approx(2.5 - x, abs=3 / scale)
  # each segment is as long as its facet's chord in the plane y = 0 (+ line caps)
  meshes = shapes.scene_meshes(json.loads((run_dir / 'results.json').read_text()), subdivisions=4)
  for mesh, (a, b) in ((meshes[0], (a0, b0)), (meshes[1], (a1, b1))):
    lines = trimesh.intersections.mesh_plane(mesh, [0, -1, 0], [0, 0, 0])
    faces = trimesh.intersections.mesh_plane(mesh, [0, -1, 0], [0, 0, 0], return_faces=True)[1]
    chord = lines[mesh.face_attributes['facet'][faces] >= 0][..., 0]
    assert np.ptp(chord) > 0.3
    assert (b - a) / scale == pytest.approx(np.ptp(chord), abs=5 / scale)


def test_render_refuses_to_overwrite(run_dir, tmp_path):
  out = tmp_path / 'foam.png'
  out.write_bytes(b'keep')
  with pytest.raises(FoamInputError, match='exists'):
    render.render_path(run_dir, out, backend='matplotlib')
  assert out.read_bytes() == b'keep'
  render.render_path(run_dir, out, backend='matplotlib', overwrite=True, size=(200, 200))
  assert_picture(out)


def test_render_errors_name_the_problem(run_dir, tmp_path):
  out = tmp_path / 'foam.png'
  with pytest.raises(FoamInputError, match='file missing'):
    render.render_path(tmp_path / 'nothing.json', out)
  with pytest.raises(FoamInputError, match='no results.json'):
    render.render_path(tmp_path, out)
  (tmp_path / 'notes.txt').write_text('hello')
  with pytest.raises(FoamInputError, match='not a results.json or trajectory'):
    render.render_path(tmp_path / 'notes.txt', out)
  (tmp_path / 'config.json').write_text('{"n_bubbles": 3}')
  with pytest.raises(FoamInputError, match='not a results.json'):
    render.render_path(tmp_path / 'config.json', out)
  (tmp_path / 'broken.extxyz').write_text('garbage\n')
  with pytest.raises(FoamInputError, match='not a readable extended-XYZ'):
    render.render_path(tmp_path / 'broken.extxyz', out)
  ase.io.write(tmp_path / 'bare.extxyz', ase.Atoms('X2', positions=[[0, 0, 0], [2, 0, 0]]))
  with pytest.raises(FoamInputError, match="lacks the per-atom 'radius'"):
    render.render_path(tmp_path / 'bare.extxyz', out)
  with pytest.raises(FoamInputError, match='unknown backend'):
    render.render_path(run_dir, out, backend='blender')
  with pytest.raises(FoamInputError, match='unknown render option'):
    render.render_path(run_dir, out, colour='red')
  with pytest.raises(FoamInputError, match='unsupported image format'):
    render.render_path(run_dir, tmp_path / 'foam.xyz')
  with pytest.raises(FoamInputError, match='bad resolution'):
    render.render_path(run_dir, out, subdivisions=-2)
  empty = {'model': 'durian', 'positions': [], 'radii': []}
  (tmp_path / 'results.json').write_text(json.dumps(empty))
  with pytest.raises(FoamInputError, match='no bubbles to draw'):
    render.render_path(tmp_path, out)
  assert not out.exists()


def test_plot_run_writes_the_three_plots(run_dir, tmp_path):
  paths = plots.plot_run(run_dir, out_dir=tmp_path / 'plots')
  assert [p.name for p in paths] == ['convergence.png', 'structure.png', 'summary.png']
  for path in paths:
    assert_picture(path)
  with pytest.raises(FoamInputError, match='exists'):
    plots.plot_run(run_dir, out_dir=tmp_path / 'plots')
  assert plots.plot_run(run_dir, out_dir=tmp_path / 'plots', overwrite=True) == paths


def test_plot_run_with_history_only_and_bad_runs(run_dir, tmp_path):
  (run_dir / 'trajectory.extxyz').unlink()
  assert [p.name for p in plots.plot_run(run_dir)] == ['convergence.png']
  history = tables.read_history(run_dir / 'history.csv')
  assert np.isnan(history['energy'][1]) and history['energy'][0] == 0.01
  with pytest.raises(FoamInputError, match='run directory missing'):
    plots.plot_run(tmp_path / 'nowhere')
  empty = tmp_path / 'empty'
  empty.mkdir()
  with pytest.raises(FoamInputError, match='no history.csv or trajectory.extxyz'):
    plots.plot_run(empty)
  (empty / 'history.csv').write_text('step,force\n1,2\n')
  with pytest.raises(FoamInputError, match='missing column max_force, mean_force'):
    plots.plot_run(empty)


def _lid_over_bubble(tmp_path, backend, size=300):
  """Pixels of one bubble under a translucent lid, seen from above at the
  default angle (the lid is between the camera and the bubble's top), with and
  without the lid, the camera the same (it frames the bubbles only).

  Returns (with lid, without lid, the bubble's mask), float RGB [h, w, 3].
  """
  scene = {'model': 'durian', 'positions': [[0., 0., 0.]], 'radii': [1.0], 'fixed': [False],
           'contacts': [], 'box': None}
  pictures = []
  for walls in ([{'kind': 'wall', 'normal': [0., 0., -1.], 'offset': -1.0}], []):
    path = tmp_path / f'{backend}_{len(walls)}.json'
    path.write_text(json.dumps({**scene, 'walls': walls}))
    out = render.render_path(path, tmp_path / f'{backend}_{len(walls)}.png', backend=backend,
                             size=(size, size))
    pictures.append(imread(out)[..., :3].astype(float))
  with_lid, bare = pictures
  return with_lid, bare, np.abs(bare - 1.).max(axis=2) > 0.02


@pytest.mark.parametrize('backend', ['matplotlib', 'pyvista'])
def test_a_translucent_lid_is_drawn_in_front_of_the_bubble_below_it(backend, tmp_path):
  # Seen from above, the lid is in front of the bubble's upper part: each pixel
  # there is the lid blended over what the bubble alone shows,
  #   lid over bubble = L + (1 - a) (B - white)
  # with L the lid over the white background beside the bubble and a the lid's
  # opacity. The other order (the bubble drawn over the lid, as when the lid's
  # two big triangles were depth-sorted by their middle) differs from it by
  # a a_b (lid - bubble colour), ~0.05 in blue.
  if backend == 'pyvista':
    pytest.importorskip('pyvista', reason='pyvista is not installed (extra "render")')
    assert render.pyvista_status()[0]
  with_lid, bare, bubble = _lid_over_bubble(tmp_path, backend)
  rows = np.flatnonzero(bubble.any(axis=1))
  top, height = rows[0], rows[-1] - rows[0]
  checked = 0
  for row in top + (np.array([0.06, 0.09, 0.12, 0.15]) * height).astype(int):
    cols = np.flatnonzero(bubble[row])
    middle = cols[len(cols) // 2]
    # the lid beside the bubble on the same row (the lid is wider than the bubble)
    beside = with_lid[row, cols[0] - 8]
    assert np.abs(beside - 1.).max() > 0.05, ('no lid beside the bubble', row, cols[0], top, height)
    expected = beside + (1 - render.WALL_OPACITY) * (bare[row, middle] - 1.)
    window = with_lid[row - 1:row + 2, middle - 1:middle + 2].reshape(-1, 3)
    np.testing.assert_allclose(np.median(window, axis=0), expected, atol=0.02)
    checked += 1
  assert checked == 4
