"""The scans the head renders of issues 29 and 30 are made from (samples/render_head.py renders their heads).

    .venv/bin/python samples/render_inputs.py OUTDIR [MODEL]

writes into OUTDIR:

* ``demo_painted.ply``: ../shared's DemoFace_10K (which has no colours) with per-vertex colours painted
  on: skin with a slow variation, redder cheeks, darker brows and lips (placed from its landmark file),
  dark hair over the top and back of the head, a blue shirt below the collar;
* ``atlas/atlas_face.obj`` (+ MTL, PNG): :func:`shapespace.synth.textured.two_photograph_scan`, a
  synthetic face whose texture atlas holds two photographs with UV seams down the midline, and its
  landmarks ``atlas/atlas_face_landmarks.json``;
* ``closed_eyes.ply`` and ``smile.ply``: point clouds (30,000 points of face, scalp and neck, 0.3 mm
  noise) of the first held-out ICT identity of MODEL's training stream (default ``ict-local``) with
  ``eyeBlink_L/R`` at 1, or ``mouthSmile_L/R`` at 0.7, with their true landmarks
  (``<kind>_landmarks.json``, the names of ``shapespace.evaluate.expressions.ALIGN_LANDMARKS``), and
  ``expressive_info.json`` (the identity's row, the true weights).

Fit them with ``shapespace fit`` (``--landmarks``, ``--units mm``, ``--expression fit`` for the
expressive ones) and ``--head head.glb``.
"""
import json
import sys
from pathlib import Path

import numpy as np

import shapespace
from shapespace.io.meshes import read_mesh, write_mesh
from shapespace.io.landmarks import write_landmarks

out = Path(sys.argv[1])
out.mkdir(parents=True, exist_ok=True)
shared = Path(__file__).resolve().parents[2] / "shared" / "data" / "scans" / "meshmonk"

# A. (1) DemoFace with colours: the shared OBJ has none, so paint them (skin with low-frequency variation,
# redder cheeks, darker brows, lips, dark hair on the top and back, a blue shirt below the collar)
v, f = read_mesh(shared / "DemoFace_10K.obj")
lm = np.loadtxt(shared / "DemoFaceLandmarks.csv", delimiter=",")
eye_r, eye_l, nose, mouth_r, mouth_l = lm
col = np.array([0.80, 0.60, 0.50]) + 0.04 * np.sin(v[:, [0]] / 25.0) * np.array([1.0, 0.6, 0.5])
for eye, out_dir in ((eye_r, -1.0), (eye_l, 1.0)):
    centre = eye + np.array([out_dir * 12.0, 0.0, 0.0])
    cheek = centre + np.array([0.0, -35.0, 0.0])
    w = np.exp(-0.5 * ((v[:, :2] - cheek[:2]) ** 2).sum(1) / 16.0 ** 2)[:, None]
    col += 0.08 * w * np.array([1.0, -0.5, -0.4])
    brow = centre + np.array([0.0, 14.0, 0.0])
    w = np.exp(-0.5 * (((v[:, 0] - brow[0]) / 14.0) ** 2 + ((v[:, 1] - brow[1]) / 3.5) ** 2))[:, None]
    w = w * (v[:, [2]] > eye[2] - 25)
    col = col * (1 - 0.8 * w) + np.array([0.35, 0.25, 0.20]) * 0.8 * w
mouth = 0.5 * (mouth_r + mouth_l)
half = 0.5 * abs(mouth_l[0] - mouth_r[0])
w = np.exp(-0.5 * (((v[:, 0] - mouth[0]) / (0.8 * half)) ** 4 + ((v[:, 1] - mouth[1]) / 7.0) ** 4))[:, None]
w = w * (v[:, [2]] > mouth[2] - 20)
col = col * (1 - w) + np.array([0.66, 0.36, 0.36]) * w
hair = (v[:, 1] > eye_r[1] + 55) | ((v[:, 2] < eye_r[2] - 90) & (v[:, 1] > eye_r[1] - 10))
col[hair] = [0.22, 0.16, 0.12]
shirt = v[:, 1] < -118 + 25 * np.clip((60 - v[:, 2]) / 100, 0, 1)
col[shirt] = [0.15, 0.25, 0.55]
write_mesh(out / "demo_painted.ply", v, f, colors=np.round(np.clip(col, 0, 1) * 255).astype(np.uint8))
print("demo_painted.ply", len(v), "vertices; hair", int(hair.sum()), "shirt", int(shirt.sum()))

# A. (2) the two-photograph atlas scan
from shapespace.synth.textured import two_photograph_scan
atlas = out / "atlas"
atlas.mkdir(exist_ok=True)
s = two_photograph_scan(atlas)
names = sorted(s["landmarks"])
write_landmarks(atlas / "atlas_face_landmarks.json", names, np.array([s["landmarks"][n] for n in names]))
print("atlas:", s["obj"], "uv_count", s["uv_count"], "landmarks", names)

# B. synthesised closed-eyed and smiling scans of a held-out identity
from shapespace.evaluate.expressions import ALIGN_LANDMARKS, expressive_head, lip_gap
from shapespace.evaluate.head_completion import held_out_identities, synthetic_scan, training_stream, true_head
for name in sys.argv[2:3] or ["ict-local"]:
    model = shapespace.load_model(name)
    asset = model.require_head()
    samples, seed = training_stream(model)
    identity = held_out_identities(asset, 1, samples, seed)[0]          # row `samples` of the stream
    names = asset.expression_names
    info = {"model": name, "identity_row": samples, "seed": seed, "true_lip_gap_mm": lip_gap(asset, true_head(asset, identity))}
    for kind, shapes in (("closed_eyes", {"eyeBlink_L": 1.0, "eyeBlink_R": 1.0}),
                         ("smile", {"mouthSmile_L": 0.7, "mouthSmile_R": 0.7})):
        e = np.zeros(len(names))
        for n, w in shapes.items():
            e[names.index(n)] = w
        truth = expressive_head(asset, identity, e)
        pts = synthetic_scan(asset, truth, "head", noise=0.3, rng=7)
        write_mesh(out / f"{kind}.ply", pts)
        lms = getattr(model, "template_landmarks_", None) or model.landmarks_
        write_landmarks(out / f"{kind}_landmarks.json", list(ALIGN_LANDMARKS),
                        truth[[int(asset.face_vertices[lms[n]]) for n in ALIGN_LANDMARKS]])
        info[kind] = shapes
        print(kind, len(pts), "points")
    (out / "expressive_info.json").write_text(json.dumps(info, indent=1))
    print(info)
