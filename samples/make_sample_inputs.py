"""Regenerate the sample inputs in samples/data with the project's own face generator.

    python samples/make_sample_inputs.py [OUT_DIR]

Writes ``synthetic_scan.ply`` (a posed, noisy point cloud of a synthetic face
with the right eye occluded) and ``synthetic_scan_landmarks.pp`` (its 8
alignment landmarks, MeshLab picked-points format).
"""
import sys
from pathlib import Path

import numpy as np

from shapespace import synth
from shapespace.align.similarity import axis_angle_matrix
from shapespace.fitting import DEFAULT_LANDMARKS
from shapespace.io.landmarks import write_landmarks
from shapespace.io.meshes import write_ply


def main(out=Path(__file__).resolve().parent / "data"):
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    identity = synth.random_identity(np.random.default_rng(2026), scale=0.8)
    pose = (1.0, axis_angle_matrix(np.array([0.0, 1.0, 0.0]), np.deg2rad(10.0)), np.array([5.0, 0.0, 20.0]))
    scan = synth.scan(identity, seed=2026, n_points=6000, noise_mm=0.3, occlusion="eye", pose=pose)
    points = np.round(scan["points"], 3)
    write_ply(out / "synthetic_scan.ply", points)
    names = list(DEFAULT_LANDMARKS)
    write_landmarks(out / "synthetic_scan_landmarks.pp", names,
                    np.round([scan["landmarks"][n] for n in names], 3))
    print(f"wrote {len(points)} points and {len(names)} landmarks to {out}")


if __name__ == "__main__":
    main(*sys.argv[1:])
