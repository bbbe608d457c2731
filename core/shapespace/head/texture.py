"""Bake a scan's colours onto the fitted head's UV layout.

For each texel of the skin materials' UV tiles (ICT keeps the face in tile
0 and the back of the head in tile 1, UDIM-like), its point on the fitted
head takes the colour of the closest colour sample of the scan within tau
(:class:`~shapespace.io.scan_colours.ColourSource`: dense surface samples
coloured from the scan's vertex colours or texture). Texels without scan
data near are filled from their neighbours outward (up to ``grow`` texels)
and then with the face's mean colour; texels outside the UV islands take
the colour of the nearest island texel, so that texture filtering at island
borders shows no black seams.
"""
from __future__ import annotations

import time

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ..errors import ShapespaceError
from ..threads import kdtree_workers

#: the head materials that get the scan's colours (the skin); the others keep their colour
SKIN_MATERIALS = ("M_Face", "M_BackHead")


def rasterize(texel_tris, size: int, max_candidates: int = 4_000_000):
    """Texels covered by triangles in texel coordinates.

    Parameters
    ----------
    texel_tris : ndarray (T, 3, 2)
        Triangle corners as (x, y) in texels (texel centres at integers).
    size : int
        Image width and height.

    Returns
    -------
    texel : ndarray (K,)
        Flat index ``y * size + x`` of each covered texel.
    tri : ndarray (K,)
        The triangle covering it.
    bary : ndarray (K, 3)
        Its barycentric coordinates in that triangle.
    """
    p = np.asarray(texel_tris, dtype=np.float64)
    lo = np.clip(np.ceil(p.min(axis=1)), 0, size - 1).astype(np.int64)
    hi = np.clip(np.floor(p.max(axis=1)), 0, size - 1).astype(np.int64)
    w = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0)
    h = np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
    counts = w * h
    a, b, c = p[:, 0], p[:, 1], p[:, 2]
    e1, e2 = b - a, c - a
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    ok = np.abs(det) > 1e-12
    counts[~ok] = 0
    out_t, out_tri, out_b = [], [], []
    cum = np.cumsum(counts)
    start = 0
    while start < len(p):                 # chunks of at most max_candidates texel candidates
        base = cum[start - 1] if start else 0
        stop = max(int(np.searchsorted(cum, base + max_candidates, side="right")), start + 1)
        sel = np.arange(start, min(stop, len(p)))
        start = stop
        cnt = counts[sel]
        if cnt.sum() == 0:
            continue
        t = np.repeat(sel, cnt)
        local = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        px = lo[t, 0] + local % w[t]
        py = lo[t, 1] + local // w[t]
        dx, dy = px - a[t, 0], py - a[t, 1]
        u = (dx * e2[t, 1] - dy * e2[t, 0]) / det[t]
        v = (e1[t, 0] * dy - e1[t, 1] * dx) / det[t]
        inside = (u >= -1e-6) & (v >= -1e-6) & (u + v <= 1 + 1e-6)
        out_t.append(py[inside] * size + px[inside])
        out_tri.append(t[inside])
        out_b.append(np.stack([1 - u[inside] - v[inside], u[inside], v[inside]], axis=1))
    if not out_t:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3))
    return np.concatenate(out_t), np.concatenate(out_tri), np.concatenate(out_b)


def bake(head, source, tau: float, size: int, grow: int = 8, max_query: int = 512) -> dict:
    """Textures of the skin materials from a coloured scan.

    A scan's colour has a finest detail: its vertex spacing (vertex colours)
    or the surface size of one texture pixel. Texels are queried at the
    coarsest resolution (a power-of-two fraction of ``size``) whose texel is
    still at most half that detail on the head, and the filled image is then
    resampled bilinearly to ``size``: the same picture as querying every
    texel, at a fraction of the cost.

    Parameters
    ----------
    head : Head
        The fitted head (scan frame and units).
    source : ColourSource
        The scan's colour (scan frame and units).
    tau : float
        Texels farther than this from every colour sample get no scan colour (scan units).
    size : int
        Width and height of each material's texture, texels.
    grow : int
        Texels without scan data take the colour of the nearest texel with data up to this
        far (texels of ``size``); farther ones the face's mean colour.
    max_query : int
        The finest query resolution.

    Returns
    -------
    dict
        ``images``: material name -> ndarray (size, size, 3) uint8 (row 0 at the top, as
        PNG); ``info``: texel counts, the share with scan data, the mean colour, the
        query resolution, seconds.
    """
    t0 = time.perf_counter()
    size = int(size)
    if not 16 <= size <= 16384:
        raise ShapespaceError(f"texture size must be within 16..16384 texels, got {size}")
    corners = head.triangle_corners()
    tri_material = np.repeat(head.polygon_material, head.polygon_sizes - 2)
    tiles = {}
    for name in SKIN_MATERIALS:
        if name in head.material_names:
            tris = corners[tri_material == head.material_names.index(name)]
            if len(tris):
                tiles[name] = tris
    if not tiles:
        raise ShapespaceError(f"the head has none of the skin materials {', '.join(SKIN_MATERIALS)}")
    detail = source.detail()
    spacing = _texel_spacing(head, tiles.get("M_Face", next(iter(tiles.values()))), size)
    query = size
    while query >= 256 and (query > max_query or 2 * spacing * (size / query) <= 0.5 * detail):
        query //= 2
    q_spacing = spacing * size / query
    area = source.area()
    n_samples = int(np.clip(2 * area / max(q_spacing, 1e-9) ** 2, 50_000, 2_000_000)) if area else 0
    points, colours = source.samples(n=n_samples)
    tree = cKDTree(points)
    info = {"size": size, "query_size": query, "source": source.kind, "source_detail": float(detail),
            "texel_spacing": float(spacing), "colour_samples": int(len(points)), "materials": {}}
    baked = {}
    for name, tris in tiles.items():
        uv = head.uvs[head.polygon_uvs[tris]].astype(np.float64)            # (T, 3, 2)
        tile = np.floor(np.median(uv[:, :, 0]))
        texel = np.stack([(uv[:, :, 0] - tile) * query - 0.5, (1.0 - uv[:, :, 1]) * query - 0.5], axis=2)
        idx, tri, bary = rasterize(texel, query)
        xyz = np.einsum("kc,kcj->kj", bary, head.vertices[head.polygon_vertices[tris[tri]]])
        d, nn = tree.query(xyz, distance_upper_bound=tau, workers=kdtree_workers())
        hit = np.isfinite(d)
        img = np.zeros((query * query, 3))
        has = np.zeros(query * query, bool)
        island = np.zeros(query * query, bool)
        island[idx] = True
        img[idx[hit]] = colours[nn[hit]]
        has[idx[hit]] = True
        baked[name] = (img, has, island)
        info["materials"][name] = {"texels": int(island.sum()), "with_scan_colour": int(has.sum()),
                                   "share_with_scan_colour": float(has.sum() / max(island.sum(), 1))}
    face = baked.get("M_Face")
    if face is not None and face[1].any():
        mean = face[0][face[1]].mean(axis=0)
    else:
        found = [b[0][b[1]] for b in baked.values() if b[1].any()]
        if not found:
            raise ShapespaceError("the scan's colours reach no texel of the head within tau "
                                  "(are they the same scan, in the same frame?)")
        mean = np.concatenate(found).mean(axis=0)
    images = {}
    for name, (img, has, island) in baked.items():
        filled = _fill(img, has, island, query, mean, max(1, grow * query // size))
        images[name] = _resample(filled, size)
    info["mean_colour"] = [float(c) for c in mean]
    info["seconds"] = time.perf_counter() - t0
    return {"images": images, "info": info}


def _texel_spacing(head, tris, size) -> float:
    """Surface length (scan units) of one texel of a ``size`` texture over the triangles' UV tile."""
    v = head.vertices[head.polygon_vertices[tris]]
    area3 = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1).sum()
    uv = head.uvs[head.polygon_uvs[tris]].astype(np.float64)
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    area_uv = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
    return float(np.sqrt(area3 / max(area_uv * size * size, 1e-12)))


def _resample(img, size) -> np.ndarray:
    """Bilinear resampling (Pillow's) of a (q, q, 3) float image in 0..1 to (size, size, 3) uint8."""
    from PIL import Image
    small = np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)
    if small.shape[0] == size:
        return small
    return np.asarray(Image.fromarray(small).resize((size, size), Image.BILINEAR))


def _fill(img, has, island, size, mean, grow) -> np.ndarray:
    """Fill texels without data: nearest data texel within ``grow``, else ``mean``; then pad the islands.

    Returns the (size, size, 3) float image.
    """
    img = img.reshape(size, size, 3)
    has = has.reshape(size, size)
    island = island.reshape(size, size)
    if has.any():
        dist, (iy, ix) = ndimage.distance_transform_edt(~has, return_indices=True)
        near = island & ~has & (dist <= grow)
        img[near] = img[iy[near], ix[near]]
        far = island & ~has & (dist > grow)
    else:
        far = island & ~has
    img[far] = mean
    outside = ~island
    if island.any() and outside.any():
        _, (iy, ix) = ndimage.distance_transform_edt(outside, return_indices=True)
        img[outside] = img[iy[outside], ix[outside]]
    return img
