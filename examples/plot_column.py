"""
A column in a cylinder
======================

Eight Durian bubbles in a cylinder of diameter ratio D/d = 1.8, periodic
along its axis with 1.15 R0 per bubble: a planar zigzag, whose wall and pair
forces have a closed form (:func:`foam_md.analytic.durian_zigzag`). The run
names the structure it finds (``column_structure``), and the picture shows
the bubbles inside the translucent tube.
"""
import jax

jax.config.update('jax_enable_x64', True)

import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.image import imread

from foam_md import analytic
from foam_md.app import config, examples
from foam_md.app.runner import run_config
from foam_md.viz import render

path = examples.path('column_zigzag_durian')  # a shipped scene
out = Path(tempfile.mkdtemp(prefix='foam_md_'))  # the run directory and picture go here
results = run_config(config.load(path), out / 'run', log=lambda line: None)
zigzag = analytic.durian_zigzag(1.8, 1.15)
walls = [c['force'] for c in results['contacts'] if c.get('wall') is not None]
pairs = [c['force'] for c in results['contacts'] if c.get('wall') is None]
print(f"structure: {results['column_structure']['name']}")
print(f'wall force {np.mean(walls):.6f} (closed form {zigzag.wall_force:.6f}), '
      f'pair force {np.mean(pairs):.6f} (closed form {zigzag.pair_force:.6f})')

# %%
picture = render.render_path(out / 'run', out / 'column.png', size=(500, 700), elev=10)
fig, ax = plt.subplots(figsize=(4, 5.6))
ax.imshow(imread(picture))
ax.set_axis_off()
