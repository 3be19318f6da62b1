"""
The fcc cell of the original study
==================================

The 13-bubble fcc cell at liquid fraction 0.2 (Fig. 4.1 of the original
study): the 12 outer Morse-Witten bubbles fixed, the centre bubble displaced.
FIRE brings it back to the centre, where the 12 contact forces are equal.
"""
import jax

jax.config.update('jax_enable_x64', True)

import matplotlib.pyplot as plt
import numpy as np

from foam_md import structures
from foam_md.models import MorseWitten
from foam_md.scene import Scene

atoms = structures.fcc_cluster(liquid_fraction=0.2)
atoms.positions[0] += [0.08, 0.05, -0.03]
scene = Scene.from_atoms(atoms, model=MorseWitten(), fixed='outer')
result = scene.equilibrate(force_tol=1e-10)
report = scene.analyse(result.position)
print(f'converged: {result.converged} after {result.steps} FIRE steps, valid: {report.valid}')
print(f'centre at {np.abs(result.position[0]).max():.1e} from the origin')

# %%
# The convergence: the largest net force on the free bubble, step by step.
history = result.history
fig, ax = plt.subplots(figsize=(5, 3.2))
ax.semilogy(history.step, history.max_force)
ax.set_xlabel('FIRE step')
ax.set_ylabel(r'largest net force ($\gamma R_0$)')
ax.set_title('13-bubble fcc cell, Morse-Witten')
fig.tight_layout()
