"""The stages of a fit that do not depend on the model's kind: read, reduce, align, fit, detail, outputs, quality.

:func:`run` runs them in order on one :class:`FitContext`; the model kind's
part (the shape fit and the detail stage) is its
:class:`~shapespace.fitting.fitters.base.Fitter`'s. Each stage records its
seconds in ``ctx.timings``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..align.similarity import Similarity
from ..errors import ShapespaceError
from .energy import ScanTarget, scan_points_for_fit
from .result import FitResult
from .truncation import Truncation


@dataclass
class FitContext:
    """What the stages of one fit share; each stage fills in its part.

    Attributes
    ----------
    fitter : Fitter
        The model kind's fitter (:func:`~shapespace.fitting.fitters.fitter_for`).
    options : FitOptions
        The validated options.
    align : {"landmarks", "auto", "none"}
        The alignment method (``options.align`` with its default resolved).
    progress : callable(stage, done, total), optional
    scan : Scan
        The scan as read (read).
    to_units : float
        Scan units per mm (read).
    tau : Truncation
        tau in each frame (read).
    points, target, reduced, reduction
        The fit's points (m, 3) mm, their :class:`ScanTarget` in the scan
        frame, the :class:`ReducedScan` of a dense scan or None, and the
        report's reduction entry (reduce).
    weights : ndarray (n,) or None
        The fit's per-vertex weights (align).
    align_info : dict
        The report's alignment entry (align).
    landmark_names, scan_landmarks
        A landmark alignment's model landmark names and scan landmarks (k, 3) mm, else None.
    shape : ShapeFit
        The fitter's model fit (fit).
    fitted, template
        The fit on the model's mesh and on its template mesh (or None), model
        frame, after the detail stage when it ran (detail).
    timings, stats, energy : dict
        Seconds per stage, counts, energies (Eq. 12, scan mm^2): the result's.
    """

    fitter: object
    options: object
    align: str
    progress: object = None
    scan: object = None
    to_units: float = 1.0
    tau: Truncation | None = None
    points: np.ndarray | None = None
    target: ScanTarget | None = None
    reduced: object = None
    reduction: dict | None = None
    weights: np.ndarray | None = None
    align_info: dict = field(default_factory=dict)
    landmark_names: list | None = None
    scan_landmarks: np.ndarray | None = None
    shape: object = None
    fitted: np.ndarray | None = None
    template: np.ndarray | None = None
    timings: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)
    energy: dict = field(default_factory=dict)
    t0: float = 0.0

    @property
    def model(self):
        return self.fitter.model

    def report(self, stage: str, done: int, total: int) -> None:
        """Tell ``progress`` (if any) how far ``stage`` is."""
        if self.progress is not None:
            self.progress(stage, done, total)


def run(fitter, scan, landmarks, options, progress=None, name=None) -> tuple[FitResult, FitContext]:
    """The fit of ``fitter.model`` to ``scan``: every stage up to the result and its quality verdict.

    Parameters
    ----------
    fitter : Fitter
    scan : path, Scan or ndarray (m, 3)
    landmarks : path, ndarray (k, 3) or dict, optional
        Scan landmarks, scan units.
    options : FitOptions
        Validated (:meth:`FitOptions.validate`) for the model.
    progress : callable(stage, done, total), optional
    name : str, optional
        What an array scan is called.

    Returns
    -------
    FitResult
        Without ``timings["total"]`` (the workflow adds it).
    FitContext
        The stages' state, for the stages that follow (the head).
    """
    ctx = FitContext(fitter, options, options.resolved_align(landmarks is not None), progress)
    read(ctx, scan, name)
    reduce(ctx)
    pose = align(ctx, landmarks)
    fit_model(ctx, pose)
    detail(ctx)
    t = time.perf_counter()
    result = outputs(ctx)
    result.quality = quality(ctx, result)
    ctx.timings["outputs"] = time.perf_counter() - t
    return result, ctx


def as_scan(scan, units, name=None):
    """``scan`` as a :class:`~shapespace.io.scans.Scan`: read from a path, or an array's points."""
    from ..io.scans import Scan, read_scan
    if isinstance(scan, Scan):
        return scan
    if isinstance(scan, (str, Path)):
        return read_scan(scan, units=units)
    return Scan.from_arrays(scan, None, units, "<array>" if name is None else str(name))


def read(ctx: FitContext, scan, name=None) -> None:
    """Read the scan; tau's frames follow from its units."""
    ctx.t0 = time.perf_counter()
    ctx.scan = as_scan(scan, ctx.options.units, name)
    ctx.timings["read"] = time.perf_counter() - ctx.t0
    ctx.to_units = 1.0 / ctx.scan.scale_to_mm
    ctx.tau = Truncation(ctx.options.tau, ctx.to_units)


def reduce(ctx: FitContext) -> None:
    """The fit's points (the reduced scan when it is dense) and their :class:`ScanTarget`, shared by every stage."""
    from .reduction import reduction_spacing
    opts, tau = ctx.options, ctx.tau.scan_mm
    ctx.reduced, ctx.reduction, points, normals = fit_points(ctx.scan, ctx.model, tau, opts.reduce,
                                                             opts.n_scan_samples, opts.seed)
    if len(points) < 10:
        raise ShapespaceError(f"{ctx.scan.path}: only {len(points)} points, too few to fit")
    ctx.points = points
    # one k-d tree of the fit's points, shared by the alignment's start, the fit and the outputs;
    # a cloud sparser than the model's vertices gets distance-weighted normals (ScanTarget.normals)
    ctx.target = ScanTarget(points, normals, tree=None if ctx.reduced is None else ctx.reduced.tree,
                            sparse_mm=reduction_spacing(ctx.model, tau))
    ctx.timings["reduce"] = time.perf_counter() - ctx.t0 - ctx.timings["read"]


def fit_points(scan, model, tau, reduce, n_scan_samples, seed):
    """The points (m, 3) mm and normals a fit uses: the reduced scan when it is dense, else as before.

    Parameters
    ----------
    scan : Scan
    model : ShapeModel
    tau : float
        Truncation distance, scan mm (the reduction's spacing follows from it).
    reduce : bool or float
        :attr:`FitOptions.reduce <shapespace.options.FitOptions>`.
    n_scan_samples : int
        Surface samples of a mesh scan that is not reduced.
    seed : int
        Seed of the surface sampling.

    Returns
    -------
    reduced : ReducedScan or None
    entry : dict
        The report's reduction entry.
    points : ndarray (m, 3)
    normals : ndarray (m, 3) or None
    """
    from .reduction import not_reduced, reduce_scan, reduction_spacing
    if reduce is False or reduce is None:
        spacing = None
    elif reduce is True:
        spacing = reduction_spacing(model, tau)
    else:
        spacing = float(reduce)             # checked by FitOptions (and by reduce_scan)
    reduced = None if spacing is None else reduce_scan(scan, spacing)
    if reduced is not None:
        return reduced, reduced.report(), reduced.points, reduced.normals
    points, normals = scan_points_for_fit(scan, n_scan_samples, rng=seed)
    kind = "cloud" if scan.faces is None else "mesh"
    n_input = len(scan.points) if scan.faces is None else len(scan.faces)
    entry = {"reduced": False, "points_used": int(len(points))} if spacing is None else \
        not_reduced(spacing, n_input, len(points), kind)
    return None, entry, points, normals


def align(ctx: FitContext, landmarks) -> Similarity:
    """The initial alignment (model frame -> scan frame, mm), refined by ICP when asked; fills ``ctx.align_info``."""
    ctx.report("alignment", 0, 1)
    t = time.perf_counter()
    ctx.weights = ctx.fitter.weights()
    ctx.align_info = {"method": ctx.align}
    if ctx.align == "landmarks":
        pose = _landmark_pose(ctx, landmarks)
    elif ctx.align == "auto":
        from ..align.auto import auto_align
        # candidates are scored by the truncated energy at the fit's tau; the acceptance test is
        # relative to the part of the model the scan covers (half faces, cropped scans)
        pose, info = auto_align(ctx.fitter.alignment_vertices(), ctx.points, rng=ctx.options.seed,
                                tau_mm=ctx.tau.scan_mm)
        ctx.align_info["inlier_fraction"] = float(info.get("inlier_fraction", np.nan))
        ctx.align_info["relative_inlier_fraction"] = float(info.get("relative_inlier_fraction", np.nan))
        pose, extra = ctx.fitter.refine_automatic_pose(ctx, pose)
        ctx.align_info.update(extra)
    else:
        pose = Similarity.identity()
    ctx.timings["align"] = time.perf_counter() - t
    if ctx.align == "landmarks" and ctx.options.refine:
        t = time.perf_counter()
        from ..align.icp import icp
        pose, icp_info = icp(ctx.fitter.alignment_vertices(), ctx.points, init=pose, tau_mm=ctx.tau.scan_mm)
        ctx.align_info["icp_rms_mm"] = float(icp_info.get("rms_mm", np.nan))
        ctx.timings["refine"] = time.perf_counter() - t
    return pose


def _landmark_pose(ctx: FitContext, landmarks) -> Similarity:
    """The similarity of the model's mean landmarks onto the scan landmarks."""
    if landmarks is None:
        raise ShapespaceError("align='landmarks' needs scan landmarks (or use align='auto')")
    from ..align.auto import landmark_align
    from .landmarks import scan_landmarks
    model = ctx.model
    names, scan_lm = scan_landmarks(landmarks, model, ctx.options.model_landmarks, ctx.scan.scale_to_mm)
    mean_lm = model.landmark_positions(model.mean_, names)
    pose = landmark_align(mean_lm, scan_lm)
    ctx.align_info["landmarks"] = names
    ctx.align_info["landmark_rms_mm"] = float(np.sqrt(((pose.apply(mean_lm) - scan_lm) ** 2).sum(1).mean()))
    ctx.landmark_names, ctx.scan_landmarks = names, scan_lm
    return pose


def fit_model(ctx: FitContext, pose) -> None:
    """The fitter's model fit from ``pose`` (``ctx.shape``), and the nearest-neighbour queries of the whole fit."""
    ctx.stats["scan_points_used"] = int(len(ctx.points))
    t = time.perf_counter()
    ctx.shape = shape = ctx.fitter.fit_shape(ctx, pose)
    framed = shape.target.n_queries if shape.target is not ctx.target else 0
    ctx.stats["nn_queries"] = int(ctx.target.n_queries + framed)
    ctx.timings["fit"] = time.perf_counter() - t


def detail(ctx: FitContext) -> None:
    """The model's shape (``ctx.fitted``, ``ctx.template``), with the fitter's detail stage when asked for."""
    fitted = ctx.fitter.reconstruct(ctx.shape)           # with the fitted expression, when there is one
    if not ctx.options.detail:
        ctx.fitted, ctx.template = fitted, ctx.fitter.template(fitted)
        return
    t = time.perf_counter()
    ctx.report("detail", 0, 1)
    ctx.fitted, ctx.template = ctx.fitter.detail(ctx, ctx.shape, fitted)
    ctx.report("detail", 1, 1)
    ctx.timings["detail"] = time.perf_counter() - t


def outputs(ctx: FitContext) -> FitResult:
    """The result in the scan's own frame and units (distances in mm, exact to the whole scan)."""
    model, scan, pose, opts = ctx.model, ctx.scan, ctx.shape.pose, ctx.options
    fitted_mm = pose.apply(ctx.fitted)
    template_mm = pose.apply(ctx.template) if ctx.template is not None else np.empty((0, 3))
    # one distance query (one index of the scan) for both topologies
    if ctx.reduced is not None:
        all_distances = ctx.reduced.distance(np.vstack([fitted_mm, template_mm]))
    else:
        from ..geometry.triangles import surface_distance
        all_distances = surface_distance(np.vstack([fitted_mm, template_mm]), scan.points, scan.faces)
    to_units = ctx.to_units
    fitted = fitted_mm * to_units
    settings = {"align": ctx.align, "tau_mm": opts.tau, "box": opts.box, "max_level": opts.max_level,
                "start": opts.start, "samples": int(opts.samples), "gaussian": opts.gaussian,
                "detail": bool(opts.detail), "refine": opts.refine, "alignment": ctx.align_info}
    result = FitResult(
        kind=model.kind, vertices=fitted, vertices_model=ctx.fitted, faces=model.faces_,
        params=np.asarray(ctx.shape.params), transform=Similarity(to_units, np.eye(3), np.zeros(3)).compose(pose),
        distances=all_distances[:len(fitted_mm)], landmarks={n: fitted[i] for n, i in model.landmarks_.items()},
        energy=ctx.energy, timings=ctx.timings, stats=ctx.stats, settings=settings,
        scan={"path": scan.path, "units": scan.units, "units_inferred": scan.units_inferred,
              "scale_to_mm": scan.scale_to_mm, "points": int(len(scan.points)),
              "dropped_points": int(scan.dropped_points),
              "triangles": 0 if scan.faces is None else int(len(scan.faces)),
              "reduction": ctx.reduction},
        units=scan.units, scale_to_mm=scan.scale_to_mm, coverage_tau_mm=opts.tau)
    if ctx.template is not None:
        faces, landmarks = ctx.fitter.template_topology()
        template = template_mm * to_units
        result.template_vertices = template
        result.template_faces = faces
        result.template_distances = all_distances[len(fitted):]
        result.landmarks.update({n: template[i] for n, i in landmarks.items()})
    return result


def quality(ctx: FitContext, result: FitResult) -> dict:
    """The fit-quality verdict (:func:`~shapespace.fitting.quality.assess`)."""
    from .quality import assess
    names, model = ctx.landmark_names, ctx.model
    return assess(result, names, ctx.scan_landmarks,
                  None if names is None else model.landmark_positions(model.mean_, names))
