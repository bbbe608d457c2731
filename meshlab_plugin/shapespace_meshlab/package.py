"""Release archives of the plugin, as MeshLab's extra plugins are shipped.

``python -m shapespace_meshlab package --out DIR`` writes, for each precision,
``shapespace-meshlab-plugin-<version>-linux.tar.gz`` (``2025.07``: single
precision, the MeshLab GUI download; ``2025.07d``: double precision,
MeshLab2025.07d and pymeshlab) holding one folder with the plugin, its
licence and a README of how to install it. Each plugin is first loaded by
MeshLab's PluginManager (:func:`shapespace_meshlab.gui.check_plugin_loads`);
nothing is written for a plugin that does not load.
"""
from __future__ import annotations

import gzip
import io
import os
import re
import subprocess
import tarfile
from pathlib import Path
from string import Template

from ._plugin import (PLUGIN_FILE, PYMESHLAB_VERSION, PluginError, build_plugin, find_plugin,
                      gui_plugin_dir, plugin_dir, source_dir, _variant)
from .gui import check_plugin_loads

PRECISIONS = ("float", "double")
_MESHLAB_NAMES = {"float": "MeshLab2025.07, the default download",
                  "double": "MeshLab2025.07d, and pymeshlab"}


def archive_name(precision: str) -> str:
    """``shapespace-meshlab-plugin-<MeshLab version>-linux.tar.gz``."""
    return f"shapespace-meshlab-plugin-{_variant(precision)[0]}-linux.tar.gz"


def _qt_of(lib_dir: Path) -> str:
    """The Qt version the host's libmeshlab-common loads (from ldd: libQt5Core.so.5.15.x), or ''."""
    try:
        ldd = subprocess.run(["ldd", str(lib_dir / "libmeshlab-common.so")], capture_output=True,
                             text=True, env=dict(os.environ, LD_LIBRARY_PATH=str(lib_dir))).stdout
    except OSError:
        return ""
    core = re.search(r"libQt5Core\.so\.5 => (\S+)", ldd)
    version = re.search(r"\.so\.(5\.\d+\.\d+)$", os.path.realpath(core.group(1))) if core else None
    return version.group(1) if version else ""


def _system() -> str:
    try:
        release = Path("/etc/os-release").read_text()
    except OSError:
        return "Linux"
    name = re.search(r'^PRETTY_NAME="?([^"\n]+)"?', release, re.M)
    return name.group(1) if name else "Linux"


def _host(precision: str) -> str:
    """What the plugin was linked against, in words (no local paths)."""
    recorded = plugin_dir(precision) / "host_lib_dir.txt"
    lib = Path(recorded.read_text().strip()) if recorded.is_file() else None
    qt = _qt_of(lib) if lib else ""
    qt = f"Qt {qt}" if qt else "its Qt"
    if precision == "double":
        return f"the libraries of pymeshlab {PYMESHLAB_VERSION} ({qt}), on {_system()}"
    return (f"MeshLab {_variant(precision)[0]}'s own `libmeshlab-common.so`, MeshLab built from its "
            f"sources on {_system()} with the system's {qt}; nothing of pymeshlab's")


def _readme(precision: str) -> str:
    version, _ = _variant(precision)
    folder = str(gui_plugin_dir(precision)).replace(str(Path.home()), "~", 1)
    untested = ("The official MeshLab AppImage and Flatpak ship their own Qt and "
                "libmeshlab-common: untested with this build (build the plugin against the "
                "MeshLab you run: see meshlab_plugin/README.md in shapespace)."
                if precision == "float" else
                "Tested with pymeshlab; a MeshLab2025.07d GUI was not available to test.")
    text = (source_dir() / "packaging" / "README.md.in").read_text()
    return Template(text).substitute(version=version, precision=precision,
                                     meshlab_name=_MESHLAB_NAMES[precision], host=_host(precision),
                                     untested=untested, folder=folder)


def _member(name: str, data: bytes, mode: int) -> tuple[tarfile.TarInfo, io.BytesIO]:
    info = tarfile.TarInfo(name)
    info.size, info.mode, info.mtime = len(data), mode, 0  # the same bytes give the same archive
    info.uid = info.gid = 0
    info.uname = info.gname = "root"
    return info, io.BytesIO(data)


def write_archive(precision: str, so: Path, out_dir: Path) -> Path:
    """One archive: ``<name>/libfilter_shapespace.so``, ``LICENSE`` and ``README.md``."""
    out = out_dir / archive_name(precision)
    top = out.name[:-len(".tar.gz")]
    members = [(PLUGIN_FILE, so.read_bytes(), 0o755),
               ("LICENSE", (source_dir() / "LICENSE").read_bytes(), 0o644),
               ("README.md", _readme(precision).encode(), 0o644)]
    tmp = out.with_name(out.name + ".tmp")
    with open(tmp, "wb") as raw, gzip.GzipFile(fileobj=raw, mode="wb", mtime=0) as gz, \
            tarfile.open(fileobj=gz, mode="w", format=tarfile.PAX_FORMAT) as tar:
        for name, data, mode in members:
            tar.addfile(*_member(f"{top}/{name}", data, mode))
    os.replace(tmp, out)  # never a half-written archive
    return out


def package(out_dir, precisions=PRECISIONS, build: bool = True, jobs: int = 2) -> list[Path]:
    """Build (if needed), check and archive the plugin of each precision into ``out_dir``.

    Returns the archives written. Raises :class:`PluginError` before writing
    anything when a plugin is missing (and ``build`` is False) or does not load.
    """
    out_dir = Path(out_dir).expanduser()
    plugins = {}
    for precision in precisions:
        so = find_plugin(precision)
        if so is None:
            if not build:
                raise PluginError(f"the {precision} plugin is not built: python -m shapespace_meshlab "
                                  f"build --precision {precision}")
            so = build_plugin(precision=precision, jobs=jobs)
        check_plugin_loads(so, precision)
        plugins[precision] = so
    out_dir.mkdir(parents=True, exist_ok=True)
    return [write_archive(p, so, out_dir) for p, so in plugins.items()]
