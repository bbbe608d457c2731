"""Fitting the local wavelet-PCA model by coarse-to-fine sampling (paper Sec. 4.4).

Level by level, for every coefficient k and each component c of its
parameter vector r^k, values are sampled uniformly in ``[-box*sigma, +box*sigma]``
and the one of least energy is kept. A coefficient's basis function moves
only the vertices in its support (a column of the synthesis matrix D^-1),
so only the change of energy there is evaluated.

Two samplers:

* :func:`fit_local` (fast): coefficients of one level whose supports are
  disjoint are processed together, vectorised. Each sampled value is scored
  with a local model of the energy around the current nearest neighbours:
  the squared distance of a moved vertex to its current nearest scan point
  (point-to-point; ``tangential < 1`` down-weights sliding along the scan),
  truncated at tau^2 as in Eq. 12. No nearest-neighbour query is made per
  sample: a vertex's squared distance is a quadratic in the sampled step, so
  vertices never truncated over the sampled range add three numbers to their
  coefficient's quadratic, vertices truncated for every sample are constant
  and skipped, and only the rest are evaluated sample by sample. The
  nearest neighbours (and scan normals) of the vertices that moved more than
  ``refresh_mm`` since their last query are recomputed exactly (KD-tree)
  after every batch, the coarsest levels are swept four times with
  refreshed neighbours, and coefficients whose supports span thousands of
  grid points are scored on a regular sub-grid of a few hundred of them
  (every vertex still moves). Energies reported per level and at the end
  are exact.
* :func:`fit_local_reference` (straightforward): coefficients one at a time,
  every sampled value scored with exact KD-tree nearest neighbours of its
  support. Slow; kept as the reference the fast sampler must match.
"""
from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp


# ----------------------------------------------------------------- batches
def disjoint_batches(synthesis_csc: sp.csc_matrix, columns: np.ndarray) -> list:
    """Split ``columns`` into batches whose supports (non-zero rows) are pairwise disjoint.

    Greedy graph colouring of the support-overlap graph.

    Returns
    -------
    list of ndarray
        Column indices of each batch.
    """
    pattern = synthesis_csc[:, columns].copy()
    pattern.data[:] = 1.0
    overlap = (pattern.T @ pattern).tocsr()
    n = len(columns)
    colour = [-1] * n
    indptr, indices = overlap.indptr.tolist(), overlap.indices.tolist()
    for i in range(n):
        used = 0                                   # bit c set: colour c taken by a neighbour
        for j in indices[indptr[i]:indptr[i + 1]]:
            cj = colour[j]
            if cj >= 0:
                used |= 1 << cj
        colour[i] = (~used & (used + 1)).bit_length() - 1     # lowest free colour
    colour = np.asarray(colour, dtype=np.int64)
    return [columns[colour == c] for c in range(int(colour.max()) + 1)] if n else []


def synthesis_csc(model) -> sp.csc_matrix:
    """The model's synthesis matrix D^-1 (N, N) in CSC form (cached on the model)."""
    cache = model.__dict__.setdefault("_batch_cache", {})
    if "csc" not in cache:
        s = model.synthesis_matrix
        s = s() if callable(s) else s
        cache["csc"] = sp.csc_matrix(s)
    return cache["csc"]


def coefficient_batches(model, level: int, csc=None) -> list:
    """Disjoint-support batches of the level-``level`` coefficients (cached on the model)."""
    cache = model.__dict__.setdefault("_batch_cache", {})
    if level not in cache:
        csc = synthesis_csc(model) if csc is None else csc
        cols = np.flatnonzero(model.levels_of_coef_ == level)
        cache[level] = disjoint_batches(csc, cols)
    return cache[level]


def _gather(csc: sp.csc_matrix, cols: np.ndarray):
    """Rows, weights and owner (position in ``cols``) of the supports of ``cols``."""
    starts, ends = csc.indptr[cols], csc.indptr[cols + 1]
    counts = ends - starts
    idx = np.repeat(starts - np.cumsum(np.r_[0, counts[:-1]]), counts) + np.arange(counts.sum())
    owner = np.repeat(np.arange(len(cols)), counts)
    return csc.indices[idx], csc.data[idx], owner, counts


def sample_values(std_kc: np.ndarray, box: float, samples: int) -> np.ndarray:
    """Uniform samples (B, samples) in ``[-box*std, box*std]`` per coefficient component."""
    t = np.linspace(-1.0, 1.0, samples)
    return box * std_kc[:, None] * t[None, :]


# ------------------------------------------------------------- the state
class _State:
    """Current parameters, shape, nearest neighbours of the fit."""

    def __init__(self, model, target, tau, weights, init):
        self.model = model
        self.target = target
        self.tau2 = tau * tau
        n = model.n_vertices
        self.r = np.zeros((n, 3)) if init is None else np.asarray(init, float).reshape(n, 3).copy()
        self.shape = model.reconstruct(self.r.ravel())
        self.w = np.ones(n) if weights is None else np.asarray(weights, float)
        self.offset = np.empty((n, 3))
        self.normal = np.empty((n, 3))
        self.anchor = np.empty((n, 3))          # where each vertex was at its last refresh
        self.refresh(np.arange(n))

    def refresh(self, rows):
        """Exact nearest neighbours (and their normals) of the vertices ``rows``.

        Vertices with no scan point within 2 tau get a stand-in offset of
        length 2 tau (fully truncated for any move below tau) until a later
        refresh finds them closer.
        """
        far = 2.0 * np.sqrt(self.tau2)
        self.anchor[rows] = self.shape[rows]
        _, idx = self.target.nearest(self.shape[rows], bound=far)
        found = idx < len(self.target.points)
        hit = rows[found]
        self.offset[hit] = self.shape[hit] - self.target.points[idx[found]]
        self.normal[hit] = self.target.normals[idx[found]]
        miss = rows[~found]
        self.offset[miss] = (0.0, 0.0, far)
        self.normal[miss] = (0.0, 0.0, 1.0)

    def refresh_moved(self, rows, min_move: float):
        """Refresh the vertices among ``rows`` that moved more than ``min_move`` (mm) since their last refresh.

        A vertex that moved by ``delta`` is at most ``delta`` from where its
        neighbour was found; its offset to that scan point stays exact (the
        local energy model measures to it), only a closer point may have
        appeared. Refreshing after small moves buys little: fine levels move
        vertices by hundredths of a millimetre.
        """
        if min_move <= 0:
            self.refresh(rows)
            return
        d = self.shape[rows] - self.anchor[rows]
        moved = rows[np.einsum("ij,ij->i", d, d) > min_move * min_move]
        if len(moved):
            self.refresh(moved)

    def exact_energy(self) -> float:
        return self.target.energy(self.shape, np.sqrt(self.tau2), self.w)


# ------------------------------------------------------------ fast sampler
def fit_local(model, target, tau: float = 10.0, box: float = 1.0, samples: int = 50,
              max_level=None, weights=None, init=None, progress=None, sweeps: int = 4,
              coarse_levels: int = 3, tangential: float = 1.0, refresh_mm: float = 0.05,
              support_points: int = 200):
    """Coarse-to-fine sampling of the wavelet model's parameters (fast sampler).

    Parameters
    ----------
    model : WaveletModel
    target : ScanTarget
        The scan in the model's frame (with normals).
    tau : float
        Truncation distance, mm.
    box : float
        Hyper-box prior: samples within ``+/- box * sigma``.
    samples : int
        Values sampled per coefficient component (the authors use 50).
    max_level : int, optional
        Finest level fitted (default: all). Coarser-than-finest trades detail
        for time (Fig. 7); coefficients above it keep their mean.
    weights : ndarray (n,), optional
        Per-vertex weights of the energy (0 excludes a vertex).
    init : ndarray (3n,), optional
        Starting parameters (default the mean, r = 0).
    progress : callable(done, total, level, top_level), optional
        Called after every batch: batches done of all levels' total, the
        level being fitted and the finest level fitted.
    sweeps : int
        Sweeps over each of the ``coarse_levels`` coarsest levels (their
        large moves change the nearest neighbours most; further sweeps with
        refreshed neighbours lower the energy markedly at little cost).
        Finer levels get one sweep.
    coarse_levels : int
        How many of the coarsest levels get ``sweeps`` sweeps.
    tangential : float
        Weight of the tangential part of a move in the local energy model:
        1 = point-to-point to the current nearest neighbour (default; it also
        sees vertices sliding off the scan's border), 0 = point-to-plane.
    refresh_mm : float
        After a batch, nearest neighbours are recomputed only for vertices
        that moved more than this (mm, model frame) since their last
        refresh; 0 refreshes every moved vertex (slower, same result to
        within the sampling).
    support_points : int
        Coarse coefficients are scored on a regular sub-grid of their
        support (every 2nd or 4th grid point in both directions) with at
        least this many points on average: the energy of a basis function
        spanning thousands of grid points is estimated as well from a few
        hundred, at a fraction of the cost. Every vertex still moves; all
        are refreshed and scored from the first level whose supports are
        small. 0 scores every point.

    Returns
    -------
    params : ndarray (3n,)
    info : dict
        ``energy`` (exact, mm^2), ``energy_per_level``, ``batches``,
        ``sampled_values`` (coefficient components x samples),
        ``nn_queries``, ``seconds_per_level``.
    """
    st = _State(model, target, tau, weights, init)
    st.tangential = float(tangential)
    csc = synthesis_csc(model)
    levels = model.levels_of_coef_
    top = int(levels.max()) if max_level is None else min(int(max_level), int(levels.max()))
    rot = model.rotations_
    std = model.std_.reshape(-1, 3)
    q0 = target.n_queries
    info = {"energy_per_level": [], "seconds_per_level": [], "batches": 0, "sampled_values": 0}
    plan = [(lv, coefficient_batches(model, lv, csc) * (int(sweeps) if lv < coarse_levels else 1))
            for lv in range(top + 1)]
    total = sum(len(b) for _, b in plan)
    done = 0
    fresh = np.ones(model.n_vertices, bool)        # vertices whose neighbours are up to date
    for lv, batches in plan:
        t0 = time.perf_counter()
        active = _scored_vertices(model, csc, lv, support_points)
        need = ~fresh if active is None else active & ~fresh
        if need.any():
            st.refresh(np.flatnonzero(need))
            fresh |= need
        if active is not None:
            fresh &= active                        # the others move unscored: stale after this level
        for cols in batches:
            _sample_batch(st, csc, cols, rot, std, box, samples, active, refresh_mm)
            info["batches"] += 1
            info["sampled_values"] += 3 * len(cols) * samples
            done += 1
            if progress is not None:
                progress(done, total, lv, top)
        info["seconds_per_level"].append(time.perf_counter() - t0)
        info["energy_per_level"].append(st.exact_energy())
    info["energy"] = info["energy_per_level"][-1] if info["energy_per_level"] else st.exact_energy()
    info["nn_queries"] = target.n_queries - q0
    return st.r.ravel().copy(), info


def _scored_vertices(model, csc, level, support_points):
    """Regular sub-grid (bool mask over the grid's vertices) on which level ``level`` is scored, or None for all.

    The stride (1, 2, 4, ...) is the largest that keeps ``support_points``
    grid points per coefficient support on average.
    """
    if not support_points:
        return None
    cache = model.__dict__.setdefault("_batch_cache", {})
    key = ("scored", level, int(support_points))
    if key not in cache:
        cols = np.flatnonzero(model.levels_of_coef_ == level)
        mean_support = float(np.mean(np.diff(csc.indptr)[cols])) if len(cols) else 0.0
        stride = 1
        while mean_support / (2 * stride) ** 2 >= support_points:
            stride *= 2
        mask = None
        if stride > 1:
            rows, cols_ = model.grid_shape
            i, j = np.divmod(np.arange(rows * cols_), cols_)
            mask = (i % stride == 0) & (j % stride == 0)
        cache[key] = mask
    return cache[key]


def _sample_batch(st, csc, cols, rot, std, box, samples, active=None, refresh_mm=0.0):
    all_rows, all_wts, all_owner, _ = _gather(csc, cols)
    if active is not None:                       # score on the sub-grid, move every vertex
        keep = active[all_rows]
        rows, wts, owner = all_rows[keep], all_wts[keep], all_owner[keep]
    else:
        rows, wts, owner = all_rows, all_wts, all_owner
    nb = len(cols)
    ar = np.arange(nb)
    vw = st.w[rows]
    normal = st.normal[rows]
    offset = st.offset[rows].copy()
    lam = st.tangential
    for c in range(3):
        a = wts[:, None] * rot[cols, :, c][owner]                # (P, 3) move per unit parameter
        current = st.r[cols, c]
        cand = np.concatenate([sample_values(std[cols, c], box, samples), current[:, None]], axis=1)
        delta = cand - current[:, None]                          # (B, s+1)
        # local quadratic model of each vertex's squared distance (see module doc)
        an = (a * normal).sum(axis=1)
        en = (offset * normal).sum(axis=1)
        lin = an * en + lam * ((a * offset).sum(axis=1) - an * en)
        quad = an * an + lam * ((a * a).sum(axis=1) - an * an)
        e2 = (offset ** 2).sum(axis=1)
        lo, hi = delta.min(axis=1)[owner], delta.max(axis=1)[owner]
        q_lo = e2 + 2.0 * lo * lin + lo * lo * quad
        q_hi = e2 + 2.0 * hi * lin + hi * hi * quad
        free = np.maximum(q_lo, q_hi) <= st.tau2                 # never truncated in the range
        # smallest q over the range (a convex quadratic: at its vertex or an end)
        t_star = np.clip(-lin / np.where(quad > 0, quad, 1.0), lo, hi)
        q_min = np.minimum(np.minimum(q_lo, q_hi), e2 + 2.0 * t_star * lin + t_star * t_star * quad)
        wf = vw * free
        s0 = np.bincount(owner, wf * e2, minlength=nb)
        s1 = np.bincount(owner, wf * lin, minlength=nb)
        s2 = np.bincount(owner, wf * quad, minlength=nb)
        per_coef = s0[:, None] + 2.0 * delta * s1[:, None] + delta * delta * s2[:, None]
        # vertices truncated for every sample add the same tau^2 to each: left out
        clipped = np.flatnonzero(~free & (q_min < st.tau2) & (vw > 0))
        if len(clipped):
            o = owner[clipped]
            dp = delta[o]
            q = e2[clipped, None] + dp * (2.0 * lin[clipped])[:, None] + dp * dp * quad[clipped, None]
            np.add.at(per_coef, o, np.minimum(q, st.tau2) * vw[clipped, None])
        choice = np.argmin(per_coef, axis=1)
        step = delta[ar, choice]
        st.r[cols, c] = cand[ar, choice]
        offset += a * step[owner][:, None]
        st.shape[all_rows] += (all_wts * step[all_owner])[:, None] * rot[cols, :, c][all_owner]
    st.offset[rows] = offset
    st.refresh_moved(rows, refresh_mm)


# ------------------------------------------------------- reference sampler
def fit_local_reference(model, target, tau: float = 10.0, box: float = 1.0, samples: int = 50,
                        max_level=None, weights=None, init=None):
    """Straightforward sequential sampler with exact nearest neighbours (slow reference).

    Same parameters and returns as :func:`fit_local`.
    """
    st = _State(model, target, tau, weights, init)
    csc = synthesis_csc(model)
    levels = model.levels_of_coef_
    top = int(levels.max()) if max_level is None else min(int(max_level), int(levels.max()))
    rot, std = model.rotations_, model.std_.reshape(-1, 3)
    q0 = target.n_queries
    energies = []
    for lv in range(top + 1):
        # same visiting order as the fast sampler's batches (any fixed order is
        # a valid sequential sampler; sharing it isolates the fast one's approximations)
        for k in np.concatenate(coefficient_batches(model, lv, csc)):
            rows = csc.indices[csc.indptr[k]:csc.indptr[k + 1]]
            wts = csc.data[csc.indptr[k]:csc.indptr[k + 1]]
            for c in range(3):
                a = wts[:, None] * rot[k, :, c]
                cand = np.r_[sample_values(std[k:k + 1, c], box, samples)[0], st.r[k, c]]
                delta = cand - st.r[k, c]
                pts = st.shape[rows][None] + delta[:, None, None] * a[None]      # (s+1, P, 3)
                d2, _ = target.nearest(pts.reshape(-1, 3), bound=np.sqrt(st.tau2))
                cost = (np.minimum(d2, st.tau2).reshape(len(cand), -1) * st.w[rows]).sum(axis=1)
                best = int(np.argmin(cost))
                st.r[k, c] = cand[best]
                st.shape[rows] += delta[best] * a
        energies.append(st.exact_energy())
    return st.r.ravel().copy(), {"energy": energies[-1], "energy_per_level": energies,
                                 "nn_queries": target.n_queries - q0}
