"""shapespace in MeshLab and pymeshlab.

``import shapespace_meshlab`` finds (or, once per pymeshlab, builds) the
shapespace MeshLab filter plugin, loads it into pymeshlab and binds its three
filters as ``pymeshlab.MeshSet`` methods::

    import pymeshlab, shapespace_meshlab
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh("scan.ply")
    figures = ms.fit_statistical_shape_model(model="model.npz")   # or ms.apply_filter("fit_statistical_shape_model", ...)

It also sets ``SHAPESPACE_PYTHON`` to the running interpreter, which the
plugin uses to run the shapespace core (``python -m shapespace``).

Command line (``python -m shapespace_meshlab``): ``build [--precision
double|float|both]`` (double for pymeshlab, float for the MeshLab 2025.07 GUI,
built against that GUI's own libraries), ``build-gui`` (that GUI, from
source), ``install-gui`` (checks that the plugin loads in MeshLab first),
``package --out DIR`` (the release archives), ``fit SCAN --model MODEL -o
RESULT.mlp`` (a MeshLab project, no plugin needed), ``path``. Running it does
not load the plugin.

The plugin's C++ sources (``meshlab_plugin/``) are GPL-3.0-or-later (they
link MeshLab's GPL library); this Python package is MIT like the rest of
shapespace.
"""
import sys

from ._plugin import (FILTERS, PluginError, build_plugin, find_plugin, gui_plugin_dir,
                      install_gui, load, loader_test_program, plugin_dir)

__all__ = ["FILTERS", "PluginError", "build_plugin", "find_plugin", "gui_plugin_dir",
           "install_gui", "load", "loader_test_program", "plugin_dir", "plugin_path"]

#: Path of the loaded plugin (None when imported for ``python -m shapespace_meshlab``).
plugin_path = None

# `python -m shapespace_meshlab ...` imports this package with sys.argv[0] == "-m"
# while it locates __main__: the command line (build, install-gui, fit) must work
# without a built plugin, so it loads nothing here.
if not (sys.argv and sys.argv[0] == "-m"):
    try:
        plugin_path = load()
    except PluginError as _exc:
        raise ImportError(f"shapespace_meshlab: {_exc}") from None
