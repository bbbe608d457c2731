"""python -m shapespace_meshlab: fit to a MeshLab project, install-gui, build; the pymeshlab sample."""
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from test_meshlab_plugin import PP, SCAN, model, pymeshlab  # noqa: F401  (fixtures)

ROOT = Path(__file__).resolve().parents[1]


def ml(*args, env=None, cwd=None):
    return subprocess.run([sys.executable, "-m", "shapespace_meshlab", *map(str, args)],
                          capture_output=True, text=True, env=env, cwd=cwd, timeout=600)


def read_mlp(path):
    root = ET.parse(path).getroot()
    return [(m.get("label"), (path.parent / m.get("filename")).resolve()) for m in root.iter("MLMesh")]


def test_fit_writes_a_meshlab_project(model, tmp_path):  # noqa: F811
    """No pymeshlab needed to write it; the two layers reference existing files."""
    proc = ml("fit", SCAN, "--model", model, "-o", tmp_path / "result.mlp", "--alignment", "landmarks",
              "--landmarks", PP)
    assert proc.returncode == 0, proc.stderr
    assert "median" in proc.stdout
    layers = read_mlp(tmp_path / "result.mlp")
    assert [lb for lb, _ in layers] == [SCAN.name, f"{SCAN.name} fit"]
    assert layers[0][1] == SCAN.resolve()
    assert layers[1][1] == (tmp_path / "result_fit.ply").resolve() and layers[1][1].is_file()
    assert (tmp_path / "result_fit.json").is_file()


def test_fit_to_project_passes_the_expression_option(model, tmp_path):  # noqa: F811
    """--expression reaches the core: 'fit' with a model without expression shapes is its one-line error."""
    proc = ml("fit", SCAN, "--model", model, "-o", tmp_path / "result.mlp", "--alignment", "landmarks",
              "--landmarks", PP, "--expression", "fit")
    assert proc.returncode != 0 and "needs a model with expression shapes" in proc.stderr.strip().splitlines()[-1]
    assert not (tmp_path / "result.mlp").exists()


def test_project_loads_back_into_pymeshlab(pymeshlab, model, tmp_path):  # noqa: F811
    proc = ml("fit", SCAN, "--model", model, "-o", tmp_path / "result.mlp", "--alignment", "landmarks",
              "--landmarks", PP)
    assert proc.returncode == 0, proc.stderr
    ms = pymeshlab.MeshSet()
    ms.load_project(str(tmp_path / "result.mlp"))
    assert ms.mesh_number() == 2
    scan, fit = ms.mesh(0), ms.mesh(1)
    assert scan.vertex_number() == 5566 and fit.vertex_number() == 7651
    assert fit.has_vertex_scalar() and fit.has_vertex_color()
    import json
    rep = json.loads((tmp_path / "result_fit.json").read_text())
    assert float(np.median(fit.vertex_scalar_array())) == pytest.approx(rep["surface_distance_mm"]["median"], rel=1e-4)


def test_project_converts_scans_meshlab_cannot_read(model, tmp_path):  # noqa: F811
    """A point list (.xyz) in metres becomes a PLY layer in metres beside the project."""
    from shapespace.io.scans import read_scan
    pts = read_scan(SCAN).points / 1000.0
    xyz = tmp_path / "scan_m.xyz"
    np.savetxt(xyz, pts, fmt="%.9f")
    proc = ml("fit", xyz, "--model", model, "-o", tmp_path / "r.mlp", "--alignment", "none", "--units", "m")
    assert proc.returncode == 0, proc.stderr
    layers = read_mlp(tmp_path / "r.mlp")
    assert layers[0][1] == (tmp_path / "r_scan.ply").resolve()
    again = read_scan(layers[0][1], units="m")
    np.testing.assert_allclose(again.points, pts * 1000.0, atol=1e-6)


def test_fit_error_is_one_line_and_writes_no_project(model, tmp_path):  # noqa: F811
    bad = tmp_path / "bad.npz"
    bad.write_text("junk")
    proc = ml("fit", SCAN, "--model", bad, "-o", tmp_path / "r.mlp")
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "not a shapespace model file" in lines[0], proc.stderr
    assert not (tmp_path / "r.mlp").exists()
    proc = ml("fit", SCAN, "--model", model, "-o", tmp_path / "r.ply")
    assert proc.returncode == 1 and "(.mlp)" in proc.stderr


def test_build_errors_are_clear(tmp_path):
    proc = ml("build", "--meshlab-source", tmp_path / "nowhere", "--build-dir", tmp_path / "b")
    assert proc.returncode == 1
    assert "no MeshLab 2025.07 headers" in proc.stderr or "pymeshlab is not installed" in proc.stderr


def test_build_and_install_gui(pymeshlab, tmp_path):  # noqa: F811
    """An up-to-date build is quick; install-gui copies into MeshLab's extra plugins folder."""
    proc = ml("build")
    assert proc.returncode == 0, proc.stderr
    assert "built" in proc.stdout
    env = dict(os.environ, XDG_DATA_HOME=str(tmp_path / "share"))
    proc = ml("install-gui", "--precision", "double", env=env)
    assert proc.returncode == 0, proc.stderr
    dest = tmp_path / "share" / "VCG" / "MeshLab_64bit_dp" / "MeshLabExtraPlugins" / "2025.07d"
    assert (dest / "libfilter_shapespace.so").is_file()
    assert (dest / "shapespace_python.txt").read_text().strip() == sys.executable


def test_pymeshlab_sample_script(pymeshlab, model, tmp_path):  # noqa: F811
    proc = subprocess.run([sys.executable, str(ROOT / "samples" / "meshlab_fit.py"), str(model), str(SCAN),
                           str(PP), str(tmp_path)], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    median = float(proc.stdout.split("median ")[1].split(" mm")[0])
    assert median < 2.0
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(tmp_path / "meshlab_fit.ply"))
    assert ms.current_mesh().vertex_number() == 7651
    assert ms.current_mesh().has_vertex_scalar() and ms.current_mesh().has_vertex_color()
