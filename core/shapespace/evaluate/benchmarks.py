"""The measurements behind ``shapespace bench fit``, ``accuracy`` and ``occlusion``, with plain arguments.

* :func:`fit_timing_row`: one model's fit times (stages, CPU, peak memory)
  and their ratio to one nearest-neighbour pass of the model vertices (which
  does not drift with the machine's speed);
* :func:`heldout_ict_v2v` and :func:`scan_accuracy`: vertex-to-vertex error
  on a held-out ICT face, surface and landmark distances on a real scan;
* :func:`occlusion_errors` and :func:`occlusion_rows`: held-out ICT faces
  under the synthesised occlusions of the paper's Sec. 5.4.

The command line (:mod:`shapespace.cli.bench_commands`) reads the options,
prints and writes the JSON; nothing here reads an argument namespace.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

__all__ = ["fit_timing_row", "heldout_ict_v2v", "scan_accuracy", "landmarks_after_auto",
           "occlusion_errors", "occlusion_rows"]


def fit_timing_row(path: str, settings: dict) -> dict:
    """Benchmark one model in this (fresh) process: a row of ``bench fit``'s output.

    Parameters
    ----------
    path : str
        The model file.
    settings : dict
        ``scan`` (a scan file, or None for a noisy sample of the model),
        ``points``, ``seed``, ``repeat``, ``max_level``, ``samples``, ``box``,
        ``reduce``, ``units``, ``detail`` and ``start``; ``head`` (complete the
        head and bake the texture, at ``texture_size``; without a scan, the
        synthetic two-photograph atlas scan of :mod:`shapespace.synth.textured`).

    Returns
    -------
    dict
        The model, its size, the scan's and the fit's points, the median
        fit seconds (``fit_s``, all runs in ``fit_s_runs``), CPU seconds,
        median stage seconds, peak memory (MB), the reduction entry, one
        NN pass (``nn_pass_s``) and ``ratio_to_nn_pass``, the NN queries,
        the surface median (mm) and, on a sampled scan, ``v2v_mean_mm``; with
        ``head``, ``head``: the head and texture seconds, their ratio to the
        fit stage and the texture measures (:mod:`shapespace.evaluate.texture_measures`).
    """
    import resource
    from ..fitting.api import fit, fit_points
    from ..io.scans import Scan
    from ..store import load_model
    from .speed import nn_pass
    model = load_model(path)
    read_s = None
    head = settings.get("head", False)
    if head:
        return _head_timing_row(path, model, settings)
    if settings["scan"]:
        from ..io.scans import read_scan
        t = time.perf_counter()
        scan = read_scan(settings["scan"], units=settings["units"])
        read_s = time.perf_counter() - t
        truth, lm, align = None, None, "auto"
    else:
        scan, truth, lm = _bench_scan(model, settings["points"], settings["seed"])
        align = "landmarks" if lm else "none"
    times, cpu, stages, res = [], [], [], None
    for _ in range(settings["repeat"]):
        t, c = time.perf_counter(), time.process_time()
        res = fit(model, scan, landmarks=lm, align=align, n_scan_samples=settings["points"],
                  max_level=settings["max_level"] if model.kind == "wavelet" else None,
                  samples=settings["samples"], seed=settings["seed"], box=settings["box"],
                  reduce=settings["reduce"], detail=settings["detail"], start=settings["start"])
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
        stages.append(res.timings)
    # one nearest-neighbour pass: all model vertices, placed where the fit put them, into the fit's points
    scan_obj = scan if isinstance(scan, Scan) else Scan.from_arrays(scan, None, "mm")
    pts = fit_points(scan_obj, model, res.settings["tau_mm"], settings["reduce"], settings["points"],
                     settings["seed"])[2]
    nn = nn_pass(pts, res.vertices_mm)
    med = float(np.median(times))
    stage_s = {} if read_s is None else {"read": read_s}
    for key in ("reduce", "align", "refine", "fit", "outputs"):
        if key in stages[0]:
            stage_s[key] = float(np.median([st.get(key, 0.0) for st in stages]))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0     # Linux: kB
    row = {"model": path, "kind": model.kind, "vertices": model.n_vertices,
           "params": model.n_params, "scan_points": int(res.scan.get("points", len(pts))),
           "fit_points": int(len(pts)), "align": align, "fit_s": med,
           "fit_s_runs": times, "cpu_s": float(np.median(cpu)), "fit_only_s": res.timings["fit"],
           "stages_s": stage_s,
           "peak_memory_mb": peak, "reduction": res.scan.get("reduction", {}), "nn_pass_s": nn,
           "ratio_to_nn_pass": med / nn, "nn_queries": res.stats["nn_queries"],
           "surface_median_mm": res.distance_stats()["median"]}
    if truth is not None:
        row["v2v_mean_mm"] = float(np.linalg.norm(res.vertices_mm - truth, axis=1).mean())
    return row


def _head_timing_row(path, model, settings) -> dict:
    """:func:`fit_timing_row` with the head and its texture: a textured scan file fitted as the command line does."""
    import tempfile
    from ..fitting.api import fit
    from ..io.scan_colours import read_scan_colours
    from .texture_measures import colour_errors, flat_share, skin_texels
    model.require_head()
    size = int(settings.get("texture_size", 2048))
    with tempfile.TemporaryDirectory() as tmp:
        if settings["scan"]:
            scan, kw = settings["scan"], {"align": "auto", "units": settings["units"]}
        else:
            from ..synth.textured import two_photograph_scan
            made = two_photograph_scan(tmp)
            names = [n for n in made["landmarks"] if n in model.landmarks_]
            scan = str(made["obj"])
            kw = {"landmarks": {n: made["landmarks"][n] for n in names}, "units": "mm"}
        times, stages, res = [], [], None
        for _ in range(settings["repeat"]):
            t = time.perf_counter()
            res = fit(model, scan, max_level=settings["max_level"] if model.kind == "wavelet" else None,
                      samples=settings["samples"], seed=settings["seed"], box=settings["box"],
                      reduce=settings["reduce"], detail=settings["detail"], start=settings["start"],
                      head=True, texture_size=size, **kw)
            times.append(time.perf_counter() - t)
            stages.append(res.timings)
        source = read_scan_colours(scan)
        scan_name = Path(scan).name
    st = {k: float(np.median([s.get(k, 0.0) for s in stages]))
          for k in ("read", "reduce", "align", "fit", "detail", "outputs", "head", "texture")}
    h = res.head
    back = flat_share(h.textures["M_BackHead"], skin_texels(h, "M_BackHead", size)) if h.textures else None
    errors = colour_errors(h, source, tau=res.settings["tau_mm"] / res.scale_to_mm) \
        if h.textures else None
    return {"model": path, "kind": model.kind, "vertices": model.n_vertices, "params": model.n_params,
            "scan": scan_name, "fit_s": float(np.median(times)), "fit_s_runs": times, "stages_s": st,
            "head": {"texture_size": size, "head_s": st["head"], "texture_s": st["texture"],
                     "fit_stage_s": st["fit"],
                     "head_and_texture_over_fit": (st["head"] + st["texture"]) / max(st["fit"], 1e-9),
                     "back_head_flat_share": back, "face_colour_errors": errors,
                     "texture": h.info.get("texture")}}


def _bench_scan(model, n_points, seed):
    """A noisy point sample (n_points, 3) of a random face of the model, its truth and landmarks."""
    from ..fitting.api import DEFAULT_LANDMARKS
    from ..fitting.energy import scan_points_for_fit
    from ..io.scans import Scan
    rng = np.random.default_rng(seed)
    truth = model.sample(rng, sigma=0.8)
    if hasattr(model, "template_mean_"):
        verts, faces = model.to_template(truth), model.template_faces_
        lm_src = {n: verts[i] for n, i in model.template_landmarks_.items()}
    else:
        verts, faces = truth, model.faces_
        lm_src = {n: truth[i] for n, i in model.landmarks_.items()}
    pts, _ = scan_points_for_fit(Scan(verts, faces, "mm", 1.0, "<bench>", False), n_points, rng=seed)
    pts = pts[:n_points] + rng.normal(scale=0.2, size=pts[:n_points].shape)
    lm = {n: lm_src[n] for n in DEFAULT_LANDMARKS if n in lm_src}
    return pts, truth if not hasattr(model, "template_mean_") else None, (lm if len(lm) >= 3 else None)


def _fitted_mm(res) -> np.ndarray:
    """The fit on the training topology (the template's, for the wavelet model), mm."""
    return res.template_vertices_mm if res.template_vertices is not None else res.vertices_mm


def heldout_ict_v2v(model, ict_npz, seed: int, points: int, noise: float, fit_kw: dict):
    """Fit a held-out ICT face and measure the vertex-to-vertex error on the training topology.

    Parameters
    ----------
    model : ShapeModel
    ict_npz : str or Path
        ICT-FaceKit npz; the face is ``neutral + w @ modes`` with ``w`` from
        ``default_rng(seed)``.
    seed : int
    points : int
        Points sampled on the face (seed ``seed``).
    noise : float
        Gaussian noise added to the points, mm.
    fit_kw : dict
        Keywords of :func:`shapespace.fit` (``max_level``, ``samples``,
        ``box``, ``detail``, ``start``).

    Returns
    -------
    v2v : dict
        :class:`~shapespace.geometry.point_errors.ErrorStats` as a dict, mm.
    seconds : float
        The fit stage's seconds.
    """
    from ..data import ict
    from ..fitting.api import DEFAULT_LANDMARKS, fit
    from ..fitting.energy import scan_points_for_fit
    from ..geometry.point_errors import error_stats
    from ..io.scans import Scan
    neutral, modes, faces, lms = ict.load_ict_npz(ict_npz)
    rng = np.random.default_rng(seed)
    truth = neutral + np.tensordot(rng.standard_normal(modes.shape[0]), modes, axes=1)
    pts, _ = scan_points_for_fit(Scan(truth, faces, "mm", 1.0, "<ict>", False), points, rng=seed)
    pts = pts + rng.normal(scale=noise, size=pts.shape)
    lm = {n: truth[lms[n]] for n in DEFAULT_LANDMARKS}
    res = fit(model, pts, landmarks=lm, **fit_kw)
    v2v = error_stats(np.linalg.norm(_fitted_mm(res) - truth, axis=1)).to_dict()
    return v2v, res.timings["fit"]


def scan_accuracy(model, scan, landmarks, align: str, model_landmarks, fit_kw: dict):
    """Fit a real scan with one alignment: its surface distance statistics and the fit.

    Parameters
    ----------
    model : ShapeModel
    scan : str or Path
        The scan file.
    landmarks : str or Path or None
        Its landmark file, used only when ``align == "landmarks"``.
    align : {"landmarks", "auto"}
    model_landmarks : list of str or None
        Model landmark names of the scan's landmarks.
    fit_kw : dict
        Keywords of :func:`shapespace.fit` (``max_level``, ``samples``,
        ``box``, ``detail``, ``start``).

    Returns
    -------
    stats : dict
        Surface distance statistics, mm.
    res : FitResult
    """
    from ..fitting.api import fit
    res = fit(model, scan, landmarks=landmarks if align == "landmarks" else None, align=align,
              model_landmarks=model_landmarks, **fit_kw)
    return res.distance_stats(), res


def landmarks_after_auto(res, landmarks, model_landmarks) -> np.ndarray:
    """Distances (k,) mm of a fit's landmarks to a scan's landmarks it was not aligned with.

    Parameters
    ----------
    res : FitResult
        A fit with the automatic alignment.
    landmarks : str or Path
        The scan's landmark file.
    model_landmarks : list of str
        Model landmark names of its points, in order.
    """
    from ..geometry.point_errors import landmark_distance
    from ..io.landmarks import read_landmarks
    _, scan_lm = read_landmarks(landmarks)
    fitted_lm = np.array([res.landmarks[n] for n in model_landmarks]) * res.scale_to_mm
    return landmark_distance(fitted_lm, scan_lm * res.scale_to_mm)


def occlusion_errors(models, ict_face, conditions, faces: int, points: int, noise: float, seed: int,
                     max_level, fit_kw: dict):
    """Fit every model to held-out ICT faces under each occlusion: per-vertex and landmark errors.

    Parameters
    ----------
    models : list of ShapeModel
    ict_face : tuple
        ``(neutral, modes, faces, landmarks)`` of :func:`shapespace.data.ict.load_ict_npz`.
    conditions : list of str
        Of :data:`~shapespace.evaluate.occlusions.OCCLUSIONS`.
    faces : int
        Held-out faces, each ``neutral + w @ modes`` with ``w`` from ``default_rng(seed)``.
    points : int
        Points per scan.
    noise : float
        Scan noise, mm.
    seed : int
    max_level : int or None
        Finest level fitted by the wavelet models.
    fit_kw : dict
        Further keywords of :func:`shapespace.fit` (``samples``, ``box``, ``detail``, ``start``).

    Returns
    -------
    v2v, landmarks : dict
        ``(kind, condition)`` -> list of per-face error arrays (n,) and (k,), mm: on the
        training topology, and over the Multi-PIE landmarks not used for the alignment.
    eval_names : list of str
        Those landmarks.
    """
    from ..fitting.api import DEFAULT_LANDMARKS, fit
    from .scans_sim import occluded_scan
    neutral, modes, tri, lms = ict_face
    # landmarks for evaluation: the Multi-PIE points not used for the alignment
    align_idx = {lms[n] for n in DEFAULT_LANDMARKS}
    eval_names = [str(i) for i in range(68) if lms[str(i)] not in align_idx]
    rng = np.random.default_rng(seed)
    v2v = {(m.kind, c): [] for m in models for c in conditions}
    lmd = {(m.kind, c): [] for m in models for c in conditions}
    for _ in range(faces):
        truth = neutral + np.tensordot(rng.standard_normal(modes.shape[0]), modes, axes=1)
        lm = {n: truth[lms[n]] for n in DEFAULT_LANDMARKS}
        for cond in conditions:
            pts = occluded_scan(truth, tri, {n: truth[i] for n, i in lms.items()}, cond, rng,
                                n_points=points, noise_mm=noise).points
            for model in models:
                res = fit(model, pts, landmarks=lm, max_level=max_level if model.kind == "wavelet" else None,
                          **fit_kw)
                v2v[(model.kind, cond)].append(np.linalg.norm(_fitted_mm(res) - truth, axis=1))
                got = np.array([res.landmarks[n] for n in eval_names]) * res.scale_to_mm
                lmd[(model.kind, cond)].append(np.linalg.norm(got - truth[[lms[n] for n in eval_names]], axis=1))
    return v2v, lmd, eval_names


def occlusion_rows(v2v: dict, landmarks: dict) -> list:
    """One row per model kind and condition of :func:`occlusion_errors`' errors.

    Returns
    -------
    list of dict
        ``kind``, ``condition``, ``v2v`` and ``landmarks`` (error statistics, mm) and
        ``fraction_v2v_below_2mm``.
    """
    from ..geometry.point_errors import error_stats
    from .errors import fraction_below
    rows = []
    for (kind, cond), values in v2v.items():
        e = error_stats(np.concatenate(values))
        le = error_stats(np.concatenate(landmarks[(kind, cond)]))
        below = fraction_below(np.concatenate(values), 2.0)
        rows.append({"kind": kind, "condition": cond, "v2v": e.to_dict(), "landmarks": le.to_dict(),
                     "fraction_v2v_below_2mm": float(below)})
    return rows
