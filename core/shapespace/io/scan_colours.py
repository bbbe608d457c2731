"""The colour of a scan's surface: per-vertex colours or a texture through its UVs.

Read through trimesh (PLY and OBJ vertex colours, OBJ + MTL ``map_Kd``,
glTF/GLB base colour), whose image loading is Pillow's. A scan is a colour
source when it has either. UVs are read per triangle corner: an OBJ whose
texture atlas holds several photographs has seams where one vertex has a
different ``vt`` in each triangle around it (trimesh splits such vertices
unless told to keep the file's vertex order, which would keep one UV per
vertex and make the triangles on a seam reach across the atlas).
:class:`~shapespace.head.colour_lookup.ColourLookup` finds the nearest point
of a source's surface for query points and its colour, for the head's
texture baking (:mod:`shapespace.head.texture`).
"""
from __future__ import annotations

import warnings as _warnings
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ShapespaceError, one_line
from . import formats

#: suffixes whose colours are read (the formats of :mod:`shapespace.io.formats` that hold colours)
COLOUR_SUFFIXES = formats.suffixes("colours")
#: the most pixels a scan's texture may declare (a 12,649 px square; decoding takes at most 4 bytes a
#: pixel): beyond, it is refused as a decompression bomb, before it is decoded (Pillow itself refuses
#: twice its ``Image.MAX_IMAGE_PIXELS``, about 179 megapixels)
TEXTURE_PIXEL_LIMIT = 160_000_000
#: the most pixels of a scan's texture that are kept (a 4096 px square, 48 MB in uint8): the bake
#: (:func:`shapespace.head.texture.bake`) writes at most 4096 x 4096 texels a tile and its texels lie
#: about as densely on the head as a 4096 px texture's pixels on a face scan; a larger texture is read
#: reduced by a whole-pixel factor (JPEGs decoded at that scale)
TEXTURE_READ_PIXELS = 4096 * 4096
#: what a scan names besides its textures (read as they are, not checked as images)
_NOT_IMAGES = (".mtl", ".bin", ".gltf")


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
    image : ndarray (h, w, 3) uint8 (0..255) or float (0..1), optional
        The texture the UVs look up (a file's texture is read in uint8, at most
        :data:`TEXTURE_READ_PIXELS` pixels).
    kind : str
        ``"vertex colours"`` or ``"texture"``, for reports.
    warnings : list of str
        What of the scan's colours could not be read, one line each naming the file and why
        (a texture outside the scan's folder, missing, no image, a decompression bomb).
    """

    vertices: np.ndarray
    faces: np.ndarray | None = None
    vertex_colours: np.ndarray | None = None
    corner_uvs: np.ndarray | None = None
    image: np.ndarray | None = None
    kind: str = "vertex colours"
    warnings: list = field(default_factory=list)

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

    def samples(self, n: int = 600_000, rng=0, bounds=None):
        """Points on the surface (m, 3) and their colours (m, 3) in 0..1.

        Triangles are sampled uniformly by area (plus the vertices); a
        sample's colour is interpolated from its triangle's vertex colours, or
        looked up bilinearly in the texture at its interpolated UV.

        Parameters
        ----------
        n : int
            Samples over the whole surface.
        rng : int or numpy.random.Generator
        bounds : (ndarray (3,), ndarray (3,)), optional
            Only the triangles (and vertices) that reach into this box, at
            the same density: about ``n`` times their share of the area.
        """
        v = np.asarray(self.vertices, dtype=np.float64)
        if self.faces is None or len(self.faces) == 0:
            c = np.asarray(self.vertex_colours, dtype=np.float64)
            if bounds is None:
                return v, c
            keep = ((v >= bounds[0]) & (v <= bounds[1])).all(axis=1)
            return v[keep], c[keep]
        f = np.asarray(self.faces, dtype=np.int64)
        rng = np.random.default_rng(rng)
        area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
        total = area.sum()
        if not total > 0:
            raise ShapespaceError("coloured scan has no triangle area")
        keep_v = None
        if bounds is not None:
            c = v[f]
            keep_f = ((c.max(axis=1) >= bounds[0]) & (c.min(axis=1) <= bounds[1])).all(axis=1)
            keep_v = ((v >= bounds[0]) & (v <= bounds[1])).all(axis=1)
            f, area = f[keep_f], area[keep_f]
            n = int(round(n * area.sum() / total))
            if n == 0 or not area.sum() > 0:
                if self.vertex_colours is None:
                    return np.zeros((0, 3)), np.zeros((0, 3))
                return v[keep_v], np.asarray(self.vertex_colours[:, :3], dtype=np.float64)[keep_v]
            total = area.sum()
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
            vc = self.vertex_colours[:, :3]
        else:
            col = np.einsum("nk,nkj->nj", bary, self.vertex_colours[f[tri]])
            vc = self.vertex_colours
        if keep_v is not None:
            v, vc = v[keep_v], vc[keep_v]
        return np.concatenate([pts, v]), np.concatenate([col, vc])


def sample_image(image, uv) -> np.ndarray:
    """Bilinear lookup (m, 3) in 0..1 of ``image`` (h, w, 3) at UVs (m, 2), v up, wrapping (REPEAT).

    ``image`` is uint8 (0..255) or float (0..1).
    """
    if image.dtype == np.uint8:
        return _sample(image, uv) / 255.0
    return _sample(image, uv)


def _sample(image, uv) -> np.ndarray:
    """Bilinear lookup (m, 3) float64 of ``image`` (h, w, 3), in its own scale."""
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


def _image_problem(data: bytes) -> str | None:
    """Why the bytes of a texture file cannot be read as one (not an image, too many pixels), or None.

    Reads the image's header only (nothing is decoded).
    """
    import io
    from PIL import Image, UnidentifiedImageError
    try:
        with _warnings.catch_warnings():
            _warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(data)) as img:
                w, h = img.size
    except UnidentifiedImageError:
        return "not an image that Pillow reads"
    except Image.DecompressionBombError as exc:
        import re
        n = re.findall(r"\d+", str(exc))
        return (f"{n[0]} pixels, over Pillow's limit of {n[1]} (a decompression bomb?)" if len(n) >= 2
                else f"a decompression bomb? ({one_line(exc)})")
    except Exception as exc:        # Pillow's plugins raise many kinds on a broken header
        return f"a broken image ({one_line(exc)})"
    if w * h > TEXTURE_PIXEL_LIMIT:
        return (f"{w} x {h} pixels, over the limit of {TEXTURE_PIXEL_LIMIT / 1e6:g} megapixels "
                "(a decompression bomb?)")
    return None


def texture_array(img, max_pixels: int | None = None) -> np.ndarray:
    """A texture image as an RGB uint8 array of at most ``max_pixels`` pixels, decoded once.

    Parameters
    ----------
    img : PIL.Image.Image
        Opened, not yet decoded (``Image.open``).
    max_pixels : int, optional
        Default :data:`TEXTURE_READ_PIXELS`. A larger image is reduced by the smallest whole factor that brings it
        within (a JPEG is decoded at a reduced scale, ``Image.draft``; other
        formats are decoded, then ``Image.reduce``).

    Returns
    -------
    ndarray (h, w, 3) uint8

    Raises
    ------
    ShapespaceError
        More than :data:`TEXTURE_PIXEL_LIMIT` pixels, or the image data cannot be decoded.
    """
    import math
    max_pixels = TEXTURE_READ_PIXELS if max_pixels is None else max_pixels
    w, h = img.size
    if w * h > TEXTURE_PIXEL_LIMIT:
        raise ShapespaceError(f"{w} x {h} pixels, over the limit of {TEXTURE_PIXEL_LIMIT / 1e6:g} "
                              "megapixels (a decompression bomb?)")
    try:
        factor = math.ceil(math.sqrt(w * h / max_pixels))
        if factor > 1 and img.format == "JPEG":
            img.draft("RGB", (math.ceil(w / factor), math.ceil(h / factor)))
        img.load()
        if img.mode not in ("RGB", "RGBA", "L", "LA"):
            img = img.convert("RGB")
        factor = math.ceil(math.sqrt(img.size[0] * img.size[1] / max_pixels))
        if factor > 1:
            img = img.reduce(factor)
        if img.mode != "RGB":
            img = img.convert("RGB")
        return np.asarray(img, dtype=np.uint8)
    except (OSError, ValueError, SyntaxError, MemoryError) as exc:   # Pillow's decoders raise these
        raise ShapespaceError(f"cannot be decoded ({one_line(exc)})") from None


def _scan_image(mat):
    """The image a trimesh material got from the scan's files, or None (trimesh's placeholder is none)."""
    img = getattr(mat, "image", None)
    if img is None:
        img = getattr(mat, "baseColorTexture", None)
    # every image trimesh reads from a file is Pillow's Image.open (format set); the grey 2 x 2
    # image of a material the scan does not have (an OBJ whose MTL is missing) is made in memory
    if img is None or getattr(img, "format", None) is None:
        return None
    return img


def _usable(v, faces):
    """(finite vertices (n,) bool, faces (F', 3) in range whose corners are all finite, file indices)."""
    ok = np.isfinite(v).all(axis=1)
    if faces is None:
        return ok, None
    f = faces.reshape(-1, 3) if faces.size % 3 == 0 else np.zeros((0, 3), np.int64)
    f = f[((f >= 0) & (f < len(v))).all(axis=1)]
    return ok, f[ok[f].all(axis=1)]


def _coloured(v, faces, **kw) -> ColourSource | None:
    """A source on the finite vertices (faces renumbered onto them, per-vertex colours kept with them)."""
    ok, f = _usable(v, faces)
    if not ok.any():
        return None
    if "vertex_colours" in kw:
        kw["vertex_colours"] = kw["vertex_colours"][ok]
    if f is not None and not ok.all():
        f = (np.cumsum(ok) - 1)[f]
    return ColourSource(v[ok], f, **kw)


def _from_trimesh(mesh, path, notes: list, unread: bool) -> ColourSource | None:
    """Colours of one trimesh geometry (Trimesh or PointCloud), or None.

    Vertices with a non-finite coordinate are left out with their faces,
    faces out of range too. ``notes`` takes a line for a texture that cannot
    be decoded; ``unread`` says that a texture the scan names was not read (a
    material's flat colour is then no scan colour).
    """
    import trimesh
    v = np.asarray(mesh.vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:       # trimesh's reading of a truncated "v" line: (1, 1)
        raise ShapespaceError(f"{path}: cannot read its colours (vertices of shape {v.shape}, not (n, 3))")
    faces = np.asarray(mesh.faces, dtype=np.int64) if isinstance(mesh, trimesh.Trimesh) else None
    visual = getattr(mesh, "visual", None)
    kind = getattr(visual, "kind", None)
    if kind == "texture":
        mat = visual.material
        img = _scan_image(mat)
        uv = getattr(visual, "uv", None)
        if img is not None and uv is not None and faces is not None and len(uv) == len(v):
            try:
                image = texture_array(img)
            except ShapespaceError as exc:
                notes.append(f"{_image_name(path, img)}: texture not read: {exc}")
                return None
            ok, f = _usable(v, faces)
            if not len(f):
                return None
            uv = np.asarray(uv, dtype=np.float64)
            if uv.ndim != 2 or uv.shape[1] != 2:     # a glTF whose TEXCOORD accessor is no VEC2
                raise ShapespaceError(f"{path}: cannot read its colours (UVs of shape {uv.shape}, not (n, 2))")
            corner_uvs = np.nan_to_num(uv[f], nan=0.0, posinf=0.0, neginf=0.0)
            return ColourSource(v[ok], (np.cumsum(ok) - 1)[f], corner_uvs=corner_uvs, image=image,
                                kind="texture")
        factor = getattr(mat, "baseColorFactor", None)
        if factor is None:
            factor = getattr(mat, "main_color", None)
        if factor is not None and img is None and not unread and getattr(mat, "image", None) is None:
            rgb = np.nan_to_num(np.asarray(factor, dtype=np.float64).ravel()[:3])
            if len(rgb) != 3:
                return None
            rgb = np.clip(rgb / (255.0 if rgb.max() > 1 else 1.0), 0.0, 1.0)
            return _coloured(v, faces, vertex_colours=np.tile(rgb, (len(v), 1)), kind="material colour")
        return None
    if kind == "vertex" or (kind is None and getattr(mesh, "colors", None) is not None and len(mesh.colors)):
        cols = np.asarray(visual.vertex_colors if kind == "vertex" else mesh.colors)
        # a cloud without colours has an empty (0,) array: no colour
        if cols.ndim != 2 or cols.shape[1] < 3 or len(cols) != len(v) or not len(v):
            return None
        rgb = cols[:, :3].astype(np.float64)
        rgb = np.clip(np.nan_to_num(rgb / (255.0 if cols.dtype == np.uint8 or rgb.max() > 1 else 1.0)), 0, 1)
        return _coloured(v, faces, vertex_colours=rgb)
    return None


def _is_mtl(name) -> bool:
    return str(name).strip().lower().endswith(".mtl")


def _image_name(path: Path, img) -> str:
    """The file a trimesh image came from (as the MTL names it, beside the scan), else the scan."""
    name = getattr(img, "info", {}).get("file_path")
    return str(path.parent / str(name).strip()) if name else str(path)


def _resolver(path: Path, problems: dict):
    """trimesh's resolver of the scan's folder (nothing outside it), noting why a file it names is not read.

    ``problems`` takes name (as the scan names it) -> reason; a texture is
    checked (header only) before trimesh opens it.
    """
    from trimesh.resolvers import FilePathResolver

    class Checked(FilePathResolver):
        def get(self, name):
            try:
                data = super().get(name)
            except ValueError:                   # trimesh: the name leads out of the scan's folder
                problems[name] = "outside the scan's folder"
                raise
            except OSError as exc:
                problems[name] = ("not found" if isinstance(exc, FileNotFoundError)
                                  else exc.strerror or one_line(exc))
                raise
            if Path(str(name).strip()).suffix.lower() not in _NOT_IMAGES:
                reason = _image_problem(data)
                if reason is not None:
                    problems[name] = reason
                    raise ValueError(reason)
            return data

    return Checked(str(path))


@contextmanager
def _quiet_trimesh():
    """trimesh's log records and the load's Python warnings kept off stderr (what matters is said once)."""
    import logging
    log = logging.getLogger("trimesh")
    handler, propagate = logging.NullHandler(), log.propagate
    log.addHandler(handler)
    log.propagate = False
    try:
        with _warnings.catch_warnings():
            _warnings.simplefilter("ignore")
            yield
    finally:
        log.removeHandler(handler)
        log.propagate = propagate


def read_scan_colours(path, warnings: list | None = None) -> ColourSource | None:
    """The colour of the scan file at ``path``, or None when it has none (or its format carries none).

    Parameters
    ----------
    path : str or Path
    warnings : list, optional
        Takes one line for each file the scan names that is not read (a
        material library or texture missing, outside the scan's folder, not
        an image, a decompression bomb, undecodable), naming the file and why.
        The colours are those that could be read (a material whose texture
        is not read gives none); the returned source carries the same lines.

    Raises
    ------
    ShapespaceError
        The file cannot be read as a coloured mesh (a bad file).
    """
    import trimesh
    p = Path(path)
    if formats.find(p, "colours") is None:
        return None
    if p.suffix.lower() == ".ply":
        from .ply import check_declared_sizes
        check_declared_sizes(p)
    problems = {}
    try:
        with _quiet_trimesh():
            # maintain_order=False: vertices split at UV seams, so that every triangle corner keeps its own UV
            loaded = trimesh.load(p, process=False, maintain_order=False, resolver=_resolver(p, problems))
    except Exception as exc:       # trimesh and Pillow raise many kinds
        raise ShapespaceError(f"{p}: cannot read its colours ({one_line(exc)})") from None
    geoms = list(loaded.geometry.values()) if isinstance(loaded, trimesh.Scene) else [loaded]
    # a material library matters to the colours when the scan has UVs (a texture to look up)
    has_uv = any(getattr(getattr(g, "visual", None), "uv", None) is not None for g in geoms)
    notes = [f"{p.parent / str(name).strip()}: {'material library' if _is_mtl(name) else 'texture'} "
             f"not read: {why}" for name, why in problems.items() if has_uv or not _is_mtl(name)]
    sources = [s for s in (_from_trimesh(g, p, notes, bool(problems)) for g in geoms) if s is not None]
    if warnings is not None:
        warnings.extend(notes)
    if not sources:
        return None
    source = sources[0] if len(sources) == 1 else _merge(sources)
    source.warnings = list(notes)
    return source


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
