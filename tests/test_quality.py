"""The fit-quality verdict: each reason on a fit made to show it, and no reason on good fits."""
import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import shared_data
from shapespace.align.similarity import Similarity
from shapespace.fitting import DEFAULT_LANDMARKS
from shapespace.fitting.quality import QualityThresholds, assess, mirror_name, summary_line
from shapespace.fitting.result import FitResult


def _strict(text):
    """json.loads that refuses NaN and infinities (they are not JSON)."""
    def refuse(name):
        raise ValueError(f"not JSON: {name}")
    return json.loads(text, parse_constant=refuse)


def _result(distances, landmarks=None, scale=1.0, align="auto"):
    """A FitResult carrying only what the verdict reads (mm scan, identity pose)."""
    d = np.asarray(distances, dtype=np.float64)
    n = len(d)
    return FitResult(kind="pca", vertices=np.zeros((n, 3)), vertices_model=np.zeros((n, 3)),
                     faces=np.zeros((0, 3), int), params=np.zeros(3),
                     transform=Similarity(scale, np.eye(3), np.zeros(3)), distances=d,
                     landmarks=dict(landmarks or {}), settings={"alignment": {"method": align}})


# a face's eight landmarks, mm (roughly an adult face)
EIGHT = {"right_eye_outer": [-45, 35, 0], "right_eye_inner": [-15, 35, 5], "left_eye_inner": [15, 35, 5],
         "left_eye_outer": [45, 35, 0], "nose_tip": [0, 0, 30], "mouth_right": [-25, -30, 8],
         "mouth_left": [25, -30, 8], "chin": [0, -65, 5]}


def _landmark_case(scan_of):
    """Fitted landmarks EIGHT, scan landmarks relabelled by ``scan_of`` (name -> the name whose point it gets)."""
    names = list(EIGHT)
    fitted = {n: np.array(p, float) for n, p in EIGHT.items()}
    scan = np.array([fitted[scan_of.get(n, n)] + [0.3, 0, 0] for n in names])
    mean = np.array([fitted[n] for n in names])
    return _result(np.full(100, 0.5), fitted, align="landmarks"), names, scan, mean


def test_good_fit_is_ok():
    q = assess(*_landmark_case({}))
    assert q["verdict"] == "ok" and q["reasons"] == []
    assert q["measures"]["coverage"] == 1.0 and q["measures"]["covered_rms_mm"] == pytest.approx(0.5)  # distances
    assert summary_line(q) == "ok"


def test_reason_coverage():
    q = assess(_result(np.r_[np.full(30, 1.0), np.full(70, 40.0)]))
    assert q["verdict"] == "poor" and len(q["reasons"]) == 1
    assert "only 30 % of the model is within tau (10 mm)" in q["reasons"][0]
    q = assess(_result(np.full(50, 90.0), align="none"))
    assert q["reasons"][0].startswith("no model vertex is within tau")
    assert "--align none needs a scan already in the model's frame" in q["reasons"][0]
    assert q["measures"]["covered_rms_mm"] is None                 # no value, not NaN


def test_reason_energy_per_covered_vertex():
    q = assess(_result(np.full(100, 6.0)))                         # 6 mm RMS > 0.4 tau
    assert q["verdict"] == "poor"
    assert q["reasons"] == ["the covered part of the model is 6.0 mm RMS from the scan (more than 4.0 mm): "
                            "the fit crosses the surface instead of following it"]
    assert q["measures"]["energy_per_covered_vertex_mm2"] == pytest.approx(36.0)
    assert assess(_result(np.full(100, 3.5)))["verdict"] == "ok"


def test_reason_scale():
    for scale, word in ((0.001, "0.00"), (2.5, "2.50")):       # e.g. a metre scan read as mm
        q = assess(_result(np.full(100, 0.5), scale=scale))
        assert q["verdict"] == "poor" and f"scaled by {word}" in q["reasons"][0]
        assert "wrong units" in q["reasons"][0]


def test_reason_one_landmark_wrong():
    res, names, scan, mean = _landmark_case({})
    scan[names.index("chin")] += [0, 0, 25]                   # chin marked 25 mm off
    q = assess(res, names, scan, mean)
    assert q["reasons"] == ["landmark chin is 25 mm from its model point after the fit: wrong order or wrong name?"]


def test_reason_swapped_pair():
    q = assess(*_landmark_case({"mouth_left": "mouth_right", "mouth_right": "mouth_left"}))
    assert q["verdict"] == "poor"
    assert q["measures"]["swapped_landmarks"] == [["mouth_right", "mouth_left"]]
    assert q["reasons"] == ["landmarks mouth_right and mouth_left look swapped: they are 50 and 50 mm from "
                            "their own model points after the fit, each near the other's"]


def test_reason_mirrored():
    mirror = {n: mirror_name(n) for n in EIGHT}
    q = assess(*_landmark_case(mirror))
    assert q["measures"]["mirrored_landmarks"] is True
    assert q["reasons"][0].startswith("the landmarks look mirrored (the subject's left and right exchanged")


def test_mirror_names():
    assert [mirror_name(n) for n in ("36", "45", "8", "30", "48", "mouth_right", "right_eye_inner", "chin")] == \
        ["45", "36", "8", "30", "54", "mouth_left", "left_eye_inner", "chin"]


def test_thresholds_are_settable():
    q = assess(_result(np.full(100, 3.0)), thresholds=QualityThresholds(max_covered_rms_fraction_of_tau=0.2))
    assert q["verdict"] == "poor" and q["thresholds"]["max_covered_rms_fraction_of_tau"] == 0.2


def test_report_is_strict_json_in_degenerate_cases(tmp_path):
    """No model vertex within tau, no finite distance at all, NaN in the settings: null, never NaN."""
    cases = {"coverage0": _result(np.full(20, 50.0)), "no_distance": _result(np.full(20, np.nan)),
             "empty": _result(np.zeros(0))}
    cases["nan_settings"] = _result(np.full(20, 1.0))
    cases["nan_settings"].settings["alignment"].update(inlier_fraction=float("nan"), icp_rms_mm=float("inf"))
    cases["nan_settings"].energy["final"] = float("nan")
    for name, res in cases.items():
        res.quality = assess(res)
        path = tmp_path / f"{name}.json"
        res.save_report(path)
        report = _strict(path.read_text())
        assert report["quality"]["verdict"] == "poor" or name == "nan_settings"
    assert _strict((tmp_path / "coverage0.json").read_text())["covered_surface_distance_mm"]["median"] is None
    assert _strict((tmp_path / "nan_settings.json").read_text())["energy"]["final"] is None


# ------------------------------------------------------------------ real fits
@pytest.fixture(scope="module")
def ict_case(tmp_path_factory):
    """A held-out ICT face as a posed mesh scan with its 68 landmarks, and a PCA model of 100 others."""
    import shapespace
    from scipy.spatial.transform import Rotation
    from shapespace.data import load_training_set
    from shapespace.io.meshes import write_ply
    ict = shared_data("ict-facekit", "ict_narrow_face_mm.npz")
    tmp = tmp_path_factory.mktemp("quality")
    ts = load_training_set(ict, samples=102, seed=0)
    model = shapespace.PCAModel(n_components=30).fit(ts.subset(np.arange(100)))
    shapespace.save_model(model, tmp / "ict_pca.npz")
    rot = Rotation.from_euler("xyz", [10, 25, -5], degrees=True).as_matrix()
    posed = ts.shapes[101] @ rot.T + [20.0, -30.0, 400.0]
    write_ply(tmp / "face.ply", posed, ts.faces)
    lm = posed[[ts.landmarks[str(i)] for i in range(68)]]
    return tmp, model, lm


def _write_68(path, points):
    from shapespace.io.landmarks import write_landmarks
    write_landmarks(path, [str(i) for i in range(68)], points)
    return path


def _mirror_perm():
    return [int(mirror_name(str(i))) for i in range(68)]


@pytest.mark.data
def test_ict_68_landmarks_verdicts(ict_case):
    """The issue's cases on a held-out ICT face: right order ok; mirrored, shifted, swapped ones poor."""
    import shapespace
    tmp, model, lm = ict_case
    files = {"ok": lm, "mirrored": lm[_mirror_perm()], "shifted": np.roll(lm, -1, axis=0),
             "swapped": lm[[54 if i == 48 else 48 if i == 54 else i for i in range(68)]]}
    q = {k: shapespace.fit(model, tmp / "face.ply", landmarks=_write_68(tmp / f"{k}.csv", v)).quality
         for k, v in files.items()}
    for k, v in q.items():
        print(k, summary_line(v))
    assert q["ok"]["verdict"] == "ok"
    assert any(r.startswith("the landmarks look mirrored") for r in q["mirrored"]["reasons"])
    assert any("the file's numbers are off by +1 (numbered from 1 instead of 0" in r for r in q["shifted"]["reasons"])
    assert q["swapped"]["reasons"] == [r for r in q["swapped"]["reasons"] if "48 and 54 look swapped" in r]
    assert q["swapped"]["measures"]["swapped_landmarks"] == [["48", "54"]]


@pytest.mark.data
def test_real_scans_are_ok(tmp_path):
    """No false alarm on the shared real scans: DemoFace with its 5 landmarks and automatically, fran (metres)."""
    import shapespace
    from shapespace.data import load_training_set
    ts = load_training_set(shared_data("ict-facekit", "ict_narrow_face_mm.npz"), samples=60, seed=0)
    model = shapespace.PCAModel(n_components=20).fit(ts)
    demo = shared_data("scans", "meshmonk", "DemoFace_10K.obj")
    names = ["right_eye_inner", "left_eye_inner", "nose_tip", "mouth_right", "mouth_left"]
    fits = {"demo landmarks": shapespace.fit(model, demo, landmarks=demo.with_name("DemoFaceLandmarks.csv"),
                                             model_landmarks=names),
            "demo auto": shapespace.fit(model, demo, align="auto"),
            "fran auto": shapespace.fit(model, shared_data("scans", "fran", "fran_cut.vtk"), align="auto")}
    for k, r in fits.items():
        print(k, summary_line(r.quality), r.quality["measures"]["coverage"], r.quality["measures"]["covered_rms_mm"])
        assert r.quality["verdict"] == "ok", (k, r.quality["reasons"])


def test_cli_warns_and_strict_refuses(cli_models, tmp_path, capsys):
    """A poor fit: one warning line on stderr and exit 0; with --strict an error, exit 1, nothing written."""
    from shapespace import synth
    from shapespace.cli import main
    from shapespace.io.landmarks import write_landmarks
    from shapespace.io.meshes import write_ply
    pca, _ = cli_models
    scan = synth.scan(synth.random_identity(np.random.default_rng(5), scale=0.5), seed=5, n_points=8000)
    write_ply(tmp_path / "scan.ply", scan["points"])
    swapped = [n if n not in ("mouth_left", "mouth_right") else
               {"mouth_left": "mouth_right", "mouth_right": "mouth_left"}[n] for n in DEFAULT_LANDMARKS]
    write_landmarks(tmp_path / "lm.csv", list(DEFAULT_LANDMARKS), [scan["landmarks"][n] for n in swapped])
    args = ["fit", str(pca), str(tmp_path / "scan.ply"), "--landmarks", str(tmp_path / "lm.csv"),
            "-o", str(tmp_path / "fit.ply"), "--report", str(tmp_path / "fit.json")]
    capsys.readouterr()
    assert main(args) == 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("shapespace: warning: ")
    assert "poor fit: landmarks mouth_right and mouth_left look swapped" in err
    report = _strict((tmp_path / "fit.json").read_text())
    assert report["quality"]["verdict"] == "poor"
    assert report["quality"]["measures"]["swapped_landmarks"] == [["mouth_right", "mouth_left"]]

    strict = [a.replace("fit.", "strict.") for a in args] + ["--strict"]
    assert main(strict) == 1
    err = capsys.readouterr().err
    assert err.startswith("shapespace: error: ") and err.count("\n") == 1
    assert "poor fit: landmarks mouth_right and mouth_left look swapped" in err and "--strict" in err
    assert not (tmp_path / "strict.ply").exists() and not (tmp_path / "strict.json").exists()


def test_cli_plane_with_align_none(cli_models, tmp_path):
    """--align none on a plane: exit 0, a warning, a strict-JSON report (null, not NaN), no 'nan mm' printed."""
    from shapespace.io.meshes import write_ply
    pca, _ = cli_models
    g = np.mgrid[-100:100:2.0, -100:100:2.0].reshape(2, -1).T
    write_ply(tmp_path / "plane.ply", np.c_[g, np.full(len(g), 300.0)])
    proc = subprocess.run([sys.executable, "-m", "shapespace", "fit", str(pca), str(tmp_path / "plane.ply"),
                           "--align", "none", "-o", str(tmp_path / "fit.ply"), "--report", str(tmp_path / "fit.json")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "nan" not in proc.stdout.lower()
    assert "shapespace: warning:" in proc.stderr and "no model vertex is within tau" in proc.stderr
    report = _strict((tmp_path / "fit.json").read_text())
    assert report["coverage"] == 0.0 and report["covered_surface_distance_mm"]["median"] is None
