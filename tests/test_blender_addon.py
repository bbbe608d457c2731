"""The Blender add-on in bpy (Blender 4.5 as a Python module), each bpy use in its own process.

The bpy interpreter is ``$SHAPESPACE_BLENDER_PYTHON``, else this interpreter
when ``import bpy`` works in it (checked in a subprocess: bpy is never
imported into the test process, where pymeshlab may live). Without one the
tests skip, and fail under ``SHAPESPACE_CI=1``. Every process has a timeout
(a bpy process that exits with registered classes hangs) and a private
Blender user folder.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import shared_data

ROOT = Path(__file__).resolve().parents[1]
ADDON = ROOT / "blender_addon"
SAMPLES = ROOT / "samples" / "data"
CHECK = Path(__file__).resolve().parent / "blender" / "check_addon.py"


def _skip_or_fail(reason):
    if os.environ.get("SHAPESPACE_CI") == "1":
        pytest.fail(reason + " (SHAPESPACE_CI=1 requires the Blender tests)")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def bpy_python():
    """An interpreter in which ``import bpy`` works."""
    given = os.environ.get("SHAPESPACE_BLENDER_PYTHON")
    python = given or sys.executable
    try:
        proc = subprocess.run([python, "-c", "import bpy"], capture_output=True, text=True, timeout=120)
        ok, why = proc.returncode == 0, (proc.stderr.strip().splitlines() or ["?"])[-1]
    except (OSError, subprocess.TimeoutExpired) as exc:
        ok, why = False, str(exc)
    if not ok:
        where = f"SHAPESPACE_BLENDER_PYTHON={given}" if given else f"this interpreter ({sys.executable})"
        _skip_or_fail(f"no bpy interpreter: 'import bpy' fails in {where}: {why}; "
                      f"set SHAPESPACE_BLENDER_PYTHON to a Python with bpy==4.5.4 (see .ci/blender.sh)")
    return python


def run_bpy(python, args, tmp, timeout=240):
    """Run a bpy script in its own process with a private Blender user folder."""
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp / "blender-user"), PYTHONNOUSERSITE="1")
    try:
        return subprocess.run([python, *map(str, args)], capture_output=True, text=True, timeout=timeout,
                              cwd=tmp, env=env)
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"bpy process timed out after {timeout} s (an add-on left registered?): "
                    f"{(exc.stderr or b'')[-2000:]!r}")


def read_facts(proc, path) -> dict:
    """The facts a bpy check script wrote to ``path``; fails naming the crash or the exit status."""
    assert path.is_file(), f"rc {proc.returncode}: {proc.stderr[-3000:]}"
    facts = json.loads(path.read_text())
    assert "crash" not in facts, facts["crash"]
    assert proc.returncode == 0, proc.stderr[-3000:]
    return facts


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """A synthetic global PCA and a small wavelet model, trained by the CLI."""
    tmp = tmp_path_factory.mktemp("blender_models")
    out = {"pca": tmp / "pca.npz", "wavelet": tmp / "wavelet.npz"}
    procs = [subprocess.Popen([sys.executable, "-m", "shapespace", "train", *map(str, args)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for args in (["synthetic:40", "-o", out["pca"]],
                          ["synthetic:40", "--kind", "wavelet", "--levels", "4", "-o", out["wavelet"]])]
    for proc in procs:
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
    return out


@pytest.fixture(scope="module")
def extension_zip(bpy_python, tmp_path_factory):
    """The linux-x64 extension zip, built by build.py (and validated with bpy's extension tool)."""
    out = tmp_path_factory.mktemp("blender_dist")
    proc = subprocess.run([bpy_python, str(ADDON / "build.py"), "--out", str(out), "--platforms", "linux-x64",
                           "--validate"], capture_output=True, text=True, timeout=600)
    if proc.returncode != 0 and "download" in proc.stderr and os.environ.get("SHAPESPACE_CI") != "1":
        pytest.skip(f"build.py could not get the wheels (offline?): {proc.stderr.strip()[-300:]}")
    assert proc.returncode == 0, proc.stderr
    zips = sorted(out.glob("shapespace-*-linux_x64.zip"))
    assert len(zips) == 1, proc.stderr
    print(proc.stderr)
    return zips[0]


def test_extension_zip_contents(extension_zip):
    import tomllib
    import zipfile
    with zipfile.ZipFile(extension_zip) as zf:
        names = zf.namelist()
        manifest = tomllib.loads(zf.read("blender_manifest.toml").decode())
    assert manifest["id"] == "shapespace" and manifest["platforms"] == ["linux-x64"]
    wheels = [Path(w).name for w in manifest["wheels"]]
    for name in ("shapespace-", "scipy-", "trimesh-"):
        assert any(w.startswith(name) for w in wheels), wheels
    assert not any(w.startswith("numpy-") for w in wheels), "numpy is Blender's own"
    assert all(f"wheels/{w}" in names for w in wheels)
    assert {"__init__.py", "ops.py", "props.py", "ui.py", "convert.py", "batch.py"} <= set(names)
    assert "build.py" not in names


def test_addon_in_blender(bpy_python, extension_zip, models, tmp_path):
    """Install the zip headless, fit, undo, refuse, landmarks, point cloud, wavelet, samples, training."""
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"zip": str(extension_zip), "pca": str(models["pca"]),
                               "wavelet": str(models["wavelet"]), "scan": str(SAMPLES / "synthetic_scan.ply"),
                               "landmarks": str(SAMPLES / "synthetic_scan_landmarks.pp"), "out": str(tmp_path)}))
    proc = run_bpy(bpy_python, [CHECK, cfg], tmp_path)
    f = read_facts(proc, tmp_path / "facts.json")
    print(f"core imported from {f['core_from']}")
    print(f"install {f['install_seconds']:.1f} s; fit in Blender {f['fit_seconds_in_blender']:.2f} s, "
          f"the same core fit in that process {f['fit_seconds_core_in_process']:.2f} s")

    # a poor fit says so: on the object, in the panel, as the operator's WARNING
    pf = f["poor_fit"]
    assert pf["object"] == "plane_fit" and pf["ok"] in (False, 0) and pf["report_quality"] == "poor"
    assert pf["quality"].startswith("poor fit: no model vertex is within tau") and pf["panel"] == pf["quality"]
    assert "Alignment 'None' needs a scan" in pf["quality"]
    between = proc.stdout.split("POOR FIT START")[1].split("POOR FIT END")[0] + proc.stderr
    assert "plane_fit: poor fit: no model vertex is within tau" in between
    # a core hint names what to do in Blender, not a command-line option
    assert "vertex groups or empties named lmk.<name>" in f["auto_on_plane"]["message"]
    assert "command line" not in f["auto_on_plane"]["message"] and f["auto_on_plane"]["objects_unchanged"]

    # installed and enabled as an extension
    assert f["enabled"] == ["bl_ext.user_default.shapespace"]
    assert f["operators"] == ["fit_model", "read_model", "train_from_selected", "add_sample"]
    assert len(f["panels"]) == 2
    assert f["scene_settings"] == ["alignment", "box", "max_level", "model_path", "samples", "tau"]
    assert f["model_info"].startswith("global PCA: 7651 vertices, 30 components")

    # the fit: a new selected, active object beside the scan, equal to the core's fit of the world points
    assert f["fit_name"] == "synthetic_scan_fit" and f["fit_selected_active"] and f["fit_collection_is_scan's"]
    assert f["fit_vertices"] == f["model_vertices"] == 7651
    assert f["distance_max_abs_diff"] <= 1e-5 * max(1.0, f["distance_scale"])      # float32 attribute
    assert f["placement_max_diff"] <= 1e-5 * f["scan_diagonal"]                    # world space
    assert f["shape_key_max_diff"] <= 1e-5 * f["scan_diagonal"]
    props = f["fit_props"]
    assert props["fit_median_mm"] == pytest.approx(f["core_median"])
    assert props["fit_median_mm"] < 2.0 and props["fit_alignment"] == "auto"
    assert props["fit_units"] == "mm" and props["fit_units_inferred"] is True and props["fit_kind"] == "pca"
    assert f["fit_params_len"] == 30 and "surface_distance_mm" in f["fit_report_keys"]
    assert f["color_attribute"] == "fit_error" and f["material_uses_colors"]
    assert f["shape_keys"] == ["Basis"] + [f"PC{i:02d}" for i in range(1, 11)]
    assert f["panel_last_fit"]["object"] == "synthetic_scan_fit" and f["panel_last_fit"]["units"] == "mm"
    problems = [e for e in f["panel_before"] + f["panel_after"] if not e.startswith("label: ")]
    assert not problems, problems                          # property, operator and icon names of the panels
    assert "label: No model: choose a .npz model file" in f["panel_before"]
    assert "label: Last fit: synthetic_scan_fit" in f["panel_after"]
    assert "label: mm (detected)" in f["panel_after"] and "label: auto" in f["panel_after"]
    assert any(e.startswith("label: ") and e.endswith(" % within tau") for e in f["panel_after"])

    # undo removes the fit (and only it), redo restores it
    assert f["after_undo"] == {"fit": False, "scan": True} and f["after_redo_fit"]

    # refusals leave the scene unchanged and say why
    assert "is not a point cloud" in f["refused_empty"]["message"] and f["refused_empty"]["objects_unchanged"]
    assert "Plane" in f["refused_plane"]["message"] and f["refused_plane"]["objects_unchanged"]
    assert "model file not found" in f["refused_bad_model"]["message"]
    assert f["refused_bad_model"]["objects_unchanged"]
    assert "Switch to Object Mode" in f["refused_edit_mode"]["message"]

    # landmarks from lmk.<name> empties and from vertex groups
    for key in ("landmark_empties_fit", "landmark_groups_fit"):
        assert f[key]["alignment"] == "landmarks (8)" and f[key]["median"] < 2.0

    # a Point Cloud object; operator settings override the scene's without changing them
    if f["bpy_version"] >= [4, 3]:       # a Point Cloud object (made by object.convert since 4.3)
        assert f["pointcloud_type"] == "POINTCLOUD"
    assert f["pointcloud_fit"]["vertices"] == 7651
    assert f["pointcloud_fit"]["alignment"] == "landmarks (8)"
    assert f["pointcloud_fit"]["distance_max_abs_diff"] <= 1e-5 * max(1.0, f["distance_scale"])
    m = f["modal_fit"]          # the interface's path, driven by hand: thread, timer events, progress, status
    assert m["first"] == "RUNNING_MODAL" and m["last"] == "FINISHED" and m["polls"] > 2, m
    assert m["new_objects"] == ["scan_points_fit.001"] and m["thread_done"] and m["reports"][0][0] == "INFO", m
    assert {"progress_begin", "progress_update", "progress_end", "event_timer_add", "event_timer_remove",
            "modal_handler_add"} <= set(m["wm"]), m
    e = f["modal_esc"]
    assert e["last"] == "CANCELLED" and e["new_objects"] == [] and e["cancel_set"] and e["thread_done"], e
    assert e["reports"] == [["WARNING", "Fit cancelled"]], e
    w = f["wavelet_fit"]
    assert w["kind"] == "wavelet" and w["vertices"] == w["model_vertices"] and not w["shape_keys"]
    assert f["scene_model_after_override"] == str(models["pca"])

    # samples and training from them
    assert f["mean_sample"]["vertices"] == 7651 and f["mean_sample"]["max_diff_mm"] < 1e-3
    assert f["mean_sample"]["groups"] == 10
    assert f["random_names"] == [f"pca_sample{i}" for i in (1, 2, 3, 4)] and f["random_differ"]
    t = f["trained"]
    assert t["exists"] and t["kind"] == "pca" and t["vertices"] == 7651 and t["params"] == 3
    assert "nose_tip" in t["landmarks"] and t["scene_model"].endswith("trained_pca.npz")
    assert t["info"].startswith("global PCA: 7651 vertices, 3 components")
    assert "identical topology" in f["train_mismatch"]["message"] and not f["train_mismatch"]["written"]

    # the settings and the fits' figures are saved with the .blend
    assert f["reloaded"] == {"tau": 7.5, "alignment": "AUTO", "model_path": t["scene_model"],
                             "fit_median_mm": pytest.approx(props["fit_median_mm"]), "fit_distance": 7651}


def _metre_obj(path):
    from shapespace.io.scans import read_scan
    pts = read_scan(SAMPLES / "synthetic_scan.ply").points / 1000.0
    path.write_text("".join(f"v {x:.7f} {y:.7f} {z:.7f}\n" for x, y, z in pts))
    return pts


def test_batch_script(bpy_python, models, tmp_path):
    """batch.py with pip's bpy: two scans (mm PLY, metre OBJ) and a broken file; outputs overlay the scans."""
    scans = tmp_path / "scans"
    scans.mkdir()
    (scans / "face_mm.ply").write_bytes((SAMPLES / "synthetic_scan.ply").read_bytes())
    pts_m = _metre_obj(scans / "face_m.obj")
    (scans / "broken.ply").write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nend_header\n1\n2\n")
    out = tmp_path / "out"
    proc = run_bpy(bpy_python, [ADDON / "batch.py", "--model", models["pca"], "--out", out,
                                "--blend", out / "all.blend", "--alignment", "AUTO",
                                scans / "face_mm.ply", scans / "broken.ply", scans / "face_m.obj"], tmp_path)
    print(proc.stdout[-1500:])
    assert proc.returncode == 1, proc.stderr[-3000:]                  # one scan failed
    assert "broken.ply: skipped" in proc.stderr
    assert "2 of 3 scans fitted" in proc.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert [e["ok"] for e in summary] == [True, False, True]
    assert [e["units"] for e in summary if e["ok"]] == ["mm", "m"]
    assert (out / "all.blend").is_file()

    from scipy.spatial import cKDTree

    from shapespace.io.meshes import read_mesh, read_ply_vertex_data
    for stem, pts, to_mm in (("face_mm", None, 1.0), ("face_m", pts_m, 1000.0)):
        verts, faces = read_mesh(out / f"{stem}_fit.ply")
        quality = read_ply_vertex_data(out / f"{stem}_fit.ply")["quality"]
        assert verts.shape == (7651, 3) and len(faces) == 15000
        assert json.loads((out / f"{stem}_fit.json").read_text())["kind"] == "pca"
        if pts is not None:      # the fit overlays the metre scan, in metres
            d = cKDTree(pts).query(verts)[0] * to_mm
            assert abs(np.median(d) - np.median(quality)) < 0.05


def test_batch_script_checks_arguments_first(bpy_python, models, tmp_path):
    """Unwritable --out, a pattern matching nothing, a missing scan: one line, exit 2, before any fit."""
    scans = tmp_path / "scans"
    scans.mkdir()
    (scans / "face.ply").write_bytes((SAMPLES / "synthetic_scan.ply").read_bytes())
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    cases = {"--out": ([scans / "face.ply"], blocker / "out", "--out", "cannot write into this folder"),
             "pattern": ([scans / "face.ply", str(tmp_path / "nothing" / "*.ply")], tmp_path / "o1",
                         "nothing/*.ply", "no PLY or OBJ scan matches this pattern"),
             "missing": ([scans / "gone.ply"], tmp_path / "o2", "gone.ply", "no such scan file or folder"),
             "empty folder": ([tmp_path / "o1"], tmp_path / "o3", "o1", "no PLY or OBJ scan in this folder")}
    (tmp_path / "o1").mkdir()
    for name, (inputs, out, where, what) in cases.items():
        proc = run_bpy(bpy_python, [ADDON / "batch.py", "--model", models["pca"], "--out", out, *inputs], tmp_path)
        err = [ln for ln in proc.stderr.splitlines() if ln.startswith("batch.py")]
        assert proc.returncode == 2, (name, proc.stderr[-2000:])
        assert len(err) == 1 and err[0].startswith("batch.py: error: ") and where in err[0] and what in err[0], \
            (name, proc.stderr[-2000:])
        assert "Traceback" not in proc.stderr and "median" not in proc.stdout, name
        assert not (out / "summary.json").exists()


def test_batch_script_folder_and_installed_extension(bpy_python, extension_zip, models, tmp_path):
    """A folder of scans, fitted by an installed (not yet enabled) extension, which batch.py enables itself."""
    install = tmp_path / "install.py"
    install.write_text(
        "import bpy, addon_utils\n"
        f"bpy.ops.extensions.package_install_files(filepath={str(extension_zip)!r}, repo='user_default', "
        "enable_on_install=True)\n"
        "for m in [m.__name__ for m in addon_utils.modules() if m.__name__.endswith('.shapespace')]:\n"
        "    addon_utils.disable(m)\n")
    proc = run_bpy(bpy_python, [install], tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    alone = tmp_path / "alone"             # batch.py without the add-on beside it
    alone.mkdir()
    (alone / "batch.py").write_bytes((ADDON / "batch.py").read_bytes())
    scans = tmp_path / "scans"
    scans.mkdir()
    (scans / "face.ply").write_bytes((SAMPLES / "synthetic_scan.ply").read_bytes())
    (scans / "notes.md").write_text("not a scan")
    out = tmp_path / "out"
    proc = run_bpy(bpy_python, [alone / "batch.py", "--model", models["pca"], "--out", out, "--alignment", "AUTO",
                                scans], tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "using the installed extension bl_ext.user_default.shapespace" in proc.stdout
    assert "1 of 1 scans fitted" in proc.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert [e["ok"] for e in summary] == [True] and summary[0]["quality"] == "ok"


def test_sample_blender_batch(bpy_python, models, tmp_path):
    """samples/blender_batch.py over a folder of two scans, Blender's own PLY export."""
    scans = tmp_path / "scans"
    scans.mkdir()
    (scans / "a.ply").write_bytes((SAMPLES / "synthetic_scan.ply").read_bytes())
    _metre_obj(scans / "b.obj")
    out = tmp_path / "out"
    proc = run_bpy(bpy_python, [ROOT / "samples" / "blender_batch.py", models["pca"], scans, out], tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "2 scans fitted" in proc.stdout
    from shapespace.io.meshes import read_ply_vertex_data
    for name in ("a_fit.ply", "b_fit.ply"):
        data = read_ply_vertex_data(out / name)
        assert len(data["x"]) == 7651 and "fit_distance" in data
    assert (out / "fits.blend").is_file()


@pytest.mark.data
def test_real_scan_in_blender(bpy_python, tmp_path):
    """The MeshMonk scan (mm, OBJ) fitted in Blender by an ICT model, as the CLI fits the file."""
    ict = shared_data("ict-facekit", "ict_narrow_face_mm.npz")
    scan = shared_data("scans", "meshmonk", "DemoFace_10K.obj")
    model = tmp_path / "ict_pca.npz"
    proc = subprocess.run([sys.executable, "-m", "shapespace", "train", str(ict), "--samples", "30",
                           "--components", "10", "-o", str(model)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    out = tmp_path / "out"
    proc = run_bpy(bpy_python, [ADDON / "batch.py", "--model", model, "--out", out, "--alignment", "AUTO", scan],
                   tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    entry = json.loads((out / "summary.json").read_text())[0]
    assert entry["units"] == "mm" and entry["alignment"] == "auto"

    # the add-on fits the imported mesh as a surface (its triangles), as the CLI fits the OBJ
    proc = subprocess.run([sys.executable, "-m", "shapespace", "fit", str(model), str(scan), "--align", "auto",
                           "-o", str(tmp_path / "cli_fit.ply"), "--report", str(tmp_path / "cli.json")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    cli = json.loads((tmp_path / "cli.json").read_text())
    print(f"DemoFace_10K mesh: in Blender median {entry['median_mm']:.3f} mm, fit {entry['fit_seconds']:.2f} s; "
          f"CLI median {cli['surface_distance_mm']['median']:.3f} mm, fit {cli['timings_s']['total']:.2f} s")
    assert entry["median_mm"] == pytest.approx(cli["surface_distance_mm"]["median"], abs=0.02)
    assert entry["median_mm"] < 1.5
