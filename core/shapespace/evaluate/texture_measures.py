"""How good a baked head texture is: flat patches, colours against the scan's own, dark cracks.

* :func:`flat_share`: the share of a texture's skin texels that have its most
  common colour (a fill of one flat colour scores high; skin, seen or
  continued, scores low);
* :func:`colour_errors`: points on the head's face that the scan saw, the
  texture's colour there against the scan's colour at its nearest point;
* :func:`dark_share`: the share of near-black texels (a crack where a bake
  sampled the dark gap of a texture atlas).

``shapespace bench fit --head`` reports them, ``tests/test_head_texture.py`` checks them.
"""
from __future__ import annotations

import numpy as np

__all__ = ["skin_texels", "flat_share", "dark_share", "colour_errors"]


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
    from ..head.texture import INTERIOR_PARTS, triangle_ids
    corners = head.triangle_corners()
    tri_material = np.repeat(head.polygon_material, head.polygon_sizes - 2)
    sel = corners[tri_material == head.material_names.index(material)]
    first = head.polygon_vertices[sel[:, 0]]
    inside = np.zeros(len(sel), bool)
    for name in INTERIOR_PARTS:
        if name in head.parts:
            a, b = head.parts[name]
            inside |= (first >= a) & (first < b)
    sel = sel[~inside]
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


def colour_errors(head, source, tau: float, n: int = 20000, seed: int = 0, threshold: float = 60 / 255) -> dict:
    """The baked face against the scan's own colours, at random points of the face that the scan saw.

    Points are drawn uniformly by area on the head's ``M_Face`` triangles of
    the face part; those whose nearest scan point lies within ``tau``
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
    if not hit.any():
        return {"points": 0, "share_off": 0.0, "median": 0.0, "p99": 0.0}
    scan = lookup.colour(coords[hit]).astype(np.float64)
    baked = sample_image(image, uv[hit] - np.floor(uv[hit, :1]) * [1, 0])
    err = np.abs(baked - scan).max(axis=1)
    return {"points": int(hit.sum()), "share_off": float((err > threshold).mean()),
            "median": float(np.median(err)), "p99": float(np.quantile(err, 0.99))}
