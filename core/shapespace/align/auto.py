"""Initial alignment of a shape model onto a scan (paper, section 4.1).

Two ways: :func:`landmark_align` from corresponding landmarks, and
:func:`auto_align`, fully automatic, from spin-image correspondences,
RANSAC and robust ICP. Both return the similarity mapping model
coordinates onto scan coordinates.
"""
from __future__ import annotations

import time

import numpy as np
from scipy.spatial import cKDTree

from shapespace.align.icp import icp
from shapespace.align.ransac import match_descriptors, ransac_similarity
from shapespace.align.similarity import Similarity, _as_points, fit_similarity
from shapespace.align.spin import (estimate_normals, farthest_point_sampling, spin_images,
                                   support_offset, voxel_downsample)
from shapespace.errors import ShapespaceError


def landmark_align(model_landmarks, scan_landmarks, scale: bool = True) -> Similarity:
    """Similarity mapping model landmarks onto scan landmarks (least squares).

    Parameters
    ----------
    model_landmarks : array_like, shape (k, 3)
        Landmark positions on the model, mm, k >= 3, not collinear.
    scan_landmarks : array_like, shape (k, 3)
        The same landmarks on the scan, in the same order, mm.
    scale : bool
        Estimate a uniform scale (else rigid).

    Returns
    -------
    Similarity
        ``apply(model_landmarks) ≈ scan_landmarks``.

    Raises
    ------
    ShapespaceError
        E.g. "got 4 scan landmarks for 5 model landmarks", fewer than 3
        landmarks, NaN, or collinear landmarks.
    """
    return fit_similarity(model_landmarks, scan_landmarks, scale=scale,
                          names=("model landmarks", "scan landmarks"))


def _prepare(points, normals, spacing_mm, name, k_normals):
    """Downsample a cloud to ``spacing_mm``; return points (p,3), normals (p,3)."""
    pts = _as_points(points, f"{name} points")
    idx = voxel_downsample(pts, spacing_mm)
    if len(idx) < 50:
        raise ShapespaceError(f"{name} has only {len(idx)} points at {spacing_mm:g} mm spacing; need >= 50")
    sub = pts[idx]
    if normals is None:
        nrm = estimate_normals(sub, k=k_normals, orient="propagate")
    else:
        nrm = np.asarray(normals, dtype=np.float64)
        if nrm.shape != pts.shape:
            raise ShapespaceError(f"{name} normals shape {nrm.shape} does not match points shape {pts.shape}")
        nrm = nrm[idx]
        length = np.linalg.norm(nrm, axis=1, keepdims=True)
        nrm = np.divide(nrm, length, out=np.zeros_like(nrm), where=length > 0)
    return sub, nrm


def auto_align(model_points, scan_points, model_normals=None, scan_normals=None, rng=None, *,
               spacing_mm: float = 4.0, support_mm: float = 40.0, bin_mm: float = 5.0,
               n_model_basis: int = 300, scan_basis_mm: float = 6.0, max_scan_basis: int = 4000,
               matches_per_point: int = 3, scale_range=(0.7, 1.4), n_trials: int = 20000,
               n_candidates: int = 4, icp_tau_mm: float = 10.0, icp_trim: float = 0.9,
               icp_points: int = 1500, icp_iter: int = 40, final_mm: float = 3.0,
               min_inlier_fraction: float = 0.3, max_offset: float = 0.2):
    """Automatic similarity alignment of a model onto a scan.

    Pipeline: both clouds are voxel-downsampled to ``spacing_mm`` (uniform
    density for comparable spin images) and given normals (PCA, consistently
    oriented, unless given); spin images at ``n_model_basis`` farthest-point
    model samples are matched to spin images at scan points about
    ``scan_basis_mm`` apart; RANSAC over 3-point samples gives a few distinct
    pose hypotheses; each is refined by trimmed ICP (point-to-plane) on a
    model subsample; the refined pose bringing most model points within
    ``final_mm`` of the scan (with agreeing normals) wins.

    Parameters
    ----------
    model_points : array_like, shape (n, 3)
        Model surface points (e.g. mean-face vertices), mm.
    scan_points : array_like, shape (m, 3)
        Scan points, mm; may contain hair, neck, shoulders, holes, noise.
        Should be at least as dense as ``spacing_mm`` (sample a coarse mesh).
    model_normals, scan_normals : array_like, shape (n, 3) and (m, 3), optional
        Outward unit normals; estimated from the points when None.
    rng : numpy.random.Generator or int, optional
        Randomness for RANSAC (seed for reproducibility).
    spacing_mm : float
        Working point spacing, mm.
    support_mm, bin_mm : float
        Spin image support radius and bin size, mm.
    n_model_basis : int
        Number of model spin images.
    scan_basis_mm : float
        Spacing of the scan points that get spin images, mm.
    max_scan_basis : int
        Cap on the number of scan spin images (random subset beyond).
    matches_per_point : int
        Scan matches per model spin image.
    scale_range : (float, float)
        Admissible scale of the model onto the scan.
    n_trials : int
        RANSAC samples.
    n_candidates : int
        Distinct RANSAC hypotheses refined by ICP.
    icp_tau_mm, icp_trim, icp_iter : float, float, int
        ICP truncation distance, trimmed fraction and iteration cap.
    icp_points : int
        Model points used by ICP (random subset of the downsampled model).
    final_mm : float
        Inlier distance for choosing among the refined candidates, mm.
    min_inlier_fraction : float
        Raise if the best candidate brings fewer model points than this
        fraction within ``final_mm`` of the scan.

    max_offset : float
        Model spin-image basis points are drawn from where
        :func:`~shapespace.align.spin.support_offset` is below this (away
        from the model's border, where the support would be truncated).

    Returns
    -------
    Similarity
        Transform model -> scan.
    dict
        ``time_s``, ``timings_s`` (per stage), ``n_model``/``n_scan``
        (working points), ``n_scan_basis``,
        ``n_correspondences``, ``ransac`` counts, ``candidates`` (per
        candidate: ransac inliers, surface score, ICP info, final
        inlier fraction), ``chosen``, ``inlier_fraction``, ``icp``.

    Raises
    ------
    ShapespaceError
        Bad input, or no candidate reaches ``min_inlier_fraction``.
    """
    t0 = time.perf_counter()
    rng = np.random.default_rng(rng)
    pm, nm = _prepare(model_points, model_normals, spacing_mm, "model", 16)
    ps, ns = _prepare(scan_points, scan_normals, spacing_mm, "scan", 16)
    tree_s = cKDTree(ps)
    t1 = time.perf_counter()
    src_i, dst_i, distinct, n_scan_basis = _correspondences(
        pm, nm, ps, ns, tree_s, rng, n_model_basis, scan_basis_mm, max_scan_basis,
        support_mm, bin_mm, max_offset, matches_per_point)
    t2 = time.perf_counter()
    verify = rng.choice(len(pm), size=min(300, len(pm)), replace=False)
    try:
        hyps, rinfo = ransac_similarity(
            pm[src_i], ps[dst_i], rng, src_normals=nm[src_i], dst_normals=ns[dst_i],
            weights=distinct**2, n_trials=n_trials, scale_range=scale_range,
            inlier_mm=2.0 * bin_mm, verify_points=pm[verify], verify_normals=nm[verify],
            verify_tree=tree_s, verify_target_normals=ns, verify_mm=final_mm, top_k=n_candidates,
        )
    except ShapespaceError as exc:
        raise ShapespaceError(no_pose_message(f"RANSAC: {exc}")) from None
    t3 = time.perf_counter()
    icp_args = dict(method="plane", target_normals=ns, tau_mm=icp_tau_mm, trim=icp_trim,
                    max_iter=icp_iter, target_tree=tree_s, tol_deg=1e-3, tol_mm=1e-2)
    sub = rng.choice(len(pm), size=min(icp_points, len(pm)), replace=False)
    candidates = _refine(hyps, pm, nm, ps, ns, tree_s, sub, icp_args, scale_range, final_mm)
    best = max(candidates, key=lambda c: c["inlier_fraction"], default=None)
    if best is None or best["inlier_fraction"] < min_inlier_fraction:
        got = 0.0 if best is None else best["inlier_fraction"]
        raise ShapespaceError(no_pose_message(
            f"best inlier fraction {got:.2f} < {min_inlier_fraction:g}"))
    final, finfo = icp(pm, ps, best["transform"], source_normals=nm, **icp_args)
    t4 = time.perf_counter()
    info = {
        "time_s": t4 - t0,
        "timings_s": {"prepare": t1 - t0, "spin_images": t2 - t1, "ransac": t3 - t2, "icp": t4 - t3},
        "n_model": int(len(pm)),
        "n_scan": int(len(ps)),
        "n_scan_basis": n_scan_basis,
        "n_correspondences": int(len(src_i)),
        "ransac": rinfo,
        "candidates": [{k: v for k, v in c.items() if k != "transform"} for c in candidates],
        "chosen": candidates.index(best),
        "inlier_fraction": _inlier_fraction(final, pm, nm, tree_s, ns, final_mm),
        "icp": finfo,
    }
    return final, info


def no_pose_message(detail: str) -> str:
    """The one message for a failed automatic alignment, whichever stage failed."""
    return (f"automatic alignment found no consistent pose ({detail}); give scan landmarks instead "
            "(at least 3 named points; --landmarks FILE on the command line)")


def _correspondences(pm, nm, ps, ns, tree_s, rng, n_model_basis, scan_basis_mm, max_scan_basis,
                     support_mm, bin_mm, max_offset, k):
    """Spin-image matches as point indices: model (c,), scan (c,), distinctiveness (c,)."""
    tree_m = cKDTree(pm)
    basis_m = _interior_basis(pm, nm, n_model_basis, support_mm, max_offset, tree_m, rng)
    basis_s = voxel_downsample(ps, scan_basis_mm)
    if len(basis_s) > max_scan_basis:
        basis_s = np.sort(rng.choice(basis_s, size=max_scan_basis, replace=False))
    desc_m = spin_images(pm, nm, basis_m, support_mm, bin_mm, tree=tree_m)
    desc_s = spin_images(ps, ns, basis_s, support_mm, bin_mm, tree=tree_s)
    mi, sj, distinct = match_descriptors(desc_m, desc_s, k=k)
    return basis_m[mi], basis_s[sj], distinct, int(len(basis_s))


def _refine(hyps, pm, nm, ps, ns, tree_s, sub, icp_args, scale_range, final_mm):
    """ICP-refine each RANSAC hypothesis on the model subset ``sub``; list of result dicts."""
    out = []
    for h in hyps:  # a handful of candidates
        try:
            tr, iinfo = icp(pm[sub], ps, h.transform, source_normals=nm[sub], **icp_args)
        except ShapespaceError:
            continue
        if not scale_range[0] * 0.9 <= tr.scale <= scale_range[1] * 1.1:
            continue
        out.append({"ransac_inliers": h.n_inliers, "surface_score": h.score, "icp": iinfo,
                    "inlier_fraction": _inlier_fraction(tr, pm, nm, tree_s, ns, final_mm),
                    "transform": tr})
    return out


def _inlier_fraction(transform, points, normals, tree, target_normals, tol_mm, max_deg=45.0):
    """Fraction of transformed points within ``tol_mm`` of the tree with agreeing normals."""
    moved = transform.apply(points)
    dist, j = tree.query(moved, distance_upper_bound=tol_mm, workers=-1)
    hit = np.isfinite(dist)
    rn = transform.apply_vectors(normals)
    hit &= np.einsum("ij,ij->i", rn, target_normals[np.where(hit, j, 0)]) >= np.cos(np.radians(max_deg))
    return float(np.mean(hit))


def _interior_basis(points, normals, k, support_mm, max_offset, tree, rng):
    """Farthest-point sample of ``k`` indices among points with complete spin-image support."""
    cand = farthest_point_sampling(points, 3 * k, start=int(rng.integers(len(points))))
    off = support_offset(points, normals, cand, support_mm, tree)
    inner = cand[off < max_offset]
    if len(inner) < k // 2:
        inner = cand[np.argsort(off)[: k // 2]]
    return inner[farthest_point_sampling(points[inner], k)]
