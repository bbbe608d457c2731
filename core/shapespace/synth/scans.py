"""Simulated scans of synthetic faces: sampled points, noise, occluders (eye, mouth, glasses, hair), outliers, a pose.

Points and lengths in mm, in the generator's frame (:mod:`shapespace.synth.generator`).
"""
from __future__ import annotations

import numpy as np

from ..errors import ShapespaceError
from ..geometry.surface import sample_triangles as sample_surface
from .generator import face, landmark_indices, seeded_rng

__all__ = ["OCCLUSIONS", "scan"]

OCCLUSIONS = (None, "eye", "mouth", "glasses", "hair")


def _occlude(kind, points, lm, vertices, faces, rng):
    """Apply an occlusion; returns (kept points, added occluder points)."""
    xy = points[:, :2]
    empty = np.zeros((0, 3))
    if kind == "eye":
        centre = 0.5 * (lm["right_eye_outer"] + lm["right_eye_inner"])
        keep = np.linalg.norm(xy - centre[:2], axis=1) > 24.0
        return points[keep], empty
    if kind == "mouth":
        centre = 0.5 * (lm["mouth_right"] + lm["mouth_left"])
        keep = np.linalg.norm(xy - centre[:2], axis=1) > 22.0
        return points[keep], empty
    if kind == "glasses":
        return _glasses(points, lm, rng)
    if kind == "hair":
        return _hair(points, lm, vertices, faces, rng)
    raise ShapespaceError(
        f"synthetic scan: occlusion must be one of None, 'eye', 'mouth', 'glasses', 'hair', "
        f"got {kind!r}")


def _glasses(points, lm, rng):
    """Remove the points behind two lenses, add frame points in front."""
    eyes = [0.5 * (lm["right_eye_outer"] + lm["right_eye_inner"]),
            0.5 * (lm["left_eye_outer"] + lm["left_eye_inner"])]
    z_front = max(e[2] for e in eyes) + 14.0
    half_w, half_h = 22.0, 17.0
    keep = np.ones(len(points), bool)
    frames = []
    for e in eyes:
        dx = (points[:, 0] - e[0]) / half_w
        dy = (points[:, 1] - e[1]) / half_h
        keep &= dx * dx + dy * dy > 1.0
        a = 2.0 * np.pi * rng.random(700)
        w = 1.0 + 0.12 * rng.random(700)
        frames.append(np.column_stack([e[0] + half_w * w * np.cos(a), e[1] + half_h * w * np.sin(a),
                                       np.full(700, z_front) + rng.normal(0, 0.8, 700)]))
    gap = eyes[1][0] - eyes[0][0] - 2.0 * half_w
    t = rng.random(200)
    bridge_x = eyes[0][0] + half_w + gap * t
    frames.append(np.column_stack([bridge_x, eyes[0][1] + 4.0 + rng.normal(0, 1.0, 200),
                                   np.full(200, z_front) + rng.normal(0, 0.8, 200)]))
    return points[keep], np.vstack(frames)


def _hair(points, lm, vertices, faces, rng):
    """Cut the top of the forehead, add a fringe of hair in front of it.

    The fringe is a lumpy layer 3 to 15 mm in front of the forehead surface
    above ``cut - 8`` mm (its thickness varies smoothly across the forehead).
    """
    brow_y = 0.5 * (lm["right_eye_outer"][1] + lm["left_eye_outer"][1]) + 14.0
    cut = brow_y + 22.0
    keep = points[:, 1] < cut
    region = faces[(vertices[faces][:, :, 1] > cut - 8.0).all(1)]
    fringe, fi = sample_surface(vertices, region, 2500, rng)
    normal = np.cross(*(vertices[region[fi, k]] - vertices[region[fi, 0]] for k in (1, 2)))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    phase = rng.uniform(0.0, 2.0 * np.pi, 2)
    lumps = 0.5 + 0.5 * (np.sin(fringe[:, 0] / 9.0 + phase[0])
                         * np.cos(fringe[:, 1] / 7.0 + phase[1]))
    offset = 3.0 + 8.0 * lumps + 4.0 * rng.random(len(fringe))
    return points[keep], fringe + offset[:, None] * normal


def _check_scan_args(n_points, noise_mm, outliers, occlusion):
    """Validate the scalar arguments of :func:`scan`; returns them converted."""
    try:
        n_points, noise_mm, outliers = int(n_points), float(noise_mm), float(outliers)
    except (TypeError, ValueError):
        raise ShapespaceError("synthetic scan: n_points, noise_mm and outliers must be "
                              "numbers") from None
    if n_points < 1:
        raise ShapespaceError(f"synthetic scan: n_points must be >= 1, got {n_points}")
    if not (np.isfinite(noise_mm) and noise_mm >= 0):
        raise ShapespaceError(f"synthetic scan: noise_mm must be >= 0, got {noise_mm}")
    if not (np.isfinite(outliers) and outliers >= 0):
        raise ShapespaceError(f"synthetic scan: outliers must be a fraction >= 0, got {outliers}")
    if occlusion not in OCCLUSIONS:
        raise ShapespaceError(
            f"synthetic scan: occlusion must be one of None, 'eye', 'mouth', 'glasses', "
            f"'hair', got {occlusion!r}")
    return n_points, noise_mm, outliers


def _check_pose(pose):
    """Validate ``(scale, R, t)``; returns floats/arrays."""
    try:
        s, rot, t = pose
        s = float(s)
        rot = np.asarray(rot, dtype=np.float64)
        t = np.asarray(t, dtype=np.float64)
    except (TypeError, ValueError):
        raise ShapespaceError("synthetic scan: pose must be (scale, R (3,3), t (3,))") from None
    if rot.shape != (3, 3) or t.shape != (3,) or not (np.isfinite(s) and s > 0):
        raise ShapespaceError("synthetic scan: pose must be (scale > 0, R (3,3), t (3,))")
    if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) or np.linalg.det(rot) < 0:
        raise ShapespaceError("synthetic scan: pose R must be a rotation matrix")
    return s, rot, t


def scan(identity=None, seed=0, n_points=20000, noise_mm=0.3, occlusion=None,
         outliers=0.0, pose=None):
    """A simulated scan of a synthetic face: noisy, optionally occluded points.

    Parameters
    ----------
    identity : dict or None
        Identity parameters (``None``: default face).
    seed : int
        Seed of the sampling, noise, occluders and outliers.
    n_points : int
        Points sampled (area-uniform) on the face before occlusion.
    noise_mm : float
        Standard deviation of isotropic Gaussian noise, mm.
    occlusion : {None, 'eye', 'mouth', 'glasses', 'hair'}
        ``'eye'``: no points within 24 mm (in x, y) of the subject's right
        eye centre; ``'mouth'``: none within 22 mm of the mouth centre;
        ``'glasses'``: none behind two lenses, frame points 14 mm in front of
        the eyes; ``'hair'``: none above 36 mm over the outer eye corners and
        a fringe 3-15 mm in front of the forehead there.
    outliers : float
        Extra uniform random points in the bounding box enlarged by 20 mm,
        as a fraction of ``n_points``.
    pose : (float, ndarray (3, 3), ndarray (3,)) or None
        ``(s, R, t)``: everything returned is mapped by ``x -> s R x + t``.

    Returns
    -------
    dict
        ``points`` (m, 3) mm; ``labels`` (m,) int8 (0 face, 1 occluder,
        2 outlier); ``landmarks`` name -> (3,) position on the noise-free
        face; ``vertices`` (n, 3) ground-truth face; ``faces`` (F, 3).
    """
    n_points, noise_mm, outliers = _check_scan_args(n_points, noise_mm, outliers, occlusion)
    posed = None if pose is None else _check_pose(pose)
    rng = seeded_rng(seed, "synthetic scan")
    vertices, faces = face(identity)
    lm = {k: vertices[i].copy() for k, i in landmark_indices().items()}
    points, _ = sample_surface(vertices, faces, n_points, rng)
    added = np.zeros((0, 3))
    if occlusion is not None:
        points, added = _occlude(occlusion, points, lm, vertices, faces, rng)
    if noise_mm > 0:
        points = points + rng.normal(0.0, noise_mm, points.shape)
        added = added + rng.normal(0.0, noise_mm, added.shape)
    n_out = int(round(outliers * n_points))
    lo, hi = vertices.min(0) - 20.0, vertices.max(0) + 20.0
    extra = lo + (hi - lo) * rng.random((n_out, 3))
    labels = np.concatenate([np.zeros(len(points), np.int8), np.ones(len(added), np.int8),
                             np.full(n_out, 2, np.int8)])
    points = np.vstack([points, added, extra])
    if posed is not None:
        s, rot, t = posed
        points = s * points @ rot.T + t
        vertices = s * vertices @ rot.T + t
        lm = {k: s * rot @ v + t for k, v in lm.items()}
    return {"points": points, "labels": labels, "landmarks": lm,
            "vertices": vertices, "faces": faces}
