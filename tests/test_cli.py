"""The command line: every command runs, every error is one line and exit status 1."""
import json
import subprocess
import sys

import numpy as np
import pytest
import shapespace

from conftest import err_line
from shapespace.cli import main


def _err_line(capsys):
    return err_line(capsys)


@pytest.fixture
def models(cli_models):
    return cli_models


def test_train_info_sample_export(models, tmp_path, capsys):
    pca, wav = models
    capsys.readouterr()
    assert main(["info", str(pca)]) == 0
    out = capsys.readouterr().out
    assert "pca model" in out and "compactness" in out and "C(10)" in out
    assert main(["info", "--json", str(wav)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["kind"] == "wavelet" and info["grid"] == "49x33" and info["levels"] == 4
    for model in (pca, wav):
        out_ply = tmp_path / f"{model.stem}_sample.ply"
        assert main(["sample", str(model), "-o", str(out_ply), "--seed", "3", "--sigma", "0.5"]) == 0
        assert out_ply.stat().st_size > 1000
    assert main(["export", str(pca), "--out", str(tmp_path / "exp"), "--component", "0", "-k", "3"]) == 0
    assert sorted(p.name for p in (tmp_path / "exp").iterdir()) == [
        "component0_minus3sigma.ply", "component0_plus3sigma.ply", "mean.ply"]


def test_variance_option(tmp_path, capsys):
    out = tmp_path / "v.npz"
    assert main(["train", "synthetic:20", "-o", str(out), "--variance", "0.9"]) == 0
    capsys.readouterr()
    assert main(["info", "--json", str(out)]) == 0
    assert json.loads(capsys.readouterr().out)["compactness"] >= 0.9


def test_stats_writes_figure_and_json(tmp_path, capsys):
    fig, js = tmp_path / "fig8.png", tmp_path / "stats.json"
    assert main(["stats", "synthetic:12", "--n-samples", "50", "--figure", str(fig), "--json", str(js)]) == 0
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads(js.read_text())
    assert data["compactness"]["mean"][-1] == pytest.approx(1.0)


def test_fit_and_report(models, tmp_path, capsys):
    from shapespace import synth
    from shapespace.fitting import DEFAULT_LANDMARKS
    from shapespace.io.landmarks import write_landmarks
    from shapespace.io.meshes import write_ply
    scan = synth.scan(synth.random_identity(np.random.default_rng(5), scale=0.5), seed=5, n_points=8000)
    scan_path, lm_path = tmp_path / "scan.ply", tmp_path / "lm.txt"
    write_ply(scan_path, scan["points"])
    write_landmarks(lm_path, None, np.array([scan["landmarks"][n] for n in DEFAULT_LANDMARKS]))
    for model in models:
        out, rep = tmp_path / f"{model.stem}_fit.ply", tmp_path / f"{model.stem}.json"
        args = ["fit", str(model), str(scan_path), "--landmarks", str(lm_path), "-o", str(out),
                "--report", str(rep), "--samples", "11"]
        if model.stem == "wavelet":
            args += ["--max-level", "2", "--template-output", str(tmp_path / "template.ply"),
                     "--params", str(tmp_path / "params.npz")]
        assert main(args) == 0
        report = json.loads(rep.read_text())
        assert set(report["landmarks"]) >= set(DEFAULT_LANDMARKS)
        assert report["scan"]["units"] == "mm"
        assert report["surface_distance_mm"]["median"] < 1.5
    assert (tmp_path / "template.ply").is_file()
    with np.load(tmp_path / "params.npz", allow_pickle=False) as data:
        assert data["params"].shape == (3 * 49 * 33,) and data["transform"].shape == (4, 4)


def test_bench_fit(models, tmp_path, capsys):
    js = tmp_path / "bench.json"
    assert main(["bench", "fit", str(models[0]), "--points", "5000", "--repeat", "1", "--json", str(js)]) == 0
    row = json.loads(js.read_text())[0]
    assert row["ratio_to_nn_pass"] > 1 and row["nn_queries"] > 0


@pytest.mark.parametrize("argv, message", [
    (["info", "missing.npz"], "no such model file"),
    (["train", "synthetic:x", "-o", "m.npz"], "synthetic source needs a count"),
    (["train", "synthetic:10", "-o", "nofolder/m.npz"], "does not exist"),
    (["train", "synthetic:10", "-o", "m.npz", "--kind", "wavelet", "--base", "5by7"], "--base"),
    (["train", "synthetic:10", "-o", "m.npz", "--components", "50"], None),
])
def test_errors_are_one_line(argv, message, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code = main(argv)
    if message is None:      # components are capped at T-1 for small sets: not an error
        assert code == 0
        return
    assert code == 1
    assert message in _err_line(capsys)
    assert not (tmp_path / "m.npz").exists()


def test_fit_errors(models, tmp_path, capsys):
    pca = str(models[0])
    pts = tmp_path / "p.xyz"
    np.savetxt(pts, np.random.default_rng(0).normal(size=(500, 3)) * 50)
    out = tmp_path / "o.ply"
    assert main(["fit", pca, str(pts), "-o", str(out), "--align", "landmarks"]) == 1
    assert "--landmarks" in _err_line(capsys)
    assert main(["fit", pca, str(pts), "-o", str(out)]) == 1          # default: auto without landmarks
    assert "automatic alignment" in _err_line(capsys)
    lm = tmp_path / "lm.txt"
    lm.write_text("0 0 0\n1 1 1\n")
    assert main(["fit", pca, str(pts), "-o", str(out), "--landmarks", str(lm),
                 "--model-landmarks", "nose_tip,chin,mouth_left"]) == 1
    assert "2 scan landmarks for 3 model landmarks" in _err_line(capsys)
    assert main(["fit", pca, str(pts), "-o", str(out), "--align", "none", "--max-level", "2"]) == 1
    assert "wavelet models only" in _err_line(capsys)
    assert main(["fit", pca, str(pts), "-o", str(out), "--align", "none", "--max-evals", "-1"]) == 1
    assert "--max-evals must be >= 0, got -1" in _err_line(capsys)
    assert not out.exists()


def test_global_fit_optimisers(models):
    """Gauss-Newton alone by default; --gauss-newton 0 is the paper's L-BFGS-B; --max-evals adds a polish."""
    model = shapespace.load_model(models[0])
    truth = model.sample(rng=3, sigma=0.5)
    runs = {"default": {}, "paper": {"gauss_newton": 0}, "polish": {"max_evals": 4}}
    res = {k: shapespace.fit(model, truth, align="none", units="mm", detail=False, **kw) for k, kw in runs.items()}
    assert res["default"].stats["evaluations"] == 0 and res["default"].stats["gauss_newton_iterations"] >= 2
    assert res["paper"].stats["gauss_newton_iterations"] == 0 and res["paper"].stats["evaluations"] > 5
    assert 1 <= res["polish"].stats["evaluations"] <= 6
    medians = [r.distance_stats()["median"] for r in res.values()]        # measured: 0.337 mm for all three
    assert max(medians) < 0.5 and max(medians) < 1.01 * min(medians), medians
    stages = []                                   # a bad max_evals is refused before any stage runs
    with pytest.raises(shapespace.ShapespaceError, match="max_evals must be >= 0, got -1"):
        shapespace.fit(model, truth, align="none", units="mm", max_evals=-1, progress=lambda *a: stages.append(a))
    assert not stages


def test_console_script_and_debug(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "shapespace.cli", "info", str(tmp_path / "x.npz")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "shapespace.cli", "--debug", "info", str(tmp_path / "x.npz")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and "Traceback" in proc.stderr


def test_demo_runs_on_a_fresh_machine(tmp_path):
    from shapespace.demo import run_demo
    summary = run_demo(tmp_path / "demo", verbose=False, n_train=30)
    assert {"pca", "wavelet"} <= set(summary)
    for kind in ("pca", "wavelet"):
        assert summary[kind]["surface_median_mm"] < 1.0
        assert (tmp_path / "demo" / f"fit_{kind}.ply").is_file()
        assert (tmp_path / "demo" / f"fit_{kind}.png").is_file()


def test_wavelet_stats_and_variability_figure(tmp_path, capsys):
    fig, js = tmp_path / "fig3.png", tmp_path / "w.json"
    assert main(["stats", "--kind", "wavelet", "synthetic:10", "--levels", "3", "--n-samples", "20",
                 "--figure", str(fig), "--ply-prefix", str(tmp_path / "var"), "--json", str(js)]) == 0
    data = json.loads(js.read_text())
    assert data["compactness_by_level"]["mean"][-1] == pytest.approx(1.0)
    assert data["generalization_by_level"]["mean"][-1] == pytest.approx(0.0, abs=1e-9)
    assert fig.read_bytes()[:4] == b"\x89PNG"
    assert len(list(tmp_path.glob("var_level*.ply"))) == 3


@pytest.fixture(scope="module")
def ict_demoface(tmp_path_factory):
    """A PCA model of 40 ICT identities (file), the ICT npz, the DemoFace scan and its landmarks."""
    from conftest import shared_data
    npz = shared_data("ict-facekit", "ict_narrow_face_mm.npz")
    model = tmp_path_factory.mktemp("ict") / "ict.npz"
    assert main(["train", str(npz), "-o", str(model), "--samples", "40"]) == 0
    return (model, npz, shared_data("scans", "meshmonk", "DemoFace_10K.obj"),
            shared_data("scans", "meshmonk", "DemoFaceLandmarks.csv"))


def test_bench_accuracy_on_real_data(ict_demoface, tmp_path, capsys):
    model, npz, scan, lm = ict_demoface
    js = tmp_path / "acc.json"
    assert main(["bench", "accuracy", str(model), "--ict", str(npz), "--scan", str(scan),
                 "--landmarks", str(lm), "--model-landmarks",
                 "right_eye_inner,left_eye_inner,nose_tip,mouth_right,mouth_left", "--json", str(js)]) == 0
    row = json.loads(js.read_text())[0]
    assert row["ict_heldout_v2v_mm"]["mean"] < 3.0
    assert row["scan_auto_surface_mm"]["median"] < 1.5
    assert np.mean(row["scan_auto_landmark_mm"]) < 8.0


def test_fit_with_evaluation_landmarks(ict_demoface, tmp_path, capsys):
    model, _, scan, lm = ict_demoface
    rep = tmp_path / "r.json"
    assert main(["fit", str(model), str(scan), "--align", "auto", "-o", str(tmp_path / "f.ply"),
                 "--eval-landmarks", str(lm), "--eval-model-landmarks",
                 "right_eye_inner,left_eye_inner,nose_tip,mouth_right,mouth_left", "--report", str(rep)]) == 0
    errs = json.loads(rep.read_text())["stats"]["landmark_errors_mm"]
    assert errs["stats"]["n"] == 5 and errs["stats"]["mean"] < 8.0
    assert main(["fit", str(model), str(scan), "--align", "auto", "-o", str(tmp_path / "g.ply"),
                 "--eval-landmarks", str(lm)]) == 1
    assert "--eval-model-landmarks" in capsys.readouterr().err
    assert not (tmp_path / "g.ply").exists()


def test_bench_occlusion(tmp_path, capsys):
    from conftest import shared_data
    npz = shared_data("ict-facekit", "ict_narrow_face_mm.npz")
    model = tmp_path / "ict.npz"
    assert main(["train", str(npz), "-o", str(model), "--samples", "40", "--components", "20"]) == 0
    js, fig = tmp_path / "occ.json", tmp_path / "cum.png"
    assert main(["bench", "occlusion", str(model), "--ict", str(npz), "--faces", "1", "--points", "8000",
                 "--conditions", "none,half", "--json", str(js), "--figure", str(fig)]) == 0
    rows = {r["condition"]: r for r in json.loads(js.read_text())}
    assert rows["none"]["v2v"]["mean"] < rows["half"]["v2v"]["mean"] < 8.0
    assert fig.read_bytes()[:4] == b"\x89PNG"
    assert main(["bench", "occlusion", str(model), "--ict", str(npz), "--conditions", "hat"]) == 1
    assert "unknown condition 'hat'" in capsys.readouterr().err


def test_more_bad_fit_arguments(models, tmp_path, capsys):
    pca, wav = map(str, models)
    scan = str(tmp_path / "s.xyz")
    np.savetxt(scan, np.random.default_rng(1).normal(size=(300, 3)) * 50)
    assert main(["fit", wav, scan, "--align", "none", "--max-level", "9", "-o", str(tmp_path / "o.ply")]) == 1
    assert "--max-level must be within 0..3" in _err_line(capsys)
    assert main(["fit", pca, scan, "--align", "none", "-o", str(tmp_path)]) == 1
    assert "is a folder" in _err_line(capsys)
    assert main(["fit", scan, scan, "--align", "none", "-o", str(tmp_path / "o.ply")]) == 1
    assert "not an .npz archive" in _err_line(capsys)
    assert main(["fit", pca, scan, "--align", "none", "-o", str(tmp_path / "o.ply"),
                 "--template-output", str(tmp_path / "t.ply")]) == 1
    assert "wavelet models only" in _err_line(capsys)
    assert not (tmp_path / "o.ply").exists() and not (tmp_path / "t.ply").exists()


@pytest.mark.parametrize("argv", [["info", "{pca}", "--landmarks"], ["info", "{pca}", "--json"], ["fit", "--help"], []])
def test_closed_pipe_ends_quietly(models, argv):
    """``shapespace info MODEL --landmarks | head``: the reader goes away; no traceback, the SIGPIPE status."""
    argv = [a.format(pca=models[0]) for a in argv]
    proc = subprocess.Popen([sys.executable, "-m", "shapespace", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    proc.stdout.close()                       # before the command writes anything
    err = proc.stderr.read().decode()
    rc = proc.wait(timeout=120)
    assert err == "", err
    assert rc in (0, 141)


def test_core_hints_name_the_front_ends_input(tmp_path, models):
    """The same core message names --model-landmarks here, the filter parameter in MeshLab, vertex groups in Blender."""
    import shapespace
    from shapespace.errors import using_front_end
    model = shapespace.load_model(models[0])
    lm = tmp_path / "nine.txt"
    np.savetxt(lm, np.random.default_rng(0).normal(size=(9, 3)) * 30)
    got = {}
    for front in ("cli", "meshlab", "blender"):
        with using_front_end(front), pytest.raises(shapespace.ShapespaceError) as err:
            shapespace.fit(model, np.random.default_rng(1).normal(size=(500, 3)) * 40, landmarks=lm)
        got[front] = str(err.value)
    assert "--model-landmarks on the command line" in got["cli"]
    assert "the filter's 'model_landmarks' parameter" in got["meshlab"] and "command line" not in got["meshlab"]
    assert "vertex group names on the scan" in got["blender"] and "command line" not in got["blender"]
