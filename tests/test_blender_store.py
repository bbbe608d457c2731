"""The Blender extension zip with bundled models (``build.py --models-from``), installed and used in bpy."""
import importlib.util
import json
import os
import subprocess
import zipfile
from pathlib import Path

import pytest

from conftest import shared_data
from test_blender_addon import ADDON, bpy_python, read_facts, run_bpy  # noqa: F401  (fixture)

CHECK = Path(__file__).resolve().parent / "blender" / "check_bundled.py"


def _build_module():
    spec = importlib.util.spec_from_file_location("shapespace_blender_build", ADDON / "build.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_zip_without_the_option_has_no_models(tmp_path):
    build = _build_module()
    plain, bundled = tmp_path / "plain.zip", tmp_path / "bundled.zip"
    (tmp_path / "m.npz").write_bytes(b"x")
    build.write_zip(plain, "linux-x64", [])
    build.write_zip(bundled, "linux-x64", [], [tmp_path / "m.npz"])
    with zipfile.ZipFile(plain) as a, zipfile.ZipFile(bundled) as b:
        assert not [n for n in a.namelist() if n.startswith("models/")]
        assert set(b.namelist()) - set(a.namelist()) == {"models/m.npz"}


@pytest.fixture(scope="module")
def zip_with_models(bpy_python, tmp_path_factory):  # noqa: F811
    out = tmp_path_factory.mktemp("blender_dist_models")
    source = shared_data("ict-facekit")
    proc = subprocess.run([bpy_python, str(ADDON / "build.py"), "--out", str(out), "--platforms", "linux-x64",
                           "--models-from", str(source), "--validate"], capture_output=True, text=True, timeout=900)
    if proc.returncode != 0 and "download" in proc.stderr and os.environ.get("SHAPESPACE_CI") != "1":
        pytest.skip(f"build.py could not get the wheels (offline?): {proc.stderr.strip()[-300:]}")
    assert proc.returncode == 0, proc.stderr
    (path,) = out.glob("shapespace-*-linux_x64-with-models.zip")
    print(proc.stderr.strip().splitlines()[-3:], f"zip {path.stat().st_size / 1e6:.1f} MB")
    return path


def test_zip_with_models_fits_without_a_file_chooser(bpy_python, zip_with_models, tmp_path):  # noqa: F811
    with zipfile.ZipFile(zip_with_models) as zf:
        names = set(zf.namelist())
        notice = zf.read("models/ICT-FaceKit-LICENSE.txt").decode()
    assert {"models/ict-global.npz", "models/ict-local.npz"} <= names
    assert notice == shared_data("ict-facekit", "UPSTREAM_LICENSE").read_text()
    assert "USC Institute for Creative Technologies" in notice

    cfg = tmp_path / "cfg.json"
    scan = shared_data("scans", "meshmonk", "DemoFace_10K.obj")
    cfg.write_text(json.dumps({"zip": str(zip_with_models), "scan": str(scan), "out": str(tmp_path)}))
    os.environ["SHAPESPACE_HOME"] = str(tmp_path / "empty-store")       # restored below
    try:
        proc = run_bpy(bpy_python, [CHECK, cfg], tmp_path, timeout=600)
    finally:
        os.environ.pop("SHAPESPACE_HOME")
    f = read_facts(proc, tmp_path / "facts.json")
    print(f"fit with the bundled ict-local in Blender: {f['fit_seconds']:.1f} s, median {f['fit_median_mm']:.2f} mm")

    assert f["store_models"] == []                                          # nothing in the user's store
    assert f["dropdown"] == [["FILE", "Model file"], ["ict-global", "ICT global"], ["ict-local", "ICT local"]]
    assert f["dropdown_before"] == "FILE"
    assert f["model_path"] == "ict-local" and f["dropdown_after"] == "ict-local"
    assert f["model_info"].startswith("wavelet PCA") and f["model_info"].endswith("with head")
    installed = Path(f["model_file"])
    assert installed.name == "ict-local.npz" and installed.parent.name == "models"
    assert installed.parent.parent.name == "shapespace" and "extensions" in installed.parts
    assert f["licence"].startswith("MIT License")
    assert f["fit_name"] == "DemoFace_10K_fit" and f["fit_median_mm"] < 1.5
    assert f["fit_model"] == str(installed)
    assert f["head"]["vertices"] == 26719 and f["head"]["shape_keys"] == 58 and f["head"]["uv"]
    bad = f["bad_name"]
    assert bad and bad["objects_unchanged"] and "\n" not in bad["message"]
    assert "ict-locl: no such model file" in bad["message"] and "ict-global, ict-local" in bad["message"]
