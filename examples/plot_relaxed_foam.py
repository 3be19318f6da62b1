"""
A foam relaxed and rendered
===========================

A random periodic packing of 24 Morse-Witten bubbles at liquid fraction 0.25,
relaxed (after a Durian pre-relaxation, as ``foam-md run`` does for random
packings) and drawn with its deformed bubbles: each contact is a flat facet,
in the bubble's colour darkened.
"""
import jax

jax.config.update('jax_enable_x64', True)

import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
from matplotlib.image import imread

from foam_md.app import config
from foam_md.app.runner import run_config
from foam_md.viz import render

scene = config.loads('''
[model]
name = "morse_witten"

[structure]
kind = "random"
n_bubbles = 24
liquid_fraction = 0.25
polydispersity = 0.1
seed = 1

[equilibrate]
force_tol = 1e-9
''')
out = Path(tempfile.mkdtemp(prefix='foam_md_'))  # the run directory and picture go here
results = run_config(scene, out / 'run', log=lambda line: None)
print(f"converged: {results['converged']}, valid: {results['valid']}, "
      f"pressure {results['pressure']:.4f}, {len(results['contacts'])} contacts")

# %%
# The picture (pyvista where it renders, else matplotlib).
picture = render.render_path(out / 'run', out / 'relaxed_foam.png', size=(600, 600))
fig, ax = plt.subplots(figsize=(5, 5))
ax.imshow(imread(picture))
ax.set_axis_off()
