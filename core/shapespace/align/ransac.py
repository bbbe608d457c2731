"""Descriptor matching and RANSAC estimation of a similarity transform.

Spin-image correspondences between a model and a scan are mostly wrong (a
face has many similar patches and a scan has hair, neck and clothes), so the
pose is found by random sample consensus (Fischler & Bolles): many 3-point
samples are drawn, geometrically implausible ones are rejected cheaply, a
similarity is fitted to each survivor in one batch, and hypotheses are
ranked by how many correspondences and then how much of the model surface
they bring onto the scan.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from shapespace.align.similarity import (Similarity, fit_similarity, fit_similarity_batch,
                                         rotation_angle_deg)
from shapespace.errors import ShapespaceError
from shapespace.threads import kdtree_workers


def normalize_descriptors(desc) -> np.ndarray:
    """Flatten descriptors (k, ...) to zero-mean, unit-norm rows (k, d).

    The squared Euclidean distance of two such rows is ``2 - 2 rho`` with
    ``rho`` their normalised correlation. All-constant rows become zero.
    """
    flat = np.asarray(desc, dtype=np.float64).reshape(len(desc), -1)
    flat = flat - flat.mean(axis=1, keepdims=True)
    norm = np.linalg.norm(flat, axis=1, keepdims=True)
    return np.divide(flat, norm, out=np.zeros_like(flat), where=norm > 0)


def match_descriptors(model_desc, scan_desc, k: int = 3, ratio_rank: int = 10,
                      keep: int | None = None):
    """Candidate correspondences: each model descriptor's ``k`` best scan matches.

    Descriptors are compared by normalised correlation (Euclidean distance
    of :func:`normalize_descriptors` rows, via a cKDTree). Each match gets
    a distinctiveness ``1 - d^2 / d_r^2``, with ``d`` its descriptor
    distance and ``d_r`` the distance of the ``ratio_rank``-th best match of
    the same model descriptor (a ratio test, Lowe 2004): flat, repetitive
    patches match many scan points about equally well and score near 0.

    Parameters
    ----------
    model_desc : ndarray, shape (p, ...)
        Model descriptors (e.g. spin images).
    scan_desc : ndarray, shape (q, ...)
        Scan descriptors, same trailing shape.
    k : int
        Matches kept per model descriptor.
    ratio_rank : int
        Rank of the reference match of the ratio test (> k).
    keep : int, optional
        Keep only the ``keep`` most distinctive matches.

    Returns
    -------
    model_idx, scan_idx : ndarray of int, shape (c,)
        Matched rows of ``model_desc`` and ``scan_desc``.
    distinct : ndarray, shape (c,)
        Distinctiveness in [0, 1] of each match, sorted decreasing.
    """
    a = normalize_descriptors(model_desc)
    b = normalize_descriptors(scan_desc)
    if a.shape[1] != b.shape[1]:
        raise ShapespaceError(f"descriptor sizes differ ({a.shape[1]} vs {b.shape[1]})")
    if len(a) == 0 or len(b) < 2:
        raise ShapespaceError(f"too few descriptors to match ({len(a)} model, {len(b)} scan)")
    rank = int(min(max(ratio_rank, k + 1), len(b)))
    k = int(min(k, rank - 1))
    # unit rows: squared distance = 2 - 2 a.b; a dense product beats a KD-tree in d ~ 100 dims
    sq = np.maximum(2.0 - 2.0 * (a @ b.T), 0.0)
    j = np.argpartition(sq, rank - 1, axis=1)[:, :rank] if rank < len(b) else np.tile(np.arange(len(b)), (len(a), 1))
    d2 = np.take_along_axis(sq, j, axis=1)
    o = np.argsort(d2, axis=1, kind="stable")
    j = np.take_along_axis(j, o, axis=1)
    d2 = np.take_along_axis(d2, o, axis=1)
    ref = d2[:, -1:]
    distinct = 1.0 - np.divide(d2[:, :k], ref, out=np.ones((len(a), k)), where=ref > 0)
    i = np.repeat(np.arange(len(a)), k)
    j = j[:, :k].reshape(-1)
    distinct = distinct.reshape(-1)
    order = np.argsort(-distinct, kind="stable")
    if keep is not None:
        order = order[:keep]
    return i[order], j[order], distinct[order]


@dataclass
class Hypothesis:
    """A RANSAC pose hypothesis: transform, correspondence inliers, surface score."""

    transform: Similarity
    n_inliers: int
    score: float
    #: +1, or -1 when the hypothesis came from correspondences whose scan normals point the
    #: other way (see ``signs`` of :func:`ransac_similarity`)
    sign: int = 1


def _sample_triples(rng, n_corr: int, n_trials: int, weights, groups=None) -> np.ndarray:
    """Random index triples (t, 3) with three distinct entries (from one group each, if given)."""
    if groups is not None:
        weights = np.full(n_corr, 1.0 / n_corr) if weights is None else weights
        parts = []
        for g in np.unique(groups):  # two groups (normal signs)
            idx = np.flatnonzero(groups == g)
            share = float(weights[idx].sum())
            n_g = int(round(n_trials * share))
            if len(idx) >= 3 and n_g > 0:
                parts.append(idx[_sample_triples(rng, len(idx), n_g, weights[idx] / share)])
        return np.concatenate(parts) if parts else np.zeros((0, 3), dtype=np.int64)
    tri = rng.choice(n_corr, size=(n_trials, 3), replace=True, p=weights)
    ok = (tri[:, 0] != tri[:, 1]) & (tri[:, 0] != tri[:, 2]) & (tri[:, 1] != tri[:, 2])
    return tri[ok]


def pair_consistency(src, dst, src_normals, dst_normals, scale_range, min_side_mm: float = 15.0,
                     max_deg: float = 15.0) -> np.ndarray:
    """Boolean matrix (c, c): which pairs of correspondences agree as a rigid motion up to scale.

    Two correspondences ``(p_i, q_i)``, ``(p_j, q_j)`` with normals agree
    when the three angles of their point pair feature (between the normals,
    and between each normal and ``p_j - p_i``) match within ``max_deg`` in
    the model and in the scan, and ``|q_j - q_i| / |p_j - p_i|`` lies in
    ``scale_range``, with ``|p_j - p_i| >= min_side_mm``. All three are
    invariant to rotation, translation and scale, so correct correspondences
    agree with one another while a wrong one agrees with few (the geometric
    consistency of Johnson & Hebert's spin-image matching).
    """
    def features(p, n):
        p = p - p.mean(axis=0)
        sq = np.einsum("ij,ij->i", p, p)
        length = np.sqrt(np.maximum(sq[:, None] + sq[None, :] - 2.0 * (p @ p.T), 0.0))
        inv = np.divide(1.0, length, out=np.zeros_like(length), where=length > 0)
        npt = n @ p.T                     # n_i . p_j
        own = np.diag(npt)                # n_i . p_i
        ci = (npt - own[:, None]) * inv   # cos(n_i, p_j - p_i)
        cj = (own[None, :] - npt.T) * inv  # cos(n_j, p_j - p_i)
        return length, np.clip(n @ n.T, -1.0, 1.0), np.clip(ci, -1.0, 1.0), np.clip(cj, -1.0, 1.0)

    f32 = np.float32  # plenty for 15-degree tolerances, and half the memory traffic
    ls, nn_s, ci_s, cj_s = features(np.asarray(src, dtype=f32), np.asarray(src_normals, dtype=f32))
    ld, nn_d, ci_d, cj_d = features(np.asarray(dst, dtype=f32), np.asarray(dst_normals, dtype=f32))
    ok = ls >= min_side_mm
    ok &= (ld >= scale_range[0] * ls) & (ld <= scale_range[1] * ls)
    cos_tol = np.cos(np.radians(max_deg))
    for a, b in ((nn_s, nn_d), (ci_s, ci_d), (cj_s, cj_d)):  # the three angles
        # |acos a - acos b| <= tol  <=>  cos(acos a - acos b) = ab + sin sin >= cos tol
        ok &= a * b + np.sqrt(np.maximum((1.0 - a * a) * (1.0 - b * b), 0.0)) >= cos_tol
    return ok

def _guided_triples(rng, consistent, n_trials: int, weights) -> np.ndarray:
    """Triples (t, 3): a first pair by weight times its number of consistent partners, two partners."""
    deg = consistent.sum(axis=1)
    w = deg * (np.ones(len(deg)) if weights is None else weights)
    if not np.any(w > 0):
        return np.zeros((0, 3), dtype=np.int64)
    i = rng.choice(len(deg), size=n_trials, p=w / w.sum())
    rows, cols = np.nonzero(consistent)
    start = np.concatenate([[0], np.cumsum(deg)])
    j = cols[start[i] + (rng.random(n_trials) * deg[i]).astype(np.int64)]
    k = cols[start[i] + (rng.random(n_trials) * deg[i]).astype(np.int64)]
    tri = np.stack([i, j, k], axis=1)
    return tri[(j != k) & consistent[j, k]]


def _plausible(src, dst, scale_range, min_side_mm, ratio_tol, min_sine):
    """Mask (t,) of samples (t, 3, 3) whose triangles agree up to a bounded scale."""
    pairs = ((0, 1), (1, 2), (2, 0))
    ls = np.stack([np.linalg.norm(src[:, a] - src[:, b], axis=1) for a, b in pairs], axis=1)
    ld = np.stack([np.linalg.norm(dst[:, a] - dst[:, b], axis=1) for a, b in pairs], axis=1)
    ok = ls.min(axis=1) >= min_side_mm
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = ld / ls
    ok &= np.all((ratio >= scale_range[0]) & (ratio <= scale_range[1]), axis=1)
    ok &= ratio.max(axis=1) <= (1.0 + ratio_tol) * ratio.min(axis=1)
    # Reject slivers: twice the area over the longest side squared (0.87 if equilateral).
    area2 = np.linalg.norm(np.cross(src[:, 1] - src[:, 0], src[:, 2] - src[:, 0]), axis=1)
    ok &= area2 >= min_sine * ls.max(axis=1) ** 2
    return ok


def _count_within(s, rot, t, src, dst, tol_mm, chunk=1_000_000):
    """Per-hypothesis count (h,) of pairs with ``|s R src + t - dst| <= tol_mm``.

    Hypotheses: s (h,), rot (h, 3, 3), t (h, 3); pairs src, dst (c, 3).
    Processed in chunks of about ``chunk`` moved points to bound memory.
    """
    out = np.empty(len(s), dtype=np.int64)
    step = max(1, chunk // max(1, len(src)))
    for a in range(0, len(s), step):  # loop over chunks of hypotheses
        b = slice(a, a + step)
        moved = s[b, None, None] * np.einsum("hij,cj->hci", rot[b], src) + t[b, None, :]
        out[b] = np.count_nonzero(np.sum((moved - dst) ** 2, axis=2) <= tol_mm**2, axis=1)
    return out


def surface_score(transforms, points, tree: cKDTree, tol_mm: float, normals=None,
                  target_normals=None, max_normal_deg: float = 45.0, signs=None):
    """Count of points within ``tol_mm`` of the target after each transform.

    Parameters
    ----------
    transforms : tuple (s (h,), R (h, 3, 3), t (h, 3))
        Batch of similarities.
    points : ndarray, shape (m, 3)
        Source points to score (a subsample of the model), mm.
    tree : cKDTree
        Tree of the target points.
    tol_mm : float
        Inlier distance, mm.
    normals, target_normals : ndarray, shape (m, 3) and (q, 3), optional
        When both given, an inlier must also have its rotated normal within
        ``max_normal_deg`` of the target normal.
    signs : ndarray, shape (h,), optional
        Per hypothesis +1 or -1: the target normals are taken times this sign.

    Returns
    -------
    ndarray of int, shape (h,)
    """
    s, rot, t = transforms
    moved = s[:, None, None] * np.einsum("hij,mj->hmi", rot, points) + t[:, None, :]
    dist, j = tree.query(moved.reshape(-1, 3), distance_upper_bound=tol_mm, workers=kdtree_workers())
    hit = np.isfinite(dist)
    if normals is not None and target_normals is not None:
        rn = np.einsum("hij,mj->hmi", rot, normals)
        if signs is not None:
            rn = rn * np.asarray(signs, dtype=np.float64)[:, None, None]
        rn = rn.reshape(-1, 3)
        jj = np.where(hit, j, 0)
        hit &= np.einsum("ij,ij->i", rn, target_normals[jj]) >= np.cos(np.radians(max_normal_deg))
    return hit.reshape(len(s), -1).sum(axis=1)


def ransac_similarity(src, dst, rng, *, src_normals=None, dst_normals=None, weights=None,
                      n_trials: int = 20000, scale_range=(0.7, 1.4), min_side_mm: float = 15.0,
                      ratio_tol: float = 0.15, min_sine: float = 0.25, max_normal_deg: float = 40.0,
                      inlier_mm: float = 6.0, verify_points=None, verify_normals=None,
                      verify_tree=None, verify_target_normals=None, verify_mm: float = 3.0,
                      n_verify: int = 200, top_k: int = 5, distinct_deg: float = 10.0,
                      distinct_mm: float = 10.0, signs=None, guided: float = 0.0):
    """RANSAC over 3-point samples of correspondences; best distinct similarities.

    Parameters
    ----------
    src, dst : ndarray, shape (c, 3)
        Corresponding points (model, scan) in mm; most pairs may be wrong.
    rng : numpy.random.Generator
        Random generator (seeded by the caller).
    src_normals, dst_normals : ndarray, shape (c, 3), optional
        Normals at the pairs; samples whose rotated model normals differ from
        the scan normals by more than ``max_normal_deg`` are rejected.
    weights : ndarray, shape (c,), optional
        Sampling weights (e.g. descriptor correlation), normalised here.
    n_trials : int
        Number of random 3-point samples drawn.
    scale_range : (float, float)
        Admissible scale (scan size / model size).
    min_side_mm : float
        Minimum triangle side on the model, mm.
    ratio_tol : float
        Maximum relative disagreement between the three side-length ratios.
    min_sine : float
        Minimum ``2 * area / longest_side^2`` (rejects slivers).
    inlier_mm : float
        A correspondence is an inlier of a hypothesis if the moved model point
        lies within this distance of its scan point.
    verify_points, verify_normals : ndarray, shape (m, 3), optional
        Model subsample (and its normals) scored against ``verify_tree``.
    verify_tree : cKDTree, optional
        Tree of the scan points for surface scoring.
    verify_target_normals : ndarray, shape (q, 3), optional
        Normals of the scan points in ``verify_tree``.
    verify_mm : float
        Inlier distance of the surface score, mm.
    n_verify : int
        Number of best hypotheses (by correspondence inliers) that are surface
        scored.
    top_k : int
        Number of distinct hypotheses returned.
    distinct_deg, distinct_mm : float
        Hypotheses closer than this in rotation and in the moved model
        centroid count as duplicates.
    signs : ndarray of +1/-1, shape (c,), optional
        Orientation of each pair: -1 when the scan normal is taken reversed
        (a match of a mirrored descriptor; scans' normal orientation is a
        guess). Samples are drawn within one sign, ``dst_normals`` are used
        times the sign, the surface score flips ``verify_target_normals``
        for hypotheses of sign -1, and each hypothesis records its sign.
    guided : float in [0, 1]
        Share of the samples drawn by guided sampling (needs normals): a
        first pair, then two pairs that agree with it and with each other
        by :func:`pair_consistency` (within one sign). Wrong spin-image
        matches rarely agree, so far more of these triples are all correct.

    Returns
    -------
    list of Hypothesis
        Up to ``top_k`` hypotheses, best first (by surface score when
        ``verify_points`` is given, else by correspondence inliers), each
        refitted by least squares on its correspondence inliers.
    dict
        Counts: ``samples``, ``plausible``, ``fitted``.

    Raises
    ------
    ShapespaceError
        Fewer than 3 correspondences, or no sample passes the checks.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if len(src) < 3 or len(src) != len(dst):
        raise ShapespaceError(f"RANSAC needs at least 3 correspondences, got {min(len(src), len(dst))}")
    p = None
    if weights is not None:
        w = np.clip(np.asarray(weights, dtype=np.float64), 0.0, None) + 1e-12
        p = w / w.sum()
    sg = None if signs is None else np.where(np.asarray(signs) < 0, -1, 1)
    tri = _draw_samples(rng, src, dst, src_normals, dst_normals, p, sg, n_trials, guided,
                        scale_range, min_side_mm)
    info = {"samples": int(n_trials)}
    ok = _plausible(src[tri], dst[tri], scale_range, min_side_mm, ratio_tol, min_sine)
    tri = tri[ok]
    info["plausible"] = int(len(tri))
    if len(tri) == 0:
        raise ShapespaceError("RANSAC found no geometrically consistent correspondence triple")
    s, rot, t, hsign = _fit_samples(src, dst, tri, src_normals, dst_normals, sg, scale_range,
                                    max_normal_deg)
    info["fitted"] = int(len(s))
    if len(s) == 0:
        raise ShapespaceError("RANSAC found no correspondence triple with a consistent pose")
    n_in = _count_within(s, rot, t, src, dst, inlier_mm)
    order = np.argsort(-n_in, kind="stable")[: max(n_verify, top_k)]
    s, rot, t, n_in, hsign = s[order], rot[order], t[order], n_in[order], hsign[order]
    if verify_points is not None and verify_tree is not None:
        score = surface_score((s, rot, t), verify_points, verify_tree, verify_mm,
                              verify_normals, verify_target_normals,
                              signs=None if sg is None else hsign).astype(np.float64)
    else:
        score = n_in.astype(np.float64)
    chosen = _distinct_best(s, rot, t, n_in, score, hsign, src, dst, inlier_mm, scale_range, top_k,
                            distinct_deg, distinct_mm)
    return chosen, info


def _draw_samples(rng, src, dst, src_normals, dst_normals, p, sg, n_trials, guided, scale_range,
                  min_side_mm) -> np.ndarray:
    """Index triples (t, 3): uniform or weighted samples, then the guided share (when normals given).

    ``p``: normalised sampling weights (c,) or None; ``sg``: signs (c,) of +1/-1 or None.
    """
    n_guided = int(round(n_trials * guided)) if src_normals is not None and dst_normals is not None else 0
    tri = _sample_triples(rng, len(src), n_trials - n_guided, p, sg)
    if n_guided:
        groups = np.zeros(len(src), dtype=np.int64) if sg is None else sg
        dn_all = np.asarray(dst_normals, dtype=np.float64) * (1 if sg is None else sg[:, None])
        for g in np.unique(groups):  # one or two orientations
            idx = np.flatnonzero(groups == g)
            if len(idx) < 3:
                continue
            cons = pair_consistency(src[idx], dst[idx], np.asarray(src_normals)[idx], dn_all[idx],
                                    scale_range, min_side_mm)
            share = len(idx) / len(src) if p is None else float(p[idx].sum())
            wg = None if p is None else p[idx] / max(share, 1e-300)
            tri = np.concatenate([tri, idx[_guided_triples(rng, cons, int(round(n_guided * share)), wg)]])
    return tri


def _fit_samples(src, dst, tri, src_normals, dst_normals, sg, scale_range, max_normal_deg):
    """Similarities fitted to the samples ``tri`` (t, 3) that pass the scale and normal checks.

    Returns s (h,), R (h, 3, 3), t (h, 3) and each one's sign (h,) of +1/-1.
    """
    s, rot, t = fit_similarity_batch(src[tri], dst[tri])
    good = np.isfinite(s) & (s >= scale_range[0]) & (s <= scale_range[1])
    if src_normals is not None and dst_normals is not None:
        rn = np.einsum("hij,hkj->hki", rot, src_normals[tri])
        dn = dst_normals[tri] if sg is None else dst_normals[tri] * sg[tri][:, :, None]
        cosang = np.einsum("hki,hki->hk", rn, dn)
        good &= np.all(cosang >= np.cos(np.radians(max_normal_deg)), axis=1)
    s, rot, t = s[good], rot[good], t[good]
    hsign = np.ones(len(s), dtype=np.int64) if sg is None else sg[tri[good, 0]]
    return s, rot, t, hsign


def _distinct_best(s, rot, t, n_in, score, hsign, src, dst, inlier_mm, scale_range, top_k,
                   distinct_deg, distinct_mm) -> list[Hypothesis]:
    """Up to ``top_k`` hypotheses by score then inliers, skipping near-duplicates, each refitted."""
    order = np.lexsort((-n_in, -score))
    centre = src.mean(axis=0)
    chosen: list[Hypothesis] = []
    raw: list[Similarity] = []
    for h in order:  # loop over a few hundred hypotheses, stops after top_k
        cand = Similarity(s[h], rot[h], t[h])
        c = cand.apply(centre)
        if any(rotation_angle_deg(cand.rotation, o.rotation) < distinct_deg
               and np.linalg.norm(c - o.apply(centre)) < distinct_mm for o in raw):
            continue
        raw.append(cand)
        chosen.append(Hypothesis(_refit_on_inliers(cand, src, dst, inlier_mm, scale_range),
                                 int(n_in[h]), float(score[h]), int(hsign[h])))
        if len(chosen) >= top_k:
            break
    return chosen


def _refit_on_inliers(transform, src, dst, inlier_mm, scale_range):
    """Least-squares refit of a sample's similarity on all its inlier pairs (if sound)."""
    inl = np.linalg.norm(transform.apply(src) - dst, axis=1) <= inlier_mm
    if np.count_nonzero(inl) < 4:
        return transform
    try:
        refit = fit_similarity(src[inl], dst[inl])
    except ShapespaceError:
        return transform
    return refit if scale_range[0] <= refit.scale <= scale_range[1] else transform
