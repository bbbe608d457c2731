"""Headless batch fitting with Blender: every scan is imported, fitted by the add-on's operator, written out.

    blender -b -P batch.py -- --model MODEL.npz --out DIR [options] SCANS...
    python batch.py --model MODEL.npz --out DIR [options] SCANS...      (bpy from PyPI)

Scans: PLY or OBJ, imported in their own axes (no axis conversion), so each
output overlays its input file. For each scan ``DIR/<name>_fit.ply`` (the
fitted mesh in the scan's units and frame, per-vertex distance in mm as PLY
*quality* and error colours) and ``DIR/<name>_fit.json`` (the core's fit
report); ``DIR/summary.json`` lists every scan with its outcome (and the
seconds of Blender's import and of the fit operator). With
``--blend FILE`` the scans and fits are also saved as a .blend. A scan that
cannot be read or fitted is reported on stderr and skipped; the exit status
is 0 when every scan was fitted, 1 otherwise, 2 for bad arguments.

The add-on is used when it is already enabled (an installed extension);
otherwise the add-on next to this script is registered for the run, and
unregistered before the end (a process that exits with registered classes
hangs in the bpy module).
"""
import argparse
import importlib.util
import json
import os
import sys
import time
from pathlib import Path

import bpy

SCAN_TYPES = (".ply", ".obj")


def parse_args(argv):
    ap = argparse.ArgumentParser(prog="batch.py", description="Fit a shape model to scans with Blender.")
    ap.add_argument("scans", nargs="+", type=Path, help="PLY or OBJ scans")
    ap.add_argument("--model", required=True, type=Path, help="model file (.npz)")
    ap.add_argument("--out", required=True, type=Path, help="output folder")
    ap.add_argument("--blend", type=Path, help="also save the scans and fits as this .blend")
    ap.add_argument("--alignment", default="LANDMARKS_OR_AUTO", type=str.upper,
                    choices=["LANDMARKS_OR_AUTO", "LANDMARKS", "AUTO", "NONE"],
                    help="initial alignment (default: landmarks from vertex groups if any, else automatic)")
    ap.add_argument("--units", default="AUTO", type=str.upper, choices=["AUTO", "SCENE", "MM", "CM", "M"],
                    help="scan units (default AUTO: inferred from the scan's size)")
    ap.add_argument("--tau", type=float, default=10.0, help="truncation distance, mm (default 10)")
    ap.add_argument("--box", type=float, default=1.0, help="hyper-box prior in standard deviations (default 1)")
    ap.add_argument("--max-level", type=int, default=-1, help="wavelet model: finest level (-1: all)")
    ap.add_argument("--samples", type=int, default=50, help="wavelet model: samples per coefficient (default 50)")
    ap.add_argument("--shape-keys", type=int, default=0, help="global model: components as shape keys (default 0)")
    if "--" in argv:
        argv = argv[argv.index("--") + 1:]
    return ap.parse_args(argv)


def ensure_addon():
    """Register the add-on beside this script unless one is enabled; returns its unregister or None."""
    if hasattr(bpy.types, "SHAPESPACE_OT_fit_model"):
        return None
    here = Path(__file__).resolve().parent
    spec = importlib.util.spec_from_file_location("shapespace_blender_addon", here / "__init__.py",
                                                  submodule_search_locations=[str(here)])
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    module.register()
    return module.unregister


def clear_startup_scene() -> None:
    """Without a .blend loaded, drop the startup objects (cube, camera, light)."""
    if not bpy.data.filepath:
        for obj in list(bpy.data.objects):
            bpy.data.objects.remove(obj)


def import_scan(path: Path, collection) -> bpy.types.Object:
    """Import a PLY/OBJ scan into ``collection`` in its own axes; the scan object, active."""
    view_layer = bpy.context.view_layer
    view_layer.active_layer_collection = view_layer.layer_collection.children[collection.name]
    before = set(bpy.data.objects)
    ext = path.suffix.lower()
    if ext not in SCAN_TYPES:
        raise ValueError(f"unsupported scan type {ext!r} (use {', '.join(SCAN_TYPES)})")
    if not path.is_file():
        raise ValueError("file not found")
    op = bpy.ops.wm.ply_import if ext == ".ply" else bpy.ops.wm.obj_import
    op(filepath=str(path), forward_axis="Y", up_axis="Z")
    meshes = [o for o in bpy.data.objects if o not in before and o.type == "MESH"]
    if not meshes or sum(len(o.data.vertices) for o in meshes) == 0:
        for o in meshes:
            bpy.data.objects.remove(o)
        raise ValueError("no points could be read")
    for o in view_layer.objects:
        o.select_set(o in meshes)
    view_layer.objects.active = meshes[0]
    if len(meshes) > 1:
        bpy.ops.object.join()
    scan = view_layer.objects.active
    scan.name = path.stem
    return scan


def fitted_arrays(obj):
    """World vertices, triangles, distances (mm) and colours (uint8) of a fitted object."""
    import numpy as np
    me = obj.data
    n = len(me.vertices)
    co = np.empty(n * 3, dtype=np.float32)
    me.vertices.foreach_get("co", co)
    m = np.array(obj.matrix_world, dtype=np.float64)
    verts = co.reshape(-1, 3).astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    me.calc_loop_triangles()
    tris = np.empty(len(me.loop_triangles) * 3, dtype=np.int64)
    me.loop_triangles.foreach_get("vertices", tris)
    dist = np.empty(n, dtype=np.float32)
    me.attributes["fit_distance"].data.foreach_get("value", dist)
    rgba = np.empty(n * 4, dtype=np.float32)
    me.color_attributes["fit_error"].data.foreach_get("color_srgb", rgba)
    colors = np.rint(rgba.reshape(-1, 4)[:, :3] * 255).astype(np.uint8)
    return verts, tris.reshape(-1, 3), dist.astype(np.float64), colors


def write_outputs(fit, out: Path, stem: str) -> dict:
    """``<stem>_fit.ply`` (with distances as quality) and ``<stem>_fit.json``."""
    from shapespace.io.meshes import write_ply
    verts, tris, dist, colors = fitted_arrays(fit)
    ply = out / f"{stem}_fit.ply"
    write_ply(ply, verts, tris, colors=colors, quality=dist)
    report = out / f"{stem}_fit.json"
    tmp = report.with_suffix(".json.tmp")
    tmp.write_text(fit["fit_report"])
    os.replace(tmp, report)
    return {"ply": str(ply), "report": str(report)}


def run(args) -> int:
    clear_startup_scene()
    args.out.mkdir(parents=True, exist_ok=True)
    options = dict(model_path=str(args.model.resolve()), alignment=args.alignment, units=args.units,
                   tau=args.tau, box=args.box, max_level=args.max_level, samples=args.samples,
                   shape_keys=args.shape_keys)
    summary, stems = [], set()
    for path in args.scans:
        stem = path.stem
        while stem in stems:
            stem += "_"
        stems.add(stem)
        entry = {"scan": str(path), "ok": False}
        t0 = time.perf_counter()
        collection = bpy.data.collections.new(stem)
        bpy.context.scene.collection.children.link(collection)
        try:
            scan = import_scan(path, collection)
            t1 = time.perf_counter()
            bpy.ops.shapespace.fit_model(**options)
            entry.update(import_seconds=t1 - t0, operator_seconds=time.perf_counter() - t1)
            fit = bpy.context.view_layer.objects.active
            if fit is None or fit.get("fit_scan") != scan.name:
                raise RuntimeError("the fit operator created no fitted object")
            entry.update(write_outputs(fit, args.out, stem), ok=True,
                         median_mm=fit["fit_median_mm"], max_mm=fit["fit_max_mm"],
                         fit_seconds=fit["fit_time_s"], alignment=fit["fit_alignment"], units=fit["fit_units"])
            print(f"{path}: median {fit['fit_median_mm']:.2f} mm, max {fit['fit_max_mm']:.2f} mm, "
                  f"{fit['fit_time_s']:.1f} s, alignment {fit['fit_alignment']}, units {fit['fit_units']} "
                  f"-> {entry['ply']}", flush=True)
        except Exception as exc:            # one bad scan must not stop the batch
            msg = str(exc).strip().splitlines()
            msg = " ".join(line.strip() for line in msg if line.strip()) or type(exc).__name__
            msg = msg[len("Error: "):] if msg.startswith("Error: ") else msg
            entry["error"] = msg
            print(f"{path}: skipped: {msg}", file=sys.stderr, flush=True)
        entry["seconds"] = time.perf_counter() - t0
        summary.append(entry)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    if args.blend is not None:
        args.blend.parent.mkdir(parents=True, exist_ok=True)
        bpy.ops.wm.save_as_mainfile(filepath=str(args.blend.resolve()), copy=True)
    failed = [e for e in summary if not e["ok"]]
    print(f"{len(summary) - len(failed)} of {len(summary)} scans fitted"
          + (f"; failed: {', '.join(e['scan'] for e in failed)}" if failed else ""), flush=True)
    return 1 if failed else 0


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    if not args.model.is_file():
        print(f"batch.py: error: model file not found: {args.model}", file=sys.stderr)
        return 2
    unregister = ensure_addon()
    try:
        return run(args)
    finally:
        if unregister is not None:
            unregister()


if __name__ == "__main__":
    sys.exit(main())
