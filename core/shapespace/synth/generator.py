"""The synthetic face generator: procedural faces in exact vertex correspondence.

The generator is purely analytic: a fixed disc-shaped template mesh (one
boundary loop, about 7,600 vertices) is mapped onto a face surface whose shape
depends nonlinearly on a handful of named identity parameters. It needs no data
and is the default training source of the demo and of the tests.

Construction of one face, for template parameter coordinates ``(p, q)`` (mm,
the flattened face of the default identity, ``p`` towards the subject's left,
``q`` up, nose tip at ``(0, 0)``):

1. an in-surface warp ``(p, q) -> (X, Y)`` moves anatomical regions (eye
   spacing, nose width and length, mouth width, forehead and face height), so
   the same vertex always sits on the same anatomical point;
2. a base head ``B(X, Y)`` wraps the flattened face by arc length around a
   curved front of parameter-dependent radius (curving back towards the
   sides, forehead sloping back, chin turning under), then scales it to the
   face and jaw widths;
3. smooth localised features (Gaussian bumps, ridges and grooves for brows,
   eye sockets, eyeballs and open lids, nose, alae, cheekbones, lips, mouth
   line, chin, jaw line) displace the base along its unit normal; several
   change width or position with their amplitude;
4. the forehead and the lower face are rotated about horizontal axes (brow
   line, subnasale) with smoothly blended angles.

Every step is nonlinear in the parameters, so the faces do not lie in a
low-dimensional linear space (the mean of two parameter sets is not the mean
of the two faces).

Coordinates are millimetres, x towards the subject's left, y up and z out of
the face; the origin is near the middle of the face volume, the nose tip of
the default face lies in front of it at about ``(0, 0, 44)``.
"""
from __future__ import annotations

import functools

import numpy as np

from ..errors import ShapespaceError

__all__ = ["PARAMETERS", "LANDMARK_NAMES", "template", "default_identity", "random_identity", "face",
           "landmark_indices", "seeded_rng"]

#: Identity parameters: name -> (default, standard deviation). Lengths in mm,
#: ``forehead_slope`` in degrees, ``lip_fullness`` a dimensionless factor.
PARAMETERS: dict[str, tuple[float, float]] = {
    "face_width": (140.0, 6.0),        # x extent of the face region
    "face_height": (190.0, 8.0),       # vertical scale of the face region
    "forehead_height": (46.0, 5.0),    # brow ridge to top of the region
    "forehead_slope": (14.0, 4.0),     # backwards lean of the forehead, deg
    "brow_ridge": (3.5, 1.2),          # height of the brow ridge
    "eye_depth": (10.0, 1.5),          # depth of the eye sockets
    "eye_spacing": (63.0, 3.0),        # distance of the eye centres
    "nose_length": (49.0, 3.5),        # nasion to subnasale, vertical
    "nose_width": (34.0, 2.5),         # alar width
    "nose_projection": (21.0, 2.5),    # tip height above the cheek surface
    "nose_bridge": (5.0, 1.2),         # dorsum height between the eyes
    "cheekbones": (5.0, 1.5),          # cheekbone prominence
    "lip_fullness": (1.0, 0.15),       # scales lip volume
    "mouth_width": (50.0, 3.5),        # corner to corner
    "chin_prominence": (6.0, 2.0),     # forward projection of the chin
    "jaw_width": (118.0, 6.0),         # lower-face width
    "face_radius": (74.0, 4.0),        # horizontal curvature radius (small: round)
    "lower_face_angle": (0.0, 4.0),    # lower face rotated forward about subnasale, deg
}

#: Hard limits of every parameter, in standard deviations from the default.
_LIMIT_STD = 4.0

#: Landmark names; the first eight are the eight alignment landmarks.
LANDMARK_NAMES: tuple[str, ...] = (
    "right_eye_outer", "right_eye_inner", "left_eye_inner", "left_eye_outer",
    "nose_tip", "mouth_right", "mouth_left", "chin", "nose_bridge",
    "subnasale",
)

# Template domain: an ellipse in (p, q), mm of the default flattened face.
_RINGS = 50                # concentric rings -> 1 + 3 K (K + 1) vertices
_P_HALF = 95.0             # half arc-width of the domain
_Q_TOP = 90.0              # q of the top of the domain (forehead)
_Q_BOTTOM = -102.0         # q of the bottom of the domain (under the chin)

# Canonical (p, q) of the anatomical anchors of the default identity.
_EYE_Q = 30.0              # eye centre height
_EYE_HALF = 13.0           # half palpebral fissure length
_BROW_Q = 44.0
_NASION_Q = 34.0
_SUBNASALE_Q = -15.0
_MOUTH_Q = -37.0
_MOUTH_HALF = 25.0         # half mouth width
_CHIN_Q = -68.0
_MENTON_Q = -84.0

_LANDMARK_PQ = {
    "right_eye_outer": (-31.5 - _EYE_HALF, _EYE_Q + 1.5),
    "right_eye_inner": (-31.5 + _EYE_HALF, _EYE_Q - 0.5),
    "left_eye_inner": (31.5 - _EYE_HALF, _EYE_Q - 0.5),
    "left_eye_outer": (31.5 + _EYE_HALF, _EYE_Q + 1.5),
    "nose_tip": (0.0, 0.0),
    "mouth_right": (-_MOUTH_HALF, _MOUTH_Q - 1.2),
    "mouth_left": (_MOUTH_HALF, _MOUTH_Q - 1.2),
    "chin": (0.0, _MENTON_Q),
    "nose_bridge": (0.0, _NASION_Q - 2.0),
    "subnasale": (0.0, _SUBNASALE_Q),
}

_Z_SHIFT = 20.0            # depth offset: origin near the middle of the face volume


# ----------------------------------------------------------------------------
# small smooth building blocks (all vectorised, float64 arrays in and out)
# ----------------------------------------------------------------------------
def _softplus(x, s):
    """Smooth ``max(x, 0)`` with softness ``s`` (same units as ``x``)."""
    return s * np.logaddexp(0.0, x / s)


def _sigmoid(x, s):
    """Smooth step from 0 to 1 around ``x = 0`` with width ``s``."""
    return 0.5 * (1.0 + np.tanh(x / (2.0 * s)))


def _bell_sq(r2):
    """``exp(-r2 / 2)``, floored at ``exp(-50)`` (avoids slow denormals)."""
    return np.exp(-0.5 * np.minimum(r2, 100.0))


def _bell(u):
    """Unit Gaussian profile ``exp(-u**2 / 2)`` (floored at ``exp(-50)``)."""
    return _bell_sq(u * u)


def _gauss(p, q, cp, cq, sp, sq):
    """Anisotropic Gaussian bump of height 1 centred at ``(cp, cq)``."""
    u, v = (p - cp) / sp, (q - cq) / sq
    return _bell_sq(u * u + v * v)


def _pair(p, q, cp, cq, sp, sq):
    """Sum of two mirror-symmetric Gaussians at ``(+-cp, cq)`` (smooth at 0)."""
    v = ((q - cq) / sq) ** 2
    return _bell_sq(((p - cp) / sp) ** 2 + v) + _bell_sq(((p + cp) / sp) ** 2 + v)


def _band_integral(q, lo, hi, s):
    """Integral of a smooth indicator of ``lo < q < hi`` (mm)."""
    out = _softplus(q - lo, s)
    if np.isfinite(hi):
        out = out - _softplus(q - hi, s)
    return out


def _segment_distance(p, q, a, b):
    """Distance (mm) of points ``(p, q)`` to the segment ``a``-``b``.

    Returns the distance and the clipped position ``t`` in [0, 1] along it.
    """
    a = np.asarray(a, dtype=np.float64)
    d = np.asarray(b, dtype=np.float64) - a
    t = np.minimum(np.maximum(((p - a[0]) * d[0] + (q - a[1]) * d[1]) / (d @ d), 0.0), 1.0)
    return np.hypot(p - a[0] - t * d[0], q - a[1] - t * d[1]), t


# ----------------------------------------------------------------------------
# template
# ----------------------------------------------------------------------------
def _strip(inner, outer):
    """Triangulate the band between two concentric vertex rings.

    Parameters
    ----------
    inner, outer : ndarray of int, shapes (m,) and (n,)
        Vertex indices of the rings, counter-clockwise, both starting at
        angle 0 and evenly spaced.

    Returns
    -------
    ndarray, shape (m + n, 3), int64
        Counter-clockwise triangles.
    """
    m, n = len(inner), len(outer)
    tris = []
    i = j = 0
    while i < m or j < n:
        advance_inner = j >= n or (i < m and (2 * i + 1) * n < (2 * j + 1) * m)
        if advance_inner:
            tris.append((inner[i], outer[j % n], inner[(i + 1) % m]))
            i += 1
        else:
            tris.append((inner[i % m], outer[j], outer[(j + 1) % n]))
            j += 1
    return np.asarray(tris, dtype=np.int64)


def _disc_mesh(rings):
    """Near-equilateral triangulation of the unit disc by concentric rings.

    Ring ``k`` (radius ``k / rings``) carries ``6 k`` evenly spaced vertices.

    Returns
    -------
    uv : ndarray, shape (1 + 3 K (K + 1), 2)
        Vertex positions in the unit disc.
    faces : ndarray, shape (6 K**2, 3), int64
        Counter-clockwise triangles.
    """
    uv = [np.zeros((1, 2))]
    starts = [0]
    for k in range(1, rings + 1):
        ang = 2.0 * np.pi * np.arange(6 * k) / (6 * k)
        uv.append((k / rings) * np.column_stack([np.cos(ang), np.sin(ang)]))
        starts.append(starts[-1] + (1 if k == 1 else 6 * (k - 1)))
    ring_index = [np.arange(s, s + max(1, 6 * k)) for k, s in enumerate(starts)]
    first = ring_index[1]
    faces = [np.column_stack([np.zeros(6, np.int64), first, np.roll(first, -1)])]
    faces += [_strip(ring_index[k - 1], ring_index[k]) for k in range(2, rings + 1)]
    return np.vstack(uv), np.vstack(faces).astype(np.int64)


@functools.lru_cache(maxsize=1)
def _template_cached():
    """The template ``(uv, faces)``, built once, read-only."""
    uv, faces = _disc_mesh(_RINGS)
    uv.setflags(write=False)
    faces.setflags(write=False)
    return uv, faces


def template():
    """Fixed template topology shared by every synthetic face.

    Returns
    -------
    uv : ndarray, shape (n, 2), float64
        Parameter coordinates of the vertices in the unit disc (u towards the
        subject's left, v up).
    faces : ndarray, shape (F, 3), int64
        Triangles, counter-clockwise seen from the front (normals towards +z).
        One boundary loop (the outer ring), Euler characteristic 1.
    """
    uv, faces = _template_cached()
    return uv.copy(), faces.copy()


@functools.lru_cache(maxsize=1)
def _canonical():
    """Canonical flattened coordinates ``(p, q)`` (mm) of the template."""
    uv, _ = _template_cached()
    v = uv[:, 1]
    widen = 1.0 + 0.45 * np.maximum(v, 0.0) ** 2 - 0.1 * np.maximum(-v, 0.0) ** 2
    p = _P_HALF * uv[:, 0] * widen
    # q(0) = 0 puts the centre vertex on the nose tip; dq/dv > 0 throughout
    half, skew = 0.5 * (_Q_TOP - _Q_BOTTOM), 0.5 * (_Q_TOP + _Q_BOTTOM)
    q = half * v + skew * v * v
    p.setflags(write=False)
    q.setflags(write=False)
    return p, q


# ----------------------------------------------------------------------------
# identities
# ----------------------------------------------------------------------------
def _limits(name):
    """Hard limits of a parameter: default +- 4 std, never below 0 for the
    parameters whose default is positive (lengths, depths, slopes)."""
    default, std = PARAMETERS[name]
    lo = default - _LIMIT_STD * std
    return (max(lo, 0.0) if default > 0 else lo), default + _LIMIT_STD * std


def default_identity() -> dict:
    """The default (mean) identity: name -> default value."""
    return {name: float(v[0]) for name, v in PARAMETERS.items()}


def random_identity(rng: np.random.Generator, scale: float = 1.0) -> dict:
    """Draw identity parameters.

    Each parameter is ``default + scale * std * z`` with ``z`` a standard
    normal clipped to [-2.5, 2.5]; the result is clipped to the hard limits
    (default +- 4 std). Draws ``len(PARAMETERS)`` normals from ``rng`` in the
    order of :data:`PARAMETERS`, so the same generator state gives the same
    identity.

    Parameters
    ----------
    rng : numpy.random.Generator
    scale : float
        Multiplies every standard deviation (0 gives the default identity).

    Returns
    -------
    dict of str to float
    """
    if not isinstance(rng, np.random.Generator):
        raise ShapespaceError(
            f"random_identity: rng must be a numpy.random.Generator, got {type(rng).__name__}")
    scale = float(scale)
    if not np.isfinite(scale) or scale < 0:
        raise ShapespaceError(f"random_identity: scale must be finite and >= 0, got {scale}")
    z = np.clip(rng.standard_normal(len(PARAMETERS)), -2.5, 2.5)
    out = {}
    for zi, (name, (default, std)) in zip(z, PARAMETERS.items()):
        lo, hi = _limits(name)
        out[name] = float(np.clip(default + scale * std * zi, lo, hi))
    return out


def _resolve(identity):
    """Complete and check an identity dict; missing names take defaults."""
    prm = default_identity()
    if identity is None:
        return prm
    if not isinstance(identity, dict):
        raise ShapespaceError(
            f"synthetic face: identity must be a dict or None, got {type(identity).__name__}")
    unknown = sorted(set(identity) - set(PARAMETERS))
    if unknown:
        raise ShapespaceError(
            f"synthetic face: unknown identity parameter {unknown[0]!r} "
            f"(known: {', '.join(PARAMETERS)})")
    for name, value in identity.items():
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise ShapespaceError(
                f"synthetic face: parameter {name!r} must be a number, got {value!r}") from None
        lo, hi = _limits(name)
        if not (lo <= value <= hi):
            raise ShapespaceError(
                f"synthetic face: parameter {name!r}={value:g} outside [{lo:g}, {hi:g}]")
        prm[name] = value
    return prm


# ----------------------------------------------------------------------------
# geometry
# ----------------------------------------------------------------------------
_X_STRETCHES = (
    # parameter, p of unit shift, q centre, q width (mm)
    ("eye_spacing", 31.5, _EYE_Q, 14.0),
    ("nose_width", 15.0, -7.0, 8.0),
    ("mouth_width", 25.0, _MOUTH_Q, 9.0),
)
_TABLE_SIZE = 1024


def _height_warp(q, prm):
    """Flattened height ``Y(q)`` (mm): nose length and forehead height.

    Increasing in ``q`` within the parameter limits; the eyes stay fixed under
    a nose-length change, the lower face moves.
    """
    d = PARAMETERS
    k_nose = prm["nose_length"] / d["nose_length"][0]
    k_fore = prm["forehead_height"] / d["forehead_height"][0]
    y = q + (k_nose - 1.0) * (
        _band_integral(q, _SUBNASALE_Q, _NASION_Q, 5.0) - (_NASION_Q - _SUBNASALE_Q))
    y = y + (k_fore - 1.0) * _band_integral(q, _BROW_Q, np.inf, 6.0)
    return y * (prm["face_height"] / d["face_height"][0])


def _width_warp(p, q, prm):
    """Flattened width ``X(p, q)`` (mm) and its derivatives ``dX/dp, dX/dq``.

    Local odd stretches widen the eye spacing, the nose and the mouth;
    ``dX/dp > 0`` within the parameter limits, so the warp is one-to-one.
    """
    x, xp, xq = p.copy(), np.ones_like(p), np.zeros_like(p)
    for name, pc, qc, qs in _X_STRETCHES:
        shift = 0.5 * (prm[name] - PARAMETERS[name][0])
        if shift == 0.0:
            continue
        t = p / pc
        env = np.exp(0.5 * (1.0 - t * t))
        g = _bell((q - qc) / qs)
        x += shift * t * env * g
        xp += shift * (1.0 - t * t) * env * g / pc
        xq -= shift * t * env * g * (q - qc) / qs ** 2
    return x, xp, xq


def _profiles(q, prm):
    """Height-only ingredients of the base surface, at canonical heights ``q``.

    Returns
    -------
    ndarray, shape (4, len(q))
        ``Y`` (flattened height), ``R`` (horizontal arc radius), ``S`` (x
        scale: face and jaw width) and ``Z`` (midline depth profile), mm.
    """
    d = PARAMETERS
    y = _height_warp(q, prm)
    lower = _sigmoid(-(y + 35.0), 14.0)           # 0 above the mouth, 1 at the jaw
    r0, r1 = d["face_radius"][0], prm["face_radius"]
    radius = (r1 / r0) * (74.0 - 12.0 * lower - 5.0 * _sigmoid(y - 55.0, 10.0))
    # keep the cheek-level width independent of the curvature radius
    keep = (r0 * np.sin(_P_HALF / r0)) / (r1 * np.sin(_P_HALF / r1))
    k_width = prm["face_width"] / d["face_width"][0]
    k_jaw = prm["jaw_width"] / d["jaw_width"][0]
    scale = keep * k_width * (1.0 + (k_jaw - 1.0) * lower)
    slope = np.tan(np.radians(d["forehead_slope"][0]))
    above = _softplus(y - 36.0, 8.0)
    below = _softplus(-(y + 45.0), 10.0)
    under = _softplus(-(y + 86.0), 5.0)
    depth = -slope * above - above ** 2 / 600.0 - below ** 2 / 300.0 - under ** 2 / 20.0
    return np.stack([y, radius, scale, depth])


@functools.lru_cache(maxsize=1)
def _table_grid():
    """Fine grid over the template's q range and the template's place in it."""
    _, q = _canonical()
    grid = np.linspace(q.min() - 1.0, q.max() + 1.0, _TABLE_SIZE)
    pos = (q - grid[0]) / (grid[1] - grid[0])
    i0 = np.clip(np.floor(pos).astype(np.int64), 0, _TABLE_SIZE - 2)
    return grid, i0, pos - i0


def _profiles_at_template(prm):
    """:func:`_profiles` and their q-derivatives at the template vertices.

    Evaluated on a fine 1-D table (spacing about 0.2 mm) and interpolated
    linearly, since they depend on the height ``q`` only.

    Returns
    -------
    values, derivatives : ndarray, shape (4, n)
    """
    grid, i0, w = _table_grid()
    table = _profiles(grid, prm)
    slope = np.gradient(table, grid[1] - grid[0], axis=1)
    both = np.concatenate([table, slope])
    out = np.take(both, i0, axis=1) * (1.0 - w) + np.take(both, i0 + 1, axis=1) * w
    return out[:4], out[4:]


def _base_with_normals(p, q, prm):
    """Base head points and unit normals at canonical ``(p, q)``.

    The flattened face ``(X, Y)`` is wrapped by arc length onto a horizontal
    arc of radius ``R(Y)`` (narrower towards the jaw) whose depth is
    ``1.18 R``, the midline follows the profile ``Z(Y)`` (forehead sloping
    back, chin turning under), and x is scaled to the face and jaw widths.

    Returns
    -------
    points, normals : ndarray, shape (n, 3)
        Base positions (mm) and outward unit normals (towards +z at centre).
    """
    (y, r, s, z0), (y_q, r_q, s_q, z0_q) = _profiles_at_template(prm)
    x, x_p, x_q = _width_warp(p, q, prm)
    theta = x / r
    sin, cos = np.sin(theta), np.cos(theta)
    c = 1.18
    pts = np.empty((len(p), 3))
    pts[:, 0] = s * r * sin
    pts[:, 1] = y
    pts[:, 2] = z0 - c * r * (1.0 - cos)
    # tangents d/dp = (a0, 0, a2) and d/dq = (b0, b1, b2); normal = d/dp x d/dq
    a0, a2 = s * cos * x_p, -c * sin * x_p
    theta_q = (x_q * r - x * r_q) / (r * r)
    b0 = (s_q * r + s * r_q) * sin + s * r * cos * theta_q
    b2 = z0_q - c * r_q * (1.0 - cos) - c * r * sin * theta_q
    nrm = np.empty_like(pts)
    nrm[:, 0] = -a2 * y_q
    nrm[:, 1] = a2 * b0 - a0 * b2
    nrm[:, 2] = a0 * y_q
    nrm /= np.sqrt(np.einsum("ij,ij->i", nrm, nrm))[:, None]
    return pts, nrm


def _smooth_box(q, lo, hi, s_lo, s_hi):
    """Smooth indicator of ``lo < q < hi`` with edge widths ``s_lo, s_hi``."""
    return _sigmoid(q - lo, s_lo) * _sigmoid(hi - q, s_hi)


# --- features whose shape does not depend on the identity -------------------
def _eye_opening(p, q):
    """Open palpebral fissures: lids, eyeball surface and lid creases (mm)."""
    a = np.abs(p)
    inner = (31.5 - _EYE_HALF, _EYE_Q - 0.5)
    outer = (31.5 + _EYE_HALF, _EYE_Q + 1.5)
    t_raw = (a - inner[0]) / (outer[0] - inner[0])
    t = np.minimum(np.maximum(t_raw, 0.0), 1.0)
    line = inner[1] + t * (outer[1] - inner[1])
    shape = np.sin(np.pi * t) ** 0.8
    upper_margin = line + 4.2 * shape * (1.0 + 0.25 * np.sin(np.pi * t) * (0.5 - t))
    lower_margin = line - 2.6 * shape
    inside = np.minimum(upper_margin - q, q - lower_margin)
    opening = _sigmoid(inside, 0.55) * _smooth_box(t_raw, 0.0, 1.0, 0.02, 0.02)
    cornea = 0.8 * _pair(p, q, 31.0, _EYE_Q + 1.0, 4.5, 4.5)
    near = _bell((a - 31.5) / 10.0)
    upper_lid = 1.0 * _smooth_box(q, upper_margin, upper_margin + 6.0, 0.6, 1.6) * near
    crease = -1.1 * _bell((q - upper_margin - 6.5) / 1.4) \
        * _bell((a - 32.5) / 9.0)
    lower_lid = 0.5 * _bell((q - lower_margin + 1.5) / 1.4) * near
    return (cornea - 1.6) * opening + upper_lid + crease + lower_lid


def _static_upper(p, q):
    """Glabella-free upper face: forehead bossing, temples, under-eye (mm)."""
    bossing = 2.0 * _pair(p, q, 24.0, 70.0, 17.0, 15.0)
    temples = -3.5 * _pair(p, q, 63.0, 42.0, 10.0, 15.0)
    under_eye = 1.2 * _pair(p, q, 25.0, 12.0, 10.0, 6.0)
    hollow = -2.0 * _pair(p, q, 52.0, -30.0, 13.0, 14.0)
    nose_base = 4.0 * _gauss(p, q, 0.0, -6.0, 12.0, 6.5)
    nasion = -2.0 * _gauss(p, q, 0.0, _NASION_Q + 1.0, 9.0, 4.5)
    return nasion + bossing + temples + under_eye + hollow + nose_base


def _static_lower(p, q):
    """Muzzle, philtrum, nasolabial folds, mouth line, jaw line (mm)."""
    a = np.abs(p)
    muzzle = 7.5 * _gauss(p, q, 0.0, -33.0, 25.0, 18.0)
    philtrum = 0.8 * _pair(p, q, 5.5, -21.0, 1.8, 5.5) - 0.4 * _gauss(p, q, 0.0, -22.0, 2.2, 5.0)
    fold, t = _segment_distance(a, q, (18.5, -8.0), (33.0, -46.0))
    nasolabial = -1.3 * _bell(fold / 2.3) * np.sin(np.pi * (0.1 + 0.9 * t))
    fat_pad = 2.2 * _pair(p, q, 33.0, -17.0, 9.0, 13.0)
    c = np.minimum(a / _MOUTH_HALF, 1.0)
    stomion = _MOUTH_Q - 1.2 * c ** 2
    mouth_line = -1.8 * _sigmoid(_MOUTH_HALF + 1.0 - a, 1.2) \
        * _bell((q - stomion) / 0.9)
    corners = -1.0 * _pair(p, q, _MOUTH_HALF + 0.5, _MOUTH_Q - 1.2, 2.5, 2.5)
    mandible = 3.0 * _gauss(p, q, 0.0, -72.0, 26.0, 13.0)
    jaw_d, jaw_t = _segment_distance(a, q, (18.0, -86.0), (62.0, -58.0))
    jaw = 1.5 * _bell(jaw_d / 5.0) * np.sin(np.pi * (0.15 + 0.85 * jaw_t))
    return muzzle + philtrum + nasolabial + fat_pad + mouth_line + corners + mandible + jaw


def _brow_shape(p, q):
    """Unit brow ridge with glabella (peak about 1)."""
    a = np.abs(p)
    ridge = _gauss(a, q + 0.06 * (a - 28.0) ** 2 / 8.0, 28.0, _BROW_Q, 16.0, 5.5)
    return ridge + 1.2 * _gauss(p, q, 0.0, _BROW_Q + 1.0, 9.0, 6.0)


@functools.lru_cache(maxsize=1)
def _basis():
    """Identity-independent feature shapes on the template (cached, read-only).

    Returns
    -------
    dict of str to ndarray, shape (n,)
        ``static`` (fixed displacement, mm), ``brow`` (unit brow ridge) and
        ``ball`` (unit eyeball bulge).
    """
    p, q = _canonical()
    out = {"static": _eye_opening(p, q) + _static_upper(p, q) + _static_lower(p, q),
           "brow": _brow_shape(p, q),
           "ball": _pair(p, q, 31.5, _EYE_Q + 0.5, 10.0, 6.5)}
    for v in out.values():
        v.setflags(write=False)
    return out


# --- features whose shape depends on the identity ---------------------------
def _nose(p, q, prm):
    """Nose height field (mm): dorsum, tip lobe, columella, alae, alar creases.

    Tip projection and bridge height set the midline profile; a larger nose
    is also wider (widths grow with the square root of the projection).
    """
    proj = prm["nose_projection"]
    bridge = prm["nose_bridge"]
    grow = np.sqrt(proj / PARAMETERS["nose_projection"][0])
    t = np.minimum(np.maximum((_NASION_Q - q) / _NASION_Q, 0.0), 1.0)
    rise = bridge + (proj - 3.0 - bridge) * (1.0 - (1.0 - t) ** 1.7)
    height = rise * _sigmoid(_NASION_Q + 5.0 - q, 3.0) * _sigmoid(q + 5.0, 1.8)
    width = grow * (5.0 + 3.0 * np.minimum(np.maximum(1.0 - q / _NASION_Q, 0.0), 1.2))
    dorsum = height * _bell(p / width)
    lobe = 3.0 * grow * _gauss(p, q, 0.0, 0.5, 6.5 * grow, 4.5)
    columella = 0.3 * proj * _gauss(p, q, 0.0, -8.0, 3.5, 3.5)
    ala_p = 11.5
    alae = 7.0 * grow * _pair(p, q, ala_p, -6.5, 4.8 * grow, 4.2)
    ring = np.hypot(np.abs(p) - ala_p, (q + 6.5) * 1.1)
    crease = -1.8 * _bell((ring - 6.2 * grow) / 1.3) \
        * _sigmoid(np.abs(p) - ala_p - 1.0, 1.5)
    return dorsum + lobe + columella + alae + crease


def _sockets(p, q, prm):
    """Eye sockets (mm); deeper sockets are also wider and reach higher."""
    depth = prm["eye_depth"]
    k = depth / PARAMETERS["eye_depth"][0]
    return -depth * _pair(p, q, 31.5, _EYE_Q + 1.5 + 1.5 * (k - 1.0),
                          14.0 + 4.0 * k, 10.0 * k ** 0.5)


def _cheekbones(p, q, prm):
    """Cheekbones (mm), elongated up and outwards; prominent ones sit higher."""
    cheek = prm["cheekbones"]
    k = cheek / PARAMETERS["cheekbones"][0]
    a = np.abs(p)
    cq = 8.0 + 3.0 * (k - 1.0)
    u = (a - 46.0) * 0.85 + (q - cq) * 0.53
    w = -(a - 46.0) * 0.53 + (q - cq) * 0.85
    return cheek * _bell_sq((u / 15.0) ** 2 + (w / 9.0) ** 2)


def _lips(p, q, prm):
    """Upper and lower lip vermilion (mm); fuller lips are taller too."""
    full = prm["lip_fullness"]
    a = np.abs(p)
    c = np.minimum(a / _MOUTH_HALF, 1.0)
    stomion = _MOUTH_Q - 1.2 * c ** 2                      # corners slightly lower
    h_up = 7.5 * full ** 0.6 * np.sqrt(np.maximum(1.0 - c * c, 0.0)) \
        - 1.0 * _bell(a / 2.5) + 0.6 * _bell((a - 6.0) / 3.0)
    h_lo = 9.5 * full ** 0.6 * np.sqrt(np.maximum(1.0 - c ** 1.8, 0.0))
    weight = full * _sigmoid(_MOUTH_HALF - 2.0 - a, 2.0) * (1.0 - 0.5 * c ** 2)
    upper = 4.2 * (0.5 * _smooth_box(q, stomion, stomion + h_up, 1.1, 1.0)
                   + 0.6 * _bell((q - stomion - 0.45 * h_up) / (0.35 * h_up + 0.5)))
    lower = 3.4 * (0.4 * _smooth_box(q, stomion - h_lo, stomion, 1.4, 1.1)
                   + 0.7 * _bell((q - stomion + 0.5 * h_lo) / (0.35 * h_lo + 0.5)))
    return weight * (upper + lower)


def _chin(p, q, prm):
    """Chin (mm) with the mentolabial sulcus above it; a prominent chin is broader."""
    chin = prm["chin_prominence"]
    k = max(chin / PARAMETERS["chin_prominence"][0], 0.1)
    sulcus = -(1.2 + 0.1 * chin) * _gauss(p, q, 0.0, -54.0, 12.0, 3.5)
    return chin * _gauss(p, q, 0.0, _CHIN_Q - 1.5 * (k - 1.0), 12.5 * k ** 0.25, 9.0) + sulcus


def _displacement(p, q, prm):
    """Total feature displacement along the base normal (mm), shape (n,)."""
    basis = _basis()
    return (basis["static"] + prm["brow_ridge"] * basis["brow"]
            + 0.45 * prm["eye_depth"] * basis["ball"]
            + _nose(p, q, prm) + _sockets(p, q, prm) + _cheekbones(p, q, prm)
            + _lips(p, q, prm) + _chin(p, q, prm))


@functools.lru_cache(maxsize=8)
def _midline_vertex(q0):
    """Index of the template vertex on the midline nearest to height ``q0``."""
    p, q = _canonical()
    mid = np.flatnonzero(np.abs(p) < 1e-6)
    return int(mid[np.argmin(np.abs(q[mid] - q0))])


def _bend(vertices, q, pivot_q, weight, angle_deg):
    """Rotate part of the face about a horizontal (x) axis, blended smoothly.

    Parameters
    ----------
    vertices : ndarray, shape (n, 3)
        Face vertices (mm); not modified.
    q : ndarray, shape (n,)
        Canonical heights of the vertices.
    pivot_q : float
        Canonical height of the midline vertex the axis passes through.
    weight : ndarray, shape (n,)
        Fraction in [0, 1] of the rotation applied to each vertex.
    angle_deg : float
        Full rotation angle, degrees (positive turns +y towards +z).

    Returns
    -------
    ndarray, shape (n, 3)
    """
    if angle_deg == 0.0:
        return vertices
    pivot = vertices[_midline_vertex(pivot_q)]
    phi = np.radians(angle_deg) * weight
    c, s = np.cos(phi), np.sin(phi)
    dy, dz = vertices[:, 1] - pivot[1], vertices[:, 2] - pivot[2]
    out = vertices.copy()
    out[:, 1] = pivot[1] + c * dy - s * dz
    out[:, 2] = pivot[2] + s * dy + c * dz
    return out


def face(identity: dict | None = None):
    """Vertices of one synthetic face on the fixed template.

    Parameters
    ----------
    identity : dict of str to float or None
        Identity parameters (see :data:`PARAMETERS`); missing names take
        their defaults, ``None`` gives the default face.

    Returns
    -------
    vertices : ndarray, shape (n, 3), float64
        Vertex positions, mm.
    faces : ndarray, shape (F, 3), int64
        The template triangles (identical for every identity).
    """
    prm = _resolve(identity)
    p, q = _canonical()
    base, normal = _base_with_normals(p, q, prm)
    vertices = base + _displacement(p, q, prm)[:, None] * normal
    vertices = _bend(vertices, q, _BROW_Q, _sigmoid(q - _BROW_Q - 4.0, 9.0),
                     PARAMETERS["forehead_slope"][0] - prm["forehead_slope"])
    vertices = _bend(vertices, q, _SUBNASALE_Q, _sigmoid(_SUBNASALE_Q - 10.0 - q, 9.0),
                     -prm["lower_face_angle"])
    vertices[:, 2] += _Z_SHIFT
    return vertices, _template_cached()[1].copy()


@functools.lru_cache(maxsize=1)
def _landmarks_cached():
    """Nearest template vertex to each landmark's canonical ``(p, q)``.

    Midline landmarks are taken among the vertices exactly on the midline.
    """
    p, q = _canonical()
    midline = np.flatnonzero(np.abs(p) < 1e-6)
    out = {}
    for name in LANDMARK_NAMES:
        cp, cq = _LANDMARK_PQ[name]
        pool = midline if cp == 0.0 else np.arange(len(p))
        out[name] = int(pool[np.argmin((p[pool] - cp) ** 2 + (q[pool] - cq) ** 2)])
    return out


def landmark_indices() -> dict:
    """Template vertex index of every landmark in :data:`LANDMARK_NAMES`.

    Chosen once on the template at the anatomical positions of the default
    face; the warp keeps them on the same anatomical points for every
    identity. ``nose_tip`` is the template's centre vertex, the most forward
    vertex of the default face.

    Returns
    -------
    dict of str to int
    """
    return dict(_landmarks_cached())


def seeded_rng(seed, what: str):
    """``np.random.default_rng(seed)``, with a one-line error naming ``what`` for a bad seed."""
    try:
        return np.random.default_rng(seed)
    except (TypeError, ValueError) as exc:
        raise ShapespaceError(f"{what}: bad seed {seed!r} ({exc})") from None
