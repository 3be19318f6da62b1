"""foam_md beside published measurements and Surface Evolver results: the
tables and figures of docs/validation.md.

    python scripts/validation.py                 # all: ~5 min on 2 cores (the force run)
    python scripts/validation.py --no-forces     # only what needs no new run (seconds)

1. Shear modulus and osmotic pressure of disordered foams against the gas
   fraction: foam_md's 1000-bubble random foams (docs/mechanics_curves.jsonl,
   scripts/mechanics_curves.py; mean over 3 seeds) beside the empirical fits of
   Mason, Bibette & Weitz (1995), Princen & Kiss (1986) and Princen & Kiss
   (1987). The fits are in units of gamma / R32; foam_md's packings have
   R32 / R0 from their own radii (lognormal, polydispersity 0.1).
2. fcc osmotic pressures against Surface Evolver (Hoehler & Cohen-Addad 2017).
3. Contact-force distribution of a random foam (a new run: --n bubbles at
   liquid fraction 0.25, Durian then Morse-Witten on the same packing) beside
   the form Mueth, Jaeger & Nagel (1998) fitted to granular packings.

Writes docs/validation.json, docs/validation_moduli.png, docs/validation_forces.png
and prints the Markdown tables.
"""
import argparse
import json
from collections import defaultdict
from pathlib import Path

import jax

jax.config.update('jax_enable_x64', True)

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt
import numpy as np

from foam_md import analytic, bubbles, structures
from foam_md.models import Durian, MorseWitten
from foam_md.scene import Scene

DOCS = Path(__file__).resolve().parent.parent / 'docs'
MODELS = ('durian', 'morse_witten')


# -- published fits (phi: the dispersed-phase (gas) volume fraction) -------------

def mason_1995_shear(phi):
  """Mason, Bibette & Weitz, PRL 75, 2051 (1995): G' = 1.6 (sigma/a) phi (phi - phi_c),
  phi_c = 0.635 (their abstract: random close packing of solid spheres),
  monodisperse emulsions (a the droplet radius)."""
  return 1.6 * phi * np.maximum(phi - 0.635, 0.)


def princen_kiss_1986_shear(phi):
  """Princen & Kiss, J. Colloid Interface Sci. 112, 427 (1986):
  G = 0.51 (sigma/R32) phi^(1/3) (phi - 0.712), polydisperse emulsions."""
  return 0.51 * phi ** (1 / 3) * np.maximum(phi - 0.712, 0.)


def princen_kiss_1987_pressure(phi):
  """Princen & Kiss, Langmuir 3, 36 (1987), the fit to their osmotic pressures:
  Pi = 7.3 (sigma/R32) (phi - 0.715)^2 / (1 - phi)^(1/2)."""
  return 7.3 * np.maximum(phi - 0.715, 0.) ** 2 / np.sqrt(1 - phi)


# Surface Evolver fcc osmotic pressures, gamma/R0, at gas fractions 0.79, 0.81,
# 0.83 (Hoehler & Cohen-Addad, Soft Matter 13, 1371 (2017); docs/physics.md)
EVOLVER_FCC = {0.79: 0.07, 0.81: 0.13, 0.83: 0.20}


def mueth_1998(f):
  """Mueth, Jaeger & Nagel, PRE 57, 3164 (1998): P(f) = a (1 - b e^(-f^2)) e^(-beta f),
  f the force over its mean, a = 3.0, b = 0.75, beta = 1.5 (granular beads)."""
  return 3.0 * (1 - 0.75 * np.exp(-f ** 2)) * np.exp(-1.5 * f)


# -- foam_md --------------------------------------------------------------------

def r32(n=1000, seeds=(0, 1, 2)):
  """R32 = <R^3> / <R^2> (R0) of the packings of scripts/mechanics_curves.py."""
  radii = np.concatenate([structures.random_packing(n, 0.2, 0.1, seed=s).arrays['radius'] for s in seeds])
  return float((radii ** 3).sum() / (radii ** 2).sum())


def random_foam_curves():
  """{model: [(gas fraction, mean p, mean G, seeds)]} from docs/mechanics_curves.jsonl."""
  groups = defaultdict(list)
  for line in (DOCS / 'mechanics_curves.jsonl').read_text().splitlines():
    rec = json.loads(line)
    if rec['kind'] == 'random' and rec['valid'] and rec['converged'] and rec.get('moduli'):
      groups[rec['model'], round(rec['target'], 4)].append((rec['pressure'], rec['moduli']['shear']))
  curves = defaultdict(list)
  for (model, liquid), values in sorted(groups.items()):
    p, G = np.mean(values, axis=0)
    curves[model].append((round(1 - liquid, 4), float(p), float(G), len(values)))
  return {m: sorted(c) for m, c in curves.items()}


def fcc_pressures():
  """{gas fraction: (Durian, Morse-Witten)} fcc osmotic pressures (gamma/R0)."""
  out = {}
  for phi in EVOLVER_FCC:
    crystal = structures.fcc_crystal(1 - phi, (2, 2, 2))
    R, radii, box = bubbles.to_arrays(crystal)
    durian = float(np.trace(Scene(R, radii, box, Durian()).stress(R)) / 3)
    out[phi] = (durian, float(analytic.fcc(1 - phi).pressure))
  return out


def contact_forces(n, liquid_fraction=0.25, seed=0):
  """{model: bubble-bubble contact forces (gamma R0)} of one random packing
  relaxed by Durian and then by Morse-Witten from the Durian state."""
  R, radii, box = bubbles.to_arrays(structures.random_packing(n, liquid_fraction, 0.1, seed=seed))
  forces, state = {}, R
  for name, model in (('durian', Durian()), ('morse_witten', MorseWitten())):
    scene = Scene(state, radii, box, model)
    result = scene.equilibrate(max_steps=200_000)
    report = scene.analyse(result.position)
    assert result.converged and report.valid, (name, result.stop_reason, report.validity_reason)
    forces[name] = np.array([c['force'] for c in report.to_json()['contacts']
                             if c.get('j') is not None and c['force'] > 0])
    state = np.asarray(result.position)
  return forces


def main():
  parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
  parser.add_argument('--n', type=int, default=400, help='bubbles of the force-distribution run')
  parser.add_argument('--no-forces', action='store_true',
                      help='skip the force-distribution run (validation.json keeps the last one)')
  args = parser.parse_args()
  data = {'r32': r32(), 'random': random_foam_curves(),
          'fcc': {str(k): v for k, v in fcc_pressures().items()}}
  scale = 1 / data['r32']  # a fit in gamma/R32, in gamma/R0
  print(f"R32 = {data['r32']:.4f} R0\n")
  print('| gas fraction | model | seeds | p foam_md | p Princen & Kiss 1987 | G foam_md '
        '| G Mason et al. 1995 | G Princen & Kiss 1986 |')
  print('|---|---|---|---|---|---|---|---|')
  for model in MODELS:
    for phi, p, G, seeds in data['random'][model]:
      print(f'| {phi:.3f} | {model} | {seeds} | {p:.4f} | {scale * princen_kiss_1987_pressure(phi):.4f} '
            f'| {G:.4f} | {scale * mason_1995_shear(phi):.4f} | {scale * princen_kiss_1986_shear(phi):.4f} |')
  print('\n| gas fraction | Surface Evolver | Morse-Witten | Durian |\n|---|---|---|---|')
  for phi, (durian, mw) in fcc_pressures().items():
    print(f'| {phi:.2f} | {EVOLVER_FCC[phi]:.2f} | {mw:.4f} | {durian:.4f} |')

  fig, axes = plt.subplots(1, 2, figsize=(10, 4))
  fine = np.linspace(0.64, 0.92, 200)
  for model, mark in zip(MODELS, 'os'):
    phi, p, G, _ = np.array(data['random'][model]).T
    axes[0].plot(phi, p, mark, label=f'foam_md {model}, random')
    axes[1].plot(phi, G, mark, label=f'foam_md {model}, random')
  axes[0].plot(fine, scale * princen_kiss_1987_pressure(fine), 'k-', label='Princen & Kiss 1987 (fit)')
  fcc = np.array([(phi, *v) for phi, v in fcc_pressures().items()])
  axes[0].plot(fcc[:, 0], list(EVOLVER_FCC.values()), 'k^', label='Surface Evolver fcc (HCA 2017)')
  axes[0].plot(fcc[:, 0], fcc[:, 2], 'v', color='C0', mfc='none', label='foam_md Morse-Witten fcc')
  axes[0].plot(fcc[:, 0], fcc[:, 1], 'v', color='C1', mfc='none', label='foam_md Durian fcc')
  axes[1].plot(fine, scale * mason_1995_shear(fine), 'k-', label='Mason et al. 1995 (fit)')
  axes[1].plot(fine, scale * princen_kiss_1986_shear(fine), 'k--', label='Princen & Kiss 1986 (fit)')
  for ax, name in zip(axes, (r'osmotic pressure $\Pi$', 'shear modulus $G$')):
    ax.set_xlabel(r'gas (dispersed) volume fraction $\phi$')
    ax.set_ylabel(name + r' ($\gamma/R_0$)')
    ax.legend(fontsize=7)
  fig.tight_layout()
  fig.savefig(DOCS / 'validation_moduli.png', dpi=120)

  if not args.no_forces:
    forces = contact_forces(args.n)
    data['forces'] = {}
    fig, ax = plt.subplots(figsize=(5, 3.6))
    bins = np.linspace(0, 4, 21)
    print('\n| model | contacts | <f> | fraction above 2<f> | tail decay beta (f/<f> in 1..3) |\n|---|---|---|---|---|')
    for model, mark in zip(MODELS, 'os'):
      f = forces[model] / forces[model].mean()
      density, edges = np.histogram(f, bins=bins, density=True)
      middle = 0.5 * (edges[1:] + edges[:-1])
      tail = (middle > 1) & (middle < 3) & (density > 0)
      beta = -np.polyfit(middle[tail], np.log(density[tail]), 1)[0]
      data['forces'][model] = dict(contacts=len(f), mean=float(forces[model].mean()),
                                   above_2=float((f > 2).mean()), beta=float(beta),
                                   density=density.tolist(), bins=bins.tolist())
      print(f'| {model} | {len(f)} | {forces[model].mean():.4f} | {(f > 2).mean():.4f} | {beta:.2f} |')
      ax.semilogy(middle, np.where(density > 0, density, np.nan), mark, label=f'foam_md {model}')
    fine = np.linspace(0, 4, 200)
    ax.semilogy(fine, mueth_1998(fine), 'k-', label='Mueth et al. 1998 (granular, fit)')
    ax.set_xlabel(r'contact force $f/\langle f\rangle$')
    ax.set_ylabel('probability density')
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(DOCS / 'validation_forces.png', dpi=120)
  else:
    data['forces'] = json.loads((DOCS / 'validation.json').read_text())['forces']
  (DOCS / 'validation.json').write_text(json.dumps(data, indent=1) + '\n')


if __name__ == '__main__':
  main()
