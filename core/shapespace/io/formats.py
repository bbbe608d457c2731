"""The file formats of meshes, scans and heads: one record per format, looked up by file suffix.

Every reader and writer that goes by a file's suffix looks the format up
here: :func:`~shapespace.io.meshes.read_mesh`,
:func:`~shapespace.io.scans.read_scan`, :func:`~shapespace.io.meshes.write_mesh`
and :func:`~shapespace.io.meshes.check_mesh_output` (so ``shapespace fit -o``),
the head writer (:mod:`shapespace.io.head_files`, so ``fit --head``), the scan
colours, and ``batch``'s scan discovery and output names.

Adding a format takes a module with its reader and/or writer (signatures
below) and one :class:`FileFormat` in :data:`FORMATS`. Functions are named
``"module:function"`` inside :mod:`shapespace.io` and imported on first use,
so this module imports nothing heavy and no format module imports another's.

Signatures:

* ``reader(path: Path) -> (vertices (n, 3), faces (F, 3) or None)``, file
  units and order (checked and converted by the caller);
* ``writer(path, vertices, faces=None, colors=None, quality=None)``: a mesh
  or point cloud, written atomically; formats that cannot store ``quality``
  (or colours) leave it out;
* ``head_writer(files, head, stage, textures)``: ``files`` are the final
  paths (:func:`~shapespace.io.head_files.head_files`), ``stage(path)`` the
  path to write each to, ``textures`` material -> PNG file name.
"""
from __future__ import annotations

from dataclasses import dataclass
from importlib import import_module
from pathlib import Path

from ..errors import ShapespaceError

__all__ = ["FileFormat", "FORMATS", "ROLES", "formats", "suffixes", "find", "named",
           "cloud_writers", "describe", "or_list"]

#: what a format can hold
MESH, CLOUD, HEAD, COLOURS = "mesh", "cloud", "head", "colours"


@dataclass(frozen=True)
class FileFormat:
    """One file format and what this package does with it.

    Attributes
    ----------
    name : str
        Short name (``"ply"``), as ``write_mesh(fmt=...)`` and ``batch --head`` take it.
    suffixes : tuple of str
        Lower-case file suffixes with the dot; the first is the one written.
    description : str
        One line for help texts.
    holds : frozenset of str
        What it can hold: ``"mesh"`` (triangles), ``"cloud"`` (points only),
        ``"head"`` (a whole head with UVs and materials), ``"colours"`` (scan
        colours that :func:`~shapespace.io.scan_colours.read_scan_colours` reads).
    reader, writer, head_writer : str or None
        ``"module:function"`` in :mod:`shapespace.io` (see the module docstring).
    head_companions : tuple of str
        Suffixes of the files a head writes beside its main file (an OBJ's ``.mtl``).
    head_embeds_textures : bool
        The head's baked textures go inside the file (else PNGs beside it).
    head_note : str
        Said after the suffix where errors list the head formats.
    merge_corners : bool
        The format repeats a vertex in every triangle (STL): a scan read
        from it has its bit-identical corners merged.
    """

    name: str
    suffixes: tuple
    description: str
    holds: frozenset
    reader: str | None = None
    writer: str | None = None
    head_writer: str | None = None
    head_companions: tuple = ()
    head_embeds_textures: bool = False
    head_note: str = ""
    merge_corners: bool = False

    @property
    def suffix(self) -> str:
        """The suffix written (the first)."""
        return self.suffixes[0]

    def function(self, which: str):
        """The callable named by ``which`` (``"reader"``, ``"writer"`` or ``"head_writer"``)."""
        ref = getattr(self, which)
        if ref is None:
            raise ShapespaceError(f"{self.name} files have no {which.replace('_', ' ')}")
        module, _, name = ref.partition(":")
        return getattr(import_module(f"{__package__}.{module}"), name)

    def read(self, path: Path):
        """``reader(path)``: vertices (n, 3) and faces (F, 3) or None, file units and order."""
        return self.function("reader")(path)

    def write(self, path, vertices, faces=None, colors=None, quality=None) -> None:
        """``writer(...)``: a mesh or point cloud, atomically."""
        self.function("writer")(path, vertices, faces, colors=colors, quality=quality)


#: every format, in the order that lists and error messages name them
FORMATS = (
    FileFormat("glb", (".glb",), "glTF 2.0 binary: a head with UVs, materials and the expressions "
               "as morph targets (textures inside)", frozenset({HEAD, COLOURS}),
               head_writer="head_files:write_glb_head", head_embeds_textures=True,
               head_note="glTF binary with expressions"),
    FileFormat("ply", (".ply",), "PLY, binary or ASCII: meshes and point clouds, written binary with "
               "per-vertex distance (quality) and colours; a head as triangles with per-corner UVs",
               frozenset({MESH, CLOUD, HEAD, COLOURS}), reader="ply:read_ply", writer="ply:write_ply",
               head_writer="head_files:write_ply_head"),
    FileFormat("obj", (".obj",), "Wavefront OBJ: meshes with vertex colours; a head with quads, UVs "
               "and material groups (+ .mtl)", frozenset({MESH, CLOUD, HEAD, COLOURS}),
               reader="obj:read_obj", writer="obj:write_obj", head_writer="head_files:write_obj_head",
               head_companions=(".mtl",), head_note="+ .mtl"),
    FileFormat("off", (".off",), "OFF: meshes, COFF with vertex colours", frozenset({MESH, CLOUD}),
               reader="off:read_off", writer="off:write_off"),
    FileFormat("stl", (".stl",), "STL: triangles only, no colours", frozenset({MESH}),
               reader="stl:read_stl", writer="stl:write_stl", merge_corners=True),
    FileFormat("vtk", (".vtk",), "VTK legacy POLYDATA, ASCII or binary (read only)", frozenset({MESH, CLOUD}),
               reader="vtk:read_vtk"),
    FileFormat("points", (".xyz", ".txt", ".pts", ".csv", ".asc"), "point lists: x y z (3+ columns, "
               "whitespace or commas, # comments) a line (read only)", frozenset({CLOUD}),
               reader="point_lists:read_point_list"),
    FileFormat("gltf", (".gltf",), "glTF 2.0: scan colours (read only)", frozenset({COLOURS})),
)

#: the lookups, by role: which formats take part
ROLES = {
    "read-mesh": lambda f: f.reader is not None and MESH in f.holds,    # read_mesh
    "read-scan": lambda f: f.reader is not None,                        # read_scan, batch's scans
    "write-mesh": lambda f: f.writer is not None,                       # write_mesh, fit -o
    "write-head": lambda f: f.head_writer is not None,                  # fit --head, batch --head
    "colours": lambda f: COLOURS in f.holds,                            # read_scan_colours
}


def formats(role: str) -> tuple:
    """The formats of ``role`` (a key of :data:`ROLES`), in registry order."""
    keep = ROLES[role]
    return tuple(f for f in FORMATS if keep(f))


def suffixes(role: str) -> tuple:
    """Every suffix of the formats of ``role``, e.g. ``('.ply', '.obj', '.off', '.stl')`` for ``'write-mesh'``."""
    return tuple(s for f in formats(role) for s in f.suffixes)


def find(path, role: str) -> FileFormat | None:
    """The format of ``role`` that ``path``'s suffix (any case) names, or None."""
    suffix = Path(path).suffix.lower()
    return next((f for f in formats(role) if suffix in f.suffixes), None)


def named(name: str, role: str, path=None) -> FileFormat:
    """The format of ``role`` called ``name`` (any case).

    Raises
    ------
    ShapespaceError
        No such format for this role; the message lists the names (and ``path``).
    """
    key = str(name).lower()
    for f in formats(role):
        if f.name == key:
            return f
    where = f"{path}: " if path is not None else ""
    raise ShapespaceError(f"{where}unknown format {name!r} for {role} "
                          f"(use {', '.join(f.name for f in formats(role))})")


def or_list(items) -> str:
    """``'a, b or c'``."""
    items = list(items)
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " or " + items[-1]


def cloud_writers() -> str:
    """The suffixes of the mesh formats that store point clouds, e.g. ``'.ply, .obj or .off'``."""
    return or_list([f.suffix for f in formats("write-mesh") if CLOUD in f.holds])


def describe(role: str) -> str:
    """One line for help texts: each format of ``role`` with its suffixes and description."""
    return "; ".join(f"{'/'.join(f.suffixes)}: {f.description}" for f in formats(role))
