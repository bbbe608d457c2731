"""The MeshLab filters take a stored model's name as their ``model`` (the core resolves it)."""
import subprocess
import sys

import pytest

from conftest import shared_data
from test_meshlab_plugin import pymeshlab  # noqa: F401  (fixture)


@pytest.fixture
def store(tmp_path, monkeypatch, ict_npz):
    """A store holding one ICT PCA model named ict-small (the filters' child processes inherit SHAPESPACE_HOME)."""
    (tmp_path / "home" / "models").mkdir(parents=True)
    proc = subprocess.run([sys.executable, "-m", "shapespace", "train", str(ict_npz), "--components", "20",
                           "--samples", "40", "-o", str(tmp_path / "home" / "models" / "ict-small.npz")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    monkeypatch.setenv("SHAPESPACE_HOME", str(tmp_path / "home"))
    return tmp_path / "home"


def test_fit_and_sample_filters_take_a_store_name(pymeshlab, store, monkeypatch, tmp_path):  # noqa: F811
    scan = shared_data("scans", "meshmonk", "DemoFace_10K.obj")
    lms = shared_data("scans", "meshmonk", "DemoFaceLandmarks.csv")
    monkeypatch.chdir(tmp_path)                  # no file called ict-small here: the name is the store's
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(scan))
    out = ms.fit_statistical_shape_model(
        model="ict-small", alignment="landmarks", landmarks=str(lms),
        model_landmarks="right_eye_inner,left_eye_inner,nose_tip,mouth_right,mouth_left")
    assert ms.mesh_number() == 2 and out["median_distance_mm"] < 3.0
    ms.generate_statistical_shape_model_sample(model="ict-small", sigma=0.0)
    assert ms.mesh_number() == 3 and ms.current_mesh().vertex_number() == 6706

    with pytest.raises(pymeshlab.PyMeshLabException) as err:
        ms.fit_statistical_shape_model(model="ict-smal", alignment="automatic")
    msg = str(err.value)
    assert "ict-smal: no such model file, and no stored model of that name; stored models: ict-small" in msg
    assert ms.mesh_number() == 3
