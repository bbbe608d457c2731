"""``shapespace fit`` without ``-o`` (issue 32): the fit goes to ``<scan stem>_fit.ply`` beside the scan."""
import shutil
from pathlib import Path

from shapespace.cli import main

from conftest import err_line

ROOT = Path(__file__).resolve().parents[1]
SCAN = ROOT / "samples" / "data" / "synthetic_scan.ply"
LANDMARKS = ROOT / "samples" / "data" / "synthetic_scan_landmarks.pp"


def test_fit_without_o_writes_beside_the_scan(cli_models, tmp_path, capsys):
    pca, _ = cli_models
    scan = tmp_path / "scans" / "face.ply"
    scan.parent.mkdir()
    shutil.copyfile(SCAN, scan)
    assert main(["fit", str(pca), str(scan), "--landmarks", str(LANDMARKS)]) == 0
    out = scan.parent / "face_fit.ply"
    assert out.is_file() and out.stat().st_size > 10_000
    assert str(out) in capsys.readouterr().out
    assert sorted(p.name for p in scan.parent.iterdir()) == ["face.ply", "face_fit.ply"]


def test_the_default_output_is_checked_like_a_given_one(cli_models, tmp_path, capsys):
    """Another output on the default mesh's path is refused before any work, and nothing is written."""
    pca, _ = cli_models
    scan = tmp_path / "face.ply"
    shutil.copyfile(SCAN, scan)
    assert main(["fit", str(pca), str(scan), "--landmarks", str(LANDMARKS), "--params", str(tmp_path / "p.npz"),
                 "--template-output", str(tmp_path / "face_fit.ply")]) == 1
    assert "face_fit.ply: --template-output and -o" in err_line(capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["face.ply"]
