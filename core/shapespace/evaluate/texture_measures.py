"""How good a baked head texture is: flat patches, colours against the scan's own, dark cracks.

* :func:`flat_share`: the share of a texture's skin texels that have its most
  common colour (a fill of one flat colour scores high; skin, seen or
  continued, scores low);
* :func:`colour_errors`: points on the head's face that the scan saw, the
  texture's colour there against the scan's colour at its nearest point;
* :func:`dark_share`: the share of near-black texels (a crack where a bake
  sampled the dark gap of a texture atlas);
* :func:`tile_step`: the colour step across the border between the face's
  and the back of the head's UV tiles (the same points on the head, looked
  up in each tile's texture).

``shapespace bench fit --head`` reports them, ``tests/test_head_texture.py`` checks them.
"""
from __future__ import annotations

import numpy as np

__all__ = ["skin_texels", "flat_share", "dark_share", "colour_errors", "tile_step"]


def skin_texels(head, material: str, size: int) -> np.ndarray:
    """The texels (size, size) bool of a skin material's triangles, the mouth and eye sockets left out.

    Parameters
    ----------
    head : Head
    material : str
        ``"M_Face"`` or ``"M_BackHead"``.
    size : int
        The texture's width and height.
    """
    from ..head.texture import interior_triangles, triangle_ids
    corners = head.triangle_corners()
    tri_material = np.repeat(head.polygon_material, head.polygon_sizes - 2)
    sel = corners[tri_material == head.material_names.index(material)]
    sel = sel[~interior_triangles(head, sel)]
    uv = head.uvs[head.polygon_uvs[sel]].astype(np.float64)
    tile = np.floor(np.median(uv[:, :, 0]))
    p = np.stack([(uv[:, :, 0] - tile) * size - 0.5, (1.0 - uv[:, :, 1]) * size - 0.5], axis=2)
    return triangle_ids(p, size) >= 0


def flat_share(image, mask=None) -> float:
    """The share of the (masked) texels whose colour is the most common one, exactly (uint8 RGB).

    Parameters
    ----------
    image : ndarray (h, w, 3) uint8
    mask : ndarray (h, w) bool, optional
        The texels measured (default all).
    """
    img = np.asarray(image)
    px = img.reshape(-1, 3) if mask is None else img[np.asarray(mask, bool)]
    if not len(px):
        return 0.0
    packed = (px[:, 0].astype(np.int64) << 16) | (px[:, 1].astype(np.int64) << 8) | px[:, 2]
    return float(np.bincount(packed - packed.min()).max() / len(packed))


def dark_share(image, mask=None, level: int = 40) -> float:
    """The share of the (masked) texels with every channel below ``level`` (of 255)."""
    img = np.asarray(image)
    px = img.reshape(-1, 3) if mask is None else img[np.asarray(mask, bool)]
    return float((px.max(axis=1) < level).mean()) if len(px) else 0.0


def colour_errors(head, source, tau: float, n: int = 20000, seed: int = 0, threshold: float = 60 / 255,
                  neck: bool = False) -> dict:
    """The baked face against the scan's own colours, at random points of the face that the scan saw.

    Points are drawn uniformly by area on the head's ``M_Face`` triangles of
    the face part, the neck left out (below the mouth's level outside the
    fitted face, where the bake keeps only the skin's colours: a shirt there
    is no face skin) unless ``neck``; those whose nearest scan point lies within ``tau``
    (:class:`~shapespace.head.colour_lookup.ColourLookup`) are compared: the
    texture's colour at the point's UV (bilinear) against the scan's colour
    at its nearest point, the largest channel difference.

    Parameters
    ----------
    head : Head
        With ``textures["M_Face"]``.
    source : ColourSource
        The scan's colours (scan frame and units).
    tau : float
        Scan units.
    n : int
        Points drawn.
    seed : int
    threshold : float
        The error (0..1) counted as "off".
    neck : bool
        Whether the points on the neck count.

    Returns
    -------
    dict
        ``points`` (compared), ``share_off`` (the share off by more than
        ``threshold``), ``median`` and ``p99`` of the error (0..1).
    """
    from ..head.colour_lookup import ColourLookup
    from ..io.scan_colours import sample_image
    image = head.textures["M_Face"]
    verts = np.asarray(head.posed_vertices(), dtype=np.float64)
    corners = head.triangle_corners()
    tri_material = np.repeat(head.polygon_material, head.polygon_sizes - 2)
    first = head.polygon_vertices[corners[:, 0]]
    a, b = head.parts.get("face", (0, head.n_vertices))
    sel = corners[(tri_material == head.material_names.index("M_Face")) & (first >= a) & (first < b)]
    v = verts[head.polygon_vertices[sel]]
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    rng = np.random.default_rng(seed)
    t = rng.choice(len(sel), size=n, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    bary = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=1)
    pts = np.einsum("nk,nkj->nj", bary, v[t])
    uv = np.einsum("nk,nkj->nj", bary, head.uvs[head.polygon_uvs[sel[t]]].astype(np.float64))
    lookup = ColourLookup(source, spacing=max(np.sqrt(area.sum() / 200_000), 1e-6))
    hit, coords = lookup.find(pts, tau)
    if not neck:
        hit &= ~_on_neck(head, verts, sel[t], pts)
    if not hit.any():
        return {"points": 0, "share_off": 0.0, "median": 0.0, "p99": 0.0}
    scan = lookup.colour(coords[hit]).astype(np.float64)
    baked = sample_image(image, uv[hit] - np.floor(uv[hit, :1]) * [1, 0])
    err = np.abs(baked - scan).max(axis=1)
    return {"points": int(hit.sum()), "share_off": float((err > threshold).mean()),
            "median": float(np.median(err)), "p99": float(np.quantile(err, 0.99))}


def tile_step(head, a: str = "M_Face", b: str = "M_BackHead", inset: float = 1.5, samples: int = 8) -> dict:
    """The colour step across the border between two skin tiles: the same head points in both textures.

    The border is made of the head's edges that a skin triangle of each
    material shares (the scalp behind the face, the sides of the neck; the
    mouth and eye sockets left out). Points along
    each such edge are looked up in each material's texture at its own UV
    (bilinear), moved ``inset`` texels into its own triangle (away from the
    island's padding; at most a quarter of the way to its third corner).

    Parameters
    ----------
    head : Head
        With ``textures[a]`` and ``textures[b]``.
    a, b : str
        The two materials.
    inset : float
        Texels.
    samples : int
        Points per border edge.

    Returns
    -------
    dict
        ``edges`` (border edges), ``mean_abs`` (the mean over points of the
        largest channel's absolute difference, 0..255), ``mean_signed``
        ((3,) the mean difference a - b per channel, 0..255), ``p90`` of the
        absolute difference (0..255).
    """
    from ..head.texture import interior_triangles
    from ..io.scan_colours import sample_image
    corners = head.triangle_corners()
    tri_material = np.repeat(head.polygon_material, head.polygon_sizes - 2)
    inside = interior_triangles(head, corners)               # the mouth and eye sockets are no skin
    sides = []
    for name in (a, b):
        sel = corners[(tri_material == head.material_names.index(name)) & ~inside]
        tv, tu = head.polygon_vertices[sel], head.polygon_uvs[sel]
        edges = {}
        for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
            for row in range(len(sel)):
                key = (min(tv[row, i], tv[row, j]), max(tv[row, i], tv[row, j]))
                uv_i, uv_j = (tu[row, i], tu[row, j]) if tv[row, i] < tv[row, j] else (tu[row, j], tu[row, i])
                edges[key] = (uv_i, uv_j, tu[row, k])
        sides.append(edges)
    shared = sorted(set(sides[0]) & set(sides[1]))
    if not shared:
        return {"edges": 0, "mean_abs": 0.0, "mean_signed": [0.0, 0.0, 0.0], "p90": 0.0}
    t = (np.arange(samples) + 0.5) / samples
    looked = []
    for name, edges in zip((a, b), sides):
        img = head.textures[name]
        size = img.shape[0]
        e = np.array([edges[k] for k in shared])                                  # (E, 3) UV indices
        uv = head.uvs.astype(np.float64)
        p0, p1, p2 = uv[e[:, 0]], uv[e[:, 1]], uv[e[:, 2]]
        pts = p0[:, None] + t[None, :, None] * (p1 - p0)[:, None]                 # (E, S, 2)
        toward = p2[:, None] - pts                                                # to the third corner
        texels = np.linalg.norm(toward, axis=2, keepdims=True) * size
        pts = pts + toward * np.minimum(inset / np.maximum(texels, 1e-12), 0.25)  # inside the triangle
        pts = pts.reshape(-1, 2)
        pts[:, 0] -= np.floor(np.median(pts[:, 0]))
        looked.append(sample_image(img, pts) * 255.0)
    diff = looked[0] - looked[1]
    absd = np.abs(diff).max(axis=1)
    return {"edges": len(shared), "mean_abs": float(absd.mean()), "mean_signed": [float(x) for x in diff.mean(axis=0)],
            "p90": float(np.quantile(absd, 0.9))}


def _on_neck(head, verts, corners, points) -> np.ndarray:
    """Whether points (m,) on the head's triangles ``corners`` (m, 3) lie on the neck, as the bake's skin gate sees it.

    Below the mouth's level (:func:`shapespace.head.texture.neck`) and not on
    the fitted face (``info["face_vertex_range"]``, else the face part).
    """
    from ..head.texture import neck
    where = neck(head, verts)
    if where is None:
        return np.zeros(len(points), bool)
    origin, up, level, _ = where
    a, b = (head.info.get("face_vertex_range") if isinstance(head.info, dict) else None) or \
        head.parts.get("face", (0, head.n_vertices))
    tv = head.polygon_vertices[corners]
    fitted = ((tv >= a) & (tv < b)).all(axis=1)
    return ((points - origin) @ up < level) & ~fitted
