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
  sample: a vertex's squared distance is a quadratic in the sampled step.
  The coefficients' rotations are orthonormal, so for a vertex that stays
  within tau over the whole sampled range the three components decouple
  and it enters only through two per-coefficient sums; the few vertices
  near tau are scored one by one (truncated for every sample: a constant,
  skipped). The nearest neighbours of the vertices that moved more than
  ``refresh_mm`` since their last query are recomputed exactly (KD-tree)
  after every batch, the coarsest levels are swept four times with
  refreshed neighbours, and coefficients whose supports span thousands of
  grid points are scored on a regular sub-grid of a few hundred of them
  (the other vertices follow by one reconstruction at the end of the
  level). Energies reported per level and at the end are exact.
* :func:`fit_local_reference` (straightforward): coefficients one at a time,
  every sampled value scored with exact KD-tree nearest neighbours of its
  support. Slow; kept as the reference the fast sampler must match.
"""
from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from ..errors import ShapespaceError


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


#: default weight of the tangential part of the local energy model (see :func:`fit_local`)
TANGENTIAL = 0.1
#: with ``plane_cos > 0`` the plane is trusted (``tangential``) only where |cos| of the scan and fit
#: normals is at least ``plane_cos`` (0: everywhere, the default; see :func:`fit_local`)
PLANE_COS = 0.0
#: ... and the vertex is within this distance (mm, model frame) of its nearest scan point, at least
PLANE_MM = 2.0
#: ... or within this many point spacings of the scan
PLANE_SPACINGS = 1.5


# ------------------------------------------------------------- the state
class _State:
    """Current parameters, shape, nearest neighbours of the fit."""

    def __init__(self, model, target, tau, weights, init, tangential=1.0, plane_cos=PLANE_COS,
                 plane_mm=np.inf, offset=None):
        self.model = model
        self.tangential = float(tangential)
        self.use_normals = self.tangential != 1.0      # point-to-point needs no scan normals
        self.plane_cos = float(plane_cos)
        self.plane_mm2 = float(plane_mm) ** 2
        self.target = target
        self.tau2 = tau * tau
        n = model.n_vertices
        self.r = np.zeros((n, 3)) if init is None else np.asarray(init, float).reshape(n, 3).copy()
        self.offset_shape = None if offset is None else np.asarray(offset, dtype=np.float64).reshape(n, 3)
        self.shape = self.reconstruct()
        self.w = np.ones(n) if weights is None else np.asarray(weights, float)
        self.offset = np.empty((n, 3))
        self.normal = np.empty((n, 3)) if self.use_normals else None
        # per vertex: the weight of the tangential part (``tangential`` where the plane is reliable,
        # 1 elsewhere), and the scan normal scaled by sqrt(1 - lam) (zero where point-to-point)
        self.lam = np.ones(n)
        self.model_normal = None
        self.anchor = np.empty((n, 3))          # where each vertex was at its last refresh
        self.start_weight, self.start_shape = 0.0, None     # the pull to the start (fit_local's anchor)
        self.update_model_normals()
        self.refresh(np.arange(n))

    def reconstruct(self) -> np.ndarray:
        """The shape (n, 3) of the current parameters, with the fixed offset (an expression) when there is one."""
        shape = self.model.reconstruct(self.r.ravel())
        return shape if self.offset_shape is None else shape + self.offset_shape

    def update_model_normals(self):
        """Unit normals (n, 3) of the current fit (the grid's triangles), for the plane's reliability test."""
        if not self.use_normals or self.plane_cos <= 0:
            return
        from ..geometry.surface import vertex_normals
        faces = self.model.geometry_image_.grid_faces() if hasattr(self.model, "geometry_image_") else None
        if faces is None:
            return
        self.model_normal = vertex_normals(self.shape, faces)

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
        miss = rows[~found]
        self.offset[miss] = (0.0, 0.0, far)
        if self.use_normals:
            nrm = self.target.normals_at(idx[found])
            lam = np.full(len(hit), self.tangential)
            if self.model_normal is not None:
                # the plane is trusted where the scan's normal agrees with the fit's and the
                # vertex is close to the scan point; elsewhere (an occluder's edge, noisy normals of
                # a cloud, the wrong surface) the distance is point-to-point, as in Eq. 12
                cos = np.abs(np.einsum("ij,ij->i", nrm, self.model_normal[hit]))
                o = self.offset[hit]
                close = np.einsum("ij,ij->i", o, o) <= self.plane_mm2
                lam[~((cos >= self.plane_cos) & close)] = 1.0
            self.lam[hit] = lam
            self.normal[hit] = nrm * np.sqrt(1.0 - lam)[:, None]
            self.lam[miss] = 1.0
            self.normal[miss] = 0.0

    def refresh_moved(self, rows, min_move: float, positions=None):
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
        d = (self.shape[rows] if positions is None else positions) - self.anchor[rows]
        moved = rows[np.einsum("ij,ij->i", d, d) > min_move * min_move]
        if len(moved):
            self.refresh(moved)

    def exact_energy(self) -> float:
        return self.target.energy(self.shape, np.sqrt(self.tau2), self.w)


# ------------------------------------------------------------ fast sampler
#: sweeps over each of the coarsest levels (``fit_local``'s ``sweeps``) by default
COARSE_SWEEPS = 4


def fit_local(model, target, tau: float, box: float, samples: int, max_level=None, weights=None, init=None,
              progress=None, sweeps: int = COARSE_SWEEPS, coarse_levels: int = 3, tangential: float = TANGENTIAL,
              refresh_mm: float = 0.2, support_points: int = 200, plane_cos: float = PLANE_COS, plane_mm=None,
              anchor: float = 0.0, offset=None):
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
        Weight of the tangential part of a move in the local energy model.
        The default 0.1 measures mostly to the scan's local surface
        (point-to-plane, with normals from the scan's triangles or estimated
        from the cloud), so a vertex between two points of a sparse cloud
        can reach the surface; the small tangential part keeps vertices from
        sliding off the scan's border. 1 = point-to-point to the current
        nearest neighbour, the model of Eq. 12 itself. Either way the
        energies reported are Eq. 12's (point-to-point, truncated at tau).
        A cloud's normals come from a neighbourhood that grows with its
        noise (:meth:`~shapespace.fitting.energy.ScanTarget.normal_neighbours`).
    plane_cos : float
        With ``plane_cos > 0`` the plane is used only where the scan normal
        at the vertex's nearest point agrees with the fit's normal
        (``|cos| >= plane_cos``; the fit's normals are taken at the start of
        every level) and the vertex is within ``plane_mm`` of that point,
        point-to-point elsewhere. Off by default: it drags the vertices of
        an occluded region towards the edge of the data.
    plane_mm : float, optional
        See ``tangential`` (mm, model frame); default ``PLANE_SPACINGS``
        times the scan's point spacing (:meth:`ScanTarget.spacing`), at
        least ``PLANE_MM``: a tangent plane is trusted about as far as the
        next scan point, not across a hole or an occluded region.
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
    anchor : float
        Weight ``mu`` of a pull ``mu |x_i - x0_i|^2`` of every grid point
        towards where it starts (``init``'s shape ``x0``), added to the
        local energy model (whose data rows weigh 1 along the scan normal
        and ``tangential`` along the scan): with ``init`` a global model's
        fit (``fit(start="global")``), the scan moves the
        surface along its normal and the start keeps it from sliding along
        itself, where the data's planes say nothing. 0 (the default): no
        pull, the paper's sampler. The reported energies stay Eq. 12's.
    offset : ndarray (n, 3), optional
        A fixed displacement of every grid point, model frame (mm), added to
        the model's shape throughout: the fitted expression
        (:mod:`shapespace.fitting.expression`); the parameters stay the
        neutral identity's.

    Returns
    -------
    params : ndarray (3n,)
    info : dict
        ``energy`` (exact, mm^2), ``energy_per_level``, ``batches``,
        ``sampled_values`` (coefficient components x samples),
        ``nn_queries``, ``seconds_per_level``.
    """
    if plane_mm is None:
        plane_mm = max(PLANE_MM, PLANE_SPACINGS * target.spacing()) if plane_cos > 0 else np.inf
    st = _State(model, target, tau, weights, init, tangential, plane_cos, plane_mm, offset)
    if not anchor >= 0:
        raise ShapespaceError(f"anchor must be >= 0, got {anchor}")
    st.start_weight = float(anchor)
    st.start_shape = st.shape.copy() if anchor > 0 else None
    csc = synthesis_csc(model)
    levels = model.levels_of_coef_
    top = int(levels.max()) if max_level is None else min(int(max_level), int(levels.max()))
    q0 = target.n_queries
    info = {"energy_per_level": [], "seconds_per_level": [], "batches": 0, "sampled_values": 0}
    plan = [(lv, coefficient_batches(model, lv, csc) * (int(sweeps) if lv < coarse_levels else 1))
            for lv in range(top + 1)]
    _sample_levels(st, csc, plan, top, box, samples, refresh_mm, support_points, progress, info)
    info["energy"] = info["energy_per_level"][-1] if info["energy_per_level"] else st.exact_energy()
    info["nn_queries"] = target.n_queries - q0
    return st.r.ravel().copy(), info


def _sample_levels(st, csc, plan, top, box, samples, refresh_mm, support_points, progress, info) -> None:
    """Sample the batches of ``plan`` (level, batches), level by level, in place; ``info`` gets the counts.

    Before each level the vertices it scores get fresh nearest neighbours
    where theirs are stale; after it, the vertices left unscored (a coarse
    level's sub-grid) follow their coefficients.
    """
    model = st.model
    rot = model.rotations_
    std = model.std_.reshape(-1, 3)
    total = sum(len(b) for _, b in plan)
    done = 0
    fresh = np.ones(model.n_vertices, bool)        # vertices whose neighbours are up to date
    for lv, batches in plan:
        t0 = time.perf_counter()
        if lv:
            st.update_model_normals()
        active = _scored_vertices(model, csc, lv, support_points)
        need = ~fresh if active is None else active & ~fresh
        if need.any():
            st.refresh(np.flatnonzero(need))
            fresh |= need
        if active is not None:
            fresh &= active                        # the others move unscored: stale after this level
        supports = _batch_supports(model, csc, lv, active, support_points)
        for i, cols in enumerate(batches):
            _sample_batch(st, cols, supports[i % len(supports)], rot, std, box, samples, refresh_mm)
            info["batches"] += 1
            info["sampled_values"] += 3 * len(cols) * samples
            done += 1
            if progress is not None:
                progress(done, total, lv, top)
        if active is not None:                     # the unscored vertices follow their coefficients
            st.shape = st.reconstruct()
        info["seconds_per_level"].append(time.perf_counter() - t0)
        info["energy_per_level"].append(st.exact_energy())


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


def _batch_supports(model, csc, level, active, support_points):
    """Per batch of ``level``: the scored rows, their weights and owners (cached on the model).

    Returns a list of ``(rows, weights, owner)``; with a sub-grid ``active``
    only its rows are kept (the others are moved by a reconstruction at the
    end of the level).
    """
    cache = model.__dict__.setdefault("_batch_cache", {})
    key = ("supports", level, int(support_points))
    if key not in cache:
        out = []
        for cols in coefficient_batches(model, level, csc):
            rows, wts, owner, _ = _gather(csc, cols)
            if active is not None:
                keep = active[rows]
                rows, wts, owner = rows[keep], wts[keep], owner[keep]
            out.append(_Support(rows, wts, owner, len(cols)))
        cache[key] = out
    return cache[key]


def _sample_batch(st, cols, support, rot, std, box, samples, refresh_mm=0.0):
    """Sample the three components of the coefficients ``cols`` (disjoint supports), in place.

    A vertex whose offset ``o`` to its nearest scan point stays below tau
    over every sample of all three components (by the triangle inequality:
    ``|o| + w sum_c max|delta_c| <= tau``, w its synthesis weight) enters
    only through its coefficient's quadratic (:func:`_grouped_quadratic`);
    the other vertices are scored one by one, truncated
    (:class:`_RowScorer`). The components are sampled in turn, each from
    the previous ones' choice. Only the scored rows ``support`` move here.
    """
    rows, wts, owner = support.rows, support.wts, support.owner
    nb = len(cols)
    vw = st.w[rows]
    offset = st.offset[rows]
    current = st.r[cols].T                                      # (3, B)
    cand = np.empty((3, nb, samples + 1))
    cand[:, :, :samples] = sample_values(std[cols].T.ravel(), box, samples).reshape(3, nb, samples)
    cand[:, :, samples] = current
    delta = cand - current[:, :, None]                          # (3, B, s+1)
    e2 = np.einsum("pj,pj->p", offset, offset)
    reach = np.sqrt(e2) + np.abs(delta).max(axis=2).sum(axis=0)[owner] * wts
    scored = vw > 0
    single = scored & (reach * reach > st.tau2)
    rot_b = rot[cols]                                           # (B, 3, 3): columns are the directions
    normal = st.normal[rows] if st.use_normals else None
    lam = st.lam[rows]
    g, h = _grouped_quadratic(st, scored & ~single, vw, wts, support, offset, normal, rot_b, lam)
    if st.start_shape is not None:
        _add_start_pull(st, rows, wts, support, rot_b, g, h)
    one = _RowScorer(st, np.flatnonzero(single), rows, wts, owner, offset, e2, rot_b, nb, normal, lam)
    ar = np.arange(nb)
    steps = np.zeros((nb, 3))
    for c in range(3):
        d = delta[c]
        lin = g[:, c] + np.einsum("bk,bk->b", h[:, c, :], steps)   # earlier components' steps
        per_coef = d * (2.0 * lin[:, None] + d * h[:, c, c][:, None])
        one.add_cost(c, d, per_coef)
        choice = np.argmin(per_coef, axis=1)
        step = d[ar, choice]
        st.r[cols, c] = cand[c, ar, choice]
        steps[:, c] = step
        one.move(c, step)
    move = wts[:, None] * np.einsum("bjc,bc->bj", rot_b, steps)[owner]
    st.offset[rows] = offset + move
    moved_to = st.shape[rows] + move
    st.shape[rows] = moved_to
    st.refresh_moved(rows, refresh_mm, moved_to)


def _add_start_pull(st, rows, wts, support, rot_b, g, h) -> None:
    """Add the pull ``mu sum |x - x0|^2`` over a batch's rows to its quadratics ``g`` (B, 3), ``h`` (B, 3, 3).

    With ``a_c = w R_c`` a row's move per unit of component c:
    ``g_c += mu sum w R_c.(x - x0)`` and ``H_cc += mu sum w^2`` (orthonormal
    rotations), in place.
    """
    mu = st.start_weight
    cols = np.empty((len(rows), 4))
    np.multiply((mu * wts)[:, None], st.shape[rows] - st.start_shape[rows], out=cols[:, :3])
    cols[:, 3] = mu * wts * wts
    sums = support.sums(cols)
    g += np.einsum("bjc,bj->bc", rot_b, sums[:, :3])
    h[:, [0, 1, 2], [0, 1, 2]] += sums[:, 3][:, None]


class _Support:
    """The scored rows of one batch: grid rows, synthesis weights, owning coefficient (sorted)."""

    def __init__(self, rows, wts, owner, nb):
        self.rows, self.wts, self.owner = rows, wts, owner
        counts = np.bincount(owner, minlength=nb)
        self.starts = np.r_[0, np.cumsum(counts)[:-1]]
        self.empty = counts == 0

    def sums(self, values):
        """Per-coefficient sums (B, k) of per-row values (P, k) (segments of the sorted owners)."""
        if not len(values):
            return np.zeros((len(self.starts), values.shape[1]))
        out = np.add.reduceat(values, np.minimum(self.starts, len(values) - 1), axis=0)
        out[self.empty] = 0.0
        return out


def _grouped_quadratic(st, grouped, vw, wts, support, offset, normal, rot_b, lam=None):
    """The energy of a batch's vertices within tau as a quadratic in each coefficient's step.

    For the vertices ``grouped`` (never truncated over the sampled range),
    the local energy model ``lam |o|^2 + (o.n~)^2`` (``n~ = sqrt(1 - lam) n``,
    the scan normal scaled by the vertex's plane weight) summed over a
    coefficient's support is ``const + 2 g.t + t.H t`` in the coefficient's
    step ``t`` (3,), with ``a_c = w R_c`` the move of a vertex per unit of
    component c:
    ``g_c = sum vw [(o.n~)(a_c.n~) + lam a_c.o]`` and
    ``H_cd = sum vw [(a_c.n~)(a_d.n~) + lam a_c.a_d]``
    (``a_c.a_d = w^2 delta_cd``: orthonormal rotations). Only per-coefficient
    sums of the vertices' offsets and normals are needed, all taken in one
    segmented reduction.

    Parameters
    ----------
    lam : ndarray (P,), optional
        Per-row weight of the tangential part (default ``st.tangential``
        for every row); ``normal`` (P, 3) holds the scaled normals ``n~``.

    Returns
    -------
    g : ndarray (B, 3)
    h : ndarray (B, 3, 3)
    """
    nb = len(rot_b)
    wg = np.where(grouped, vw * wts, 0.0)
    w2 = wg * wts
    planar = normal is not None
    lam = np.full(len(wg), float(st.tangential)) if lam is None else lam
    cols = np.empty((len(wg), 13 if planar else 4))
    np.multiply((wg * lam)[:, None], offset, out=cols[:, :3])
    cols[:, 3] = w2 * lam
    if planar:
        en = np.einsum("pj,pj->p", offset, normal)
        np.multiply((wg * en)[:, None], normal, out=cols[:, 4:7])
        np.multiply(normal[:, _UPPER[0]] * normal[:, _UPPER[1]], w2[:, None], out=cols[:, 7:])
    sums = support.sums(cols)
    g = np.einsum("bjc,bj->bc", rot_b, sums[:, :3])
    h = np.zeros((nb, 3, 3))
    h[:, [0, 1, 2], [0, 1, 2]] = sums[:, 3][:, None]
    if planar:
        g += np.einsum("bjc,bj->bc", rot_b, sums[:, 4:7])
        nn = sums[:, 7:][:, _SYMMETRIC]                             # (B, 3, 3): sum w^2 n~ n~^T
        h += np.einsum("bjc,bjk,bkd->bcd", rot_b, nn, rot_b)
    return g, h


#: the upper triangle of a 3 x 3 matrix (row, column indices), and where each entry of the full
#: symmetric matrix is found in it
_UPPER = np.triu_indices(3)
_SYMMETRIC = np.array([[0, 1, 2], [1, 3, 4], [2, 4, 5]])


class _RowScorer:
    """The vertices of a batch scored one by one: those that may cross tau over the sampled range.

    For each such vertex the squared distance after a step ``delta`` of
    component c is modelled as the quadratic ``q = e2 + 2 delta lin +
    delta^2 quad`` (point-to-point to its current nearest scan point when
    ``tangential`` is 1; the tangential part weighted by ``tangential``
    otherwise), truncated at tau^2 (Eq. 12).
    """

    def __init__(self, st, idx, rows, wts, owner, offset, e2, rot_b, nb, normal=None, lam=None):
        self.idx, self.nb, self.tau2 = idx, nb, st.tau2
        self.planar = normal is not None
        if not len(idx):
            return
        self.lam = np.full(len(idx), float(st.tangential)) if lam is None else lam[idx]
        self.owner = owner[idx]
        self.vw = st.w[rows[idx]]
        self.wts = wts[idx]
        r_rows = rot_b[self.owner]                              # (p, 3, 3)
        o = offset[idx]
        self.ro = np.einsum("pjc,pj->pc", r_rows, o)
        self.e2 = e2[idx].copy()
        if self.planar:
            n = normal[idx]
            self.rn = np.einsum("pjc,pj->pc", r_rows, n)
            self.en = np.einsum("pj,pj->p", o, n)

    def add_cost(self, c, delta, per_coef):
        """Add the scored vertices' truncated costs of component ``c`` to ``per_coef`` (B, s+1)."""
        if not len(self.idx):
            return
        w, aa = self.wts, self.wts * self.wts
        ao = w * self.ro[:, c]
        if not self.planar:
            self.an = None
            lin, quad = self.lam * ao, self.lam * aa
        else:                                   # n~ = sqrt(1 - lam) n: q = lam |o|^2 + (o.n~)^2
            an = self.an = w * self.rn[:, c]
            lin = an * self.en + self.lam * ao
            quad = an * an + self.lam * aa
        self.ao = ao
        o, e2 = self.owner, self.e2
        lo, hi = delta.min(axis=1)[o], delta.max(axis=1)[o]
        q_lo = e2 + 2.0 * lo * lin + lo * lo * quad
        q_hi = e2 + 2.0 * hi * lin + hi * hi * quad
        free = np.maximum(q_lo, q_hi) <= self.tau2                  # never truncated in the range
        # smallest q over the range (a convex quadratic: at its vertex or an end)
        t_star = np.clip(-lin / np.where(quad > 0, quad, 1.0), lo, hi)
        q_min = np.minimum(np.minimum(q_lo, q_hi), e2 + 2.0 * t_star * lin + t_star * t_star * quad)
        wf = self.vw * free
        s1 = np.bincount(o, wf * lin, minlength=self.nb)
        s2 = np.bincount(o, wf * quad, minlength=self.nb)
        per_coef += delta * (2.0 * s1[:, None] + delta * s2[:, None])
        # truncated for some samples only: sample by sample (truncated for all: a constant, left out)
        clipped = np.flatnonzero(~free & (q_min < self.tau2))
        if len(clipped):
            oc = o[clipped]
            dp = delta[oc]
            q = e2[clipped, None] + dp * (2.0 * lin[clipped])[:, None] + dp * dp * quad[clipped, None]
            s = delta.shape[1]
            flat = (oc[:, None] * s + np.arange(s)).ravel()
            # the free vertices' constant e2 is left out of per_coef; leave these' out too
            per_coef += np.bincount(flat, ((np.minimum(q, self.tau2) - e2[clipped, None])
                                           * self.vw[clipped, None]).ravel(),
                                    minlength=self.nb * s).reshape(self.nb, s)

    def move(self, c, step):
        """Update the scored vertices' offsets after component ``c`` moved by ``step`` (B,)."""
        if not len(self.idx):
            return
        s = step[self.owner]
        self.e2 += 2.0 * s * self.ao + s * s * self.wts * self.wts
        if self.an is not None:
            self.en += s * self.an


# ------------------------------------------------------- reference sampler
def fit_local_reference(model, target, tau: float, box: float, samples: int, max_level=None, weights=None,
                        init=None):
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
