"""Run inside a bpy interpreter by tests/test_blender_store.py: the zip with bundled models, as an artist uses it.

    python check_bundled.py CONFIG.json

CONFIG: {"zip", "scan", "out"}. Installs the extension zip (built with
``build.py --models-from``), chooses "ICT local" in the panel's drop-down,
presses Fit on an imported scan, and writes what it saw to ``out/facts.json``.
The shapespace store (``SHAPESPACE_HOME``) is an empty folder: every model
comes from the zip.
"""
import bpy  # first: importing other binary modules before bpy can break it

import json
import sys
import time
import traceback
from pathlib import Path

cfg = json.loads(Path(sys.argv[1]).read_text())
out = Path(cfg["out"])
facts = {}
C = bpy.context


def main():
    bpy.ops.extensions.package_install_files(filepath=cfg["zip"], repo="user_default", enable_on_install=True)
    import shapespace
    from shapespace import store
    facts["store_models"] = [m.name for m in store.list_models()]          # the user's store: empty
    s = C.scene.shapespace
    # dynamic enum items are read through the callback (what the drop-down shows)
    from importlib import import_module
    props = import_module(type(s).__module__)
    facts["dropdown"] = [(i[0], i[1]) for i in props._stored_items(s, C)]
    facts["dropdown_before"] = s.stored_model
    # the artist picks "ICT local": the model becomes the stored name
    s.stored_model = "ict-local"
    facts["model_path"] = s.model_path
    facts["dropdown_after"] = s.stored_model
    bpy.ops.shapespace.read_model()
    facts["model_info"] = s.model_info
    ops = import_module(type(s).__module__.rsplit(".", 1)[0] + ".ops")
    model_file = Path(ops._model_file(s.model_path))
    facts["model_file"] = str(model_file)
    facts["licence"] = (model_file.parent / "ICT-FaceKit-LICENSE.txt").read_text()[:60]

    for o in list(bpy.data.objects):
        bpy.data.objects.remove(o)
    bpy.ops.wm.obj_import(filepath=cfg["scan"])
    scan = C.active_object
    facts["scan"] = scan.name
    for o in C.view_layer.objects:
        o.select_set(o == scan)
    t = time.perf_counter()
    bpy.ops.shapespace.fit_model("EXEC_DEFAULT")         # the panel's Fit button, the panel's settings
    facts["fit_seconds"] = time.perf_counter() - t
    fit = C.active_object
    facts["fit_name"] = fit.name
    facts["fit_vertices"] = len(fit.data.vertices)
    facts["fit_median_mm"] = fit["fit_median_mm"]
    facts["fit_model"] = fit.get("fit_model")
    head = bpy.data.objects.get(f"{scan.name}_head")
    facts["head"] = None if head is None else {
        "vertices": len(head.data.vertices), "shape_keys": len(head.data.shape_keys.key_blocks),
        "uv": [uv.name for uv in head.data.uv_layers], "materials": len(head.data.materials)}
    # a name that is neither a file nor a stored model: one line listing what there is
    n = len(bpy.data.objects)
    try:
        bpy.ops.shapespace.fit_model(model_path="ict-locl")
        facts["bad_name"] = None
    except RuntimeError as exc:
        facts["bad_name"] = {"message": str(exc).strip(), "objects_unchanged": len(bpy.data.objects) == n}


try:
    main()
except Exception:
    facts["crash"] = traceback.format_exc()
finally:
    from bpy_facts import finish
    finish(facts, out)
