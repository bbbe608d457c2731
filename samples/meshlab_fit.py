"""Fit a model to a scan in pymeshlab with the shapespace filter, colour it, save it.

    python samples/meshlab_fit.py MODEL.npz [SCAN] [LANDMARKS.pp] [OUT_DIR]

SCAN and LANDMARKS default to the synthetic sample in samples/data. Needs
pymeshlab and the plugin (pip install -e ".[meshlab]" and
python -m shapespace_meshlab build; importing shapespace_meshlab builds it
once if it is missing).
"""
import sys
from pathlib import Path

import pymeshlab
import shapespace_meshlab  # noqa: F401  loads the plugin: MeshSet.fit_statistical_shape_model & co.

DATA = Path(__file__).resolve().parent / "data"


def main(model, scan=DATA / "synthetic_scan.ply", landmarks=DATA / "synthetic_scan_landmarks.pp", out="."):
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(scan))
    fig = ms.fit_statistical_shape_model(model=str(model), alignment="landmarks", landmarks=str(landmarks))
    # the new current layer "<scan> fit": vertex quality = distance to the scan (mm), coloured
    # blue (0 mm) to red (5 mm) by the core; recolour with MeshLab's own quality ramp, 0..5 mm
    ms.compute_color_from_scalar_per_vertex(minval=0.0, maxval=5.0)
    out = Path(out).resolve()
    ms.save_current_mesh(str(out / "meshlab_fit.ply"), save_vertex_quality=True, save_vertex_color=True)
    print(f"fitted in {fig['seconds']:.2f} s; surface distance median {fig['median_distance_mm']:.3f} mm, "
          f"mean {fig['mean_distance_mm']:.3f} mm, max {fig['max_distance_mm']:.3f} mm "
          f"({ms.current_mesh().vertex_number()} vertices, layer {ms.current_mesh().label()!r})")
    print(f"wrote meshlab_fit.ply (quality = distance in mm, colours) to {out}")


if __name__ == "__main__":
    main(*sys.argv[1:])
