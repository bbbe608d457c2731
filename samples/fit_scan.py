"""Fit a model to a scan with landmarks and report the result.

    python samples/fit_scan.py MODEL.npz [SCAN] [LANDMARKS] [OUT_DIR]

SCAN and LANDMARKS default to the synthetic sample in samples/data.
"""
import sys
from pathlib import Path

import shapespace

DATA = Path(__file__).resolve().parent / "data"


def main(model_path, scan=DATA / "synthetic_scan.ply", landmarks=DATA / "synthetic_scan_landmarks.pp",
         out="."):
    model = shapespace.load_model(model_path)
    result = shapespace.fit(model, scan, landmarks=landmarks, align="landmarks")
    out = Path(out)
    result.save_ply(out / "fit.ply")
    result.save_report(out / "fit.json")
    st = result.distance_stats()
    print(f"fitted in {result.timings['total']:.2f} s; surface distance median {st['median']:.3f} mm, "
          f"mean {st['mean']:.3f} mm; nose tip at {result.landmarks['nose_tip'].round(1)}")
    print(f"wrote fit.ply (per-vertex distance as quality) and fit.json to {out}")


if __name__ == "__main__":
    main(*sys.argv[1:])
