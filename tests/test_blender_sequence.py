"""A sequence in Blender: ``blender_addon/batch.py --sequence`` (bpy in its own process, as in test_blender_addon.py).

Needs the ICT-FaceKit head data (``../shared/data``) and a bpy interpreter.
"""
import json
from pathlib import Path

from conftest import shared_data
from test_blender_addon import bpy_python, read_facts, run_bpy  # noqa: F401  (fixture and helpers)

import shapespace
from shapespace.io.meshes import write_ply

ROOT = Path(__file__).resolve().parents[1]
CHECK = ROOT / "tests" / "blender" / "check_sequence.py"


def test_sequence_action_on_the_head(bpy_python, tmp_path):  # noqa: F811
    """Two frames: the neutral head with an action on its 57 shape keys, a keyframe per frame at --fps, whose
    values are the frames' fitted weights; the scene's frame rate and range follow the sequence."""
    from shapespace.evaluate.head_completion import held_out_identities
    from shapespace.evaluate.sequences import sequence_frames
    ts = shapespace.load_training_set(shared_data("ict-facekit", "ict_head_mm.npz"), samples=20)
    model = shapespace.PCAModel(n_components=10).fit(ts)
    shapespace.save_model(model, tmp_path / "pca.npz")
    asset = model.require_head()
    frames, _ = sequence_frames(asset, held_out_identities(asset, 1, 20, 0)[0], 2, rng=5, n_points=15000)
    paths = []
    for i, pts in enumerate(frames):
        paths.append(tmp_path / f"take_{i:02d}.ply")
        write_ply(paths[-1], pts / 1000.0)                     # metres, as a Blender scene has them
    out = tmp_path / "out"
    proc = run_bpy(bpy_python, [ROOT / "blender_addon" / "batch.py", "--model", tmp_path / "pca.npz", "--out", out,
                                "--sequence", "--fps", "24", "--alignment", "AUTO", *paths], tmp_path, timeout=500)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "2 of 2 frames fitted; take_00_head: 2 keyframes of 57 shape keys at 24 fps" in proc.stdout
    seq = json.loads((out / "sequence.json").read_text())
    assert (out / "head.glb").is_file() and (out / "take_01.json").is_file()

    facts_path = tmp_path / "facts.json"
    f = read_facts(run_bpy(bpy_python, [CHECK, out / "sequence.blend", facts_path], tmp_path), facts_path)
    assert f["heads"] == ["take_00_head"] and f["vertices"] == 26719
    assert f["action"] == "take_00_head sequence"
    assert f["fps"] == 24.0 and f["frame_range"] == [1, 2] and f["sequence_fps"] == 24.0
    assert len(f["shape_keys"]) == 58
    for i, row in enumerate(seq["frames"]):
        values = f["values"][str(1 + i)]
        assert set(values) == set(row["expression_weights"])
        assert all(abs(values[n] - w) < 1e-5 for n, w in row["expression_weights"].items()), (i, values)
    assert any(w > 0.05 for w in seq["frames"][1]["expression_weights"].values())   # an expression, animated
