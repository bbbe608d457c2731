"""The report's sections 1, 2, 4, 5 and 7: model measures, cross-validation, occlusion, noisy and clean scans.

Each ``section_*`` runs its experiment, writes its figures into ``out`` and
returns what ``report.json`` holds under its name (section 3 is in
:mod:`~shapespace.evaluate.report.initialization`).
"""
from __future__ import annotations

import numpy as np

from ...errors import ShapespaceError
from ..baseline import template
from .config import LABEL, METHODS, PAPER_Q80
from .figures import figure_cumulative_grid, figure_levels, render_all, scan_panel
from .protocol import (align_landmarks, fit_baseline, fit_model, fitted_mm, stats, train_models,
                       truth_landmarks)

__all__ = ["section_measures", "section_cv", "section_occlusion", "section_noisy", "section_clean_scans",
           "section_expressions", "CLEAN_BOXES"]


def section_measures(models, ts, cfg, out, log):
    """Section 1: compactness, generalization and specificity of both models (per level for the local one)."""
    from .. import measures
    from .. import wavelet_stats as ws
    from ...align.procrustes import generalized_procrustes
    res = {}
    if "pca" in models:
        pca = models["pca"]
        t = ts.n_shapes
        comp = measures.compactness(pca)
        ds = sorted({d for d in (1, 2, 3, 5, 10, 15, 20, 30, 40, 50, 70, 90, t - 2)
                     if 1 <= d <= min(t - 2, pca.n_params)})
        gen = measures.generalization(ts, ds=ds, scale=bool(pca.scale))
        ref = (pca.procrustes_.aligned if getattr(pca, "procrustes_", None) is not None
               else generalized_procrustes(ts.shapes, scale=bool(pca.scale)).aligned)
        spec = measures.specificity(pca, ref, ds=ds, n_samples=cfg.spec_samples, seed=cfg.seed)
        res["training_faces"] = int(t)
        res["pca"] = {"compactness": comp.to_dict(), "generalization": gen.to_dict(),
                      "specificity": spec.to_dict(), "d": ds, "n_components": int(pca.n_params)}
        try:
            measures.figure_model_statistics(comp, gen, spec, out / "measures_global.png",
                                             title=f"global PCA, {t} training faces")
            res["pca"]["figure"] = "measures_global.png"
        except ShapespaceError as exc:
            log(f"no figure: {exc}")
        log("model measures: global model done")
    if "wavelet" in models:
        wav = models["wavelet"]
        res["training_faces"] = int(ts.n_shapes)
        comp = ws.compactness_by_level(wav, ts)
        gen = ws.generalization_by_level(wav, ts)
        spec = ws.wavelet_specificity(wav, ts, n_samples=cfg.spec_samples, seed=cfg.seed)
        var = ws.variability_by_level(wav)
        res["wavelet"] = {"compactness_by_level": comp.to_dict(),
                          "generalization_by_level": gen.to_dict(), "specificity": spec.to_dict(),
                          "variability_rms_mm_by_level": [float(np.sqrt(np.mean(v ** 2))) for v in var],
                          "levels": int(wav.geometry_image_.levels), "grid_points": int(wav.n_vertices)}
        try:
            figure_levels(comp, gen, res["wavelet"]["variability_rms_mm_by_level"], spec,
                          out / "measures_local.png")
            res["wavelet"]["figure"] = "measures_local.png"
        except ShapespaceError as exc:
            log(f"no figure: {exc}")
        try:
            ws.figure_variability(wav, out / "variability_local.png")
            res["wavelet"]["figure_variability"] = "variability_local.png"
        except Exception as exc:  # figure only
            log(f"no variability figure: {exc}")
        log("model measures: local model done")
    return res


def section_cv(pool, models, cfg, out, log, timing):
    """Section 2: k-fold cross-validation over the training identities, both models retrained per fold."""
    from ..scans_sim import occluded_scan
    from ..errors import figure_cumulative
    ts = pool.train
    t = ts.n_shapes
    rng = np.random.default_rng(cfg.seed + 101)
    order = rng.permutation(t)
    folds = np.array_split(order, cfg.folds)
    errors = {m: [] for m in METHODS}
    same = {m: [] for m in METHODS}          # on the faces the baseline was run on
    per_face = {m: [] for m in METHODS}
    fold_rows = []
    from ...data.training import TrainingSet
    for k, held in enumerate(folds):
        keep = np.setdiff1d(np.arange(t), held)
        sub = TrainingSet(ts.shapes[keep], ts.faces, ts.landmarks, ts.units,
                          [ts.names[i] for i in keep], ts.source)
        fold_models = train_models(sub, cfg, like=models)
        fitted_ids = held if cfg.cv_per_fold is None else held[:cfg.cv_per_fold]
        for n_i, i in enumerate(fitted_ids):
            truth = ts.shapes[i]
            lm_all = truth_landmarks(pool, truth)
            lm = align_landmarks(lm_all)
            scan = occluded_scan(truth, ts.faces, lm_all, "none", np.random.default_rng(cfg.seed + 1000 + int(i)),
                                 n_points=cfg.points, noise_mm=cfg.noise_mm)
            row = {"fold": k, "face": ts.names[i]}
            with_baseline = cfg.baseline_cv_per_fold is None or n_i < cfg.baseline_cv_per_fold
            for kind, model in fold_models.items():
                res = fit_model(model, scan.points, cfg, landmarks=lm, units="mm")
                e = np.linalg.norm(fitted_mm(res) - truth, axis=1)
                errors[kind].append(e)
                if with_baseline:
                    same[kind].append(e)
                per_face[kind].append(float(e.mean()))
                row[kind] = float(e.mean())
                timing.add_fit(kind, res, scan.points)
            if with_baseline:
                b = fit_baseline(fold_models, scan.points, cfg, landmarks=lm)
                e = np.linalg.norm(b.vertices - truth, axis=1)
                errors["nricp"].append(e)
                same["nricp"].append(e)
                per_face["nricp"].append(float(e.mean()))
                row["nricp"] = float(e.mean())
                timing.add_baseline(b, scan.points)
            fold_rows.append(row)
        log(f"cross-validation: fold {k + 1}/{cfg.folds} ({len(fitted_ids)} of {len(held)} held-out "
            f"faces fitted) done")
    res = {"folds": cfg.folds, "training_faces": t, "faces_fitted": len(fold_rows),
           "noise_mm": cfg.noise_mm, "points": cfg.points, "per_face": fold_rows,
           "v2v_mm": {m: stats(np.concatenate(errors[m])) for m in METHODS if errors[m]},
           "faces_per_method": {m: len(errors[m]) for m in METHODS},
           "v2v_mm_baseline_faces": {m: stats(np.concatenate(same[m])) for m in METHODS if same[m]},
           "per_face_mean_mm": {m: stats(per_face[m]) for m in METHODS if per_face[m]},
           "paper_q80_mm": PAPER_Q80}
    try:
        figure_cumulative({LABEL[m]: np.concatenate(errors[m]) for m in METHODS if errors[m]},
                          out / "cv_cumulative.png",
                          title=f"{cfg.folds}-fold cross-validation, v2v error", max_mm=8.0)
        res["figure"] = "cv_cumulative.png"
    except ShapespaceError as exc:
        log(f"no figure: {exc}")
    return res


def section_occlusion(pool, models, cfg, out, log):
    """Section 4: held-out faces under each occlusion, errors on the whole face and outside the occluder."""
    from ..scans_sim import occluded_scan
    conds = list(cfg.occlusions)
    whole = {(m, c): [] for m in METHODS for c in conds}
    outside = {(m, c): [] for m in METHODS for c in conds}
    maps = {(m, c): [] for m in METHODS for c in conds}
    shares = {c: [] for c in conds}
    scans_panels = []
    first = cfg.heldout
    for j in range(cfg.occlusion_faces):
        truth = pool.test[first + j]
        lm_all = truth_landmarks(pool, truth)
        lm = align_landmarks(lm_all)
        for ci, cond in enumerate(conds):
            scan = occluded_scan(truth, pool.faces, lm_all, cond,
                                 np.random.default_rng(cfg.seed + 7000 + 100 * j + ci),
                                 n_points=cfg.points, noise_mm=cfg.noise_mm)
            shares[cond].append(float(scan.unseen.mean()))
            if j == 0:
                scans_panels.append(scan_panel(scan.points, scan.labels, cond))
            fits = {}
            for kind, model in models.items():
                res = fit_model(model, scan.points, cfg, landmarks=lm, units="mm")
                fits[kind] = fitted_mm(res)
            if j < cfg.baseline_occlusion_faces and (cfg.baseline_occlusions is None
                                                      or cond in cfg.baseline_occlusions):
                fits["nricp"] = fit_baseline(models, scan.points, cfg, landmarks=lm).vertices
            for kind, v in fits.items():
                e = np.linalg.norm(v - truth, axis=1)
                whole[(kind, cond)].append(e)
                outside[(kind, cond)].append(e[~scan.unseen])
                maps[(kind, cond)].append(e)
        log(f"occlusion: face {j + 1}/{cfg.occlusion_faces} done ({len(conds)} conditions)")
    rows = []
    for cond in conds:
        for kind in METHODS:
            if not whole[(kind, cond)]:
                continue
            rows.append({"condition": cond, "method": kind, "faces": len(whole[(kind, cond)]),
                         "unseen_share": float(np.mean(shares[cond])),
                         "whole_mm": stats(np.concatenate(whole[(kind, cond)])),
                         "outside_mm": stats(np.concatenate(outside[(kind, cond)]))})
    res = {"faces": cfg.occlusion_faces, "conditions": conds, "rows": rows}
    mean_face, mean_faces, _ = template(models)
    panels = []
    for kind in METHODS:
        for cond in conds:
            if maps[(kind, cond)]:
                panels.append({"vertices": mean_face, "faces": mean_faces,
                               "values": np.median(np.stack(maps[(kind, cond)]), axis=0),
                               "title": f"{LABEL[kind]}, {cond}"})
    res["figures"] = render_all([("occlusion_scans.png", scans_panels, "simulated occluded scans "
                                  "(face 1; grey: face, orange: occluder)")], out, log, ncols=len(conds),
                                colorbar=False)
    res["figures"] += render_all([("occlusion_median_maps.png", panels,
                                  f"median v2v error over {cfg.occlusion_faces} face(s), on the mean face")],
                                 out, log, ncols=len(conds))
    try:
        figure_cumulative_grid({c: {LABEL[m]: np.concatenate(whole[(m, c)]) for m in METHODS
                                    if whole[(m, c)]} for c in conds}, out / "occlusion_cumulative.png")
        res["figures"].append("occlusion_cumulative.png")
    except ShapespaceError as exc:
        log(f"no figure: {exc}")
    return res


def section_noisy(pool, models, cfg, out, log):
    """Section 5: depth-sensor-like and stereo-like scans of held-out faces."""
    from ..scans_sim import depth_sensor_scan, stereo_scan
    kinds = {"depth sensor": depth_sensor_scan, "stereo": stereo_scan}
    rows = []
    renders = []
    desc = {}
    first = cfg.heldout + cfg.occlusion_faces
    acc = {(m, k): {"whole": [], "seen": [], "surface": []} for m in METHODS for k in kinds}
    for j in range(cfg.noisy_faces):
        truth = pool.test[first + j]
        lm_all = truth_landmarks(pool, truth)
        lm = align_landmarks(lm_all)
        for si, (sk, fn) in enumerate(kinds.items()):
            scan = fn(truth, pool.faces, np.random.default_rng(cfg.seed + 9000 + 10 * j + si))
            desc[sk] = scan.description
            panels = [scan_panel(scan.points, scan.labels, f"{sk} scan ({len(scan.points)} pts)")]
            fits = {}
            for kind, model in models.items():
                res = fit_model(model, scan.points, cfg, landmarks=lm, units="mm")
                fits[kind] = (fitted_mm(res), None)
            b = fit_baseline(models, scan.points, cfg, landmarks=lm)
            fits["nricp"] = (b.vertices, None)
            from ..errors import surface_distance
            for kind, (v, _) in fits.items():
                e = np.linalg.norm(v - truth, axis=1)
                a = acc[(kind, sk)]
                a["whole"].append(e)
                a["seen"].append(e[~scan.unseen])
                a["surface"].append(surface_distance(v, scan.points[scan.labels == 0]))
                if j == 0:
                    panels.append({"vertices": v, "faces": pool.faces, "values": e,
                                   "title": f"{LABEL[kind]}: v2v"})
            if j == 0:
                renders.append((f"noisy_{sk.replace(' ', '_')}.png", panels, f"{sk}-like scan and fits"))
        log(f"noisy scans: face {j + 1}/{cfg.noisy_faces} done")
    for sk in kinds:
        for kind in METHODS:
            a = acc[(kind, sk)]
            if a["whole"]:
                rows.append({"scan": sk, "method": kind, "whole_mm": stats(np.concatenate(a["whole"])),
                             "seen_mm": stats(np.concatenate(a["seen"])),
                             "surface_to_true_points_mm": stats(np.concatenate(a["surface"]))})
    return {"faces": cfg.noisy_faces, "simulation": desc, "rows": rows,
            "figures": render_all(renders, out, log)}


#: hyper-box sizes of section 7: the paper's c = 1, and a wider box that lets a model trained on
#: smooth ICT identities follow a real face's detail (at a cost under occlusion, section 4)
CLEAN_BOXES = (1.0, 3.0)


def section_clean_scans(models, cfg, log, data_dir=None):
    """Section 7: both models and nricp on the clean inputs of :mod:`~shapespace.evaluate.clean_scans`.

    Runs :func:`~shapespace.evaluate.clean_scans.compare` with the preset's
    ``samples``, ``max_level`` and ``nricp_iter`` on the three inputs of
    ``data_dir``; returns ``{"skipped": reason}`` when the preset or the
    missing data rule it out.
    """
    from .. import clean_scans as cs
    if not (cfg.clean_scans and cfg.real_scans):
        return {"skipped": f"not part of the {cfg.name} protocol"}
    if data_dir is None:
        return {"skipped": "no shared data folder"}
    from ...data.ict import NARROW_FACE_VERTICES
    if len(template(models)[0]) != NARROW_FACE_VERTICES:
        return {"skipped": "the models are not on the ICT-FaceKit topology"}
    try:
        inputs = cs.clean_inputs(data_dir, spacing_mm=cs.SPACING_MM)
    except ShapespaceError as exc:
        log(f"clean scans: skipped ({exc})")
        return {"skipped": str(exc)}
    rows = cs.compare(models, inputs, samples=cfg.samples, max_level=cfg.max_level, nricp=True,
                      nricp_iter=cfg.nricp_iter, log=lambda m: log(f"clean scans: {m}"), seed=cfg.seed,
                      boxes=CLEAN_BOXES, detail=cfg.detail, start=cfg.start)
    return {"data_dir": str(data_dir), "spacing_mm": cs.SPACING_MM, "samples": cfg.samples,
            "boxes": list(CLEAN_BOXES),
            "max_level": cfg.max_level, "nricp_iter": cfg.nricp_iter, "cover_mm": cs.COVER_MM,
            "inputs": [{"name": i.name, "points": i.n_points, "description": i.description} for i in inputs],
            "rows": rows, "verdicts": cs.verdicts(rows)}


def section_expressions(models, cfg, log) -> dict:
    """Section 8: expressive scans (issue 30), per model that carries the ICT head's expressions.

    :func:`~shapespace.evaluate.expressions.expression_errors` with
    ``cfg.expression_faces`` held-out identities, for ``expression="fit"``
    and ``"none"``: the weights' errors, the neutral head against the true
    identity, the blink weights of a closed-eyed face and the weights of a
    neutral one. Models without expressions (trained from a narrow-face
    source) are named under ``skipped`` with the reason.
    """
    from ..expressions import expression_errors
    from ...fitting.expression import has_expressions
    res = {"faces": int(cfg.expression_faces), "rows": {}, "skipped": {}}
    for kind, model in models.items():
        if not has_expressions(model):
            res["skipped"][kind] = ("the model carries no ICT head with expressions (train it from "
                                    "ict_head_mm.npz or a FaceXModel folder, or give --models ict-local)")
            continue
        kw = {"max_level": cfg.max_level} if kind == "wavelet" else {}
        res["rows"][kind] = expression_errors(model, n_faces=cfg.expression_faces, fit_kw=kw)
        log(f"expressive scans: {LABEL[kind]} done")
    return res
