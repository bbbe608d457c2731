"""``python -m shapespace_release``: the cheap parts built for real (wheel, sdist, one MeshLab archive, SHA256SUMS).

The Blender zips and the float MeshLab archive are built by ``.ci/run`` (they need PyPI's wheels
for four platforms and the MeshLab GUI built from source); here the refusals of those parts are
tested, and that a failing part leaves nothing behind.
"""
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PLUGIN = ROOT / "meshlab_plugin"
SUM_LINE = re.compile(r"^([0-9a-f]{64})  (\S+)$")


def _meshlab_environment() -> bool:
    """Whether this environment was prepared for MeshLab (.ci/meshlab.sh leaves a marker in it)."""
    marker = Path(sys.prefix) / "share" / "shapespace_meshlab" / "CI_REQUIRED"
    return os.environ.get("SHAPESPACE_REQUIRE_MESHLAB") == "1" or marker.is_file()


def _skip_or_fail(reason):
    if os.environ.get("SHAPESPACE_CI") == "1":
        pytest.fail(reason + " (SHAPESPACE_CI=1 requires the release tests)")
    pytest.skip(reason)


def release(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "shapespace_release", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def check_sums(dist: Path) -> dict:
    """SHA256SUMS: sha256sum's format, sorted, one line per other file of ``dist``, every digest right."""
    from shapespace_release import checksums
    lines = (dist / "SHA256SUMS").read_text().splitlines()
    matches = [SUM_LINE.match(line) for line in lines]
    assert all(matches), lines
    names = [m.group(2) for m in matches]
    assert names == sorted(names)
    assert set(names) == {p.name for p in dist.iterdir()} - {"SHA256SUMS"}
    assert checksums.verify(dist) == []
    if shutil.which("sha256sum"):
        proc = subprocess.run(["sha256sum", "--strict", "-c", "SHA256SUMS"], cwd=dist, capture_output=True, text=True)
        assert proc.returncode == 0 and proc.stdout.count(": OK") == len(names), proc.stdout + proc.stderr
    return {m.group(2): m.group(1) for m in matches}


@pytest.fixture(scope="module")
def python_dists(tmp_path_factory):
    if importlib.util.find_spec("build") is None:
        _skip_or_fail(f"the 'build' package is not installed in {sys.executable} (pip install build)")
    dist = tmp_path_factory.mktemp("release") / "dist"
    proc = release("--out", dist, "--only", "python")
    assert proc.returncode == 0, proc.stderr[-3000:]
    return dist, proc


def test_wheel_and_sdist(python_dists):
    """One wheel (under 5 MB, the plugin's C++ sources inside) and one sdist (they too), checksummed."""
    dist, proc = python_dists
    sums = check_sums(dist)
    (wheel,) = dist.glob("shapespace-*-py3-none-any.whl")
    (sdist,) = dist.glob("shapespace-*.tar.gz")
    assert set(sums) == {wheel.name, sdist.name}
    assert wheel.stat().st_size < 5 * 1024 * 1024
    assert str(dist / "SHA256SUMS") in proc.stdout
    assert not [p for p in dist.iterdir() if p.name.startswith(".release-")]     # no staging left
    sources = ["CMakeLists.txt", "LICENSE", "src/filter_shapespace.cpp", "src/ply_io.cpp",
               "tests/plugin_loader_test.cpp", "packaging/README.md.in"]
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
        tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
        assert tops == {"shapespace", "shapespace_meshlab"}, tops
        for rel in sources:   # byte for byte what the checkout has, where source_dir() looks in a wheel
            assert zf.read(f"shapespace_meshlab/cpp/{rel}") == (PLUGIN / rel).read_bytes(), rel
        assert "shapespace/cli/__init__.py" in names and "shapespace_meshlab/_plugin.py" in names
        entry = zf.read(next(n for n in names if n.endswith(".dist-info/entry_points.txt"))).decode()
        assert "shapespace = shapespace.cli:main" in entry
    with tarfile.open(sdist) as tar:
        top = sdist.name[:-len(".tar.gz")]
        members = set(tar.getnames())
    for rel in ["setup.py", "MANIFEST.in", "pyproject.toml", "core/shapespace/__init__.py",
                *(f"meshlab_plugin/{s}" for s in sources)]:
        assert f"{top}/{rel}" in members, rel


def test_checksums_catch_a_changed_file(python_dists, tmp_path):
    from shapespace_release import checksums
    dist, _ = python_dists
    copy = tmp_path / "copy"
    shutil.copytree(dist, copy)
    (sdist,) = copy.glob("*.tar.gz")
    data = bytearray(sdist.read_bytes())
    data[-1] ^= 1
    sdist.write_bytes(bytes(data))
    assert checksums.verify(copy) == [sdist.name]


def test_one_meshlab_archive(tmp_path):
    """The double-precision plugin archive (the plugin load-checked first), with SHA256SUMS."""
    if importlib.util.find_spec("pymeshlab") is None:
        reason = "pymeshlab is not installed (pip install -e '.[meshlab]')"
        if _meshlab_environment():
            _skip_or_fail(reason)
        pytest.skip(reason + ": this environment has no MeshLab (CI's numpy 1.26 / bpy one)")
    if shutil.which("cmake") is None:
        _skip_or_fail("cmake is not installed (the plugin is built if it is missing)")
    dist = tmp_path / "dist"
    proc = release("--out", dist, "--only", "meshlab", "--meshlab-precisions", "double")
    assert proc.returncode == 0, proc.stderr[-3000:]
    sums = check_sums(dist)
    name = "shapespace-meshlab-plugin-2025.07d-linux.tar.gz"
    assert list(sums) == [name]
    top = name[:-len(".tar.gz")]
    with tarfile.open(dist / name) as tar:
        assert sorted(tar.getnames()) == [f"{top}/{n}" for n in ("LICENSE", "README.md", "libfilter_shapespace.so")]
        so = tar.extractfile(f"{top}/libfilter_shapespace.so").read()
    assert so[:4] == b"\x7fELF"


def test_refusals_change_nothing(tmp_path):
    """Unknown parts and missing sources are refused in one line; a part that fails leaves --out as it was."""
    out = tmp_path / "dist"
    for args, where in [(["--only", "python,installer"], "--only"),
                        (["--only", "blender-models"], "--models-from"),
                        (["--only", "blender-models", "--models-from", tmp_path / "nowhere"], "--models-from"),
                        (["--only", "meshlab", "--meshlab-precisions", "half"], None)]:
        proc = release("--out", out, *args, timeout=120)
        err = [ln for ln in proc.stderr.splitlines() if "error" in ln]
        if where is None:   # checked when the part runs: exit 1
            assert proc.returncode == 1 and len(err) == 1 and err[0].startswith("release: error:") \
                and "'half'" in err[0], proc.stderr
        else:
            assert proc.returncode == 2 and len(err) == 1 and where in err[0], (args, proc.stderr)
        assert not out.exists(), args
    # a part that fails after another has built: nothing of either in --out, which keeps its file
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    empty = tmp_path / "empty-source"
    empty.mkdir()
    parts = "python,blender-models" if importlib.util.find_spec("build") else "blender-models"
    proc = release("--out", out, "--only", parts, "--platforms", "linux-x64", "--models-from", empty, timeout=600)
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert proc.stderr.strip().splitlines()[-1].startswith("release: error: blender_addon/build.py --models-from failed")
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]
