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
from ..head.eyes import LOOKS, look
from ..threads import thread_map
from . import formats
from .atomic import OutputSet

#: an expression is a morph target of a part (a GLB node) when it moves a vertex of it farther (mm)
MOVES_MM = 0.01
#: millimetres per unit of a head's ``units``
_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}

#: base colours (linear RGBA) per ICT material (their looks: :data:`shapespace.head.eyes.LOOKS`)
MATERIAL_COLOURS = {name: lk.colour for name, lk in LOOKS.items()}


def texture_paths(path, materials) -> dict:
    """The PNG beside a head file ``path`` for each textured material: material -> path."""
    p = Path(path)
    return {m: p.with_name(f"{p.stem}_{m}.png") for m in materials}


def head_files(path, textured=(), eyes=True) -> list:
    """Every file a head output ``path`` writes, for an OutputSet: the main file, its companions (an
    OBJ's MTL), and the PNG textures of the materials ``textured`` unless the format embeds them (GLB),
    with those of the eyes (:data:`~shapespace.head.eyes.EYE_TEXTURED`) when ``eyes``.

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
        from ..head.eyes import EYE_TEXTURED
        textured = list(textured) + [m for m in (EYE_TEXTURED if eyes else ()) if m not in textured]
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
    from ..head.eyes import eye_textures
    head_files(path, eyes=False)                      # the suffix first
    head = replace(head, textures={**eye_textures(head), **head.textures})
    files = head_files(path, head.textures, eyes=False)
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
    targets = [(stage(png), head.textures[material]) for material, png in pngs.items()]
    thread_map(lambda t: write_png(*t), targets)                  # zlib runs without the GIL: in parallel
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


#: zlib level of the PNG textures: 3 encodes a 2048 px skin texture in 0.6 s at 2.6 MB, Pillow's default 6
#: in 1.4 s at 2.1 MB (the continued skin's grain compresses little either way)
PNG_COMPRESS_LEVEL = 3


def write_png(path, image) -> None:
    """An (h, w, 3) uint8 image as PNG (Pillow)."""
    from PIL import Image
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(path, format="PNG", compress_level=PNG_COMPRESS_LEVEL)


def _png_bytes(image) -> bytes:
    import io
    from PIL import Image
    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(buf, format="PNG", compress_level=PNG_COMPRESS_LEVEL)
    return buf.getvalue()


# ---------------------------------------------------------------------------
# glTF 2.0 binary
# ---------------------------------------------------------------------------
def split_by_uv(head, corners=None):
    """One glTF vertex per distinct (vertex, UV) corner pair.

    Parameters
    ----------
    head : Head
    corners : ndarray (C,), optional
        The polygon corners to split (default: all).

    Returns
    -------
    source : ndarray (V,)
        Head vertex of each glTF vertex.
    uv : ndarray (V,)
        UV index of each glTF vertex.
    corner : ndarray (C,)
        glTF vertex of each corner.
    """
    pv = head.polygon_vertices if corners is None else head.polygon_vertices[corners]
    pu = head.polygon_uvs if corners is None else head.polygon_uvs[corners]
    key = pv.astype(np.int64) * (len(head.uvs) + 1) + pu
    uniq, corner = np.unique(key, return_inverse=True)
    return (uniq // (len(head.uvs) + 1)), (uniq % (len(head.uvs) + 1)), corner.ravel()


def vertex_normals(head, vertices=None) -> np.ndarray:
    """Unit normals (N, 3) float64 of the head's vertices: area-weighted over the fan triangles
    (one surface across the UV seams and the skin's parts); (0, 0, 1) for a vertex on no triangle."""
    v = np.asarray(head.vertices if vertices is None else vertices, dtype=np.float64)
    tri = head.triangles()
    n = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
    out = np.zeros_like(v)
    for k in range(3):
        np.add.at(out, tri[:, k], n)
    length = np.linalg.norm(out, axis=1)[:, None]
    return np.where(length > 0, out / np.maximum(length, 1e-300), (0.0, 0.0, 1.0))


def node_groups(head) -> list:
    """The GLB's nodes (and the OBJ's groups): ``(name, vertex ranges, polygon indices)``.

    The skin parts (:data:`~shapespace.head.asset.SKIN_PARTS`: face, head and
    neck, the mouth and eye sockets) are one surface and one node,
    ``face_and_head`` (split, their normals would crease at the parts'
    borders); every other part of the head is its own node. A polygon belongs
    to the part of its first vertex.
    """
    from ..head.asset import SKIN_PARTS
    first = head.polygon_vertices[head.polygon_offsets()]
    skin = [p for p in head.parts if p in SKIN_PARTS]
    groups = ([("face_and_head", skin)] if skin else []) + [(p, [p]) for p in head.parts if p not in SKIN_PARTS]
    out, taken = [], np.zeros(len(first), bool)
    for name, members in groups:
        ranges = [head.parts[m] for m in members]
        sel = np.zeros(len(first), bool)
        for lo, hi in ranges:
            sel |= (first >= lo) & (first < hi)
        if sel.any():
            out.append((name, ranges, np.flatnonzero(sel)))
            taken |= sel
    if not taken.all():                      # polygons of no part (a head without part records)
        out.append(("rest", [], np.flatnonzero(~taken)))
    return out


class _Blob:
    """The GLB's binary chunk, its buffer views and accessors (pygltflib objects)."""

    def __init__(self, g):
        self.g, self.data, self.views, self.accessors = g, bytearray(), [], []

    def view(self, data: np.ndarray, target=None) -> int:
        while len(self.data) % 4:
            self.data.append(0)
        data = np.ascontiguousarray(data)
        self.views.append(self.g.BufferView(buffer=0, byteOffset=len(self.data), byteLength=data.nbytes,
                                            target=target))
        self.data.extend(data.tobytes())
        return len(self.views) - 1

    def accessor(self, data: np.ndarray, kind: str, component: int, target=None, bounds=False) -> int:
        acc = self.g.Accessor(bufferView=self.view(data, target), componentType=component,
                              count=int(data.shape[0]), type=kind)
        if bounds:
            acc.min = np.atleast_1d(data.min(axis=0)).tolist()
            acc.max = np.atleast_1d(data.max(axis=0)).tolist()
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def sparse_target(self, delta: np.ndarray) -> int:
        """A morph target's POSITION: a sparse accessor (the rows that move) without a base bufferView
        (zeros), so no byteOffset either (glTF 2.0, 3.6.2.3)."""
        g = self.g
        delta = delta.astype(np.float32)
        rows = np.flatnonzero(np.abs(delta).max(axis=1) > 0).astype(np.uint32)
        if rows.size == 0:
            rows = np.array([0], np.uint32)
        acc = g.Accessor(componentType=g.FLOAT, count=int(delta.shape[0]), type=g.VEC3, byteOffset=None,
                         min=delta.min(axis=0).tolist(), max=delta.max(axis=0).tolist(),
                         sparse=g.Sparse(count=int(rows.size),
                                         indices=g.AccessorSparseIndices(bufferView=self.view(rows),
                                                                         componentType=g.UNSIGNED_INT),
                                         values=g.AccessorSparseValues(bufferView=self.view(delta[rows]))))
        self.accessors.append(acc)
        return len(self.accessors) - 1


def write_glb(path, head, units="m", animation=None) -> None:
    """glTF 2.0 binary: a node per part (:func:`node_groups`) under a root ``head`` node, each with its
    mesh (POSITION, NORMAL, TEXCOORD_0; a primitive per material), the expressions that move the
    part as its morph targets (named in ``extras.targetNames``, ``weights`` the fitted ones), the
    textures embedded (the scan's and the eyes'), and ``animation``'s morph weights when given."""
    import pygltflib as g
    scale = _TO_MM[head.units] * (1e-3 if units == "m" else 1.0)     # head units -> the GLB's
    blob = _Blob(g)
    normals = vertex_normals(head)
    deltas = head.expression_deltas if head.expression_deltas is not None else np.zeros((0,) + head.vertices.shape)
    names = list(head.expression_names)
    # a part's morph targets: the expressions that move it by more than 0.01 mm (ICT's shapes carry
    # 0.001 mm of rounding noise everywhere)
    moves = np.abs(deltas).max(axis=2) * _TO_MM[head.units] > MOVES_MM if len(deltas) else \
        np.zeros((0, head.n_vertices), bool)
    images, texture_of = [], {}
    textures = head.textures or {}
    encoded = thread_map(_png_bytes, textures.values())            # zlib runs without the GIL: in parallel
    for name, png in zip(textures, encoded):
        images.append(g.Image(bufferView=blob.view(np.frombuffer(png, dtype=np.uint8)), mimeType="image/png",
                              name=name))
        texture_of[name] = len(texture_of)
    materials = []
    for name in head.material_names:
        lk = look(name, textured=name in texture_of)
        pbr = g.PbrMetallicRoughness(baseColorFactor=list(lk.colour), metallicFactor=0.0,
                                     roughnessFactor=lk.roughness)
        if name in texture_of:    # UV tiles beyond 0..1 wrap (the default sampler repeats)
            pbr.baseColorTexture = g.TextureInfo(index=texture_of[name], texCoord=0)
        materials.append(g.Material(name=name, doubleSided=lk.double_sided, alphaMode=lk.alpha,
                                    alphaCutoff=0.5 if lk.alpha == "MASK" else None, pbrMetallicRoughness=pbr))
    offsets = head.polygon_offsets()
    sel_tri = head.triangle_corners()
    tri_poly = np.repeat(np.arange(len(head.polygon_sizes)), head.polygon_sizes - 2)
    tri_material = head.polygon_material[tri_poly]
    meshes, nodes, mesh_targets = [], [], []
    for group, _, polys in node_groups(head):
        sizes = head.polygon_sizes[polys]
        corners = np.repeat(offsets[polys], sizes) + np.arange(int(sizes.sum())) - np.repeat(np.cumsum(sizes) - sizes,
                                                                                          sizes)
        source, uv_index, corner_vertex = split_by_uv(head, corners)
        local = np.full(int(head.polygon_sizes.sum()), -1, np.int64)
        local[corners] = corner_vertex
        texcoords = head.uvs[uv_index].astype(np.float32).copy()
        texcoords[:, 1] = 1.0 - texcoords[:, 1]              # glTF's v runs downwards
        attrs = dict(POSITION=blob.accessor((head.vertices[source] * scale).astype(np.float32), g.VEC3, g.FLOAT,
                                            g.ARRAY_BUFFER, bounds=True),
                     NORMAL=blob.accessor(normals[source].astype(np.float32), g.VEC3, g.FLOAT, g.ARRAY_BUFFER),
                     TEXCOORD_0=blob.accessor(texcoords, g.VEC2, g.FLOAT, g.ARRAY_BUFFER))
        moving = np.flatnonzero(moves[:, source].any(axis=1)).tolist()
        targets = [blob.sparse_target(deltas[k][source] * scale) for k in moving]
        in_group = np.isin(tri_poly, polys)
        primitives = []
        for m in np.unique(head.polygon_material[polys]):
            tri = local[sel_tri[in_group & (tri_material == m)]].astype(np.uint32)
            idx = blob.accessor(tri.reshape(-1), g.SCALAR, g.UNSIGNED_INT, g.ELEMENT_ARRAY_BUFFER)
            primitives.append(g.Primitive(attributes=g.Attributes(**attrs), indices=idx, material=int(m),
                                          targets=[g.Attributes(POSITION=t) for t in targets]))
        target_names = [names[k] for k in moving]
        mesh = g.Mesh(name=group, primitives=primitives,
                      extras={"targetNames": target_names} if target_names else {})
        if target_names:
            mesh.weights = [float(head.expression_weights.get(n, 0.0)) for n in target_names]
        meshes.append(mesh)
        mesh_targets.append(target_names)
        nodes.append(g.Node(mesh=len(meshes) - 1, name=group))
    root = g.Node(name="head", children=list(range(len(nodes))))
    gltf = g.GLTF2(asset=g.Asset(generator="shapespace", version="2.0"), scene=0,
                   scenes=[g.Scene(nodes=[len(nodes)])], nodes=nodes + [root], meshes=meshes,
                   materials=materials, images=images, samplers=[g.Sampler()] if images else [],
                   textures=[g.Texture(source=i, sampler=0) for i in range(len(images))])
    if animation is not None:
        gltf.animations = [_weights_animation(g, blob, animation, mesh_targets, head.expression_weights)]
    gltf.accessors, gltf.bufferViews = blob.accessors, blob.views
    gltf.buffers = [g.Buffer(byteLength=len(blob.data))]
    gltf.set_binary_blob(bytes(blob.data))
    Path(path).write_bytes(b"".join(gltf.save_to_bytes()))


def _weights_animation(g, blob, animation, mesh_targets, static) -> object:
    """One glTF animation of the morph weights: a LINEAR sampler per node whose mesh has any of the
    animated targets (its other targets keep their ``static`` weight)."""
    times = animation["times"].astype(np.float32)
    column = {n: k for k, n in enumerate(animation["names"])}
    t_acc = blob.accessor(times, g.SCALAR, g.FLOAT, bounds=True)
    samplers, channels = [], []
    for node, targets in enumerate(mesh_targets):
        if not any(n in column for n in targets):
            continue
        w = np.stack([animation["weights"][:, column[n]] if n in column
                      else np.full(len(times), float(static.get(n, 0.0))) for n in targets], axis=1)
        out = blob.accessor(w.astype(np.float32).reshape(-1), g.SCALAR, g.FLOAT)
        samplers.append(g.AnimationSampler(input=t_acc, output=out, interpolation="LINEAR"))
        channels.append(g.AnimationChannel(sampler=len(samplers) - 1,
                                           target=g.AnimationChannelTarget(node=node, path="weights")))
    return g.Animation(name="expressions", samplers=samplers, channels=channels)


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
    """OBJ with ``v``, ``vt`` and ``f v/vt`` polygons: a group (``g``) per part as the GLB's nodes
    (:func:`node_groups`), smooth-shaded (``s 1``), its polygons by ``usemtl``."""
    offsets = head.polygon_offsets()
    out = [f"# shapespace fitted head ({head.units}), {head.n_vertices} vertices\n", f"mtllib {mtl_name}\n",
           _format_rows("v %.6g %.6g %.6g", head.vertices), _format_rows("vt %.6f %.6f", head.uvs)]
    corners = np.char.add(np.char.add((head.polygon_vertices + 1).astype(str), "/"),
                          (head.polygon_uvs + 1).astype(str))
    for group, _, group_polys in node_groups(head):
        out.append(f"g {group}\ns 1\n")
        for m in np.unique(head.polygon_material[group_polys]):
            polys = group_polys[head.polygon_material[group_polys] == m]
            out.append(f"usemtl {head.material_names[m]}\n")
            for size in np.unique(head.polygon_sizes[polys]):
                sel = polys[head.polygon_sizes[polys] == size]
                idx = offsets[sel][:, None] + np.arange(size)
                rows = corners[idx]
                out.append("\n".join("f " + " ".join(r) for r in rows.tolist()) + "\n")
    Path(path).write_text("".join(out), encoding="utf-8")


def write_mtl(path, material_names, textures=None) -> None:
    """The MTL of :func:`write_obj`: diffuse colour and opacity (``d``) per material, ``map_Kd`` for
    the textures (``textures``: material -> PNG file name beside the MTL), ``map_d`` for those whose
    alpha cuts them out or blends them (the lashes, the eye occlusion)."""
    textures = textures or {}
    lines = ["# shapespace fitted head materials\n"]
    for name in material_names:
        lk = look(name, textured=name in textures)
        r, gr, b, a = lk.colour
        maps = ""
        if name in textures:
            maps = f"map_Kd {textures[name]}\n" + (f"map_d {textures[name]}\n" if lk.alpha != "OPAQUE" else "")
        ns = 1000.0 * (1.0 - lk.roughness) ** 2 + 4.0
        lines.append(f"newmtl {name}\nKa 0 0 0\nKd {r:.3f} {gr:.3f} {b:.3f}\nKs 0.05 0.05 0.05\n"
                     f"Ns {ns:.0f}\nd {a:.2f}\nillum 2\n" + maps + "\n")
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
