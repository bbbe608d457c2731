"""Imported models (issue 31) in the hosts: the Blender panel's drop-down and the MeshLab filters list
and fit a statismo and a FLAME model that ``shapespace models import`` put in the store."""
import json
import subprocess
import sys

import numpy as np
import pytest

from test_blender_addon import bpy_python, read_facts, run_bpy  # noqa: F401  (fixture and helpers)
from test_meshlab_plugin import pymeshlab  # noqa: F401  (fixture)

h5py = pytest.importorskip("h5py", reason="h5py (pip install 'shapespace[statismo]') reads statismo files")

CHECK = __import__("pathlib").Path(__file__).resolve().parent / "blender" / "check_imported.py"


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    """A store with 'scal' (statismo 0.9, metres, a non-orthonormal basis) and 'flame' (FLAME npz) imported by
    the command line, and a scan: a sampled instance of 'scal' (mm)."""
    from shapespace.io.modelfile import read_model
    from shapespace.io.ply import write_ply
    from shapespace.synth import generator
    tmp = tmp_path_factory.mktemp("imported")
    mean, faces = generator.face()
    rng = np.random.default_rng(4)
    dirs = np.stack([generator.face(generator.random_identity(rng))[0] - mean for _ in range(5)])
    basis = dirs.reshape(5, -1).T / 30.0
    h5, npz = tmp / "face.h5", tmp / "head_flame.npz"
    with h5py.File(h5, "w") as f:
        f["model/mean"] = (mean / 1000.0).astype(np.float32).ravel()
        f["model/pcaBasis"] = basis.astype(np.float32)
        f["model/pcaVariance"] = np.array([25.0, 9.0, 4.0, 1.0, 0.5], np.float32) * 1e-6
        f["model/noiseVariance"] = np.float32(0)
        f["representer/points"] = (mean / 1000.0).T.astype(np.float32)
        f["representer/cells"] = np.asarray(faces, np.int32).T
        f["version/majorVersion"] = np.int32(0)
        f["version/minorVersion"] = np.int32(9)
    np.savez(npz, v_template=mean / 1000.0, shapedirs=basis.reshape(-1, 3, 5) / 1000.0, f=faces)
    home = tmp / "home"
    env = dict(__import__("os").environ, SHAPESPACE_HOME=str(home))
    for file, name in ((h5, "scal"), (npz, "flame")):
        proc = subprocess.run([sys.executable, "-m", "shapespace", "models", "import", str(file), "--name", name],
                              capture_output=True, text=True, timeout=300, env=env)
        assert proc.returncode == 0, proc.stderr
    model = read_model(home / "models" / "scal.npz")
    scan = tmp / "scal_instance.ply"
    write_ply(scan, model.reconstruct(model.std_ * np.array([0.4, -0.3, 0.2, 0.1, -0.2])), model.faces_)
    return {"home": home, "scan": scan, "h5": h5}


def test_blender_dropdown_lists_and_fits_an_imported_model(bpy_python, imported, tmp_path, monkeypatch):  # noqa: F811
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"names": ["scal", "flame"], "scan": str(imported["scan"]), "out": str(tmp_path)}))
    monkeypatch.setenv("SHAPESPACE_HOME", str(imported["home"]))
    proc = run_bpy(bpy_python, [CHECK, cfg], tmp_path, timeout=400)
    f = read_facts(proc, tmp_path / "imported_facts.json")
    print(f"imported model in Blender: drop-down {[d[:2] for d in f['dropdown']]}, {f['model_info']}; "
          f"fit {f['fit_seconds']:.1f} s, median {f['fit_median_mm']:.3f} mm")
    names = [d[0] for d in f["dropdown"]]
    assert names[0] == "FILE" and {"scal", "flame"} <= set(names)
    assert f["model_path"] == "scal" and f["dropdown_after"] == "scal"
    assert f["model_info"].startswith("global PCA: 7651 vertices, 5 components, mm")
    assert f["fit_name"] == "scan_fit" and f["fit_vertices"] == 7651
    assert f["fit_median_mm"] < 0.1
    assert f["fit_model"].endswith("scal.npz")


def test_meshlab_filter_fits_an_imported_model_by_name_and_file(pymeshlab, imported, monkeypatch, tmp_path):  # noqa: F811
    monkeypatch.setenv("SHAPESPACE_HOME", str(imported["home"]))
    monkeypatch.chdir(tmp_path)
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(imported["scan"]))
    out = ms.fit_statistical_shape_model(model="scal", alignment="none")
    assert ms.mesh_number() == 2 and out["median_distance_mm"] < 0.1
    ms.set_current_mesh(0)
    out = ms.fit_statistical_shape_model(model=str(imported["h5"]), alignment="none")      # the .h5 itself
    assert ms.mesh_number() == 3 and out["median_distance_mm"] < 0.1
    ms.generate_statistical_shape_model_sample(model="flame", sigma=0.0)
    assert ms.current_mesh().vertex_number() == 7651
    with pytest.raises(pymeshlab.PyMeshLabException) as err:          # the filter lists what the store holds
        ms.fit_statistical_shape_model(model="scall", alignment="none")
    assert "stored models: flame, scal" in str(err.value)
