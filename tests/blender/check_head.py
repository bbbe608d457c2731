"""Run inside a bpy interpreter by tests/test_blender_head.py: the whole head in Blender.

    python check_head.py CONFIG.json

CONFIG: {"pca", "wavelet", "narrow", "scan", "glb", "out"}: two models with a head, one
without, a scan (any format the core reads), a GLB head written by the core. The add-on
beside the tests is registered for the run (as ``blender_addon/batch.py`` does) and
unregistered before the end. Facts go to ``out/head_facts.json``.
"""
import bpy  # first: importing other binary modules before bpy can break it

import json
import sys
import traceback
from pathlib import Path

import numpy as np

cfg = json.loads(Path(sys.argv[1]).read_text())
out = Path(cfg["out"])
facts = {}
ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "blender_addon"))
from batch import ensure_addon  # noqa: E402  (the add-on's own headless registration)


def scan_object(name):
    from shapespace.io.scans import read_scan
    scan = read_scan(cfg["scan"])
    me = bpy.data.meshes.new(name)
    me.vertices.add(len(scan.points))
    me.vertices.foreach_set("co", scan.points.astype(np.float32).ravel() / scan.scale_to_mm)   # scan units
    obj = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(obj)
    for o in bpy.context.scene.objects:
        if o is not None and o != obj:
            o.select_set(False)
    obj.select_set(True)
    bpy.context.view_layer.objects.active = obj
    return obj


def describe(obj):
    me = obj.data
    sizes = np.empty(len(me.polygons), dtype=np.int32)
    me.polygons.foreach_get("loop_total", sizes)
    keys = obj.data.shape_keys.key_blocks if obj.data.shape_keys else []
    return {
        "vertices": len(me.vertices), "polygons": len(me.polygons), "quads": int(np.sum(sizes == 4)),
        "uv_layers": [uv.name for uv in me.uv_layers], "materials": [m.name for m in me.materials],
        "material_indices": sorted({int(p.material_index) for p in me.polygons}),
        "vertex_groups": [g.name for g in obj.vertex_groups],
        "shape_keys": [k.name for k in keys],
        "key_ranges": {k.name: [k.slider_min, k.slider_max] for k in keys},
        "key_values": {k.name: float(k.value) for k in keys if k.value},
        "looks": {m.name.rsplit(" ", 1)[-1]: {"render_method": getattr(m, "surface_render_method", None),
                                              "backface_culling": m.use_backface_culling,
                                              "transparent_shadow": getattr(m, "use_transparent_shadow", None)}
                  for m in me.materials if m},
    }


def key_offset(obj, name):
    """Largest distance (object units) a shape key moves a vertex from the basis."""
    blocks = obj.data.shape_keys.key_blocks
    base = np.empty(len(obj.data.vertices) * 3, dtype=np.float32)
    blocks["Basis"].data.foreach_get("co", base)
    co = np.empty_like(base)
    blocks[name].data.foreach_get("co", co)
    return float(np.abs(co - base).max())


unregister = ensure_addon()
try:
    for o in list(bpy.data.objects):
        bpy.data.objects.remove(o)
    # the wavelet model: the head with its expressions
    scan = scan_object("scan")
    bpy.ops.shapespace.fit_model(model_path=cfg["wavelet"], alignment="AUTO", max_level=3)
    head = bpy.data.objects.get("scan_head")
    facts["wavelet_objects"] = sorted(o.name for o in bpy.data.objects)
    facts["wavelet_head"] = describe(head)
    facts["wavelet_fit_points_to_head"] = bpy.data.objects["scan_fit"].get("fit_head_object")
    facts["jaw_open_moves"] = key_offset(head, "jawOpen")
    facts["head_info"] = json.loads(head["head_info"])
    facts["wavelet_head_info_weights"] = json.loads(head["expression_weights"])
    # the scan's units: the head overlays the scan (metres for a metre scan)
    v = np.empty(len(head.data.vertices) * 3, dtype=np.float32)
    head.data.vertices.foreach_get("co", v)
    facts["head_extent"] = float(np.ptp(v.reshape(-1, 3), axis=0).max())

    # the global model: expressions and identity components, ARKit names
    for o in list(bpy.data.objects):
        bpy.data.objects.remove(o)
    scan = scan_object("scan2")
    bpy.ops.shapespace.fit_model(model_path=cfg["pca"], alignment="AUTO", shape_keys=3, arkit=True)
    facts["pca_head"] = describe(bpy.data.objects["scan2_head"])

    # no head: a model without one fits the face only; asking for the head is refused, scene unchanged
    for o in list(bpy.data.objects):
        bpy.data.objects.remove(o)
    scan = scan_object("scan3")
    bpy.ops.shapespace.fit_model(model_path=cfg["narrow"], alignment="AUTO")
    facts["narrow_objects"] = sorted(o.name for o in bpy.data.objects)
    n = len(bpy.data.objects)
    try:
        bpy.ops.shapespace.fit_model(model_path=cfg["narrow"], alignment="AUTO", head=True)
        facts["narrow_refused"] = None
    except RuntimeError as exc:
        facts["narrow_refused"] = {"message": str(exc).strip(), "unchanged": len(bpy.data.objects) == n}

    # a scan with vertex colours (Blender's PLY importer): the skin materials show the baked texture
    for o in list(bpy.data.objects):
        bpy.data.objects.remove(o)
    bpy.ops.wm.ply_import(filepath=cfg["coloured_scan"])
    coloured = bpy.context.selected_objects[0]
    bpy.context.view_layer.objects.active = coloured
    facts["coloured_scan_attributes"] = [a.name for a in coloured.data.color_attributes]
    bpy.ops.shapespace.fit_model(model_path=cfg["pca"], alignment="AUTO")
    chead = bpy.data.objects[f"{coloured.name}_head"]
    textured = {}
    for mat in chead.data.materials:
        images = [n.image for n in mat.node_tree.nodes if n.type == "TEX_IMAGE" and n.image is not None]
        if images:
            img = images[0]
            px = np.empty(img.size[0] * img.size[1] * 4, dtype=np.float32)
            img.pixels.foreach_get(px)
            textured[mat.name] = {"size": list(img.size), "packed": img.packed_file is not None,
                                  "mean": [float(x) for x in px.reshape(-1, 4)[:, :3].mean(axis=0)]}
    facts["textured_materials"] = textured
    facts["coloured_head_info"] = json.loads(chead["head_info"]).get("texture")

    # the core's GLB through Blender's own glTF importer
    for o in list(bpy.data.objects):
        bpy.data.objects.remove(o)
    bpy.ops.import_scene.gltf(filepath=cfg["glb"])
    meshes = [o for o in bpy.data.objects if o.type == "MESH"]
    facts["glb_meshes"] = len(meshes)
    skin = next((o for o in meshes if o.name.startswith("face_and_head")), meshes[0] if meshes else None)
    facts["glb_head"] = describe(skin) if skin else None
except Exception:
    facts["crash"] = traceback.format_exc()
finally:
    (out / "head_facts.json").write_text(json.dumps(facts, indent=1))
    if unregister is not None:
        unregister()
