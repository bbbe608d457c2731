"""Writing a fitted head (:class:`~shapespace.head.mesh.Head`): glTF 2.0 binary, OBJ + MTL, PLY.

The head formats are records of :mod:`shapespace.io.formats` (suffix, the
files written beside the main one, whether textures are embedded); each
names its writer here (``write_*_head``).

glTF goes through pygltflib (a maintained glTF 2.0 library: it owns the JSON
schema, the binary chunk layout and the padding rules, so none of that is
packed by hand here). glTF stores one attribute set per vertex, so vertices
are split where a vertex has several UVs (the UV seams); morph targets are
sparse accessors (an expression moves a part of the head only), and their
names go into ``mesh.extras.targetNames``, where Blender's glTF importer
reads shape-key names.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from ..errors import ShapespaceError
from . import formats
from .atomic import OutputSet

#: millimetres per unit of a head's ``units``
_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}

#: base colours (linear RGBA) per ICT material; names not listed are grey
MATERIAL_COLOURS = {
    "M_Face": (0.80, 0.56, 0.45, 1.0), "M_BackHead": (0.80, 0.56, 0.45, 1.0),
    "M_GumsTongue": (0.70, 0.25, 0.25, 1.0), "M_Teeth": (0.92, 0.90, 0.82, 1.0),
    "M_ScleraLeft": (0.95, 0.95, 0.93, 1.0), "M_ScleraRight": (0.95, 0.95, 0.93, 1.0),
    "M_IrisLeft": (0.20, 0.28, 0.35, 1.0), "M_IrisRight": (0.20, 0.28, 0.35, 1.0),
    "M_LacrimalFluid": (0.90, 0.90, 0.95, 0.15), "M_EyeBlend": (0.50, 0.40, 0.35, 0.15),
    "M_EyeOcclusion": (0.30, 0.25, 0.22, 0.15), "M_EyeLashes": (0.05, 0.04, 0.03, 1.0),
}


def texture_paths(path, materials) -> dict:
    """The PNG beside a head file ``path`` for each textured material: material -> path."""
    p = Path(path)
    return {m: p.with_name(f"{p.stem}_{m}.png") for m in materials}


def head_files(path, textured=()) -> list:
    """Every file a head output ``path`` writes, for an OutputSet: the main file, its companions (an
    OBJ's MTL), and the PNG textures of the materials ``textured`` unless the format embeds them (GLB).

    Raises
    ------
    ShapespaceError
        The suffix names no head format of :mod:`shapespace.io.formats`.
    """
    p = Path(path)
    fmt = formats.find(p, "write-head")
    if fmt is None:
        listed = [f.suffix + (f" ({f.head_note})" if f.head_note else "") for f in formats.formats("write-head")]
        raise ShapespaceError(f"{p}: a head is written as {formats.or_list(listed)}; "
                              f"got {p.suffix.lower() or 'no suffix'!r}")
    files = [p] + [p.with_suffix(s) for s in fmt.head_companions]
    if not fmt.head_embeds_textures:
        files += list(texture_paths(p, textured).values())
    return files


def write_head(path, head, stage=None, *, animation=None, posed=None, glb_units=None) -> list:
    """Write ``head`` to ``path`` (format by suffix); all files or none. Returns the final paths.

    Parameters
    ----------
    path : path
        ``.glb``, ``.obj`` (+ ``.mtl``) or ``.ply`` (:mod:`shapespace.io.formats`).
    head : Head
        Its ``vertices`` are the neutral head; ``expression_weights`` the scan's expression.
    stage : callable(final path) -> staging path, optional
        An OutputSet's ``staging`` when the caller writes other files together with these.
    animation : dict, optional
        GLB only: ``times`` (F,) seconds, ``weights`` (F, E) and ``names`` (E
        expression names): one glTF animation of the morph weights of every
        mesh that has those targets (linear interpolation).
    posed : bool, optional
        OBJ and PLY (no shape keys): write the head with ``expression_weights``
        applied; default: ``head.head_expression == "fitted"``. A GLB is always
        neutral, its ``mesh.weights`` the fitted weights.
    glb_units : str, optional
        ``"m"`` (glTF's unit) or ``"mm"``: the GLB's positions; default ``head.glb_units``.

    Raises
    ------
    ShapespaceError
        An unknown suffix, an animation for a format other than GLB, or an
        animation whose arrays do not fit together or name unknown expressions.
    """
    files = head_files(path, head.textures)
    fmt = formats.find(files[0], "write-head")
    settings = {}
    if fmt.head_embeds_textures:          # the GLB
        settings["glb_units"] = _glb_units(head.glb_units if glb_units is None else glb_units)
        if animation is not None:
            settings["animation"] = check_animation(animation, head, files[0])
    else:
        if animation is not None:
            raise ShapespaceError(f"{files[0]}: an animation is written to a .glb head only")
        if posed if posed is not None else head.head_expression == "fitted":
            head = replace(head, vertices=head.posed_vertices())
    if stage is not None:
        _write(files, head, stage, settings)
        return files
    with OutputSet(files) as outputs:
        _write(files, head, outputs.staging, settings)
        outputs.commit()
    return files


def _glb_units(units) -> str:
    if units not in ("m", "mm"):
        raise ShapespaceError(f"glb_units must be 'm' or 'mm', got {units!r}")
    return units


def check_animation(animation, head, path) -> dict:
    """``animation`` as float arrays: times (F,) increasing, weights (F, E), names (E) of the head's expressions.

    Raises
    ------
    ShapespaceError
        One line naming ``path`` and the field.
    """
    try:
        times = np.asarray(animation["times"], dtype=np.float64).reshape(-1)
        weights = np.asarray(animation["weights"], dtype=np.float64)
        names = [str(n) for n in animation["names"]]
    except (KeyError, TypeError, ValueError) as exc:
        raise ShapespaceError(f"{path}: animation needs times, weights and names ({exc})") from None
    if weights.ndim == 1:
        weights = weights.reshape(-1, 1)
    if times.size == 0 or weights.shape != (times.size, len(names)):
        raise ShapespaceError(f"{path}: animation weights have shape {weights.shape}, expected "
                              f"({times.size}, {len(names)}) (frames, names)")
    if not (np.all(np.isfinite(times)) and np.all(np.isfinite(weights))) or np.any(np.diff(times) <= 0):
        raise ShapespaceError(f"{path}: animation times must be finite and increasing, weights finite")
    unknown = [n for n in names if n not in head.expression_names]
    if unknown:
        raise ShapespaceError(f"{path}: animation names expression {unknown[0]!r}, which the head has not")
    return {"times": times, "weights": weights, "names": names}


def _write(files, head, stage, settings) -> None:
    """The PNG textures beside the head (unless its format embeds them), then its format's files."""
    fmt = formats.find(files[0], "write-head")
    pngs = {} if fmt.head_embeds_textures else texture_paths(files[0], head.textures)
    for material, png in pngs.items():
        write_png(stage(png), head.textures[material])
    fmt.function("head_writer")(files, head, stage, {m: p.name for m, p in pngs.items()}, **settings)


def write_glb_head(files, head, stage, textures, *, glb_units="m", animation=None) -> None:
    """The GLB of a head (``files[0]``; the textures are embedded, ``textures`` is empty)."""
    write_glb(stage(files[0]), head, units=glb_units, animation=animation)


def write_obj_head(files, head, stage, textures) -> None:
    """The OBJ (``files[0]``) and its MTL (``files[1]``) of a head, naming the PNG ``textures``."""
    write_obj(stage(files[0]), head, mtl_name=files[1].name)
    write_mtl(stage(files[1]), head.material_names, textures)


def write_ply_head(files, head, stage, textures) -> None:
    """The PLY of a head (``files[0]``), naming the PNG ``textures``."""
    write_ply(stage(files[0]), head, textures)


def write_png(path, image) -> None:
    """An (h, w, 3) uint8 image as PNG (Pillow)."""
    from PIL import Image
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(path, format="PNG")


def _png_bytes(image) -> bytes:
    import io
    from PIL import Image
    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


# ---------------------------------------------------------------------------
# glTF 2.0 binary
# ---------------------------------------------------------------------------
def split_by_uv(head):
    """One glTF vertex per distinct (vertex, UV) corner pair.

    Returns
    -------
    source : ndarray (V,)
        Head vertex of each glTF vertex.
    uv : ndarray (V,)
        UV index of each glTF vertex.
    corner : ndarray (C,)
        glTF vertex of each polygon corner.
    """
    key = head.polygon_vertices.astype(np.int64) * (len(head.uvs) + 1) + head.polygon_uvs
    uniq, corner = np.unique(key, return_inverse=True)
    return (uniq // (len(head.uvs) + 1)), (uniq % (len(head.uvs) + 1)), corner.ravel()


def write_glb(path, head, units="m", animation=None) -> None:
    """glTF 2.0 binary: one mesh, one primitive per material, the expressions as morph targets."""
    import pygltflib as g
    source, uv_index, corner = split_by_uv(head)
    scale = _TO_MM[head.units] * (1e-3 if units == "m" else 1.0)     # head units -> the GLB's
    positions = (head.vertices[source] * scale).astype(np.float32)
    texcoords = head.uvs[uv_index].astype(np.float32).copy()
    texcoords[:, 1] = 1.0 - texcoords[:, 1]              # glTF's v runs downwards
    tri_corners = head.triangle_corners()
    tri = corner[tri_corners].astype(np.uint32)
    tri_material = np.repeat(head.polygon_material, head.polygon_sizes - 2)

    blob = bytearray()
    views, accessors = [], []

    def add_view(data: np.ndarray, target=None) -> int:
        while len(blob) % 4:
            blob.append(0)
        views.append(g.BufferView(buffer=0, byteOffset=len(blob), byteLength=data.nbytes, target=target))
        blob.extend(data.tobytes())
        return len(views) - 1

    def add_accessor(data: np.ndarray, kind: str, component: int, target=None, bounds=False) -> int:
        view = add_view(np.ascontiguousarray(data), target)
        acc = g.Accessor(bufferView=view, componentType=component, count=int(data.shape[0]), type=kind)
        if bounds:
            acc.min = data.min(axis=0).tolist()
            acc.max = data.max(axis=0).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    def add_sparse_target(delta: np.ndarray) -> int:
        rows = np.flatnonzero(np.abs(delta).max(axis=1) > 0).astype(np.uint32)
        if rows.size == 0:
            rows = np.array([0], np.uint32)
        vals = np.ascontiguousarray(delta[rows].astype(np.float32))
        iv = add_view(rows)
        vv = add_view(vals)
        full = delta.astype(np.float32)
        acc = g.Accessor(componentType=g.FLOAT, count=int(delta.shape[0]), type=g.VEC3,
                         min=full.min(axis=0).tolist(), max=full.max(axis=0).tolist(),
                         sparse=g.Sparse(count=int(rows.size),
                                         indices=g.AccessorSparseIndices(bufferView=iv, componentType=g.UNSIGNED_INT),
                                         values=g.AccessorSparseValues(bufferView=vv)))
        accessors.append(acc)
        return len(accessors) - 1

    pos_acc = add_accessor(positions, g.VEC3, g.FLOAT, g.ARRAY_BUFFER, bounds=True)
    uv_acc = add_accessor(texcoords, g.VEC2, g.FLOAT, g.ARRAY_BUFFER)
    deltas = head.expression_deltas if head.expression_deltas is not None else np.zeros((0, 1, 3))
    targets = [g.Attributes(POSITION=add_sparse_target(d[source] * scale)) for d in deltas]
    images, textures = [], {}
    for name, image in (head.textures or {}).items():
        images.append(g.Image(bufferView=add_view(np.frombuffer(_png_bytes(image), dtype=np.uint8)),
                              mimeType="image/png", name=name))
        textures[name] = len(textures)
    materials, primitives = [], []
    for m, name in enumerate(head.material_names):
        sel = tri[tri_material == m]
        if len(sel) == 0:
            continue
        colour = MATERIAL_COLOURS.get(name, (0.6, 0.6, 0.6, 1.0))
        pbr = g.PbrMetallicRoughness(baseColorFactor=list(colour), metallicFactor=0.0, roughnessFactor=0.6)
        if name in textures:      # the scan's colours; UV tiles beyond 0..1 wrap (the default sampler)
            pbr.baseColorFactor = [1.0, 1.0, 1.0, 1.0]
            pbr.baseColorTexture = g.TextureInfo(index=textures[name], texCoord=0)
        materials.append(g.Material(
            name=name, doubleSided=name in ("M_EyeLashes",),
            alphaMode=g.BLEND if colour[3] < 1 else g.OPAQUE, pbrMetallicRoughness=pbr))
        idx = add_accessor(sel.reshape(-1), g.SCALAR, g.UNSIGNED_INT, g.ELEMENT_ARRAY_BUFFER)
        primitives.append(g.Primitive(attributes=g.Attributes(POSITION=pos_acc, TEXCOORD_0=uv_acc),
                                      indices=idx, material=len(materials) - 1,
                                      targets=[g.Attributes(POSITION=t.POSITION) for t in targets]))
    names = list(head.expression_names)
    mesh = g.Mesh(name="head", primitives=primitives,
                  weights=[float(head.expression_weights.get(n, 0.0)) for n in names],
                  extras={"targetNames": names} if names else {})
    gltf = g.GLTF2(asset=g.Asset(generator="shapespace", version="2.0"),
                   scene=0, scenes=[g.Scene(nodes=[0])], nodes=[g.Node(mesh=0, name="head")],
                   meshes=[mesh], materials=materials, accessors=accessors, bufferViews=views,
                   buffers=[g.Buffer(byteLength=len(blob))],
                   images=images, samplers=[g.Sampler()] if images else [],
                   textures=[g.Texture(source=i, sampler=0) for i in range(len(images))])
    gltf.set_binary_blob(bytes(blob))
    data = b"".join(gltf.save_to_bytes())
    Path(path).write_bytes(data)


# ---------------------------------------------------------------------------
# OBJ + MTL, PLY
# ---------------------------------------------------------------------------
def _format_rows(fmt: str, rows: np.ndarray) -> str:
    """Rows of numbers as text lines, one ``fmt % row`` each (vectorised through numpy's savetxt)."""
    import io
    buf = io.StringIO()
    np.savetxt(buf, rows, fmt=fmt)
    return buf.getvalue()


def write_obj(path, head, mtl_name: str) -> None:
    """OBJ with ``v``, ``vt`` and ``f v/vt`` polygons grouped by ``usemtl``."""
    offsets = head.polygon_offsets()
    out = [f"# shapespace fitted head ({head.units}), {head.n_vertices} vertices\n", f"mtllib {mtl_name}\n",
           _format_rows("v %.6g %.6g %.6g", head.vertices), _format_rows("vt %.6f %.6f", head.uvs)]
    corners = np.char.add(np.char.add((head.polygon_vertices + 1).astype(str), "/"),
                          (head.polygon_uvs + 1).astype(str))
    for m, name in enumerate(head.material_names):
        polys = np.flatnonzero(head.polygon_material == m)
        if polys.size == 0:
            continue
        out.append(f"usemtl {name}\n")
        for size in np.unique(head.polygon_sizes[polys]):
            sel = polys[head.polygon_sizes[polys] == size]
            idx = offsets[sel][:, None] + np.arange(size)
            rows = corners[idx]
            out.append("\n".join("f " + " ".join(r) for r in rows.tolist()) + "\n")
    Path(path).write_text("".join(out), encoding="utf-8")


def write_mtl(path, material_names, textures=None) -> None:
    """The MTL of :func:`write_obj`: diffuse colour and opacity per material, ``map_Kd`` for the
    baked textures (``textures``: material -> PNG file name beside the MTL)."""
    textures = textures or {}
    lines = ["# shapespace fitted head materials\n"]
    for name in material_names:
        r, gr, b, a = MATERIAL_COLOURS.get(name, (0.6, 0.6, 0.6, 1.0))
        if name in textures:
            r = gr = b = 1.0
        lines.append(f"newmtl {name}\nKa 0 0 0\nKd {r:.3f} {gr:.3f} {b:.3f}\nKs 0.05 0.05 0.05\n"
                     f"Ns 18\nd {a:.2f}\nillum 2\n" + (f"map_Kd {textures[name]}\n" if name in textures else "")
                     + "\n")
    Path(path).write_text("".join(lines), encoding="utf-8")


def write_ply(path, head, textures=None) -> None:
    """Binary PLY of the fan-split polygons with MeshLab's per-corner UVs (``texcoord`` face lists).

    MeshLab (and trimesh) read it with wedge texture coordinates; the quads
    stay quads in the OBJ and glTF outputs. Baked textures (``textures``:
    material -> PNG file name) are named by ``comment TextureFile`` lines, and
    each triangle's ``texnumber`` is its texture (-1: none), MeshLab's
    convention; UVs of a material's tile are shifted into 0..1.
    """
    textures = textures or {}
    corners = head.triangle_corners()
    tri_material = np.repeat(head.polygon_material, head.polygon_sizes - 2)
    n, t = head.n_vertices, len(corners)
    names = list(textures)
    header = ("ply\nformat binary_little_endian 1.0\ncomment shapespace fitted head\n"
              + "".join(f"comment TextureFile {textures[m]}\n" for m in names) +
              f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
              f"element face {t}\nproperty list uchar int vertex_indices\n"
              "property list uchar float texcoord\nproperty int texnumber\nproperty short material\n"
              "end_header\n")
    dt = np.dtype([("n", "u1"), ("v", "<i4", (3,)), ("m", "u1"), ("t", "<f4", (6,)), ("tex", "<i4"),
                   ("mat", "<i2")])
    rec = np.empty(t, dt)
    rec["n"], rec["m"] = 3, 6
    rec["v"] = head.polygon_vertices[corners]
    uv = head.uvs[head.polygon_uvs[corners]].astype(np.float32)           # (t, 3, 2)
    tex = np.full(t, -1, np.int32)
    for k, m in enumerate(names):
        sel = tri_material == head.material_names.index(m)
        tex[sel] = k
        uv[sel, :, 0] -= np.floor(np.median(uv[sel, :, 0]))
    rec["t"] = uv.reshape(t, 6)
    rec["tex"] = tex
    rec["mat"] = tri_material
    Path(path).write_bytes(header.encode("ascii") + head.vertices.astype("<f4").tobytes() + rec.tobytes())
