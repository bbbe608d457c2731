"""The nearest point of a scan's coloured surface to query points, and its colour there.

The surface is a :class:`~shapespace.io.scan_colours.ColourSource` (read by
:mod:`shapespace.io.scan_colours`; here only its arrays are used): a mesh
with vertex colours or a texture through per-corner UVs, or coloured points.
"""
from __future__ import annotations

import numpy as np

from ..errors import ShapespaceError

__all__ = ["ColourLookup", "closest_on_triangles"]


class ColourLookup:
    """The nearest point of a coloured surface to query points, and its colour there.

    A k-d tree over dense samples of the surface (each knowing its triangle)
    finds a query's nearest sample; the query is then projected onto that
    sample's triangle, so the point found lies on the surface (exact where
    the nearest triangle is the sample's, on its edge next to the nearest
    one otherwise); a query beside the surface's border (its nearest point on
    the border, offset along the surface rather than off it) finds none. What
    is kept of that point are its *colour coordinates*:
    its UV for a textured source (:attr:`kind` ``"uv"``: the colour is
    looked up in the texture), its interpolated colour otherwise (``"rgb"``).
    Coordinates of nearby points can be interpolated where they are
    continuous (a textured source's UVs jump at the atlas' seams).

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
        self.tree = cKDTree(pts)
        self.box = (pts.min(axis=0), pts.max(axis=0))
        if self.kind == "uv":
            img = source.image
            if img.dtype != np.uint8:
                img = np.clip(np.round(np.asarray(img, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)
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
        from ..threads import kdtree_workers
        p = np.asarray(points, dtype=np.float64)
        hit = np.zeros(len(p), bool)
        coords = np.zeros((len(p), 2 if self.kind == "uv" else 3), np.float32)
        reach = max_distance + 2 * self.spacing
        # only queries within reach of the samples' box are searched (the back of the head of a face scan is not)
        ask = np.flatnonzero(((p >= self.box[0] - reach) & (p <= self.box[1] + reach)).all(axis=1))
        d = np.full(len(p), np.inf)
        nn = np.zeros(len(p), np.int64)
        if len(ask):
            d[ask], nn[ask] = self.tree.query(p[ask], distance_upper_bound=reach, workers=kdtree_workers())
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
        coords = np.asarray(coords, dtype=np.float32)
        out = np.empty((len(coords), 3), np.float32)
        for s in range(0, len(coords), 1 << 18):           # blocks that stay in cache
            out[s:s + (1 << 18)] = _bilinear_packed(self._packed, self._hw, coords[s:s + (1 << 18)])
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
    out = ~inside
    if out.any():
        # outside: the nearest point of the three edges
        for i, j in ((0, 1), (1, 2), (2, 0)):
            s, e = corners[out, i], corners[out, j] - corners[out, i]
            t = np.clip(((p[out] - s) * e).sum(1) / np.maximum((e * e).sum(1), 1e-30), 0.0, 1.0)
            d = np.linalg.norm(p[out] - s - t[:, None] * e, axis=1)
            closer = d < best[out]
            idx = np.flatnonzero(out)[closer]
            bary[idx] = 0.0
            bary[idx, i] = 1.0 - t[closer]
            bary[idx, j] = t[closer]
            best[idx] = d[closer]
    return bary, best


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
