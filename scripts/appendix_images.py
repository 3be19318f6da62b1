"""Pictures of the original study's appendix (Figs. A1.1-A1.4), from foam_md runs.

Runs the appendix scenes of ``configs/`` and draws:

- ``a1_1_bubble_under_wall.png``: cross-section of a bubble buoyed against a
  flat wall (Morse-Witten shape with its capped facet; dotted: the sphere of
  the same volume).
- ``a1_2_pressed_pair.png`` (+ ``_section``): two bubbles pressed together
  with contact force 2.
- ``a1_3_fcc_bubble_capped.png`` / ``_uncapped``: the central bubble of the
  13-bubble fcc cell with and without its singularities capped;
  ``a1_3_fcc_cell_capped.png`` / ``_uncapped``: the whole cell.
- ``a1_4_tower.png`` (+ ``_section``): a tower of bubbles under gravity below a lid.

Usage: python scripts/appendix_images.py [--out DIR] [--force]   (default figures/appendix)
"""
import argparse
import json
from pathlib import Path

import jax

jax.config.update('jax_enable_x64', True)

import numpy as np  # noqa: E402

from foam_md.app import config  # noqa: E402
from foam_md.viz.render import render_path  # noqa: E402
from foam_md.app.runner import run_config  # noqa: E402

CONFIGS = Path(__file__).resolve().parent.parent / 'configs'
SECTION_Y = ((0., 1., 0.), 0.)  # the plane y = 0, seen from +y


def single_bubble(results, i):
  """A results dict holding only bubble ``i``, its contacts kept as facets."""
  contacts = []
  for c in results['contacts']:
    if c['i'] == i:
      contacts.append({'i': 0, 'direction': c['direction'], 'force': c['force'], 'x_i': c['x_i']})
    elif c.get('j') == i:
      contacts.append({'i': 0, 'direction': [-v for v in c['direction']], 'force': c['force'],
                       'x_i': c['x_j']})
  return {'model': results['model'], 'positions': [results['positions'][i]],
          'radii': [results['radii'][i]], 'fixed': [False], 'walls': [], 'contacts': contacts}


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('--out', default='figures/appendix')
  parser.add_argument('--force', action='store_true', help='overwrite earlier pictures and runs')
  args = parser.parse_args()
  out = Path(args.out)
  runs = out / 'runs'

  def run(name):
    results = run_config(config.load(CONFIGS / f'{name}.toml'), runs / name,
                         overwrite=args.force, log=print)
    assert results['converged'], name
    return runs / name, results

  def draw(source, picture, **kw):
    path = render_path(source, out / picture, overwrite=args.force, **kw)
    print(f'wrote {path}')

  wall_run, wall = run('mw_bubble_under_wall')
  (f,) = [c['force'] for c in wall['contacts']]
  draw(wall_run, 'a1_1_bubble_under_wall.png', cross_section=SECTION_Y,
       title=f'A1.1: bubble buoyed against a wall, f = {f:.3f}')

  pair_run, pair = run('mw_pressed_pair')
  (f,) = [c['force'] for c in pair['contacts']]
  draw(pair_run, 'a1_2_pressed_pair.png', title=f'A1.2: two bubbles pressed with f = {f:.3f}')
  draw(pair_run, 'a1_2_pressed_pair_section.png', cross_section=SECTION_Y,
       title=f'A1.2: cross-section, f = {f:.3f}')

  cell_run, cell = run('mw_fcc_fixed_cage')
  centre = out / 'fcc_central_bubble.json'
  centre.parent.mkdir(parents=True, exist_ok=True)
  centre.write_text(json.dumps(single_bubble(cell, 0)))
  for capped in (True, False):
    tag = 'capped' if capped else 'uncapped'
    draw(centre, f'a1_3_fcc_bubble_{tag}.png', capped=capped, subdivisions=5,
         title=f'A1.3: fcc bubble, {tag}')
    draw(cell_run, f'a1_3_fcc_cell_{tag}.png', capped=capped, subdivisions=4,
         title=f'A1.3: fcc cell, {tag}')

  tower_run, tower = run('mw_tower')
  forces = sorted(c['force'] for c in tower['contacts'])
  draw(tower_run, 'a1_4_tower.png', title='A1.4: a tower of bubbles under gravity below a lid')
  draw(tower_run, 'a1_4_tower_section.png', cross_section=SECTION_Y,
       title='A1.4: cross-section; contact forces ' + ', '.join(f'{f:.3f}' for f in forces))
  print(f'largest Morse-Witten force in the pictures: {np.max([c["force"] for c in pair["contacts"]]):.3f}')


if __name__ == '__main__':
  main()
