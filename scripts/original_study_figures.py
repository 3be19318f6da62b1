"""Reproduce the original study's figures with foam_md (PNG files).

- ``durian_two_bubble.png`` (original Fig. 4.3): two bubbles in the harmonic
  cage (k_p = 1, k_D = 1/2), overlap energy and equilibrium position against
  r0, numerical points on the analytic curves r* = (k_p r0 + k_D)/(k_p + k_D)
  and (4/9)(1 - r0)^2.
- ``mw_two_bubble.png``: the same with Morse-Witten, points on the Lambert W
  solution of f(r* - 1) = 2 k_p (r* - r0), f = 4 pi x / W_{-1}(e^{5/6} x / 2) --
  the check the original software failed (its r* came out linear in r0).
- ``fig_4_1_convergence.png`` / ``fig_4_2_convergence.png``: largest net force
  against step for the 13-bubble fcc cell with fixed outer bubbles and in the
  harmonic cage r0 = 1.9 (Morse-Witten, FIRE and the original steepest descent).

Usage: python scripts/original_study_figures.py [--out DIR]   (default figures/)
Prints the largest deviation from the analytic curves.
"""
import argparse
from pathlib import Path

import jax

jax.config.update('jax_enable_x64', True)

import matplotlib  # noqa: E402

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from foam_md import analytic, structures  # noqa: E402
from foam_md.external import HarmonicCage  # noqa: E402
from foam_md.models import Durian, MorseWitten  # noqa: E402
from foam_md.scene import Scene  # noqa: E402

K_P, K_D = 1.0, 0.5
MODELS = {'durian': Durian, 'morse_witten': MorseWitten}


def sweep(model, r0s):
  """Equilibrium half-separation and contact energy for each r0 (one compile)."""
  scene = Scene(structures.bubble_pair(2.0).positions, 1.0, model=MODELS[model](),
                externals=[HarmonicCage(r0=float(r0s[0]), k=K_P)])
  r, energy = [], []
  for r0 in r0s:
    result = scene.equilibrate(force_tol=1e-13, r0=r0)
    assert result.converged
    r.append(float(np.abs(np.asarray(result.position)[:, 0]).mean()))
    energy.append(scene.analyse(result.position, r0=r0).energy['contacts'])
  return np.array(r), np.array(energy)


def two_bubble_figure(model, out):
  r0s = np.linspace(0.5, 1.1, 25)
  r, energy = sweep(model, r0s)
  fine = np.linspace(0.5, 1.1, 400)
  if model == 'durian':
    r_exact = lambda r0: analytic.durian_cage(r0, K_P, K_D).position
    e_exact = lambda r0: analytic.durian_cage(r0, K_P, K_D).energy
    title, label = 'Durian', r'$r^* = (k_p r_0 + k_D)/(k_p + k_D)$'
  else:
    r_exact = np.vectorize(lambda r0: analytic.morse_witten_cage(r0, K_P).position)
    # for r0 >= 1 the bubbles do not touch
    e_exact = np.vectorize(lambda r0: analytic.morse_witten_cage(r0, K_P).energy if r0 < 1 else 0.)
    title, label = 'Morse-Witten', r'$f(r^*-1) = 2k_p(r^*-r_0)$, Lambert $W_{-1}$'
  fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
  a.plot(fine, e_exact(fine), 'k-', label='analytic')
  a.plot(r0s, energy, 'o', color='tab:red', label='foam_md')
  a.set(xlabel=r'$r_0$', ylabel='overlap (contact) energy', title=f'{title}: contact energy')
  a.legend()
  # for r0 >= 1 the bubbles do not touch and any r in [1, r0] is an equilibrium
  touching, fine_touching = r0s < 1, fine[fine < 1]
  b.plot(fine_touching, r_exact(fine_touching), 'k-', label=label)
  b.plot(r0s[touching], r[touching], 'o', color='tab:blue', label='foam_md')
  b.set(xlabel=r'$r_0$', ylabel=r'equilibrium position $r^*$', title=f'{title}: equilibrium position')
  b.legend()
  fig.tight_layout()
  fig.savefig(out, dpi=120)
  plt.close(fig)
  return (np.max(np.abs(r[touching] - r_exact(r0s[touching]))),
          np.max(np.abs(energy - e_exact(r0s))))


def cell_convergence_figure(externals, fixed, title, out):
  atoms = structures.fcc_cluster(0.2)
  R = atoms.positions.copy()
  R[0] += [0.08, 0.05, -0.03]
  scene = Scene(R, 1.0, model=MorseWitten(), externals=externals, fixed=fixed)
  fig, ax = plt.subplots(figsize=(6, 4))
  for method, kw in (('fire', {}), ('descent', {'step': 0.1})):
    result = scene.equilibrate(method=method, max_steps=20000, **kw)
    h = result.history
    ax.semilogy(h.step, np.maximum(h.max_force, 1e-17), label=f'{method}: {result.steps} steps')
    print(f'{title} / {method}: converged={result.converged} in {result.steps} steps, '
          f'centre at {np.asarray(result.position)[0]}')
  ax.axhline(1e-10, color='grey', ls=':', label='tolerance 1e-10')
  ax.set(xlabel='step', ylabel='largest net force on a free bubble', title=title)
  ax.legend()
  fig.tight_layout()
  fig.savefig(out, dpi=120)
  plt.close(fig)


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('--out', default='figures')
  out = Path(parser.parse_args().out)
  out.mkdir(parents=True, exist_ok=True)
  for model in ('durian', 'morse_witten'):
    name = 'durian' if model == 'durian' else 'mw'
    dr, de = two_bubble_figure(model, out / f'{name}_two_bubble.png')
    print(f'{model}: largest |r* - analytic| = {dr:.2e}, |energy - analytic| = {de:.2e}')
  cell_convergence_figure([], 'outer', 'Fig. 4.1: fcc cell, fixed outer bubbles (Morse-Witten)',
                          out / 'fig_4_1_convergence.png')
  cell_convergence_figure([HarmonicCage(r0=1.9)], None,
                          'Fig. 4.2: fcc cell in the harmonic cage r0 = 1.9 (Morse-Witten)',
                          out / 'fig_4_2_convergence.png')
  print(f'wrote figures to {out}/')


if __name__ == '__main__':
  main()
