"""A scene: bubbles, a model, cages and fields, ready to equilibrate.

:class:`Scene` is the Python API behind ``foam-md run``. It validates the input,
picks free or periodic space, picks all pairs (small systems) or a jax-md
neighbour list (large ones), builds the interaction energy and the external
terms the scene declares (and no others), equilibrates, and analyses the
result: contacts with forces, energies, pressure, validity.

    scene = Scene.from_atoms(structures.fcc_cluster(0.2), model=Model('morse_witten'),
                             fixed='outer')
    result = scene.equilibrate()
    report = scene.analyse(result.position)
"""
import dataclasses
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
from scipy.spatial import cKDTree
import jax
import jax.numpy as jnp

from foam_md import contacts as contacts_lib
from foam_md import durian as durian_lib
from foam_md import external as external_lib
from foam_md import morse_witten as mw_lib
from foam_md import structures
from foam_md.equilibrate import Equilibrator
from foam_md.errors import FoamInputError
from foam_md.neighbors import ListKeeper
from foam_md.space import make_space
from foam_md.walls import Wall, check_inside, wall_arrays

# Above this many bubbles a neighbour list beats all pairs (and keeps the
# Morse-Witten slot table small).
ALL_PAIRS_MAX = 64
# FIRE / overdamped time step: Morse-Witten contacts are 2-7 times stiffer than
# Durian springs (k_D = 1/2) at forces 0.01-0.6, so dt_max = 4 dt = 0.4 lets
# FIRE overshoot into states without a Morse-Witten solution.
DEFAULT_DT = {'durian': 0.1, 'morse_witten': 0.05}


@dataclass(frozen=True)
class Model:
  """Interaction model and its parameters.

  Attributes:
    name: ``'durian'`` or ``'morse_witten'``.
    k, alpha: Durian spring constant and exponent (energy (k/alpha) delta^alpha).
    margin: Morse-Witten candidate margin (gap below margin (R_i + R_j)/2);
      at forces ~0.6 bulging bubbles touch across gaps of ~0.1.
    tol: Morse-Witten residual tolerance (default 1e-12 in float64).
    max_iterations: Morse-Witten Newton iteration bound.
    force_threshold: contacts above this force are reported as outside the
      model's accurate range.
    step_tol: Morse-Witten solve tolerance in a minimiser's steps, relative
      to the largest net force of the last step (0: every step to ``tol``).
  """
  name: str = 'durian'
  k: float = 0.5
  alpha: float = 2.0
  margin: float = 0.2
  tol: Optional[float] = None
  max_iterations: int = 50
  force_threshold: float = 0.5
  step_tol: float = 1e-3

  def __post_init__(self):
    if self.name not in ('durian', 'morse_witten'):
      raise FoamInputError(f"unknown model {self.name!r}; use 'durian' or 'morse_witten'")


@dataclass(frozen=True)
class HarmonicCage:
  """Cage V = k (|r - center| - r0)^2 outside radius r0 (eq. 8, original study)."""
  r0: float = 1.0
  k: float = 1.0
  center: tuple = (0., 0., 0.)


@dataclass(frozen=True)
class Gravity:
  """Buoyancy (4 pi / 3) Bo R^3 along ``up`` on each bubble."""
  bond_number: float = 0.0
  up: tuple = (0., 0., 1.)


def _check_positions(positions, radii):
  """Validated positions ``[n, 3]`` and radii ``[n]``, no two centres coincident."""
  positions, radii = structures.check_bubbles(positions, radii)
  # coincident centres have no contact direction
  pairs = cKDTree(positions).query_pairs(1e-9 * radii.min(), output_type='ndarray')
  if len(pairs):
    i, j = sorted(pairs[0])
    raise FoamInputError(f'bubbles {i} and {j} have the same centre {positions[i].tolist()}')
  return positions, radii


def _free_mask(fixed, positions, radii):
  n = len(positions)
  if fixed is None:
    return np.ones(n, bool)
  if isinstance(fixed, str):
    if fixed != 'outer':
      raise FoamInputError(f'fixed: use "outer" or a list of bubble indices, got {fixed!r}')
    return ~structures.outer_mask(positions, radii)
  fixed = np.asarray(fixed)
  if fixed.dtype == bool:
    if fixed.shape != (n,):
      raise FoamInputError(f'fixed mask has {fixed.size} entries for {n} bubbles')
    return ~fixed
  free = np.ones(n, bool)
  for i in fixed.reshape(-1):
    if not 0 <= int(i) < n:
      raise FoamInputError(f'fixed: bubble {int(i)} does not exist ({n} bubbles)')
    free[int(i)] = False
  return free


class Scene:
  """Bubbles, model, externals; see the module docstring.

  Args:
    positions: ``[n, 3]`` centres (R0). radii: ``[n]`` or a scalar.
    box: None (free space), side lengths ``[3]`` or a cell ``[3, 3]`` (rows).
    model: :class:`Model` (default Durian).
    externals: any of :class:`HarmonicCage`, :class:`Gravity`,
      :class:`~foam_md.walls.Wall` (walls are contacts of the model).
    fixed: None, ``'outer'``, a list of indices, or a bool mask ``[n]``.
    neighbor_list: ``'auto'`` (neighbour list above ``ALL_PAIRS_MAX``
      bubbles), True or False.
    skin: neighbour-list skin (``dr_threshold``).
  """

  def __init__(self, positions, radii=1.0, box=None, model: Optional[Model] = None,
               externals: Sequence = (), fixed=None, neighbor_list='auto', skin: float = 0.2):
    positions, radii = _check_positions(positions, radii)
    self.model = model or Model()
    self.externals = tuple(externals)
    self.walls = [e for e in self.externals if isinstance(e, Wall)]
    for e in self.externals:
      if not isinstance(e, (Wall, HarmonicCage, Gravity)):
        raise FoamInputError(f'unknown external term {e!r}')
    check_inside(positions, radii, self.walls)
    self.space = make_space(box)
    self.free = _free_mask(fixed, positions, radii)
    self.positions, self.radii, self.n = positions, radii, len(positions)
    self.skin = skin
    if neighbor_list == 'auto':
      neighbor_list = self.n > ALL_PAIRS_MAX
    self.uses_neighbor_list = bool(neighbor_list)
    margin = self.model.margin if self.model.name == 'morse_witten' else 0.
    self.cutoff = (2. + margin) * float(radii.max())
    widths = self.space.perpendicular_widths()
    if widths is not None and widths.min() < 2. * self.cutoff:
      raise FoamInputError(
          f'box too small: its narrowest width {widths.min():.4g} is below twice the '
          f'interaction range {self.cutoff:.4g}; repeat the cell')
    self._build()
    self._equilibrators = {}
    self._evaluate_jit = None

  @classmethod
  def from_atoms(cls, atoms, **kwargs):
    """Scene from ASE ``Atoms`` (radii from the per-atom array ``radius``;
    a per-atom bool array ``fixed`` is used unless ``fixed`` is given)."""
    positions, radii, box = structures.to_arrays(atoms)
    if 'fixed' not in kwargs and 'fixed' in atoms.arrays:
      kwargs['fixed'] = np.asarray(atoms.arrays['fixed'], bool)
    return cls(positions, radii, box, **kwargs)

  def to_atoms(self, positions=None):
    return structures.from_arrays(self.positions if positions is None else np.asarray(positions),
                                  self.radii, self.space.box, fixed=~self.free)

  # -- energy ---------------------------------------------------------------

  def _neighbor_kwargs(self):
    sp = self.space
    box = sp.side if sp.periodic else 1.
    cell_list_ok = sp.periodic and sp.orthorhombic and np.diag(sp.box).min() >= 3 * (self.cutoff + self.skin)
    return dict(dr_threshold=self.skin, disable_cell_list=not cell_list_ok,
                capacity_multiplier=1.5), box

  def _build(self):
    m, sp, radii = self.model, self.space, jnp.asarray(self.radii)
    self.neighbor_fn, self._solve = None, None
    if self.uses_neighbor_list:
      kw, box = self._neighbor_kwargs()
      if m.name == 'durian':
        self.neighbor_fn, contact = durian_lib.durian_neighbor_list(
            sp.displacement, box, radii, m.k, m.alpha, self.walls, **kw)
      else:
        self.neighbor_fn, contact, self._solve = mw_lib.morse_witten_neighbor_list(
            sp.displacement, box, radii, self.walls, margin=m.margin, tol=m.tol,
            max_iterations=m.max_iterations, step_tol=m.step_tol, **kw)
    else:
      if m.name == 'durian':
        pair = durian_lib.durian(sp.displacement, radii, m.k, m.alpha, self.walls)
      else:
        pair, solve = mw_lib.morse_witten(sp.displacement, radii, self.walls, margin=m.margin,
                                          tol=m.tol, max_iterations=m.max_iterations,
                                          step_tol=m.step_tol)
        self._solve = lambda R, neighbor=None, **kw: solve(R, **kw)

      def contact(R, neighbor=None, **kwargs):
        return pair(R, **kwargs)
    terms = []
    for e in self.externals:
      if isinstance(e, HarmonicCage):
        terms.append(external_lib.harmonic_cage(sp.displacement, e.center, e.r0, e.k))
      elif isinstance(e, Gravity):
        terms.append(external_lib.gravity(radii, e.bond_number, e.up))
    self.contact_energy = contact
    self.external_energy = external_lib.sum_energies(*terms) if terms else None

    def energy_fn(R, neighbor=None, **kwargs):
      total = contact(R, neighbor, **kwargs)
      if self.external_energy is not None:
        total = total + self.external_energy(R, **kwargs)
      return total
    warm = getattr(contact if self.uses_neighbor_list else pair, 'warm_start', None)
    if warm is not None:
      # the minimisers carry the Morse-Witten contact forces from step to step
      init_state, contact_with_state = warm

      def energy_with_state(R, neighbor, state, **kwargs):
        total, state = contact_with_state(R, neighbor, state, **kwargs)
        if self.external_energy is not None:
          total = total + self.external_energy(R, **kwargs)
        return total, state
      energy_fn.warm_start = (init_state, energy_with_state)
    self.energy_fn = energy_fn
    # lists at new positions keep one structure: evaluations compile once
    self._lists = ListKeeper(self.neighbor_fn) if self.neighbor_fn is not None else None
    self._build_moving()

  def _build_moving(self):
    """Durian with fixed bubbles: the minimiser's energy leaves out the pairs
    of two fixed bubbles (their energy is constant), and gets that constant
    as the traced ``fixed_energy``; the analysis keeps every pair."""
    self._moving = None
    m, sp, radii = self.model, self.space, jnp.asarray(self.radii)
    if m.name != 'durian' or self.free.all():
      return
    if self.uses_neighbor_list:
      kw, box = self._neighbor_kwargs()
      neighbor_fn, contact = durian_lib.durian_neighbor_list(
          sp.displacement, box, radii, m.k, m.alpha, self.walls, fixed=~self.free, **kw)
    else:
      neighbor_fn, pair = None, durian_lib.durian(sp.displacement, radii, m.k, m.alpha,
                                                  self.walls, fixed=~self.free)
      contact = lambda R, neighbor=None, **kwargs: pair(R, **kwargs)

    def energy_fn(R, neighbor=None, fixed_energy=0., **kwargs):
      total = contact(R, neighbor, **kwargs) + fixed_energy
      if self.external_energy is not None:
        total = total + self.external_energy(R, **kwargs)
      return total

    lists = ListKeeper(neighbor_fn) if neighbor_fn is not None else None

    def fixed_energy(R):
      R = jnp.asarray(R)
      moving = contact(R, lists.at(R) if lists else None)
      return float(self.contact_energy(R, self.allocate(R))) - float(moving)
    self._moving = (neighbor_fn, energy_fn, fixed_energy)

  def allocate(self, R=None):
    """A neighbour list for positions ``R`` (None when all pairs are used)."""
    if self.neighbor_fn is None:
      return None
    return self._lists.at(jnp.asarray(self.positions if R is None else R))

  # -- equilibration --------------------------------------------------------

  def equilibrator(self, method='fire', force_tol=None, chunk=500, dt=None, step=None):
    """The compiled :class:`~foam_md.equilibrate.Equilibrator` for these
    settings (cached: repeated runs and sweeps compile once)."""
    key = (method, force_tol, chunk, dt, step)
    if key not in self._equilibrators:
      energy_fn, neighbor_fn = self.energy_fn, self.neighbor_fn
      if self._moving is not None:
        neighbor_fn, energy_fn = self._moving[:2]
      energy = energy_fn
      if neighbor_fn is None:
        energy = lambda R, **kw: energy_fn(R, None, **kw)
        if hasattr(energy_fn, 'warm_start'):
          energy.warm_start = energy_fn.warm_start
      self._equilibrators[key] = Equilibrator(
          energy, self.space.shift, jnp.asarray(self.radii), self.free, method, force_tol,
          chunk, neighbor_fn, dt, step)
    return self._equilibrators[key]

  def _prepare(self, positions, method, force_tol, chunk, dt, step):
    """``(equilibrator, R)`` for a run (``dt`` defaults to ``DEFAULT_DT``)."""
    if dt is None and method in ('fire', 'overdamped'):
      dt = DEFAULT_DT[self.model.name]
    eq = self.equilibrator(method, force_tol, chunk, dt, step)
    return eq, jnp.asarray(self.positions if positions is None else positions)

  def _left_range(self, R, neighbor, energy_kwargs):
    """None, or why the Morse-Witten solve at ``R`` is not valid (the
    minimiser cannot help once the contact equations lost their solution)."""
    sol = self.evaluate(R, neighbor, **energy_kwargs)[3]
    return None if sol.valid else 'left the Morse-Witten range: ' + _validity(
        sol, self.radii, self.model)['validity_reason']

  def equilibrate(self, positions=None, method='fire', force_tol=None, max_steps=100_000,
                  chunk=500, dt=None, step=None, on_chunk=None, progress=None, **energy_kwargs):
    """Run the minimiser from ``positions`` (default: the scene's) and return
    its :class:`~foam_md.equilibrate.Result`. ``dt`` defaults to
    ``DEFAULT_DT[model]``; a Morse-Witten run stops (``stop_reason``) at the
    end of a chunk where the contact solve is no longer valid."""
    eq, R = self._prepare(positions, method, force_tol, chunk, dt, step)
    stop_fn = None
    if self.model.name == 'morse_witten':
      stop_fn = lambda R, neighbor: self._left_range(R, neighbor, energy_kwargs)
    fixed = {} if self._moving is None else {'fixed_energy': self._moving[2](R)}
    result = eq.run(R, max_steps, on_chunk=on_chunk, progress=progress, stop_fn=stop_fn,
                    **fixed, **energy_kwargs)
    # a list without the fixed pairs is no use to the analysis: it allocates a full one
    return result if self._moving is None else dataclasses.replace(result, neighbor=None)

  def equilibrate_batch(self, positions=None, method='fire', force_tol=None,
                        max_steps=100_000, chunk=500, dt=None, step=None, **batched_kwargs):
    """:meth:`equilibrate` once per value of ``[b]`` arrays of traced
    parameters (e.g. ``r0=[0.5, 0.9]``), all points in one vmapped compiled
    chunk (:meth:`~foam_md.equilibrate.Equilibrator.run_batch`; all pairs
    only). Returns one :class:`~foam_md.equilibrate.Result` per point."""
    eq, R = self._prepare(positions, method, force_tol, chunk, dt, step)
    stop_fn = None
    if self.model.name == 'morse_witten':
      stop_fn = lambda R, **kwargs: self._left_range(R, None, kwargs)
    if self._moving is not None:
      b = len(np.atleast_1d(next(iter(batched_kwargs.values()))))
      batched_kwargs['fixed_energy'] = np.full(b, self._moving[2](R))
    return eq.run_batch(R, max_steps, stop_fn=stop_fn, **batched_kwargs)

  # -- analysis -------------------------------------------------------------

  def _evaluate(self, R, neighbor, kwargs):
    """Jitted once per scene: energies, masked forces and the contacts (Durian)
    or the contact solution (Morse-Witten) at positions ``R``."""
    contact_e = self.contact_energy(R, neighbor, **kwargs)
    external_e = self.external_energy(R, **kwargs) if self.external_energy else jnp.zeros(())
    F = -jax.grad(self.energy_fn)(R, neighbor, **kwargs)
    F = jnp.where(jnp.asarray(self.free)[:, None], F, 0.)
    if self.model.name == 'morse_witten':
      detail = self._solve(R, neighbor, **kwargs)
    else:
      detail = self._durian_contacts(R, neighbor)
    return contact_e, external_e, F, detail

  def _durian_contacts(self, R, neighbor):
    i, j = (contacts_lib.neighbor_pairs(neighbor) if neighbor is not None
            else contacts_lib.all_pairs(self.n))
    return contacts_lib.all_contacts(self.space.displacement, R, jnp.asarray(self.radii), i, j,
                                     *wall_arrays(self.walls))

  def evaluate(self, R, neighbor=None, **energy_kwargs):
    """``(contact energy, external energy, forces [n, 3], detail)`` as numpy,
    where detail is the Durian :class:`~foam_md.contacts.Contacts` or the
    Morse-Witten :class:`~foam_md.morse_witten.Solution`."""
    R = jnp.asarray(R)
    if neighbor is None and self.neighbor_fn is not None:
      neighbor = self._lists.at(R)
    if self._evaluate_jit is None:
      self._evaluate_jit = jax.jit(self._evaluate)
    kw = {k: jnp.asarray(v) for k, v in energy_kwargs.items()}
    return jax.tree_util.tree_map(np.asarray, self._evaluate_jit(R, neighbor, kw))

  def forces(self, R, neighbor=None, **energy_kwargs):
    """Net forces ``[n, 3]`` (fixed bubbles' rows zeroed) at positions ``R``."""
    return self.evaluate(R, neighbor, **energy_kwargs)[2]

  def analyse(self, R, neighbor=None, **energy_kwargs) -> dict:
    """Contacts, energies, pressure and validity at positions ``R`` ``[n, 3]``,
    as the plain-Python dict written to ``results.json``."""
    e_contacts, e_external, _, detail = self.evaluate(R, neighbor, **energy_kwargs)
    e_contacts, e_external = float(e_contacts), float(e_external)
    m = self.model
    out = {'valid': True, 'validity_reason': None, 'invalid_bubbles': []}
    if m.name == 'durian':
      con = detail
      keep = con.mask & (con.overlap > 0)
      force = np.asarray(durian_lib.contact_force(con.overlap, m.k, m.alpha))
      x_i = x_j = None
    else:
      sol = detail
      con, force, x_i, x_j = sol.contacts, sol.force, sol.x_i, sol.x_j
      keep = con.mask & (force > 0)
      out.update(_validity(sol, self.radii, m))
      out['bubble_energies'] = sol.bubble_energy.tolist()
      out['solver'] = {'iterations': int(sol.iterations), 'max_residual': float(sol.max_residual)}
    records = []
    for c in np.flatnonzero(keep):
      rec = {'i': int(con.i[c])}
      if con.wall[c] >= 0:
        rec['wall'] = int(con.wall[c])
      else:
        rec['j'] = int(con.j[c])
      rec.update(force=float(force[c]), overlap=float(con.overlap[c]),
                 distance=float(con.distance[c]), direction=con.direction[c].tolist())
      if x_i is not None:
        rec['x_i'] = float(x_i[c])
        if con.wall[c] < 0:
          rec['x_j'] = float(x_j[c])
      records.append(rec)
    out['contacts'] = records
    out['outside_accurate_range'] = [n for n, r in enumerate(records) if r['force'] > m.force_threshold]
    out['energy'] = {'total': e_contacts + e_external, 'contacts': e_contacts, 'external': e_external}
    if self.space.periodic:
      V = self.space.volume
      pair = (con.wall < 0) & keep
      out['pressure'] = float(np.sum(force[pair] * con.distance[pair]) / (3. * V))
      out['liquid_fraction'] = float(structures.liquid_fraction(self.radii, self.space.box))
    else:
      out['pressure'] = None
      out['liquid_fraction'] = None
    return out

  def describe(self) -> dict:
    """Static description of the scene for ``results.json``."""
    ext = []
    for e in self.externals:
      kind = {Wall: 'wall', HarmonicCage: 'harmonic_cage', Gravity: 'gravity'}[type(e)]
      ext.append({'kind': kind, **{k: (list(v) if isinstance(v, tuple) else v)
                                   for k, v in e.__dict__.items()}})
    return {
        'model': self.model.name,
        'model_parameters': dict(self.model.__dict__),
        'n_bubbles': self.n,
        'radii': self.radii.tolist(),
        'box': None if self.space.box is None else self.space.box.tolist(),
        'fixed': (~self.free).tolist(),
        'walls': [{'normal': list(w.normal), 'offset': w.offset} for w in self.walls],
        'externals': ext,
        'neighbor_list': self.uses_neighbor_list,
    }


def _validity(sol, radii, model) -> dict:
  """``valid``, a one-line ``validity_reason`` and the ``invalid_bubbles``."""
  if sol.valid:
    return {'valid': True, 'validity_reason': None, 'invalid_bubbles': []}
  reasons = []
  if not sol.converged:
    reasons.append(f'contact solve did not converge in {int(sol.iterations)} iterations '
                   f'(residual {float(sol.max_residual):.2e})')
  if sol.at_limit:
    reasons.append('compressed past the Morse-Witten limit: a contact force reached the '
                   'convexity bound 8 pi R exp(-11/6)')
  if sol.negative_curvature:
    reasons.append('the contact equations lost their convexity (no physical solution)')
  if sol.overflow:
    reasons.append('more candidate contacts on a bubble than the slots allow')
  if sol.edge_force:
    reasons.append('a contact at the edge of the candidate margin carries force; raise model.margin')
  con = sol.contacts
  pair = con.wall < 0
  r_min = np.where(pair, np.minimum(radii[con.i], radii[np.where(pair, con.j, 0)]), radii[con.i])
  tol = model.tol or (1e-12 if sol.force.dtype == np.float64 else 1e-5)
  bad = con.mask & ((np.abs(sol.residual) > tol)
                    | (sol.force >= mw_lib.CONVEXITY_LIMIT * r_min * (1. - 1e-5)))
  if not bad.any():
    bad = con.mask & (sol.force > 0)
  bubbles = set(con.i[bad].tolist()) | set(con.j[bad & pair].tolist())
  return {'valid': False, 'validity_reason': '; '.join(reasons),
          'invalid_bubbles': sorted(int(b) for b in bubbles)}
