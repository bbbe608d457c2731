"""Simulated test scans of a known face (paper Sec. 5.4 and 5.5), deterministic by seed.

Every function takes the ground-truth face (``vertices`` (n, 3) mm, ``faces``,
``landmarks`` name -> (3,) mm with the alias names ``right_eye_outer``,
``right_eye_inner``, ``left_eye_inner``, ``left_eye_outer``, ``nose_tip``,
``mouth_right``, ``mouth_left``, ``chin``) in the usual frame (x towards the
subject's left, y up, z out of the face) and a ``numpy`` generator, and
returns a :class:`SimScan`: points (mm), a label per point (0 face, 1
occluder, 2 outlier) and the mask of ground-truth vertices the scan does
not see (no genuine face point near them), so that errors can be given on
the whole face and outside the occluded region.

Occlusions (:func:`occluded_scan`):

* ``none``; ``eye``, ``mouth`` (holes of 25 / 28 mm radius), ``half``
  (everything left of 5 mm before the nose tip removed) -- the conditions of
  ``shapespace bench occlusion``;
* ``glasses``: two curved lenses 15 mm in front of the eyes (sparse points:
  glass reflects little) with rims, a bridge and temple arms; the face behind
  the lenses is not seen;
* ``hand_eye``, ``hand_mouth``: a cupped hand (palm and four fingers, 16 to
  22 mm in front of the face) over the subject's right eye or over the mouth;
  everything behind it is replaced by the hand;
* ``hair``: a lumpy layer 4 to 16 mm thick over the forehead and down the
  subject's right side to the cheek; the skin below it is not seen.

Sensor-like scans: :func:`depth_sensor_scan` (one viewpoint, sampling density
falling and noise growing with depth, disparity quantisation, holes at grazing
angles) and :func:`stereo_scan` (two viewpoints, blob holes, mismatches along
the rays and a few stray points).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..errors import ShapespaceError
from ..geometry.surface import sample_triangles, vertex_normals
from .occlusions import OCCLUSIONS

__all__ = ["SimScan", "OCCLUSIONS", "occluded_scan", "depth_sensor_scan", "stereo_scan",
           "unseen_vertices"]


@dataclass
class SimScan:
    """A simulated scan: ``points`` (m, 3) mm, ``labels`` (m,) int8, ``unseen`` (n,) bool."""

    points: np.ndarray
    labels: np.ndarray
    unseen: np.ndarray
    description: str = ""


def _lm(landmarks, name):
    try:
        return np.asarray(landmarks[name], dtype=np.float64)
    except KeyError:
        raise ShapespaceError(f"simulated scan: the face has no landmark {name!r}") from None


def _area(vertices, faces):
    tri = vertices[faces]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()


def unseen_vertices(vertices, faces, face_points, n_points=None) -> np.ndarray:
    """Ground-truth vertices with no genuine scan point within max(3 mm, 2.5 point spacings)."""
    vertices = np.asarray(vertices, dtype=np.float64)
    if len(face_points) == 0:
        return np.ones(len(vertices), bool)
    n = len(face_points) if n_points is None else n_points
    spacing = np.sqrt(_area(vertices, faces) / max(n, 1))
    d = cKDTree(face_points).query(vertices, workers=-1)[0]
    return d > max(3.0, 2.5 * spacing)


def _surface(vertices, faces, n_points, rng):
    pts, fi = sample_triangles(vertices, faces, int(n_points), rng)
    return pts, fi


def _sheet(inside, height, lo, hi, n, rng):
    """``n`` points uniform over the region ``inside(xy)`` of a box, at z = ``height(xy)``."""
    out = []
    need = n
    while need > 0:
        xy = lo + (hi - lo) * rng.random((max(4 * need, 64), 2))
        xy = xy[inside(xy)]
        out.append(xy[:need])
        need -= len(out[-1])
    xy = np.vstack(out)
    return np.column_stack([xy, height(xy)])


def _capsule(xy, a, b, r):
    ab = b - a
    t = np.clip(((xy - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(xy - (a + t[:, None] * ab), axis=1) <= r


def _hand(centre, up, z0, scale=1.0):
    """Silhouette test and height of a cupped hand: palm at ``centre`` (2,), fingers towards ``up``."""
    up = np.asarray(up, float) / np.linalg.norm(up)
    side = np.array([-up[1], up[0]])
    palm_a, palm_b = 40.0 * scale, 46.0 * scale            # half width (across), half length
    fingers = []
    for k, off in enumerate((-27.0, -9.0, 9.0, 27.0)):
        base = centre + up * palm_b * 0.8 + side * off * scale
        length = (62.0, 72.0, 68.0, 55.0)[k] * scale
        fingers.append((base, base + up * length, 9.0 * scale))
    thumb = (centre - side * 30.0 * scale, centre - side * 62.0 * scale + up * 25.0 * scale, 11.0 * scale)
    fingers.append(thumb)

    def inside(xy):
        rel = xy - centre
        u, v = rel @ side, rel @ up
        m = (u / palm_a) ** 2 + (v / palm_b) ** 2 <= 1.0
        for a, b, r in fingers:
            m |= _capsule(xy, a, b, r)
        return m

    def height(xy):
        r2 = ((xy - centre) ** 2).sum(axis=1)
        return z0 - 6.0 * r2 / (80.0 * scale) ** 2          # cupped towards the face at the rim

    ext = 130.0 * scale
    return inside, height, centre - ext, centre + ext


def _replace_behind(points, inside, height):
    """Mask of points hidden by a sheet seen from +z: inside its silhouette and behind it."""
    m = inside(points[:, :2])
    m[m] &= points[m, 2] < height(points[m, :2])
    return m


def occluded_scan(vertices, faces, landmarks, condition, rng, n_points=20000, noise_mm=0.3):
    """A noisy surface sample of a face under one occlusion condition (see the module doc).

    Parameters
    ----------
    vertices, faces : the ground-truth face (mm).
    landmarks : dict name -> (3,) mm.
    condition : one of :data:`OCCLUSIONS`.
    rng : numpy Generator.
    n_points : int
        Area-uniform samples on the face before occlusion.
    noise_mm : float
        Isotropic Gaussian noise on every point.
    """
    if condition not in OCCLUSIONS:
        raise ShapespaceError(f"unknown occlusion {condition!r} (known: {', '.join(OCCLUSIONS)})")
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    pts, fi = _surface(v, f, n_points, rng)
    density = n_points / _area(v, f)                         # points per mm^2
    added = np.zeros((0, 3))
    hide = np.zeros(len(pts), bool)
    reye = 0.5 * (_lm(landmarks, "right_eye_outer") + _lm(landmarks, "right_eye_inner"))
    leye = 0.5 * (_lm(landmarks, "left_eye_outer") + _lm(landmarks, "left_eye_inner"))
    mouth = 0.5 * (_lm(landmarks, "mouth_right") + _lm(landmarks, "mouth_left"))
    nose = _lm(landmarks, "nose_tip")
    if condition == "eye":
        hide = np.linalg.norm(pts - reye, axis=1) <= 25.0
    elif condition == "mouth":
        hide = np.linalg.norm(pts - mouth, axis=1) <= 28.0
    elif condition == "half":
        hide = pts[:, 0] < nose[0] - 5.0
    elif condition == "glasses":
        added, hide = _glasses(pts, reye, leye, nose, density, rng)
    elif condition in ("hand_eye", "hand_mouth"):
        if condition == "hand_eye":
            centre = reye[:2] + np.array([-8.0, -14.0])
            up = np.array([0.35, 1.0])
            region = np.linalg.norm(v[:, :2] - reye[:2], axis=1) < 60.0
        else:
            centre = mouth[:2] + np.array([-6.0, -4.0])
            up = np.array([1.0, 0.15])                        # fingers across the face, to its left
            region = np.linalg.norm(v[:, :2] - mouth[:2], axis=1) < 60.0
        z0 = float(v[region, 2].max()) + 16.0 + 6.0 * rng.random()
        inside, height, lo, hi = _hand(centre, up, z0, scale=0.8 + 0.1 * rng.random())
        hide = _replace_behind(pts, inside, height)
        area = float(inside(lo + (hi - lo) * rng.random((20000, 2))).mean() * np.prod(hi - lo))
        added = _sheet(inside, height, lo, hi, int(density * area), rng)
    elif condition == "hair":
        added, hide = _hair(v, f, pts, fi, reye, leye, mouth, density, rng)
    face_pts = pts[~hide]
    if noise_mm > 0:
        face_pts = face_pts + rng.normal(0.0, noise_mm, face_pts.shape)
        added = added + rng.normal(0.0, noise_mm, added.shape)
    unseen = unseen_vertices(v, f, pts[~hide], n_points)
    points = np.vstack([face_pts, added])
    labels = np.concatenate([np.zeros(len(face_pts), np.int8), np.ones(len(added), np.int8)])
    return SimScan(points, labels, unseen, condition)


def _glasses(pts, reye, leye, nose, density, rng):
    half_w, half_h = 24.0, 18.0
    z_front = max(reye[2], leye[2]) + 15.0
    hide = np.zeros(len(pts), bool)
    parts = []
    for e in (reye, leye):
        def inside(xy, e=e):
            return ((xy[:, 0] - e[0]) / half_w) ** 2 + ((xy[:, 1] - e[1]) / half_h) ** 2 <= 1.0

        def height(xy, e=e):
            return z_front - 0.012 * ((xy[:, 0] - e[0]) ** 2 + (xy[:, 1] - e[1]) ** 2)
        hide |= _replace_behind(pts, inside, height)
        lo, hi = e[:2] - [half_w, half_h], e[:2] + [half_w, half_h]
        n_lens = int(0.3 * density * np.pi * half_w * half_h)   # glass returns few points
        parts.append(_sheet(inside, height, lo, hi, n_lens, rng))
        a = 2.0 * np.pi * rng.random(900)
        w = 1.0 + 0.15 * rng.random(900)
        parts.append(np.column_stack([e[0] + half_w * w * np.cos(a), e[1] + half_h * w * np.sin(a),
                                      z_front - 0.012 * (half_w * w) ** 2 * 0.5 + rng.normal(0, 1.0, 900)]))
        # temple arm: from the outer rim back along the side of the head
        sgn = np.sign(e[0] - nose[0]) or 1.0
        t = rng.random(500)
        x = e[0] + sgn * (half_w + 2.0 + 6.0 * t)
        parts.append(np.column_stack([x, e[1] + 4.0 + rng.normal(0, 1.2, 500),
                                      z_front - 6.0 - 90.0 * t]))
    t = rng.random(250)
    bx = reye[0] + half_w + (leye[0] - reye[0] - 2 * half_w) * t
    parts.append(np.column_stack([bx, 0.5 * (reye[1] + leye[1]) + 5.0 + rng.normal(0, 1.0, 250),
                                  np.full(250, z_front) + rng.normal(0, 0.8, 250)]))
    return np.vstack(parts), hide


def _hair(v, f, pts, fi, reye, leye, mouth, density, rng):
    brow_y = 0.5 * (reye[1] + leye[1]) + 16.0
    centroid = v[f].mean(axis=1)
    side_x = reye[0] - 12.0                                   # subject's right side (x < 0)
    tri_in = (centroid[:, 1] > brow_y + 10.0) | ((centroid[:, 0] < side_x) & (centroid[:, 1] > mouth[1]))
    hide = tri_in[fi]
    region = f[tri_in]
    if len(region) == 0:
        return np.zeros((0, 3)), hide
    tri = v[region]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    fringe, ri = sample_triangles(v, region, max(int(density * area), 10), rng)
    vn = vertex_normals(v, f)
    normal = vn[region[ri]].mean(axis=1)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    phase = rng.uniform(0.0, 2.0 * np.pi, 2)
    lumps = 0.5 + 0.5 * np.sin(fringe[:, 0] / 9.0 + phase[0]) * np.cos(fringe[:, 1] / 7.0 + phase[1])
    offset = 4.0 + 8.0 * lumps + 4.0 * rng.random(len(fringe))
    return fringe + offset[:, None] * normal, hide


# ----------------------------------------------------------------------------
# sensor-like scans
# ----------------------------------------------------------------------------
def _camera(centre, distance, yaw_deg, pitch_deg=0.0):
    """Camera position and rotation world -> camera (camera looks along its -z)."""
    a, b = np.radians(yaw_deg), np.radians(pitch_deg)
    ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    rot = ry @ rx                                            # camera -> world
    pos = centre + rot @ np.array([0.0, 0.0, distance])
    return pos, rot.T


def _visible(v, f, pos, world_to_cam, focal, n_dense, rng, max_angle_deg):
    """Dense surface samples seen by a pinhole camera: z-buffer per pixel, grazing angles dropped.

    Returns the visible samples (world, mm), their depth (mm) and cos(angle to the ray).
    """
    pts, fi = sample_triangles(v, f, n_dense, rng)
    tri = v[f[fi]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    cam = (pts - pos) @ world_to_cam.T
    depth = -cam[:, 2]
    ray = (pos - pts) / np.linalg.norm(pos - pts, axis=1, keepdims=True)
    cos = (n * ray).sum(axis=1)
    ok = (depth > 0) & (cos > np.cos(np.radians(max_angle_deg)))
    u = np.floor(focal * cam[:, 0] / depth).astype(np.int64)
    w = np.floor(focal * cam[:, 1] / depth).astype(np.int64)
    # z-buffer over all samples (back faces occlude too), then keep the accepted front ones
    key = (u - u.min()) * (w.max() - w.min() + 1) + (w - w.min())
    order = np.lexsort((depth, key))
    first = np.ones(len(order), bool)
    first[1:] = key[order][1:] != key[order][:-1]
    front = order[first]
    front = front[ok[front]]
    return pts[front], depth[front], cos[front], (pos - pts[front]) / depth[front, None]


def depth_sensor_scan(vertices, faces, rng, distance_mm=800.0, yaw_deg=25.0, focal_px=575.0,
                      baseline_mm=75.0, subpixel=8, noise_k=1.6e-6, max_angle_deg=75.0,
                      n_dense=400000) -> SimScan:
    """A structured-light depth-camera-like scan (Kinect-like) from one viewpoint.

    One pinhole camera ``distance_mm`` in front of the face, turned by
    ``yaw_deg`` about the vertical axis; one point per pixel (the nearest
    surface, so the pixel footprint and the point spacing grow linearly with
    depth and the density falls as 1/depth^2); no points where the surface is
    seen at more than ``max_angle_deg`` from its normal (holes at grazing
    angles, e.g. the far side of the nose and cheek); depth noise
    ``noise_k * depth^2`` (mm, growing with depth, and by 1/cos at slanted
    surfaces); depth quantised to 1/``subpixel`` pixel of disparity
    (``focal * baseline / depth``), steps of about depth^2 / (f b subpixel).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
    pos, w2c = _camera(centre, distance_mm, yaw_deg)
    pts, depth, cos, _ = _visible(v, f, pos, w2c, focal_px, n_dense, rng, max_angle_deg)
    sigma = noise_k * depth ** 2 / np.maximum(cos, 0.25)
    noisy = depth + rng.normal(0.0, 1.0, len(depth)) * sigma
    disparity = focal_px * baseline_mm / noisy
    quant = focal_px * baseline_mm / (np.round(disparity * subpixel) / subpixel)
    # move each point along its viewing ray to the quantised depth
    ray = (pts - pos) / np.linalg.norm(pts - pos, axis=1, keepdims=True)
    cam_z = -(ray @ w2c.T)[:, 2]                              # depth per unit ray length
    out = pos + ray * (quant / cam_z)[:, None]
    unseen = unseen_vertices(v, f, pts, len(pts))
    return SimScan(out, np.zeros(len(out), np.int8), unseen,
                   f"depth sensor: {distance_mm:.0f} mm, yaw {yaw_deg:.0f} deg, f {focal_px:.0f} px, "
                   f"noise {noise_k:g} z^2, 1/{subpixel} px disparity, >{max_angle_deg:.0f} deg dropped")


def stereo_scan(vertices, faces, rng, distance_mm=600.0, vergence_deg=12.0, n_points=25000,
                noise_mm=0.4, holes=6, hole_mm=(8.0, 18.0), mismatches=0.03, strays=0.01,
                max_angle_deg=70.0) -> SimScan:
    """A passive-stereo-like scan: seen by two cameras, holes, mismatches and stray points.

    Points are surface samples visible from both cameras (+/- ``vergence_deg``
    / 2 about the vertical, ``distance_mm`` away), thinned to about
    ``n_points``, with ``noise_mm`` Gaussian noise; ``holes`` blobs of radius
    ``hole_mm`` (textureless patches with no match) are removed; a fraction
    ``mismatches`` of points is moved along its ray by 5 to 40 mm (false
    matches), and ``strays`` of the count is added uniformly in the bounding
    box enlarged by 30 mm (labels 2).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
    views = []
    for yaw in (-0.5 * vergence_deg, 0.5 * vergence_deg):
        pos, w2c = _camera(centre, distance_mm, yaw)
        views.append((pos, w2c))
    pts, fi = sample_triangles(v, f, 4 * n_points, rng)
    seen = np.ones(len(pts), bool)
    for pos, w2c in views:
        vis, _, _, _ = _visible(v, f, pos, w2c, 1400.0, 600000, rng, max_angle_deg)
        d = cKDTree(vis).query(pts, workers=-1)[0]
        seen &= d < 1.2
    pts = pts[seen]
    pts = pts[rng.permutation(len(pts))[:n_points]]
    hide = np.zeros(len(pts), bool)
    centres = pts[rng.choice(len(pts), size=min(holes, len(pts)), replace=False)]
    for c in centres:
        hide |= np.linalg.norm(pts - c, axis=1) < rng.uniform(*hole_mm)
    face_pts = pts[~hide]
    unseen = unseen_vertices(v, f, face_pts, len(face_pts))
    noisy = face_pts + rng.normal(0.0, noise_mm, face_pts.shape)
    n_mis = int(mismatches * len(noisy))
    pick = rng.choice(len(noisy), size=n_mis, replace=False)
    pos = views[0][0]
    ray = noisy[pick] - pos
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    noisy[pick] += ray * (rng.uniform(5.0, 40.0, n_mis) * rng.choice([-1.0, 1.0], n_mis))[:, None]
    lo, hi = v.min(axis=0) - 30.0, v.max(axis=0) + 30.0
    n_str = int(strays * len(noisy))
    extra = lo + (hi - lo) * rng.random((n_str, 3))
    labels = np.zeros(len(noisy) + n_str, np.int8)
    labels[pick] = 2
    labels[len(noisy):] = 2
    return SimScan(np.vstack([noisy, extra]), labels, unseen,
                   f"stereo: 2 views at {distance_mm:.0f} mm, {vergence_deg:.0f} deg apart, noise "
                   f"{noise_mm} mm, {holes} holes, {100 * mismatches:.0f} % mismatches, "
                   f"{100 * strays:.0f} % strays")
