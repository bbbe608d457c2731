"""Model files and the model store under bad files: read only what is known, checked before it is loaded,
one line for each problem, a store that one bad file cannot break, staging files that do not pile up
(issue 33, items 2, 4, 6, 8 and 13)."""
import dataclasses
import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import pytest

import shapespace
from shapespace.cli import main
from shapespace.errors import ShapespaceError
from shapespace.io import atomic
from shapespace.io.atomic import OutputSet, atomic_file, clean_stale
from shapespace.io.modelfile import HEAD_FILE_KINDS, _kinds, describe_model, read_model, save_model
from shapespace.models import KINDS, file_schema, model_class
from shapespace.models.pca import PCAModel
from shapespace.store import list_models

from conftest import err_line

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def model():
    from shapespace.data import load_training_set
    return PCAModel(8).fit(load_training_set("synthetic:15", seed=1))


@pytest.fixture
def good(model, tmp_path):
    path = tmp_path / "good.npz"
    save_model(model, path)
    return path


@pytest.fixture
def store(model, tmp_path, monkeypatch):
    """A store (SHAPESPACE_HOME) holding two good models, ``ict-global`` and ``other``."""
    home = tmp_path / "home"
    (home / "models").mkdir(parents=True)
    monkeypatch.setenv("SHAPESPACE_HOME", str(home))
    for name in ("ict-global", "other"):
        save_model(model, home / "models" / f"{name}.npz")
    return home / "models"


def _rewrite(model, path, **changes):
    arrays = model.to_arrays()
    arrays.update(changes)
    np.savez(path, **arrays)
    return path


def _one_line_error(path, *needles):
    with pytest.raises(ShapespaceError) as info:
        read_model(path)
    text = str(info.value)
    assert "\n" not in text and str(path) in text, text
    for needle in needles:
        assert needle in text, text
    return text


def _npy_header(shape, descr="<f8") -> bytes:
    import io
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False, "shape": shape})
    return buf.getvalue()


# -- item 2: only the known members, their headers checked before loading ---------------------------

def test_schema_covers_every_array_a_model_writes(model, cli_models):
    """The reader loads only the keys it knows: every array a model writes must be one of them."""
    wavelet = shapespace.load_model(cli_models[1])
    for m in (model, wavelet):
        assert set(m.to_arrays()) <= set(_kinds(m.kind)), type(m)
    for kind in KINDS:
        cls, schema = model_class(kind), file_schema(kind)
        assert cls.file_kinds is schema.kinds and cls.optional_keys is schema.optional
        assert set(schema.optional) <= set(schema.kinds)
    from shapespace.head.asset import HeadAsset
    assert set(HEAD_FILE_KINDS) == {f.name for f in dataclasses.fields(HeadAsset)}


def test_an_extra_member_is_never_loaded(good, tmp_path):
    """80 MB of zeros in an unknown member (80 kB compressed): the load allocates none of it."""
    with zipfile.ZipFile(good, "a", compression=zipfile.ZIP_DEFLATED) as zf:
        with zf.open("zeros.npy", "w") as fh:
            fh.write(_npy_header((10_000_000,)))
            for _ in range(10):
                fh.write(bytes(8_000_000))
        zf.writestr("huge.npy", _npy_header((2 ** 40, 3)))        # an unknown member declaring 24 TB
        zf.writestr("notes.txt", "not an array")
    assert good.stat().st_size < 2_000_000
    tracemalloc.start()
    try:
        loaded = read_model(good)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert loaded.n_params == 8
    assert peak < 20e6, peak                 # the model itself is about 1 MB
    assert describe_model(good)["kind"] == "pca"


def _replace_member(path, member, data):
    with zipfile.ZipFile(path) as zf:
        members = {i.filename: zf.read(i) for i in zf.infolist()}
    members[member] = data(members[member]) if callable(data) else data
    with zipfile.ZipFile(path, "w") as zf:
        for name, value in members.items():
            zf.writestr(name, value)
    return path


def test_a_header_declaring_2_to_the_40_rows_is_one_line(model, tmp_path):
    path = _replace_member(_rewrite(model, tmp_path / "m.npz"), "mean.npy",
                           lambda old: _npy_header((2 ** 40, 3)) + old[128:])
    text = _one_line_error(path, "mean declares shape (1099511627776, 3)", "holds")
    assert f"({2 ** 40 * 24 + 128} bytes)" in text                # the bytes it declares, against what it holds


def test_text_and_memory_are_bounded_before_loading(model, tmp_path, monkeypatch):
    import shapespace.io.modelfile as modelfile
    path = _rewrite(model, tmp_path / "t.npz", training=np.array("{" + " " * (5 << 20) + "}"))   # 20 MB of text
    _one_line_error(path, "training declares 21 MB of text")
    path = _rewrite(model, tmp_path / "m.npz")
    monkeypatch.setattr(modelfile, "_free_memory", lambda: 100_000)
    _one_line_error(path, "its arrays need 0.0 GB, more than the 0.0 GB of memory free")
    monkeypatch.setattr(modelfile, "_free_memory", lambda: None)

    def no_memory(*args, **kwargs):
        raise MemoryError
    monkeypatch.setattr(np.lib.format, "read_array", no_memory)
    _one_line_error(path, "GB, more memory than is free")


def test_free_memory_is_a_number_on_linux():
    from shapespace.io.modelfile import _free_memory
    free = _free_memory()
    assert free is None or free > 0
    if sys.platform.startswith("linux"):
        assert free is not None


@pytest.mark.parametrize("key, value, needle", [
    ("components", np.zeros((8, 3), dtype=np.complex128), "components must be floats, got complex128"),
    ("landmark_indices", "half", "landmark_indices must be integers, got float64"),
    ("training", np.array(b"{}"), "training must be text"),
    ("mean", np.zeros(3, dtype=[("x", "<f8")]), "mean must be floats"),
])
def test_dtypes_are_checked_from_the_header(model, tmp_path, key, value, needle):
    if isinstance(value, str):
        value = np.full(len(model.landmarks_), 0.5)
    path = _rewrite(model, tmp_path / "m.npz", **{key: value})
    _one_line_error(path, needle)


def test_pickles_and_other_npy_versions_are_refused(model, tmp_path):
    path = _rewrite(model, tmp_path / "p.npz", training=np.array([{"evil": 1}], dtype=object))
    _one_line_error(path, "pickled data are refused")
    import io
    buf = io.BytesIO()
    np.lib.format.write_array(buf, model.std_, version=(3, 0))
    path = _replace_member(_rewrite(model, tmp_path / "v3.npz"), "std.npy", buf.getvalue())
    _one_line_error(path, "std: unsupported npy format version (3, 0)")


# -- item 6: the numbers are checked at load -------------------------------------------------------

def _nan_components(m):
    c = m.components_.copy()
    c[0, 0, 0] = np.nan
    return {"components": c}


@pytest.mark.parametrize("changes, needle", [
    (_nan_components, "components must be finite, holds nan"),
    (lambda m: {"std": -m.std_}, "std must not be zero or negative"),
    (lambda m: {"std": np.r_[m.std_[:-1], 0.0]}, "std must not be zero or negative, holds 0"),
    (lambda m: {"mean": m.mean_ * 0 + 1e308}, "mean holds 1e+308"),
    (lambda m: {"mean": m.mean_ * np.inf}, "mean must be finite"),
    (lambda m: {"all_variance": -np.abs(m.all_variance_)}, "all_variance must not be negative"),
    (lambda m: {"components": m.components_.astype(np.complex64)}, "components must be floats, got complex64"),
    (lambda m: {"landmark_indices": np.full(len(m.landmarks_), 0.5)}, "landmark_indices must be integers"),
    (lambda m: {"landmark_indices": np.full(len(m.landmarks_), 10 ** 9)}, "landmark_indices outside"),
    (lambda m: {"units": np.array("furlong")}, "units 'furlong' unknown (a model is in mm)"),
    (lambda m: {"training": np.array("[1, 2]")}, "training is a JSON list, expected an object"),
    (lambda m: {"training": np.array("{oops")}, "training is not JSON"),
])
def test_bad_numbers_are_one_line_naming_the_field(model, tmp_path, changes, needle):
    path = _rewrite(model, tmp_path / "bad.npz", **changes(model))
    _one_line_error(path, needle)


def test_bad_numbers_in_a_wavelet_model(cli_models, tmp_path):
    wavelet = shapespace.load_model(cli_models[1])
    arrays = wavelet.to_arrays()
    for key, value, needle in [
        ("coef_mean", np.where(arrays["coef_mean"] == arrays["coef_mean"].flat[0], np.nan, arrays["coef_mean"]),
         "coef_mean must be finite"),
        ("gi_R_indices", arrays["gi_R_indices"] + 10 ** 6, "gi_R_*: bad sparse matrix"),
        ("global_std", -arrays["global_std"], "global_std must not be zero or negative"),
        ("gi_hole_mask", arrays["gi_hole_mask"].astype(np.float64), "gi_hole_mask must be booleans"),
    ]:
        path = tmp_path / f"{key}.npz"
        np.savez(path, **{**arrays, key: value})
        _one_line_error(path, needle)
    # a wavelet coefficient of no variance is legitimate (a coefficient the training faces share)
    std = arrays["std"].copy()
    std[::7] = 0
    np.savez(tmp_path / "zero.npz", **{**arrays, "std": std})
    assert read_model(tmp_path / "zero.npz").n_params == wavelet.n_params


def test_a_bad_model_fails_fit_and_info_with_one_line(model, tmp_path, capsys):
    path = _rewrite(model, tmp_path / "nan.npz", **_nan_components(model))
    scan = tmp_path / "face.ply"
    assert main(["sample", str(_rewrite(model, tmp_path / "g.npz")), "-o", str(scan)]) == 0
    capsys.readouterr()
    assert main(["fit", str(path), str(scan), "--align", "none", "-o", str(tmp_path / "fit.ply")]) == 1
    assert "components must be finite" in err_line(capsys)
    assert main(["info", str(path)]) == 1
    assert "components must be finite" in err_line(capsys)
    assert not (tmp_path / "fit.ply").exists()


# -- items 4 and 13: the store lists a bad file as broken, the others as they are ------------------

def test_a_training_list_breaks_only_its_own_model(store, model, capsys, tmp_path):
    _rewrite(model, store / "ict-global.npz", training=np.array(json.dumps([1, 2])))
    models = {m.name: m for m in list_models()}
    assert models["ict-global"].broken and "training is a JSON list" in models["ict-global"].problem
    assert not models["other"].broken and models["other"].kind == "pca"
    assert main(["models", "list"]) == 0
    out = capsys.readouterr().out
    rows = {line.split()[0]: line for line in out.splitlines()[2:] if line.startswith("  ")}
    assert "BROKEN" in rows["ict-global"] and "training is a JSON list" in rows["ict-global"]
    assert "BROKEN" not in rows["other"] and "synthetic" in rows["other"]
    assert "1 broken (ict-global): rebuild with 'shapespace models build" in out
    assert main(["info", "ict-global"]) == 1
    assert "ict-global.npz: training is a JSON list" in err_line(capsys)
    assert main(["info", "other"]) == 0
    capsys.readouterr()
    assert main(["fit", "ict-global", str(tmp_path / "scan.ply"), "-o", str(tmp_path / "f.ply")]) == 1
    err_line(capsys)


def _flip_a_byte_of(path: Path, member: str) -> None:
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo(member)
    with open(path, "r+b") as fh:
        fh.seek(info.header_offset + 26)
        name_len, extra_len = np.frombuffer(fh.read(4), dtype="<u2")
        at = info.header_offset + 30 + int(name_len) + int(extra_len) + info.compress_size // 2
        fh.seek(at)
        byte = fh.read(1)[0]
        fh.seek(at)
        fh.write(bytes([byte ^ 0x10]))


def test_a_bit_flipped_model_is_listed_as_broken(store, capsys):
    _flip_a_byte_of(store / "other.npz", "components.npy")
    models = {m.name: m for m in list_models()}
    assert models["other"].broken and "damaged member" in models["other"].problem, models["other"]
    assert not models["ict-global"].broken
    with pytest.raises(ShapespaceError, match="components: damaged member .*shapespace models build"):
        shapespace.load_model("other")


def test_a_stored_model_written_uncompressed_with_a_flipped_bit(store, model):
    """A stored (not deflated) member has no deflate stream to break: only the CRC-32 tells."""
    path = store / "other.npz"
    np.savez(path, **model.to_arrays())
    _flip_a_byte_of(path, "components.npy")
    problem = {m.name: m for m in list_models()}["other"].problem
    assert "Bad CRC-32" in problem and "components" in problem
    with pytest.raises(ShapespaceError, match="Bad CRC-32"):
        read_model(path)


def test_a_truncated_model_says_to_rebuild(store, capsys):
    path = store / "other.npz"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ShapespaceError) as info:
        read_model(path)
    text = str(info.value)
    assert "damaged or truncated model file" in text and "shapespace models build --from SOURCE" in text
    assert "\n" not in text
    assert {m.name: m.broken for m in list_models()} == {"ict-global": False, "other": True}
    not_a_zip = store / "text.npz"
    not_a_zip.write_text("hello")
    with pytest.raises(ShapespaceError, match="not a shapespace model file"):
        read_model(not_a_zip)


def test_names_resolve_without_reading_every_model(store, monkeypatch):
    import shapespace.store.catalog as catalog
    monkeypatch.setattr(catalog, "_describe", lambda path: pytest.fail("resolving a name read a model"))
    assert catalog.resolve_model("other") == store / "other.npz"
    with pytest.raises(ShapespaceError, match="stored models: ict-global, other"):
        catalog.resolve_model("nope")


# -- item 8: staging files of a killed build are cleaned; a failed commit puts the old files back ---

def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


@pytest.mark.skipif(os.name != "posix", reason="SIGKILL and process ids are POSIX")
def test_a_killed_build_leaves_nothing_the_next_list_keeps(store, tmp_path):
    """A process killed while writing a model into the store leaves its staging files; the next listing
    (or build) removes them, and leaves those of running processes and anything else alone."""
    code = (
        "import os, signal, sys\n"
        "from shapespace.io.atomic import OutputSet, atomic_file\n"
        "outs = OutputSet([sys.argv[1]])\n"
        "with atomic_file(outs.staging(sys.argv[1])) as fh:\n"
        "    fh.write(b'x' * 100000)\n"
        "    fh.flush()\n"
        "    os.kill(os.getpid(), signal.SIGKILL)\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT / "core")}
    proc = subprocess.run([sys.executable, "-c", code, str(store / "ict-global.npz")], env=env)
    assert proc.returncode == -signal.SIGKILL
    left = sorted(p.name for p in store.iterdir() if p.name.startswith("."))
    assert len(left) == 1 and left[0].startswith("..ict-global.") and ".partial.npz." in left[0], left
    dead = _dead_pid()
    old_style = store / "..ict-global.0123456789ab.partial.npz.ba9876543210.tmp"      # before pids were recorded
    old_style.write_bytes(b"old")
    os.utime(old_style, (atomic._STARTED - 60, atomic._STARTED - 60))
    backup = store / f".other.npz.{dead}-00112233aabb.backup"
    backup.write_bytes(b"b")
    running = store / f".other.{os.getppid()}-abcdefabcdef.partial.npz"           # a build still running
    running.write_bytes(b"r")
    mine = store / f".other.{os.getpid()}-abcdefabcdef.partial.npz"
    mine.write_bytes(b"m")
    unrelated = store / ".notes.txt"
    unrelated.write_text("keep")
    names = [m.name for m in list_models()]
    assert names == ["ict-global", "other"]
    assert sorted(p.name for p in store.iterdir() if p.name.startswith(".")) == sorted(
        [running.name, mine.name, unrelated.name])
    assert clean_stale(store) == []


def test_an_old_staging_file_of_a_running_process_is_stale(tmp_path):
    stale = tmp_path / f".m.{os.getppid()}-abcdefabcdef.partial.npz"
    stale.write_bytes(b"x")
    old = atomic.time.time() - atomic.STALE_SECONDS - 10
    os.utime(stale, (old, old))
    assert clean_stale(tmp_path) == [stale]


@pytest.mark.parametrize("hard_links", [True, False])
def test_a_failed_commit_puts_back_the_files_it_replaced(tmp_path, monkeypatch, hard_links):
    if not hard_links:                      # a folder without hard links (FAT, some network shares): copies
        def no_link(*args, **kwargs):
            raise OSError(errno.EPERM, "Operation not permitted")
        monkeypatch.setattr(atomic.os, "link", no_link)
    a, b, c = tmp_path / "a.npz", tmp_path / "b.npz", tmp_path / "c.txt"
    a.write_text("old a")
    b.write_text("old b")
    real_replace = os.replace

    def failing(src, dst):
        if Path(dst) == b:
            raise OSError(errno.EIO, "Input/output error")
        return real_replace(src, dst)
    outs = OutputSet([c, a, b])
    with pytest.raises(ShapespaceError) as info:
        with outs:
            for p in (c, a, b):
                outs.staging(p).write_text("new")
            monkeypatch.setattr(atomic.os, "replace", failing)
            outs.commit()
    monkeypatch.undo()
    assert str(info.value) == f"{b}: cannot write (Input/output error)"
    assert a.read_text() == "old a" and b.read_text() == "old b" and not c.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz", "b.npz"]        # no staging, no backup


def test_a_commit_keeps_no_backup_after_success(tmp_path):
    a = tmp_path / "a.txt"
    a.write_text("old")
    with OutputSet([a, tmp_path / "b.txt"]) as outs:
        outs.staging(a).write_text("new")
        outs.staging(tmp_path / "b.txt").write_text("new b")
        outs.commit()
    assert a.read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.txt"]


def test_disk_full_names_the_target_not_the_staging_file(model, tmp_path, monkeypatch):
    target = tmp_path / "ict-global.npz"

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(atomic.os, "fsync", full)
    with pytest.raises(ShapespaceError) as info:
        with OutputSet([target]) as outs:
            save_model(model, outs.staging(target))
            outs.commit()
    assert str(info.value) == f"{target}: cannot write (No space left on device)"
    monkeypatch.undo()
    with pytest.raises(ShapespaceError) as info:               # a writer's own OSError on the staging file
        with OutputSet([target]) as outs:
            raise OSError(errno.ENOSPC, "No space left on device", str(outs.staging(target)))
    assert str(info.value) == f"{target}: cannot write (No space left on device)"
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ShapespaceError, match=r"^[^.]*x\.bin: cannot write"):      # atomic_file alone
        monkeypatch.setattr(atomic.os, "fsync", full)
        with atomic_file(tmp_path / "x.bin") as fh:
            fh.write(b"1")


def test_listing_a_wavelet_model_loads_no_scipy(cli_models, tmp_path):
    """The headers and CRCs are checked from the schema, without the wavelet model's class (scipy)."""
    (tmp_path / "models").mkdir()
    shutil.copy(cli_models[1], tmp_path / "models" / "local.npz")
    code = ("import sys\nfrom shapespace.cli import main\nassert main(['models', 'list']) == 0\n"
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'scipy'}))\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT / "core"), "SHAPESPACE_HOME": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    assert "local  wavelet" in out and out.splitlines()[-1] == "[]", out
