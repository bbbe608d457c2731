"""The Blender add-on's bpy-free parts: conversions to and from the core, the fit thread, build.py.

No bpy here: ``blender_addon/convert.py`` and ``build.py`` are loaded as
plain modules (the add-on package's ``__init__`` imports bpy).
"""
import importlib.util
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

import shapespace

ROOT = Path(__file__).resolve().parents[1]
ADDON = ROOT / "blender_addon"
SCAN = ROOT / "samples" / "data" / "synthetic_scan.ply"
LANDMARKS = ROOT / "samples" / "data" / "synthetic_scan_landmarks.pp"


def _load(name):
    spec = importlib.util.spec_from_file_location(f"shapespace_addon_{name}", ADDON / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


convert = _load("convert")
build = _load("build")


@pytest.fixture(scope="module")
def pca():
    return shapespace.PCAModel(n_components=10).fit(shapespace.load_training_set("synthetic:20"))


@pytest.fixture(scope="module")
def scan():
    from shapespace.io.landmarks import read_landmarks
    from shapespace.io.scans import read_scan
    names, lms = read_landmarks(LANDMARKS)
    return read_scan(SCAN).points, dict(zip(names, lms))


def _rotation_matrix(loc, angle):
    c, s = np.cos(angle), np.sin(angle)
    m = np.eye(4)
    m[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    m[:3, 3] = loc
    return m


def test_units_and_coordinates():
    assert convert.unit_arguments("AUTO", 1.0) == (1.0, None)
    assert convert.unit_arguments("SCENE", 0.001) == (0.001, "m")
    assert convert.unit_arguments("cm", 1.0) == (1.0, "cm")
    with pytest.raises(convert.AddonError, match="unknown units"):
        convert.unit_arguments("inch", 1.0)
    with pytest.raises(convert.AddonError, match="unit scale"):
        convert.unit_arguments("SCENE", 0.0)
    m = _rotation_matrix((1.0, 2.0, 3.0), 0.3) @ np.diag([2.0, 2.0, 2.0, 1.0])
    p = np.random.default_rng(0).normal(size=(10, 3))
    np.testing.assert_allclose(convert.local_points(convert.world_points(p, m), m), p, atol=1e-12)
    with pytest.raises(convert.AddonError, match="degenerate"):
        convert.check_matrix(np.diag([1.0, 0.0, 1.0, 1.0]), "Scan")
    assert convert.infer_units(p * 100) == "mm" and convert.infer_units(p * 0.1) == "m"
    # a sample follows the last fit's unit, else the scene's
    assert convert.model_to_world_factor("mm", "AUTO", 1.0, "mm") == 1.0
    assert convert.model_to_world_factor("mm", "AUTO", 1.0, "m") == 0.001
    assert convert.model_to_world_factor("mm", "AUTO", 1.0, "") == 0.001
    assert convert.model_to_world_factor("mm", "SCENE", 0.001, "") == pytest.approx(1.0)
    assert convert.model_to_world_factor("mm", "CM", 1.0, "") == 0.1


def test_landmarks_and_alignment():
    pts = np.arange(30, dtype=float).reshape(10, 3)
    groups = {"nose_tip": ([2, 3], [1.0, 3.0]), "not_a_landmark": ([0], [1.0]), "chin": ([], [])}
    found = convert.landmarks_from_groups(pts, groups, ["nose_tip", "chin"])
    assert list(found) == ["nose_tip"]
    np.testing.assert_allclose(found["nose_tip"], 0.25 * pts[2] + 0.75 * pts[3])
    empties = {"lmk.chin": (1, 2, 3), "lmk.elbow": (0, 0, 0), "chin": (9, 9, 9)}
    assert list(convert.landmarks_from_empties(empties, ["chin", "nose_tip"])) == ["chin"]
    assert convert.choose_alignment("LANDMARKS_OR_AUTO", 3) == "landmarks"
    assert convert.choose_alignment("LANDMARKS_OR_AUTO", 2) == "auto"
    assert convert.choose_alignment("NONE", 8) == "none"
    with pytest.raises(convert.AddonError, match="at least 3 landmarks"):
        convert.choose_alignment("LANDMARKS", 2)


def test_fit_points_world_units_shape_keys(pca, scan):
    """A scan in a metre scene (BU = m): the fit comes back in BU, overlaying the scan, in any unit mode."""
    pts_mm, lms = scan
    m = _rotation_matrix((0.5, -0.2, 0.1), 0.4)
    world = convert.world_points(pts_mm / 1000.0, m)                    # metres, moved
    world_lms = {n: convert.world_points(p[None] / 1000.0, m)[0] for n, p in lms.items()}
    runs = {}
    for units in ("AUTO", "SCENE"):
        runs[units] = convert.fit_points(pca, world, alignment="LANDMARKS_OR_AUTO", landmarks=world_lms,
                                         units=units, scale_length=1.0, shape_keys=3)
    out = runs["AUTO"]
    ref = shapespace.fit(pca, pts_mm, landmarks=lms, align="landmarks")
    np.testing.assert_allclose(out.distances, ref.distances, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(out.vertices, convert.world_points(np.asarray(ref.vertices) / 1000.0, m), atol=1e-7)
    np.testing.assert_allclose(runs["SCENE"].vertices, out.vertices, atol=1e-7)
    assert out.figures["fit_units"] == "m" and out.figures["fit_units_inferred"]
    assert runs["SCENE"].figures["fit_units_inferred"] is False
    assert out.figures["fit_alignment"] == "landmarks (8)"
    assert out.figures["fit_coverage"] == pytest.approx(ref.coverage())
    assert out.colors.shape == (pca.n_vertices, 4) and out.colors.max() <= 1.0
    # shape keys: +1 sd of each leading component, in world coordinates
    assert [k for k, _ in out.shape_keys] == ["PC01", "PC02", "PC03"]
    p1 = out.params + np.eye(pca.n_params)[1] * pca.std_[1]
    # a key moves the fitted mesh (the model's shape plus the detail stage) by the component's +1 sd
    step = (pca.reconstruct(p1) - pca.reconstruct(out.params)) @ out.transform_world[:3, :3].T
    np.testing.assert_allclose(out.shape_keys[1][1], out.vertices + step, atol=1e-7)
    np.testing.assert_allclose(pca.mean_ @ out.transform_world[:3, :3].T + out.transform_world[:3, 3],
                               convert.world_points(ref.transform.apply(pca.mean_) / 1000.0, m), atol=1e-7)
    with pytest.raises(shapespace.ShapespaceError):
        convert.fit_points(pca, world, alignment="AUTO", units="MM")       # metres called mm: refused


def test_fit_points_of_a_mesh_samples_its_surface(pca):
    """With the mesh's triangles the fit is the command line's fit of the mesh file (metre scene)."""
    from shapespace import synth
    verts, faces = synth.face(synth.random_identity(np.random.default_rng(3), scale=0.8))
    m = _rotation_matrix((0.1, 0.2, -0.3), 0.7)
    world = convert.world_points(verts / 1000.0, m)
    out = convert.fit_points(pca, world, alignment="AUTO", triangles=faces, name="'face'")
    ref = shapespace.fit(pca, shapespace.Scan.from_arrays(world, faces), align="auto")
    np.testing.assert_allclose(out.distances, ref.distances, atol=1e-9)
    assert out.figures["fit_triangles"] == len(faces) and out.figures["fit_units"] == "m"
    points_only = convert.fit_points(pca, world, alignment="AUTO")
    assert points_only.figures["fit_triangles"] == 0
    # distances to the triangles, not to the vertices: smaller
    assert np.median(out.distances) < np.median(points_only.distances)
    with pytest.raises(shapespace.ShapespaceError, match="'face': triangle index out of range"):
        convert.fit_points(pca, world, alignment="AUTO", triangles=faces + len(world), name="'face'")


def test_fit_job_thread_and_cancel(pca, scan):
    pts, lms = scan
    job = convert.FitJob(pca, pts, alignment="LANDMARKS", landmarks=lms).start()
    t0 = time.time()
    while not job.poll():
        assert time.time() - t0 < 120
        time.sleep(0.02)
    assert job.error is None and job.output.vertices.shape == (pca.n_vertices, 3)
    assert job.fraction() == 1.0
    job = convert.FitJob(pca, pts, alignment="LANDMARKS", landmarks=lms)
    job.cancel()
    job.start().join(60)
    assert job.poll() and isinstance(job.error, convert.FitCancelled) and job.output is None
    assert not any(t.name == "shapespace-fit" and t.is_alive() for t in threading.enumerate())


def test_cancel_during_a_local_fit(scan):
    """The wavelet fit reports progress while it runs, so Esc (the cancel event) stops it mid-fit."""
    wavelet = shapespace.WaveletModel(base=(5, 7), levels=3).fit(shapespace.load_training_set("synthetic:12"))
    pts, lms = scan
    cancel, stages = threading.Event(), []

    def progress(stage, done, total):
        stages.append(stage)
        if stage not in ("start", "alignment"):      # the first report from inside the optimizer
            cancel.set()
    with pytest.raises(convert.FitCancelled):
        convert.fit_points(wavelet, pts, alignment="LANDMARKS", landmarks=lms, progress=progress, cancel=cancel)
    print(stages)
    assert stages[0] == "start" and len(stages) >= 2 and "outputs" not in stages


def test_train_from_arrays_in_metres():
    ts = shapespace.load_training_set("synthetic:6")
    world = ts.shapes / 1000.0                                               # metre scene
    model = convert.train(world, ts.faces, {"nose_tip": ts.landmarks["nose_tip"]}, ts.names,
                          kind="PCA", components=20)
    assert model.units_ == "mm" and model.n_params == 5 and model.landmarks_ == {"nose_tip": ts.landmarks["nose_tip"]}
    diag = np.linalg.norm(np.ptp(model.mean_, axis=0))
    assert 100 < diag < 500                                                  # millimetres
    names = ["a", "b"]
    with pytest.raises(convert.AddonError, match="identical topology"):
        convert.check_same_topology(names, [10, 11], [np.zeros((1, 3), int)] * 2)
    with pytest.raises(convert.AddonError, match="faces differ"):
        convert.check_same_topology(names, [10, 10], [np.zeros((1, 3), int), np.ones((1, 3), int)])
    with pytest.raises(convert.AddonError, match="at least 2"):
        convert.check_same_topology(["a"], [10], [np.zeros((1, 3), int)])


def test_build_manifest_and_requirements():
    reqs = build.core_requirements()
    names = [r.split(">")[0].split("=")[0].split("<")[0] for r in reqs]
    assert "numpy" not in names and "scipy" in names and "trimesh" in names
    assert "scipy>=1.11,<1.14" in reqs
    text = build.manifest_for("windows-x64", ["shapespace-0.1.0-py3-none-any.whl", "scipy-x.whl"])
    manifest = tomllib.loads(text)
    assert manifest["platforms"] == ["windows-x64"]
    assert manifest["wheels"] == ["./wheels/shapespace-0.1.0-py3-none-any.whl", "./wheels/scipy-x.whl"]
    assert manifest["permissions"]["files"] and manifest["blender_version_min"] >= "4.2"
    files = {p.name for p in build.addon_files()}
    assert {"__init__.py", "ops.py", "props.py", "ui.py", "convert.py", "batch.py"} <= files
    assert "build.py" not in files and "blender_manifest.toml" not in files
    proc = subprocess.run([sys.executable, str(ADDON / "build.py"), "--out", "x", "--platforms", "amiga"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "unknown platform 'amiga'" in proc.stderr


def test_fit_points_quality_and_panel_wording():
    """A poor fit's verdict goes into the figures (custom properties); core hints name panel fields."""
    from shapespace.errors import front_end
    model = shapespace.PCAModel(n_components=10).fit(shapespace.load_training_set("synthetic:20"))
    g = np.mgrid[-100:100:2.0, -100:100:2.0].reshape(2, -1).T
    plane_m = np.c_[g, np.full(len(g), 300.0)] / 1000.0
    out = convert.fit_points(model, plane_m * 1000.0, alignment="NONE", units="MM", shape_keys=0)
    f = out.figures
    assert f["fit_quality_ok"] is False
    assert f["fit_quality"].startswith("poor fit: no model vertex is within tau")
    assert "Alignment 'None' needs a scan already in the model's frame" in f["fit_quality"]
    assert convert.number_text(f["fit_covered_median_mm"]) == "none"
    assert convert.number_text(1.234) == "1.23 mm"
    assert out.report["quality"]["verdict"] == "poor"
    with pytest.raises(shapespace.ShapespaceError) as err:     # automatic alignment finds no face on a plane
        convert.fit_points(model, plane_m, alignment="AUTO", shape_keys=0)
    msg = str(err.value)
    assert "vertex groups or empties named lmk.<name>" in msg and "command line" not in msg
    assert front_end() == "cli"             # only inside the add-on's fit
