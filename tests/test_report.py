"""``shapespace bench report``: the evaluation protocol at test size (``--tiny``).

One run on synthetic faces (no data needed) and, with the shared data, one
on ICT faces with the real scans; each checks that the report files exist,
that report.json has every section with finite numbers, that the nricp
baseline appears beside both models, and that the markdown names its
command. The simulated scans are checked on their own, cheaply.
"""
import json
import math

import numpy as np
import pytest

from conftest import shared_data
from shapespace.cli import main
from shapespace.evaluate import scans_sim
from shapespace.data import synthetic

SECTIONS = ("meta", "measures", "cross_validation", "initialization", "occlusion", "noisy", "timing")


def _numbers(x, path="report"):
    """Yield (path, number) for every number in a JSON tree."""
    if isinstance(x, dict):
        for k, v in x.items():
            yield from _numbers(v, f"{path}.{k}")
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from _numbers(v, f"{path}[{i}]")
    elif isinstance(x, (int, float)) and not isinstance(x, bool):
        yield path, x


def _check_report(out, real_scans=False, conditions=("hand_eye", "glasses")):
    for name in ("report.md", "report.json", "cv_cumulative.png", "measures_global.png",
                 "measures_local.png", "occlusion_median_maps.png", "occlusion_scans.png"):
        assert (out / name).is_file(), name
    text = (out / "report.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    rep = json.loads(text)
    for s in SECTIONS:
        assert s in rep and rep[s], s
        nums = list(_numbers(rep[s]))
        assert nums, f"section {s} has no numbers"
        assert all(math.isfinite(v) for _, v in nums)
    cv = rep["cross_validation"]["v2v_mm"]
    assert set(cv) == {"pca", "wavelet", "nricp"}
    assert all(cv[m]["q80"] > 0 for m in cv)
    for section in ("occlusion", "noisy"):
        methods = {r["method"] for r in rep[section]["rows"]}
        assert methods == {"pca", "wavelet", "nricp"}, section
    init = rep["initialization"]["rows"]
    assert {r["method"] for r in init} == {"pca", "wavelet", "nricp"}
    assert {r["align"] for r in init} == {"landmarks", "auto"}
    assert {"pca", "wavelet", "nricp"} <= set(rep["timing"])
    assert rep["timing"]["nricp"]["ratio_to_nn_pass"] > 1
    assert rep["timing"]["wavelet"]["levels"]
    occ = {r["condition"] for r in rep["occlusion"]["rows"]}
    assert set(conditions) <= occ
    md = (out / "report.md").read_text()
    assert md.count("_Produced by `shapespace bench report") >= 6
    assert "nricp (no prior)" in md and "![" in md
    for fig in rep["occlusion"]["figures"] + rep["initialization"]["figures"]:
        assert (out / fig).is_file() and f"]({fig})" in md
    if real_scans:
        scans = {r["scan"] for r in init}
        assert any("DemoFace" in s for s in scans) and any("fran" in s for s in scans)
    return rep


def test_report_tiny_synthetic(tmp_path, capsys):
    out = tmp_path / "rep"
    assert main(["bench", "report", "--tiny", "--train", "synthetic", "--out", str(out)]) == 0
    rep = _check_report(out)
    assert rep["meta"]["source"].startswith("synthetic")
    assert "training = first 12" in rep["meta"]["disjointness"]
    assert "report ->" in capsys.readouterr().out


def test_report_tiny_ict_and_real_scans(tmp_path):
    npz = shared_data("ict-facekit", "ict_narrow_face_mm.npz")
    shared_data("scans", "meshmonk", "DemoFace_10K.obj")
    from shapespace.evaluate.report import PRESETS, run_report
    from dataclasses import replace
    cfg = replace(PRESETS["tiny"], real_scans=True, occlusions=("hand_eye",), baseline_occlusions=("hand_eye",))
    rep = run_report(cfg, tmp_path / "rep", source=str(npz), data_dir=npz.parents[1], quiet=True,
                     command="shapespace bench report --tiny")
    _check_report(tmp_path / "rep", real_scans=True, conditions=("hand_eye",))
    assert "rows 12..14" in rep["meta"]["disjointness"]


def test_report_errors(tmp_path, capsys):
    assert main(["bench", "report", "--tiny", "--out", str(tmp_path / "x"), "--models", "nope.npz"]) == 1
    assert "nope.npz" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["bench", "report", "--quick", "--tiny", "--out", str(tmp_path / "x")])
    assert exc.value.code == 2


@pytest.mark.parametrize("condition", scans_sim.OCCLUSIONS)
def test_occluded_scans(condition):
    ts = synthetic.training_set(2, seed=3)
    v, f = ts.shapes[0], ts.faces
    lm = {n: v[i] for n, i in ts.landmarks.items()}
    a = scans_sim.occluded_scan(v, f, lm, condition, np.random.default_rng(1), n_points=6000)
    b = scans_sim.occluded_scan(v, f, lm, condition, np.random.default_rng(1), n_points=6000)
    assert np.array_equal(a.points, b.points)                       # deterministic by seed
    share = a.unseen.mean()
    if condition == "none":
        assert share < 0.02 and not a.labels.any()
    else:
        assert 0.03 < share < 0.6
    if condition in ("glasses", "hand_eye", "hand_mouth", "hair"):
        occ = a.points[a.labels == 1]
        assert len(occ) > 300
        # the occluder replaces the face: it lies in front of the hidden vertices
        hidden = v[a.unseen]
        near = np.linalg.norm(occ[:, None, :2] - hidden[None, ::25, :2], axis=2).argmin(axis=0)
        assert np.median(occ[near, 2] - hidden[::25, 2]) > 3.0


def test_sensor_scans():
    ts = synthetic.training_set(2, seed=4)
    v, f = ts.shapes[0], ts.faces
    d = scans_sim.depth_sensor_scan(v, f, np.random.default_rng(0))
    assert 3000 < len(d.points) and 0.02 < d.unseen.mean() < 0.6
    s = scans_sim.stereo_scan(v, f, np.random.default_rng(0), n_points=8000)
    assert (s.labels == 2).mean() > 0.02 and 0.01 < s.unseen.mean() < 0.6


def test_user_scans_are_found_with_their_landmarks(tmp_path):
    import shutil
    from pathlib import Path
    from shapespace.evaluate.report import PRESETS
    from shapespace.evaluate.report.initialization import real_scans
    data = Path(__file__).resolve().parents[1] / "samples" / "data"
    shutil.copy(data / "synthetic_scan.ply", tmp_path / "a.ply")
    shutil.copy(data / "synthetic_scan_landmarks.pp", tmp_path / "a_landmarks.pp")
    shutil.copy(data / "synthetic_scan.ply", tmp_path / "b.ply")              # no landmarks
    items = real_scans(PRESETS["tiny"], None, tmp_path, None, print)
    found = {i["name"]: i["landmarks"] for i in items}
    assert set(found) == {"a.ply", "b.ply"}
    assert found["a.ply"].name == "a_landmarks.pp" and found["b.ply"] is None
    with pytest.raises(Exception, match="not a folder"):
        real_scans(PRESETS["tiny"], None, tmp_path / "a_landmarks.pp", None, print)
    (tmp_path / "empty").mkdir()
    with pytest.raises(Exception, match="no scans"):
        real_scans(PRESETS["tiny"], None, tmp_path / "empty", None, print)


def test_given_models_fix_the_held_out_identities():
    from types import SimpleNamespace
    from shapespace.evaluate.report.protocol import model_stream
    ict = SimpleNamespace(training_={"source": "../shared/data/ict-facekit/ict_narrow_face_mm.npz "
                                               "(samples=100, seed=7)"})
    assert model_stream(ict) == (100, 7)
    assert model_stream(ict, "/x/ict_narrow_face_mm.npz") == (100, 7)
    assert model_stream(ict, "/x/other.npz") is None
    assert model_stream(SimpleNamespace(training_={"source": "synthetic:60"})) is None


@pytest.mark.data
def test_expressive_scan_section(tmp_path):
    """Section 8 runs the expressive-scan rows for a model with the ICT head and names the others it skips."""
    import dataclasses
    import shapespace
    from shapespace.evaluate.report.config import PRESETS
    from shapespace.evaluate.report.markdown import _markdown_expressions
    from shapespace.evaluate.report.sections import section_expressions
    ts = shapespace.load_training_set(shared_data("ict-facekit", "ict_head_mm.npz"), samples=30, seed=0)
    headed = shapespace.PCAModel(n_components=15).fit(ts)
    plain = shapespace.PCAModel(n_components=5).fit(shapespace.load_training_set("synthetic:8"))
    cfg = dataclasses.replace(PRESETS["tiny"], expression_faces=1)
    logged = []
    res = section_expressions({"pca": headed, "wavelet": plain}, cfg, logged.append)
    assert "ICT head" in res["skipped"]["wavelet"] and list(res["rows"]) == ["pca"]
    rows = res["rows"]["pca"]
    assert rows["faces"] == 1 and rows["training_samples"] == 30
    for mode in ("fit", "none"):
        assert set(rows[mode]) == {"random", "closed_eyes", "neutral"}
        for x in rows[mode].values():
            assert np.isfinite(x["neutral_face_median_mm"]) and 0 < x["neutral_face_median_mm"] < 5
    assert rows["none"]["neutral"]["mean_weight"] == 0.0          # none fits no weights
    assert rows["fit"]["closed_eyes"]["blink_weights_min"] > rows["none"]["closed_eyes"]["blink_weights_min"]
    md = "\n".join(_markdown_expressions({"expressions": res}, "shapespace bench report"))
    assert "## 8. Expressive scans" in md and "global PCA | fit | closed_eyes" in md
    assert "local wavelet: not run, the model carries no ICT head" in md

