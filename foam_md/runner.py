"""Run a scene described by a validated config (see :mod:`foam_md.config`).

:func:`run_config` builds the structure and the :class:`~foam_md.scene.Scene`,
equilibrates (once, or once per value of a ``[sweep]``, reusing one
compilation for an ``r0`` sweep), writes the trajectory as it goes and then the
history and ``results.json``, and returns the results dict. Timings of each
phase (structure, compile and run, output) are recorded in ``results.json``.
"""
import time
from pathlib import Path

import numpy as np
import jax.numpy as jnp

from foam_md import outputs, structures
from foam_md.errors import FoamInputError
from foam_md.scene import Gravity, HarmonicCage, Model, Scene
from foam_md.walls import Wall


def build_structure(s: dict, liquid_fraction=None):
  """ASE ``Atoms`` for a ``[structure]`` table."""
  kind = s['kind']
  lf = s['liquid_fraction'] if liquid_fraction is None else liquid_fraction
  radius = s['radii'] if not isinstance(s['radii'], list) else None
  if radius is None and kind not in ('positions', 'pair'):
    raise FoamInputError(f'structure.radii: a list of radii needs kind = "positions", not "{kind}"')
  if kind == 'positions':
    radii = s['radii']
    positions = np.asarray(s['positions'], float)
    if isinstance(radii, list) and len(radii) != len(positions):
      raise FoamInputError(f'structure.radii: {len(radii)} radii for {len(positions)} positions')
    return structures.from_arrays(positions, np.broadcast_to(radii, len(positions)), s['box'])
  if kind in ('fcc_cluster', 'hcp_cluster'):
    build = structures.fcc_cluster if kind == 'fcc_cluster' else structures.hcp_cluster
    if lf is None and s['spacing'] is None:
      lf = structures.DEFAULT_LIQUID_FRACTION
    return build(liquid_fraction=lf, spacing=s['spacing'], radius=radius,
                 shells=s['shells'], n_bubbles=s['n_bubbles'])
  if kind == 'fcc_crystal':
    return structures.fcc_crystal(lf, s['repeat'], radius)
  if kind == 'hcp_crystal':
    return structures.hcp_crystal(lf, s['repeat'], radius)
  if kind == 'random':
    return structures.random_packing(s['n_bubbles'], lf, s['polydispersity'], s['seed'], radius)
  if kind == 'pair':
    return structures.bubble_pair(s['separation'], s['radii'])
  if kind == 'file':
    path = Path(s['path'])
    if not path.is_absolute() and s.get('config_dir'):
      path = Path(s['config_dir']) / path  # relative to the config file
    return structures.read_structure(path, s['index'])
  raise FoamInputError(f'structure.kind: unknown value {kind!r}')


def scene_from_config(cfg: dict, liquid_fraction=None) -> Scene:
  """The :class:`Scene` of a validated config."""
  s = cfg['structure']
  source = cfg.get('source')
  atoms = build_structure({**s, 'config_dir': Path(source).parent if source else None},
                          liquid_fraction)
  positions, radii, box = structures.to_arrays(atoms)
  for entry in s['displace'] or []:
    i = entry[0]
    if not 0 <= i < len(positions):
      raise FoamInputError(f'structure.displace: bubble {i} does not exist ({len(positions)} bubbles)')
    positions[i] += entry[1:]
  m = cfg['model']
  model = Model(m['name'], m['k'], m['alpha'], m['margin'], m['tol'], m['max_iterations'],
                m['force_threshold'], m['step_tol'])
  externals = []
  for e in cfg['external']:
    if e['kind'] == 'harmonic_cage':
      externals.append(HarmonicCage(e['r0'], e['k'], tuple(e['center'])))
    elif e['kind'] == 'wall':
      externals.append(Wall(tuple(e['normal']), e['offset']))
    else:
      externals.append(Gravity(e['bond_number'], tuple(e['up'])))
  fixed = s['fixed']
  if fixed is None and 'fixed' in atoms.arrays:
    fixed = np.asarray(atoms.arrays['fixed'], bool)
  eq = cfg['equilibrate']
  return Scene(positions, radii, box, model, externals, fixed, eq['neighbor_list'], eq['skin'])


def _prerelax(scene, cfg):
  """Relax with Durian springs first where the start is far from any
  Morse-Witten state (random packings overlap deeply; the many-body model has
  no solution there). ``prerelax = "auto"`` does it for random packings."""
  wanted = cfg['equilibrate']['prerelax']
  if wanted == 'auto':
    wanted = cfg['structure']['kind'] == 'random'
  if not wanted or scene.model.name != 'morse_witten':
    return None
  durian = Scene(scene.positions, scene.radii, scene.space.box, Model('durian'),
                 scene.externals, ~scene.free, scene.uses_neighbor_list, scene.skin)
  float64 = jnp.zeros(()).dtype == jnp.float64
  result = durian.equilibrate(force_tol=1e-8 if float64 else 1e-4,
                              max_steps=min(cfg['equilibrate']['max_steps'], 20_000))
  scene.positions = np.asarray(result.position)
  return result


def _equilibrate(scene, cfg, writer, **energy_kwargs):
  eq = cfg['equilibrate']
  chunk, on_chunk = eq['chunk'], None
  if writer is not None:
    # frames are written between chunks
    chunk = cfg['output']['frame_every'] or chunk
    on_chunk = lambda step, R, F, e: writer.write(step, R, F, e)
  return scene.equilibrate(method=eq['method'], force_tol=eq['force_tol'],
                           max_steps=eq['max_steps'], chunk=chunk,
                           dt=eq['dt'], step=eq['step'], on_chunk=on_chunk,
                           **energy_kwargs)


def _point(scene, result, **energy_kwargs):
  report = scene.analyse(result.position, result.neighbor, **energy_kwargs)
  report.update(converged=result.converged, steps=result.steps, max_force=result.max_force,
                stop_reason=result.stop_reason,
                positions=np.asarray(result.position).tolist(),
                neighbor_reallocations=result.reallocations)
  return report


def run_config(cfg: dict, out_dir, overwrite: bool = False, log=print) -> dict:
  """Run a validated config, writing into ``out_dir``; returns the results."""
  out = outputs.prepare_run_dir(out_dir, overwrite)
  timings = {}
  t = time.perf_counter()
  sweep = cfg['sweep']
  parameter = 'r0' if sweep['r0'] is not None else (
      'liquid_fraction' if sweep['liquid_fraction'] is not None else None)
  values = sweep[parameter] if parameter else [None]
  scene = None
  points = []
  writer = None
  batch = None
  for index, value in enumerate(values):
    if scene is None or parameter == 'liquid_fraction':
      scene = scene_from_config(cfg, value if parameter == 'liquid_fraction' else None)
      timings.setdefault('structure', time.perf_counter() - t)
      pre = _prerelax(scene, cfg)
      if pre is not None:
        log(f'pre-relaxed with Durian springs: {pre.steps} steps, max force {pre.max_force:.2e}')
    if cfg['output']['trajectory']:
      if writer is None:
        writer = outputs.TrajectoryWriter(out / 'trajectory.extxyz', scene.to_atoms())
      writer.template = scene.to_atoms()
    kwargs = {'r0': value} if parameter == 'r0' else {}
    t_run = time.perf_counter()
    if sweep['batch'] and batch is None:
      eq = cfg['equilibrate']
      batch = scene.equilibrate_batch(method=eq['method'], force_tol=eq['force_tol'],
                                      max_steps=eq['max_steps'], chunk=eq['chunk'], dt=eq['dt'],
                                      step=eq['step'], r0=np.asarray(values, float))
    if batch is not None:
      result = batch[index]
    else:
      # a sweep logs one frame per point, a single run one per chunk
      result = _equilibrate(scene, cfg, writer if parameter is None else None, **kwargs)
    timings.setdefault('first_run_with_compile', time.perf_counter() - t_run)
    point = _point(scene, result, **kwargs)
    if parameter is not None:
      point[parameter] = value
      if writer is not None:
        writer.write(result.steps, result.position, scene.forces(result.position, **kwargs),
                     result.energy)
    points.append(point)
    log(_summary_line(scene, point, parameter))
  t_out = time.perf_counter()
  outputs.write_history(out / 'history.csv', result.history)
  results = {**scene.describe(), **points[-1]}
  results['method'] = cfg['equilibrate']['method']
  results['config'] = cfg.get('source')
  if parameter is not None:
    results['sweep'] = [{k: p[k] for k in (parameter, 'converged', 'valid', 'steps', 'max_force',
                                           'energy', 'positions', 'pressure', 'validity_reason')}
                        for p in points]
    results['converged'] = all(p['converged'] for p in points)
    results['valid'] = all(p['valid'] for p in points)
    outputs.write_sweep(out / 'sweep.csv', parameter, points)
  timings['total_in_run'] = time.perf_counter() - t
  timings['output'] = time.perf_counter() - t_out
  results['timings'] = timings
  outputs.write_json(out / 'results.json', results)
  return results


def _summary_line(scene, point, parameter):
  head = f'{parameter} = {point[parameter]:.6g}: ' if parameter else ''
  e = point['energy']
  valid = 'valid' if point['valid'] else f'INVALID ({point["validity_reason"]})'
  return (f'{head}{scene.model.name}, {scene.n} bubbles: '
          f'{"converged" if point["converged"] else "NOT converged"} in {point["steps"]} steps, '
          f'max force {point["max_force"]:.3e}, energy {e["total"]:.10g} '
          f'(contacts {e["contacts"]:.6g}, external {e["external"]:.6g}), '
          f'{len(point["contacts"])} contacts, {valid}')
