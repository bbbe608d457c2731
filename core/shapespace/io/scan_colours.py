"""The colour of a scan's surface: per-vertex colours or a texture through its UVs.

Read through trimesh (PLY and OBJ vertex colours, OBJ + MTL ``map_Kd``,
glTF/GLB base colour), whose image loading is Pillow's. A scan is a colour
source when it has either; :class:`ColourSource` then samples its surface
densely with a colour per sample, which the head's texture baking queries
(:mod:`shapespace.head.texture`).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ShapespaceError, one_line
from . import formats

#: suffixes whose colours are read (the formats of :mod:`shapespace.io.formats` that hold colours)
COLOUR_SUFFIXES = formats.suffixes("colours")


@dataclass
class ColourSource:
    """A coloured surface, in the scan's own coordinates (file units).

    Attributes
    ----------
    vertices : ndarray (n, 3)
    faces : ndarray (F, 3) or None
        Triangles (None: a coloured point cloud, ``vertex_colours`` required).
    vertex_colours : ndarray (n, 3) float in 0..1, optional
    corner_uvs : ndarray (F, 3, 2), optional
        UV of each triangle corner (OBJ convention: v up).
    image : ndarray (h, w, 3) float in 0..1, optional
        The texture the UVs look up.
    kind : str
        ``"vertex colours"`` or ``"texture"``, for reports.
    """

    vertices: np.ndarray
    faces: np.ndarray | None = None
    vertex_colours: np.ndarray | None = None
    corner_uvs: np.ndarray | None = None
    image: np.ndarray | None = None
    kind: str = "vertex colours"

    def area(self) -> float:
        """Surface area (scan units squared), 0 for a point cloud."""
        if self.faces is None or len(self.faces) == 0:
            return 0.0
        v, f = np.asarray(self.vertices, dtype=np.float64), np.asarray(self.faces)
        return float(0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum())

    def detail(self) -> float:
        """The finest colour detail (scan units): the median edge for vertex colours, the surface
        size of one texture pixel for a texture, the median neighbour spacing for coloured points."""
        v = np.asarray(self.vertices, dtype=np.float64)
        if self.faces is None or len(self.faces) == 0:
            from scipy.spatial import cKDTree
            d, _ = cKDTree(v).query(v, k=2)
            return float(np.median(d[:, 1]))
        if self.image is not None:
            uv = np.asarray(self.corner_uvs, dtype=np.float64)
            e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
            area_uv = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
            pixels = area_uv * self.image.shape[0] * self.image.shape[1]
            return float(np.sqrt(self.area() / max(pixels, 1.0)))
        f = np.asarray(self.faces)
        return float(np.median(np.linalg.norm(v[f[:, 1]] - v[f[:, 0]], axis=1)))

    def samples(self, n: int = 600_000, rng=0):
        """Points on the surface (m, 3) and their colours (m, 3) in 0..1.

        Triangles are sampled uniformly by area (plus the vertices); a
        sample's colour is interpolated from its triangle's vertex colours, or
        looked up bilinearly in the texture at its interpolated UV.
        """
        v = np.asarray(self.vertices, dtype=np.float64)
        if self.faces is None or len(self.faces) == 0:
            return v, np.asarray(self.vertex_colours, dtype=np.float64)
        f = np.asarray(self.faces, dtype=np.int64)
        rng = np.random.default_rng(rng)
        area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
        total = area.sum()
        if not total > 0:
            raise ShapespaceError("coloured scan has no triangle area")
        tri = rng.choice(len(f), size=n, p=area / total)
        r1, r2 = rng.random(n), rng.random(n)
        s = np.sqrt(r1)
        bary = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
        pts = np.einsum("nk,nkj->nj", bary, v[f[tri]])
        if self.image is not None:
            uv = np.einsum("nk,nkj->nj", bary, self.corner_uvs[tri])
            col = sample_image(self.image, uv)
            if self.vertex_colours is None:
                return pts, col
            return np.concatenate([pts, v]), np.concatenate([col, self.vertex_colours[:, :3]])
        col = np.einsum("nk,nkj->nj", bary, self.vertex_colours[f[tri]])
        return np.concatenate([pts, v]), np.concatenate([col, self.vertex_colours])


def sample_image(image, uv) -> np.ndarray:
    """Bilinear lookup (m, 3) of ``image`` (h, w, 3) at UVs (m, 2), v up, wrapping (REPEAT)."""
    h, w = image.shape[:2]
    x = (np.asarray(uv[:, 0]) % 1.0) * w - 0.5
    y = (1.0 - (np.asarray(uv[:, 1]) % 1.0)) * h - 0.5
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, x1 = x0 % w, (x0 + 1) % w
    y0, y1 = np.clip(y0, 0, h - 1), np.clip(y0 + 1, 0, h - 1)
    top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
    bottom = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def _image_array(img) -> np.ndarray | None:
    if img is None:
        return None
    return np.asarray(img.convert("RGB"), dtype=np.float64) / 255.0


def _from_trimesh(mesh, path) -> ColourSource | None:
    """Colours of one trimesh geometry (Trimesh or PointCloud), or None."""
    import trimesh
    v = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64) if isinstance(mesh, trimesh.Trimesh) else None
    visual = getattr(mesh, "visual", None)
    kind = getattr(visual, "kind", None)
    if kind == "texture":
        mat = visual.material
        img = getattr(mat, "image", None)
        if img is None:
            img = getattr(mat, "baseColorTexture", None)
        uv = getattr(visual, "uv", None)
        if img is not None and uv is not None and faces is not None and len(uv) == len(v):
            return ColourSource(v, faces, corner_uvs=np.asarray(uv, dtype=np.float64)[faces],
                                image=_image_array(img), kind="texture")
        factor = getattr(mat, "baseColorFactor", None)
        if factor is None:
            factor = getattr(mat, "main_color", None)
        if factor is not None and img is None:
            rgb = np.asarray(factor, dtype=np.float64)[:3] / (255.0 if np.max(factor) > 1 else 1.0)
            return ColourSource(v, faces, vertex_colours=np.tile(rgb, (len(v), 1)), kind="material colour")
        return None
    if kind == "vertex" or (kind is None and getattr(mesh, "colors", None) is not None and len(mesh.colors)):
        cols = visual.vertex_colors if kind == "vertex" else mesh.colors
        cols = np.asarray(cols, dtype=np.float64)[:, :3] / 255.0
        if len(cols) != len(v):
            return None
        return ColourSource(v, faces, vertex_colours=cols)
    return None


def read_scan_colours(path) -> ColourSource | None:
    """The colour of the scan file at ``path``, or None when it has none (or its format carries none).

    Raises
    ------
    ShapespaceError
        The file cannot be read as a coloured mesh (a broken texture, a bad file).
    """
    import trimesh
    p = Path(path)
    if formats.find(p, "colours") is None:
        return None
    try:
        loaded = trimesh.load(p, process=False, maintain_order=True)
    except Exception as exc:       # trimesh and Pillow raise many kinds
        raise ShapespaceError(f"{p}: cannot read its colours ({one_line(exc)})") from None
    geoms = list(loaded.geometry.values()) if isinstance(loaded, trimesh.Scene) else [loaded]
    sources = [s for s in (_from_trimesh(g, p) for g in geoms) if s is not None]
    if not sources:
        return None
    if len(sources) == 1:
        return sources[0]
    return _merge(sources)


def _merge(sources) -> ColourSource:
    """Several coloured geometries (a glTF scene) as one per-vertex-coloured surface (textures sampled)."""
    verts, faces, cols, off = [], [], [], 0
    for s in sources:
        v = np.asarray(s.vertices)
        if s.image is not None:
            pts, col = s.samples(n=max(20 * len(v), 50_000))
            verts.append(pts)
            cols.append(col)
            off += len(pts)
            continue
        verts.append(v)
        cols.append(s.vertex_colours)
        if s.faces is not None:
            faces.append(np.asarray(s.faces) + off)
        off += len(v)
    faces_arr = np.concatenate(faces) if faces else None
    if faces_arr is not None and any(s.image is not None for s in sources):
        faces_arr = None        # mixed: treat all as coloured points
    return ColourSource(np.concatenate(verts), faces_arr, vertex_colours=np.concatenate(cols),
                        kind="vertex colours")
