"""Shared test helpers.

Real face data lives in ``../shared/data`` beside the project root. Tests that
need it call :func:`shared_data`, which skips with a clear reason when the
folder is absent and fails when ``SHAPESPACE_REQUIRE_DATA=1`` (CI sets it).
"""
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
sys.path.insert(0, str(Path(__file__).resolve().parent))


def shared_data(*parts) -> Path:
    """Return ``../shared/data/<parts>``, or skip (fail under CI) when absent."""
    path = DATA.joinpath(*parts)
    if not path.exists():
        reason = f"real face data not found at {path} (see docs/evaluation.md: Real data)"
        if os.environ.get("SHAPESPACE_REQUIRE_DATA") == "1":
            pytest.fail(reason + "; SHAPESPACE_REQUIRE_DATA=1 requires it")
        pytest.skip(reason)
    return path


@pytest.fixture
def ict_npz():
    """Path of the packed ICT-FaceKit npz."""
    return shared_data("ict-facekit", "ict_narrow_face_mm.npz")


def err_line(capsys, prefix: str = "shapespace: error: ") -> str:
    """The one line a failed command wrote on stderr (checked to be one line starting with ``prefix``)."""
    err = capsys.readouterr().err
    assert err.startswith(prefix) and err.count("\n") == 1, err
    return err


@pytest.fixture(scope="session")
def cli_models(tmp_path_factory):
    """A small PCA (10 components) and wavelet (4 levels) model trained by ``shapespace train``."""
    from shapespace.cli import main
    folder = tmp_path_factory.mktemp("models")
    pca, wav = folder / "pca.npz", folder / "wavelet.npz"
    assert main(["train", "synthetic:25", "-o", str(pca), "--components", "10"]) == 0
    assert main(["train", "--kind", "wavelet", "synthetic:12", "-o", str(wav), "--levels", "4"]) == 0
    return pca, wav
