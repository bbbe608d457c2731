"""Local wavelet-PCA shape model (paper Sec. 3.3).

Every training face is resampled onto a regular grid (a geometry image,
:mod:`shapespace.models.geometry_image`) and transformed by the linear
B-spline lifting wavelets of :mod:`shapespace.models.lifting`. Each of the
``N = rows * cols`` wavelet coefficients is a 3D vector ``s^k``; the model
learns, independently for every coefficient, its mean ``s_bar^k`` (Eq. 6)
and a 3 x 3 PCA ``s^k = s_bar^k + U^k r^k`` (Eq. 7). A shape is

    F(r) = D^-1 (s_bar + U r)                       (Eq. 10, 11)

with ``D^-1`` the inverse wavelet transform and ``U`` block-diagonal. The
model has ``d = 3 N`` parameters, ordered ``r[3 k + c]`` (coefficient k at
flat row-major grid index k, component c in order of decreasing variance),
and ``Phi_W = D^-1 U`` has full rank: every grid shape is represented
exactly.

The model's vertices are the grid points (``mean_`` is the grid mean shape
``D^-1 s_bar``, ``faces_`` the grid triangles); the template topology the
model was trained on is kept (``template_mean_``, ``template_faces_``,
``template_landmarks_``) and :meth:`WaveletModel.to_template` /
:meth:`WaveletModel.resample` map between the two.
"""
from __future__ import annotations

import functools
import time

import numpy as np

from ..align.procrustes import generalized_procrustes
from ..errors import ShapespaceError
from . import lifting
from .base import ShapeModel
from .geometry_image import GeometryImage
from .pca import PCAModel
from .schema import SCHEMAS

__all__ = ["WaveletModel", "coefficient_pca", "principal_axes", "nearest_grid_nodes"]


def coefficient_pca(coeffs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-coefficient mean and 3 x 3 PCA of wavelet coefficients (Eq. 6, 7).

    Parameters
    ----------
    coeffs : ndarray, shape (T, N, 3)
        Coefficient vectors ``s_i^k`` of T shapes (mm).

    Returns
    -------
    mean : ndarray, shape (N, 3)
        ``s_bar^k``.
    rotations : ndarray, shape (N, 3, 3)
        ``U^k``: orthonormal, det +1, columns the principal directions in
        order of decreasing variance.
    std : ndarray, shape (N, 3)
        Sample standard deviation (1 / (T - 1)) along each column of U^k.

    Notes
    -----
    The covariances are formed by one batched matmul and diagonalised by one
    batched ``numpy.linalg.eigh``. Rank-deficient covariances (T <= 3, or
    coefficients that never vary) still give a full orthonormal U^k, with
    zero standard deviations along the unused directions.
    """
    s = np.asarray(coeffs, dtype=np.float64)
    if s.ndim != 3 or s.shape[2] != 3 or s.shape[0] < 2:
        raise ShapespaceError(f"coefficients must have shape (T, N, 3) with T >= 2, got {s.shape}")
    mean = s.mean(axis=0)
    dev = (s - mean).transpose(1, 2, 0)                  # (N, 3, T)
    cov = dev @ dev.transpose(0, 2, 1) / (s.shape[0] - 1)
    rotations, std = principal_axes(cov)
    return mean, rotations, std


def principal_axes(cov) -> tuple[np.ndarray, np.ndarray]:
    """Principal directions and standard deviations of 3 x 3 covariances.

    Parameters
    ----------
    cov : ndarray, shape (N, 3, 3)
        Symmetric positive semi-definite covariances (mm^2).

    Returns
    -------
    rotations : ndarray, shape (N, 3, 3)
        Orthonormal, det +1, columns the eigenvectors by decreasing eigenvalue.
    std : ndarray, shape (N, 3)
        Square roots of the eigenvalues. Eigenvalues below ``1e-12`` times
        the coefficient's largest one are rounding noise of ``eigh`` (its
        error is about 1e-16 of the largest) and are set to 0, so
        rank-deficient covariances give exact zeros.
    """
    evals, evecs = np.linalg.eigh(cov)                   # ascending
    evals, evecs = evals[:, ::-1], evecs[:, :, ::-1]     # decreasing variance
    evecs = np.ascontiguousarray(evecs)
    evecs[:, :, 2] *= np.sign(np.linalg.det(evecs))[:, None]
    evals = np.where(evals > 1e-12 * evals[:, :1], evals, 0.0)
    return evecs, np.sqrt(evals)


def nearest_grid_nodes(uv, base, levels) -> np.ndarray:
    """Flat index (k,) of the grid node nearest to each parameter point.

    Parameters
    ----------
    uv : ndarray, shape (k, 2)
        Parameter coordinates in ``[0, w-1] x [0, h-1]``.
    base : (int, int)
        ``(w, h)``.
    levels : int

    Returns
    -------
    ndarray, shape (k,), int64
        ``i * cols + j`` with ``(j, i) = round(uv * 2**(L-1))``.
    """
    rows, cols = lifting.grid_shape(base, levels)
    g = np.rint(np.asarray(uv, dtype=np.float64).reshape(-1, 2) * 2 ** (levels - 1)).astype(np.int64)
    j = np.clip(g[:, 0], 0, cols - 1)
    i = np.clip(g[:, 1], 0, rows - 1)
    return i * cols + j


#: components of a wavelet model's global part (``WaveletModel.global_``) by default
GLOBAL_COMPONENTS = 30


def _global_part(arrays: dict, model) -> "PCAModel | None":
    """The global part of a wavelet model file (``global_*`` arrays), or None where it has none."""
    keys = ("global_components", "global_all_variance", "global_std")
    if not any(k in arrays for k in keys):
        return None
    missing = [k for k in keys if k not in arrays]
    if missing:
        raise ShapespaceError(f"the global part lacks {', '.join(missing)}")
    comp = np.asarray(arrays["global_components"])
    std = np.asarray(arrays["global_std"])
    var = np.asarray(arrays["global_all_variance"])
    n_t = model.template_mean_.shape[0]
    if comp.ndim != 3 or comp.shape[1:] != (n_t, 3) or std.shape != (comp.shape[0],) \
            or var.ndim != 1 or len(var) < len(std):
        raise ShapespaceError(
            f"global_components {comp.shape}, global_std {std.shape} and global_all_variance {var.shape} "
            f"disagree with a template of {n_t} vertices")
    for name, a in (("global_components", comp), ("global_std", std), ("global_all_variance", var)):
        if not np.issubdtype(a.dtype, np.floating) or not np.all(np.isfinite(a)):
            raise ShapespaceError(f"{name} must be finite floats")
    part = PCAModel(n_components=int(comp.shape[0]))
    part._set_parts(model.template_mean_, model.template_faces_, model.template_landmarks_, model.units_,
                    comp.astype(np.float64), std.astype(np.float64), var.astype(np.float64))
    part.training_ = {"n_components": int(comp.shape[0])}
    part.head_ = None
    return part


class WaveletModel(ShapeModel):
    """Local wavelet-PCA model: ``F(r) = D^-1 (s_bar + U r)`` on a regular grid.

    Parameters
    ----------
    base : (int, int)
        ``(w, h)`` of the coarsest grid (columns along x, rows along y);
        paper: (5, 7).
    levels : int
        Number of wavelet levels L; paper: 6, a 193 x 129 grid.
    scale : bool
        Remove uniform scale in the Procrustes alignment.
    global_components : int or None
        Components of the model's global part (:attr:`global_`), at most
        ``T - 1``; None or 0: no global part.

    Attributes
    ----------
    mean_ : ndarray, shape (N, 3)
        Grid mean shape ``D^-1 s_bar`` (= mean of the resampled aligned
        training faces), mm; N = rows * cols.
    faces_ : ndarray, shape (2 (rows-1)(cols-1), 3)
        Grid triangles.
    landmarks_ : dict of str to int
        Landmark -> grid node nearest to the template landmark in (u, v).
    coef_mean_ : ndarray, shape (N, 3)
        ``s_bar^k`` (Eq. 6), mm.
    rotations_ : ndarray, shape (N, 3, 3)
        ``U^k`` (Eq. 7): orthonormal, det +1, columns by decreasing variance.
    std_ : ndarray, shape (3 N,)
        Standard deviation of each parameter ``r[3 k + c]``, mm.
    levels_of_coef_ : ndarray, shape (N,), int64
        Wavelet level of each coefficient (0: scaling coefficients).
    geometry_image_ : GeometryImage
        Resampling between the template and the grid.
    template_mean_ : ndarray, shape (n, 3)
        Procrustes mean of the training faces on the template topology.
    template_faces_ : ndarray, shape (F, 3)
    template_landmarks_ : dict of str to int
        Landmark -> template vertex index.
    global_ : PCAModel or None
        A global PCA of the same aligned training faces on the template
        (mean ``template_mean_``). The local fit starts from its fit and
        stays near it where the scan says nothing (see
        :func:`~shapespace.fitting.local_fit.fit_local`'s ``anchor``): the
        local model's coefficients are independent, so on their own they
        let the surface slide along itself, and a feature (an eyelid, the
        lip line) lands where the scan's points do not pin it. None for a
        model without one (a file written before it).
    procrustes_ : ProcrustesResult
        Alignment of the training set (only after ``fit``).
    """

    kind = "wavelet"
    file_kinds, optional_keys = SCHEMAS["wavelet"].kinds, SCHEMAS["wavelet"].optional
    array_shapes = staticmethod(SCHEMAS["wavelet"].shapes)

    def __init__(self, base=(5, 7), levels: int = 6, scale: bool = True, global_components=GLOBAL_COMPONENTS):
        self.base = base
        self.levels = levels
        self.scale = scale
        self.global_components = global_components

    # -- training ----------------------------------------------------------
    def fit(self, training_set) -> "WaveletModel":
        """Learn the model from a :class:`~shapespace.data.TrainingSet`; returns self.

        The faces are aligned by generalized Procrustes analysis, their mean
        becomes the template of the geometry image, every aligned face is
        resampled to the grid and transformed, and each coefficient gets its
        mean and 3 x 3 PCA (:func:`coefficient_pca`).
        """
        t0 = time.perf_counter()
        ts = training_set
        base = lifting._check_base(self.base)
        levels = lifting._check_levels(self.levels)
        if ts.n_shapes < 2:
            raise ShapespaceError("the wavelet model needs at least 2 training shapes")
        gpa = generalized_procrustes(ts.shapes, scale=self.scale)
        template = gpa.aligned.mean(axis=0)
        image = GeometryImage.build(template, ts.faces, base, levels)
        coeffs = self._grid_coefficients(image, image.resample(gpa.aligned))
        coef_mean, rotations, std = coefficient_pca(coeffs)
        self.procrustes_ = gpa
        self._set_learned(image, coef_mean, rotations, std.reshape(-1), template, ts.faces, ts.landmarks)
        self.units_ = ts.units
        k = self.global_components
        self.global_ = None if not k else PCAModel.from_aligned(
            gpa.aligned, ts.faces, ts.landmarks, ts.units, n_components=min(int(k), ts.n_shapes - 1))
        self.training_ = {
            "source": ts.source, "n_shapes": ts.n_shapes, "scale": bool(self.scale),
            "base": list(base), "levels": levels, "procrustes_iterations": gpa.n_iter,
            "global_components": 0 if self.global_ is None else self.global_.n_params,
            "seconds": time.perf_counter() - t0,
        }
        self._set_head(getattr(ts, "head", None), ts.n_vertices)
        return self

    @staticmethod
    def _grid_coefficients(image, grids) -> np.ndarray:
        """Forward transform of T grid shapes (T, N, 3) in one call -> (T, N, 3)."""
        t = grids.shape[0]
        stacked = grids.transpose(1, 0, 2).reshape(image.rows, image.cols, 3 * t)
        c = lifting.forward(stacked, image.levels)
        return c.reshape(image.n_grid, t, 3).transpose(1, 0, 2)

    def _set_learned(self, image, coef_mean, rotations, std, template_mean, template_faces,
                     template_landmarks) -> None:
        """Set every learned attribute from the model's parts."""
        self.base, self.levels = tuple(image.base), int(image.levels)
        self.geometry_image_ = image
        self.coef_mean_ = np.asarray(coef_mean, dtype=np.float64)
        self.rotations_ = np.asarray(rotations, dtype=np.float64)
        self.std_ = np.asarray(std, dtype=np.float64)
        self.levels_of_coef_ = lifting.coefficient_levels(image.base, image.levels).ravel()
        self.mean_ = self._synthesize(self.coef_mean_)
        self.faces_ = image.grid_faces()
        self.template_mean_ = np.asarray(template_mean, dtype=np.float64)
        self.template_faces_ = np.asarray(template_faces, dtype=np.int64)
        self.template_landmarks_ = {str(k): int(v) for k, v in template_landmarks.items()}
        names = list(self.template_landmarks_)
        uv = image.uv[[self.template_landmarks_[n] for n in names]] if names else np.zeros((0, 2))
        nodes = nearest_grid_nodes(uv, image.base, image.levels)
        self.landmarks_ = dict(zip(names, nodes.tolist()))

    # -- sizes ---------------------------------------------------------------
    @property
    def grid_shape(self) -> tuple[int, int]:
        """``(rows, cols)`` of the grid."""
        self._check_fitted()
        return self.geometry_image_.rows, self.geometry_image_.cols

    @property
    def n_coefficients(self) -> int:
        """Number of wavelet coefficients N (= grid points)."""
        return int(self.coef_mean_.shape[0])

    @functools.cached_property
    def synthesis_matrix(self):
        """Sparse inverse transform ``D^-1`` (csr, N x N), built once."""
        self._check_fitted()
        return lifting.synthesis_matrix(self.geometry_image_.base, self.geometry_image_.levels)

    # -- the generator ---------------------------------------------------------
    def _synthesize(self, coeffs, max_level=None) -> np.ndarray:
        """Inverse transform of coefficients (N, 3) -> grid points (N, 3)."""
        rows, cols = self.geometry_image_.rows, self.geometry_image_.cols
        grid = lifting.inverse(coeffs.reshape(rows, cols, 3), self.geometry_image_.levels, max_level)
        return grid.reshape(-1, 3)

    def _as_params(self, params) -> np.ndarray:
        """Parameters as (N, 3); accepts (3N,) or (N, 3)."""
        p = np.asarray(params, dtype=np.float64)
        n = self.n_coefficients
        if p.shape == (3 * n,):
            return p.reshape(n, 3)
        if p.shape == (n, 3):
            return p
        raise ShapespaceError(f"expected {3 * n} parameters as ({3 * n},) or ({n}, 3), got shape {p.shape}")

    def _check_max_level(self, max_level):
        if max_level is None:
            return None
        if isinstance(max_level, bool) or not isinstance(max_level, (int, np.integer)) \
                or not 0 <= max_level < self.geometry_image_.levels:
            raise ShapespaceError(
                f"max_level must be an integer in 0..{self.geometry_image_.levels - 1}, got {max_level!r}")
        return int(max_level)

    def coefficients(self, params=None) -> np.ndarray:
        """Wavelet coefficients ``s_bar + U r`` (N, 3) of parameters (3N,) or (N, 3)."""
        self._check_fitted()
        if params is None:
            return self.coef_mean_.copy()
        r = self._as_params(params)
        return self.coef_mean_ + np.einsum("kij,kj->ki", self.rotations_, r)

    def reconstruct(self, params=None, max_level=None, truncate: bool = False) -> np.ndarray:
        """Grid shape (N, 3) for parameters ``r`` (Eq. 10).

        Parameters
        ----------
        params : array_like, shape (3N,) or (N, 3), optional
            ``r[3 k + c]`` in mm along the principal directions; None: the mean.
        max_level : int, optional
            Use the parameters of levels ``0 .. max_level`` only. By default
            the finer coefficients keep their means (``r = 0`` above
            ``max_level``: the mean face's details are kept), which is the
            model restricted to its first levels.
        truncate : bool
            With ``max_level``: set the finer coefficients to zero instead
            (the progressive reconstruction of the paper's Fig. 7, a smooth
            face without any detail above ``max_level``).

        Returns
        -------
        ndarray, shape (N, 3)
            Grid points, mm.
        """
        self._check_fitted()
        max_level = self._check_max_level(max_level)
        if params is None:
            r = np.zeros_like(self.coef_mean_)
        else:
            r = self._as_params(params)
        if max_level is not None and not truncate:
            r = np.where((self.levels_of_coef_ > max_level)[:, None], 0.0, r)
        coeffs = self.coef_mean_ + np.einsum("kij,kj->ki", self.rotations_, r)
        return self._synthesize(coeffs, max_level if truncate else None)

    def project(self, shape) -> np.ndarray:
        """Parameters (3N,) of a grid shape (N, 3): ``r^k = U^k^T (s^k - s_bar^k)``.

        The exact inverse of :meth:`reconstruct` (``Phi_W`` has full rank);
        ``shape`` must be in the model frame (e.g. ``resample`` of an aligned
        face).
        """
        self._check_fitted()
        g = np.asarray(shape, dtype=np.float64)
        if g.shape != self.mean_.shape:
            raise ShapespaceError(f"shape must be a grid shape {self.mean_.shape}, got {g.shape}")
        rows, cols = self.grid_shape
        s = lifting.forward(g.reshape(rows, cols, 3), self.geometry_image_.levels).reshape(-1, 3)
        return np.einsum("kji,kj->ki", self.rotations_, s - self.coef_mean_).reshape(-1)

    # -- template <-> grid -------------------------------------------------------
    def resample(self, vertices) -> np.ndarray:
        """Grid shape(s) (N, 3) or (T, N, 3) of face(s) on the template topology (n, 3)."""
        self._check_fitted()
        return self.geometry_image_.resample(vertices)

    def to_template(self, grid_shape) -> np.ndarray:
        """Template vertices (n, 3) or (T, n, 3) of grid shape(s) (N, 3) or (T, N, 3), mm.

        The grid's displacement from the mean grid is interpolated
        (bilinear, via G) and added to the template mean,
        ``template_mean_ + G (grid - mean_)``: the template's fine shape
        (eyelids, lip line), finer than the grid's spacing, comes from the
        mean and only the smoother difference is interpolated. Interpolating
        the grid itself loses that shape: for ICT-FaceKit's identity001
        mapped to the grid and back, the surface error is 0.172 mm at p90
        (0.19 mm around the eyes and mouth) that way and 0.020 mm this way.
        """
        self._check_fitted()
        g = np.asarray(grid_shape, dtype=np.float64)
        if g.shape[-2:] != self.mean_.shape:
            raise ShapespaceError(f"grid shape must be {self.mean_.shape} or (T, *{self.mean_.shape}), got {g.shape}")
        return self.template_mean_ + self.geometry_image_.to_template(g - self.mean_)

    def _summary_extra(self) -> dict:
        return self.describe()

    def describe(self) -> dict:
        """Facts for ``shapespace info`` (JSON-serialisable)."""
        self._check_fitted()
        rows, cols = self.grid_shape
        w, h = self.geometry_image_.base
        counts = np.bincount(self.levels_of_coef_, minlength=self.geometry_image_.levels)
        return {
            "grid": f"{rows}x{cols}", "base": f"{w}x{h}", "levels": int(self.geometry_image_.levels),
            "template_vertices": int(self.template_mean_.shape[0]),
            "template_triangles": int(self.template_faces_.shape[0]),
            "coefficients_per_level": counts.tolist(),
            "hole_grid_points": int(self.geometry_image_.hole_mask.sum()),
            "global_components": 0 if getattr(self, "global_", None) is None else int(self.global_.n_params),
        }

    # -- files ---------------------------------------------------------------
    def to_arrays(self) -> dict:
        arrays = self._common_arrays()
        names = list(self.template_landmarks_)
        arrays.update({
            "coef_mean": self.coef_mean_.astype(np.float64),
            "rotations": self.rotations_.astype(np.float64),
            "base": np.asarray(self.geometry_image_.base, dtype=np.int64),
            "levels": np.asarray(self.geometry_image_.levels, dtype=np.int64),
            "template_mean": self.template_mean_.astype(np.float64),
            "template_faces": self.template_faces_.astype(np.int64),
            "template_landmark_names": np.array(names, dtype=np.str_),
            "template_landmark_indices": np.array([self.template_landmarks_[k] for k in names], dtype=np.int64),
        })
        arrays.update(self.geometry_image_.to_arrays("gi"))
        if getattr(self, "global_", None) is not None:
            arrays.update({"global_components": self.global_.components_.astype(np.float64),
                           "global_all_variance": self.global_.all_variance_.astype(np.float64),
                           "global_std": self.global_.std_.astype(np.float64)})
        return arrays

    @classmethod
    def from_arrays(cls, arrays: dict) -> "WaveletModel":
        """Rebuild a model from :meth:`to_arrays` output (e.g. an opened npz)."""
        model = cls.__new__(cls)
        model._set_common(arrays)
        image = GeometryImage.from_arrays(arrays, "gi")
        base = tuple(int(b) for b in np.asarray(arrays["base"]))
        levels = int(np.asarray(arrays["levels"]))
        if base != image.base or levels != image.levels:
            raise ShapespaceError(
                f"base {base} / levels {levels} disagree with the geometry image ({image.base}, {image.levels})")
        n_grid = image.n_grid
        if model.mean_.shape[0] != n_grid:
            raise ShapespaceError(f"mean has {model.mean_.shape[0]} points, the {image.rows}x{image.cols} grid {n_grid}")
        n_t = np.asarray(arrays["template_mean"]).shape[0]
        if n_t != image.n_vertices:
            raise ShapespaceError(f"template_mean has {n_t} vertices, the geometry image {image.n_vertices}")
        names = [str(n) for n in np.atleast_1d(arrays["template_landmark_names"])]
        idx = np.atleast_1d(arrays["template_landmark_indices"]).astype(np.int64)
        if names and (idx.shape != (len(names),) or idx.min() < 0 or idx.max() >= n_t):
            raise ShapespaceError(f"template_landmark_indices must be {len(names)} indices in 0..{n_t - 1}")
        tf = np.asarray(arrays["template_faces"])
        if tf.size and (not np.issubdtype(tf.dtype, np.integer) or tf.min() < 0 or tf.max() >= n_t):
            raise ShapespaceError(f"template_faces index outside 0..{n_t - 1}")
        landmarks, mean = dict(model.landmarks_), model.mean_
        model._set_learned(image, arrays["coef_mean"], arrays["rotations"], model.std_,
                           arrays["template_mean"], tf, dict(zip(names, idx.tolist())))
        model.landmarks_, model.mean_ = landmarks, mean
        model.scale = bool(model.training_.get("scale", True))
        model._set_head(model.head_, model.template_mean_.shape[0])
        model.global_ = _global_part(arrays, model)
        model.global_components = 0 if model.global_ is None else model.global_.n_params
        return model
