"""Similarity transforms (uniform scale, rotation, translation) in 3D.

A :class:`Similarity` maps a point ``x`` (mm) to ``s R x + t``. It is the
pose that initial alignment estimates for a shape model onto a scan
(paper, section 4.1). :func:`fit_similarity` is the closed-form least-squares
solution for corresponding point pairs (Umeyama 1991, after Horn 1987), with
a proper rotation (determinant +1).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shapespace.errors import ShapespaceError

#: Second-to-first singular value ratio of the centred source points below
#: which the points count as collinear (or coincident).
COLLINEAR_RATIO = 1e-6


def _as_points(points, name: str) -> np.ndarray:
    """Return ``points`` as a float64 (n, 3) array or raise ShapespaceError."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ShapespaceError(f"{name} must have shape (n, 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ShapespaceError(f"{name} contain NaN or inf")
    return arr


@dataclass
class Similarity:
    """A 3D similarity transform ``x -> scale * rotation @ x + translation``.

    Parameters
    ----------
    scale : float
        Uniform scale factor, > 0.
    rotation : ndarray, shape (3, 3)
        Proper rotation matrix (orthonormal, determinant +1).
    translation : ndarray, shape (3,)
        Translation in mm.
    """

    scale: float = 1.0
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        self.scale = float(self.scale)
        self.rotation = np.array(self.rotation, dtype=np.float64)
        self.translation = np.array(self.translation, dtype=np.float64)
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise ShapespaceError(f"similarity scale must be finite and > 0, got {self.scale}")
        if self.rotation.shape != (3, 3) or not np.all(np.isfinite(self.rotation)):
            raise ShapespaceError(f"similarity rotation must be a finite (3, 3) matrix, got shape {self.rotation.shape}")
        if self.translation.shape != (3,) or not np.all(np.isfinite(self.translation)):
            raise ShapespaceError(f"similarity translation must be a finite (3,) vector, got shape {self.translation.shape}")
        err = np.abs(self.rotation.T @ self.rotation - np.eye(3)).max()
        if err > 1e-6 or np.linalg.det(self.rotation) < 0:
            raise ShapespaceError(f"similarity rotation is not a proper rotation (orthonormality error {err:.2g})")

    @classmethod
    def identity(cls) -> "Similarity":
        """Return the identity transform."""
        return cls(1.0, np.eye(3), np.zeros(3))

    def apply(self, points) -> np.ndarray:
        """Transform points.

        Parameters
        ----------
        points : array_like, shape (n, 3) or (3,)
            Points in mm.

        Returns
        -------
        ndarray, same shape as ``points``
            ``scale * rotation @ p + translation`` for each point ``p``.
        """
        pts = np.asarray(points, dtype=np.float64)
        return self.scale * pts @ self.rotation.T + self.translation

    def apply_vectors(self, vectors) -> np.ndarray:
        """Rotate direction vectors (e.g. normals), shape (n, 3) -> (n, 3); no scale or translation."""
        return np.asarray(vectors, dtype=np.float64) @ self.rotation.T

    def inverse(self) -> "Similarity":
        """Return the inverse transform (``y -> R^T (y - t) / s``)."""
        rt = self.rotation.T
        return Similarity(1.0 / self.scale, rt, -(rt @ self.translation) / self.scale)

    def compose(self, other: "Similarity") -> "Similarity":
        """Return ``self ∘ other``: apply ``other`` first, then ``self``."""
        return Similarity(
            self.scale * other.scale,
            self.rotation @ other.rotation,
            self.scale * self.rotation @ other.translation + self.translation,
        )

    def matrix(self) -> np.ndarray:
        """Return the homogeneous (4, 4) matrix ``[[s R, t], [0, 1]]``."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def to_dict(self) -> dict:
        """Return a JSON-ready dict of plain floats and lists."""
        return {
            "scale": float(self.scale),
            "rotation": self.rotation.tolist(),
            "translation": self.translation.tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict) -> "Similarity":
        """Build from :meth:`to_dict` output; raises ShapespaceError on a missing key."""
        try:
            return cls(data["scale"], data["rotation"], data["translation"])
        except KeyError as exc:
            raise ShapespaceError(f"similarity dict lacks key {exc.args[0]!r}") from None
        except (TypeError, ValueError) as exc:
            if isinstance(exc, ShapespaceError):
                raise
            raise ShapespaceError(f"similarity dict has a malformed value: {exc}") from None


def rotation_angle_deg(r1, r2=None) -> float:
    """Angle in degrees of the relative rotation ``r1^T r2`` (of ``r1`` alone if ``r2`` is None).

    Parameters
    ----------
    r1, r2 : array_like, shape (3, 3)
        Rotation matrices.

    Returns
    -------
    float
        Angle in [0, 180] degrees, accurate also for tiny angles.
    """
    m = np.asarray(r1, dtype=np.float64)
    if r2 is not None:
        m = m.T @ np.asarray(r2, dtype=np.float64)
    axis = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    return float(np.degrees(np.arctan2(np.linalg.norm(axis), np.trace(m) - 1.0)))


def _check_pairs(source, target, weights, names):
    """Validate corresponding point sets; return float arrays and weights (k,)."""
    src_name, dst_name = names
    src = _as_points(source, src_name)
    dst = _as_points(target, dst_name)
    if len(src) != len(dst):
        raise ShapespaceError(f"got {len(dst)} {dst_name} for {len(src)} {src_name}")
    if len(src) < 3:
        raise ShapespaceError(f"need at least 3 {src_name}, got {len(src)}")
    if weights is None:
        w = np.ones(len(src))
    else:
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.shape != (len(src),):
            raise ShapespaceError(f"weights must have shape ({len(src)},), got {w.shape}")
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ShapespaceError("weights must be finite and >= 0")
        if np.count_nonzero(w) < 3:
            raise ShapespaceError(f"need at least 3 {src_name} with weight > 0, got {np.count_nonzero(w)}")
    return src, dst, w


def _check_rank(centred: np.ndarray, name: str) -> None:
    """Raise if weighted, centred points (k, 3) span less than a plane."""
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[0] <= 1e-12 * max(1.0, np.abs(centred).max()) or sv[1] < COLLINEAR_RATIO * sv[0]:
        ratio = sv[1] / sv[0] if sv[0] > 0 else 0.0
        raise ShapespaceError(
            f"{name} are collinear or coincident (singular value ratio {ratio:.2g} < {COLLINEAR_RATIO:g})"
        )


def fit_similarity(source, target, weights=None, scale: bool = True,
                   names=("source points", "target points")) -> Similarity:
    """Least-squares similarity mapping ``source`` onto ``target`` (Umeyama).

    Minimises ``sum_i w_i |s R source_i + t - target_i|^2`` over a proper
    rotation ``R``, translation ``t`` and (if ``scale``) a scale ``s > 0``.

    Parameters
    ----------
    source, target : array_like, shape (k, 3)
        Corresponding points in mm, k >= 3, source not collinear.
    weights : array_like, shape (k,), optional
        Non-negative weights per pair (at least 3 positive).
    scale : bool
        Estimate the scale; otherwise ``s = 1`` (rigid fit).
    names : tuple of str
        Plural names of the two point sets, used in error messages.

    Returns
    -------
    Similarity
        Transform with ``apply(source) ≈ target``.

    Raises
    ------
    ShapespaceError
        Fewer than 3 points, mismatched counts, NaN/inf, bad weights, or
        collinear/coincident source points.
    """
    src, dst, w = _check_pairs(source, target, weights, names)
    wn = w / w.sum()
    mu_s = wn @ src
    mu_d = wn @ dst
    xs = src - mu_s
    xd = dst - mu_d
    _check_rank(xs * np.sqrt(wn)[:, None], names[0])
    cov = (xd * wn[:, None]).T @ xs
    u, sv, vt = np.linalg.svd(cov)
    d = np.ones(3)
    d[2] = np.sign(np.linalg.det(u) * np.linalg.det(vt)) or 1.0
    rot = (u * d) @ vt
    if scale:
        var_s = float(wn @ np.einsum("ij,ij->i", xs, xs))
        s = float(sv @ d) / var_s
        if s <= 0:
            raise ShapespaceError(f"{names[0]} give a non-positive scale; correspondences are inconsistent")
    else:
        s = 1.0
    return Similarity(s, rot, mu_d - s * rot @ mu_s)


def fit_similarity_batch(source, target, scale: bool = True):
    """Closed-form similarities for a batch of small point-pair sets (no checks).

    Parameters
    ----------
    source, target : ndarray, shape (h, k, 3)
        ``h`` sets of ``k`` corresponding points (mm), e.g. RANSAC samples.
    scale : bool
        Estimate scales; otherwise all ones.

    Returns
    -------
    scales : ndarray, shape (h,)
        Scale factors (NaN or <= 0 for degenerate sets).
    rotations : ndarray, shape (h, 3, 3)
        Proper rotations.
    translations : ndarray, shape (h, 3)
        Translations in mm.
    """
    src = np.asarray(source, dtype=np.float64)
    dst = np.asarray(target, dtype=np.float64)
    mu_s = src.mean(axis=1)
    mu_d = dst.mean(axis=1)
    xs = src - mu_s[:, None]
    xd = dst - mu_d[:, None]
    cov = np.einsum("hki,hkj->hij", xd, xs)
    u, sv, vt = np.linalg.svd(cov)
    d = np.ones((len(src), 3))
    d[:, 2] = np.where(np.linalg.det(u) * np.linalg.det(vt) < 0, -1.0, 1.0)
    rot = np.einsum("hij,hj,hjk->hik", u, d, vt)
    if scale:
        var_s = np.einsum("hki,hki->h", xs, xs)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.einsum("hj,hj->h", sv, d) / var_s
    else:
        s = np.ones(len(src))
    t = mu_d - s[:, None] * np.einsum("hij,hj->hi", rot, mu_s)
    return s, rot, t


def random_rotation(rng, max_angle_deg: float = 180.0) -> np.ndarray:
    """Rotation (3, 3) about a uniformly random axis by an angle uniform in [0, max_angle_deg]."""
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    return axis_angle_matrix(axis, np.radians(rng.uniform(0.0, max_angle_deg)))


def axis_angle_matrix(axis, angle_rad: float) -> np.ndarray:
    """Rodrigues rotation (3, 3) about unit ``axis`` (3,) by ``angle_rad`` radians."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle_rad) * k + (1.0 - np.cos(angle_rad)) * (k @ k)
