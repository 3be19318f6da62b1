"""
Two bubbles in a harmonic cage, against the analytic curve
==========================================================

Two unit bubbles held at +-r by the cage ``V = k_p (|r| - r0)^2`` (eq. 8 of
the original study, ``k_p = 1``), swept over the cage radius ``r0``. For
Morse-Witten the contact force ``f`` balances the cage through the
single-contact law (Lambert W), ``f(r* - 1) = 2 k_p (r* - r0)``; for Durian
``r* = (k_p r0 + k_D)/(k_p + k_D)``. Both are in :mod:`foam_md.analytic`; the
numerical points lie on them to the force tolerance.
"""
import jax

jax.config.update('jax_enable_x64', True)

import matplotlib.pyplot as plt
import numpy as np

from foam_md import analytic, structures
from foam_md.external import HarmonicCage
from foam_md.models import Durian, MorseWitten
from foam_md.scene import Scene

r0 = np.linspace(0.5, 0.95, 10)
numerical, exact = {}, {}
for name, model, curve in (('Morse-Witten', MorseWitten(), analytic.morse_witten_cage),
                           ('Durian', Durian(), analytic.durian_cage)):
  scene = Scene.from_atoms(structures.bubble_pair(2.0), model=model, externals=[HarmonicCage(r0=0.9)])
  # one compiled chunk for the whole sweep: r0 is a traced parameter
  results = scene.equilibrate_batch(r0=r0, force_tol=1e-11)
  numerical[name] = np.array([np.asarray(res.position)[1, 0] for res in results])
  exact[name] = np.array([curve(r).position for r in r0])
  print(f'{name}: largest |r* - analytic| = {np.abs(numerical[name] - exact[name]).max():.1e}')

# %%
fine = np.linspace(0.5, 0.95, 100)
fig, ax = plt.subplots(figsize=(5, 3.5))
ax.plot(fine, [analytic.morse_witten_cage(r).position for r in fine], 'C0-', label='Morse-Witten, analytic')
ax.plot(fine, analytic.durian_cage(fine).position, 'C1-', label='Durian, analytic')
ax.plot(r0, numerical['Morse-Witten'], 'C0o', label='Morse-Witten, foam_md')
ax.plot(r0, numerical['Durian'], 'C1s', label='Durian, foam_md')
ax.set_xlabel(r'cage radius $r_0$ ($R_0$)')
ax.set_ylabel(r'bubble centre $r^*$ ($R_0$)')
ax.legend(fontsize=8)
fig.tight_layout()
