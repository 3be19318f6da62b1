"""Columnar foams: bubbles in a cylinder, their helical structures and how to name them.

Equal spheres packed in a cylinder of diameter D form columnar structures
(Mughal, Chan, Weaire and Hutzler, PRE 85, 051305, 2012; Winkelmann et al.,
PRE 96, 012610, 2017, for soft spheres under pressure). Their notation is
phyllotactic: unroll the cylinder on which the centres lie onto the plane
``(rho phi, z)``; in a uniform (helical) structure the contacts form a
triangular lattice there with three contact directions, and following the
contacts along one direction traces a family of parallel helices
(parastichies). The numbers of helices of the three families are the indices
``(l, m, n)``, ``l = m + n``. A family's count is the linear density of
bubbles times the axial rise of its contact, ``lambda |dz|`` (the
circumference vector crossed with the contact vector over the area per
bubble). A *line slip* keeps two of the families and loses the contacts of
the third (all or some of them); Winkelmann et al. underline the lost index,
``(3, 2_, 1)``. The planar *zigzag* (all centres in one plane through the
axis) and the straight *chain* (all on the axis) are named as such.

:func:`identify` reads the structure from the contact network of a state
(the pair contacts that carry force) and returns a :class:`ColumnStructure`;
:func:`column_structure` does it for a ``results.json`` dictionary (its
``column_structure`` key). :func:`helix` builds helical columns,
:func:`column_scene` a column periodic along its axis in a box wide enough
across it.
"""
from dataclasses import asdict, dataclass
from typing import Optional, Sequence

import numpy as np

from foam_md.errors import FoamInputError
from foam_md.walls import Cylinder, across

# a bond whose phyllotactic count lambda |dz| is farther than this from an
# integer belongs to no lattice: the column is disordered
COUNT_TOL = 0.3
# angles (rad) within this of 0 or pi are on the axis plane of the bubble
ANGLE_TOL = 0.05


@dataclass(frozen=True)
class ColumnStructure:
  """A column's structure (see the module docstring).

  Attributes:
    kind: 'chain', 'zigzag', 'uniform', 'line_slip' or 'disordered'.
    indices: ``(l, m, n)`` with ``l = m + n`` (uniform and line slips), else None.
    lost: the position (0, 1, 2) in ``indices`` of the family whose contacts a
      line slip lost, else None.
    name: e.g. 'zigzag', '(3,2,1)', '(3,2_,1) line slip', 'disordered'.
    families: per contact family: ``count`` (its helices), ``bonds`` (its
      contacts), ``vector`` (the mean unrolled contact ``[rho dphi, dz]``, R0).
    bubbles: bubbles in the column; density: bubbles per unit length (1/R0).
  """
  kind: str
  indices: Optional[tuple]
  lost: Optional[int]
  name: str
  families: list
  bubbles: int
  density: float

  def to_json(self) -> dict:
    out = asdict(self)
    out['indices'] = None if self.indices is None else list(self.indices)
    return out


def frame(cylinder: Cylinder):
  """``(center [3], axis [3], e1 [3], e2 [3])``: the axis and two unit
  vectors across it (``e1 x e2 = axis``) of a cylinder."""
  axis = np.asarray(cylinder.axis, float)
  e1 = across(axis)
  return np.asarray(cylinder.center, float), axis, e1, np.cross(axis, e1)


def cylindrical(positions, cylinder: Cylinder):
  """``(rho, phi, z)`` ``[n]`` of centres ``[n, 3]`` about a cylinder's axis."""
  center, axis, e1, e2 = frame(cylinder)
  d = np.asarray(positions, float) - center
  x, y = d @ e1, d @ e2
  return np.hypot(x, y), np.arctan2(y, x), d @ axis


def helix(n: int, twist: float, rise: float, rho: float, cylinder: Cylinder,
          starts: int = 1, phase: float = 0.) -> np.ndarray:
  """Centres ``[n, 3]`` of a helical column: ``starts`` helices rotated by
  ``2 pi / starts`` from each other; layer ``k`` (``starts`` bubbles) at
  angle ``phase + k twist`` and height ``k rise`` along the axis, all at
  distance ``rho`` from it."""
  center, axis, e1, e2 = frame(cylinder)
  k = np.arange(n)
  layer, start = k // starts, k % starts
  phi = phase + layer * twist + start * 2. * np.pi / starts
  return (center + rho * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
          + (layer * rise)[:, None] * axis)


def _bonds(rho, phi, z, pairs, period):
  """Unrolled bond vectors ``[b, 2]`` (``rho_mean dphi``, ``dz``), each
  oriented up the axis (or, across it, towards positive ``dphi``)."""
  i, j = np.asarray(pairs, int).reshape(-1, 2).T
  dz = z[j] - z[i]
  if period is not None:
    dz = dz - period * np.round(dz / period)
  dz = np.where(np.abs(dz) < 1e-9, 0., dz)
  dphi = np.angle(np.exp(1j * (phi[j] - phi[i])))
  flip = (dz < 0) | ((dz == 0) & (dphi < 0))
  dz, dphi = np.where(flip, -dz, dz), np.where(flip, -dphi, dphi)
  # straight across the axis: pi and -pi are the same bond
  dphi = np.where((dz == 0) & (np.abs(dphi) > np.pi - 1e-9), np.pi, dphi)
  return np.stack([rho.mean() * dphi, dz], axis=1), dphi


def _chord(vector, rho):
  """The 3D distance of an unrolled bond ``[rho_mean dphi, dz]`` between
  centres at the mean distance from the axis (the lattice's shortest
  vectors are the nearest bubbles in space, not in the unrolled plane)."""
  r = rho.mean()
  return np.hypot(2. * r * np.sin(0.5 * vector[0] / r), vector[1])


# noqa: C901 below: one decision list over the column's classes (bamboo,
# zigzag, helices, line slips), in the order the classification is tried
def identify(positions, pairs, cylinder: Cylinder,  # noqa: C901
             period: Optional[float] = None) -> ColumnStructure:
  """The structure of a column of bubbles in ``cylinder``.

  Args:
    positions: centres ``[n, 3]`` (R0).
    pairs: ``[b, 2]`` the bubble pairs in contact (each once).
    cylinder: the tube (its axis is the column's).
    period: the column's period along the axis (a periodic box's length),
      or None for a finite column (the density is then taken from the
      extent of the centres).
  Returns:
    a :class:`ColumnStructure`.
  """
  positions = np.asarray(positions, float)
  n = len(positions)
  rho, phi, z = cylindrical(positions, cylinder)
  if period is not None:
    density = n / period
  else:
    extent = z.max() - z.min()
    density = (n - 1) / extent if extent > 0 else 0.
  pairs = np.asarray(pairs, int).reshape(-1, 2)

  def result(kind, indices=None, lost=None, name=None, families=()):
    return ColumnStructure(kind, None if indices is None else tuple(int(x) for x in indices),
                           lost, name or kind, list(families), n, float(density))

  if n < 2 or not len(pairs) or density == 0.:
    return result('disordered')
  if np.all(rho < 1e-3 * cylinder.radius):
    return result('chain')
  u, dphi = _bonds(rho, phi, z, pairs, period)
  counts = density * u[:, 1]
  off = np.abs(np.sin(phi - phi[np.argmax(rho)])) * rho
  if np.all(off < ANGLE_TOL * rho.max()):
    return result('zigzag')
  nearest = np.round(counts)
  if np.any(np.abs(counts - nearest) > COUNT_TOL):
    return result('disordered')
  # a family: one count, one side of the axis plane (dphi ~ 0 and ~ pi have none)
  side = np.where((np.abs(dphi) < ANGLE_TOL) | (np.abs(np.abs(dphi) - np.pi) < ANGLE_TOL), 0,
                  np.sign(dphi))
  keys = sorted(set(zip(nearest.astype(int).tolist(), side.astype(int).tolist())))
  families = []
  for count, s in keys:
    member = (nearest == count) & (side == s)
    families.append({'count': count, 'bonds': int(member.sum()),
                     'vector': u[member].mean(axis=0).tolist()})

  def complete(f):
    # a bond straight across the axis (dz = 0, dphi = pi) is its own reverse:
    # such a family has n / 2 bonds; a finite column's ends cut the helices
    # of the others short
    if f['count'] == 0 and abs(abs(f['vector'][0]) - np.pi * rho.mean()) < ANGLE_TOL * rho.mean():
      return 2 * f['bonds'] >= n - (0 if period is not None else 1)
    return f['bonds'] >= (n if period is not None else n - 2 * max(f['count'], 1))

  full = sorted([f for f in families if complete(f)], key=lambda f: _chord(f['vector'], rho))
  partial = [f for f in families if not complete(f)]
  if len(full) >= 3:
    triple = sorted((f['count'] for f in full[:3]), reverse=True)
    if triple[0] == triple[1] + triple[2] and not partial:
      return result('uniform', triple, name='(%d,%d,%d)' % tuple(triple), families=families)
    return result('disordered', families=families)
  if len(full) == 2 and len(partial) <= 1:
    va, vb = (np.asarray(f['vector']) for f in full)
    third = min(va - vb, va + vb, key=lambda v: _chord(v, rho))
    lost_count = int(round(density * abs(third[1])))
    if partial and partial[0]['count'] != lost_count:
      return result('disordered', families=families)
    triple = sorted([full[0]['count'], full[1]['count'], lost_count], reverse=True)
    if triple[0] != triple[1] + triple[2]:
      return result('disordered', families=families)
    lost = len(triple) - 1 - triple[::-1].index(lost_count)
    marked = [f'{c}_' if k == lost else f'{c}' for k, c in enumerate(triple)]
    return result('line_slip', triple, lost, f'({",".join(marked)}) line slip', families)
  return result('disordered', families=families)


def column_structure(results: dict) -> Optional[dict]:
  """:func:`state_structure` of a ``results.json`` dictionary (its
  ``positions``, ``box``, ``walls`` and ``contacts``)."""
  walls = [Cylinder(radius=w['radius'], axis=tuple(w['axis']), center=tuple(w['center']))
           for w in results.get('walls') or [] if w.get('kind') == 'cylinder']
  return state_structure(results['positions'], results.get('box'), walls,
                         results.get('contacts') or [])


def state_structure(positions, box, walls, contacts) -> Optional[dict]:
  """``identify`` of a state, as JSON: bubbles at ``positions`` ``[n, 3]``
  with the ``contacts`` records that carry force between bubbles, in the
  first :class:`~foam_md.walls.Cylinder` of ``walls``, periodic along its
  axis with the length of ``box`` (None: free space) along it; None
  without a cylinder."""
  cylinders = [w for w in walls if isinstance(w, Cylinder)]
  if not cylinders:
    return None
  cylinder = cylinders[0]
  period = None
  if box is not None:
    period = float(np.max(np.abs(np.asarray(box, float) @ np.asarray(cylinder.axis))))
  return identify(positions, contact_pairs(contacts), cylinder, period).to_json()


def column_scene(n: int, ratio: float, period: float, model=None, positions=None,
                 radius: float = 1.0, seed: int = 0, **scene_kwargs):
  """A column of ``n`` bubbles of radius ``radius`` periodic along z with
  ``period``, in a cylinder of diameter ``ratio`` times the bubble diameter
  (``D/d``) along z through the middle of a square box wide enough across it
  (``2 R_c`` plus the model's interaction range, and a margin).

  Args:
    positions: start centres ``[n, 3]`` (default: random in the tube, each
      centre at most ``R_c - radius`` from the axis).
    seed: of the random start.
    scene_kwargs: to :class:`~foam_md.scene.Scene` (``neighbor_list``, ...).
  Returns:
    the :class:`~foam_md.scene.Scene`.
  """
  from foam_md.models import Durian
  from foam_md.scene import Scene
  model = Durian() if model is None else model
  tube, width = column_tube(ratio, model, radius)
  if positions is None:
    positions = random_column(n, tube, period, radius, seed)
  return Scene(positions, radius, box=[width, width, period], model=model, externals=[tube],
               **scene_kwargs)


def column_tube(ratio: float, model, radius: float = 1.0):
  """``(cylinder, box width)`` of :func:`column_scene`: the tube of
  diameter ``ratio`` bubble diameters along z through the middle of a square
  box ``2 R_c + interaction range + 2 radius`` wide."""
  if not ratio >= 1.:
    raise FoamInputError(f'column: D/d = {ratio:g} is narrower than a bubble; it must be >= 1')
  r_c = ratio * radius
  width = 2. * r_c + model.interaction_range([radius]) + 2. * radius
  return Cylinder(radius=r_c, center=(width / 2, width / 2, 0.)), width


def random_column(n: int, tube: Cylinder, period: float, radius: float = 1.0, seed: int = 0):
  """Centres ``[n, 3]`` spread evenly along a z-axis ``tube`` over ``period``,
  each at a uniformly random point of the disc of radius ``R_c - radius``."""
  rng = np.random.default_rng(seed)
  r = (tube.radius - radius) * np.sqrt(rng.uniform(0., 1., n))
  a = rng.uniform(0., 2. * np.pi, n)
  c = np.asarray(tube.center)
  return np.stack([c[0] + r * np.cos(a), c[1] + r * np.sin(a),
                   (np.arange(n) + 0.5) * period / n], axis=1)


def contact_pairs(records: Sequence[dict]) -> list:
  """``[(i, j)]`` of the bubble pairs of ``contacts`` records that carry force."""
  return [(c['i'], c['j']) for c in records if 'j' in c and c['force'] > 0]


def uniform_packing(l: int, m: int, n: int, radius: float = 1.0):
  """The uniform hard-sphere column ``(l, m, n)`` (``l = m + n``, ``m >= n >=
  0``): every sphere touches six others (four for ``n = 0`` plus the two
  across a layer) along the three lattice directions of the unrolled plane.

  With unrolled contact vectors ``v_m, v_n`` (``[rho phi, z]``), ``v_l = v_m
  + v_n``, the circumference is the lattice vector ``n v_m - m v_n = (2 pi
  rho, 0)`` (so the counts ``|C x v| / |v_m x v_n|`` of the three families
  are ``m``, ``n`` and ``l``) and the three contacts have the length ``2 radius``
  in space; five equations in ``v_m, v_n, rho`` (SciPy ``fsolve``).

  Returns:
    ``(D/d, rho, v_m [2], v_n [2])``: the tube diameter over the sphere
    diameter at which the structure is densest, and its lattice.
  """
  from scipy.optimize import fsolve
  if not (l == m + n and m >= n >= 0 and m > 0):
    raise FoamInputError(f'({l},{m},{n}): expected l = m + n with m >= n >= 0')
  d = 2. * radius

  def chord(x, z, rho):
    return np.hypot(2. * rho * np.sin(0.5 * x / rho), z)

  def equations(v):
    xm, zm, xn, zn, rho = v
    return [n * zm - m * zn, n * xm - m * xn - 2. * np.pi * rho,
            chord(xm, zm, rho) - d, chord(xn, zn, rho) - d, chord(xm + xn, zm + zn, rho) - d]

  # guesses: a triangular lattice of spacing d rolled up as the indices say
  angle = np.arctan2(np.sqrt(3.) * m, m + 2. * n)  # of C against v_m in a triangular lattice
  vm = d * np.array([np.cos(angle), np.sin(angle)])
  vn = d * np.array([np.cos(angle - 2. * np.pi / 3.), np.sin(angle - 2. * np.pi / 3.)])
  for scale in (1.05, 0.9, 1.2, 0.8, 1.4):
    for sign in (1., -1.):
      rho0 = sign * scale * max(l, 2) * d / (2. * np.pi)
      root, _, ok, _ = fsolve(equations, [*vm, *vn, rho0], full_output=True, xtol=1e-13)
      xm, zm, xn, zn, rho = root
      # v_m and v_n must be two bonds, not one bond turned once more round
      # the axis (as a (2,1,1) with six contacts would need)
      c = 2. * np.pi * abs(rho)
      distinct = abs((xm - xn + 0.5 * c) % c - 0.5 * c) > 1e-6 or abs(zm - zn) > 1e-6
      if ok == 1 and np.max(np.abs(equations(root))) < 1e-9 and abs(rho) > 1e-6 and distinct:
        # the mirror image (rho < 0) is the other hand of the same column
        flip = np.sign(rho)
        return (1. + abs(rho) / radius, abs(rho), np.array([flip * xm, zm]),
                np.array([flip * xn, zn]))
  raise FoamInputError(f'({l},{m},{n}): no uniform packing found')


def lattice_column(l: int, m: int, n: int, tube: Cylinder, radius: float = 1.0,
                   max_bubbles: int = 24, min_period: float = 0.):
  """A periodic approximant of the uniform column ``(l, m, n)``
  (:func:`uniform_packing`) in a z-axis ``tube``: the lattice sheared a little
  so that a lattice vector ``P`` with at most ``max_bubbles`` bubbles per
  period lies along the axis (the twist closest to commensurate), rolled
  onto the circle at ``R_c - radius`` from the axis, and repeated along the
  axis until the period is at least ``min_period``.

  Returns:
    ``(centres [N, 3], period P_z, shear)``: ``shear`` the change of angle per
    unit length (rad / R0) that made it periodic.
  """
  _, rho, vm, vn = uniform_packing(l, m, n, radius)
  circumference = 2. * np.pi * rho
  area = abs(vm[0] * vn[1] - vm[1] * vn[0])
  best = None
  for a in range(-max_bubbles, max_bubbles + 1):
    for b in range(-max_bubbles, max_bubbles + 1):
      P = a * vm + b * vn
      count = int(round(circumference * abs(P[1]) / area))
      if P[1] <= 1e-9 or not 0 < count <= max_bubbles:
        continue
      miss = P[0] - circumference * np.round(P[0] / circumference)
      score = abs(miss) / P[1]
      if best is None or score < best[0] - 1e-12 or (abs(score - best[0]) < 1e-12 and count < best[2]):
        best = (score, P, count, miss)
  _, P, count, miss = best
  shear = -miss / P[1]
  points = {}
  span = 4 * max_bubbles
  for a in range(-span, span + 1):
    for b in range(-span, span + 1):
      x, z = a * vm + b * vn
      if -1e-9 <= z < P[1] - 1e-9:
        x = (x + shear * z) % circumference
        points.setdefault((round(x, 6) % round(circumference, 6), round(z, 6)), (x, z))
  xz = np.array(sorted(points.values(), key=lambda p: (p[1], p[0])))[:count]
  phi = xz[:, 0] / rho
  center, axis, e1, e2 = frame(tube)
  r = tube.radius - radius
  copies = max(1, int(np.ceil(min_period / P[1])))
  phi, z = np.tile(phi, copies), (xz[:, 1][None] + P[1] * np.arange(copies)[:, None]).ravel()
  R = center + r * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2) + z[:, None] * axis
  return R, float(copies * P[1]), float(shear / rho)


def twisted_zigzag(tube: Cylinder, radius: float = 1.0, max_bubbles: int = 32,
                   min_period: float = 0.):
  """A periodic approximant of the twisted zigzag in a z-axis ``tube`` with
  ``1 + sqrt(3)/2 < D/d < 2``: a single helix at ``R_c - radius`` from the
  axis whose bubbles touch their neighbours ``k +- 1`` and ``k +- 2`` (the
  ``(2,1,1)`` line slip of hard spheres), its twist rounded to ``2 pi q /
  N`` (the ``N <= max_bubbles`` closest) and its rise set so that ``k +- 1``
  still touch; repeated along the axis to at least ``min_period``.

  Returns:
    ``(centres [N, 3], period)``.
  """
  from scipy.optimize import brentq
  rho, d = tube.radius - radius, 2. * radius
  if not (np.sqrt(3.) / 2. * radius < rho < radius):
    raise FoamInputError(f'twisted zigzag: needs 1 + sqrt(3)/2 < D/d < 2, got {1 + rho / radius:.4g}')

  def rise(twist):
    return np.sqrt(max(d * d - 2. * rho * rho * (1. - np.cos(twist)), 0.))

  # k +- 2 touch as well: 2 rho^2 (1 - cos 2 twist) + 4 rise^2 = d^2
  twist = brentq(lambda t: 2. * rho * rho * (1. - np.cos(2. * t)) + 4. * rise(t) ** 2 - d * d,
                 0.5 * np.pi + 1e-9, np.pi - 1e-12)
  count = min(range(2, max_bubbles + 1),
              key=lambda N: abs(twist - 2. * np.pi * round(N * twist / (2. * np.pi)) / N))
  twist = 2. * np.pi * round(count * twist / (2. * np.pi)) / count
  s = rise(twist)
  copies = max(1, int(np.ceil(min_period / (count * s))))
  return helix(count * copies, twist, s, rho, tube), count * copies * s
