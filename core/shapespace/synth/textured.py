"""A textured synthetic scan: the generator's face as an OBJ whose texture atlas holds two photographs.

Scanners that texture from photographs store each photograph in its own
region of one atlas image, with a gap between them, and the mesh's UVs jump
from one region to the other along a seam: the vertices on the seam have one
UV in each photograph (a different ``vt`` per triangle corner). This module
writes such a scan of a synthetic face (:func:`shapespace.synth.face`): the
left half of the face (x < 0) textured from a photograph taken from the
front-left, the right half from one taken from the front-right, side by side
in one PNG with a black gap; the seam runs down the face's midline, from the
forehead over the nose and lips to the chin. The skin's colour is a known
function of the position (:func:`skin_colour`): smooth variation, redder
cheeks, darker brows and lips.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ShapespaceError
from .generator import face, landmark_indices

__all__ = ["skin_colour", "two_photograph_scan"]

#: the skin colour far from lips and brows, RGB in 0..1
SKIN = np.array([0.80, 0.60, 0.50])
LIPS = np.array([0.66, 0.36, 0.36])
BROWS = np.array([0.38, 0.27, 0.21])


def _bump(d2):
    """exp(-d2 / 2): a smooth bump of squared normalised distance."""
    return np.exp(-0.5 * d2)


def skin_colour(points, landmarks) -> np.ndarray:
    """The synthetic face's colour at points on it.

    Parameters
    ----------
    points : ndarray (m, 3)
        Points on the face, mm, in the generator's frame.
    landmarks : dict of str to ndarray (3,)
        The face's landmarks (:func:`shapespace.synth.landmark_indices` on its vertices), mm.

    Returns
    -------
    ndarray (m, 3)
        RGB in 0..1 (never darker than 0.2 in every channel).
    """
    p = np.asarray(points, dtype=np.float64)
    col = np.tile(SKIN, (len(p), 1))
    # low-frequency variation: a lighter forehead, redder cheeks, a warmer chin
    col += 0.04 * np.tanh((p[:, 1] - 20.0) / 40.0)[:, None] * np.array([1.0, 1.0, 1.0])
    for side in ("right", "left"):
        eye = 0.5 * (landmarks[f"{side}_eye_outer"] + landmarks[f"{side}_eye_inner"])
        cheek = eye + np.array([0.0, -28.0, 0.0])
        col += 0.07 * _bump(((p[:, :2] - cheek[:2]) ** 2).sum(axis=1) / 18.0 ** 2)[:, None] * \
            np.array([1.0, -0.4, -0.3])
        brow = eye + np.array([0.0, 13.0, 0.0])
        w = _bump(((p[:, 0] - brow[0]) / 14.0) ** 2 + ((p[:, 1] - brow[1]) / 3.5) ** 2)[:, None]
        col = col * (1 - 0.85 * w) + BROWS * 0.85 * w
    mouth = 0.5 * (landmarks["mouth_right"] + landmarks["mouth_left"])
    half = 0.5 * abs(landmarks["mouth_left"][0] - landmarks["mouth_right"][0])
    w = _bump(((p[:, 0] - mouth[0]) / (0.8 * half)) ** 4 + ((p[:, 1] - mouth[1]) / 6.5) ** 4)[:, None]
    col = col * (1 - w) + LIPS * w
    # fine detail (pores, freckles): small high-frequency variation
    grain = np.sin(p[:, 0] * 1.7 + np.sin(p[:, 1] * 1.3)) * np.sin(p[:, 1] * 2.1 + p[:, 2] * 0.7)
    col += 0.02 * grain[:, None]
    return np.clip(col, 0.2, 1.0)


def _photo_axes(side: float):
    """(right, up) unit axes of an orthographic photograph taken from the front, turned towards ``side``."""
    view = np.array([0.6 * side, 0.0, 1.0])
    view /= np.linalg.norm(view)
    up = np.array([0.0, 1.0, 0.0])
    right = np.cross(up, view)
    return right / np.linalg.norm(right), up


def two_photograph_scan(folder, size: int = 1024, gap: int = 48, identity=None, name: str = "atlas_face",
                        padding: int | None = None):
    """Write the synthetic face as ``<name>.obj`` + ``.mtl`` + ``.png`` with a two-photograph atlas.

    Parameters
    ----------
    folder : str or Path
        An existing folder.
    size : int
        Height of the atlas and width of each photograph, pixels; the atlas is
        ``2 * size + gap`` wide.
    gap : int
        Black pixels between the photographs.
    identity : dict, optional
        The face's identity parameters (:func:`shapespace.synth.face`).
    name : str
        File stem.
    padding : int, optional
        Pixels each photograph is painted beyond the mesh's outline in it
        (its chart); the rest stays black, as an atlas' background. Default:
        the whole photograph (the face continues there); 0: only the texels
        whose centre lies in a triangle, as an atlas with no edge padding,
        whose charts' borders (the seam's too) touch the black background.

    Returns
    -------
    dict
        ``obj``: the OBJ's path; ``vertices`` (n, 3) and ``faces`` (F, 3) of
        the face (mm); ``landmarks``: name -> (3,) mm; ``seam_vertices``: the
        vertices with a UV in both photographs; ``uv_count``: the OBJ's
        ``vt`` lines.
    """
    from PIL import Image
    from scipy import ndimage
    from ..head.texture import rasterize
    folder = Path(folder)
    if not folder.is_dir():
        raise ShapespaceError(f"{folder}: folder does not exist")
    if size < 64 or gap < 1 or (padding is not None and padding < 0):
        raise ShapespaceError(f"two_photograph_scan: size must be at least 64, gap at least 1 and padding at least 0, "
                              f"got {size}, {gap}, {padding}")
    v, f = face(identity)
    lm = {n: v[i] for n, i in landmark_indices().items()}
    width = 2 * size + gap
    side_of_tri = np.where(v[f].mean(axis=1)[:, 0] < 0, 0, 1)        # 0: left photograph, 1: right
    atlas = np.zeros((size, width, 3))
    uv_blocks, corner_uv = [], np.zeros(f.shape, np.int64)
    margin = 0.04 * size
    for side in (0, 1):
        tris = np.flatnonzero(side_of_tri == side)
        used = np.unique(f[tris])
        right, up = _photo_axes(-1.0 if side == 0 else 1.0)
        xy = np.stack([v[used] @ right, v[used] @ up], axis=1)
        lo, span = xy.min(axis=0), np.ptp(xy, axis=0).max()
        px = margin + (xy - lo) / span * (size - 2 * margin)                  # pixels in the photograph
        px += 0.5 * (size - 2 * margin - np.ptp(px, axis=0))                    # centred
        px[:, 0] += side * (size + gap)
        px[:, 1] = size - px[:, 1]                                             # row 0 at the top
        local = np.full(len(v), -1)
        local[used] = np.arange(len(used)) + sum(len(b) for b in uv_blocks)
        corner_uv[tris] = local[f[tris]]
        uv_blocks.append(np.stack([px[:, 0] / width, 1.0 - px[:, 1] / size], axis=1))
        pix = np.full(len(v), -1)
        pix[used] = np.arange(len(used))
        tri_px = px[pix[f[tris]]] - 0.5                                          # texel centres at integers
        # rasterise this half into the atlas (a rectangle one photograph wide)
        x0 = side * (size + gap)
        idx, t, bary = rasterize(tri_px - [x0, 0], size)
        photo = np.zeros((size * size, 3))
        has = np.zeros(size * size, bool)
        photo[idx] = skin_colour(np.einsum("kc,kcj->kj", bary, v[f[tris[t]]]), lm)
        has[idx] = True
        photo, has = photo.reshape(size, size, 3), has.reshape(size, size)
        # the photograph goes on beyond the mesh's outline (the face continues there)
        dist, (iy, ix) = ndimage.distance_transform_edt(~has, return_indices=True)
        photo = photo[iy, ix]
        if padding is not None:
            photo[dist > padding] = 0.0
        atlas[:, x0:x0 + size] = photo
    uvs = np.concatenate(uv_blocks)
    seam = np.intersect1d(np.unique(f[side_of_tri == 0]), np.unique(f[side_of_tri == 1]))
    png, mtl, obj = (folder / f"{name}{s}" for s in (".png", ".mtl", ".obj"))
    Image.fromarray(np.clip(np.round(atlas * 255), 0, 255).astype(np.uint8)).save(png)
    mtl.write_text(f"newmtl skin\nKa 1 1 1\nKd 1 1 1\nmap_Kd {png.name}\n")
    lines = [f"mtllib {mtl.name}\n"] + [f"v {a:.5f} {b:.5f} {c:.5f}\n" for a, b, c in v]
    lines += [f"vt {a:.6f} {b:.6f}\n" for a, b in uvs] + ["usemtl skin\n"]
    lines += [f"f {a + 1}/{ta + 1} {b + 1}/{tb + 1} {c + 1}/{tc + 1}\n"
              for (a, b, c), (ta, tb, tc) in zip(f, corner_uv)]
    obj.write_text("".join(lines))
    return {"obj": obj, "vertices": v, "faces": f, "landmarks": lm, "seam_vertices": seam,
            "uv_count": len(uvs)}
