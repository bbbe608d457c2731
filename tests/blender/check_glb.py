"""Blender's own glTF importer on a head GLB of the core: its objects, shading, shape keys, size, materials.

Usage (in a bpy interpreter): python check_glb.py HEAD.glb OUT.json
No add-on is registered, so the process exits by itself.
"""
import json
import sys
import traceback

import bpy

facts = {}
try:
    for o in list(bpy.data.objects):
        bpy.data.objects.remove(o)
    bpy.ops.import_scene.gltf(filepath=sys.argv[1])
    meshes = [o for o in bpy.data.objects if o.type == "MESH"]
    facts["objects"] = sorted(o.name for o in meshes)
    lo, hi = [1e9] * 3, [-1e9] * 3
    per = {}
    for o in meshes:
        me = o.data
        for corner in o.bound_box:
            w = o.matrix_world @ __import__("mathutils").Vector(corner)
            lo = [min(a, b) for a, b in zip(lo, w)]
            hi = [max(a, b) for a, b in zip(hi, w)]
        keys = me.shape_keys.key_blocks if me.shape_keys else []
        per[o.name] = {
            "polygons": len(me.polygons),
            "smooth": sum(p.use_smooth for p in me.polygons),
            "shape_keys": [k.name for k in keys],
            "key_values": {k.name: round(k.value, 4) for k in keys if k.value},
            "materials": [m.name for m in me.materials if m],
        }
    facts["meshes"] = per
    facts["extent"] = [b - a for a, b in zip(lo, hi)]
    mats = {}
    for m in bpy.data.materials:
        mats[m.name] = {"render_method": getattr(m, "surface_render_method", None),
                        "blend_method": getattr(m, "blend_method", None),
                        "backface_culling": m.use_backface_culling}
    facts["materials"] = mats
except Exception:
    facts["crash"] = traceback.format_exc()
with open(sys.argv[2], "w") as fh:
    json.dump(facts, fh, indent=1)
