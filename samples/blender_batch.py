"""Fit a model to every scan of a folder inside Blender (bpy), with the Shape Space add-on.

    python samples/blender_batch.py MODEL.npz SCAN_FOLDER OUT_FOLDER          (pip install bpy==4.5.4)
    blender -b -P samples/blender_batch.py -- MODEL.npz SCAN_FOLDER OUT_FOLDER

Each PLY/OBJ scan is imported, fitted by ``bpy.ops.shapespace.fit_model`` and
exported with Blender's own PLY exporter (the fitted mesh with its error
colours and the ``fit_distance`` attribute); ``OUT_FOLDER/fits.blend`` keeps
them all. ``blender_addon/batch.py`` is the full batch tool (options, reports,
a summary, bad scans skipped).
"""
import importlib.util
import sys
from pathlib import Path

import bpy

ADDON = Path(__file__).resolve().parents[1] / "blender_addon"


def register_addon():
    """Register the add-on from this repository (unless installed and enabled); returns unregister."""
    if hasattr(bpy.types, "SHAPESPACE_OT_fit_model"):
        return lambda: None
    spec = importlib.util.spec_from_file_location("shapespace_blender_addon", ADDON / "__init__.py",
                                                  submodule_search_locations=[str(ADDON)])
    addon = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = addon
    spec.loader.exec_module(addon)
    addon.register()
    return addon.unregister


def main(model, folder, out):
    out.mkdir(parents=True, exist_ok=True)
    for obj in list(bpy.data.objects):          # start from an empty scene
        bpy.data.objects.remove(obj)
    scans = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".ply", ".obj"))
    for scan in scans:
        importer = bpy.ops.wm.ply_import if scan.suffix.lower() == ".ply" else bpy.ops.wm.obj_import
        importer(filepath=str(scan), forward_axis="Y", up_axis="Z")     # keep the file's axes
        bpy.ops.shapespace.fit_model(model_path=str(model), alignment="AUTO")
        fit = bpy.context.active_object                                   # "<scan>_fit", selected
        print(f"{scan.name}: {len(fit.data.vertices)} vertices, median {fit['fit_median_mm']:.2f} mm, "
              f"max {fit['fit_max_mm']:.2f} mm, {fit['fit_time_s']:.1f} s, units {fit['fit_units']}")
        bpy.ops.wm.ply_export(filepath=str(out / f"{fit.name}.ply"), export_selected_objects=True,
                              export_attributes=True, export_colors="SRGB", export_normals=False,
                              export_uv=False, forward_axis="Y", up_axis="Z")
    bpy.ops.wm.save_as_mainfile(filepath=str((out / "fits.blend").resolve()), copy=True)
    print(f"{len(scans)} scans fitted -> {out}")


if __name__ == "__main__":
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    if len(argv) != 3:
        sys.exit(__doc__)
    unregister = register_addon()
    try:
        main(*map(Path, argv))
    finally:
        unregister()                             # a bpy process with registered classes never exits
