"""Inspect a model: what it is, how compact, and its mean +/- 3 sigma along the first component.

    python samples/inspect_model.py MODEL.npz [OUT_DIR]
"""
import sys
from pathlib import Path

import numpy as np

import shapespace
from shapespace.io.meshes import write_ply


def main(model_path, out="."):
    model = shapespace.load_model(model_path)
    out = Path(out)
    print(f"{model.kind} model: {model.n_vertices} vertices, {model.n_params} parameters, units {model.units_}")
    print(f"landmarks: {', '.join(n for n in model.landmarks_ if not n.isdigit())}")
    if model.kind == "pca":
        print(f"compactness C(d) at d = 1, 5, 10: {np.round(model.compactness()[[0, 4, 9]], 3)}")
    write_ply(out / "mean.ply", model.mean_, model.faces_)
    for k in (-3, 3):
        params = np.zeros(model.n_params)
        params[0] = k * model.std_[0]
        write_ply(out / f"component0_{k:+d}sigma.ply", model.reconstruct(params), model.faces_)
    print(f"wrote mean.ply and component0_-3sigma.ply / component0_+3sigma.ply to {out}")


if __name__ == "__main__":
    main(*sys.argv[1:])
