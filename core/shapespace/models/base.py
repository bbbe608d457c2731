"""The interface shared by every shape model (global PCA, local wavelet PCA).

A model is a linear generator ``F(s) = mean + Phi s`` (paper Eq. 2) over
``n`` vertices with a triangle list, named landmarks and per-parameter
standard deviations. Fitting, the plugins and the evaluation only use this
interface, so they treat both models alike.
"""
from __future__ import annotations

import json

import numpy as np

from ..errors import ShapespaceError

FORMAT_VERSION = 1

#: Length units a model may be in: the fit, its options and its outputs work in millimetres.
UNITS = ("mm",)


class ShapeModel:
    """Base class of statistical shape models (scikit-learn estimator style).

    Learned attributes (set by ``fit`` or when loading a model file):

    mean_ : ndarray, shape (n, 3)
        Mean shape, in ``units_``.
    faces_ : ndarray, shape (F, 3), int64
        Triangles of the model's topology.
    landmarks_ : dict of str to int
        Landmark name -> vertex index of the model.
    std_ : ndarray, shape (d,)
        Standard deviation of each parameter over the training set (units_).
    units_ : str
        Length unit (``"mm"``).
    training_ : dict
        Training settings and provenance (JSON-serialisable).
    head_ : HeadAsset or None
        The whole head the model's face belongs to (models trained from an
        ICT-FaceKit head source), used to complete fits to the whole head;
        None for other models (:meth:`require_head` explains).
    """

    kind = "base"
    head_ = None
    #: the kind's own arrays of a model file, by key, and the kind of values of each
    #: (:mod:`shapespace.models.schema`; the reader checks each before it builds a model)
    file_kinds: dict = {}
    #: keys of :attr:`file_kinds` a model file may lack
    optional_keys: tuple = ()

    def require_head(self):
        """The model's :class:`~shapespace.head.HeadAsset`; a one-line error when it has none."""
        if self.head_ is None:
            source = (getattr(self, "training_", None) or {}).get("source", "?")
            raise ShapespaceError(
                f"this {self.kind} model has no head asset (trained from {source}); train it from an "
                "ICT-FaceKit head source (ict_head_mm.npz or a FaceXModel folder) to get whole heads")
        return self.head_

    def _set_head(self, head, n_template: int) -> None:
        """Record ``head`` (or None) after checking it matches a template of ``n_template`` vertices."""
        if head is not None and head.face_vertices.shape[0] != n_template:
            raise ShapespaceError(
                f"head asset maps {head.face_vertices.shape[0]} face vertices, the model's template has {n_template}")
        self.head_ = head

    # -- the generator -------------------------------------------------
    @property
    def n_params(self) -> int:
        """Number of parameters d."""
        return int(self.std_.shape[0])

    @property
    def n_vertices(self) -> int:
        """Number of model vertices n."""
        return int(self.mean_.shape[0])

    def reconstruct(self, params=None, max_level=None) -> np.ndarray:
        """Shape for parameters ``params`` (d,), mean when None; (n, 3)."""
        raise NotImplementedError

    def project(self, shape) -> np.ndarray:
        """Parameters (d,) whose reconstruction is closest to ``shape`` (n, 3).

        ``shape`` must already be in the model's coordinate frame.
        """
        raise NotImplementedError

    def sample(self, rng=None, sigma: float = 1.0, return_params: bool = False):
        """Draw a random shape with parameters ~ N(0, (sigma * std_)^2).

        Parameters
        ----------
        rng : numpy.random.Generator or int or None
        sigma : float
            Scale of the standard deviations.
        return_params : bool
            Also return the parameters.

        Returns
        -------
        shape : ndarray, shape (n, 3)
        params : ndarray, shape (d,), only when ``return_params``.
        """
        rng = np.random.default_rng(rng)
        params = rng.standard_normal(self.n_params) * self.std_ * float(sigma)
        shape = self.reconstruct(params)
        return (shape, params) if return_params else shape

    def landmark_positions(self, shape, names=None) -> np.ndarray:
        """Positions (k, 3) of landmarks ``names`` (default: all) on ``shape`` (n, 3)."""
        names = list(self.landmarks_) if names is None else list(names)
        return np.asarray(shape)[self.landmark_index(names)]

    def landmark_index(self, names) -> np.ndarray:
        """Vertex indices (k,) of the landmarks called ``names``."""
        missing = [n for n in names if n not in self.landmarks_]
        if missing:
            raise ShapespaceError(unknown_landmark_message(missing[0], self.landmarks_))
        return np.array([self.landmarks_[n] for n in names], dtype=np.int64)

    def summary(self) -> dict:
        """Facts about the model (JSON-serialisable): kind, vertices, triangles, parameters, units,
        landmarks (named first), training provenance, and compactness (PCA) or grid (wavelet)."""
        self._check_fitted()
        info = {
            "kind": self.kind, "vertices": self.n_vertices, "triangles": int(self.faces_.shape[0]),
            "parameters": self.n_params, "units": self.units_,
            "landmarks": sorted(self.landmarks_, key=landmark_sort_key),
            "training": self.training_,
        }
        info.update(self._summary_extra())
        if self.head_ is not None:
            info["head"] = self.head_.summary()
        return info

    def _summary_extra(self) -> dict:
        return {}

    def __repr__(self) -> str:
        if not hasattr(self, "mean_"):
            return f"{type(self).__name__}() (not fitted)"
        return (f"<{type(self).__name__} kind={self.kind!r}: {self.n_vertices} vertices, "
                f"{self.n_params} parameters, {len(self.landmarks_)} landmarks, units {self.units_}>")

    # -- arrays (written to and read from files by shapespace.io.modelfile) --
    def _common_arrays(self) -> dict:
        names = list(self.landmarks_)
        return {
            "format_version": np.array(FORMAT_VERSION, dtype=np.int64),
            "kind": np.array(self.kind),
            "units": np.array(self.units_),
            "mean": self.mean_.astype(np.float64),
            "faces": self.faces_.astype(np.int64),
            "landmark_names": np.array(names if names else [], dtype=np.str_),
            "landmark_indices": np.array([self.landmarks_[n] for n in names], dtype=np.int64),
            "std": self.std_.astype(np.float64),
            "training": np.array(json.dumps(self.training_)),
            **(self.head_.to_arrays("head_") if self.head_ is not None else {}),
        }

    def to_arrays(self) -> dict:
        """All learned arrays as a dict of plain numpy arrays (no objects)."""
        raise NotImplementedError

    def _set_common(self, arrays: dict) -> None:
        self.mean_ = np.asarray(arrays["mean"], dtype=np.float64)
        self.faces_ = np.asarray(arrays["faces"], dtype=np.int64)
        self.units_ = str(arrays["units"])
        if self.units_ not in UNITS:
            raise ShapespaceError(f"units {self.units_!r} unknown (a model is in {' or '.join(UNITS)})")
        self.std_ = np.asarray(arrays["std"], dtype=np.float64)
        names = [str(n) for n in np.atleast_1d(arrays["landmark_names"])]
        idx = np.atleast_1d(arrays["landmark_indices"]).astype(np.int64)
        self.landmarks_ = dict(zip(names, idx.tolist()))
        self.training_ = training_settings(arrays["training"])
        from ..head.asset import HeadAsset
        self.head_ = HeadAsset.from_arrays(arrays, "head_")

    def _check_fitted(self):
        if not hasattr(self, "mean_"):
            raise ShapespaceError(f"{type(self).__name__} is not fitted: call fit() first")


def training_settings(text) -> dict:
    """The training settings of a model file's ``training`` field (a JSON object); one line when it is not one."""
    try:
        value = json.loads(str(text))
    except (ValueError, RecursionError) as exc:
        raise ShapespaceError(f"training is not JSON ({' '.join(str(exc).split())})") from None
    if not isinstance(value, dict):
        raise ShapespaceError(f"training is a JSON {type(value).__name__}, expected an object of settings")
    return value


def landmark_sort_key(name: str):
    """Sort key putting named landmarks ("nose_tip") first, alphabetically, then numbered ones ("0".."67") in order."""
    return (1, int(name), "") if name.isdigit() else (0, 0, name)


def unknown_landmark_message(name: str, known) -> str:
    """One line for a landmark name a model lacks: the closest names, the named ones first."""
    import difflib
    ordered = sorted(known, key=landmark_sort_key)
    named = [n for n in ordered if not n.isdigit()]
    close = difflib.get_close_matches(str(name), named, n=3, cutoff=0.5)
    hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
    shown = ", ".join(ordered[:12]) + (f", ... ({len(ordered)} in all; shapespace info MODEL --landmarks)"
                                       if len(ordered) > 12 else "")
    return f"model has no landmark {name!r}{hint} (known: {shown})"
