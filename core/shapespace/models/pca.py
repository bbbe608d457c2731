"""Global PCA shape model (paper Sec. 3.2)."""
from __future__ import annotations

import time

import numpy as np

from ..align.procrustes import generalized_procrustes
from ..errors import ShapespaceError
from .base import ShapeModel
from .schema import SCHEMAS


class PCAModel(ShapeModel):
    """Global PCA model: ``F(s) = mean + sum_i s_i V_i``, orthonormal ``V_i`` when trained here.

    A model imported from elsewhere (statismo, the Basel Face Model, FLAME:
    :mod:`shapespace.io.statismo`, :mod:`shapespace.io.flame`) keeps the file's
    basis as it is, orthonormal or not: with ``s_i = std_i * alpha_i`` an
    instance is ``mean + basis @ (sqrt(pcaVariance) * alpha)``, statismo's and
    Scalismo's definition; ``training_["orthonormal"]`` is then False and
    :meth:`project` solves the least-squares problem instead of taking dot
    products.

    Parameters
    ----------
    n_components : int or float or None
        Number of components d (int), or the fraction of variance to keep
        (float in (0, 1]), or None for all ``T - 1``.
    scale : bool
        Remove uniform scale in the Procrustes alignment (paper default).

    Attributes
    ----------
    components_ : ndarray, shape (d, n, 3)
        Principal directions (as flattened 3n vectors): orthonormal unless
        :attr:`orthonormal` is False (an imported model's basis).
    std_ : ndarray, shape (d,)
        Standard deviation along each component, mm (sample std, 1/(T-1)).
    variance_ : ndarray, shape (d,)
        ``std_ ** 2``.
    all_variance_ : ndarray, shape (T-1,)
        Variances of all components, for compactness C(d).
    procrustes_ : ProcrustesResult or None
        Alignment of the training set (only after ``fit``).
    """

    kind = "pca"
    #: an imported model's per-vertex colour model (``mean`` (n, 3), ``components`` (c, n, 3), ``std`` (c,),
    #: RGB in 0..1), or None
    color_ = None
    file_kinds, optional_keys = SCHEMAS["pca"].kinds, SCHEMAS["pca"].optional
    array_shapes = staticmethod(SCHEMAS["pca"].shapes)

    def __init__(self, n_components=30, scale: bool = True):
        self.n_components = n_components
        self.scale = scale

    def fit(self, training_set) -> "PCAModel":
        """Learn the model from a :class:`~shapespace.data.TrainingSet`; returns self."""
        t0 = time.perf_counter()
        ts = training_set
        if ts.n_shapes < 2:
            raise ShapespaceError("PCA needs at least 2 training shapes")
        gpa = generalized_procrustes(ts.shapes, scale=self.scale)
        self.procrustes_ = gpa
        self._fit_aligned(gpa.aligned, ts.faces, ts.landmarks, ts.units)
        self.training_ = {
            "source": ts.source, "n_shapes": ts.n_shapes, "scale": bool(self.scale),
            "n_components": self.n_params, "requested": self.n_components,
            "procrustes_iterations": gpa.n_iter, "seconds": time.perf_counter() - t0,
        }
        self._set_head(getattr(ts, "head", None), ts.n_vertices)
        return self

    def _fit_aligned(self, aligned, faces, landmarks, units) -> None:
        """The PCA of shapes already aligned (T, n, 3), mm: mean, components, variances."""
        t = aligned.shape[0]
        mean = aligned.mean(axis=0)
        _, sing, vt = np.linalg.svd((aligned - mean).reshape(t, -1), full_matrices=False)
        all_var = sing[:t - 1] ** 2 / (t - 1)
        d = self._choose_d(all_var)
        self._set_parts(mean, np.asarray(faces, dtype=np.int64).copy(), landmarks, units,
                        vt[:d].reshape(d, -1, 3), np.sqrt(all_var[:d]), all_var)

    def _set_parts(self, mean, faces, landmarks, units, components, std, all_variance) -> None:
        """Set the learned arrays: mean (n, 3), faces (F, 3), components (d, n, 3), std (d,), all variances."""
        self.mean_ = mean
        self.faces_ = faces
        self.landmarks_ = dict(landmarks)
        self.units_ = units
        self.components_ = components
        self.std_ = std
        self.all_variance_ = all_variance

    @classmethod
    def from_aligned(cls, aligned, faces, landmarks=None, units: str = "mm", n_components=30) -> "PCAModel":
        """A PCA model of shapes already aligned, (T, n, 3) mm (no Procrustes, no head asset).

        The wavelet model keeps one of its own aligned training faces as its
        global part (:attr:`~shapespace.models.wavelet.WaveletModel.global_`).
        """
        aligned = np.asarray(aligned, dtype=np.float64)
        if aligned.ndim != 3 or aligned.shape[0] < 2 or aligned.shape[2] != 3:
            raise ShapespaceError(f"PCA needs at least 2 aligned shapes (T, n, 3), got {aligned.shape}")
        model = cls(n_components=n_components)
        model._fit_aligned(aligned, faces, landmarks or {}, units)
        model.training_ = {"n_shapes": int(aligned.shape[0]), "n_components": model.n_params}
        model.head_ = None
        return model

    def _choose_d(self, all_var: np.ndarray) -> int:
        nc = self.n_components
        rank = len(all_var)
        if nc is None:
            return rank
        if isinstance(nc, (float, np.floating)) and nc <= 1.0:
            if not 0.0 < nc <= 1.0:
                raise ShapespaceError(f"variance fraction must be in (0, 1], got {nc}")
            frac = np.cumsum(all_var) / all_var.sum()
            return int(min(rank, np.searchsorted(frac, nc - 1e-12) + 1))
        nc = int(nc)
        if nc < 1:
            raise ShapespaceError(f"n_components must be >= 1, got {nc}")
        if nc > rank:
            raise ShapespaceError(
                f"n_components={nc} exceeds T-1={rank} for {rank + 1} training shapes")
        return nc

    @property
    def orthonormal(self) -> bool:
        """Whether the components are orthonormal (False for an imported basis that is not)."""
        return bool((getattr(self, "training_", None) or {}).get("orthonormal", True))

    def colors(self, alpha=None) -> np.ndarray | None:
        """Per-vertex colours (n, 3), RGB in 0..1, of the colour model at ``alpha`` (c,) standard deviations
        (the mean colour when None); None for a model without a colour model."""
        if self.color_ is None:
            return None
        rgb = self.color_["mean"]
        if alpha is not None:
            alpha = np.asarray(alpha, dtype=np.float64)
            rgb = rgb + np.tensordot(alpha * self.color_["std"], self.color_["components"], axes=(0, 0))
        return np.clip(rgb, 0.0, 1.0)

    @property
    def variance_(self) -> np.ndarray:
        return self.std_ ** 2

    def _summary_extra(self) -> dict:
        return {"components": self.n_params, "compactness": float(self.compactness()[self.n_params - 1])}

    def compactness(self) -> np.ndarray:
        """Compactness C(d) for d = 1..T-1 (paper Eq. 5); shape (T-1,)."""
        return np.cumsum(self.all_variance_) / self.all_variance_.sum()

    def basis(self) -> np.ndarray:
        """The basis Phi as an array (d, n, 3)."""
        return self.components_

    def mode(self, i: int, sigmas: float = 1.0) -> np.ndarray:
        """Displacement (n, 3), model frame (mm), of ``sigmas`` standard deviations along component ``i``.

        Adding it to any shape of the model moves that shape's parameter ``i``
        by ``sigmas * std_[i]`` (the model is linear).
        """
        self._check_fitted()
        if not 0 <= int(i) < self.n_params:
            raise ShapespaceError(f"component must be in 0..{self.n_params - 1}, got {i}")
        return float(sigmas) * self.std_[int(i)] * self.components_[int(i)]

    def reconstruct(self, params=None, max_level=None) -> np.ndarray:
        """Shape (n, 3) for parameters (d,) (mm along each unit component)."""
        self._check_fitted()
        if params is None:
            return self.mean_.copy()
        params = np.asarray(params, dtype=np.float64)
        if params.shape[-1] != self.n_params:
            raise ShapespaceError(f"expected {self.n_params} parameters, got {params.shape[-1]}")
        return self.mean_ + np.tensordot(params, self.components_, axes=(-1, 0))

    def project(self, shape) -> np.ndarray:
        """Least-squares parameters (d,) of ``shape`` (n, 3) in the model frame."""
        self._check_fitted()
        shape = np.asarray(shape, dtype=np.float64)
        if shape.shape[-2:] != self.mean_.shape:
            raise ShapespaceError(f"shape must be {self.mean_.shape}, got {shape.shape}")
        diff = (shape - self.mean_).reshape(*shape.shape[:-2], -1)
        phi = self.components_.reshape(self.n_params, -1)
        if self.orthonormal:
            return diff @ phi.T
        flat = diff.reshape(-1, diff.shape[-1])
        params = np.linalg.lstsq(phi.T, flat.T, rcond=None)[0].T
        return params.reshape(*diff.shape[:-1], self.n_params)

    # -- files ----------------------------------------------------------
    def to_arrays(self) -> dict:
        arrays = self._common_arrays()
        arrays["components"] = self.components_.astype(np.float64)
        arrays["all_variance"] = self.all_variance_.astype(np.float64)
        if getattr(self, "color_", None) is not None:
            arrays.update({f"color_{k}": np.asarray(v, dtype=np.float64) for k, v in self.color_.items()})
        return arrays

    @classmethod
    def from_arrays(cls, arrays: dict) -> "PCAModel":
        model = cls.__new__(cls)
        model._set_common(arrays)
        model.components_ = np.asarray(arrays["components"], dtype=np.float64)
        model.all_variance_ = np.asarray(arrays["all_variance"], dtype=np.float64)
        model.n_components = int(model.components_.shape[0])
        model.scale = bool(model.training_.get("scale", True))
        model.color_ = _color_model(arrays, model.n_vertices)
        model._set_head(model.head_, model.n_vertices)
        return model


def _color_model(arrays: dict, n: int):
    """The per-vertex colour model of an imported model's arrays (``mean`` (n, 3), ``components`` (c, n, 3),
    ``std`` (c,), RGB in 0..1), or None; one line when only some of its arrays are there or they disagree."""
    keys = ("color_mean", "color_components", "color_std")
    have = [k for k in keys if k in arrays]
    if not have:
        return None
    if len(have) != len(keys):
        missing = sorted(set(keys) - set(have))
        raise ShapespaceError(f"colour model incomplete: {', '.join(have)} without {', '.join(missing)}")
    mean, comp, std = (np.asarray(arrays[k], dtype=np.float64) for k in keys)
    if mean.shape != (n, 3) or comp.ndim != 3 or comp.shape[1:] != (n, 3) or std.shape != (comp.shape[0],):
        raise ShapespaceError(f"colour model shapes disagree: mean {mean.shape}, components {comp.shape}, "
                              f"std {std.shape} for {n} vertices")
    return {"mean": mean, "components": comp, "std": std}
