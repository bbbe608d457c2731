"""Every sample script runs, and the committed sample inputs match the generator."""
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "samples"


def run(script, *args, cwd):
    proc = subprocess.run([sys.executable, str(SAMPLES / script), *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def test_sample_inputs_are_current(tmp_path):
    run("make_sample_inputs.py", tmp_path, cwd=tmp_path)
    from shapespace.io.landmarks import read_landmarks
    from shapespace.io.scans import read_scan
    new = read_scan(tmp_path / "synthetic_scan.ply").points
    old = read_scan(SAMPLES / "data" / "synthetic_scan.ply").points
    np.testing.assert_allclose(new, old, atol=1e-9)
    n1, p1 = read_landmarks(tmp_path / "synthetic_scan_landmarks.pp")
    n2, p2 = read_landmarks(SAMPLES / "data" / "synthetic_scan_landmarks.pp")
    assert n1 == n2
    np.testing.assert_allclose(p1, p2)


def test_sample_scripts_run(tmp_path):
    out = run("train_model.py", "synthetic:30", tmp_path / "m.npz", cwd=tmp_path)
    assert "components explain" in out
    run("inspect_model.py", tmp_path / "m.npz", tmp_path, cwd=tmp_path)
    assert (tmp_path / "mean.ply").is_file() and (tmp_path / "component0_+3sigma.ply").is_file()
    run("sample_faces.py", tmp_path / "m.npz", 2, tmp_path, cwd=tmp_path)
    assert (tmp_path / "face_01.ply").is_file()
    out = run("fit_scan.py", tmp_path / "m.npz", cwd=tmp_path)
    median = float(out.split("median ")[1].split(" mm")[0])
    assert median < 1.5
    assert (tmp_path / "fit.json").is_file()
