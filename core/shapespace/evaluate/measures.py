"""Model statistics (paper Sec. 3.1): compactness, generalization, specificity.

Distances between two faces are the mean Euclidean distance of their
corresponding vertices (mm).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..align.procrustes import generalized_procrustes
from ..errors import ShapespaceError


@dataclass
class Curve:
    """A measure as a function of the number of components d.

    Attributes
    ----------
    d : ndarray (k,) int
    mean : ndarray (k,)
        Mean over subjects / samples (mm, or a fraction for compactness).
    std : ndarray (k,)
    """

    d: np.ndarray
    mean: np.ndarray
    std: np.ndarray

    def at(self, d: int):
        """(mean, std) at ``d`` components."""
        i = int(np.flatnonzero(self.d == d)[0]) if np.any(self.d == d) else None
        if i is None:
            raise ShapespaceError(f"measure not evaluated at d={d}")
        return float(self.mean[i]), float(self.std[i])

    def to_dict(self) -> dict:
        return {"d": self.d.tolist(), "mean": self.mean.tolist(), "std": self.std.tolist()}


def mean_vertex_distance(a, b) -> np.ndarray:
    """Mean distance between corresponding vertices; broadcasts (..., n, 3) -> (...)."""
    return np.sqrt(((np.asarray(a) - np.asarray(b)) ** 2).sum(axis=-1)).mean(axis=-1)


def compactness(model) -> Curve:
    """C(d) = sum_{i<=d} lambda_i / sum_{i<=T-1} lambda_i (Eq. 5), d = 1..T-1."""
    c = model.compactness()
    d = np.arange(1, len(c) + 1)
    return Curve(d, c, np.zeros_like(c))


def generalization(training_set, ds=None, scale: bool = True) -> Curve:
    """Leave-one-out generalization error of the global PCA model.

    The training set is Procrustes-aligned once (GPA removes pose and scale
    only, no shape information). For each subject the PCA is re-learned on
    the other T-1 aligned shapes (through their Gram matrix: a (T-1)^2
    eigenproblem instead of an SVD of the data), the excluded subject is
    projected with d components and the mean vertex distance to its
    reconstruction is measured (mm).

    Parameters
    ----------
    training_set : TrainingSet with T shapes.
    ds : sequence of int, optional
        Component counts to evaluate (default 1..T-2).
    scale : bool
        Remove uniform scale in the alignment.

    Returns
    -------
    Curve
        Mean and std over the T subjects for each d.
    """
    t = training_set.n_shapes
    if t < 3:
        raise ShapespaceError("generalization needs at least 3 training shapes")
    ds = np.arange(1, t - 1) if ds is None else np.asarray(sorted(set(int(x) for x in ds)))
    if ds.min() < 1 or ds.max() > t - 2:
        raise ShapespaceError(f"d must be within 1..{t - 2} for leave-one-out on {t} shapes")
    aligned = generalized_procrustes(training_set.shapes, scale=scale).aligned
    x = aligned.reshape(t, -1)
    gram = x @ x.T
    dmax = int(ds.max())
    errors = np.empty((t, len(ds)))
    for i in range(t):
        keep = np.delete(np.arange(t), i)
        m = t - 1
        h = np.eye(m) - 1.0 / m                       # centring matrix
        g = gram[np.ix_(keep, keep)]
        gc = h @ g @ h                                # Gram of the centred rest
        evals, evecs = np.linalg.eigh(gc)
        order = np.argsort(evals)[::-1][:dmax]
        evals, evecs = evals[order], evecs[:, order]
        mean = x[keep].mean(axis=0)
        centred = x[keep] - mean
        vt = (evecs.T @ centred) / np.sqrt(np.maximum(evals, 1e-300))[:, None]   # (dmax, 3n)
        target = x[i] - mean
        coef = vt @ target
        partial = np.cumsum(coef[:, None] * vt, axis=0)[ds - 1]
        residual = (target[None] - partial).reshape(len(ds), -1, 3)
        errors[i] = np.sqrt((residual ** 2).sum(axis=-1)).mean(axis=-1)
    return Curve(ds, errors.mean(axis=0), errors.std(axis=0))


def specificity(model, reference_shapes, ds=None, n_samples: int = 1000,
                seed: int = 0, candidates: int | None = 10, chunk: int = 256) -> Curve:
    """Specificity: distance of random model samples to the nearest training face.

    Parameters
    ----------
    model : ShapeModel
        A PCA model (``ds`` selects the leading components) or any model with
        ``sample`` (``ds`` ignored: one value at the model's full size).
    reference_shapes : ndarray (T, n, 3)
        Training faces in the model's frame (e.g. the Procrustes-aligned set).
    ds : sequence of int, optional
        Component counts (default: 1, 2, 5, 10, 20, 30, ... up to d).
    n_samples : int
        Random samples per d (the paper uses 10,000).
    candidates : int or None
        The nearest training face is searched among the ``candidates``
        nearest by root-mean-square distance (fast, via dot products), then
        decided by the exact mean vertex distance; None searches all faces
        exactly (slow: T x n distances per sample).
    """
    ref = np.asarray(reference_shapes, dtype=np.float64)
    rng = np.random.default_rng(seed)
    if hasattr(model, "components_"):
        d_all = model.n_params
        if ds is None:
            ds = [d for d in (1, 2, 3, 5, 10, 15, 20, 30, 40, 50, 60, 70, 80, 90, 99) if d <= d_all]
        ds = np.asarray(ds, dtype=int)
        if ds.min() < 1 or ds.max() > d_all:
            raise ShapespaceError(f"d must be within 1..{d_all}")
        means, stds = [], []
        for d in ds:
            params = rng.standard_normal((n_samples, d)) * model.std_[:d]
            samples = model.mean_[None] + np.tensordot(params, model.components_[:d], axes=(1, 0))
            dist = _nearest_distances(samples, ref, chunk, candidates)
            means.append(dist.mean())
            stds.append(dist.std())
        return Curve(ds, np.array(means), np.array(stds))
    samples = np.stack([model.sample(rng) for _ in range(n_samples)])
    dist = _nearest_distances(samples, ref, chunk, candidates)
    return Curve(np.array([model.n_params]), np.array([dist.mean()]), np.array([dist.std()]))


def _nearest_distances(samples, ref, chunk, candidates=None):
    """For each sample (N, n, 3): min over ref (T, n, 3) of the mean vertex distance."""
    out = np.empty(len(samples))
    flat_ref = ref.reshape(len(ref), -1)
    ref_sq = (flat_ref ** 2).sum(axis=1)
    for start in range(0, len(samples), chunk):
        block = samples[start:start + chunk]
        if candidates is None or candidates >= len(ref):
            d = np.sqrt(((block[:, None] - ref[None]) ** 2).sum(axis=-1)).mean(axis=-1)
            out[start:start + chunk] = d.min(axis=1)
            continue
        flat = block.reshape(len(block), -1)
        sq = (flat ** 2).sum(axis=1)[:, None] + ref_sq[None] - 2.0 * flat @ flat_ref.T
        cand = np.argpartition(sq, candidates - 1, axis=1)[:, :candidates]    # (b, k)
        diff = block[:, None] - ref[cand]                                      # (b, k, n, 3)
        d = np.sqrt((diff ** 2).sum(axis=-1)).mean(axis=-1)
        out[start:start + chunk] = d.min(axis=1)
    return out


def figure_model_statistics(comp: Curve, gen: Curve, spec: Curve, path, title="") -> None:
    """Write a PNG like the paper's Figure 8 (compactness, generalization, specificity)."""
    from ..io.figures import save_figure, pyplot
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    axes[0].plot(comp.d, 100 * comp.mean, "-", color="C0")
    axes[0].set(xlabel="number of components d", ylabel="variability explained (%)", title="Compactness")
    for ax, c, name in ((axes[1], gen, "Generalization"), (axes[2], spec, "Specificity")):
        ax.errorbar(c.d, c.mean, yerr=c.std, fmt="o-", ms=3, capsize=2)
        ax.set(xlabel="number of components d", ylabel="mean vertex distance (mm)", title=name)
    for ax in axes:
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path)
