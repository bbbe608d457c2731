"""The eyes of the ICT head as an artist renders them: a transparent cornea, an iris, lashes with alpha.

ICT-FaceKit's eyeball is two shells: the outer one (``M_Sclera*``) carries the
sclera *and* the cornea's bulge in front of the iris, the inner one
(``M_Iris*``) the iris disc (about 11.5 mm across, 10 mm in front of the
eye's centre) and the inside of the eye. An opaque outer shell hides the iris;
here its front, the cornea, is its own transparent material (``M_Cornea*``,
split by UVs: the sclera's UVs are polar around the cornea's apex at
(0.5, 0.5); the cornea is cut at the UV radius 0.125, the vertex ring 32 degrees
from the eye's axis, just beyond the iris disc's edge at 31). The inner shell
gets a procedural iris texture (pupil, fibres, limbal ring) laid out by
geometry (each texel's angle from the eye's axis);
the lash cards get dark strands on an alpha texture; the eye occlusion
(the lids' shadow on the eye), the eye blend and the tear film are thin and
transparent. :data:`LOOKS` holds every head material's look for the writers
(GLB, OBJ/MTL, PLY) and the hosts.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: the sclera material of each eye -> its cornea's material (split off by :func:`split_cornea`)
CORNEA_OF = {"M_ScleraLeft": "M_CorneaLeft", "M_ScleraRight": "M_CorneaRight"}
#: the iris material of each eye -> its sclera material (the eye's axis comes from the sclera)
SCLERA_OF = {"M_IrisLeft": "M_ScleraLeft", "M_IrisRight": "M_ScleraRight"}
#: UV radius of the cornea around the sclera shell's UV centre: the vertex ring at 32 degrees from the
#: eye's axis, just beyond the iris disc (an opaque sclera from there hides the recessed shell behind)
CORNEA_UV_RADIUS = 0.125
#: the iris's outer edge and the pupil's, degrees from the eye's axis (ICT's iris disc ends at ~31)
IRIS_DEGREES, PUPIL_DEGREES = 30.0, 9.0
#: a neutral brown iris (sRGB 0..1) when the scan says nothing about the eyes
DEFAULT_IRIS = (0.36, 0.23, 0.13)
#: the materials that get a procedural texture (:func:`eye_textures`)
EYE_TEXTURED = ("M_IrisLeft", "M_IrisRight", "M_EyeLashes", "M_EyeOcclusion")


@dataclass(frozen=True)
class Look:
    """How a head material renders.

    Attributes
    ----------
    colour : tuple of 4 float
        Base colour (linear RGB) and alpha, multiplied with its texture when it has one.
    alpha : str
        ``"OPAQUE"``, ``"BLEND"`` (smooth transparency) or ``"MASK"`` (cut out at 0.5), glTF's names.
    double_sided : bool
        Both faces render (cards seen from either side).
    roughness : float
        0 (mirror) .. 1 (matte).
    """

    colour: tuple
    alpha: str = "OPAQUE"
    double_sided: bool = False
    roughness: float = 0.6


SKIN = (0.80, 0.56, 0.45, 1.0)
LOOKS = {
    "M_Face": Look(SKIN, roughness=0.55), "M_BackHead": Look(SKIN, roughness=0.6),
    "M_GumsTongue": Look((0.55, 0.16, 0.16, 1.0), roughness=0.35),
    "M_Teeth": Look((0.85, 0.82, 0.72, 1.0), roughness=0.35),
    "M_ScleraLeft": Look((0.86, 0.84, 0.80, 1.0), roughness=0.3),
    "M_ScleraRight": Look((0.86, 0.84, 0.80, 1.0), roughness=0.3),
    "M_CorneaLeft": Look((1.0, 1.0, 1.0, 0.06), "BLEND", roughness=0.02),
    "M_CorneaRight": Look((1.0, 1.0, 1.0, 0.06), "BLEND", roughness=0.02),
    "M_IrisLeft": Look((1.0, 1.0, 1.0, 1.0), roughness=0.4),
    "M_IrisRight": Look((1.0, 1.0, 1.0, 1.0), roughness=0.4),
    "M_LacrimalFluid": Look((0.90, 0.90, 0.95, 0.10), "BLEND", roughness=0.05),
    "M_EyeBlend": Look((0.70, 0.50, 0.42, 0.12), "BLEND", roughness=0.5),
    "M_EyeOcclusion": Look((1.0, 1.0, 1.0, 1.0), "BLEND", roughness=0.9),
    "M_EyeLashes": Look((1.0, 1.0, 1.0, 1.0), "MASK", double_sided=True, roughness=0.7),
}
GREY = Look((0.6, 0.6, 0.6, 1.0))


def look(name: str, textured: bool = False) -> Look:
    """The :class:`Look` of material ``name`` (grey when unknown); a skin material with the scan's
    texture has a white base colour (the texture is the colour)."""
    out = LOOKS.get(name, GREY)
    if textured and name not in EYE_TEXTURED:
        return Look((1.0, 1.0, 1.0, out.colour[3]), out.alpha, out.double_sided, out.roughness)
    return out


# ---------------------------------------------------------------------------
# the cornea split (on the asset)
# ---------------------------------------------------------------------------
def split_cornea(material_names, polygon_material, polygon_sizes, polygon_uvs, uvs):
    """The sclera polygons inside the limbus as their own cornea material.

    Parameters
    ----------
    material_names : list of str
    polygon_material : ndarray (P,)
    polygon_sizes, polygon_uvs : ndarray
        The flattened polygons (:class:`~shapespace.head.asset.PolygonLayout`).
    uvs : ndarray (U, 2)

    Returns
    -------
    (list of str, ndarray (P,))
        The names with ``M_CorneaLeft/Right`` appended and the polygons'
        materials; unchanged when there is no sclera or the split is done.
    """
    names = list(material_names)
    todo = [s for s in CORNEA_OF if s in names and CORNEA_OF[s] not in names]
    if not todo:
        return names, polygon_material
    out = np.array(polygon_material, copy=True)
    offsets = np.concatenate([[0], np.cumsum(polygon_sizes[:-1], dtype=np.int64)])
    corner_uv = uvs[polygon_uvs]
    mean_uv = np.add.reduceat(corner_uv, offsets, axis=0) / np.asarray(polygon_sizes)[:, None]
    inside = np.linalg.norm(mean_uv - 0.5, axis=1) < CORNEA_UV_RADIUS
    for sclera in todo:
        names.append(CORNEA_OF[sclera])
        out[(np.asarray(polygon_material) == names.index(sclera)) & inside] = len(names) - 1
    return names, out.astype(np.asarray(polygon_material).dtype)


# ---------------------------------------------------------------------------
# procedural textures (on a fitted head)
# ---------------------------------------------------------------------------
def eye_axis(head, sclera: str):
    """Centre (3,) and unit axis (3,) of the eye whose outer shell is material ``sclera`` (and its cornea).

    The centre is the shell's vertex mean, the axis points to the corner
    whose UV is nearest the shell's UV centre (the cornea's apex).
    """
    mats = [head.material_names.index(m) for m in (sclera, CORNEA_OF.get(sclera)) if m in head.material_names]
    polys = np.flatnonzero(np.isin(head.polygon_material, mats))
    offsets = head.polygon_offsets()
    corners = np.concatenate([np.arange(offsets[p], offsets[p] + head.polygon_sizes[p]) for p in polys])
    verts = head.vertices[head.polygon_vertices[corners]].astype(np.float64)
    centre = np.unique(head.polygon_vertices[corners])
    centre = head.vertices[centre].astype(np.float64).mean(axis=0)
    apex = verts[np.argmin(np.linalg.norm(head.uvs[head.polygon_uvs[corners]] - 0.5, axis=1))]
    axis = apex - centre
    return centre, axis / max(np.linalg.norm(axis), 1e-12)


def _texels(head, material: str, size: int):
    """The texels of ``material``'s UV tile its triangles cover: flat index (K,) and 3D point (K, 3)."""
    from .texture import rasterize
    tri_material = np.repeat(head.polygon_material, head.polygon_sizes - 2)
    tris = head.triangle_corners()[tri_material == head.material_names.index(material)]
    uv = head.uvs[head.polygon_uvs[tris]].astype(np.float64)
    tile = np.floor(np.median(uv[:, :, 0]))
    texel = np.stack([(uv[:, :, 0] - tile) * size - 0.5, (1.0 - uv[:, :, 1]) * size - 0.5], axis=2)
    idx, tri, bary = rasterize(texel, size)
    xyz = np.einsum("kc,kcj->kj", bary, head.vertices[head.polygon_vertices[tris[tri]]].astype(np.float64))
    return idx, xyz, tris, tri, bary


def _pad(img, covered):
    """Texels outside the islands take the nearest covered texel's value (no dark rims when filtered)."""
    from scipy import ndimage
    if covered.any() and not covered.all():
        _, (iy, ix) = ndimage.distance_transform_edt(~covered, return_indices=True)
        img[~covered] = img[iy[~covered], ix[~covered]]
    return img


def iris_texture(head, material: str, colour=DEFAULT_IRIS, size: int = 512, seed: int = 0) -> np.ndarray:
    """A procedural iris on the inner eye shell ``material``: (size, size, 3) uint8, row 0 at the top.

    By each texel's angle ``a`` from the eye's axis: the pupil (a < 9 deg),
    the iris (to 30 deg: radial fibres, a darker collarette and limbal ring,
    ``colour`` in sRGB 0..1), the sclera's white beyond.
    """
    centre, axis = eye_axis(head, SCLERA_OF[material])
    idx, xyz, *_ = _texels(head, material, size)
    d = xyz - centre
    r = np.linalg.norm(d, axis=1)
    a = np.degrees(np.arccos(np.clip(d @ axis / np.maximum(r, 1e-12), -1, 1)))
    ref = np.cross(axis, [0.0, 1.0, 0.0] if abs(axis[1]) < 0.9 else [1.0, 0.0, 0.0])
    ref /= np.linalg.norm(ref)
    phi = np.arctan2(d @ np.cross(axis, ref), d @ ref)
    rng = np.random.default_rng(seed)
    k = np.arange(1, 40)
    amp, ph = rng.uniform(0.2, 1.0, k.size) / k ** 0.5, rng.uniform(0, 2 * np.pi, k.size)
    grid = np.linspace(-np.pi, np.pi, 4097)
    profile = np.sin(np.outer(grid, 3 * k) + ph) @ amp          # radial fibres: a random profile in phi
    fibres = np.interp(phi, grid, 0.5 + 0.5 * profile / np.abs(profile).max())
    t = np.clip((a - PUPIL_DEGREES) / (IRIS_DEGREES - PUPIL_DEGREES), 0, 1)      # 0 pupil edge .. 1 limbus
    base = np.asarray(colour, dtype=np.float64)
    shade = 0.75 + 0.5 * fibres[:, None] * (0.6 + 0.4 * t[:, None])
    iris = base * shade * (1.0 + 0.35 * np.exp(-((t - 0.3) / 0.12) ** 2))[:, None]      # the collarette
    iris *= (1.0 - 0.55 * np.clip((t - 0.82) / 0.18, 0, 1) ** 1.5)[:, None]             # the limbal ring
    iris *= (1.0 - 0.5 * np.exp(-(t / 0.05) ** 2))[:, None]                             # the pupil's rim
    out = np.where((a < PUPIL_DEGREES)[:, None], 0.02, iris)
    out = np.where((a > IRIS_DEGREES)[:, None], np.array(LOOKS["M_ScleraLeft"].colour[:3]) ** (1 / 2.2), out)
    img = np.zeros((size * size, 3))
    covered = np.zeros(size * size, bool)
    img[idx], covered[idx] = out, True
    img = _pad(img.reshape(size, size, 3), covered.reshape(size, size))
    return np.clip(np.round(img * 255), 0, 255).astype(np.uint8)


def lash_texture(head, size: int = 512, seed: int = 0) -> np.ndarray:
    """Dark curved strands on the lash cards, alpha 0 between them: (size, size, 4) uint8.

    Each card is a strip of the lashes' UV tile; its strands run along v from
    the root (the end nearest the lid's skin) to the tip, tapering, of
    random length and spacing.
    """
    from scipy.spatial import cKDTree
    img = np.zeros((size, size, 4), np.float64)
    img[..., :3] = (0.045, 0.032, 0.025)
    name = "M_EyeLashes"
    if name not in head.material_names:
        return np.zeros((size, size, 4), np.uint8)
    idx, _, tris, _, _ = _texels(head, name, size)
    corners = tris.ravel()                                      # the cards' corners: UV row, distance to the skin
    corner_row = (1.0 - head.uvs[head.polygon_uvs[corners], 1]) * size - 0.5
    skin = np.concatenate([np.arange(*head.parts[p]) for p in ("face", "head_and_neck") if p in head.parts])
    corner_xyz = head.vertices[head.polygon_vertices[corners]]
    dist = cKDTree(head.vertices[skin]).query(corner_xyz)[0] if skin.size else np.zeros(len(corners))
    rows = idx // size
    y = rows.astype(np.float64)
    covered_rows = np.zeros(size, bool)                         # the cards: runs of covered image rows
    covered_rows[rows] = True
    edges = np.flatnonzero(np.diff(np.r_[0, covered_rows.astype(int), 0]))
    rng = np.random.default_rng(seed)
    alpha = np.zeros(size * size)
    for lo, hi in zip(edges[::2], edges[1::2]):
        sel = (rows >= lo) & (rows < hi)
        mid = (lo + hi - 1) / 2
        upper = (corner_row >= lo - 1) & (corner_row < mid)
        lower = (corner_row >= mid) & (corner_row <= hi)
        if sel.sum() < 4 or not upper.any() or not lower.any():
            continue
        top_is_root = dist[upper].mean() < dist[lower].mean()
        t = (y[sel] - lo) / max(hi - 1 - lo, 1)                    # 0 top .. 1 bottom row of the card
        t = t if top_is_root else 1.0 - t                          # 0 root .. 1 tip
        x = (idx[sel] % size).astype(np.float64)
        x0, x1 = x.min(), x.max()
        n = max(int((x1 - x0) / 3.0), 1)
        centres = np.linspace(x0, x1, n) + rng.uniform(-0.8, 0.8, n)      # evenly spaced, jittered
        length = rng.uniform(0.55, 1.0, n)
        bent = x - (3.0 + rng.normal(0.0, 0.5)) * t ** 2           # the strands curve away from the eye
        k = np.clip(np.searchsorted(centres, bent), 1, n - 1) if n > 1 else np.zeros(len(x), int)
        k = np.where(np.abs(bent - centres[k - 1]) < np.abs(bent - centres[k]), k - 1, k) if n > 1 else k
        ln = length[k]
        half = 0.45 * np.clip(1.0 - t / ln, 0, 1) + 0.2
        on = (t <= ln) & (np.abs(bent - centres[k]) <= half)
        a = np.where(on, np.clip(1.2 - t / ln, 0, 1), 0.0)
        alpha[idx[sel]] = a
    img[..., 3] = alpha.reshape(size, size)
    return np.clip(np.round(img * 255), 0, 255).astype(np.uint8)


def occlusion_texture(size: int = 128) -> np.ndarray:
    """The lids' soft shadow on the eye: dark, most opaque at the strip's edges (the lids, v = 0 and
    1 of ICT's occlusion strip), clear in the middle (the open eye): (size, size, 4) uint8."""
    v = 1.0 - (np.arange(size) + 0.5) / size
    alpha = 0.3 * np.abs(2.0 * v - 1.0) ** 4
    img = np.zeros((size, size, 4))
    img[..., :3] = (0.12, 0.07, 0.06)
    img[..., 3] = alpha[:, None]
    return np.clip(np.round(img * 255), 0, 255).astype(np.uint8)


def scan_iris_colour(head, points, colours, near: float, skin=None, front=None):
    """The scan's iris colour (sRGB 0..1, 3 floats), or None where the scan does not show a plausible one.

    The scan's coloured points within ``near`` of the corneas' front over the
    iris (12-25 degrees from each eye's axis: beside the pupil, inside the
    limbus) vote; their median is taken when there are at least 30 of them
    and it is darker than the skin (an iris is; a scan that has the lids,
    glasses or a flash there is not): its luminance below 0.5 and below
    0.85 x the skin's ``skin`` colour when given.

    Parameters
    ----------
    head : Head
    points, colours : ndarray (m, 3)
        The scan's colour samples (:meth:`~shapespace.io.scan_colours.ColourSource.samples`), head frame.
    near : float
        How far a sample may lie from the cornea (head units).
    skin : sequence of 3 float, optional
        The skin's mean colour.
    front : list of ndarray (k, 3), optional
        :func:`iris_front`'s, when the caller has it already.
    """
    from scipy.spatial import cKDTree
    front = iris_front(head) if front is None else front
    if not front or not len(points):
        return None
    points = np.asarray(points, dtype=np.float64)
    lo, hi = iris_box(head, near, front)
    close = np.flatnonzero(((points >= lo) & (points <= hi)).all(axis=1))      # a small tree: the eyes' samples
    if close.size < 30:
        return None
    tree = cKDTree(points[close])
    hits = close[np.unique(np.concatenate([np.concatenate(tree.query_ball_point(f, near)) for f in front if len(f)]
                                          or [np.zeros(0)]).astype(np.int64))]
    if hits.size < 30:
        return None
    colour = np.median(np.asarray(colours, dtype=np.float64)[hits], axis=0)
    lum = float(colour @ (0.2126, 0.7152, 0.0722))
    if lum >= 0.5 or (skin is not None and lum >= 0.85 * float(np.asarray(skin) @ (0.2126, 0.7152, 0.0722))):
        return None
    return [float(c) for c in colour]


def iris_front(head) -> list:
    """The cornea's vertices (k, 3) over each eye's iris (12-25 degrees from its axis), one array per eye."""
    front = []
    offsets = head.polygon_offsets()
    for sclera, cornea in CORNEA_OF.items():
        if cornea not in head.material_names:
            continue
        centre, axis = eye_axis(head, sclera)
        polys = np.flatnonzero(head.polygon_material == head.material_names.index(cornea))
        verts = np.unique(np.concatenate([head.polygon_vertices[offsets[q]:offsets[q] + head.polygon_sizes[q]]
                                          for q in polys]))
        d = head.vertices[verts] - centre
        angle = np.degrees(np.arccos(np.clip(d @ axis / np.linalg.norm(d, axis=1), -1, 1)))
        front.append(head.vertices[verts[(angle > 12) & (angle < 25)]])
    return front


def iris_box(head, near: float, front=None):
    """The box ``(lo (3,), hi (3,))`` within ``near`` of :func:`iris_front` (the scan samples
    :func:`scan_iris_colour` can use), or None when the head has no corneas."""
    front = [f for f in (iris_front(head) if front is None else front) if len(f)]
    if not front:
        return None
    allf = np.concatenate(front)
    return allf.min(axis=0) - near, allf.max(axis=0) + near


def eye_textures(head, iris_colour=None) -> dict:
    """The procedural textures of the head's eye materials: material -> (h, w, 3 or 4) uint8.

    Parameters
    ----------
    head : Head
    iris_colour : sequence of 3 float, optional
        sRGB 0..1; default ``head.info["iris_colour"]`` (the scan's, when the
        bake found it), else :data:`DEFAULT_IRIS`.
    """
    colour = iris_colour if iris_colour is not None else head.info.get("iris_colour") or DEFAULT_IRIS
    out = {}
    for iris, sclera in SCLERA_OF.items():
        if iris in head.material_names and sclera in head.material_names:
            out[iris] = _cached(("iris", iris, _texture_key(head, colour, ("eyeball_left", "eyeball_right"))),
                                lambda: iris_texture(head, iris, colour))
    if "M_EyeLashes" in head.material_names:
        out["M_EyeLashes"] = _cached(("lashes", _texture_key(head, (), ())), lambda: lash_texture(head))
    if "M_EyeOcclusion" in head.material_names:
        out["M_EyeOcclusion"] = _cached(("occlusion",), occlusion_texture)
    return out


#: the textures of the last few heads: the eyes move rigidly with a fit and the lash cards keep their
#: UVs and which end is the root, so the heads of a model share them
_CACHE = {}


def _cached(key, make):
    if key not in _CACHE:
        while len(_CACHE) >= 12:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = make()
    return _CACHE[key]


def _texture_key(head, colour, parts) -> str:
    """What a texture depends on: the UV layout, the shape of ``parts`` (up to position and size)
    and the iris ``colour``."""
    import hashlib
    h = hashlib.sha1()
    for arr in (head.uvs, head.polygon_uvs, head.polygon_material, head.polygon_sizes):
        h.update(np.ascontiguousarray(arr).tobytes())
    h.update(repr((list(head.material_names), [float(c) for c in colour])).encode())
    for part in parts:
        if part in head.parts:
            v = np.asarray(head.part(part), dtype=np.float64)
            v = v - v.mean(axis=0)
            h.update(np.round(v / max(np.abs(v).max(), 1e-12), 4).tobytes())
    return h.hexdigest()
