"""The detail stage: a small, regularised free-form displacement along the normal after the model fit.

A shape model fitted with the hyper-box prior (Eq. 14, c = 1) keeps a real
face's fine shape within one standard deviation of the training faces; where
the scan is clean and close, the data could say more. This stage moves every
fitted vertex ``v_i`` along its model normal ``N_i`` by a scalar ``u_i``
(mm), minimising

``E(u) = sum_i A_i c_i w_i (a_i u_i + b_i)^2 + l^2 sum_(i,j) A_ij ((u_i - u_j) / |e_ij|)^2
+ beta sum_i A_i u_i^2``

with ``a_i = N_i . m_i`` and ``b_i = (v_i - p_i) . m_i`` (the distance to the
scan's tangent plane at the nearest scan point ``p_i``, scan normal
``m_i``), ``A_i`` vertex areas (``A_ij`` edge areas), a membrane of length
``l = smoothing`` mm and a pull ``beta`` towards the model's shape. A vertex
counts (``w_i = 1``) only where the scan is **close and compatible**: its
nearest scan point is within ``tau`` (a few mm, the truncation of Eq. 12
made local) and the normals agree (``|a_i| >= min_cos``); elsewhere
(occluders, holes, outliers, the border of a partial scan) ``w_i = 0`` and
the model's shape is kept, up to the membrane's smooth continuation of the
neighbouring displacements that ``beta`` makes decay within a few
millimetres. ``c_i`` is the data's confidence, ``s0^2 / (s0^2 + sigma^2)``
with the noise ``sigma`` estimated from the residuals themselves (their
high-frequency part): on a clean scan the stage follows the data, on a noisy
one it barely moves. A few passes re-take the nearest points; each is one
sparse symmetric solve.
"""
from __future__ import annotations

import threading
import time

import numpy as np
import scipy.sparse as sp

from ..geometry.surface import face_cross, vertex_normals

#: default truncation of the detail stage, mm: scan points farther than this from a vertex do not move it
DETAIL_TAU = 3.0
#: default membrane length, mm
DETAIL_SMOOTHING = 1.5
#: membrane length of the smoother grid pass that the wavelet model's template is mapped from, mm
#: (the grid output keeps its pass of ``DETAIL_SMOOTHING``; the template's own pass adds the fine part):
#: the grid's fine displacement, interpolated to the template, is wrong at the eyelids and lips
DETAIL_GRID_SMOOTHING = 3.0
#: default pull towards the model's shape (per unit area, relative to a data weight of 1)
DETAIL_BETA = 0.05
#: default minimum |cos| between the model normal and the scan normal
DETAIL_MIN_COS = 0.8
#: default reach of a scan point's tangent plane, in point spacings of the scan
DETAIL_SPACINGS = 1.5
#: noise level (mm) at which the data's confidence halves
DETAIL_NOISE_MM = 0.35


class _MembranePattern:
    """The sparsity of a mesh's membrane system (n, n): its edges and diagonal, in CSR order.

    Built once per topology (:func:`_membrane_pattern`); a system on it is
    then one ``bincount`` of the edge weights into the CSR data, instead of
    a COO assembly, a duplicate sum and two sparse additions per solve.
    """

    def __init__(self, faces: np.ndarray, n: int):
        i = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
        j = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
        self.i, self.j, self.n = i, j, n
        # the pattern: both directions of every edge, and the whole diagonal
        rows = np.concatenate([i, j, np.arange(n)])
        cols = np.concatenate([j, i, np.arange(n)])
        key = rows * n + cols
        unique, where = np.unique(key, return_inverse=True)
        self.indices = (unique % n).astype(np.int32 if n < 2 ** 31 else np.int64)
        self.indptr = np.searchsorted(unique // n, np.arange(n + 1)).astype(self.indices.dtype)
        m = len(i)
        self.off_ij, self.off_ji = where[:m], where[m:2 * m]     # data slots of (i, j) and (j, i)
        self.diag = where[2 * m:]                                # data slot of (k, k)
        self.nnz = len(unique)

    def system(self, edge_weight: np.ndarray, diagonal: np.ndarray) -> sp.csr_matrix:
        """``sum_e w_e (u_i - u_j)^2`` plus ``diag(diagonal)`` as a CSR matrix (n, n)."""
        data = np.bincount(self.off_ij, -edge_weight, self.nnz)
        data += np.bincount(self.off_ji, -edge_weight, self.nnz)
        rowsum = np.bincount(self.i, edge_weight, self.n) + np.bincount(self.j, edge_weight, self.n)
        data[self.diag] += rowsum + diagonal
        return sp.csr_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))


_PATTERNS: dict = {}
_PATTERNS_LOCK = threading.Lock()      # batch fits may run in threads


def _membrane_pattern(faces: np.ndarray, n: int) -> _MembranePattern:
    """The cached :class:`_MembranePattern` of ``faces`` over ``n`` vertices (keyed by their contents)."""
    key = (n, faces.shape, hash(faces.tobytes()))
    with _PATTERNS_LOCK:
        hit = _PATTERNS.get(key)
    if hit is not None and np.array_equal(hit[0], faces):
        return hit[1]
    pattern = _MembranePattern(faces, n)
    with _PATTERNS_LOCK:
        if len(_PATTERNS) >= 8:                 # a few topologies per process: the models in use
            _PATTERNS.pop(next(iter(_PATTERNS)))
        _PATTERNS[key] = (faces.copy(), pattern)
    return pattern


def _mesh_operators(vertices, faces):
    """Vertex areas (n,), and the membrane's pattern and edge weights ``A_e / |e|^2``.

    The membrane is ``sum_e A_e / |e|^2 (u_i - u_j)^2`` (``A_e`` a third of
    each adjacent triangle's area); ``pattern.system(weights, d)`` gives it
    plus a diagonal.
    """
    n = len(vertices)
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    pattern = _membrane_pattern(faces, n)
    area_f = 0.5 * np.linalg.norm(face_cross(vertices, faces), axis=1)
    area_v = np.bincount(faces.ravel(), np.repeat(area_f / 3.0, 3), minlength=n)
    a = np.tile(area_f / 3.0, 3)                  # each triangle lends a third of its area to each edge
    d = vertices[pattern.i] - vertices[pattern.j]
    length2 = np.maximum(np.einsum("ij,ij->i", d, d), 1e-12)
    return area_v, pattern, a / length2


def detail_displacement(vertices, faces, target, tau: float = DETAIL_TAU,
                        smoothing: float = DETAIL_SMOOTHING, beta: float = DETAIL_BETA,
                        min_cos: float = DETAIL_MIN_COS, noise_mm: float = DETAIL_NOISE_MM,
                        weights=None, iterations: int = 3, reach=None, *, bound: float,
                        smoother=None, nearest=None):
    """Per-vertex displacements (n, 3) of a fitted mesh towards a close, compatible scan.

    Parameters
    ----------
    vertices : ndarray (n, 3)
        The model fit, in the target's frame (mm).
    faces : ndarray (F, 3)
        Its triangles (they give the normals, vertex areas and neighbours).
    target : ScanTarget
        Scan points and normals in the same frame.
    tau : float
        Truncation, mm: a vertex whose nearest scan point is farther, or
        whose plane distance would need a larger move, is not pulled.
    smoothing : float
        Membrane length, mm (larger: smoother displacements).
    beta : float
        Pull towards the model's shape; the displacement fades over about
        ``smoothing / sqrt(beta)`` mm away from the data that moves it.
    min_cos : float
        Minimum |cos| of the angle between model and scan normal.
    noise_mm : float
        ``s0`` of the data confidence ``s0^2 / (s0^2 + sigma^2)``.
    weights : ndarray (n,), optional
        Per-vertex weights (0: never pulled by the data, e.g. the wavelet
        grid's hole fill).
    iterations : int
        Passes (each re-takes the nearest scan points).
    reach : float, optional
        Nearest scan points farther than this (mm) are not used at all;
        default ``DETAIL_SPACINGS`` point spacings of the scan
        (:meth:`~shapespace.fitting.energy.ScanTarget.spacing`), at least
        ``tau``: a sparse cloud's nearest point may be a few mm away while
        its tangent plane passes close to the vertex, but a plane is not
        trusted across a hole or an occluded region.
    bound : float
        Scan points farther than this from every vertex (the fit's tau, mm)
        take no part, not even in the scan's spacing and noise, which are
        measured on the points nearest to the vertices: an occluder beyond
        it changes nothing.
    smoother : float, optional
        Also solve, once, for a second displacement with this membrane
        length (mm) and the first pass's data term (the same nearest points,
        normals and weights: no query of its own); the wavelet model's
        template is mapped from it.
    nearest : tuple of ndarray, optional
        ``(d2, idx)``, (n,) each: the nearest scan points of ``vertices``
        as ``target.nearest(vertices, bound=bound)`` gives them (e.g. the
        model fit's last measurement), so that they are not queried again.

    Returns
    -------
    displacement : ndarray (n, 3)
    info : dict
        ``pulled`` (fraction of vertices pulled by the data in the last
        pass), ``noise_mm`` (estimated), ``confidence``, ``median_mm`` and
        ``max_mm`` of |u|, ``nn_queries``, ``seconds``; with ``smoother``,
        ``smoother`` (n, 3), that second displacement.
    """
    t0 = time.perf_counter()
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    q0 = target.n_queries
    if nearest is None:
        d2_0, idx_0 = target.nearest(v, bound=bound)
    else:
        d2_0, idx_0 = (np.asarray(a) for a in nearest)
        if d2_0.shape != (len(v),) or idx_0.shape != (len(v),):
            raise ValueError(f"nearest: expected two arrays of shape ({len(v)},), got {d2_0.shape}, {idx_0.shape}")
    among = np.unique(idx_0[idx_0 < len(target.points)])
    if reach is None:
        reach = max(tau, DETAIL_SPACINGS * target.spacing(among=among))
    normal = vertex_normals(v, f)
    area, pattern, edge_w = _mesh_operators(v, f)
    edge_w = (smoothing * smoothing) * edge_w
    w_fit = np.ones(len(v)) if weights is None else np.asarray(weights, dtype=np.float64)
    w_fit = w_fit * (np.linalg.norm(normal, axis=1) > 0)
    u = np.zeros(len(v))
    info = {"pulled": 0.0, "noise_mm": 0.0, "confidence": 1.0}
    confidence = None
    for it in range(int(iterations)):
        x = v + u[:, None] * normal
        if it == 0 and reach <= bound:
            # u = 0: the first query's nearest points, those within reach (the same answer)
            d2, idx = d2_0, np.where(d2_0 < reach * reach, idx_0, len(target.points))
        else:
            d2, idx = target.nearest(x, bound=reach)
        hit = idx < len(target.points)
        m = np.zeros_like(v)
        m[hit] = target.normals_at(idx[hit])
        a = np.einsum("ij,ij->i", normal, m)
        p = np.where(hit[:, None], target.points[np.minimum(idx, len(target.points) - 1)], v)
        b = np.einsum("ij,ij->i", v - p, m)                  # plane distance at u = 0
        need = -b / np.where(np.abs(a) > 1e-12, a, 1.0)       # the move that reaches the plane
        ok = hit & (np.abs(a) >= min_cos) & (np.abs(need) <= tau) & (w_fit > 0)
        if confidence is None:
            sigma = target.noise(among=among)
            confidence = noise_mm ** 2 / (noise_mm ** 2 + sigma ** 2)
            info["noise_mm"], info["confidence"] = float(sigma), float(confidence)
        wd = np.where(ok, area * w_fit * confidence, 0.0)
        if it == 0 and smoother is not None:
            info["smoother"] = _solve(pattern, (smoother / smoothing) ** 2 * edge_w, beta * area, wd, a, b,
                                      np.zeros(len(v)), tau)[:, None] * normal
        u = _solve(pattern, edge_w, beta * area, wd, a, b, u, tau)
        info["pulled"] = float(ok.mean())
    info.update(median_mm=float(np.median(np.abs(u))), max_mm=float(np.abs(u).max()) if len(u) else 0.0,
                nn_queries=int(target.n_queries - q0), seconds=time.perf_counter() - t0)
    return u[:, None] * normal, info


def _solve(pattern, edge_w, pull, wd, a, b, u0, tau) -> np.ndarray:
    """The minimiser ``u`` (n,) of one pass's quadratic (data ``wd (a u + b)^2``, membrane, pull), clipped to tau."""
    system = pattern.system(edge_w, pull + wd * a * a)
    diag = system.diagonal()
    u = _cg(system, -wd * a * b, u0, 1.0 / np.where(diag > 0, diag, 1.0))
    return np.clip(u, -tau, tau)


def _cg(system, rhs, x0, inv_diag, rtol: float = 1e-4, maxiter: int = 300):
    """Jacobi-preconditioned conjugate gradients from ``x0``, to ``rtol`` relative residual.

    Written out because the inner products are of vectors of tens of
    thousands of entries, where a threaded BLAS ``dot`` costs more in
    thread hand-offs than it computes (einsum's loop does not thread).
    """
    def inner(a, b):
        return float(np.einsum("i,i->", a, b))
    x = x0.copy()
    r = rhs - system @ x
    stop = rtol * np.sqrt(inner(rhs, rhs))
    z = inv_diag * r
    p = z.copy()
    rz = inner(r, z)
    for _ in range(int(maxiter)):
        if np.sqrt(inner(r, r)) <= stop:
            break
        ap = system @ p
        alpha = rz / inner(p, ap)
        x += alpha * p
        r -= alpha * ap
        z = inv_diag * r
        rz, rz_old = inner(r, z), rz
        p = z + (rz / rz_old) * p
    return x

