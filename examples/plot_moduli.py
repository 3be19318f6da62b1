"""
Elastic moduli of a small random foam
=====================================

A random polydisperse Durian foam of 64 bubbles at liquid fraction 0.1,
relaxed, and its elastic moduli with the non-affine relaxation
(:func:`foam_md.mechanics.moduli`, through ``jax_md.elasticity``): the 6x6
Voigt matrix and its isotropic averages, the bulk modulus ``B`` and the shear
modulus ``G``. A disordered foam near jamming has ``G`` far below ``B``.
"""
import jax

jax.config.update('jax_enable_x64', True)

import matplotlib.pyplot as plt
import numpy as np

from foam_md import structures
from foam_md.models import Durian
from foam_md.scene import Scene

atoms = structures.random_packing(64, liquid_fraction=0.1, polydispersity=0.1, seed=0)
scene = Scene.from_atoms(atoms, model=Durian())
result = scene.equilibrate(force_tol=1e-12)
moduli = scene.moduli(result.position)
pressure = np.trace(scene.stress(result.position)) / 3
print(f'pressure {pressure:.4f}, bulk {moduli.bulk:.4f}, shear {moduli.shear:.4f} '
      f'(gamma/R0), G/B = {moduli.shear / moduli.bulk:.3f}, converged: {moduli.converged}')

# %%
fig, ax = plt.subplots(figsize=(4.5, 4))
image = ax.imshow(np.asarray(moduli.voigt), cmap='RdBu_r', vmin=-np.abs(moduli.voigt).max(),
                  vmax=np.abs(moduli.voigt).max())
labels = ['xx', 'yy', 'zz', 'yz', 'xz', 'xy']
ax.set_xticks(range(6), labels)
ax.set_yticks(range(6), labels)
ax.set_title(f'Voigt moduli ($\\gamma/R_0$): B = {moduli.bulk:.3f}, G = {moduli.shear:.3f}', fontsize=9)
fig.colorbar(image)
fig.tight_layout()
