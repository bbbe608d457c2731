"""The plugin for the MeshLab GUI: the float build, the load check before installing, the dialog, the archives.

The double-precision tests need pymeshlab and the plugin built for it (as
tests/test_meshlab_plugin.py). The float tests need the MeshLab 2025.07 GUI
built from source (``python -m shapespace_meshlab build-gui``, about 5
minutes) and the float plugin (``build --precision float``): they skip
without them, and fail instead where .ci/meshlab.sh built the GUI for CI
(``CI_GUI_REQUIRED`` in the environment's share folder) or with
``SHAPESPACE_REQUIRE_MESHLAB_GUI=1``. The GUI itself, driven as a user would,
is ``meshlab_plugin/tests/gui_check.sh``.
"""
import hashlib
import os
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

from test_meshlab_plugin import pymeshlab  # noqa: F401  (fixture)

ROOT = Path(__file__).resolve().parents[1]
FIT = "fit_statistical_shape_model"


def ml(*args, env=None):
    return subprocess.run([sys.executable, "-m", "shapespace_meshlab", *map(str, args)],
                          capture_output=True, text=True, env=env, timeout=900)


def gui_required() -> bool:
    if os.environ.get("SHAPESPACE_REQUIRE_MESHLAB_GUI") == "1":
        return True
    marker = Path(sys.prefix) / "share" / "shapespace_meshlab" / "CI_GUI_REQUIRED"
    return os.environ.get("SHAPESPACE_CI") == "1" and marker.is_file()


@pytest.fixture(scope="module")
def float_plugin(pymeshlab):  # noqa: F811  (shapespace_meshlab loads into pymeshlab on import)
    """The float plugin built against the GUI built here, and that GUI."""
    from shapespace_meshlab import find_plugin
    from shapespace_meshlab.gui import find_gui
    gui, so = find_gui(), find_plugin("float")
    if gui is None or so is None:
        reason = ("the MeshLab GUI and the float plugin are not built: python -m shapespace_meshlab "
                  "build --precision float (builds the GUI first, about 5 minutes)")
        if gui_required():
            pytest.fail(reason + " (required here)")
        pytest.skip(reason)
    return so, gui


def params_of(lines):
    """{(filter, name): (type, advanced, tooltip)} from the loader's --check lines."""
    out = {}
    for line in lines:
        if line.startswith("param "):
            _, flt, name, typ, level, tip = line.split(" ", 5)
            out[flt, name] = (typ, level == "advanced", tip)
    return out


def broken_plugin(folder: Path, good: Path) -> Path:
    """A Qt plugin (the real one's metadata) that needs a symbol no MeshLab has.

    That is how the float build once failed in the GUI (a Qt symbol version only
    pymeshlab's Qt has): loaded lazily, the process dies at the first call
    ("symbol lookup error"), which took MeshLab down at start.
    """
    src = folder / "broken.cpp"
    src.write_text("void shapespace_symbol_no_meshlab_has();\n"
                   "extern \"C\" void qt_plugin_instance() { shapespace_symbol_no_meshlab_has(); }\n")
    so = folder / "libfilter_shapespace.so"
    subprocess.run(["g++", "-shared", "-fPIC", str(src), "-o", str(so)], check=True)
    meta = folder / "qtmetadata.bin"
    subprocess.run(["objcopy", f"--dump-section=.qtmetadata={meta}", str(good), str(folder / "unused.so")],
                   check=True)
    subprocess.run(["objcopy", f"--add-section=.qtmetadata={meta}", str(so)], check=True)
    return so


def test_dialog_parameters(pymeshlab):  # noqa: F811
    """The fit dialog: file choosers for model and landmarks, every tooltip with its default, units."""
    from shapespace_meshlab import find_plugin
    from shapespace_meshlab.gui import check_plugin_loads
    lines = check_plugin_loads(find_plugin("double"), "double")
    assert [ln for ln in lines if ln.startswith("filter ")] == [
        "filter Fit Statistical Shape Model", "filter Generate Statistical Shape Model Sample",
        "filter Train Statistical Shape Model"]
    p = params_of(lines)
    assert p[FIT, "model"][0] == "RichOpenFile" and p[FIT, "landmarks"][0] == "RichOpenFile"
    assert p["generate_statistical_shape_model_sample", "model"][0] == "RichOpenFile"
    assert p["train_statistical_shape_model", "output"][0] == "RichSaveFile"
    for (flt, name), (_, advanced, tip) in p.items():
        assert "Default:" in tip or "no default" in tip, (flt, name, tip)
        assert advanced == (name == "python"), (flt, name)
    assert "Default: 10 mm" in p[FIT, "tau"][2] and "millimetres" in p[FIT, "tau"][2]
    assert "standard deviation" in p[FIT, "box"][2] and "Default: 1." in p[FIT, "box"][2]
    assert "Default: automatic" in p[FIT, "alignment"][2]


def test_install_refuses_a_plugin_that_does_not_load(pymeshlab, tmp_path):  # noqa: F811
    """install-gui loads the plugin in a process of its own first; one that fails is not copied."""
    from shapespace_meshlab import find_plugin
    from shapespace_meshlab._plugin import PLUGIN_FILE
    good = find_plugin("double")
    dest = tmp_path / "MeshLabExtraPlugins" / "2025.07d"
    bad = broken_plugin(tmp_path, good)
    # as the GUI loads it: the loader process itself dies
    folder = tmp_path / "as_the_gui"
    folder.mkdir()
    shutil.copy(bad, folder / PLUGIN_FILE)
    from shapespace_meshlab import loader_test_program
    env = {k: v for k, v in os.environ.items() if k != "LD_BIND_NOW"}
    crash = subprocess.run([str(loader_test_program("double")), "--check", str(folder)], capture_output=True,
                           text=True, env=env, timeout=60)
    assert crash.returncode == 127 and "symbol lookup error" in crash.stderr, crash.stderr

    proc = ml("install-gui", "--precision", "double", "--plugin", bad, "--dir", dest)
    print(proc.stderr)
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("shapespace_meshlab: error: ")
    assert "does not load in MeshLab 2025.07d" in lines[0]
    assert "shapespace_symbol_no_meshlab_has" in lines[0]  # MeshLab's reason, named
    assert not (dest / "libfilter_shapespace.so").exists()
    assert not (dest / "shapespace_python.txt").exists()

    junk = tmp_path / "junk" / "libfilter_shapespace.so"
    junk.parent.mkdir()
    junk.write_bytes(b"not a library")
    proc = ml("install-gui", "--precision", "double", "--plugin", junk, "--dir", dest)
    assert proc.returncode == 1 and "does not load" in proc.stderr
    assert not (dest / "libfilter_shapespace.so").exists()

    # an installed plugin stays as it was when a broken one is refused
    assert ml("install-gui", "--precision", "double", "--dir", dest).returncode == 0
    proc = ml("install-gui", "--precision", "double", "--plugin", bad, "--dir", dest)
    assert proc.returncode == 1
    assert (dest / "libfilter_shapespace.so").read_bytes() == good.read_bytes()


def test_float_plugin_links_the_gui_not_pymeshlab(float_plugin):
    """Only the GUI's libmeshlab-common and the system's Qt, no RPATH; it loads with every symbol bound."""
    so, gui = float_plugin
    dyn = subprocess.run(["readelf", "-d", "-W", str(so)], capture_output=True, text=True, check=True).stdout
    needed = [ln.split("[")[1].rstrip("]") for ln in dyn.splitlines() if "(NEEDED)" in ln]
    assert "libmeshlab-common.so" in needed and "libQt5Core.so.5" in needed
    assert "RPATH" not in dyn and "RUNPATH" not in dyn
    env = dict(os.environ, LD_LIBRARY_PATH=str(gui.lib_dir))
    ldd = subprocess.run(["ldd", str(so)], capture_output=True, text=True, env=env, check=True).stdout
    assert "pymeshlab" not in ldd and "not found" not in ldd, ldd
    assert f"{gui.lib_dir}/libmeshlab-common.so" in ldd
    # the symbol that took the GUI down: operator delete(void*, size_t) bound to libstdc++, not to a Qt
    syms = subprocess.run(["readelf", "--dyn-syms", "-W", str(so)], capture_output=True, text=True).stdout
    assert not [ln for ln in syms.splitlines() if "_ZdlPvm@Qt_5" in ln]
    from shapespace_meshlab.gui import check_plugin_loads
    lines = check_plugin_loads(so, "float")
    assert "filter Fit Statistical Shape Model" in lines


def test_install_refuses_the_other_precision(pymeshlab, float_plugin, tmp_path):  # noqa: F811
    """The pymeshlab build is refused for the GUI with the very error that took MeshLab down, and the reverse."""
    from shapespace_meshlab import find_plugin
    dest = tmp_path / "extra"
    proc = ml("install-gui", "--precision", "float", "--plugin", find_plugin("double"), "--dir", dest)
    print(proc.stderr)
    assert proc.returncode == 1 and "does not load in MeshLab 2025.07 " in proc.stderr, proc.stderr
    assert "undefined symbol: _ZdlPvm, version Qt_5" in proc.stderr  # linked to pymeshlab's private Qt
    proc = ml("install-gui", "--precision", "double", "--plugin", float_plugin[0], "--dir", dest)
    print(proc.stderr)
    assert proc.returncode == 1 and "does not load in MeshLab 2025.07d" in proc.stderr, proc.stderr
    assert not dest.exists() or not any(dest.iterdir())
    # the float plugin into a fresh user's folder, the default for install-gui
    env = dict(os.environ, XDG_DATA_HOME=str(tmp_path / "share"))
    proc = ml("install-gui", env=env)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "share" / "VCG" / "MeshLab_64bit_fp" / "MeshLabExtraPlugins" / "2025.07"
            / "libfilter_shapespace.so").read_bytes() == float_plugin[0].read_bytes()


def test_package(pymeshlab, float_plugin, tmp_path):  # noqa: F811
    """Two archives, one folder each: the plugin, its licence and how to install it; reproducible."""
    from shapespace_meshlab import find_plugin
    proc = ml("package", "--out", tmp_path / "dist")
    assert proc.returncode == 0, proc.stderr
    names = {"2025.07": find_plugin("float"), "2025.07d": find_plugin("double")}
    for version, so in names.items():
        archive = tmp_path / "dist" / f"shapespace-meshlab-plugin-{version}-linux.tar.gz"
        top = archive.name[:-len(".tar.gz")]
        with tarfile.open(archive) as tar:
            assert sorted(tar.getnames()) == [f"{top}/{n}" for n in ("LICENSE", "README.md",
                                                                      "libfilter_shapespace.so")]
            assert tar.extractfile(f"{top}/libfilter_shapespace.so").read() == so.read_bytes()
            assert tar.getmember(f"{top}/libfilter_shapespace.so").mode == 0o755
            readme = tar.extractfile(f"{top}/README.md").read().decode()
            assert "GNU GENERAL PUBLIC LICENSE" in tar.extractfile(f"{top}/LICENSE").read().decode()
        flavour = "MeshLab_64bit_fp" if version == "2025.07" else "MeshLab_64bit_dp"
        assert f"~/.local/share/VCG/{flavour}/MeshLabExtraPlugins/{version}" in readme
        assert "Help > Plugin Info > Load Plugins" in readme and "$" not in readme
    first = hashlib.sha256((tmp_path / "dist" / "shapespace-meshlab-plugin-2025.07-linux.tar.gz").read_bytes())
    shutil.move(tmp_path / "dist", tmp_path / "dist1")
    assert ml("package", "--out", tmp_path / "dist").returncode == 0
    again = hashlib.sha256((tmp_path / "dist" / "shapespace-meshlab-plugin-2025.07-linux.tar.gz").read_bytes())
    assert first.hexdigest() == again.hexdigest()
