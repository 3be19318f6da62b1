"""Publication render of exported foam_md meshes with Blender (Cycles, CPU).

Blender's Python module pins numpy below 2, so it lives in its own
environment, separate from foam_md's:

    python -m venv blender-env && blender-env/bin/pip install bpy
    foam-md export runs/mw_fcc_fixed_cage --out cell.glb
    blender-env/bin/python scripts/blender_render.py cell.glb --out cell_blender.png

(or ``blender --background --python scripts/blender_render.py -- cell.glb --out ...``).
Each bubble of the glTF/GLB file (nodes ``bubble_<i>``) gets a translucent,
glossy soap-film material; the camera frames the whole scene from an oblique
view, lit by a key area light and a soft sun.
"""
import argparse
import math
import sys

import bpy
from mathutils import Vector


def arguments():
  argv = sys.argv[sys.argv.index('--') + 1:] if '--' in sys.argv else sys.argv[1:]
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('mesh', help='scene exported by foam-md export (.glb, .gltf, .obj, .ply)')
  parser.add_argument('--out', required=True, help='picture (.png)')
  parser.add_argument('--samples', type=int, default=64, help='Cycles samples per pixel')
  parser.add_argument('--size', type=int, nargs=2, default=(1200, 900), metavar=('W', 'H'))
  return parser.parse_args(argv)


def import_mesh(path):
  if path.endswith(('.glb', '.gltf')):
    bpy.ops.import_scene.gltf(filepath=path)
  elif path.endswith('.obj'):
    bpy.ops.wm.obj_import(filepath=path)
  elif path.endswith('.ply'):
    bpy.ops.wm.ply_import(filepath=path)
  else:
    raise SystemExit(f'{path}: unknown mesh format')
  return [o for o in bpy.context.scene.objects if o.type == 'MESH']


def soap_film():
  material = bpy.data.materials.new('soap film')
  material.use_nodes = True
  bsdf = material.node_tree.nodes['Principled BSDF']
  values = {'Base Color': (0.75, 0.85, 1.0, 1.0), 'Roughness': 0.05, 'IOR': 1.05,
            'Transmission Weight': 0.9, 'Coat Weight': 0.5, 'Alpha': 0.6}
  for name, value in values.items():
    if name in bsdf.inputs:
      bsdf.inputs[name].default_value = value
  return material


def frame(objects):
  corners = [o.matrix_world @ Vector(c) for o in objects for c in o.bound_box]
  low = Vector([min(c[k] for c in corners) for k in range(3)])
  high = Vector([max(c[k] for c in corners) for k in range(3)])
  return (low + high) / 2, (high - low).length


def main():
  args = arguments()
  bpy.ops.wm.read_factory_settings(use_empty=True)
  objects = import_mesh(args.mesh)
  if not objects:
    raise SystemExit(f'{args.mesh}: no meshes')
  material = soap_film()
  for o in objects:
    o.data.materials.clear()
    o.data.materials.append(material)
    for polygon in o.data.polygons:
      polygon.use_smooth = True
  centre, extent = frame(objects)
  scene = bpy.context.scene

  target = bpy.data.objects.new('target', None)
  target.location = centre
  scene.collection.objects.link(target)
  camera = bpy.data.objects.new('camera', bpy.data.cameras.new('camera'))
  camera.location = centre + Vector((1.0, -1.3, 0.9)).normalized() * extent * 1.6
  camera.constraints.new('TRACK_TO').target = target
  scene.collection.objects.link(camera)
  scene.camera = camera

  key = bpy.data.objects.new('key', bpy.data.lights.new('key', 'AREA'))
  key.data.energy = 300. * extent ** 2
  key.data.size = extent
  key.location = centre + Vector((-1.0, -1.0, 1.5)) * extent
  key.constraints.new('TRACK_TO').target = target
  scene.collection.objects.link(key)
  sun = bpy.data.objects.new('sun', bpy.data.lights.new('sun', 'SUN'))
  sun.data.energy = 2.
  sun.rotation_euler = (math.radians(40), 0., math.radians(30))
  scene.collection.objects.link(sun)

  world = bpy.data.worlds.new('world')
  world.use_nodes = True
  world.node_tree.nodes['Background'].inputs['Color'].default_value = (0.10, 0.12, 0.18, 1.)
  scene.world = world

  scene.render.engine = 'CYCLES'
  scene.cycles.device = 'CPU'
  scene.cycles.samples = args.samples
  scene.render.resolution_x, scene.render.resolution_y = args.size
  scene.render.image_settings.file_format = 'PNG'
  scene.render.filepath = args.out
  bpy.ops.render.render(write_still=True)
  print(f'wrote {args.out}')


if __name__ == '__main__':
  main()
