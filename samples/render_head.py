"""Render a shapespace head GLB headless in Blender (Cycles, CPU), as an artist would first look at it.

Run with a Python that has ``bpy`` (pip ``bpy``; see docs/blender.md):

    python samples/render_head.py head.glb renders/ neutral fitted eyeBlink_L --views front,profile,eyes

Each EXPR is ``neutral`` (every shape key 0), ``fitted`` (the GLB's ``mesh.weights``, which Blender's
glTF importer sets as the shape keys' values: the scan's fitted expression) or a shape key's name (that
key at 1, the others 0). Views: ``front``, ``threequarter`` (35 degrees), ``profile``, ``back``
(150 degrees), ``eyes`` (the left eye close up), ``mouth`` (close up). The cameras and lights are placed
from the head's own eyeballs (their centres and the corneas' direction), so a head in metres or in
millimetres frames the same. ``--face fit.ply`` renders that mesh (the fit's ``-o``, in millimetres in
the scan's frame, as the GLB) in grey clay instead of the head, from the same cameras. Writes
``OUTDIR/<expr>_<view>.png`` (``fitface_<view>.png`` with ``--face``). EEVEE hangs headless on some
machines: Cycles with few samples is the default.
"""
import argparse
import math
import sys
import time

import bpy
from mathutils import Matrix, Vector

VIEWS = ("front", "threequarter", "profile", "back", "eyes", "mouth")


def arguments(argv):
    p = argparse.ArgumentParser(prog="render_head.py", description=__doc__.splitlines()[0])
    p.add_argument("glb")
    p.add_argument("out")
    p.add_argument("exprs", nargs="*", default=["neutral", "eyeBlink_L", "mouthSmile_L"])
    p.add_argument("--views", default="front,threequarter,profile,eyes")
    p.add_argument("--size", type=int, default=320, help="image width and height, pixels")
    p.add_argument("--samples", type=int, default=12, help="Cycles samples per pixel (denoised)")
    p.add_argument("--face", help="render this PLY (mm, the scan's frame) instead of the head")
    a = p.parse_args(argv)
    a.views = a.views.split(",")
    bad = [v for v in a.views if v not in VIEWS]
    if bad:
        p.error(f"unknown view {bad[0]!r}; views: {', '.join(VIEWS)}")
    return a


def centre(o, material=None):
    """Mean of the polygon centres of ``o`` (those of ``material`` only, by name prefix), world space."""
    pts = [o.matrix_world @ p.center for p in o.data.polygons
           if material is None or o.data.materials[p.material_index].name.startswith(material)]
    return sum(pts, Vector()) / len(pts)


def setup_scene(size, samples):
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.max_bounces = 4
    scene.cycles.transparent_max_bounces = 12
    scene.cycles.use_denoising = True
    scene.render.resolution_x = scene.render.resolution_y = size
    world = bpy.data.worlds.new("w")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs[0].default_value = (0.18, 0.19, 0.21, 1)
    world.node_tree.nodes["Background"].inputs[1].default_value = 0.25
    scene.world = world
    transforms = [v.identifier for v in scene.view_settings.bl_rna.properties["view_transform"].enum_items]
    scene.view_settings.view_transform = "AgX" if "AgX" in transforms else "Filmic"
    return scene


def light(scene, name, location, target, energy, size):
    ld = bpy.data.lights.new(name, "AREA")
    ld.energy, ld.size = energy, size
    ob = bpy.data.objects.new(name, ld)
    scene.collection.objects.link(ob)
    ob.location = location
    ob.rotation_euler = (target - location).to_track_quat("-Z", "Y").to_euler()


def load_face(path, objs, scale):
    """Import the PLY ``path`` (mm, glTF's frame before the importer's Y-up turn) as grey clay; hide the head."""
    for o in objs.values():
        o.hide_render = True
    bpy.ops.wm.ply_import(filepath=path)
    face = bpy.context.selected_objects[0]
    face.rotation_euler = (math.pi / 2, 0, 0)          # the glTF importer's Y-up -> Z-up
    face.scale = (0.001 * scale,) * 3                   # mm -> the GLB's units
    clay = bpy.data.materials.new("clay")
    clay.diffuse_color = (0.7, 0.7, 0.7, 1)
    face.data.materials.clear()
    face.data.materials.append(clay)
    for p in face.data.polygons:
        p.use_smooth = True


def pose(objs, fitted, expr):
    for o in objs.values():
        keys = o.data.shape_keys
        for k in keys.key_blocks[1:] if keys is not None else []:
            k.value = fitted[o.name][k.name] if expr == "fitted" else float(k.name == expr)


def main(argv):
    a = arguments(argv)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=a.glb)
    objs = {o.name: o for o in bpy.data.objects if o.type == "MESH"}
    fitted = {o.name: {k.name: k.value for k in o.data.shape_keys.key_blocks[1:]}
              for o in objs.values() if o.data.shape_keys is not None}
    print("fitted weights (face_and_head, > 0.05):",
          {k: round(w, 3) for k, w in fitted.get("face_and_head", {}).items() if w > 0.05}, flush=True)
    le, re_ = centre(objs["eyeball_left"]), centre(objs["eyeball_right"])
    fwd = ((centre(objs["eyeball_left"], "M_Cornea") - le) + (centre(objs["eyeball_right"], "M_Cornea") - re_))
    fwd = fwd.normalized()
    lat = (le - re_).normalized()
    up = fwd.cross(lat).normalized()
    mid = (le + re_) / 2
    scale = (le - re_).length / 0.064                   # scene units per metre (interocular ~64 mm)
    scene = setup_scene(a.size, a.samples)
    for name, d, energy, size in (("key", fwd + 0.8 * lat + 0.6 * up, 12, 0.5),
                                  ("fill", fwd - 1.0 * lat + 0.1 * up, 4, 0.8),
                                  ("rim", -fwd - 0.5 * lat + 0.8 * up, 8, 0.4)):
        light(scene, name, mid + d.normalized() * 0.8 * scale, mid, energy * scale ** 2, size * scale)
    cam_data = bpy.data.cameras.new("cam")
    cam = bpy.data.objects.new("cam", cam_data)
    scene.collection.objects.link(cam)
    scene.camera = cam
    cam_data.clip_start = 0.01 * scale

    def turn(deg):
        return Matrix.Rotation(math.radians(deg), 3, up) @ fwd
    chin = mid - 0.035 * scale * up
    views = {"front": (fwd, chin, 0.75, 85), "threequarter": (turn(35), chin, 0.75, 85),
             "profile": (turn(90), chin - 0.01 * scale * fwd, 0.75, 85),
             "back": (turn(150), chin - 0.08 * scale * fwd, 0.75, 85),
             "eyes": (turn(10), le, 0.12, 100), "mouth": (turn(20), mid - 0.07 * scale * up, 0.16, 100)}
    exprs = a.exprs
    if a.face:
        load_face(a.face, objs, scale)
        exprs = ["fitface"]
    for expr in exprs:
        if not a.face:
            pose(objs, fitted, expr)
        for view in a.views:
            direction, target, dist, lens = views[view]
            cam_data.lens = lens
            cam.location = target + direction.normalized() * dist * scale
            cam.rotation_euler = (target - cam.location).to_track_quat("-Z", "Y").to_euler()
            scene.render.filepath = f"{a.out}/{expr}_{view}.png"
            t = time.time()
            bpy.ops.render.render(write_still=True)
            print(f"{expr}_{view}: {time.time() - t:.1f} s", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
