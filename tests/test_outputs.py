"""Fit outputs: in the scan's own units and frame, written all together or not at all, in the
format their suffix names; dropped points reported; one-line errors for units and arguments."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import trimesh

import shapespace
from conftest import ROOT, err_line, shared_data
from shapespace.cli import main
from shapespace.data import load_training_set
from shapespace.errors import ShapespaceError
from shapespace.io.meshes import read_ply_vertex_data, write_ply

SCAN = ROOT / "samples" / "data" / "synthetic_scan.ply"
SCAN_LM = ROOT / "samples" / "data" / "synthetic_scan_landmarks.pp"


def _err_line(capsys):
    return err_line(capsys, "shapespace")


@pytest.fixture
def models(cli_models):
    return cli_models


@pytest.fixture(scope="module")
def metre_scan(tmp_path_factory):
    """The sample scan converted to metres (PLY point cloud) and its landmarks in metres."""
    folder = tmp_path_factory.mktemp("metres")
    pts = trimesh.load(SCAN, process=False).vertices
    path = folder / "scan_m.ply"
    write_ply(path, pts / 1000.0)
    from shapespace.io.landmarks import read_landmarks, write_landmarks
    names, lm = read_landmarks(SCAN_LM)
    lm_path = folder / "scan_m.pp"
    write_landmarks(lm_path, names, lm / 1000.0)
    return path, lm_path, pts / 1000.0


def lm_mm(path):
    from shapespace.io.landmarks import read_landmarks
    names, pts = read_landmarks(path)
    return dict(zip(names, pts * 1000.0))


def _bbox(points):
    return np.min(points, axis=0), np.max(points, axis=0)


@pytest.mark.parametrize("kind", [0, 1])
def test_fit_of_a_metre_scan_overlays_it_in_metres(models, metre_scan, tmp_path, capsys, kind):
    """Bug 1: the fitted mesh, landmarks, transform, params and template output are in metres."""
    model = str(models[kind])
    scan, lm, pts = metre_scan
    out, rep, par = tmp_path / "fit.ply", tmp_path / "fit.json", tmp_path / "fit.npz"
    extra = ["--template-output", str(tmp_path / "t.ply")] if kind == 1 else []
    assert main(["fit", model, str(scan), "--landmarks", str(lm), "-o", str(out), "--report", str(rep),
                 "--params", str(par), *extra]) == 0
    assert "units m (inferred)" in capsys.readouterr().out
    fitted = read_ply_vertex_data(out)
    v = np.column_stack([fitted["x"], fitted["y"], fitted["z"]])
    lo, hi = _bbox(pts)
    size = np.linalg.norm(hi - lo)
    assert 0.1 < size < 0.5                                  # the scan really is in metres
    # the fit lies on the scan: its box within a few mm of the scan's, in metres
    flo, fhi = _bbox(v)
    assert np.all(flo > lo - 0.03) and np.all(fhi < hi + 0.03), (flo, fhi, lo, hi)
    report = json.loads(rep.read_text())
    assert report["units"] == "m" and report["scale_to_mm"] == 1000.0
    assert report["surface_distance_mm"]["median"] < 3.0      # distances stay in mm
    assert np.all(np.isfinite(fitted["quality"])) and "red" in fitted
    nose = np.array(report["landmarks"]["nose_tip"])
    assert np.all(nose > lo - 0.01) and np.all(nose < hi + 0.01)
    with np.load(par, allow_pickle=False) as z:
        np.testing.assert_allclose(z["vertices"], v, atol=1e-9)
        assert str(z["units"]) == "m"
        recon = shapespace.load_model(model).reconstruct(z["params"])
        t = z["transform"]
        np.testing.assert_allclose(z["vertices_model"] @ t[:3, :3].T + t[:3, 3], v, atol=1e-7)
        # the params give the model's shape; the detail stage moves it by at most its 3 mm truncation
        assert np.abs(np.linalg.norm(z["vertices_model"] - recon, axis=1)).max() <= 3.0 + 1e-9
        np.testing.assert_allclose(np.array(report["transform_matrix"]), t)
    if kind == 1:
        tv = trimesh.load(tmp_path / "t.ply", process=False).vertices
        tlo, thi = _bbox(tv)
        assert np.all(tlo > lo - 0.03) and np.all(thi < hi + 0.03)


def test_api_result_is_in_scan_units_and_mm_views_agree(models, metre_scan):
    model = shapespace.load_model(models[0])
    scan, lm, pts = metre_scan
    res = shapespace.fit(model, pts, landmarks=lm, align="landmarks")
    assert res.units == "m" and res.scale_to_mm == 1000.0
    np.testing.assert_allclose(res.vertices_mm, res.vertices * 1000.0)
    np.testing.assert_allclose(res.transform.apply(res.vertices_model), res.vertices, atol=1e-9)
    # the same scan in mm gives the same fit, 1000 times larger
    res_mm = shapespace.fit(model, pts * 1000.0, landmarks=lm_mm(lm), align="landmarks")
    assert res_mm.units == "mm"
    np.testing.assert_allclose(res.vertices * 1000.0, res_mm.vertices, atol=1e-6)
    np.testing.assert_allclose(res.distances, res_mm.distances, atol=1e-6)
    from shapespace.evaluate.errors import surface_distance
    d = surface_distance(res.vertices_mm, pts * 1000.0, None)
    np.testing.assert_allclose(d, res.distances, atol=1e-6)


def test_real_half_face_in_metres_is_written_in_metres(tmp_path, capsys):
    """The issue's own command: fran_cut.vtk (metres) with automatic alignment."""
    vtk = shared_data("scans", "fran", "fran_cut.vtk")
    model = tmp_path / "ict_pca.npz"
    assert main(["train", str(shared_data("ict-facekit", "ict_narrow_face_mm.npz")), "-o", str(model)]) == 0
    out, rep = tmp_path / "fran_fit.ply", tmp_path / "fran.json"
    assert main(["fit", str(model), str(vtk), "--align", "auto", "-o", str(out), "--report", str(rep)]) == 0
    scan = shapespace.read_scan(vtk)
    lo, hi = _bbox(scan.points / 1000.0)
    v = trimesh.load(out, process=False).vertices
    # the fitted face covers the whole face, the scan only its half: compare the y (up) range
    assert lo[1] - 0.05 < v[:, 1].min() and v[:, 1].max() < hi[1] + 0.05, (v.min(0), v.max(0), lo, hi)
    report = json.loads(rep.read_text())
    assert report["units"] == "m"
    assert 0.2 < report["coverage"] < 0.95                # a half face covers part of the model (0.90 measured)
    assert report["covered_surface_distance_mm"]["median"] < report["surface_distance_mm"]["median"]
    print(f"fran half face: coverage {report['coverage']:.2f}, covered median "
          f"{report['covered_surface_distance_mm']['median']:.2f} mm")


def test_no_output_when_a_later_output_cannot_be_written(models, tmp_path, capsys):
    """Bug 2: outputs are checked before the fit and committed together."""
    pca = str(models[0])
    out = tmp_path / "fit.ply"
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("x")
    for bad in (["--report", str(blocker / "r.json")], ["--params", str(tmp_path / "nope" / "p.npz")],
                ["--report", str(tmp_path)]):
        assert main(["fit", pca, str(SCAN), "--landmarks", str(SCAN_LM), "-o", str(out), *bad]) == 1
        _err_line(capsys)
        assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["not_a_folder"]


def test_no_output_when_writing_fails_midway(models, tmp_path, capsys, monkeypatch):
    from shapespace.fitting.result import FitResult

    def failing(self, path):
        raise ShapespaceError(f"{path}: cannot write (disk full)")
    monkeypatch.setattr(FitResult, "save_report", failing)
    out, rep = tmp_path / "fit.ply", tmp_path / "fit.json"
    out.write_bytes(b"old")                  # an earlier result is left as it was
    assert main(["fit", str(models[0]), str(SCAN), "--landmarks", str(SCAN_LM), "-o", str(out),
                 "--report", str(rep)]) == 1
    assert "disk full" in _err_line(capsys)
    assert out.read_bytes() == b"old" and not rep.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fit.ply"]     # no staging files left


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0,
                    reason="root writes into read-only folders; covered by the tests above")
def test_read_only_report_folder(models, tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    out = tmp_path / "fit.ply"
    try:
        assert main(["fit", str(models[0]), str(SCAN), "--landmarks", str(SCAN_LM), "-o", str(out),
                     "--report", str(ro / "r.json")]) == 1
        assert "cannot write" in _err_line(capsys)
        assert not out.exists()
    finally:
        ro.chmod(0o700)


def test_train_output_checked_before_training(tmp_path, capsys):
    assert main(["train", "synthetic:10", "-o", str(tmp_path / "missing" / "m.npz")]) == 1
    assert "does not exist" in _err_line(capsys)


@pytest.mark.parametrize("suffix", [".obj", ".off", ".stl"])
def test_output_format_follows_the_suffix(models, tmp_path, capsys, suffix):
    """Bug 3: -o fit.obj writes OBJ (not a PLY named .obj), keeping vertex order."""
    out = tmp_path / f"fit{suffix}"
    ply = tmp_path / "fit.ply"
    args = ["fit", str(models[0]), str(SCAN), "--landmarks", str(SCAN_LM)]
    assert main([*args, "-o", str(out)]) == 0
    assert main([*args, "-o", str(ply)]) == 0
    head = out.read_bytes()[:80]
    assert not head.startswith(b"ply")
    mesh = trimesh.load(out, process=False)
    ref = trimesh.load(ply, process=False)
    if suffix == ".stl":
        assert len(mesh.faces) == len(ref.faces)
    else:
        assert len(mesh.vertices) == len(ref.vertices)
        np.testing.assert_allclose(mesh.vertices, ref.vertices, atol=1e-5)
        if suffix == ".obj":
            np.testing.assert_array_equal(mesh.visual.vertex_colors[:, :3], ref.visual.vertex_colors[:, :3])
        else:   # COFF: x y z r g b a per vertex (trimesh reads the geometry only)
            lines = out.read_text().splitlines()
            assert lines[0] == "COFF"
            rgb = np.array([ln.split()[3:6] for ln in lines[2:2 + len(ref.vertices)]], dtype=int)
            np.testing.assert_array_equal(rgb, ref.visual.vertex_colors[:, :3])


def test_unknown_output_suffix_is_refused(models, tmp_path, capsys):
    out = tmp_path / "fit.xyz"
    assert main(["fit", str(models[0]), str(SCAN), "--landmarks", str(SCAN_LM), "-o", str(out)]) == 1
    err = _err_line(capsys)
    assert "'.xyz'" in err and ".ply, .obj, .off, .stl" in err
    assert not out.exists()


def test_dropped_points_are_reported(models, tmp_path, capsys):
    """Bug 4: NaN vertices are dropped with a word on stderr and in the report."""
    pts = trimesh.load(SCAN, process=False).vertices.copy()
    pts[:200] = np.nan
    scan = tmp_path / "nan.ply"
    write_ply(scan, pts)
    rep = tmp_path / "r.json"
    assert main(["fit", str(models[0]), str(scan), "--landmarks", str(SCAN_LM), "-o",
                 str(tmp_path / "f.ply"), "--report", str(rep)]) == 0
    err = capsys.readouterr().err
    assert "dropped 200 of" in err and "NaN" in err
    assert json.loads(rep.read_text())["scan"]["dropped_points"] == 200
    res = shapespace.fit(shapespace.load_model(models[0]), pts, landmarks=SCAN_LM)
    assert res.scan["dropped_points"] == 200


def test_wrong_units_suggest_the_right_ones(models, metre_scan, tmp_path, capsys):
    """Bug 5: a metre scan with --units mm names metres."""
    scan, lm, pts = metre_scan
    assert main(["fit", str(models[0]), str(scan), "--align", "auto", "--units", "mm",
                 "-o", str(tmp_path / "f.ply")]) == 1
    err = _err_line(capsys)
    assert "looks like metres" in err and "units 'm'" in err
    with pytest.raises(ShapespaceError, match="looks like metres"):
        shapespace.fit(shapespace.load_model(models[0]), pts, align="none", units="mm")


def test_argument_errors_are_one_line(capsys):
    """Bug 6: argparse errors: one line naming the option and the allowed values."""
    with pytest.raises(SystemExit) as exc:
        main(["fit", "m.npz", "s.ply", "-o", "f.ply", "--units", "inch"])
    assert exc.value.code == 2
    err = _err_line(capsys)
    assert "--units" in err and "'inch'" in err and "mm" in err and "usage" not in err
    with pytest.raises(SystemExit):
        main(["train"])
    assert "source" in _err_line(capsys)


def test_bare_command_prints_help_and_version():
    proc = subprocess.run([sys.executable, "-m", "shapespace"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "train" in proc.stdout and "fit" in proc.stdout and "``" not in proc.stdout
    proc = subprocess.run([sys.executable, "-m", "shapespace", "--version"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == f"shapespace {shapespace.__version__}"
    proc = subprocess.run([sys.executable, "-m", "shapespace", "fit", "--help"], capture_output=True,
                          text=True, timeout=120)
    assert "example:" in proc.stdout and "default: 10.0" in proc.stdout


def test_automatic_alignment_failure_reads_the_same_for_both_models(models, tmp_path):
    """Bug 7: one message with the hint, whichever stage fails."""
    rng = np.random.default_rng(0)
    noise = rng.normal(size=(3000, 3)) * 60.0
    messages = []
    for path in models:
        with pytest.raises(ShapespaceError) as exc:
            shapespace.fit(shapespace.load_model(path), noise, align="auto")
        messages.append(str(exc.value))
    for m in messages:
        assert m.startswith("automatic alignment found no consistent pose") and "landmarks" in m, m


def test_landmark_names_suggest_the_closest(models, capsys):
    model = shapespace.load_model(models[0])
    with pytest.raises(ShapespaceError, match=r"did you mean 'nose_tip'") as exc:
        model.landmark_index(["nose_tipp"])
    assert str(exc.value).index("nose_tip") < str(exc.value).index("known")
    assert main(["info", str(models[0]), "--landmarks"]) == 0
    out = capsys.readouterr().out
    assert "nose_tip" in out and "right_eye_outer" in out


def test_model_repr():
    model = shapespace.PCAModel(5).fit(load_training_set("synthetic:10"))
    text = repr(model)
    assert "pca" in text and f"{model.n_vertices} vertices" in text and "5 parameters" in text


def test_kdtree_workers_setting(monkeypatch):
    from shapespace.threads import kdtree_workers, set_kdtree_workers
    monkeypatch.setenv("SHAPESPACE_KDTREE_WORKERS", "1")
    assert kdtree_workers() == 1
    set_kdtree_workers(2)
    try:
        assert kdtree_workers() == 2
    finally:
        set_kdtree_workers(None)
    monkeypatch.setenv("SHAPESPACE_KDTREE_WORKERS", "many")
    with pytest.raises(ShapespaceError, match="SHAPESPACE_KDTREE_WORKERS"):
        kdtree_workers()
