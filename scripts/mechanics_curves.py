"""The classic curves of foam mechanics (issue 10, item 6), both models.

1. Random polydisperse foams (``--n`` bubbles, polydispersity 0.1, seeds
   ``--seeds``), each liquid fraction an independent quench from the same
   random fractional positions (``structures.random_packing``): Durian relaxes
   from the random start, Morse-Witten from the Durian state (the same
   packing; only where it is valid). Osmotic pressure, shear modulus and
   contact number against the distance from jamming, the jamming point from
   the Durian pressure (``p`` linear in ``phi_gas - phi_c``, O'Hern et al.
   2003), power laws fitted next to O'Hern's exponents (p ~ dphi, G ~
   dphi^1/2, Z - 6 ~ dphi^1/2).
2. fcc crystals: C11, C12, C44 against liquid fraction, both models.

Each state is appended to ``--out`` (JSON lines) as soon as it is done, so a
run cut short still plots; ``--plot`` only draws the figures and the fit
table from that file (``docs/mechanics_*.png``, the table on stdout).

    python scripts/mechanics_curves.py --quick          # 200 bubbles, 1 seed, 4 points
    python scripts/mechanics_curves.py                  # 1000 bubbles, 3 seeds
    python scripts/mechanics_curves.py --plot           # figures from --out
"""
import argparse
import json
import time
from pathlib import Path

import numpy as np
import jax

jax.config.update('jax_enable_x64', True)

from foam_md import bubbles, mechanics, structures
from foam_md.errors import FoamInputError
from foam_md.models import Durian, MorseWitten
from foam_md.scene import Scene

ROOT = Path(__file__).resolve().parents[1]
# liquid fractions of the random foams, wet (near jamming, ~0.36) to dry;
# Morse-Witten only from MW_DRIEST up (its random packings lose their
# solution near 0.175, docs/physics.md)
RANDOM_FRACTIONS = (0.35, 0.345, 0.34, 0.33, 0.31, 0.28, 0.25, 0.20, 0.15, 0.10)
QUICK_FRACTIONS = (0.34, 0.30, 0.25, 0.20)
MW_DRIEST = 0.2
# fcc: touching at 1 - pi / sqrt(18) = 0.2595; Morse-Witten to its limit 0.151
FCC_FRACTIONS = (0.255, 0.24, 0.22, 0.2, 0.18, 0.16, 0.155, 0.1, 0.05)
MW_FCC_DRIEST = 0.155
# states with a pressure below this (gamma / R0) count as unjammed in the fits
JAMMED_PRESSURE = 1e-6
# fits of the Durian pressure near jamming use states with dphi below this
LINEAR_RANGE = 0.04


def log(*args):
  print(time.strftime('%H:%M:%S'), *args, flush=True)


def measure(scene, result, **extra) -> dict:
  """The record of one relaxed state."""
  a = scene.analyse(result.position, result.neighbor)
  rec = dict(extra, n=scene.n, converged=bool(result.converged), steps=int(result.steps),
             max_force=float(result.max_force), valid=a.valid, reason=a.validity_reason,
             pressure=a.pressure, liquid_fraction=a.liquid_fraction, Z=a.contact_number,
             rattlers=len(a.rattlers))
  if result.converged and a.valid:
    try:
      start = time.perf_counter()
      m = mechanics.moduli(scene, result.position, result.neighbor)
      rec.update(moduli=m.to_json(), moduli_seconds=time.perf_counter() - start)
      rec['moduli'].pop('rattlers')
    except FoamInputError as error:
      rec['moduli_error'] = str(error)
  return rec


def durian_states(n, seed, fractions, out) -> dict:
  """Durian quenches of one seed; ``{liquid fraction: (relaxed positions,
  radii, box)}``."""
  relaxed = {}
  for phi in fractions:
    R, radii, box = bubbles.to_arrays(structures.random_packing(n, phi, 0.1, seed=seed))
    scene = Scene(R, radii, box, Durian())
    start = time.perf_counter()
    result = scene.equilibrate(max_steps=200_000)
    write(out, measure(scene, result, kind='random', model='durian', seed=seed, target=phi,
                       seconds=time.perf_counter() - start))
    if result.converged:
      relaxed[phi] = np.asarray(result.position), radii, box
  return relaxed


def morse_witten_states(seed, relaxed, out):
  """Morse-Witten from the Durian states of one seed (its valid fractions)."""
  for phi, (R, radii, box) in relaxed.items():
    if phi < MW_DRIEST - 1e-9:
      continue
    scene = Scene(R, radii, box, MorseWitten())
    start = time.perf_counter()
    result = scene.equilibrate(max_steps=100_000)
    write(out, measure(scene, result, kind='random', model='morse_witten', seed=seed, target=phi,
                       seconds=time.perf_counter() - start))


def random_states(n, seeds, fractions, out, models):
  """Both models on the first seed, then Durian on the others, then
  Morse-Witten on them (the costly part last: a run cut short still has
  complete Durian curves). ``models``: Durian alone, or both."""
  mw = 'morse_witten' in models
  relaxed = {seed: durian_states(n, seed, fractions, out) for seed in seeds[:1]}
  if mw:
    morse_witten_states(seeds[0], relaxed[seeds[0]], out)
  for seed in seeds[1:]:
    relaxed[seed] = durian_states(n, seed, fractions, out)
  for seed in seeds[1:] if mw else ():
    morse_witten_states(seed, relaxed[seed], out)


def fcc_states(fractions, out):
  for phi in fractions:
    for name, model in (('durian', Durian()), ('morse_witten', MorseWitten())):
      if name == 'morse_witten' and phi < MW_FCC_DRIEST - 1e-9:
        continue
      R, radii, box = bubbles.to_arrays(structures.fcc_crystal(phi, (2, 2, 2)))
      scene = Scene(R, radii, box, model)
      # every bubble is a centre of symmetry: the lattice is relaxed as built
      result = scene.equilibrate(max_steps=1000)
      write(out, measure(scene, result, kind='fcc', model=name, target=phi))


def write(out, rec):
  with open(out, 'a') as f:
    f.write(json.dumps(rec) + '\n')
  m = rec.get('moduli', {})
  log(f"{rec['kind']} {rec['model']} seed {rec.get('seed', '-')} phi {rec['target']}: "
      f"valid {rec['valid']} steps {rec['steps']} p {rec['pressure']:.4g} Z {rec['Z']:.3f} "
      f"B {m.get('bulk', float('nan')):.4g} G {m.get('shear', float('nan')):.4g} "
      f"{rec.get('moduli_error', '')}")


# -- figures and fits -----------------------------------------------------------

def power_law(x, y):
  """``(exponent, prefactor)`` of a least-squares line in log-log."""
  slope, icpt = np.polyfit(np.log(x), np.log(y), 1)
  return float(slope), float(np.exp(icpt))


def jamming_point(recs):
  """phi_gas at p = 0 of a line through the Durian pressures nearest jamming
  (all seeds), and the states it used."""
  pts = sorted((1 - r['liquid_fraction'], r['pressure']) for r in recs
               if r['pressure'] > JAMMED_PRESSURE)
  phi, p = np.array(pts).T
  near = phi < phi.min() + LINEAR_RANGE
  slope, icpt = np.polyfit(phi[near], p[near], 1)
  return float(-icpt / slope), int(near.sum())


def plot(out, docs):
  import matplotlib
  matplotlib.use('Agg')
  import matplotlib.pyplot as plt
  with open(out) as f:
    recs = [json.loads(line) for line in f]
  rnd = [r for r in recs if r['kind'] == 'random' and r['valid'] and r['converged']]
  durian = [r for r in rnd if r['model'] == 'durian']
  rows = []
  if durian:
    phi_c, used = jamming_point(durian)
    print(f'jamming point (Durian pressure, {used} states): phi_gas_c = {phi_c:.4f}, '
          f'liquid fraction {1 - phi_c:.4f}; n = {sorted({r["n"] for r in durian})}, seeds '
          f'{sorted({r["seed"] for r in durian})}')
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    for name, marker in (('durian', 'o'), ('morse_witten', 's')):
      sel = [r for r in rnd if r['model'] == name and r['pressure'] > JAMMED_PRESSURE
             and 1 - r['liquid_fraction'] > phi_c]
      if not sel:
        continue
      dphi = np.array([1 - r['liquid_fraction'] - phi_c for r in sel])
      p = np.array([r['pressure'] for r in sel])
      Z = np.array([r['Z'] for r in sel])
      with_G = [(d, r['moduli']['shear']) for d, r in zip(dphi, sel)
                if 'moduli' in r and r['moduli']['shear'] > 0]
      axes[0].loglog(dphi, p, marker, label=name, alpha=0.7)
      axes[2].loglog(dphi, np.maximum(Z - 6, 1e-3), marker, label=name, alpha=0.7)
      fits = {'p': (dphi, p)}
      if with_G:
        dG, G = np.array(with_G).T
        axes[1].loglog(dG, G, marker, label=name, alpha=0.7)
        fits['G'] = (dG, G)
      if np.all(Z > 6):
        fits['Z - 6'] = (dphi, Z - 6)
      # over every jammed state, and over those near jamming (dphi below
      # LINEAR_RANGE), where the asymptotic laws hold; a power law needs a few
      # points (a short run has one or two)
      for span, limit in (('all', np.inf), (f'dphi < {LINEAR_RANGE}', LINEAR_RANGE)):
        for key, (x, y) in fits.items():
          near = x < limit
          if near.sum() >= 3:
            rows.append((name, key, span, *power_law(x[near], y[near]), int(near.sum())))
    for ax, label, ohern in zip(axes, ('osmotic pressure p (gamma/R0)', 'shear modulus G (gamma/R0)',
                                       'Z - 6'), (1., 0.5, 0.5)):
      # the guide passes through the first series' geometric centre
      x0, y0 = (np.exp(np.mean(np.log(np.asarray(v)))) for v in ax.lines[0].get_data())
      x = np.geomspace(1e-3, 0.3, 10)
      ax.loglog(x, y0 * (x / x0) ** ohern, 'k:', label=f'slope {ohern} (O\'Hern 2003)')
      ax.set_xlabel('phi_gas - phi_c')
      ax.set_ylabel(label)
      ax.legend(fontsize=8)
    fig.suptitle(f'random polydisperse foams (polydispersity 0.1), phi_c = {phi_c:.4f}')
    fig.tight_layout()
    fig.savefig(docs / 'mechanics_jamming.png', dpi=120)
    print('| model | quantity | states fitted | fitted exponent | prefactor | states | O\'Hern 2003 |')
    print('|---|---|---|---|---|---|---|')
    for name, key, span, expo, pre, count in rows:
      print(f'| {name} | {key} | {span} | {expo:.3f} | {pre:.3g} | {count} | '
            f'{ {"p": 1.0, "G": 0.5, "Z - 6": 0.5}[key] } |')
  fcc = [r for r in recs if r['kind'] == 'fcc' and 'moduli' in r]
  if fcc:
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for name, style in (('durian', '-'), ('morse_witten', '--')):
      sel = sorted((r for r in fcc if r['model'] == name), key=lambda r: r['liquid_fraction'])
      if not sel:
        continue
      phi = [r['liquid_fraction'] for r in sel]
      V = [np.array(r['moduli']['voigt']) for r in sel]
      for (a, b), label, color in (((0, 0), 'C11', 'C0'), ((0, 1), 'C12', 'C1'),
                                   ((3, 3), 'C44', 'C2')):
        ax.plot(phi, [v[a, b] for v in V], style, color=color, marker='.',
                label=f'{label} {name}')
    ax.set_xlabel('liquid fraction')
    ax.set_ylabel('modulus (gamma / R0)')
    ax.set_yscale('log')
    ax.set_title('fcc crystal, cubic axes (solid: Durian, dashed: Morse-Witten)')
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(docs / 'mechanics_fcc.png', dpi=120)
    print('| model | liquid fraction | C11 | C12 | C44 | B | G |')
    print('|---|---|---|---|---|---|---|')
    for r in sorted(fcc, key=lambda r: (r['model'], -r['liquid_fraction'])):
      v = np.array(r['moduli']['voigt'])
      print(f"| {r['model']} | {r['liquid_fraction']:.3f} | {v[0, 0]:.4g} | {v[0, 1]:.4g} | "
            f"{v[3, 3]:.4g} | {r['moduli']['bulk']:.4g} | {r['moduli']['shear']:.4g} |")


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('--quick', action='store_true', help='200 bubbles, 1 seed, 4 points')
  parser.add_argument('--n', type=int, default=1000)
  parser.add_argument('--seeds', default='0,1,2')
  parser.add_argument('--out', default='/tmp/mechanics_curves.jsonl')
  parser.add_argument('--docs', default=str(ROOT / 'docs'))
  parser.add_argument('--plot', action='store_true', help='only the figures, from --out')
  parser.add_argument('--skip-fcc', action='store_true')
  parser.add_argument('--models', default='durian,morse_witten',
                      help='durian, or durian,morse_witten (random foams)')
  args = parser.parse_args()
  docs = Path(args.docs)
  if not args.plot:
    if args.quick:
      n, seeds, fractions, fcc = 200, [0], QUICK_FRACTIONS, (0.25, 0.2, 0.155)
    else:
      n, seeds, fractions, fcc = args.n, [int(s) for s in args.seeds.split(',')], \
          RANDOM_FRACTIONS, FCC_FRACTIONS
    log(f'start: n {n}, seeds {seeds}, out {args.out}')
    if not args.skip_fcc:
      fcc_states(fcc, args.out)
    random_states(n, seeds, fractions, args.out, args.models.split(','))
    log('done')
  plot(args.out, docs)


if __name__ == '__main__':
  main()
