"""What each model kind's file holds: its arrays, the kind of values of each, and their shapes.

Kept apart from the model classes (which load scipy for the wavelet model) so that checking a model
file's headers (``shapespace models list``, :func:`shapespace.io.modelfile.describe_model`) imports
neither scipy nor a model class. A model class refers to its kind's schema (``file_kinds``,
``optional_keys``, ``array_shapes``); a new kind adds one record to :data:`SCHEMAS`.

Kinds of values: ``"f"`` finite floats, ``"f+"`` finite floats >= 0, ``"f>"`` finite floats > 0,
``"mm"`` positions (finite, within a kilometre), ``"i"`` integers, ``"U"`` text, ``"b"`` booleans.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

__all__ = ["COMMON_FILE_KINDS", "FileSchema", "SCHEMAS"]

#: the arrays every model file holds
COMMON_FILE_KINDS = {
    "format_version": "i", "kind": "U", "units": "U", "mean": "mm", "faces": "i", "landmark_names": "U",
    "landmark_indices": "i", "std": "f+", "training": "U",
}


@dataclass(frozen=True)
class FileSchema:
    """A model kind's own arrays in its file.

    Attributes
    ----------
    kinds : dict of str to str
        Key -> kind of values (a common key listed here overrides the common kind).
    optional : tuple of str
        Keys of ``kinds`` a file may lack.
    shapes : callable(arrays) -> dict
        Expected shape of each kind-specific array (``None`` = any length), from the arrays (or
        their npy headers: anything with ``shape`` and ``ndim``) of the common keys.
    """

    kinds: dict
    optional: tuple
    shapes: Callable


def pca_shapes(arrays: dict) -> dict:
    """Shapes of a PCA model's arrays: components (d, n, 3), all_variance (T - 1,), and the optional
    per-vertex colour model of an imported model: color_mean (n, 3), color_components (c, n, 3),
    color_std (c,)."""
    n = arrays["mean"].shape[0]
    d = arrays["std"].shape[0]
    cs = arrays.get("color_std")
    c = cs.shape[0] if cs is not None and cs.ndim == 1 else None
    return {"components": (d, n, 3), "all_variance": (None,), "color_mean": (n, 3), "color_components": (c, n, 3),
            "color_std": (None,)}


def wavelet_shapes(arrays: dict) -> dict:
    """Shapes of a wavelet model's arrays over its grid of n points and its template of n_t vertices."""
    n = arrays["mean"].shape[0]
    tm = arrays.get("template_mean")
    n_t = tm.shape[0] if tm is not None and tm.ndim == 2 else None
    return {
        "std": (3 * n,), "coef_mean": (n, 3), "rotations": (n, 3, 3), "base": (2,), "levels": (),
        "template_mean": (None, 3), "template_faces": (None, 3),
        "template_landmark_names": (None,), "template_landmark_indices": (None,),
        "gi_base": (2,), "gi_levels": (), "gi_uv": (n_t, 2), "gi_hole_mask": (n,),
        "gi_R_data": (None,), "gi_R_indices": (None,), "gi_R_indptr": (n + 1,), "gi_R_shape": (2,),
        "gi_G_data": (None,), "gi_G_indices": (None,), "gi_G_indptr": (None,), "gi_G_shape": (2,),
    }


_GLOBAL_PART = ("global_components", "global_all_variance", "global_std")
_COLOR_PART = ("color_mean", "color_components", "color_std")

#: model kind -> its file's schema
SCHEMAS = {
    # a PCA component of no variance leaves the fit no box to search: std > 0
    # an imported model (statismo, BFM, FLAME) may carry a per-vertex colour model (RGB in 0..1)
    "pca": FileSchema({"std": "f>", "components": "f", "all_variance": "f+", "color_mean": "f",
                       "color_components": "f", "color_std": "f>"}, _COLOR_PART, pca_shapes),
    # a wavelet coefficient of no variance is legitimate (one the training faces share): std >= 0
    "wavelet": FileSchema({
        "coef_mean": "mm", "rotations": "f", "base": "i", "levels": "i", "template_mean": "mm",
        "template_faces": "i", "template_landmark_names": "U", "template_landmark_indices": "i",
        "gi_base": "i", "gi_levels": "i", "gi_uv": "f", "gi_hole_mask": "b",
        **{f"gi_{m}_{k}": t for m in "RG" for k, t in (("data", "f"), ("indices", "i"), ("indptr", "i"),
                                                       ("shape", "i"))},
        "global_components": "f", "global_all_variance": "f+", "global_std": "f>",
    }, _GLOBAL_PART, wavelet_shapes),
}
