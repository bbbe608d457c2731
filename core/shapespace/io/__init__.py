"""File input/output: meshes, scans (converted to mm), landmarks, model files and the format registry.

The names below load on first use (``shapespace.io.read_scan``), so that
importing one light module of the package (:mod:`~shapespace.io.formats`,
:mod:`~shapespace.io.jsontext`) does not load numpy.
"""
from importlib import import_module

#: public name -> the module of this package that defines it
_EXPORTS = {
    "read_landmarks": "landmarks", "write_landmarks": "landmarks",
    "error_colors": "meshes", "read_mesh": "meshes", "read_ply_vertex_data": "meshes", "write_ply": "meshes",
    "Scan": "scans", "read_scan": "scans", "read_vtk": "scans",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
