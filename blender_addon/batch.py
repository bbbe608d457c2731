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

Scans are files, folders (their PLY and OBJ files, sorted) and quoted glob
patterns, as for ``shapespace batch``; a folder or pattern with no scan, a
missing file, or an output folder that cannot be written is an argument
error found before any fit (exit status 2). Each fit's quality verdict
(``ok`` or ``poor fit: <reasons>``) is printed and kept in the summary.

With ``--sequence`` the scans are the frames of one performance, in order
(``--neutral-frame K``: the frame the identity comes from, default the
first): the core fits them with one identity and an expression per frame
(:func:`shapespace.batch.sequence.fit_sequence`: ``DIR/<frame>.ply`` and
``.json`` per frame, ``DIR/sequence.json`` and ``.csv`` with every frame's
weights, ``DIR/head.glb`` with the animation), and Blender gets the neutral
head ``<name>_head`` whose shape keys carry one action, a keyframe per frame
at ``--fps`` (the scene's frame rate and range set to match), saved as
``--blend`` (default ``DIR/sequence.blend``). The model must carry the ICT
head. A frame that cannot be fitted is reported and left out of the action;
a neutral frame that cannot be fitted stops the run (exit status 1).

The add-on is used when it is already enabled; an installed extension that
is not enabled in this process (pip's bpy enables none by itself) is enabled
for the run; otherwise the add-on next to this script is registered for the
run. Either is disabled or unregistered before the end (a process that
exits with registered classes hangs in the bpy module).
"""
import argparse
import glob
import importlib.util
import os
import sys
import tempfile
import time
from pathlib import Path

import bpy

SCAN_TYPES = (".ply", ".obj")
#: the core's fit options this script offers (``--max-level`` also takes -1: all levels)
CORE_OPTIONS = ("tau", "box", "max_level", "samples")


def core_options():
    """The core's :mod:`shapespace.options` (the installed extension's wheel, or a ``shapespace`` on the path).

    Exits with status 2 (a one-line error) when the core cannot be imported.
    """
    try:
        import shapespace.options
    except ImportError as exc:
        print(f"batch.py: error: the shapespace core cannot be imported ({exc}): install the Shape Space "
              "extension, or pip install shapespace into this Python", file=sys.stderr)
        raise SystemExit(2) from None
    return shapespace.options


def parse_args(argv):
    ap = argparse.ArgumentParser(prog="batch.py", description="Fit a shape model to scans with Blender.")
    ap.add_argument("scans", nargs="+", help="PLY or OBJ scans, folders of them, quoted glob patterns")
    ap.add_argument("--model", required=True, type=Path, help="model file (.npz)")
    ap.add_argument("--out", required=True, type=Path, help="output folder")
    ap.add_argument("--blend", type=Path, help="also save the scans and fits as this .blend")
    ap.add_argument("--alignment", default="LANDMARKS_OR_AUTO", type=str.upper,
                    choices=["LANDMARKS_OR_AUTO", "LANDMARKS", "AUTO", "NONE"],
                    help="initial alignment (default: landmarks from vertex groups if any, else automatic)")
    ap.add_argument("--units", default="AUTO", type=str.upper, choices=["AUTO", "SCENE", "MM", "CM", "M"],
                    help="scan units (default AUTO: inferred from the scan's size)")
    options = core_options()              # --tau, --box, ... as the core declares them
    options.add_arguments(ap, [options.FitOptions.get(name) for name in CORE_OPTIONS])
    ap.add_argument("--shape-keys", type=int, default=0, help="global model: components as shape keys (default 0)")
    ap.add_argument("--sequence", action="store_true",
                    help="the scans are the frames of one performance: one identity, an expression per frame, "
                         "the head's shape keys animated")
    ap.add_argument("--fps", type=float, default=30.0, help="--sequence: frames per second (default 30)")
    ap.add_argument("--neutral-frame", type=int, default=0,
                    help="--sequence: the frame the identity is fitted from (default 0, the first)")
    if "--" in argv:
        argv = argv[argv.index("--") + 1:]
    return ap.parse_args(argv)


class ArgumentError(Exception):
    """A bad argument, found before any work (exit status 2)."""


def find_scans(inputs) -> list:
    """The PLY/OBJ scans named by files, folders and glob patterns, in order, each once."""
    seen, out = set(), []
    for text in inputs:
        path = Path(text).expanduser()
        if path.is_dir():
            found = sorted(f for f in path.iterdir()
                           if f.is_file() and not f.name.startswith(".") and f.suffix.lower() in SCAN_TYPES)
            if not found:
                raise ArgumentError(f"{path}: no PLY or OBJ scan in this folder")
        elif path.is_file():
            found = [path]
        elif any(c in text for c in "*?["):
            found = sorted(Path(f) for f in glob.glob(os.path.expanduser(text))
                           if Path(f).is_file() and Path(f).suffix.lower() in SCAN_TYPES)
            if not found:
                raise ArgumentError(f"{text}: no PLY or OBJ scan matches this pattern")
        else:
            raise ArgumentError(f"{path}: no such scan file or folder")
        for f in found:
            if f.resolve() not in seen:
                seen.add(f.resolve())
                out.append(f)
    return out


def check_writable_folder(folder: Path, option: str) -> None:
    """Create ``folder`` if needed and check that a file can be written into it."""
    try:
        if folder.exists() and not folder.is_dir():
            raise ArgumentError(f"{option} {folder}: not a folder")
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise ArgumentError(f"{option} {folder}: cannot write into this folder "
                            f"({exc.strerror or exc})") from None


def _enable_installed_extension():
    """Enable an installed shapespace extension in this process; its disable function, or None.

    pip's bpy (and ``blender -b`` with a fresh preferences file) does not
    enable an installed extension in a new process until ``addon_enable``
    is called.
    """
    import addon_utils
    for mod in addon_utils.modules(refresh=False):
        name = mod.__name__
        if name.endswith(".shapespace") or name == "shapespace_blender_addon":
            addon_utils.enable(name, default_set=False)
            if hasattr(bpy.types, "SHAPESPACE_OT_fit_model"):
                print(f"batch.py: using the installed extension {name}", flush=True)
                return lambda: addon_utils.disable(name, default_set=False)
    return None


def ensure_addon():
    """Make the fit operator available; returns what undoes it (or None when it was there already).

    An enabled add-on is used as it is; else an installed extension is
    enabled; else the add-on beside this script is registered.
    """
    if hasattr(bpy.types, "SHAPESPACE_OT_fit_model"):
        print("batch.py: using the enabled shapespace add-on", flush=True)
        return None
    disable = _enable_installed_extension()
    if disable is not None:
        return disable
    here = Path(__file__).resolve().parent
    spec = importlib.util.spec_from_file_location("shapespace_blender_addon", here / "__init__.py",
                                                  submodule_search_locations=[str(here)])
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    module.register()
    print(f"batch.py: using the add-on beside this script ({here})", flush=True)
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


def run(args, scans) -> int:
    from shapespace.io.jsontext import dumps
    clear_startup_scene()
    options = dict(model_path=str(args.model.resolve()), alignment=args.alignment, units=args.units,
                   shape_keys=args.shape_keys, **{name: getattr(args, name) for name in CORE_OPTIONS})
    if options["max_level"] is None:
        options["max_level"] = -1                  # the operator's "all levels"
    summary, stems = [], set()
    for path in scans:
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
                         fit_seconds=fit["fit_time_s"], alignment=fit["fit_alignment"], units=fit["fit_units"],
                         quality=fit["fit_quality"])
            print(f"{path}: median {fit['fit_median_mm']:.2f} mm, max {fit['fit_max_mm']:.2f} mm, "
                  f"{fit['fit_time_s']:.1f} s, alignment {fit['fit_alignment']}, units {fit['fit_units']} "
                  f"-> {entry['ply']}", flush=True)
            if not fit["fit_quality_ok"]:
                print(f"{path}: warning: {fit['fit_quality']}", file=sys.stderr, flush=True)
        except Exception as exc:            # one bad scan must not stop the batch
            msg = str(exc).strip().splitlines()
            msg = " ".join(line.strip() for line in msg if line.strip()) or type(exc).__name__
            msg = msg[len("Error: "):] if msg.startswith("Error: ") else msg
            entry["error"] = msg
            print(f"{path}: skipped: {msg}", file=sys.stderr, flush=True)
        entry["seconds"] = time.perf_counter() - t0
        summary.append(entry)
    (args.out / "summary.json").write_text(dumps(summary, indent=2))
    if args.blend is not None:
        args.blend.parent.mkdir(parents=True, exist_ok=True)
        bpy.ops.wm.save_as_mainfile(filepath=str(args.blend.resolve()), copy=True)
    failed = [e for e in summary if not e["ok"]]
    print(f"{len(summary) - len(failed)} of {len(summary)} scans fitted"
          + (f"; failed: {', '.join(e['scan'] for e in failed)}" if failed else ""), flush=True)
    return 1 if failed else 0


def addon_package() -> str:
    """The Python package of the add-on whose fit operator is registered (local, or an extension's)."""
    return bpy.types.SHAPESPACE_OT_fit_model.__module__.rpartition(".")[0]


def sequence_options(args) -> dict:
    """The core's options of a ``--sequence`` run (alignment and units as the fit operator maps them)."""
    align = {"LANDMARKS_OR_AUTO": None, "LANDMARKS": "landmarks", "AUTO": "auto", "NONE": "none"}[args.alignment]
    units = {"AUTO": None, "MM": "mm", "CM": "cm", "M": "m"}.get(args.units)
    if args.units == "SCENE":
        scale = bpy.context.scene.unit_settings.scale_length
        if scale != 1.0:
            raise ArgumentError(f"--units SCENE with a unit scale of {scale:g}: name the frames' units "
                                "(MM, CM, M) for --sequence")
        units = "m"
    return dict({name: getattr(args, name) for name in CORE_OPTIONS}, align=align, units=units)


def run_sequence(args, frames) -> int:
    """``--sequence``: the core's sequence fit, then the neutral head with an action on its shape keys."""
    import importlib
    from shapespace.batch.sequence import fit_sequence
    from shapespace.errors import ShapespaceError
    clear_startup_scene()
    sequence = importlib.import_module(addon_package() + ".sequence")
    try:
        run = fit_sequence(args.model, frames, args.out, neutral_frame=args.neutral_frame, fps=args.fps,
                           head=args.out / "head.glb", options=sequence_options(args),
                           on_frame=lambda row: print(f"frame {row['frame']}: {row['status']} "
                                                      + (row["error"] or row["scan"]),
                                                      file=sys.stderr if row["error"] else sys.stdout,
                                                      flush=True))
    except ShapespaceError as exc:
        print(f"batch.py: error: {exc}", file=sys.stderr, flush=True)
        return 1
    name = Path(str(frames[run.report["neutral_frame"]["index"]])).stem
    obj = sequence.create_sequence_head(bpy.context, run.head, run.animation, args.fps, name)
    blend = args.blend or args.out / "sequence.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend.resolve()), copy=True)
    counts = run.report["counts"]
    print(f"{counts['ok']} of {len(run.rows)} frames fitted; {obj.name}: {len(run.animation['times'])} keyframes "
          f"of {len(run.animation['names'])} shape keys at {args.fps:g} fps -> {blend}", flush=True)
    return 1 if run.failed else 0


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    try:         # every argument and output is checked before the first fit
        if not args.model.is_file():
            raise ArgumentError(f"model file not found: {args.model}")
        scans = find_scans(args.scans)
        check_writable_folder(args.out, "--out")
        if args.blend is not None:
            check_writable_folder(args.blend.parent, "--blend")
    except ArgumentError as exc:
        print(f"batch.py: error: {exc}", file=sys.stderr)
        return 2
    unregister = ensure_addon()
    try:
        if args.sequence:
            try:
                return run_sequence(args, scans)
            except ArgumentError as exc:
                print(f"batch.py: error: {exc}", file=sys.stderr)
                return 2
        return run(args, scans)
    finally:
        if unregister is not None:
            unregister()


if __name__ == "__main__":
    sys.exit(main())
