"""``shapespace batch`` and ``shapespace.batch.fit_many``: real (small) fits on local worker processes.

Inputs: a 10-component PCA model of ``synthetic:40``, posed noisy synthetic
scans (landmarks beside the scan, in ``--landmarks-dir``, or none: automatic
alignment), a broken PLY, and the shared real scans (DemoFace in mm with
its 5 landmarks, fran in metres, automatic) when ``../shared/data`` exists.
"""
import contextlib
import csv
import io
import json
import multiprocessing
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import shapespace
from shapespace import synth
from shapespace.align.similarity import axis_angle_matrix
from shapespace.batch import find_landmarks, find_scans, fit_many
from shapespace.batch import plan
from shapespace.cli import main
from shapespace.errors import ShapespaceError
from shapespace.fitting import DEFAULT_LANDMARKS
from shapespace.io.landmarks import write_landmarks
from shapespace.io.meshes import read_ply_vertex_data, write_ply

from conftest import DATA, ROOT, shared_data

DEMO_NAMES = "right_eye_inner,left_eye_inner,nose_tip,mouth_right,mouth_left"


# ------------------------------------------------------------------ inputs
def train_model(path) -> Path:
    ts = shapespace.load_training_set("synthetic:40")
    shapespace.save_model(shapespace.PCAModel(n_components=10).fit(ts), path)
    return Path(path)


def synthetic_scan(folder, stem, seed, landmarks="pp", n_points=4000, unit_mm=1.0) -> Path:
    """A posed, noisy synthetic point cloud ``<stem>.ply`` and its landmarks ``<stem>.<landmarks>``,
    in units of ``unit_mm`` millimetres (1000: metres)."""
    identity = synth.random_identity(np.random.default_rng(seed), scale=0.8)
    pose = (1.0, axis_angle_matrix(np.array([0.0, 1.0, 0.0]), np.deg2rad(4.0 * seed)),
            np.array([5.0, 0.0, 20.0]))
    scan = synth.scan(identity, seed=seed, n_points=n_points, noise_mm=0.3, pose=pose)
    path = Path(folder) / f"{stem}.ply"
    write_ply(path, scan["points"] / unit_mm)
    if landmarks:
        names = list(DEFAULT_LANDMARKS)
        write_landmarks(Path(folder) / f"{stem}.{landmarks}", names,
                        np.array([scan["landmarks"][n] for n in names]) / unit_mm)
    return path


def real_data_present() -> bool:
    if os.environ.get("SHAPESPACE_REQUIRE_DATA") == "1":
        return True               # shared_data() fails loudly when it is missing
    return (DATA / "scans").is_dir()


def make_inputs(root, n_synthetic=4, real=None):
    """``root/scans``: synthetic scans (syn0's landmarks in ``root/lm``, the last without landmarks),
    a broken PLY and links to the real scans; returns (scans, lm, expected name -> (status, align, units))."""
    scans, lm = Path(root) / "scans", Path(root) / "lm"
    scans.mkdir(parents=True)
    lm.mkdir()
    expected = {}
    for i in range(n_synthetic):
        kind = None if i == n_synthetic - 1 else "pp"
        p = synthetic_scan(scans, f"syn{i}", seed=i + 1, landmarks=kind)
        if i == 0:
            os.replace(scans / "syn0.pp", lm / "syn0.pp")
        expected[p.name] = ("ok", "auto" if kind is None else "landmarks", "mm")
    synthetic_scan(scans, "metres", seed=9, unit_mm=1000.0)              # units inferred: m
    expected["metres.ply"] = ("ok", "landmarks", "m")
    (scans / "broken.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    expected["broken.ply"] = ("failed", None, None)
    if real_data_present() if real is None else real:
        demo = shared_data("scans", "meshmonk", "DemoFace_10K.obj")
        fran = shared_data("scans", "fran", "fran_cut.vtk")
        (scans / demo.name).symlink_to(demo)
        (lm / "DemoFace_10K.csv").symlink_to(demo.parent / "DemoFaceLandmarks.csv")
        (scans / fran.name).symlink_to(fran)
        expected[demo.name] = ("ok", "landmarks", "mm")
        # a half face in metres, aligned automatically to a synthetic model: fitted, or refused by
        # the alignment's checks with a one-line error (either way the batch goes on)
        expected[fran.name] = ("ok or alignment failure", "auto", "m")
    return scans, lm, expected


def read_summary(out) -> dict:
    with open(Path(out) / "summary.csv", encoding="utf-8") as fh:
        return {Path(r["scan"]).name: r for r in csv.DictReader(fh)}


def check_outputs(out, expected, model_path) -> dict:
    """Every fitted scan has a complete mesh and report, failures none; the summary lists each scan once."""
    out = Path(out)
    rows = read_summary(out)
    assert set(rows) == set(expected)
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["scans"]) == len(expected)
    n_vertices = shapespace.load_model(model_path).n_vertices
    for name, (status, align, units) in expected.items():
        row, stem = rows[name], Path(name).stem
        if status == "ok or alignment failure":
            status = "ok" if row["status"] in ("ok", "skipped") else "failed"
            assert status == "ok" or "alignment" in row["error"], row
        if status == "failed":
            assert row["status"] == "failed" and row["error"] and "\n" not in row["error"], row
            assert not (out / f"{stem}.json").exists() and not (out / f"{stem}.ply").exists()
            continue
        assert row["status"] in ("ok", "skipped"), (name, row)
        assert (row["alignment"], row["units"]) == (align, units), (name, row)
        report = json.loads((out / f"{stem}.json").read_text())
        assert Path(report["batch"]["scan"]["path"]).name == name       # resolved: links followed
        ply = read_ply_vertex_data(out / f"{stem}.ply")
        assert len(ply["x"]) == n_vertices
        # the PLY's per-vertex quality is the distance that the report and the summary summarise
        assert np.isclose(np.median(ply["quality"]), report["surface_distance_mm"]["median"], atol=1e-3)
        assert np.isclose(float(row["distance_median_mm"]), report["surface_distance_mm"]["median"])
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")], "temporary files left"
    return rows


def run_cli(argv):
    """``shapespace`` in this process: (exit code, stdout)."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(argv)
    return rc, buf.getvalue()


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("batch")
    model = train_model(root / "pca.npz")
    scans, lm, expected = make_inputs(root)
    return root, model, scans, lm, expected


def batch_args(model, scans, lm, out, *extra):
    return ["batch", str(model), str(scans), "--landmarks-dir", str(lm), "--model-landmarks", DEMO_NAMES,
            "--out", str(out), *extra]


@pytest.fixture(scope="module")
def first_run(inputs):
    root, model, scans, lm, expected = inputs
    out = root / "out"
    t0 = time.perf_counter()
    rc, stdout = run_cli(batch_args(model, scans, lm, out, "--workers", "2"))
    print(f"batch of {len(expected)} scans on 2 workers: {time.perf_counter() - t0:.1f} s")
    return out, rc, stdout


# ------------------------------------------------------------------- tests
def test_find_scans_and_landmarks(tmp_path):
    (tmp_path / "a.ply").write_text("x")
    (tmp_path / "a.txt").write_text("1 2 3\n")              # a's landmarks, not a scan
    (tmp_path / "b.xyz").write_text("x")
    (tmp_path / "b_landmarks.csv").write_text("x")           # b's landmarks
    (tmp_path / "c.txt").write_text("1 2 3\n")               # a point list: a scan
    (tmp_path / ".a.ply.1234.tmp").write_text("x")           # a temporary file: never a scan
    (tmp_path / "notes.md").write_text("x")
    names = [p.name for p in find_scans([tmp_path])]
    assert names == ["a.ply", "b.xyz", "c.txt"]
    assert [p.name for p in find_scans([str(tmp_path / "*.ply"), tmp_path / "a.ply"])] == ["a.ply"]
    assert find_landmarks(tmp_path / "a.ply").name == "a.txt"
    assert find_landmarks(tmp_path / "b.xyz").name == "b_landmarks.csv"
    assert find_landmarks(tmp_path / "c.txt") is None          # the scan itself does not count
    other = tmp_path / "lm"
    other.mkdir()
    (other / "a.pp").write_text("x")
    assert find_landmarks(tmp_path / "a.ply", other) == other / "a.pp"   # --landmarks-dir first
    with pytest.raises(ShapespaceError, match="no such scan file or folder"):
        find_scans([tmp_path / "missing.ply"])
    with pytest.raises(ShapespaceError, match="no scan file matches"):
        find_scans([str(tmp_path / "*.obj")])
    with pytest.raises(ShapespaceError, match="no scan files"):
        find_scans([other])


def test_outputs_that_would_collide_are_refused(tmp_path):
    (tmp_path / "x").mkdir()
    a, b = tmp_path / "a.ply", tmp_path / "x" / "a.obj"
    with pytest.raises(ShapespaceError, match="same name 'a'"):
        plan.check_outputs([a, b], tmp_path / "out")
    with pytest.raises(ShapespaceError, match="collide with the batch summary"):
        plan.check_outputs([tmp_path / "summary.ply"], tmp_path / "out")
    with pytest.raises(ShapespaceError, match="overwrite an input"):
        plan.check_outputs([a], tmp_path)                    # --out beside the scans: a.ply itself


def test_batch_command(inputs, first_run):
    root, model, scans, lm, expected = inputs
    out, rc, stdout = first_run
    n = len(expected)
    assert rc == 1                                           # one broken file
    rows = check_outputs(out, expected, model)
    ok = sum(r["status"] == "ok" for r in rows.values())
    assert ok >= n - 2                                       # all but broken.ply (and perhaps fran)
    last = stdout.strip().splitlines()[-1]
    assert last.startswith(f"batch: {ok} of {n} scans succeeded ({n - ok} failed)"), last
    assert "broken.ply" in rows["broken.ply"]["error"] and "PLY" in rows["broken.ply"]["error"]
    assert rows["syn0.ply"]["landmarks"].endswith("lm/syn0.pp")      # found in --landmarks-dir
    assert rows["syn1.ply"]["landmarks"].endswith("scans/syn1.pp")   # found beside the scan
    summary = json.loads((out / "summary.json").read_text())
    assert summary["counts"] == {"ok": ok, "skipped": 0, "failed": n - ok, "not run": 0}
    assert summary["ran_on"] == "2 worker processes"
    report = json.loads((out / "syn1.json").read_text())
    assert report["batch"]["settings"]["tau"] == 10.0 and report["batch"]["model"]["sha256"]


def test_batch_real_scans(inputs, first_run):
    shared_data("scans")
    rows = read_summary(first_run[0])
    demo, fran = rows["DemoFace_10K.obj"], rows["fran_cut.vtk"]
    assert demo["status"] == "ok" and demo["landmarks"].endswith("lm/DemoFace_10K.csv")
    assert demo["units"] == "mm" and float(demo["distance_median_mm"]) < 10
    if fran["status"] == "ok":
        assert fran["units"] == "m" and fran["alignment"] == "auto"
    else:
        assert "alignment" in fran["error"]
    print(f"DemoFace median {float(demo['distance_median_mm']):.2f} mm; fran: {fran['status']} "
          f"{fran['distance_median_mm'] or fran['error']}")


def test_resume_redoes_exactly_the_incomplete_scans(inputs, first_run, tmp_path):
    root, model, scans, lm, expected = inputs
    out = root / "out_resume"
    shutil.copytree(first_run[0], out)
    (out / "syn1.json").unlink()                                        # killed before its report
    text = (out / "syn2.json").read_text()
    (out / "syn2.json").write_text(text[: len(text) // 2])             # a half-written report
    data = (out / "syn0.ply").read_bytes()
    (out / "syn0.ply").write_bytes(data[: len(data) // 2])              # a damaged mesh
    (out / ".syn1.json.5f3a9c.tmp").write_text(text)                   # a temporary file never counts
    before = read_summary(first_run[0])
    rc, stdout = run_cli(batch_args(model, scans, lm, out, "--workers", "1", "--resume"))
    (out / ".syn1.json.5f3a9c.tmp").unlink()
    assert rc == 1
    rows = check_outputs(out, expected, model)
    redone = {n for n, r in rows.items() if r["status"] == "ok"}
    assert redone == {"syn0.ply", "syn1.ply", "syn2.ply"}
    done_before = {n for n, r in before.items() if r["status"] == "ok"}
    assert {n for n, r in rows.items() if r["status"] == "skipped"} == done_before - redone
    n, skipped = len(expected), len(done_before) - 3
    assert f"batch: {skipped + 3} of {n} scans succeeded ({n - skipped - 3} failed, {skipped} from an earlier run)" \
        in stdout


def test_resume_needs_the_same_inputs_and_settings(inputs, first_run):
    root, model, scans, lm, expected = inputs
    out = first_run[0]
    report = json.loads((out / "syn1.json").read_text())
    prov = {k: v for k, v in report["batch"].items() if k != "outputs"}
    assert plan.completed_report(out, "syn1", prov)[0] is not None
    for key, value in (("settings", dict(prov["settings"], tau=8.0)),
                       ("scan", dict(prov["scan"], mtime_ns=prov["scan"]["mtime_ns"] + 1)),
                       ("model", dict(prov["model"], sha256="0" * 64)),
                       ("landmarks", None)):
        report_, why = plan.completed_report(out, "syn1", dict(prov, **{key: value}))
        assert report_ is None and why == f"{key} changed"
    # --params asks for an output this run did not write
    assert plan.completed_report(out, "syn1", prov, params=True)[1] == "syn1.npz missing or changed"


def test_resume_after_a_killed_batch(inputs, tmp_path):
    root, model, _, _, _ = inputs
    scans = tmp_path / "scans"
    scans.mkdir()
    expected = {}
    for i in range(4):
        expected[synthetic_scan(scans, f"k{i}", seed=20 + i).name] = ("ok", "landmarks", "mm")
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "shapespace", "batch", str(model), str(scans), "--out", str(out),
           "--workers", "1"]
    env = dict(os.environ, PYTHONPATH=str(ROOT / "core"))
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env,
                            start_new_session=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None and not list(out.glob("k*.json")):
        time.sleep(0.02)
    killed = proc.poll() is None
    if killed:
        workers = _children(proc.pid)
        os.kill(proc.pid, signal.SIGKILL)                    # the batch process only
        proc.wait(30)
        _assert_gone(workers)                                # its worker exits instead of fitting on
    proc.wait(30)
    done_before = {p.stem for p in out.glob("k*.json")}
    assert done_before, proc.stderr.read().decode()
    rc, stdout = run_cli(["batch", str(model), str(scans), "--out", str(out), "--workers", "1", "--resume"])
    assert rc == 0, stdout
    rows = check_outputs(out, expected, model)
    assert {Path(n).stem for n, r in rows.items() if r["status"] == "skipped"} == done_before
    print(f"killed: {killed}, {len(done_before)} of 4 done before the kill")
    assert stdout.strip().splitlines()[-1].startswith("batch: 4 of 4 scans succeeded (0 failed")


def _children(pid):
    """The process's descendants (empty without psutil, which comes with dask.distributed)."""
    try:
        import psutil
    except ImportError:
        return []
    return psutil.Process(pid).children(recursive=True)


def _assert_gone(processes, timeout=10.0):
    if not processes:
        return
    import psutil
    gone, alive = psutil.wait_procs(processes, timeout=timeout)
    for p in alive:
        p.kill()
    assert not alive, f"{len(alive)} worker processes outlived the batch"


def test_sigterm_stops_the_batch_cleanly(inputs, tmp_path):
    root, model, _, _, _ = inputs
    scans = tmp_path / "scans"
    scans.mkdir()
    for i in range(3):
        synthetic_scan(scans, f"t{i}", seed=30 + i)
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(ROOT / "core"))
    proc = subprocess.Popen([sys.executable, "-m", "shapespace", "batch", str(model), str(scans), "--out",
                             str(out), "--workers", "1"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env=env)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None and not list(out.glob("t*.json")):
        time.sleep(0.02)
    if proc.poll() is not None:
        pytest.skip("the batch ended before it could be stopped")
    workers = _children(proc.pid)
    proc.terminate()                                         # what a job scheduler sends
    assert proc.wait(60) == 130
    assert proc.stderr.read().decode().strip().endswith("shapespace: interrupted")
    _assert_gone(workers)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] and summary["counts"]["ok"] >= 1
    assert summary["counts"]["ok"] + summary["counts"]["not run"] == 3
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]


def test_fit_many_in_this_process(inputs, first_run):
    root, model, scans, lm, expected = inputs
    m = shapespace.load_model(model)
    items = list(fit_many(m, [scans / "syn1.ply", scans / "broken.ply", scans / "syn3.ply"],
                          workers=0, align="landmarks", tau=10.0))
    assert [it.index for it in items] == [0, 1, 2]
    assert items[0].status == "ok" and items[0].result.distance_stats()["median"] < 3.0
    # the batch's worker processes fitted syn1 as this process does
    report = json.loads((first_run[0] / "syn1.json").read_text())
    single = items[0].result
    # the global fit's Gauss-Newton stage stops at a relative tolerance, before rounding differences
    # of one-thread (worker) and threaded (this process) BLAS have died out: equal to 1e-3 of the largest
    assert np.allclose(report["params"], single.params, atol=1e-3 * np.abs(single.params).max())
    assert np.isclose(report["surface_distance_mm"]["median"], single.distance_stats()["median"], rtol=1e-3)
    assert items[1].status == "failed" and "broken.ply" in items[1].error
    assert items[2].status == "failed" and "no landmark file" in items[2].error   # align=landmarks demands them
    with pytest.raises(TypeError, match="unexpected options"):
        list(fit_many(m, [scans / "syn1.ply"], workers=0, output="x.ply"))


def test_worker_process_killed_mid_batch(inputs):
    root, model, scans, lm, expected = inputs
    paths = [scans / f"syn{i}.ply" for i in (1, 2)] * 2          # four fits on two workers
    items, first_pool = [], None
    for item in fit_many(model, paths, workers=2):
        items.append(item)
        if first_pool is None:
            first_pool = {f"pid {p.pid}" for p in multiprocessing.active_children()}
            assert len(first_pool) == 2
            os.kill(int(sorted(first_pool)[0].split()[1]), signal.SIGKILL)   # as the OOM killer would
    assert sorted(it.index for it in items) == list(range(4))
    assert all(it.status == "ok" for it in items), [it.error for it in items]
    assert any(it.worker not in first_pool for it in items), "the rest ran on a new pool"
    # a scan fitted twice (before and after the kill, on different processes) gives the same fit
    by_scan = {}
    for it in items:
        by_scan.setdefault(it.scan, []).append(it.result.distance_stats()["median"])
    assert len(by_scan) == 2 and all(np.allclose(v, v[0]) for v in by_scan.values())


def test_batch_errors_before_any_fit(inputs, tmp_path, capsys):
    root, model, scans, lm, expected = inputs
    for argv, msg in (
            (["batch", str(model), str(tmp_path / "none"), "--out", str(tmp_path / "o")], "no such scan"),
            (["batch", str(model), str(scans), "--out", str(tmp_path / "o"), "--max-level", "2"],
             "wavelet models only"),
            (["batch", str(model), str(scans), "--out", str(tmp_path / "o"), "--tau", "0"], "--tau"),
            (["batch", str(model), str(scans), "--out", str(scans / "syn1.ply")], "must be a folder"),
            (["batch", str(model), str(scans), "--out", str(tmp_path / "o"), "--scheduler", "tcp:/x"],
             "address like tcp://")):
        capsys.readouterr()
        assert main(argv) == 1
        err = capsys.readouterr().err
        assert err.startswith("shapespace: error: ") and msg in err and err.count("\n") == 1, err
    assert not (tmp_path / "o").exists()


def test_scheduler_without_dask(inputs, tmp_path, monkeypatch, capsys):
    root, model, scans, lm, expected = inputs
    monkeypatch.setitem(sys.modules, "distributed", None)          # as if not installed
    assert main(["batch", str(model), str(scans), "--out", str(tmp_path / "o"), "--scheduler", "local"]) == 1
    err = capsys.readouterr().err
    assert 'pip install "shapespace[dask]"' in err and err.count("\n") == 1
    assert not (tmp_path / "o").exists()


def test_wavelet_batch_with_params_and_template(inputs, tmp_path):
    root, model, scans, lm, expected = inputs
    wav = tmp_path / "wavelet.npz"
    assert main(["train", "--kind", "wavelet", "synthetic:12", "-o", str(wav), "--levels", "4"]) == 0
    out = tmp_path / "out"
    argv = ["batch", str(wav), str(scans / "syn1.ply"), "--out", str(out), "--workers", "0",
            "--params", "--template", "--max-level", "2"]
    rc, stdout = run_cli(argv)
    assert rc == 0, stdout
    assert {p.name for p in out.iterdir()} == {"syn1.ply", "syn1_template.ply", "syn1.npz", "syn1.json",
                                               "summary.csv", "summary.json"}
    m = shapespace.load_model(wav)
    assert len(read_ply_vertex_data(out / "syn1_template.ply")["x"]) == len(m.template_mean_)
    with np.load(out / "syn1.npz", allow_pickle=False) as data:
        assert data["params"].size == m.n_params
    rc, stdout = run_cli(argv + ["--resume"])
    assert rc == 0 and read_summary(out)["syn1.ply"]["status"] == "skipped"
    (out / "syn1_template.ply").unlink()                          # one output of the set missing
    rc, stdout = run_cli(argv + ["--resume"])
    assert rc == 0 and read_summary(out)["syn1.ply"]["status"] == "ok"
    assert (out / "syn1_template.ply").is_file()


def test_quality_column_and_strict(inputs, tmp_path):
    """summary.csv says ok or why a fit is poor (swapped mouth corners); --strict fails that scan, writes nothing of it."""
    root, model, *_ = inputs
    scans = tmp_path / "scans"
    scans.mkdir()
    synthetic_scan(scans, "good", seed=1, landmarks="csv")
    synthetic_scan(scans, "swapped", seed=2, landmarks="csv")
    lm = scans / "swapped.csv"
    rows = lm.read_text().splitlines()
    names = [r.split(",")[0] for r in rows]
    i, j = names.index("mouth_right"), names.index("mouth_left")
    rows[i], rows[j] = names[i] + "," + rows[j].split(",", 1)[1], names[j] + "," + rows[i].split(",", 1)[1]
    lm.write_text("\n".join(rows) + "\n")
    rc, stdout = run_cli(["batch", str(model), str(scans), "--out", str(tmp_path / "out"), "--workers", "0"])
    assert rc == 0
    summary = read_summary(tmp_path / "out")
    assert summary["good.ply"]["quality"] == "ok"
    assert summary["swapped.ply"]["quality"].startswith("poor fit: landmarks mouth_right and mouth_left look swapped")
    assert "warning: poor fit" in stdout
    report = json.loads((tmp_path / "out" / "swapped.json").read_text())
    assert report["quality"]["measures"]["swapped_landmarks"] == [["mouth_right", "mouth_left"]]

    rc, stdout = run_cli(["batch", str(model), str(scans), "--out", str(tmp_path / "strict"), "--workers", "0",
                          "--strict"])
    assert rc == 1
    summary = read_summary(tmp_path / "strict")
    assert summary["good.ply"]["status"] == "ok" and summary["swapped.ply"]["status"] == "failed"
    assert "poor fit: landmarks mouth_right and mouth_left look swapped" in summary["swapped.ply"]["error"]
    assert not (tmp_path / "strict" / "swapped.ply").exists() and not (tmp_path / "strict" / "swapped.json").exists()
