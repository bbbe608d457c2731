"""Initial alignment of a shape model onto a scan (paper, section 4.1).

Two ways: :func:`landmark_align` from corresponding landmarks, and
:func:`auto_align`, fully automatic, from spin-image correspondences,
RANSAC and robust ICP. Both return the similarity mapping model
coordinates onto scan coordinates.
"""
from __future__ import annotations

import hashlib
import threading
import time
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from shapespace.align.icp import icp
from shapespace.align.ransac import match_descriptors, ransac_similarity
from shapespace.align.similarity import Similarity, _as_points, fit_similarity
from shapespace.align.spin import (estimate_normals, farthest_point_sampling, spin_images,
                                   support_offset, voxel_downsample)
from shapespace.errors import ShapespaceError
from shapespace.options import DEFAULT_TAU_MM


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


@dataclass(frozen=True)
class AutoAlignSettings:
    """The tuning knobs of :func:`auto_align` (the defaults are the tuned values).

    Attributes
    ----------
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
        Scan matches per model spin image (and per mirrored one).
    scale_range : (float, float)
        Admissible scale of the model onto the scan (per scale factor).
    n_trials : int
        RANSAC samples.
    n_candidates : int
        Distinct RANSAC hypotheses refined by ICP and scored.
    icp_tau_mm, icp_trim, icp_iter : float, float, int
        ICP truncation distance (mm), trimmed fraction and iteration cap.
    icp_points : int
        Model points used by the final ICP (random subset of the downsampled model).
    final_mm : float
        Inlier distance of the acceptance test, mm.
    min_inlier_fraction : float
        Accept a candidate bringing at least this fraction of the model
        points within ``final_mm`` of the scan.
    max_offset : float
        Model spin-image basis points are drawn from where
        :func:`~shapespace.align.spin.support_offset` is below this (away
        from the model's border, where the support would be truncated).
    tau_mm : float
        Truncation distance of the candidates' energy and the coverage
        radius, mm (the fit's tau).
    min_overlap, min_relative_inliers : float
        Or accept a candidate with at least ``min_overlap`` of the model
        points as inliers that are at least ``min_relative_inliers`` of the
        covered ones.
    scale_bands : sequence of float
        Scale factors tried in turn; ``(1.0,)`` disables the scale search.
    candidate_points, candidate_iter : int
        Model points and iterations of each candidate's short ICP.
    guided : float in [0, 1]
        Share of the RANSAC samples drawn by guided sampling.
    confident_relative, edge : float
        Relative inlier fraction and margin from the ends of ``scale_range``
        (a factor) that end the scale search early.
    """

    spacing_mm: float = 4.0
    support_mm: float = 40.0
    bin_mm: float = 5.0
    n_model_basis: int = 200
    scan_basis_mm: float = 8.0
    max_scan_basis: int = 2000
    matches_per_point: int = 3
    scale_range: tuple = (0.7, 1.4)
    n_trials: int = 10000
    n_candidates: int = 6
    icp_tau_mm: float = DEFAULT_TAU_MM
    icp_trim: float = 0.9
    icp_points: int = 1500
    icp_iter: int = 40
    final_mm: float = 3.0
    min_inlier_fraction: float = 0.3
    max_offset: float = 0.2
    tau_mm: float = DEFAULT_TAU_MM
    min_overlap: float = 0.1
    min_relative_inliers: float = 0.5
    scale_bands: tuple = (1.0, 2.0, 0.5)
    candidate_points: int = 300
    candidate_iter: int = 10
    guided: float = 0.75
    confident_relative: float = 0.5
    edge: float = 1.15

    def icp_args(self) -> dict:
        """Keyword arguments of :func:`~shapespace.align.icp.icp` shared by all its calls here."""
        return dict(method="plane", tau_mm=self.icp_tau_mm, trim=self.icp_trim, tol_deg=1e-3,
                    tol_mm=1e-2, workers=1)

    def accepts(self, m: dict) -> bool:
        """Whether a candidate's metrics (see :func:`_metrics`) pass the acceptance test."""
        return bool(m["inlier_fraction"] >= self.min_inlier_fraction
                    or (m["inlier_fraction"] >= self.min_overlap
                        and m["relative_inlier_fraction"] >= self.min_relative_inliers))

    def confident(self, best: dict) -> bool:
        """Whether an accepted candidate ends the scale search.

        Most of the covered model must lie on the scan, and the pose must not be at the edge of its
        factor's scale range (a smooth patch of neck or chest can take a small model; a face twice
        the model's size half-matches a model 1.3 times it).
        """
        lo, hi = self.scale_range[0] * self.edge, self.scale_range[1] / self.edge
        return (best["relative_inlier_fraction"] >= self.confident_relative
                and lo <= best["transform"].scale <= hi)


#: candidates whose RANSAC surface score is below this share of the best one's get no ICP
#: (far fewer model points on the scan than the best: not worth it)
_MIN_SCORE_RATIO = 0.3


def auto_align(model_points, scan_points, model_normals=None, scan_normals=None, rng=None, *,
               settings: AutoAlignSettings | None = None, **overrides):
    """Automatic similarity alignment of a model onto a scan.

    Pipeline: both clouds are voxel-downsampled to ``spacing_mm`` (uniform
    density for comparable spin images) and given normals (PCA, consistently
    oriented along the surface, unless given). Spin images at
    ``n_model_basis`` farthest-point model samples, and their mirror images
    (the same points with reversed normals: whether a scan's normals point
    out of the face or into it is a guess, and a wrong guess mirrors every
    spin image), are matched to spin images at scan points about
    ``scan_basis_mm`` apart. RANSAC over 3-point samples of one orientation
    gives ``n_candidates`` distinct pose hypotheses; each is refined by a
    short trimmed point-to-plane ICP on ``candidate_points`` model points and
    scored by the truncated energy of the paper's Eq. 12, the mean over the
    model points of ``min(d, tau)^2`` (``d``: distance to the scan, ``tau``
    where the normals disagree). The candidate of least energy among those
    that pass the acceptance test is refined by ICP on all working model
    points.

    Acceptance is relative to what the scan covers, so that a half face or a
    cropped scan can pass: a candidate passes when at least
    ``min_inlier_fraction`` of the model points lie within ``final_mm`` of
    the scan (with agreeing normals), or when at least ``min_overlap`` do
    and they are at least ``min_relative_inliers`` of the model points
    within ``tau_mm`` of the scan (the part of the model the scan covers).
    Distances of the energy and the tests are in model units (divided by
    the candidate's scale), so candidates at different scales compare fairly.

    RANSAC samples are mostly guided (``guided``): a first correspondence,
    then two that agree with it and with each other in their point pair
    features (:func:`~shapespace.align.ransac.pair_consistency`), which
    makes all-correct triples common even when few matches are right
    (a half face).

    The scale search: spin images are not scale invariant, so the scan is
    tried at the scale factors ``scale_bands`` in turn (the scan divided by
    the factor, each factor covering ``scale_range`` around it), stopping
    at the first factor whose best accepted candidate is confident
    (:meth:`AutoAlignSettings.confident`); otherwise the accepted candidate
    of least energy over all factors wins. The default (1, 2, 0.5) finds
    faces 0.35 to 2.8 times the model's size; the usual case costs one factor.

    Parameters
    ----------
    model_points : array_like, shape (n, 3)
        Model surface points (e.g. mean-face vertices), mm.
    scan_points : array_like, shape (m, 3)
        Scan points, mm; may contain hair, neck, shoulders, holes, noise,
        or only part of the face.
        Should be at least as dense as ``spacing_mm`` (sample a coarse mesh).
    model_normals, scan_normals : array_like, shape (n, 3) and (m, 3), optional
        Unit normals (model: outward); estimated from the points when None.
        The scan's may point either way (both are tried).
    rng : numpy.random.Generator or int, optional
        Randomness for RANSAC (seed for reproducibility).
    settings : AutoAlignSettings, optional
        The tuning knobs (default: ``AutoAlignSettings()``).
    **overrides
        Fields of :class:`AutoAlignSettings` replacing those of ``settings``
        (e.g. ``tau_mm=tau``).

    Returns
    -------
    Similarity
        Transform model -> scan.
    dict
        ``time_s``, ``timings_s`` (per stage), ``n_model``/``n_scan``
        (working points), ``n_scan_basis``, ``n_correspondences``,
        ``ransac`` counts, ``candidates`` (per candidate: scale factor,
        normal sign, ransac inliers, surface score, ICP info, energy,
        inlier fraction, coverage, relative inliers, accepted), ``chosen``,
        ``scale_band``, ``inlier_fraction``, ``coverage``,
        ``relative_inlier_fraction``, ``energy``, ``icp``.

    Raises
    ------
    ShapespaceError
        Bad input, or no candidate passes the acceptance test (the message
        is :func:`no_pose_message`'s).
    TypeError
        An override that is not a field of :class:`AutoAlignSettings`.
    """
    t0 = time.perf_counter()
    s = replace(AutoAlignSettings() if settings is None else settings, **overrides)
    rng = np.random.default_rng(rng)
    side = _model_side(model_points, model_normals, s)          # model descriptors (cached)
    scan = _as_points(scan_points, "scan points")
    t1 = time.perf_counter()
    timings = {"model": t1 - t0, "prepare": 0.0, "spin_images": 0.0, "ransac": 0.0, "candidates": 0.0}
    # correspondences, RANSAC, candidate refinement and acceptance, per scale factor
    best, candidates, bands = _search_scale_bands(side, scan, scan_normals, rng, s, timings)
    t2 = time.perf_counter()
    band = best["scale_band"]
    work = bands[band]
    final, finfo, metrics = _refine_best(best, side, work, rng, s)
    final = Similarity(band, np.eye(3), np.zeros(3)).compose(final)
    t3 = time.perf_counter()
    timings["icp"] = t3 - t2
    info = {
        "time_s": t3 - t0,
        "timings_s": timings,
        "n_model": int(len(side["points"])),
        "n_scan": int(len(work["points"])),
        "n_scan_basis": work["n_scan_basis"],
        "n_correspondences": work["n_correspondences"],
        "ransac": work["ransac"],
        "candidates": [{k: v for k, v in c.items() if k != "transform"} for c in candidates],
        "chosen": next(i for i, c in enumerate(candidates) if c is best),
        "scale_band": band,
        **metrics,
        "icp": finfo,
    }
    return final, info


def _search_scale_bands(side, scan, scan_normals, rng, s: AutoAlignSettings, timings: dict):
    """Candidates of each scale factor in turn until a confident one; the best accepted.

    Returns the best accepted candidate, all candidates (list of dict) and the scan working set of
    each factor tried (dict factor -> dict). Raises the :func:`no_pose_message` error when no
    candidate is accepted.
    """
    candidates, bands, failures = [], {}, []
    best = None
    for band in s.scale_bands:  # one to three scale factors
        band = float(band)
        try:
            work, found = _band_candidates(side, scan / band, scan_normals, rng, s, timings)
        except ShapespaceError as exc:
            failures.append(f"x{band:g}: {exc}")
            continue
        for c in found:
            c["scale_band"] = band
        candidates.extend(found)
        bands[band] = work
        accepted = [c for c in candidates if c["accepted"]]
        if accepted:
            best = min(accepted, key=lambda c: c["energy"])
            if s.confident(best):
                break
    if best is None:
        if not candidates:
            detail = "; ".join(failures) if failures else "no candidate pose"
            raise ShapespaceError(no_pose_message(f"RANSAC: {detail}" if failures else detail))
        top = max(candidates, key=lambda c: (c["inlier_fraction"], c["relative_inlier_fraction"]))
        raise ShapespaceError(no_pose_message(
            f"best inlier fraction {top['inlier_fraction']:.2f} < {s.min_inlier_fraction:g}, "
            f"{top['relative_inlier_fraction']:.2f} of the covered part < {s.min_relative_inliers:g}"))
    return best, candidates, bands


def _refine_best(best: dict, side: dict, work: dict, rng, s: AutoAlignSettings):
    """Final ICP of the chosen candidate on up to ``icp_points`` model points.

    Returns the transform (in the candidate's scale factor's frame), the ICP info and the metrics
    (see :func:`_metrics`); the candidate itself when the longer ICP fails or raises the energy.
    """
    pm, nm = side["points"], side["normals"]
    ps, ns_h, tree_s = work["points"], work["normals"] * best["sign"], work["tree"]
    sub = rng.choice(len(pm), size=min(s.icp_points, len(pm)), replace=False)
    keep = {k: best[k] for k in ("energy", "inlier_fraction", "coverage", "relative_inlier_fraction")}
    try:
        final, finfo = icp(pm[sub], ps, best["transform"], source_normals=nm[sub], target_normals=ns_h,
                           target_tree=tree_s, max_iter=s.icp_iter, **s.icp_args())
        metrics = _metrics(final, pm, nm, tree_s, ns_h, s.final_mm, s.tau_mm)
    except ShapespaceError as exc:
        final, finfo, metrics = best["transform"], {"error": str(exc)}, keep
    if metrics["energy"] > keep["energy"]:
        final, metrics = best["transform"], keep  # the longer ICP made it worse
    return final, finfo, metrics


def no_pose_message(detail: str) -> str:
    """The one message for a failed automatic alignment, whichever stage failed."""
    from shapespace.errors import input_name
    return (f"automatic alignment found no consistent pose ({detail}); give scan landmarks instead "
            f"(at least 3 named points; {input_name('landmarks')})")


_MODEL_CACHE: dict = {}
_CACHE_LOCK = threading.Lock()   # batch fits may align in threads


def _model_side(points, normals, s: AutoAlignSettings) -> dict:
    """Downsampled model, normals, spin-image basis and descriptors (cached: fits reuse a model)."""
    pts = _as_points(points, "model points")
    h = hashlib.blake2b(np.ascontiguousarray(pts).tobytes(), digest_size=16)
    if normals is not None:
        h.update(np.ascontiguousarray(np.asarray(normals, dtype=np.float64)).tobytes())
    key = (h.hexdigest(), float(s.spacing_mm), float(s.support_mm), float(s.bin_mm),
           int(s.n_model_basis), float(s.max_offset))
    with _CACHE_LOCK:
        if key in _MODEL_CACHE:
            return _MODEL_CACHE[key]
    pm, nm = _prepare(pts, normals, s.spacing_mm, "model", 16)
    tree_m = cKDTree(pm)
    basis = _interior_basis(pm, nm, s.n_model_basis, s.support_mm, s.max_offset, tree_m, None)
    desc = spin_images(pm, nm, basis, s.support_mm, s.bin_mm, tree=tree_m)
    # the mirror image along beta is the spin image of the same point with its normal reversed
    both = np.concatenate([desc, desc[:, :, ::-1]])
    side = {"points": pm, "normals": nm, "basis": basis, "descriptors": both}
    with _CACHE_LOCK:
        if len(_MODEL_CACHE) >= 8:
            _MODEL_CACHE.pop(next(iter(_MODEL_CACHE)))
        _MODEL_CACHE[key] = side
    return side


def _band_candidates(side: dict, scan, scan_normals, rng, s: AutoAlignSettings, timings: dict):
    """Scan working set and scored, ICP-refined RANSAC candidates for one scale factor."""
    t0 = time.perf_counter()
    pm, nm = side["points"], side["normals"]
    ps, ns = _prepare(scan, scan_normals, s.spacing_mm, "scan", 16)
    tree_s = cKDTree(ps)
    t1 = time.perf_counter()
    basis_s, src_i, dst_i, signs, distinct = _correspondences(side, ps, ns, tree_s, rng, s)
    t2 = time.perf_counter()
    verify = rng.choice(len(pm), size=min(300, len(pm)), replace=False)
    try:
        hyps, rinfo = ransac_similarity(
            pm[src_i], ps[dst_i], rng, src_normals=nm[src_i], dst_normals=ns[dst_i],
            weights=distinct**2, n_trials=s.n_trials, scale_range=s.scale_range,
            inlier_mm=2.0 * s.bin_mm, verify_points=pm[verify], verify_normals=nm[verify],
            verify_tree=tree_s, verify_target_normals=ns, verify_mm=s.final_mm,
            top_k=s.n_candidates, signs=signs, guided=s.guided,
        )
    finally:
        timings["prepare"] += t1 - t0
        timings["spin_images"] += t2 - t1
        timings["ransac"] += time.perf_counter() - t2
    t3 = time.perf_counter()
    out = _refined_candidates(hyps, side, ps, ns, tree_s, rng, s)
    timings["candidates"] += time.perf_counter() - t3
    work = {"points": ps, "normals": ns, "tree": tree_s, "n_scan_basis": int(len(basis_s)),
            "n_correspondences": int(len(src_i)), "ransac": rinfo}
    return work, out


def _correspondences(side: dict, ps, ns, tree_s, rng, s: AutoAlignSettings):
    """Spin-image matches of the model (and its mirror images) onto a scan working set.

    Returns the scan basis indices, the matched model and scan point indices (c,), the normal
    sign of each match (c,) (-1: a mirrored model spin image) and its distinctiveness (c,).
    """
    basis_m = side["basis"]
    basis_s = voxel_downsample(ps, s.scan_basis_mm)
    if len(basis_s) > s.max_scan_basis:
        basis_s = np.sort(rng.choice(basis_s, size=s.max_scan_basis, replace=False))
    desc_s = spin_images(ps, ns, basis_s, s.support_mm, s.bin_mm, tree=tree_s)
    mi, sj, distinct = match_descriptors(side["descriptors"], desc_s, k=s.matches_per_point)
    mirrored = mi >= len(basis_m)
    src_i, dst_i = basis_m[mi % len(basis_m)], basis_s[sj]
    signs = np.where(mirrored, -1, 1)
    return basis_s, src_i, dst_i, signs, distinct


def _refined_candidates(hyps, side: dict, ps, ns, tree_s, rng, s: AutoAlignSettings) -> list:
    """Each RANSAC hypothesis refined by a short ICP, scored by :func:`_metrics` and tested."""
    pm, nm = side["points"], side["normals"]
    sub = rng.choice(len(pm), size=min(s.candidate_points, len(pm)), replace=False)
    out = []
    best_score = max((h.score for h in hyps), default=0.0)
    for h in hyps:  # a handful of candidates
        if h.score < _MIN_SCORE_RATIO * best_score:
            continue
        ns_h = ns * h.sign
        try:
            tr, iinfo = icp(pm[sub], ps, h.transform, source_normals=nm[sub], target_normals=ns_h,
                            target_tree=tree_s, max_iter=s.candidate_iter, **s.icp_args())
        except ShapespaceError:
            continue
        if not s.scale_range[0] * 0.9 <= tr.scale <= s.scale_range[1] * 1.1:
            continue
        m = _metrics(tr, pm, nm, tree_s, ns_h, s.final_mm, s.tau_mm)
        m["accepted"] = s.accepts(m)
        out.append({"sign": int(h.sign), "ransac_inliers": h.n_inliers, "surface_score": h.score,
                    "icp": iinfo, **m, "transform": tr})
    return out


def _metrics(transform, points, normals, tree, target_normals, tol_mm, tau_mm, max_deg=45.0):
    """Energy, inlier fraction, coverage and relative inlier fraction of a pose (see auto_align).

    Distances are measured in model units (divided by the pose's scale), so that poses at
    different scales compare fairly.
    """
    moved = transform.apply(points)
    s = transform.scale
    dist, j = tree.query(moved, distance_upper_bound=tau_mm * s, workers=1)
    dist = dist / s
    near = np.isfinite(dist)
    rn = transform.apply_vectors(normals)
    agree = np.einsum("ij,ij->i", rn, target_normals[np.where(near, j, 0)]) >= np.cos(np.radians(max_deg))
    d = np.where(near & agree, dist, tau_mm)
    inl = float(np.mean(near & agree & (dist <= tol_mm)))
    cov = float(np.mean(near))
    return {"energy": float(np.mean(d**2)), "inlier_fraction": inl, "coverage": cov,
            "relative_inlier_fraction": inl / cov if cov > 0 else 0.0}


def _interior_basis(points, normals, k, support_mm, max_offset, tree, rng):
    """Farthest-point sample of ``k`` indices among points with complete spin-image support.

    ``rng`` None starts the sampling at point 0 (deterministic, so it can be cached).
    """
    start = 0 if rng is None else int(rng.integers(len(points)))
    cand = farthest_point_sampling(points, 3 * k, start=start)
    off = support_offset(points, normals, cand, support_mm, tree)
    inner = cand[off < max_offset]
    if len(inner) < k // 2:
        inner = cand[np.argsort(off)[: k // 2]]
    return inner[farthest_point_sampling(points[inner], k)]
