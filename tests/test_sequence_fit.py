"""Sequences (issue 30 item 3): ``shapespace fit-sequence``, one identity for every frame, resumable.

A synthesised take (one held-out ICT identity by construction, the first
frame neutral, then random sparse expressions, the head turning a little
from frame to frame) is fitted by the command; then a resumed run with one
report removed (as a run interrupted between two frames leaves it) and a
frame that cannot be read. The 30-frame figures are ``shapespace bench
sequence`` (docs/performance.md).
"""
import json

import numpy as np
import pygltflib
import pytest

from conftest import err_line, shared_data

import shapespace
from shapespace.cli import main
from shapespace.io.meshes import write_ply

#: the single-scan figures a frame's weights must hold (issue 30's)
WORST_USED, MEAN_ALL = 0.2, 0.05
N_FRAMES = 3


@pytest.fixture(scope="module")
def take(tmp_path_factory):
    """A PCA model with the ICT head and a 3-frame take of an identity it was not trained on."""
    from shapespace.evaluate.head_completion import held_out_identities
    from shapespace.evaluate.sequences import sequence_frames
    tmp = tmp_path_factory.mktemp("sequence")
    ts = shapespace.load_training_set(shared_data("ict-facekit", "ict_head_mm.npz"), samples=40)
    model = shapespace.PCAModel(n_components=30).fit(ts)
    shapespace.save_model(model, tmp / "pca.npz")
    asset = model.require_head()
    identity = held_out_identities(asset, 1, 40, 0)[0]
    frames, truth = sequence_frames(asset, identity, N_FRAMES, rng=3, n_points=20000)
    folder = tmp / "frames"
    folder.mkdir()
    for i, pts in enumerate(frames):
        write_ply(folder / f"frame_{i:03d}.ply", pts)
    out = tmp / "out"
    code = main(["fit-sequence", str(tmp / "pca.npz"), str(folder), "--out", str(out), "--head",
                 str(out / "head.glb"), "--fps", "24"])
    # the single-scan figures of these frames: each fitted alone (identity, expression and pose)
    plain = {i: shapespace.fit(model, folder / f"frame_{i:03d}.ply", expression="fit").expression_weights
             for i in range(1, N_FRAMES)}
    return {"tmp": tmp, "model": tmp / "pca.npz", "frames": folder, "out": out, "truth": truth,
            "asset": asset, "code": code, "plain": plain}


def _report(take, name="sequence.json"):
    return json.loads((take["out"] / name).read_text())


def test_one_identity_an_expression_per_frame(take):
    assert take["code"] == 0
    seq = _report(take)
    assert seq["counts"] == {"ok": N_FRAMES, "skipped": 0, "failed": 0, "not run": 0}
    assert seq["neutral_frame"]["index"] == 0 and seq["fps"] == 24.0
    reports = [json.loads((take["out"] / f"frame_{i:03d}.json").read_text()) for i in range(N_FRAMES)]
    first = np.array(reports[0]["params"])
    for i, rep in enumerate(reports[1:], 1):
        assert rep["settings"]["identity"] == "held"
        assert np.array_equal(np.array(rep["params"]), first)              # the same identity, exactly
        assert rep["settings"]["alignment"]["tracked_from"] == i - 1       # no automatic search after frame 0
        assert (take["out"] / f"frame_{i:03d}.ply").is_file()
    from shapespace.evaluate.sequences import weight_errors
    for i, row in enumerate(seq["frames"]):
        assert row["frame"] == i and row["time_s"] == pytest.approx(i / 24.0)
        assert row["expression_weights"] == reports[i]["expression_weights"]
        errors = weight_errors(take["asset"], take["truth"][i], row["expression_weights"])
        alone = weight_errors(take["asset"], take["truth"][i], take["plain"].get(i, {}))
        # within the single-scan figures: the issue's, or those of the frame fitted alone where they are worse
        assert errors["worst_used"] <= max(WORST_USED, alone["worst_used"] + 0.05), (i, errors, alone)
        assert errors["mean"] <= max(MEAN_ALL, alone["mean"] + 0.01), (i, errors, alone)
    t = seq["timings_s"]
    assert t["other_frames"] == N_FRAMES - 1 and t["other_frames_mean_s"] > 0
    csv = (take["out"] / "sequence.csv").read_text().splitlines()
    assert len(csv) == 1 + N_FRAMES and len(csv[0].split(",")) == 10 + 57


def test_head_glb_animates_the_weights(take):
    """One glTF animation: a keyframe per frame at i / fps, the frames' weights on every part's morph targets."""
    seq = _report(take)
    g = pygltflib.GLTF2().load(str(take["out"] / "head.glb"))
    assert len(g.animations) == 1
    anim = g.animations[0]
    assert anim.channels and all(c.target.path == "weights" for c in anim.channels)
    sampler = anim.samplers[anim.channels[0].sampler]
    blob = g.binary_blob()

    def read(index, width):
        acc = g.accessors[index]
        view = g.bufferViews[acc.bufferView]
        start = (view.byteOffset or 0) + (acc.byteOffset or 0)
        return np.frombuffer(blob, np.float32, acc.count * width, start).reshape(acc.count, width)

    times = read(sampler.input, 1).ravel()
    assert np.allclose(times, np.arange(N_FRAMES) / 24.0)
    node = g.nodes[anim.channels[0].target.node]
    names = g.meshes[node.mesh].extras["targetNames"]
    weights = read(sampler.output, 1).reshape(N_FRAMES, len(names))
    expected = np.array([[row["expression_weights"][n] for n in names] for row in seq["frames"]])
    assert np.allclose(weights, expected, atol=1e-6)


def test_resume_and_a_failed_frame(take, capsys):
    """A resumed run fits only the frame whose report is missing (an interrupted run continues); a frame
    that cannot be read is one line naming it, the others go on, and the exit status says so."""
    out = take["out"]
    kept = {n: (out / n).stat().st_mtime_ns for n in ("frame_000.json", "frame_001.json")}
    (out / "frame_002.json").unlink()
    broken = take["frames"] / "frame_003.ply"
    broken.write_text("ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    try:
        capsys.readouterr()
        code = main(["fit-sequence", str(take["model"]), str(take["frames"]), "--out", str(out), "--head",
                     str(out / "head.glb"), "--fps", "24", "--resume"])
    finally:
        broken.unlink()
    printed = capsys.readouterr().out
    assert code == 1
    seq = _report(take)
    assert seq["counts"] == {"ok": 1, "skipped": 2, "failed": 1, "not run": 0}
    assert {n: (out / n).stat().st_mtime_ns for n in kept} == kept          # not written again
    bad = seq["frames"][3]
    assert bad["status"] == "failed" and bad["error"].startswith(str(broken)) and "\n" not in bad["error"]
    assert f"frame 3: failed {broken}" in printed
    assert json.loads((out / "frame_002.json").read_text())["settings"]["identity"] == "held"
    assert seq["head"]["frames"] == [0, 1, 2]                               # the failed frame: no keyframe


def test_refusals_before_any_fit(take, tmp_path, capsys):
    out = tmp_path / "o"
    for args, words in ((["--neutral-frame", "7"], "neutral frame must be within 0..2"),
                        (["--head", str(tmp_path / "head.obj")], "name it *.glb"),
                        (["--fps", "0"], "fps must be > 0"),
                        (["--align", "landmarks"], "align='landmarks' needs landmark files"),
                        (["--expression", "none"], "nothing but their pose")):
        assert main(["fit-sequence", str(take["model"]), str(take["frames"]), "--out", str(out), *args]) == 1
        assert words in err_line(capsys)
        assert not list(out.glob("*.json"))
