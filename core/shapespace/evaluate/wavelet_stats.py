"""Statistics and figures of the wavelet-PCA model (paper Sec. 3.1, 3.3, 5.2).

With all ``3 N`` parameters the wavelet model explains all the training
variance (compactness 100 %) and represents any held-out face exactly
(generalization 0 mm), because each coefficient's 3 x 3 PCA has full rank.
The measures become informative when the model is restricted to its first
levels ``0 .. l``, the progressive use of the paper's Sec. 3.3 / Fig. 7:

* by default (``truncate=False``) the coefficients of levels above ``l``
  keep their training means (parameters ``r = 0`` there), i.e. the model's
  own restriction, which keeps the mean face's fine details;
* with ``truncate=True`` they are set to zero (details removed).

Distances are mean vertex distances over the model's grid points (mm),
hole-fill points included, as in :mod:`shapespace.evaluate.measures`.
"""
from __future__ import annotations

import numpy as np

from ..align.procrustes import generalized_procrustes
from ..align.similarity import fit_similarity
from ..errors import ShapespaceError
from ..models import lifting
from ..models.wavelet import WaveletModel, principal_axes
from .measures import Curve, mean_vertex_distance, specificity

__all__ = [
    "aligned_grids",
    "compactness_by_level",
    "generalization_by_level",
    "wavelet_specificity",
    "variability_by_level",
    "figure_variability",
]


# --------------------------------------------------------------------------
# training faces in the model frame
# --------------------------------------------------------------------------
def _check_model(model) -> None:
    if not isinstance(model, WaveletModel):
        raise ShapespaceError(f"expected a WaveletModel, got {type(model).__name__}")
    model._check_fitted()


def aligned_grids(model, training_set) -> np.ndarray:
    """Training faces aligned to the model frame and resampled to its grid.

    The set is aligned by generalized Procrustes analysis (the model's
    ``scale`` setting); one similarity transform then maps the Procrustes
    mean onto ``model.template_mean_`` (the identity, up to rounding, for the
    model's own training set), and every face is resampled with the model's
    geometry image.

    Parameters
    ----------
    model : WaveletModel (fitted)
    training_set : TrainingSet on the model's template topology.

    Returns
    -------
    ndarray, shape (T, N, 3)
        Grid shapes in mm.
    """
    _check_model(model)
    n_t = model.template_mean_.shape[0]
    if training_set.n_vertices != n_t:
        raise ShapespaceError(
            f"training set has {training_set.n_vertices} vertices, the model's template {n_t}")
    gpa = generalized_procrustes(training_set.shapes, scale=bool(getattr(model, "scale", True)))
    sim = fit_similarity(gpa.mean, model.template_mean_, scale=bool(model.scale))
    faces = sim.apply(gpa.aligned.reshape(-1, 3)).reshape(gpa.aligned.shape)
    return model.resample(faces)


def _coefficients(model, grids) -> np.ndarray:
    """Wavelet coefficients (T, N, 3) of grid shapes (T, N, 3)."""
    return WaveletModel._grid_coefficients(model.geometry_image_, grids)


def _synthesize(model, coeffs) -> np.ndarray:
    """Inverse transform of (T, N, 3) coefficients in one call -> (T, N, 3)."""
    image = model.geometry_image_
    t = coeffs.shape[0]
    stacked = coeffs.transpose(1, 0, 2).reshape(image.rows, image.cols, 3 * t)
    return lifting.inverse(stacked, image.levels).reshape(image.n_grid, t, 3).transpose(1, 0, 2)


def _level_list(model) -> np.ndarray:
    return np.arange(model.geometry_image_.levels)


# --------------------------------------------------------------------------
# compactness and generalization per level
# --------------------------------------------------------------------------
def compactness_by_level(model, training_set, truncate: bool = False) -> Curve:
    """Fraction of the training variance explained by levels ``0 .. l``.

    ``C(l) = 1 - sum_i ||F_i - F_i^(l)||^2 / sum_i ||F_i - F_bar||^2`` with
    ``F_i`` the training faces on the grid (:func:`aligned_grids`), ``F_bar``
    their mean and ``F_i^(l) = reconstruct(project(F_i), max_level=l,
    truncate=truncate)``. The wavelet basis is not orthogonal, so this
    residual form (the coefficient of determination) is used rather than a
    sum of parameter variances; it is 1 at the finest level by construction.
    With ``truncate=True`` it can be negative at coarse levels (removing the
    mean details costs more than the variance it explains).

    Parameters
    ----------
    model : WaveletModel (fitted)
    training_set : TrainingSet, normally the model's own.
    truncate : bool
        Finer coefficients set to zero instead of to their means.

    Returns
    -------
    Curve
        ``d`` = levels 0 .. L-1, ``mean`` = C(l), ``std`` = zeros.
    """
    grids = aligned_grids(model, training_set)
    coeffs = _coefficients(model, grids)
    total = ((grids - grids.mean(axis=0)) ** 2).sum()
    lev = model.levels_of_coef_
    fill = np.zeros_like(model.coef_mean_) if truncate else model.coef_mean_
    comp = []
    for level in _level_list(model):
        above = (lev > level)[None, :, None]
        residual_coeffs = np.where(above, coeffs - fill[None], 0.0)
        residual = _synthesize(model, residual_coeffs)
        comp.append(1.0 - (residual ** 2).sum() / total)
    comp = np.asarray(comp)
    return Curve(_level_list(model), comp, np.zeros_like(comp))


def _loo_scatter_axes(dev, scatter, i):
    """Principal axes of the covariance of all coefficients but subject ``i``.

    ``dev`` (T, N, 3) are deviations from the full mean and ``scatter``
    (N, 3, 3) their full scatter ``sum_j dev_j dev_j^T``; removing subject
    i leaves the scatter ``scatter - (1 + 1/(T-1)) dev_i dev_i^T`` about the
    mean of the other T - 1 subjects (a rank-one downdate, O(N)).
    """
    t = dev.shape[0]
    d = dev[i]
    cov = (scatter - (1.0 + 1.0 / (t - 1)) * d[:, :, None] * d[:, None, :]) / (t - 2)
    return principal_axes(cov)


def generalization_by_level(model, training_set, truncate: bool = False) -> Curve:
    """Leave-one-out error of the wavelet model restricted to levels ``0 .. l``.

    For each subject i the per-coefficient means and 3 x 3 PCAs are
    re-learned on the other T - 1 faces (a rank-one downdate of the
    coefficient scatter, then one batched ``eigh``), face i is projected
    (``r^k = U^k^T (s_i^k - s_bar^k)``), reconstructed with the parameters
    of levels ``0 .. l`` only (finer coefficients: the other faces' means, or
    zero with ``truncate=True``) and compared with face i by the mean vertex
    distance on the grid. The Procrustes alignment and the geometry image
    are computed once on the full set (the model's own, built on the full
    mean) and reused for all folds: they carry pose and sampling, no shape
    statistics. At the finest level the error is 0 by construction.

    Parameters
    ----------
    model : WaveletModel (fitted on ``training_set``)
    training_set : TrainingSet with T >= 3 faces.
    truncate : bool
        Finer coefficients set to zero instead of to the means.

    Returns
    -------
    Curve
        ``d`` = levels 0 .. L-1; mean and std (mm) over the T subjects.
    """
    t = training_set.n_shapes
    if t < 3:
        raise ShapespaceError("generalization needs at least 3 training shapes")
    grids = aligned_grids(model, training_set)
    coeffs = _coefficients(model, grids)
    full_mean = coeffs.mean(axis=0)
    dev = coeffs - full_mean
    x = dev.transpose(1, 2, 0)
    scatter = x @ x.transpose(0, 2, 1)                     # (N, 3, 3)
    rebuilt = np.empty_like(coeffs)                         # s_bar_-i + U r_i, all levels
    means = np.empty_like(coeffs)                           # s_bar_-i
    for i in range(t):
        rot, _ = _loo_scatter_axes(dev, scatter, i)
        mean_i = full_mean - dev[i] / (t - 1)
        r = np.einsum("kji,kj->ki", rot, coeffs[i] - mean_i)
        rebuilt[i] = mean_i + np.einsum("kij,kj->ki", rot, r)
        means[i] = mean_i
    fill = np.zeros_like(means) if truncate else means
    lev = model.levels_of_coef_
    errors = np.empty((t, len(_level_list(model))))
    for level in _level_list(model):
        keep = (lev <= level)[None, :, None]
        recon = _synthesize(model, np.where(keep, rebuilt, fill))
        errors[:, level] = mean_vertex_distance(recon, grids)
    return Curve(_level_list(model), errors.mean(axis=0), errors.std(axis=0))


# --------------------------------------------------------------------------
# specificity
# --------------------------------------------------------------------------
def wavelet_specificity(model, training_set=None, reference_grids=None, n_samples: int = 1000,
                        seed: int = 0, candidates: int | None = 10, batch: int = 100) -> Curve:
    """Specificity of the full wavelet model (paper Sec. 5.2: 3.87 +/- 1.12 mm).

    Random shapes ``model.sample`` (every parameter ~ N(0, std^2)) are
    compared with the nearest training face on the grid by
    :func:`shapespace.evaluate.measures.specificity`, in batches of
    ``batch`` samples so that memory stays at ``batch x N x 3`` floats; the
    batch means and variances are pooled exactly.

    Parameters
    ----------
    model : WaveletModel (fitted)
    training_set : TrainingSet, optional
        Reference faces (aligned and resampled by :func:`aligned_grids`).
    reference_grids : ndarray (T, N, 3), optional
        Reference grid shapes, instead of ``training_set``.
    n_samples, seed, candidates :
        As in :func:`~shapespace.evaluate.measures.specificity`; batch b uses
        seed ``seed + b``.
    batch : int
        Samples per call.

    Returns
    -------
    Curve
        One point, ``d`` = 3N; mean and std of the distances (mm).
    """
    _check_model(model)
    if (training_set is None) == (reference_grids is None):
        raise ShapespaceError("give exactly one of training_set and reference_grids")
    ref = aligned_grids(model, training_set) if reference_grids is None else np.asarray(reference_grids, float)
    if ref.ndim != 3 or ref.shape[1:] != model.mean_.shape:
        raise ShapespaceError(f"reference grids must have shape (T, {model.n_vertices}, 3), got {ref.shape}")
    if n_samples < 1 or batch < 1:
        raise ShapespaceError(f"n_samples and batch must be >= 1, got {n_samples} and {batch}")
    sizes = [min(batch, n_samples - s) for s in range(0, n_samples, batch)]
    parts = [specificity(model, ref, n_samples=n, seed=seed + b, candidates=candidates, chunk=16)
             for b, n in enumerate(sizes)]
    w = np.asarray(sizes, dtype=np.float64) / n_samples
    m = np.array([p.mean[0] for p in parts])
    v = np.array([p.std[0] ** 2 for p in parts])
    mean = float((w * m).sum())
    std = float(np.sqrt((w * (v + (m - mean) ** 2)).sum()))
    return Curve(np.array([model.n_params]), np.array([mean]), np.array([std]))


# --------------------------------------------------------------------------
# variability per level (paper Fig. 3)
# --------------------------------------------------------------------------
def variability_by_level(model) -> np.ndarray:
    """Per-vertex rms displacement (mm) caused by each level's parameters at 1 sigma.

    With ``F = S (s_bar + U r)`` (S = D^-1, N x N) and independent
    ``r[3k + c] ~ N(0, std_kc^2)``, the displacement of grid point i by the
    coefficients K_l of level l is ``delta_i = sum_{k in K_l} S[i, k] U^k r^k``
    with covariance ``sum_k S[i, k]^2 U^k diag(std_k^2) U^k^T``. Its trace,
    the expected squared length, is ``sum_{k in K_l} S[i, k]^2 sum_c
    std_kc^2`` (U^k orthonormal), so the level's variability is

        V[l, i] = sqrt( sum_{k in K_l} S[i, k]^2 * sum_c std_kc^2 ).

    Levels are independent, so ``sqrt(sum_l V[l]^2)`` is the rms
    displacement of the whole model.

    Returns
    -------
    ndarray, shape (L, N)
        mm, one row per level 0 .. L-1.
    """
    _check_model(model)
    S2 = model.synthesis_matrix.power(2)                    # (N, N) sparse
    var_k = (model.std_.reshape(-1, 3) ** 2).sum(axis=1)   # (N,)
    levels = model.geometry_image_.levels
    weights = np.zeros((var_k.size, levels))
    weights[np.arange(var_k.size), model.levels_of_coef_] = var_k
    return np.sqrt(np.asarray(S2 @ weights).T)


def _visible_triangles(model, mask_holes) -> np.ndarray:
    faces = model.faces_
    if not mask_holes:
        return faces
    return faces[~model.geometry_image_.hole_mask[faces].any(axis=1)]


def figure_variability(model, path_png, ply_prefix=None, levels=None, mask_holes: bool = True) -> list:
    """Mean shape coloured by the variability of each level, like the paper's Fig. 3.

    Parameters
    ----------
    model : WaveletModel (fitted)
    path_png : str or Path
        PNG with one front-view panel (x, y) per level, each with its own
        colour bar in mm.
    ply_prefix : str or Path, optional
        Also write ``{ply_prefix}_level{l}.ply``: the grid mean with vertex
        colours (:func:`~shapespace.io.meshes.error_colors`, blue 0 to red at
        the level's maximum) and the values as per-vertex ``quality``.
    levels : sequence of int, optional
        Levels to show (default all).
    mask_holes : bool
        Leave out triangles in the filled eye / mouth holes.

    Returns
    -------
    list of str
        The files written (PNG first).
    """
    from ..io.figures import pyplot, save_figure
    from ..io.meshes import error_colors, write_ply
    from pathlib import Path

    var = variability_by_level(model)
    L = var.shape[0]
    levels = list(range(L)) if levels is None else [int(l) for l in levels]
    if not levels or min(levels) < 0 or max(levels) >= L:
        raise ShapespaceError(f"levels must be within 0..{L - 1}, got {levels}")
    tri = _visible_triangles(model, mask_holes)
    mean = model.mean_
    plt = pyplot()
    ncol = min(3, len(levels))
    nrow = -(-len(levels) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.6 * ncol, 4.2 * nrow), squeeze=False)
    for ax, level in zip(axes.ravel(), levels):
        # draw back to front so the nose is not hidden behind the cheeks
        order = np.argsort(mean[tri].mean(axis=1)[:, 2])
        pc = ax.tripcolor(mean[:, 0], mean[:, 1], tri[order], var[level], shading="gouraud", cmap="jet")
        fig.colorbar(pc, ax=ax, shrink=0.8, label="mm")
        ax.set_title(f"level {level}: max {var[level].max():.2f} mm")
        ax.set_aspect("equal")
        ax.axis("off")
    for ax in axes.ravel()[len(levels):]:
        ax.axis("off")
    fig.suptitle("wavelet model: variability per level (1 sigma, rms)")
    fig.tight_layout()
    save_figure(fig, path_png)
    written = [str(path_png)]
    if ply_prefix is not None:
        for level in levels:
            path = Path(f"{ply_prefix}_level{level}.ply")
            write_ply(path, mean, tri, colors=error_colors(var[level]), quality=var[level])
            written.append(str(path))
    return written
