"""``shapespace.fit``: initial alignment, then the model's optimizer, then the outputs."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..align.similarity import Similarity
from ..errors import ShapespaceError, input_name
from .energy import ScanTarget, scan_points_for_fit
from .result import FitResult

#: the authors' 8 alignment landmarks, by name (subject's right first)
DEFAULT_LANDMARKS = ("right_eye_outer", "right_eye_inner", "left_eye_inner", "left_eye_outer",
                     "nose_tip", "mouth_right", "mouth_left", "chin")


def _as_scan(scan, units, name=None):
    from ..io.scans import Scan, read_scan
    if isinstance(scan, Scan):
        return scan
    if isinstance(scan, (str, Path)):
        return read_scan(scan, units=units)
    return Scan.from_arrays(scan, None, units, "<array>" if name is None else str(name))


def _scan_landmarks(landmarks, model, model_landmarks, scale_to_mm):
    """Resolve scan landmarks (in the scan's units) to (model landmark names, (k, 3) positions in mm)."""
    names = None
    if isinstance(landmarks, (str, Path)):
        from ..io.landmarks import read_landmarks
        names, pts = read_landmarks(landmarks)
        pts = pts * scale_to_mm
        source = str(landmarks)
    elif isinstance(landmarks, dict):
        names = list(landmarks)
        pts = np.asarray([landmarks[n] for n in names], dtype=np.float64).reshape(-1, 3) * scale_to_mm
        source = "landmarks"
    else:
        pts = np.asarray(landmarks, dtype=np.float64) * scale_to_mm
        source = "landmarks"
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ShapespaceError(f"{source}: landmarks must be (k, 3) points, got {pts.shape}")
    if model_landmarks is not None:
        model_names = [str(n) for n in model_landmarks]
        if len(model_names) != len(pts):
            raise ShapespaceError(
                f"{source}: {len(pts)} scan landmarks for {len(model_names)} model landmarks")
    elif names is not None and all(n in model.landmarks_ for n in names):
        model_names = names
    elif names is not None and not all(n.isdigit() for n in names):
        unknown = [n for n in names if n not in model.landmarks_]
        raise ShapespaceError(
            f"{source}: landmark {unknown[0]!r} is not a landmark of the model; rename it or give "
            f"model_landmarks ({input_name('model_landmarks')}; e.g. {','.join(DEFAULT_LANDMARKS[:3])},...)")
    elif len(pts) == len(DEFAULT_LANDMARKS) and all(n in model.landmarks_ for n in DEFAULT_LANDMARKS):
        model_names = list(DEFAULT_LANDMARKS)
    else:
        raise ShapespaceError(
            f"{source}: cannot tell which model landmarks the {len(pts)} scan landmarks are: "
            f"name them in the file or give model_landmarks ({input_name('model_landmarks')}; default order: "
            f"{','.join(DEFAULT_LANDMARKS)})")
    model.landmark_index(model_names)   # clear error for unknown names
    if len(pts) < 3:
        raise ShapespaceError(f"{source}: need at least 3 landmarks for an alignment, got {len(pts)}")
    if not np.all(np.isfinite(pts)):
        raise ShapespaceError(f"{source}: landmarks contain NaN or infinite values")
    sv = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
    if sv[0] == 0 or sv[1] < 1e-6 * sv[0]:
        raise ShapespaceError(f"{source}: the scan landmarks are collinear or coincide (degenerate alignment)")
    return model_names, pts


def fit(model, scan, landmarks=None, align: str = "landmarks", tau: float = 10.0, box: float = 1.0,
        max_level=None, samples: int = 50, model_landmarks=None, units=None, gaussian: float = 0.0,
        refine: bool = False, gauss_newton: int = 30, max_evals=None,
        n_scan_samples: int = 80000, seed: int = 0, detail: bool = True, start: str = "global",
        progress=None, name=None, reduce=True, head: bool = False, arkit: bool = False,
        head_components: int = 0, texture=True, texture_size: int = 2048) -> FitResult:
    """Fit a shape model to a scan (paper Sec. 4).

    Parameters
    ----------
    model : PCAModel or WaveletModel
    scan : path, Scan or ndarray (m, 3)
        Point cloud or mesh (PLY, OBJ, OFF, STL, XYZ/TXT, VTK legacy).
    landmarks : path or ndarray (k, 3) or dict, optional
        Scan landmarks (k >= 3), for ``align="landmarks"``, in the scan's
        units (a file's landmarks in the scan file's units).
    align : {"landmarks", "auto", "none"}
        Initial alignment: from landmarks (then refined by robust ICP when
        ``refine``), automatic (spin images + RANSAC + ICP), or none (the
        scan is already in model coordinates).
    tau : float
        Truncation distance of Eq. 12, in scan millimetres (the model frame
        differs from the scan's by the alignment's scale; energies in the
        result are in scan mm^2 too).
    box : float
        Hyper-box prior ``|s_i| <= box * sigma_i`` (Eq. 14).
    max_level : int, optional
        Wavelet model: finest level fitted.
    samples : int
        Wavelet model: values sampled per coefficient component.
    model_landmarks : sequence of str, optional
        Names of the model landmarks matching the scan landmarks, in order.
    units : {"mm", "cm", "m"}, optional
        Scan units (inferred from its size when None, for files and arrays
        alike; always reported).
    gaussian : float
        Weight of an optional Gaussian prior (global model), 0 = off.
    refine : bool
        Refine a landmark alignment by robust ICP of the mean onto the scan.
    gauss_newton : int
        Global model: iterations of the bounded Gauss-Newton stage (shape and,
        unless ``align="none"``, a pose correction; see
        :func:`~shapespace.fitting.global_fit.fit_global_gauss_newton`); 0 skips
        it, and L-BFGS-B alone then fits the shape (the paper's fit).
    max_evals : int, optional
        Global model: energy evaluations allowed to L-BFGS-B (its line
        search may exceed them by one or two). Default: 1000 (the authors'
        budget) when ``gauss_newton`` is 0, the paper's fit by L-BFGS-B
        alone; none after the Gauss-Newton stage, which minimises the same
        model of the distance, bounded by the same box (a polish of 5
        evaluations changed the errors of ``shapespace bench clean`` by
        1.5 % at most, either way, at 6 to 10 nearest-neighbour passes);
        5 when a ``gaussian`` prior is asked for, which only L-BFGS-B
        minimises.
    n_scan_samples : int
        A mesh scan is represented by this many surface samples plus its vertices
        (unless it is reduced).
    reduce : bool or float
        Reduce a scan denser than the fit can use to one point per voxel
        (:mod:`~shapespace.fitting.reduction`; the spacing follows from the
        model's vertex spacing and ``tau``, or is this many mm); the report's
        ``scan.reduction`` says what was done. Distances stay exact to the
        whole scan. False fits every point.
    seed : int
        Seed of the surface sampling and RANSAC.
    start : {"global", "mean"}
        Wavelet model: where the local fit starts. ``"global"`` (default,
        for a model with a global part, :attr:`WaveletModel.global_`): a fit
        of the global part (the Gauss-Newton stage of the global model,
        shape and pose, box ``box``) is mapped to the grid; the local fit
        starts there and is pulled towards it with weight
        ``START_ANCHOR`` (see :func:`~shapespace.fitting.local_fit.fit_local`'s
        ``anchor``), so that the scan moves the surface along its normal
        but features do not slide. ``"mean"``: the paper's local fit, from
        the mean without a pull. A model without a global part always
        starts from the mean (``stats["start"]`` says which).
    detail : bool
        Add the detail stage after the model fit: a small, regularised
        displacement along the normal where the scan is close and
        normal-compatible (:mod:`~shapespace.fitting.detail`); False gives the
        paper's plain fit (the model's shape, ``params`` reconstructed).
    name : str, optional
        What error messages and the report call an array scan (default
        ``"<array>"``; a file is named by its path).
    progress : callable(stage, done, total), optional
        Called with the stage's name ("alignment", "global fit",
        "level k of 0..L", "head") and how much of it is done.
    head : bool
        Complete the fit to the model's whole head (:attr:`FitResult.head`;
        the model must have a head asset, see
        :mod:`shapespace.head.completion`): the fitted face, the most likely
        rest of the head given it, following the scan beyond the face within tau.
    arkit : bool
        The head's expressions under ARKit's names (51 of ARKit's 52; ICT has no tongueOut).
    head_components : int
        Global models: also the head's change along this many leading
        components (``Head.identity_deltas``).
    texture : bool or ColourSource
        With ``head``: bake the scan's colours onto the head's UV layout
        (``Head.textures``; :mod:`shapespace.head.texture`). True reads them
        from the scan file (vertex colours, or a texture through its UVs); a
        :class:`~shapespace.io.scan_colours.ColourSource` gives them (scan
        units and frame); False skips it. A scan without colour gives no
        texture, and the report says so.
    texture_size : int
        Width and height of each baked texture, texels.

    Returns
    -------
    FitResult
        Fitted mesh, landmarks and transform in the scan's own frame and
        units (``result.units``); distances and energies in millimetres.
    """
    if align not in ("landmarks", "auto", "none"):
        raise ShapespaceError(f"align must be 'landmarks', 'auto' or 'none', got {align!r}")
    if not tau > 0:
        raise ShapespaceError(f"tau must be > 0 mm, got {tau}")
    if not box > 0:
        raise ShapespaceError(f"box must be > 0, got {box}")
    if int(samples) < 2:
        raise ShapespaceError(f"samples must be >= 2, got {samples}")
    if start not in ("global", "mean"):
        raise ShapespaceError(f"start must be 'global' or 'mean', got {start!r}")
    if max_evals is not None and int(max_evals) < 0:
        raise ShapespaceError(f"max_evals must be >= 0, got {max_evals}")
    if head:
        model.require_head()
    if max_level is not None:
        top = int(np.max(model.levels_of_coef_)) if hasattr(model, "levels_of_coef_") else None
        if top is None:
            raise ShapespaceError("max_level applies to wavelet models only")
        if not 0 <= int(max_level) <= top:
            raise ShapespaceError(f"max_level must be within 0..{top} for this model, got {max_level}")
    timings = {}
    t0 = time.perf_counter()
    scan_obj = _as_scan(scan, units, name)
    timings["read"] = time.perf_counter() - t0
    reduced, reduction, points, normals = _fit_points(scan_obj, model, tau, reduce, n_scan_samples, seed)
    if len(points) < 10:
        raise ShapespaceError(f"{scan_obj.path}: only {len(points)} points, too few to fit")
    # one k-d tree of the fit's points, shared by the alignment's start, the fit and the outputs
    # a cloud sparser than the model's vertices gets distance-weighted normals (ScanTarget.normals)
    from .reduction import reduction_spacing
    scan_target = ScanTarget(points, normals, tree=None if reduced is None else reduced.tree,
                             sparse_mm=reduction_spacing(model, tau))
    timings["reduce"] = time.perf_counter() - t0 - timings["read"]

    # ---- initial alignment (model -> scan) -------------------------------
    if progress is not None:
        progress("alignment", 0, 1)
    t1 = time.perf_counter()
    mean = model.mean_
    weights = fit_weights(model)
    align_info = {"method": align}
    names = scan_lm = None          # the scan landmarks of a landmark alignment (mm)
    if align == "landmarks":
        if landmarks is None:
            raise ShapespaceError("align='landmarks' needs scan landmarks (or use align='auto')")
        from ..align.auto import landmark_align
        names, scan_lm = _scan_landmarks(landmarks, model, model_landmarks, scan_obj.scale_to_mm)
        transform = landmark_align(model.landmark_positions(mean, names), scan_lm)
        align_info["landmarks"] = names
        align_info["landmark_rms_mm"] = float(np.sqrt(((transform.apply(
            model.landmark_positions(mean, names)) - scan_lm) ** 2).sum(1).mean()))
    elif align == "auto":
        from ..align.auto import auto_align
        # candidates are scored by the truncated energy at the fit's tau; the acceptance test is
        # relative to the part of the model the scan covers (half faces, cropped scans)
        transform, info = auto_align(_fit_vertices(model), points, rng=seed, tau_mm=tau)
        align_info["inlier_fraction"] = float(info.get("inlier_fraction", np.nan))
        align_info["relative_inlier_fraction"] = float(info.get("relative_inlier_fraction", np.nan))
        if model.kind == "pca" and gauss_newton > 0:
            transform, align_info["start_scale"] = _auto_start_by_energy(
                model, scan_target, transform, tau, box, weights)
    else:
        transform = Similarity.identity()
    timings["align"] = time.perf_counter() - t1
    if align == "landmarks" and refine:
        t2 = time.perf_counter()
        from ..align.icp import icp
        transform, icp_info = icp(_fit_vertices(model), points, init=transform, tau_mm=tau)
        align_info["icp_rms_mm"] = float(icp_info.get("rms_mm", np.nan))
        timings["refine"] = time.perf_counter() - t2

    # ---- energy minimisation ----------------------------------------------------
    # tau and the energies are in scan millimetres
    stats = {"scan_points_used": int(len(points))}
    energy = {}
    fit_nearest = None      # the model fit's last nearest scan points, when measured at its answer
    t3 = time.perf_counter()
    if model.kind == "pca":
        # in the scan frame: shape and pose by bounded Gauss-Newton on re-linearised
        # correspondences; L-BFGS-B on the same distance model at that pose when asked for
        from .global_fit import fit_global, fit_global_gauss_newton
        if progress is not None:
            progress("global fit", 0, 2)
        target = scan_target
        aligned = transform
        params, transform, gn = fit_global_gauss_newton(
            model, target, transform, tau=tau, box=box, weights=weights,
            iterations=gauss_newton, fit_pose=align != "none")
        # Eq. 12 at the mean and the alignment: the Gauss-Newton stage's first measurement
        energy["initial"] = gn["initial_energy"] if gn["initial_energy"] is not None else \
            target.energy(aligned.apply(mean), tau, weights)
        if progress is not None:
            progress("global fit", 1, 2)
        evals = _lbfgsb_evaluations(max_evals, gauss_newton, gaussian)
        if evals > 0:
            params, info = fit_global(model, target, tau=tau, box=box, gaussian=gaussian,
                                      max_evals=evals, weights=weights, init=params, pose=transform)
            energy["lbfgsb"] = energy["final"] = info["energy"]
        else:
            info = {"evaluations": 0}
            fit_nearest = gn["nearest"]
            e = gn["energy"]
            energy["gauss_newton"] = energy["final"] = (
                e if e is not None else target.energy(transform.apply(model.reconstruct(params)), tau, weights))
        stats.update(gauss_newton_iterations=gn["iterations"], evaluations=info["evaluations"])
        if progress is not None:
            progress("global fit", 2, 2)
    else:
        # in the model frame, where distances are scan distances divided by the scale
        from .local_fit import COARSE_SWEEPS, fit_local
        init, anchor, sweeps = None, 0.0, COARSE_SWEEPS
        if start == "global" and getattr(model, "global_", None) is not None:
            init, transform = _global_start(model, scan_target, transform, tau, box, gauss_newton,
                                            align != "none", stats)
            anchor, sweeps = START_ANCHOR, START_SWEEPS
            stats["start"]["coarse_sweeps"] = sweeps
        else:
            stats["start"] = {"from": "mean"}
        scale = transform.scale
        target = scan_target.in_frame(transform.inverse())
        energy["initial"] = target.energy(mean, tau / scale, weights) * scale ** 2
        cb = None if progress is None else (
            lambda done, total, lv, top: progress(f"level {lv} of 0..{top}", done, total))
        params, info = fit_local(model, target, tau=tau / scale, box=box, samples=int(samples),
                                 max_level=max_level, weights=weights, progress=cb, init=init,
                                 anchor=anchor, sweeps=sweeps)
        stats.update(batches=info["batches"], sampled_values=info["sampled_values"],
                     seconds_per_level=info["seconds_per_level"])
        for lv, e in enumerate(info["energy_per_level"]):
            energy[f"level{lv}"] = e * scale ** 2
        energy["final"] = info["energy"] * scale ** 2
    stats["nn_queries"] = int(scan_target.n_queries + (target.n_queries if target is not scan_target else 0))
    timings["fit"] = time.perf_counter() - t3
    fitted_model = model.reconstruct(params)
    template_model = model.to_template(fitted_model) if hasattr(model, "to_template") else None
    if detail:
        t5 = time.perf_counter()
        if progress is not None:
            progress("detail", 0, 1)
        fitted_model, template_model = _detail_stage(model, fitted_model, target, transform, weights, tau,
                                                     stats, energy, fit_nearest)
        if progress is not None:
            progress("detail", 1, 1)
        timings["detail"] = time.perf_counter() - t5

    # ---- outputs: in the scan's own frame and units (distances stay in mm) ----
    t4 = time.perf_counter()
    fitted_mm = transform.apply(fitted_model)
    template_mm = transform.apply(template_model) if template_model is not None else np.empty((0, 3))
    # one distance query (one index of the scan) for both topologies, exact to the whole scan
    if reduced is not None:
        all_distances = reduced.distance(np.vstack([fitted_mm, template_mm]))
    else:
        from ..geometry.triangles import surface_distance
        all_distances = surface_distance(np.vstack([fitted_mm, template_mm]), scan_obj.points, scan_obj.faces)
    distances = all_distances[:len(fitted_mm)]
    to_units = 1.0 / scan_obj.scale_to_mm
    to_scan = Similarity(to_units, np.eye(3), np.zeros(3)).compose(transform)
    fitted = fitted_mm * to_units
    settings = {"align": align, "tau_mm": tau, "box": box, "max_level": max_level, "start": start,
                "samples": int(samples), "gaussian": gaussian, "detail": bool(detail), "refine": refine, "alignment": align_info}
    result = FitResult(
        kind=model.kind, vertices=fitted, vertices_model=fitted_model, faces=model.faces_,
        params=np.asarray(params), transform=to_scan, distances=distances,
        landmarks={n: fitted[i] for n, i in model.landmarks_.items()},
        energy=energy, timings=timings, stats=stats, settings=settings,
        scan={"path": scan_obj.path, "units": scan_obj.units, "units_inferred": scan_obj.units_inferred,
              "scale_to_mm": scan_obj.scale_to_mm, "points": int(len(scan_obj.points)),
              "dropped_points": int(scan_obj.dropped_points),
              "triangles": 0 if scan_obj.faces is None else int(len(scan_obj.faces)),
              "reduction": reduction},
        units=scan_obj.units, scale_to_mm=scan_obj.scale_to_mm, coverage_tau_mm=tau)
    if hasattr(model, "to_template"):
        template = template_mm * to_units
        result.template_vertices = template
        result.template_faces = model.template_faces_
        result.template_distances = all_distances[len(fitted):]
        result.landmarks.update({n: template[i]
                                 for n, i in getattr(model, "template_landmarks_", {}).items()})
    from .quality import assess
    result.quality = assess(result, names, scan_lm,
                            None if names is None else model.landmark_positions(mean, names))
    timings["outputs"] = time.perf_counter() - t4
    if head:
        t5 = time.perf_counter()
        if progress is not None:
            progress("head", 0, 1)
        from ..head.build import complete_fit
        face = template_model if template_model is not None else fitted_model     # with its detail
        components = None
        k = min(int(head_components), model.n_params) if model.kind == "pca" else 0
        if k > 0:
            steps = [transform.scale * (model.std_[i] * model.components_[i]) @ transform.rotation.T
                     for i in range(k)]
            components = (steps, [f"PC{i + 1:02d}" for i in range(k)])
        # in the scan frame (mm), against the scan's points (the reduced ones for a dense scan)
        result.head = complete_fit(model, transform.apply(face), target=scan_target,
                                   to_target=Similarity.identity(), tau=tau, to_units=to_units, arkit=arkit,
                                   identity_components=components, units=scan_obj.units)
        timings["head"] = time.perf_counter() - t5
        if texture is not False and texture is not None:
            _bake_texture(result, scan, texture, tau * to_units, texture_size)
        if progress is not None:
            progress("head", 1, 1)
    timings["total"] = time.perf_counter() - t0
    return result


def _bake_texture(result, scan, texture, tau_units, size) -> None:
    """Bake the scan's colours onto ``result.head`` (in place); the report says where they came from."""
    t0 = time.perf_counter()
    source = texture
    if texture is True:
        from ..io.scan_colours import read_scan_colours
        source = read_scan_colours(scan) if isinstance(scan, (str, Path)) else None
    head = result.head
    if source is None:
        head.info["texture"] = "none: the scan has no colour (vertex colours or a texture)"
        return
    from ..head.texture import bake
    baked = bake(head, source, tau=tau_units, size=size)
    head.textures = baked["images"]
    head.info["texture"] = baked["info"]
    result.timings["texture"] = time.perf_counter() - t0


def _fit_points(scan, model, tau, reduce, n_scan_samples, seed):
    """The points (m, 3) mm and normals a fit uses: the reduced scan when it is dense, else as before.

    Returns (ReducedScan or None, the report's reduction entry, points, normals or None).
    """
    from .reduction import not_reduced, reduce_scan, reduction_spacing
    if reduce is False or reduce is None:
        spacing = None
    elif reduce is True:
        spacing = reduction_spacing(model, tau)
    else:
        spacing = float(reduce)
        if not spacing > 0:
            raise ShapespaceError(f"reduce: the spacing must be > 0 mm, got {reduce}")
    reduced = None if spacing is None else reduce_scan(scan, spacing)
    if reduced is not None:
        return reduced, reduced.report(), reduced.points, reduced.normals
    points, normals = scan_points_for_fit(scan, n_scan_samples, rng=seed)
    kind = "cloud" if scan.faces is None else "mesh"
    n_input = len(scan.points) if scan.faces is None else len(scan.faces)
    entry = {"reduced": False, "points_used": int(len(points))} if spacing is None else \
        not_reduced(spacing, n_input, len(points), kind)
    return None, entry, points, normals


#: weight of the local fit's pull towards the global part's fit (``fit(start="global")``): the data
#: rows weigh 1 along the scan normal and 0.1 along the scan. Template p90 (mm) of ``shapespace bench
#: clean``'s FaceXModel head cloud / DemoFace mesh with 0.3 / 1 / 3 / 10: 0.283 / 0.276 / 0.267 / 0.262
#: and 1.322 / 1.235 / 1.247 / 1.400 (without the start: 0.307 and 1.434; measured before the grid
#: pass's longer membrane and the start's shorter truncation)
START_ANCHOR = 3.0
#: truncation of the global part's fit for the start, a fraction of tau. On 3 held-out ICT faces under
#: ``shapespace bench occlusion --conditions none,glasses,hair`` (wavelet v2v mean, mm), 1 / 0.5 / 0.3:
#: glasses 5.53 / 2.23 / 2.00, hair 3.42 / 2.07 / 1.74, none 1.59 / 1.61 / 1.65 (the mean start: 2.63,
#: 2.56, 1.93); on the 4 mm DemoFace cloud of ``bench clean`` the template p90 is 1.211 / 1.249 / 1.522
START_TAU = 0.5
#: sweeps of the local fit over each of its 3 coarsest levels from the global start, which has placed
#: the coarse shape already (from the mean: ``local_fit.COARSE_SWEEPS``, 4). ``shapespace bench clean``
#: (template median / p90, mm; DemoFace mesh, DemoFace at 4 mm, FaceXModel head) with 4 / 2 / 1
#: sweeps: 0.033 / 1.180, 0.067 / 1.257, 0.028 / 0.249; 0.032 / 1.179, 0.067 / 1.246, 0.028 / 0.249;
#: 0.033 / 1.150, 0.067 / 1.200, 0.029 / 0.251, the whole fit 1.64, 1.37, 1.21 s against 1.51, 1.11,
#: 0.97 s with one sweep; ``bench occlusion`` (3 faces, none, eye, glasses, hand_eye, hair, and none,
#: hand_eye with 1.5 mm noise) within 0.006 mm of 4 sweeps in every condition
START_SWEEPS = 1


def _global_start(model, scan_target, transform, tau, box, gauss_newton, fit_pose, stats):
    """The local fit's start from the wavelet model's global part: parameters (3N,) and the pose.

    The global part (a PCA of the template, in the model frame) is fitted by
    the global model's bounded Gauss-Newton stage in the scan frame (shape,
    and the pose unless ``fit_pose`` is False; capping it at 5 iterations
    saved 20 to 60 ms but lost the occluded region of a noisy scan,
    ``tests/test_occluders.py``), truncated at
    ``START_TAU * tau``: an occluder a few millimetres in front of the face
    (glasses, hair) would pull a fit truncated at tau, and the local fit's
    start with it. Its shape is resampled to the grid and projected on the
    wavelet parameters (exact: the transform has full rank). Records
    ``stats["start"]``.
    """
    from .global_fit import fit_global_gauss_newton
    t0 = time.perf_counter()
    part = model.global_
    q0 = scan_target.n_queries
    params, transform, gn = fit_global_gauss_newton(
        part, scan_target, transform, tau=START_TAU * tau, box=box, weights=None,
        iterations=max(int(gauss_newton), 1), fit_pose=fit_pose)
    init = model.project(model.resample(part.reconstruct(params)))
    stats["start"] = {"from": "global", "components": int(part.n_params),
                      "gauss_newton_iterations": int(gn["iterations"]),
                      "nn_queries": int(scan_target.n_queries - q0),
                      "seconds": time.perf_counter() - t0}
    return init, transform


def _lbfgsb_evaluations(max_evals, gauss_newton: int, gaussian: float) -> int:
    """L-BFGS-B's evaluations for the global fit (see :func:`fit`'s ``max_evals``)."""
    if max_evals is None:
        return 1000 if gauss_newton <= 0 else (5 if gaussian else 0)
    return int(max_evals)


def _detail_stage(model, fitted_model, target, transform, weights, tau, stats, energy, nearest=None):
    """The model fit (n, 3) and, for the wavelet model, its template (model frame) with the detail stage.

    The global model's target is in the scan frame, the wavelet model's in
    the model frame (distances there are scan distances over the scale). The
    wavelet model's grid gets the stage first; its template (the grid mapped
    back) gets a second pass on its own triangles, whose eye and mouth
    openings are real holes (the grid's hole fill is not pulled by the data,
    and interpolating across it blurs the rims); the template is mapped from
    a smoother grid displacement (membrane ``DETAIL_GRID_SMOOTHING``, one solve
    on the grid pass's first data term). Updates ``stats["detail"]``
    and ``energy["detail"]`` (Eq. 12 after the stage, scan mm^2). ``nearest``:
    the global fit's last nearest scan points at ``fitted_model`` (bound tau),
    not queried again.
    """
    from .detail import (DETAIL_GRID_SMOOTHING, DETAIL_NOISE_MM, DETAIL_SMOOTHING, DETAIL_TAU,
                         detail_displacement)
    # the stage's lengths are given for the paper's tau of 10 mm and scale with tau, so that a scan
    # scaled with its tau (another unit, a smaller face) gets the same stage
    f = tau / 10.0
    if model.kind == "pca":
        placed = transform.apply(fitted_model)
        moved, info = detail_displacement(placed, model.faces_, target, tau=DETAIL_TAU * f,
                                          smoothing=DETAIL_SMOOTHING * f, noise_mm=DETAIL_NOISE_MM * f,
                                          weights=weights, bound=tau, nearest=nearest)
        energy["detail"] = target.energy(placed + moved, tau, weights)
        stats["detail"] = info
        return transform.inverse().apply(placed + moved), None
    s = transform.scale
    kw = {"tau": DETAIL_TAU * f / s, "smoothing": DETAIL_SMOOTHING * f / s,
          "noise_mm": DETAIL_NOISE_MM * f / s, "bound": tau / s}
    # the template's own pass adds the fine part; it is mapped from a smoother grid displacement (a
    # longer membrane: the grid's fine displacement, interpolated, is wrong at the eyelids and lips)
    moved, info = detail_displacement(fitted_model, model.geometry_image_.grid_faces(), target,
                                      weights=weights, smoother=DETAIL_GRID_SMOOTHING * f / s, **kw)
    out = fitted_model + moved
    energy["detail"] = target.energy(out, tau / s, weights) * s ** 2
    template = model.to_template(fitted_model + info.pop("smoother"))
    moved_t, info_t = detail_displacement(template, model.template_faces_, target, **kw)
    info["template"] = info_t
    info["nn_queries"] += info_t["nn_queries"]
    info["seconds"] += info_t["seconds"]
    stats["detail"] = info
    return out, template + moved_t




def fit_weights(model):
    """Per-vertex energy weights (n,): 0 for wavelet grid points inside filled template holes."""
    gi = getattr(model, "geometry_image_", None)
    mask = getattr(gi, "hole_mask", None)
    if mask is None or not np.any(mask):
        return None
    return (~np.asarray(mask, bool).ravel()).astype(np.float64)


def _fit_vertices(model):
    """Model mean vertices used for rigid alignment (hole fill excluded)."""
    weights = fit_weights(model)
    mean = model.mean_
    return mean if weights is None else mean[weights > 0]


def _auto_start_by_energy(model, target, transform, tau, box, weights,
                          factors=(1.0, 1.03, 0.97), iterations=3):
    """The automatic alignment's pose, or it rescaled by 3 %, whichever a short fit likes best.

    The alignment fits the model's mean, whose best scale differs from the
    face's by a few per cent; from a slightly wrong scale the bounded
    Gauss-Newton fit can settle in a local minimum (seed 2 of the end-to-end
    test: 1.15 mm from 2.3 % too small, 0.02 mm from 3 % larger). Each start
    gets ``iterations`` Gauss-Newton steps and is scored by the truncated
    energy (Eq. 12) there; returns the best start and its factor.
    """
    from ..align.similarity import Similarity
    from .global_fit import fit_global_gauss_newton
    centre = transform.apply(model.mean_.mean(axis=0))
    best = None
    for f in factors:  # three short fits
        start = Similarity(f, np.eye(3), (1.0 - f) * centre).compose(transform)
        params, pose, _ = fit_global_gauss_newton(model, target, start, tau=tau, box=box,
                                                  weights=weights, iterations=iterations)
        e = target.energy(pose.apply(model.reconstruct(params)), tau, weights)
        if best is None or e < best[0]:
            best = (e, start, f)
    return best[1], float(best[2])
