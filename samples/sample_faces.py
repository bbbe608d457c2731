"""Draw random faces from a model.

    python samples/sample_faces.py MODEL.npz [COUNT] [OUT_DIR]
"""
import sys
from pathlib import Path

import numpy as np

import shapespace
from shapespace.io.meshes import write_ply


def main(model_path, count=3, out="."):
    model = shapespace.load_model(model_path)
    rng = np.random.default_rng(0)
    for i in range(int(count)):
        face = model.sample(rng, sigma=1.0)
        write_ply(Path(out) / f"face_{i:02d}.ply", face, model.faces_)
    print(f"wrote {count} random faces to {out}")


if __name__ == "__main__":
    main(*sys.argv[1:])
