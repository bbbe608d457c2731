"""The MeshLab 2025.07 GUI: build it from source, and check that a plugin loads in MeshLab.

The default MeshLab 2025.07 download is single precision; pymeshlab is
double precision and keeps its own private libraries. A plugin for the GUI
is therefore built against the GUI's own ``libmeshlab-common.so`` (and the Qt
it was built with), never against pymeshlab's. This module builds that GUI
from MeshLab's sources into a cache folder outside any repository
(``~/.cache/shapespace-meshlab-gui``, or ``$SHAPESPACE_MESHLAB_GUI_DIR``),
with the two plugins it needs to open and save scans and projects
(``io_base``) and one sample filter, and no optional external libraries (they
would be downloaded).

:func:`check_plugin_loads` runs MeshLab's own ``PluginManager`` (the loader
test program, linked like the host) on a folder holding only the plugin, in a
process of its own, before anything is installed: a plugin that fails there
would take the whole GUI down at start.
"""
from __future__ import annotations

import hashlib
import os
import re
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from ._plugin import PLUGIN_FILE, PluginError, _meshlab_headers, _run, _variant

#: MeshLab's own CMake options for the GUI built here (single precision, MeshLab's default).
GUI_CMAKE_OPTIONS = (
    "-DCMAKE_BUILD_TYPE=Release",
    "-DMESHLAB_ALLOW_OPTIONAL_EXTERNAL_LIBRARIES=OFF",   # else it downloads Boost, CGAL, lib3mf...
    "-DMESHLAB_BUILD_WITH_DOUBLE_SCALAR=OFF",
    "-DMESHLAB_PLUGINS=meshlabplugins/io_base;meshlabplugins/filter_sample",
)
GUI_DEBIAN_PACKAGES = "qtbase5-dev libqt5opengl5-dev libglew-dev libeigen3-dev"
#: What a headless GUI session needs (gui_check.sh): a virtual X server, input and screenshots.
GUI_RUN_DEBIAN_PACKAGES = "xvfb xdotool imagemagick"


@dataclass(frozen=True)
class MeshLabGui:
    """A MeshLab GUI built from source.

    Attributes
    ----------
    root : Path
        The cache folder (``src/``: the sources with VCGlib, ``build/``: CMake's build).
    executable : Path
        The ``meshlab`` program.
    lib_dir : Path
        The folder with its ``libmeshlab-common.so`` (what the float plugin links).
    version : str
        What the GUI reports (``2025.07``: single precision).
    """

    root: Path
    executable: Path
    lib_dir: Path
    version: str


def gui_cache_dir() -> Path:
    """Where the GUI is built: ``$SHAPESPACE_MESHLAB_GUI_DIR``, else ``~/.cache/shapespace-meshlab-gui``."""
    env = os.environ.get("SHAPESPACE_MESHLAB_GUI_DIR")
    if env:
        return Path(env).expanduser().resolve()
    return Path.home() / ".cache" / "shapespace-meshlab-gui"


def _stamp(meshlab_top: Path, vcglib: Path) -> str:
    """Identity of a GUI build: MeshLab's version, the sources' file list and sizes, the options."""
    h = hashlib.sha256()
    h.update((meshlab_top / "ML_VERSION").read_bytes())
    for top in (meshlab_top, vcglib):
        for p in sorted(top.rglob("*")):
            if p.is_file() and "vcglib" not in p.relative_to(top).parts[:2]:
                h.update(f"{p.relative_to(top)}\0{p.stat().st_size}\n".encode())
    h.update("\n".join(GUI_CMAKE_OPTIONS).encode())
    return h.hexdigest()[:16]


def _gui_of(root: Path) -> MeshLabGui:
    distrib = root / "build" / "src" / "distrib"
    return MeshLabGui(root=root, executable=distrib / "meshlab", lib_dir=distrib,
                      version=_variant("float")[0])


def find_gui(cache=None) -> MeshLabGui | None:
    """The GUI built in ``cache`` (default :func:`gui_cache_dir`), or None if it is not (completely) built."""
    root = Path(cache).expanduser().resolve() if cache else gui_cache_dir()
    gui = _gui_of(root)
    if gui.executable.is_file() and (gui.lib_dir / "libmeshlab-common.so").is_file() \
            and (root / "build" / "shapespace-gui.stamp").is_file():
        return gui
    return None


def build_gui(meshlab_source=None, cache=None, jobs: int = 2, verbose: bool = False) -> MeshLabGui:
    """Build MeshLab's GUI (single precision) from source, or reuse the build in ``cache``.

    Parameters
    ----------
    meshlab_source : path-like, optional
        MeshLab 2025.07's sources: a tree with ``meshlab/`` and ``vcglib/`` or a
        MeshLab clone with its ``src/vcglib`` submodule (default: as for
        ``build``, ``../shared/vendor/meshlab-2025.07`` inside this project).
    cache : path-like, optional
        The build folder (default :func:`gui_cache_dir`); keep it outside any
        repository.
    jobs : int
        Parallel compile jobs (about 5 minutes on 2 cores).
    """
    if shutil.which("cmake") is None:
        raise PluginError(f"cmake not found: sudo apt-get install -y cmake g++ {GUI_DEBIAN_PACKAGES}")
    inc, vcg = _meshlab_headers(meshlab_source)
    top = inc.parent
    if not (top / "CMakeLists.txt").is_file() or not (inc / "meshlab" / "main.cpp").is_file() \
            or not (top / "resources").is_dir():
        raise PluginError(f"{top} holds MeshLab's headers but not its GUI sources (src/meshlab, resources)")
    root = Path(cache).expanduser().resolve() if cache else gui_cache_dir()
    stamp = _stamp(top, vcg)
    stamp_file = root / "build" / "shapespace-gui.stamp"
    gui = _gui_of(root)
    if gui.executable.is_file() and stamp_file.is_file() and stamp_file.read_text().strip() == stamp:
        return gui
    src = root / "src"
    copied = root / "src.stamp"
    if not (copied.is_file() and copied.read_text().strip() == stamp):
        # a writable copy with VCGlib where MeshLab's CMake looks for it (copy2 keeps the
        # times, so a copy of the same sources does not rebuild everything)
        if src.exists():
            shutil.rmtree(src)
        shutil.copytree(top, src, ignore=shutil.ignore_patterns(".git"))
        if not (src / "src" / "vcglib" / "vcg" / "complex" / "complex.h").is_file():
            shutil.rmtree(src / "src" / "vcglib", ignore_errors=True)
            shutil.copytree(vcg, src / "src" / "vcglib", ignore=shutil.ignore_patterns(".git"))
        copied.write_text(stamp + "\n")
    log = sys.stderr if verbose else None
    bdir = root / "build"
    _run(["cmake", "-S", str(src), "-B", str(bdir), *GUI_CMAKE_OPTIONS], log)
    _run(["cmake", "--build", str(bdir), "-j", str(jobs)], log)
    if not gui.executable.is_file():
        raise PluginError(f"the MeshLab build finished without {gui.executable}")
    stamp_file.write_text(stamp + "\n")
    return gui


def check_plugin_loads(plugin, precision: str, loader=None, timeout: float = 120.0) -> list[str]:
    """Load ``plugin`` with MeshLab's PluginManager in a process of its own, as the GUI does at start.

    The loader test program (built beside the plugin of that precision, linked
    to the same host libraries) loads a temporary folder holding only a copy
    of the plugin, with ``LD_BIND_NOW=1`` so that a missing symbol fails the
    load instead of a later call, and builds every filter's dialog parameters.

    Parameters
    ----------
    plugin : path-like
        The ``.so`` to check.
    precision : {'float', 'double'}
        The MeshLab it is meant for (``2025.07`` or ``2025.07d``).
    loader : path-like, optional
        The loader program (default: the one built for ``precision``).

    Returns
    -------
    list of str
        The loader's lines: ``filter NAME`` and ``param FILTER NAME TYPE advanced|basic TOOLTIP``.

    Raises
    ------
    PluginError
        When it does not load, with MeshLab's reason in one line.
    """
    from ._plugin import loader_test_program

    version, _ = _variant(precision)
    plugin = Path(plugin).expanduser()
    if not plugin.is_file():
        raise PluginError(f"no plugin file {plugin}")
    loader = Path(loader) if loader else loader_test_program(precision)
    if loader is None or not loader.is_file():
        raise PluginError(f"no MeshLab {version} plugin loader to check {plugin.name} with: "
                          f"python -m shapespace_meshlab build --precision {precision}")
    with tempfile.TemporaryDirectory(prefix="shapespace-plugin-check-") as tmp:
        shutil.copy2(plugin, Path(tmp) / PLUGIN_FILE)
        env = dict(os.environ, LD_BIND_NOW="1")
        try:
            proc = subprocess.run([str(loader), "--check", tmp], capture_output=True, text=True,
                                  env=env, timeout=timeout)
        except subprocess.TimeoutExpired:
            raise PluginError(f"{plugin} does not load in MeshLab {version}: the check took over "
                              f"{timeout:.0f} s") from None
    if proc.returncode != 0:
        raise PluginError(f"{plugin} does not load in MeshLab {version} ({precision} precision): "
                          f"{_reason(proc.stderr, proc.returncode)}")
    return proc.stdout.splitlines()


def _reason(stderr: str, returncode: int) -> str:
    """MeshLab's reason from the loader's last line, without the temporary paths Qt repeats."""
    lines = [ln.strip() for ln in stderr.splitlines() if ln.strip()]
    if not lines:
        return f"the loader exited with status {returncode}"
    why = lines[-1]
    dlopen = re.fullmatch(r"Cannot load library .*?: \((.*)\)", why)  # Qt's dlopen message
    if dlopen:
        why = re.sub(r"^/\S*: ", "", dlopen.group(1))
    return re.sub(r"^(error: )?" + re.escape(PLUGIN_FILE) + ": ", "", why)


__all__ = ["GUI_CMAKE_OPTIONS", "MeshLabGui", "build_gui", "check_plugin_loads", "find_gui",
           "gui_cache_dir"]
