"""The per-user model store: ``shapespace models build | list | download`` and model names everywhere.

The models are built from the real ICT-FaceKit data in ``../shared/data/ict-facekit``; the download
is tested against a local HTTP server on 127.0.0.1 serving a copy of it in upstream's layout.
"""
import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

import shapespace
from shapespace.cli import main
from shapespace.errors import ShapespaceError
from shapespace.store import download as dl

from conftest import err_line, shared_data
from ict_upstream import serve

pytestmark = pytest.mark.data


@pytest.fixture(scope="session")
def store(tmp_path_factory):
    """A store with the default models built by ``shapespace models build --from ../shared/data/ict-facekit``."""
    source = shared_data("ict-facekit")
    home = tmp_path_factory.mktemp("store")
    old = os.environ.get("SHAPESPACE_HOME")
    os.environ["SHAPESPACE_HOME"] = str(home)
    try:
        assert main(["models", "build", "--from", str(source)]) == 0
    finally:
        if old is None:
            os.environ.pop("SHAPESPACE_HOME")
        else:
            os.environ["SHAPESPACE_HOME"] = old
    return home


@pytest.fixture
def in_store(store, monkeypatch):
    monkeypatch.setenv("SHAPESPACE_HOME", str(store))
    return store


def test_build_writes_both_default_models_with_the_head(in_store, capsys):
    global_model = shapespace.load_model("ict-global")
    local_model = shapespace.load_model("ict-local")
    assert global_model.kind == "pca" and global_model.n_params == 30
    assert local_model.kind == "wavelet" and local_model.levels == 6 and tuple(local_model.base) == (5, 7)
    for m in (global_model, local_model):
        assert m.head_ is not None and m.head_.identity_modes.shape[0] == 100
        assert len(m.head_.expression_names) == 57
        assert m.training_["n_shapes"] == 100 and "ict_head_mm.npz" in m.training_["source"]
    # the same settings as `shapespace train`'s defaults give the same model
    ts = shapespace.load_training_set(shared_data("ict-facekit", "ict_head_mm.npz"), samples=100, seed=0)
    ref = shapespace.PCAModel(n_components=30).fit(ts)
    np.testing.assert_allclose(global_model.std_, ref.std_, rtol=1e-9)
    assert sorted(p.name for p in (in_store / "models").iterdir()) == [
        "ICT-FaceKit-LICENSE.txt", "ict-global.npz", "ict-local.npz"]           # no temporary file left
    notice = (in_store / "models" / "ICT-FaceKit-LICENSE.txt").read_text()
    assert notice == shared_data("ict-facekit", "UPSTREAM_LICENSE").read_text()

    assert main(["models", "list"]) == 0
    out = capsys.readouterr().out
    lines = [line.split() for line in out.splitlines()[1:]]
    assert lines[0][:4] == ["name", "kind", "size", "source"] and lines[0][-1] == "date"
    assert lines[1][:3] == ["ict-global", "pca", "+"] and lines[2][:3] == ["ict-local", "wavelet", "+"]
    assert lines[1][5] == "MB" and "ict_head_mm.npz" in lines[1][6] and lines[1][-1].endswith("Z")


def test_names_work_for_fit_and_batch(in_store, tmp_path, capsys):
    face = tmp_path / "face.ply"
    assert main(["sample", "ict-global", "-o", str(face), "--seed", "1"]) == 0
    fit = tmp_path / "fit.ply"
    assert main(["fit", "ict-global", str(face), "--align", "none", "-o", str(fit),
                 "--report", str(tmp_path / "fit.json")]) == 0
    report = json.loads((tmp_path / "fit.json").read_text())
    assert report["surface_distance_mm"]["median"] < 0.5
    out = tmp_path / "batch"
    out.mkdir()
    assert main(["batch", "ict-local", str(face), "--out", str(out), "--workers", "0", "--align", "none",
                 "--max-level", "1"]) == 0
    meta = json.loads((out / "face.json").read_text())["batch"]
    stored = in_store / "models" / "ict-local.npz"
    assert meta["model"]["path"] == str(stored.resolve())
    assert meta["model"]["sha256"] == hashlib.sha256(stored.read_bytes()).hexdigest()


def test_unknown_name_is_one_line_listing_the_store(in_store, tmp_path, capsys):
    assert main(["fit", "ict-locl", str(tmp_path / "scan.ply"), "-o", str(tmp_path / "f.ply")]) == 1
    line = err_line(capsys)
    assert "ict-locl: no such model file" in line and "ict-global, ict-local" in line
    assert str(in_store / "models") in line
    with pytest.raises(ShapespaceError, match="ict-global, ict-local"):
        shapespace.load_model("nope")
    assert not (tmp_path / "f.ply").exists()


def test_empty_store_says_how_to_fill_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("SHAPESPACE_HOME", str(tmp_path / "home"))
    assert main(["info", "ict-local"]) == 1
    assert "is empty: run 'shapespace models build" in err_line(capsys)
    assert main(["models", "build"]) == 1          # nothing downloaded yet
    assert "run 'shapespace models download'" in err_line(capsys)
    assert main(["models", "build", "--from", str(shared_data("ict-facekit", "ict_narrow_face_mm.npz"))]) == 1
    assert "has no whole head" in err_line(capsys)
    assert not (tmp_path / "home" / "models").exists() or not any((tmp_path / "home" / "models").iterdir())


def test_interrupted_build_leaves_the_store_as_it_was(in_store, tmp_path, monkeypatch, capsys):
    before = {p.name: p.stat().st_mtime_ns for p in (in_store / "models").iterdir()}
    from shapespace.models.wavelet import WaveletModel

    def boom(self, ts):
        raise KeyboardInterrupt
    monkeypatch.setattr(WaveletModel, "fit", boom)
    with pytest.raises(KeyboardInterrupt):
        shapespace.store.build_models(shared_data("ict-facekit"))
    after = {p.name: p.stat().st_mtime_ns for p in (in_store / "models").iterdir()}
    assert after == before                      # no half model, no temporary file, nothing replaced


def test_default_home_is_the_platform_user_data_folder(monkeypatch):
    import platformdirs
    monkeypatch.delenv("SHAPESPACE_HOME", raising=False)
    assert shapespace.store.home() == Path(platformdirs.user_data_dir("shapespace", appauthor=False))


# ---------------------------------------------------------------- download
def upstream_copy(root: Path) -> Path:
    """``../shared/data/ict-facekit`` in upstream's layout (FaceXModel/..., LICENSE)."""
    src = shared_data("ict-facekit")
    shutil.copytree(src / "FaceXModel", root / "FaceXModel")
    shutil.copyfile(src / "UPSTREAM_LICENSE", root / "LICENSE")
    return root


def real_pins(root: Path) -> tuple:
    """The pinned entries of :data:`dl.FILES` for the untouched upstream files in ``../shared`` (10 of 161)."""
    pins = tuple(f for f in dl.FILES if (root / f[0]).is_file())
    assert len(pins) == 10
    return pins


@pytest.fixture
def server(tmp_path):
    """Start a server on 127.0.0.1 over an upstream-layout copy; yields a function (range=True) -> (url, log)."""
    root = upstream_copy(tmp_path / "upstream")
    stops = []

    def start(support_range=True, cut=None):
        url, log, stop = serve(root, support_range=support_range, cut=cut)
        stops.append(stop)
        return url, log, root
    yield start
    for stop in stops:
        stop()


def test_download_resumes_checks_and_builds(server, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("SHAPESPACE_HOME", str(tmp_path / "home"))
    url, log, root = server(support_range=True, cut={"identity001.obj": 1_000_000})
    monkeypatch.setattr(dl, "FILES", real_pins(root))      # what ../shared holds (the full list: test_store_download_full)
    dest = tmp_path / "home" / "sources" / "ict-facekit"
    # the connection drops in the middle of one file: a one-line error, the part kept for resuming
    assert main(["models", "download", "--url", url]) == 1
    err = capsys.readouterr().err.splitlines()          # the plain progress lines, then the error's one line
    assert err[-1].startswith("shapespace: error: ") and all(e.startswith("downloaded ") for e in err[:-1])
    assert "identity001.obj: download interrupted after 1000000 of 2558978 bytes" in err[-1]
    part = dest / "FaceXModel" / "identity001.obj.part"
    assert part.stat().st_size == 1_000_000 and not (dest / "FaceXModel" / "identity001.obj").exists()
    log.clear()
    assert main(["models", "download", "--url", url]) == 0
    assert ("/FaceXModel/identity001.obj", "bytes=1000000-") in log           # resumed, not started again
    fetched = {p for p, _ in log}
    assert "/FaceXModel/identity000.obj" not in fetched                     # verified files are kept
    for rel, size, digest in dl.FILES:
        f = dest / rel
        assert f.stat().st_size == size and hashlib.sha256(f.read_bytes()).hexdigest() == digest
    assert not list(dest.rglob("*.part"))
    out = capsys.readouterr().out
    assert "resuming: " in out and "already here" in out                 # the resume says so
    assert f"downloaded and verified {len(dl.FILES)} ICT-FaceKit files" in out and "built 2 models" in out
    # exactly what the manifest lists was fetched: no extra file
    assert sorted(p.relative_to(dest).as_posix() for p in dest.rglob("*") if p.is_file()) == \
        sorted(rel for rel, _, _ in dl.FILES)
    model = shapespace.load_model("ict-local")
    assert model.head_ is not None and model.head_.identity_modes.shape[0] == 3
    assert sorted(model.head_.expression_names) == ["eyeBlink_L", "jawOpen", "mouthSmile_R"]
    assert str(dest) in model.training_["source"]
    assert shapespace.load_model("ict-global").n_params == 3       # 3 identity modes, 3 components


def test_download_without_range_support_and_hash_mismatch(server, tmp_path, capsys):
    url, log, root = server(support_range=False)
    dest = tmp_path / "src"
    part = dest / "FaceXModel" / "identity002.obj.part"
    part.parent.mkdir(parents=True)
    part.write_bytes(root.joinpath("FaceXModel", "identity002.obj").read_bytes()[:5000])
    pins = real_pins(root)
    assert dl.download_source(url, dest, files=pins) == dest     # the server sent whole files: restarted, verified
    assert hashlib.sha256((dest / "FaceXModel" / "identity002.obj").read_bytes()).hexdigest() == \
        dict((f[0], f[2]) for f in pins)["FaceXModel/identity002.obj"]
    # a changed file upstream: one line, the bad file removed, the good ones kept
    shutil.rmtree(dest)
    bad = root / "FaceXModel" / "jawOpen.obj"
    data = bytearray(bad.read_bytes())
    data[100] ^= 1
    bad.write_bytes(bytes(data))
    with pytest.raises(ShapespaceError) as err:
        dl.download_source(url, dest, files=pins)
    msg = str(err.value)
    assert "\n" not in msg and "jawOpen.obj: SHA-256" in msg and "the file was removed" in msg
    assert not (dest / "FaceXModel" / "jawOpen.obj").exists() and not list(dest.rglob("*.part"))
    assert (dest / "FaceXModel" / "identity000.obj").is_file()


def test_download_unreachable_server_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("SHAPESPACE_HOME", str(tmp_path / "home"))
    assert main(["models", "download", "--url", "http://127.0.0.1:9"]) == 1
    line = err_line(capsys)
    assert "LICENSE: cannot download" in line
    # what to do instead: a mirror, or a clone at the pinned commit and build --from
    assert "--url URL" in line and f"ICT-FaceKit at commit {dl.COMMIT}" in line and "models build --from CLONE" in line
    assert not (tmp_path / "home").exists()                # no empty folders left
