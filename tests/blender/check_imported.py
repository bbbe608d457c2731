"""Run inside a bpy interpreter by tests/test_import_hosts.py: imported models in the Blender panel.

    python check_imported.py CONFIG.json

CONFIG: {"names", "scan", "out"}: the store (``SHAPESPACE_HOME``) holds models imported by
``shapespace models import`` under ``names``; ``scan`` is a sampled instance of the first. The
add-on beside the tests is registered for the run and unregistered before the end. The script
reads the panel's model drop-down, picks the first imported model there, reads it (the panel's
model line), presses Fit on the scan, and writes what it saw to ``out/imported_facts.json``.
"""
import bpy  # first: importing other binary modules before bpy can break it

import json
import sys
import time
import traceback
from importlib import import_module
from pathlib import Path

import numpy as np

cfg = json.loads(Path(sys.argv[1]).read_text())
out = Path(cfg["out"])
facts = {}
C = bpy.context
ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "blender_addon"))
from batch import ensure_addon  # noqa: E402  (the add-on's own headless registration)


def scan_object(name):
    from shapespace.io.scans import read_scan
    scan = read_scan(cfg["scan"])
    me = bpy.data.meshes.new(name)
    me.vertices.add(len(scan.points))
    me.vertices.foreach_set("co", scan.points.astype(np.float32).ravel())
    obj = bpy.data.objects.new(name, me)
    C.scene.collection.objects.link(obj)
    for o in C.scene.objects:
        o.select_set(o == obj)
    C.view_layer.objects.active = obj
    return obj


def main():
    for o in list(bpy.data.objects):
        bpy.data.objects.remove(o)
    s = C.scene.shapespace
    props = import_module(type(s).__module__)
    facts["dropdown"] = [[i[0], i[1], i[2]] for i in props._stored_items(s, C)]
    name = cfg["names"][0]
    s.stored_model = name                         # the artist picks the imported model
    facts["model_path"] = s.model_path
    facts["dropdown_after"] = s.stored_model
    bpy.ops.shapespace.read_model()
    facts["model_info"] = s.model_info
    scan = scan_object("scan")
    t = time.perf_counter()
    bpy.ops.shapespace.fit_model("EXEC_DEFAULT")  # the panel's Fit button, the panel's settings
    facts["fit_seconds"] = time.perf_counter() - t
    fit = C.active_object
    facts["fit_name"] = fit.name
    facts["fit_vertices"] = len(fit.data.vertices)
    facts["fit_median_mm"] = fit["fit_median_mm"]
    facts["fit_model"] = fit.get("fit_model")
    facts["scan_name"] = scan.name


unregister = ensure_addon()
try:
    main()
except Exception:
    facts["crash"] = traceback.format_exc()
finally:
    (out / "imported_facts.json").write_text(json.dumps(facts, indent=1))
    if unregister is not None:
        unregister()
