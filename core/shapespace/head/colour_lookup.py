"""The nearest point of a scan's coloured surface to query points, and its colour there.

The surface is a :class:`~shapespace.io.scan_colours.ColourSource` (read by
:mod:`shapespace.io.scan_colours`; here only its arrays are used): a mesh
with vertex colours or a texture through per-corner UVs, or coloured points.
"""
from __future__ import annotations

import numpy as np

from ..errors import ShapespaceError

__all__ = ["ColourLookup", "closest_on_triangles", "pad_charts"]


class ColourLookup:
    """The nearest point of a coloured surface to query points, and its colour there.

    A k-d tree over dense samples of the surface (each knowing its triangle)
    finds a query's nearest sample; the query is then projected onto that
    sample's triangle, so the point found lies on the surface (exact where
    the nearest triangle is the sample's, on its edge next to the nearest
    one otherwise); a query beside the surface's border (its nearest point on
    the border, offset along the surface rather than off it) finds none. A
    query far from the surface is searched among fewer samples
    (:func:`_tiers`: a search there would visit every sample within its
    distance), the point it finds then up to half its distance aside (on a
    plane: none for most, at most 1.5 mm at 3 mm and 2.1 mm at 6 to 10 mm off
    it, 0.5 mm samples). What
    is kept of that point are its *colour coordinates*:
    its UV for a textured source (:attr:`kind` ``"uv"``: the colour is
    looked up in the texture), its interpolated colour otherwise (``"rgb"``).
    Coordinates of nearby points can be interpolated where they are
    continuous (a textured source's UVs jump at the atlas' seams). A
    texture is looked up as :func:`pad_charts` pads it: a point at a chart's
    border reads its chart's colours, never the atlas' background beside it.

    Parameters
    ----------
    source : ColourSource
    spacing : float
        Sample spacing (scan units): the surface is sampled at about two
        samples per ``spacing**2``, and at least 10 per triangle (between
        50,000 and 2,000,000 samples).
    bounds : (ndarray (3,), ndarray (3,)), optional
        Only the part of the surface within this box is searched (the
        queries' box grown by the largest distance asked for).
    """

    def __init__(self, source, spacing: float, bounds=None):
        from scipy.spatial import cKDTree
        from ..geometry.surface import sample_triangles
        self.source = source
        v = np.asarray(source.vertices, dtype=np.float64)
        self.kind = "uv" if source.image is not None else "rgb"
        self.mesh = source.faces is not None and len(source.faces) > 0
        if self.mesh:
            f = np.asarray(source.faces, dtype=np.int64)
            self.tri_index = np.arange(len(f))
            if bounds is not None:
                c = v[f]
                keep = ((c.max(axis=1) >= bounds[0]) & (c.min(axis=1) <= bounds[1])).all(axis=1)
                if keep.any():
                    f, self.tri_index = f[keep], self.tri_index[keep]
            c = v[f]
            area_t = 0.5 * np.linalg.norm(np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]), axis=1)
            area = float(area_t.sum())
            if not area > 0:
                raise ShapespaceError("coloured scan has no triangle area")
            n = int(np.clip(min(2 * area / max(spacing, 1e-9) ** 2, 10 * len(f)), 50_000, 2_000_000))
            pts, sample_tri = sample_triangles(v, f, n, rng=0)
            self.sample_tri = self.tri_index[sample_tri]
            self.corners = v[np.asarray(source.faces, dtype=np.int64)]            # (F, 3, 3)
            self.spacing = float(np.sqrt(area / n))
        else:
            pts, self.sample_tri, self.spacing = v, None, 0.0
        self.box = (pts.min(axis=0), pts.max(axis=0))
        # coarser trees for the queries not found near the surface (:meth:`find`): far from it a search's
        # cost grows with the samples within its distance
        self.tiers = _tiers(pts, self.spacing if self.mesh else 0.0)
        self.tree = self.tiers[0][1]
        if self.kind == "uv":
            img = source.image
            if img.dtype != np.uint8:
                img = np.clip(np.round(np.asarray(img, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)
            # the texels outside the charts (an atlas' background, the gap between its photographs) take
            # their charts' colour: a lookup at a chart's border reads none of the background
            if self.mesh:
                img = pad_charts(img, source.corner_uvs)
            # RGB packed in one 32-bit word a pixel: one gather fetches a pixel's three channels
            self._packed = (img[:, :, 0].astype(np.uint32) | (img[:, :, 1].astype(np.uint32) << 8)
                            | (img[:, :, 2].astype(np.uint32) << 16)).ravel()
            self._hw = img.shape[:2]

    def find(self, points, max_distance: float):
        """Nearest surface points of ``points`` (m, 3) within ``max_distance`` (scan units).

        Returns
        -------
        hit : ndarray (m,) bool
            A surface point within ``max_distance``.
        coords : ndarray (m, 2) or (m, 3) float32
            Its colour coordinates (UV or RGB; zero where no hit).
        """
        from ..threads import thread_map
        p = np.asarray(points, dtype=np.float64)
        if len(p) < 2 * FIND_BLOCK:
            return self._find(p, max_distance, None)
        # blocks of queries in threads, each searching with one (the projection is numpy's, one core a call)
        starts = range(0, len(p), FIND_BLOCK)
        parts = thread_map(lambda s: self._find(p[s:s + FIND_BLOCK], max_distance, 1), starts)
        return np.concatenate([h for h, _ in parts]), np.concatenate([c for _, c in parts])

    def _find(self, p, max_distance: float, workers):
        """:meth:`find` of points (m, 3) float64, the trees searched with ``workers`` threads (None: the setting)."""
        from ..threads import kdtree_workers
        hit = np.zeros(len(p), bool)
        coords = np.zeros((len(p), 2 if self.kind == "uv" else 3), np.float32)
        reach = max_distance + 2 * self.spacing
        # only queries within reach of the samples' box are searched (the back of the head of a face scan is not)
        ask = np.flatnonzero(((p >= self.box[0] - reach) & (p <= self.box[1] + reach)).all(axis=1))
        d = np.full(len(p), np.inf)
        nn = np.zeros(len(p), np.int64)
        if len(ask):
            workers = kdtree_workers() if workers is None else workers
            for k, (index, tree, bound) in enumerate(self.tiers):
                last = k == len(self.tiers) - 1 or bound >= reach
                d[ask], found = tree.query(p[ask], distance_upper_bound=reach if last else bound, workers=workers)
                got = np.isfinite(d[ask])
                nn[ask[got]] = found[got] if index is None else index[found[got]]
                ask = ask[~got]
                if last or not len(ask):
                    break
        ok = np.flatnonzero(np.isfinite(d))
        if not len(ok):
            return hit, coords
        if not self.mesh:
            hit[ok] = d[ok] <= max_distance
            coords[ok] = self.source.vertex_colours[nn[ok], :3]
            coords[~hit] = 0
            return hit, coords
        tri = self.sample_tri[nn[ok]]
        corners = self.corners[tri]
        bary, dist = closest_on_triangles(p[ok], corners)
        # a point whose nearest surface point is on the scan's border, beside it rather than above it,
        # is not seen by the scan (the border's colour would smear outward)
        off = p[ok] - np.einsum("mk,mkj->mj", bary, corners)
        normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        normal /= np.maximum(np.linalg.norm(normal, axis=1), 1e-30)[:, None]
        along = np.abs((off * normal).sum(axis=1))
        beside = np.sqrt(np.maximum(dist * dist - along * along, 0.0))
        near = (dist <= max_distance) & (beside <= 2 * self.spacing + 0.5 * along)
        ok, tri, bary = ok[near], tri[near], bary[near]
        hit[ok] = True
        if self.kind == "uv":
            coords[ok] = np.einsum("mk,mkj->mj", bary, self.source.corner_uvs[tri])
        else:
            f = np.asarray(self.source.faces)[tri]
            coords[ok] = np.einsum("mk,mkj->mj", bary, np.asarray(self.source.vertex_colours)[f, :3])
        return hit, coords

    def colour(self, coords) -> np.ndarray:
        """Colours (m, 3) float32 in 0..1 at colour coordinates (m, c) (:meth:`find`)."""
        if self.kind == "rgb":
            return np.asarray(coords, dtype=np.float32)
        from ..threads import thread_map
        coords = np.asarray(coords, dtype=np.float32)
        out = np.empty((len(coords), 3), np.float32)

        def block(s):                                      # blocks that stay in cache, in threads
            out[s:s + BLOCK] = _bilinear_packed(self._packed, self._hw, coords[s:s + BLOCK])
        thread_map(block, range(0, len(coords), BLOCK))
        return out

    def uv_per_length(self) -> float:
        """UV units per scan unit of surface (a textured source): how fast the UVs change on the surface."""
        h, w = self._hw
        return 1.0 / max(self.source.detail() * max(h, w), 1e-12)


def closest_on_triangles(p, corners):
    """The closest point of each triangle to each point, as barycentric weights, and its distance.

    Parameters
    ----------
    p : ndarray (m, 3)
    corners : ndarray (m, 3, 3)
        One triangle per point (corners a, b, c).

    Returns
    -------
    bary : ndarray (m, 3)
        Weights of a, b, c (non-negative, summing to 1).
    distance : ndarray (m,)
    """
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    e1, e2, ap = b - a, c - a, p - a
    d11, d12, d22 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
    r1, r2 = (ap * e1).sum(1), (ap * e2).sum(1)
    den = d11 * d22 - d12 * d12
    safe = np.where(np.abs(den) > 1e-30, den, 1.0)
    v = (d22 * r1 - d12 * r2) / safe
    w = (d11 * r2 - d12 * r1) / safe
    bary = np.stack([1 - v - w, v, w], axis=1)
    inside = (v >= 0) & (w >= 0) & (v + w <= 1) & (np.abs(den) > 1e-30)
    best = np.where(inside, np.linalg.norm(ap - v[:, None] * e1 - w[:, None] * e2, axis=1), np.inf)
    out = np.flatnonzero(~inside)
    if len(out):
        # outside: the nearest point of the three edges (the first of equals), all three at once
        q, cq = p[out], corners[out]
        s = cq                                                        # edge starts: a, b, c
        e = cq[:, [1, 2, 0]] - cq                                     # edges a->b, b->c, c->a
        t = np.clip(np.einsum("mkj,mkj->mk", q[:, None] - s, e) / np.maximum(np.einsum("mkj,mkj->mk", e, e), 1e-30),
                    0.0, 1.0)
        dist = np.linalg.norm(q[:, None] - s - t[..., None] * e, axis=2)          # (m, 3)
        k = np.argmin(dist, axis=1)
        dk = dist[np.arange(len(out)), k]
        closer = dk < best[out]
        idx, k, tk = out[closer], k[closer], t[closer, k[closer]]
        bary[idx] = 0.0
        bary[idx, k] = 1.0 - tk
        bary[idx, (k + 1) % 3] = tk
        best[idx] = dk[closer]
    return bary, best


#: colour lookups per block of :meth:`ColourLookup.colour` (blocks run in threads)
BLOCK = 1 << 17
#: queries per block of :meth:`ColourLookup.find` (blocks run in threads)
FIND_BLOCK = 1 << 14
#: the search tiers of :class:`ColourLookup`: each keeps one in TIER_SHARE of the previous one's samples
#: (twice their spacing) and finds what lies within TIER_REACH of its spacings
TIER_SHARE = 4
TIER_REACH = 6.0


def _tiers(pts, spacing: float) -> list:
    """The nested trees a query is searched in, nearest first: ``(index into pts or None, cKDTree, reach)``.

    The first holds every sample and finds what is within ``TIER_REACH *
    spacing``; each next one every :data:`TIER_SHARE`-th sample of the
    previous one (independent area-uniform samples, so a uniform subset at
    twice the spacing) and finds what is within twice the previous reach, the
    last one anything. A query is searched in the next tier only when the
    previous found nothing, so that a search visits about the same few
    samples at any distance from the surface: a point found by tier ``k``
    lies at least ``TIER_REACH / 2`` of its samples' spacings off the surface
    and its nearest sample is at most about one and a half spacings beside
    the nearest (its triangle is still projected onto). A point cloud (spacing 0)
    or a small sample set has one tier, exact.
    """
    from scipy.spatial import cKDTree
    tiers = [(None, cKDTree(pts), TIER_REACH * spacing if spacing > 0 else np.inf)]
    n = len(pts)
    while spacing > 0 and n // TIER_SHARE >= 2_000 and len(tiers) < 6:
        n //= TIER_SHARE
        index = np.arange(0, len(pts), len(pts) // n)[:n]
        tiers.append((index, cKDTree(pts[index]), 2.0 * tiers[-1][2]))
    return tiers


#: texels beyond a chart's border that :func:`pad_charts` fills (a bilinear lookup reaches one)
PAD_TEXELS = 2


def chart_border(corner_uvs, hw):
    """The texels near the charts' borders, and which of them lie in a chart.

    A chart's border is made of the triangle edges that no other triangle
    shares in UV (the atlas' seams and outlines); a texel within
    :data:`PAD_TEXELS` + 1 of a border that no triangle covers is beyond
    the chart. Only the triangles at a border or with a corner near one are
    drawn (the texels of a large atlas are not all rasterised).

    Parameters
    ----------
    corner_uvs : ndarray (F, 3, 2)
        Each triangle's corner UVs (v up; u wraps as in :func:`_bilinear_packed`).
    hw : (int, int)
        The texture's height and width, texels.

    Returns
    -------
    near : ndarray (k,) int64
        Flat indices ``y * w + x`` of the texels near a border.
    inside : ndarray (k,) bool
        Whether each lies in a triangle (its centre inside, as :func:`~shapespace.head.texture.rasterize` draws).
    """
    from .texture import rasterize
    h, w = hw
    uv = np.asarray(corner_uvs, dtype=np.float64)
    uv = uv - np.floor(uv[:, :, :1].min(axis=1, keepdims=True)) * [1.0, 0.0]   # u wraps: each triangle in 0..1
    q = np.round(uv * (1 << 20)).astype(np.int64)
    key = (q[:, :, 0] + (1 << 22)) * (1 << 24) + (q[:, :, 1] + (1 << 22))           # one int64 per corner UV
    a = np.concatenate([key[:, 0], key[:, 1], key[:, 2]])
    b = np.concatenate([key[:, 1], key[:, 2], key[:, 0]])
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    order = np.lexsort((hi, lo))
    same = (lo[order][1:] == lo[order][:-1]) & (hi[order][1:] == hi[order][:-1])
    shared = np.zeros(len(a), bool)
    shared[order[1:][same]] = True
    shared[order[:-1][same]] = True
    edge = np.flatnonzero(~shared)                                                   # border edges
    if not len(edge):
        return np.zeros(0, np.int64), np.zeros(0, bool)
    border_keys = np.unique(np.concatenate([a[edge], b[edge]]))
    at = np.clip(np.searchsorted(border_keys, key), 0, len(border_keys) - 1)
    on_border = (border_keys[at] == key).any(axis=1)
    p = np.stack([uv[:, :, 0] * w - 0.5, (1.0 - uv[:, :, 1]) * h - 0.5], axis=2)    # texel centres at integers
    # the texels along the border edges (samples half a texel apart), grown by PAD_TEXELS + 1
    tri, k = edge % len(uv), edge // len(uv)                                    # edge k of triangle tri
    s, e = p[tri, k], p[tri, (k + 1) % 3]
    n = np.maximum(np.ceil(2 * np.abs(e - s).max(axis=1)), 1).astype(np.int64)
    t = (np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(n, n)
    pts = np.repeat(s, n, axis=0) + t[:, None] * np.repeat(e - s, n, axis=0)
    cx, cy = np.round(pts[:, 0]).astype(np.int64), np.round(pts[:, 1]).astype(np.int64)
    r = PAD_TEXELS + 1
    off = np.arange(-r, r + 1)
    ys = np.clip(cy[:, None, None] + off[:, None], 0, h - 1)
    xs = (cx[:, None, None] + off[None, :]) % w
    mask = np.zeros(h * w, bool)
    mask[(ys * w + xs).ravel()] = True
    near = np.flatnonzero(mask)
    # drawn: the triangles at a border and those with a corner near one (small triangles inside the chart)
    cy = np.clip(np.round(p[:, :, 1]).astype(np.int64), 0, h - 1)
    cx = np.round(p[:, :, 0]).astype(np.int64) % w
    drawn = on_border | mask[cy * w + cx].any(axis=1)
    side = max(h, w)
    idx, _, _ = rasterize(p[drawn], side)
    y, x = np.divmod(idx, side)
    keep = y < h
    mask[:] = False
    mask[y[keep] * w + x[keep]] = True
    return near, mask[near]


def pad_charts(image, corner_uvs) -> np.ndarray:
    """The texture with the texels just beyond its charts' borders set to their charts' colour.

    An atlas' charts (the regions its triangles map to) lie on a background
    (often black: the gap between two photographs); a bilinear lookup at a
    point on a chart's border blends the texels around it, some outside the
    chart. Each texel within :data:`PAD_TEXELS` of a chart's border but in no
    triangle (:func:`chart_border`) takes the mean of the chart texels around
    it (ring after ring), so such a lookup reads the chart's colour only. The
    charts' own texels are unchanged.

    Parameters
    ----------
    image : ndarray (h, w, 3) uint8
    corner_uvs : ndarray (F, 3, 2)
        The triangles' corner UVs.

    Returns
    -------
    ndarray (h, w, 3) uint8
        A new image (or ``image`` itself when nothing is padded).
    """
    h, w = image.shape[:2]
    if not len(corner_uvs):
        return image
    near, inside = chart_border(corner_uvs, (h, w))
    if inside.all():
        return image
    known = np.ones(h * w, bool)
    known[near[~inside]] = False
    out = image.reshape(-1, 3).copy()
    todo = near[~inside]
    for _ in range(PAD_TEXELS):                  # one ring a pass: each from the known texels around it
        y, x = np.divmod(todo, w)
        total = np.zeros((len(todo), 3))
        count = np.zeros(len(todo))
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                j = np.clip(y + dy, 0, h - 1) * w + (x + dx) % w
                wt = known[j] * (2.0 if dx == 0 or dy == 0 else 1.0)     # the edge neighbours first
                total += wt[:, None] * out[j]
                count += wt
        ring = count > 0
        out[todo[ring]] = np.round(total[ring] / count[ring, None]).astype(np.uint8)
        known[todo[ring]] = True
        todo = todo[~ring]
        if not len(todo):
            break
    return out.reshape(image.shape)


def _bilinear_packed(packed, hw, uv) -> np.ndarray:
    """Bilinear lookup (m, 3) float32 in 0..1 of an RGB image packed as (h * w,) uint32, at UVs (m, 2), v up.

    u wraps (REPEAT), v is clamped to the image, as :func:`shapespace.io.scan_colours.sample_image` does.
    """
    h, w = hw
    x = (uv[:, 0] % 1.0) * w - 0.5
    y = (1.0 - uv[:, 1] % 1.0) * h - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    x0 = x0.astype(np.int64) % w
    x1 = (x0 + 1) % w
    y0 = y0.astype(np.int64)
    y1 = np.clip(y0 + 1, 0, h - 1) * w
    y0 = np.clip(y0, 0, h - 1) * w
    weights = ((1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy)
    words = (packed[y0 + x0], packed[y0 + x1], packed[y1 + x0], packed[y1 + x1])
    out = np.empty((len(uv), 3), np.float32)
    for c in range(3):
        shift = np.uint32(8 * c)
        acc = ((words[0] >> shift) & 255) * weights[0]
        for q, wt in zip(words[1:], weights[1:]):
            acc += ((q >> shift) & 255) * wt
        out[:, c] = acc
    out *= 1.0 / 255.0
    return out
