"""Local structure of a foam: Steinhardt order per bubble (freud) and the contact network.

Neighbours are those of the Voronoi tessellation of the bubble centres
(``freud.locality.Voronoi``), each weighted by the area of the face the two
cells share: the Minkowski structure metrics q'_l of Mickel et al. (J. Chem.
Phys. 138, 044501, 2013). They need no cut-off (a fixed ``r_max`` suits no
polydisperse foam), change continuously with the positions (a face that
appears starts with zero area) and exist where bubbles do not touch (a
crystal above its critical liquid fraction has no contacts at all). freud
has no radical (Laguerre) tessellation: the plain one used instead ignores
the radii, which places the faces between unequal bubbles off their contact
planes. The ``q_lm`` are then averaged over each bubble and its neighbours (Lechner & Dellago, J. Chem. Phys. 129, 114707, 2008: the second
shell enters), which separates order from disorder by far: relaxed random
packings have q6 0.1 to 0.22, ideal crystals 0.48 to 0.58 (``reference_order``)
and crystals with their centres displaced by 5 % of the spacing stay above
0.43. All four parameters q4, q6, w4, w6 (w normalised) are of this kind;
freud computes them in float32 (to about 1e-7).

Classes: ``disordered`` where q6 < ``Q6_ORDERED``; otherwise the lattice
(fcc, hcp or bcc) whose reference ``(q4, w4, w6)`` lies nearest, each
coordinate counted in units of the span of the three references along it (w6
tells fcc, w6 < 0, from bcc, w6 > 0, whose q4 and q6 nearly agree; q4 and w4
tell hcp), or ``disordered`` when even the nearest is farther than
``MATCH_MAX``. The references are the same measure on ideal lattices built
with ASE. In free space freud's periodic box is made three times the
cluster's span, and a bubble whose Voronoi cell is unbounded (it has a
neighbour farther than the span: an image across the box) or has such a
neighbour is ``surface``: its neighbourhood is partly empty space, so it gets
no order parameters and no class.

Coordination: the number of force-carrying bubble-bubble contacts of each
bubble (the ``contacts`` of :mod:`foam_md.analysis`; wall contacts are not
counted).
"""
import functools

import freud
import numpy as np
from ase.build import bulk

from foam_md.cell import Cell

CLASSES = ('fcc', 'hcp', 'bcc', 'disordered', 'surface')
LATTICES = CLASSES[:3]
# the order parameters, in the order of the columns of `steinhardt`
PARAMETERS = ('q4', 'q6', 'w4', 'w6')
# between relaxed random packings (q6 <= 0.22) and the ideal crystals (>= 0.48)
Q6_ORDERED = 0.35
# about half the distance between the fcc and bcc references, the closest pair
MATCH_MAX = 0.5


def _freud_system(positions, box):
  """``(freud box, points [n, 3], span)``: periodic cells in HOOMD's form;
  free space in a cube three times the centres' span (0 for a periodic box)."""
  positions = np.asarray(positions, dtype=np.float64)
  if box is not None:
    box6, inside, _, _, _ = Cell(box).in_hoomd_box(positions)
    return freud.box.Box.from_box(box6), inside, 0.
  lo, hi = positions.min(axis=0), positions.max(axis=0)
  span = float(np.linalg.norm(hi - lo))
  return freud.box.Box.cube(3. * span + 1.), positions - 0.5 * (lo + hi), span


def steinhardt(positions, box=None):
  """Averaged Minkowski structure metrics of each bubble.

  Args:
    positions: ``[n, 3]`` centres (R0).
    box: None (free space) or the periodic cell ``[3, 3]`` (rows the lattice
      vectors, any orientation).

  Returns:
    ``(order [n, 4], surface [n] bool)``: the columns of ``order`` are q4,
    q6, w4, w6 (``PARAMETERS``); rows of surface bubbles (free space only,
    see the module docstring) are NaN.
  """
  fbox, points, span = _freud_system(positions, box)
  voronoi = freud.locality.Voronoi()
  voronoi.compute((fbox, points))
  nlist = voronoi.nlist
  st = freud.order.Steinhardt([4, 6], average=True, wl=True, weighted=True, wl_normalize=True)
  st.compute((fbox, points), neighbors=nlist)
  # with wl, particle_order holds w4, w6 and ql the (averaged) q4, q6
  order = np.concatenate([np.reshape(st.ql, (-1, 2)), np.reshape(st.particle_order, (-1, 2))],
                         axis=1).astype(np.float64)
  surface = np.zeros(len(points), bool)
  if box is None:
    i, j = nlist.query_point_indices, nlist.point_indices
    unbounded = np.zeros(len(points), bool)
    unbounded[i[nlist.distances > span]] = True
    surface[i[unbounded[j]]] = True
    surface |= unbounded
    order[surface] = np.nan
  return order, surface


@functools.cache
def reference_order() -> dict:
  """``{'fcc' | 'hcp' | 'bcc': [4]}``: q4, q6, w4, w6 of :func:`steinhardt`
  on ideal lattices built with ASE (every site alike, so any site's)."""
  lattices = {'fcc': bulk('X', 'fcc', a=2 * np.sqrt(2), cubic=True).repeat(3),
              'hcp': bulk('X', 'hcp', a=2.).repeat((4, 4, 3)),
              'bcc': bulk('X', 'bcc', a=4 / np.sqrt(3), cubic=True).repeat(3)}
  return {name: steinhardt(atoms.positions, atoms.cell.array)[0].mean(axis=0)
          for name, atoms in lattices.items()}


def classify(order, surface) -> np.ndarray:
  """Class names ``[n]`` (``CLASSES``) of bubbles with :func:`steinhardt`'s
  ``order [n, 4]`` and ``surface [n]`` (see the module docstring)."""
  references = np.stack([reference_order()[name] for name in LATTICES])
  # q4, w4, w6, each in units of the references' span
  pick = [PARAMETERS.index(p) for p in ('q4', 'w4', 'w6')]
  scale = np.ptp(references[:, pick], axis=0)
  distance = np.linalg.norm((order[:, None, pick] - references[None, :, pick]) / scale, axis=-1)
  nearest = np.argmin(np.where(np.isnan(distance), np.inf, distance), axis=1)
  classes = np.array(LATTICES, dtype=object)[nearest]
  ordered = (order[:, PARAMETERS.index('q6')] >= Q6_ORDERED) & \
      (distance[np.arange(len(order)), nearest] <= MATCH_MAX)
  classes[~ordered] = 'disordered'
  classes[surface] = 'surface'
  return classes.astype(str)


def coordination(contacts, n: int) -> np.ndarray:
  """Bubble-bubble contacts ``[n]`` (int) of each bubble, from contact
  records with ``i`` and ``j`` (records with ``wall`` are not counted)."""
  z = np.zeros(n, dtype=int)
  for c in contacts:
    if 'j' in c:
      z[c['i']] += 1
      z[c['j']] += 1
  return z


def structure_order(positions, box, contacts) -> dict:
  """The ``structure_order`` entry of ``results.json`` for bubbles at
  ``positions`` ``[n, 3]`` in ``box`` (None or ``[3, 3]``) with the state's
  ``contacts`` records.

  Returns:
    ``{'q4', 'q6', 'w4', 'w6'}``: per bubble ``[n]`` (None for surface
    bubbles); ``class``: per bubble, one of ``CLASSES``; ``counts``: bubbles
    per class; ``mean_q4``, ``mean_q6``: over the bubbles with a class other
    than surface (None if none); ``coordination`` ``[n]`` and
    ``mean_coordination`` (over all bubbles).
  """
  positions = np.asarray(positions, dtype=np.float64)
  order, surface = steinhardt(positions, box)
  classes = classify(order, surface)
  z = coordination(contacts, len(positions))
  inner = ~surface
  out = {name: [None if np.isnan(v) else float(v) for v in order[:, k]]
         for k, name in enumerate(PARAMETERS)}
  out.update({
      'class': classes.tolist(),
      'counts': {name: int(np.sum(classes == name)) for name in CLASSES},
      'mean_q4': float(order[inner, 0].mean()) if inner.any() else None,
      'mean_q6': float(order[inner, 1].mean()) if inner.any() else None,
      'coordination': z.tolist(),
      'mean_coordination': float(z.mean()) if len(z) else None,
  })
  return out
