"""The report's section 3: landmark against automatic alignment on held-out faces, real scans and the user's.

:func:`real_scans` lists the scans beyond the held-out faces (the shared
real scans, a folder of the user's); :func:`section_initialization` fits
each with both alignments, beside the baseline.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ...errors import ShapespaceError
from ..baseline import template
from .config import LABEL
from .figures import render_all, scan_panel
from .protocol import align_landmarks, eval_names, fit_baseline, fit_model, fitted_mm, stats, truth_landmarks

__all__ = ["real_scans", "section_initialization"]


def real_scans(cfg, data_dir, scans_dir, model_landmarks, log):
    """Test scans beyond the held-out faces: the shared real scans and a user's folder."""
    from ...io.scans import SCAN_SUFFIXES
    items = []
    if cfg.real_scans and data_dir is not None:
        demo = data_dir / "scans" / "meshmonk" / "DemoFace_10K.obj"
        if demo.is_file():
            items.append({"name": "DemoFace_10K (MeshMonk, mm)", "path": demo,
                          "landmarks": data_dir / "scans" / "meshmonk" / "DemoFaceLandmarks.csv",
                          "model_landmarks": ["right_eye_inner", "left_eye_inner", "nose_tip",
                                              "mouth_right", "mouth_left"]})
        fran = data_dir / "scans" / "fran" / "fran_cut.vtk"
        if fran.is_file():
            items.append({"name": "fran_cut (VTK, metres, half face)", "path": fran, "landmarks": None,
                          "model_landmarks": None})
    if scans_dir is not None:
        from ...batch.plan import find_landmarks
        folder = Path(scans_dir)
        if not folder.is_dir():
            raise ShapespaceError(f"--scans: {folder}: not a folder")
        files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in SCAN_SUFFIXES)
        lm_files = set()
        pairs = []
        for p in files:
            lmf = find_landmarks(p) if p.suffix.lower() not in (".txt", ".csv") else None
            if lmf is not None:
                lm_files.add(lmf.resolve())
            pairs.append((p, lmf))
        for p, lmf in pairs:
            if p.resolve() in lm_files or "landmark" in p.stem.lower():
                continue
            items.append({"name": p.name, "path": p, "landmarks": lmf,
                          "model_landmarks": model_landmarks})
        if not any(i["path"].parent == folder for i in items):
            raise ShapespaceError(f"--scans: {folder}: no scans ({', '.join(SCAN_SUFFIXES)})")
    return items


def section_initialization(pool, models, cfg, out, log, data_dir=None, scans_dir=None,
                           model_landmarks=None):
    """Section 3: every held-out face and real scan fitted after each alignment; rows and rendered figures."""
    rows = []
    renders = []
    # held-out faces: noisy point clouds with known landmarks and correspondence
    for j in range(cfg.heldout):
        renders.append(_heldout_face(pool, models, cfg, j, rows))
        log(f"initialization: held-out face {j + 1} done")
    # real scans and the user's folder
    for item in real_scans(cfg, data_dir, scans_dir, model_landmarks, log):
        render = _real_scan(item, models, cfg, rows, log)
        if render is not None:
            renders.append(render)
        log(f"initialization: {item['name']} done")
    figures = render_all(renders, out, log)
    return {"rows": rows, "figures": figures}


def _heldout_face(pool, models, cfg, j, rows):
    """Fit held-out face ``j`` after each alignment (rows appended to ``rows``): its render."""
    from ..scans_sim import occluded_scan
    truth = pool.test[j]
    lm_all = truth_landmarks(pool, truth)
    lm = align_landmarks(lm_all)
    scan = occluded_scan(truth, pool.faces, lm_all, "none", np.random.default_rng(cfg.seed + 5000 + j),
                         n_points=cfg.points, noise_mm=cfg.noise_mm)
    name = f"held-out face {j + 1}"
    panels = [scan_panel(scan.points, scan.labels, f"{name}: scan")]
    for align in ("landmarks", "auto"):
        for kind, model in models.items():
            res = fit_model(model, scan.points, cfg, landmarks=lm if align == "landmarks" else None,
                            align=align, units="mm")
            names = eval_names(res.landmarks, lm_all)
            got = res.landmarks_mm()
            lmd = np.array([np.linalg.norm(got[n] - lm_all[n]) for n in names])
            v2v = np.linalg.norm(fitted_mm(res) - truth, axis=1)
            rows.append({"scan": name, "method": kind, "align": align,
                         "landmarks_mm": stats(lmd), "landmark_names": len(names),
                         "surface_mm": res.distance_stats(), "covered_surface_mm": res.distance_stats(True),
                         "v2v_mm": stats(v2v), "coverage": res.coverage(),
                         "seconds": res.timings["total"]})
            if align == "landmarks":
                panels.append({"vertices": fitted_mm(res), "faces": pool.faces, "values": v2v,
                               "title": f"{LABEL[kind]}: v2v"})
        if j >= cfg.baseline_heldout or (align == "auto" and not cfg.baseline_auto):
            continue
        b = fit_baseline(models, scan.points, cfg, landmarks=lm if align == "landmarks" else None,
                         align=align)
        tl = template(models)[2]
        names = [n for n in eval_names(tl, lm_all)]
        lmd = np.array([np.linalg.norm(b.vertices[tl[n]] - lm_all[n]) for n in names])
        v2v = np.linalg.norm(b.vertices - truth, axis=1)
        rows.append({"scan": name, "method": "nricp", "align": align, "landmarks_mm": stats(lmd),
                     "landmark_names": len(names), "surface_mm": b.distance_stats(),
                     "covered_surface_mm": b.distance_stats(True),
                     "coverage": float(np.mean(b.distances <= 10.0)),
                     "v2v_mm": stats(v2v), "seconds": b.seconds})
        if align == "landmarks":
            panels.append({"vertices": b.vertices, "faces": pool.faces, "values": v2v,
                           "title": f"{LABEL['nricp']}: v2v"})
    return (f"init_heldout_{j + 1}.png", panels, f"{name}, landmark alignment: vertex-to-vertex error")


def _scan_landmarks(item, s2mm, log):
    """A real scan's landmarks, name -> (3,) mm, or None (none, or unnamed without model names)."""
    from ...io.landmarks import read_landmarks
    if item["landmarks"] is None:
        return None
    names, pts = read_landmarks(item["landmarks"])
    mnames = item["model_landmarks"] or names
    if mnames is None:
        log(f"{item['name']}: unnamed landmarks and no --model-landmarks: automatic alignment only")
        return None
    if len(mnames) != len(pts):
        raise ShapespaceError(f"{item['landmarks']}: {len(pts)} landmarks for "
                              f"{len(mnames)} model landmark names")
    return {n: p * s2mm for n, p in zip(mnames, pts)}


def _real_scan(item, models, cfg, rows, log):
    """Fit one real scan after each alignment (rows appended to ``rows``): its render, or None."""
    from ...fitting.energy import scan_points_for_fit
    from ...io.scans import read_scan
    scan_obj = read_scan(item["path"])
    s2mm = scan_obj.scale_to_mm
    scan_lm = _scan_landmarks(item, s2mm, log)
    pts_mm, _ = scan_points_for_fit(scan_obj, cfg.points, rng=cfg.seed)
    panels = [{"vertices": None, "faces": None, "title": f"{item['name']}: scan"}]
    shown = None
    shown_align = "landmarks" if scan_lm else "auto"
    for align in (("landmarks", "auto") if scan_lm else ("auto",)):
        for kind, model in models.items():
            try:
                res = fit_model(model, scan_obj, cfg,
                                landmarks={n: p / s2mm for n, p in scan_lm.items()} if align == "landmarks" else None,
                                align=align)
            except ShapespaceError as exc:
                rows.append({"scan": item["name"], "method": kind, "align": align, "error": str(exc)})
                log(f"{item['name']} {kind} {align}: {exc}")
                continue
            row = {"scan": item["name"], "method": kind, "align": align,
                   "surface_mm": res.distance_stats(), "covered_surface_mm": res.distance_stats(True),
                   "coverage": res.coverage(), "seconds": res.timings["total"]}
            if scan_lm:
                got = res.landmarks_mm()
                d = np.array([np.linalg.norm(got[n] - scan_lm[n]) for n in scan_lm if n in got])
                row["landmarks_mm"] = stats(d)
                row["landmark_names"] = len(d)
            rows.append(row)
            if align == shown_align:
                panels.append({"vertices": res.vertices_mm, "faces": res.faces, "values": res.distances,
                               "title": f"{LABEL[kind]}: surface dist."})
                shown = res.vertices_mm if shown is None else shown
        if align == "auto" and scan_lm and not cfg.baseline_auto:
            continue
        _real_scan_baseline(item, models, cfg, scan_obj, pts_mm, scan_lm, align, rows,
                            panels if align == shown_align else None)
    if shown is None:
        return None
    lo, hi = shown.min(0) - 15.0, shown.max(0) + 15.0
    inside = np.all((scan_obj.points >= lo) & (scan_obj.points <= hi), axis=1)
    panels[0]["vertices"] = scan_obj.points[inside]
    stem = re.sub(r"[^A-Za-z0-9]+", "_", Path(item["path"]).stem)
    return (f"init_{stem}.png", panels, f"{item['name']}: fits coloured by surface distance")


def _real_scan_baseline(item, models, cfg, scan_obj, pts_mm, scan_lm, align, rows, panels):
    """The baseline's fit of a real scan: a row appended to ``rows`` (and a panel to ``panels``, if given)."""
    try:
        b = fit_baseline(models, pts_mm, cfg, landmarks=scan_lm if align == "landmarks" else None,
                         align=align, distance_mesh=(scan_obj.points, scan_obj.faces))
        row = {"scan": item["name"], "method": "nricp", "align": align,
               "surface_mm": b.distance_stats(), "covered_surface_mm": b.distance_stats(True),
               "coverage": float(np.mean(b.distances <= 10.0)), "seconds": b.seconds}
        if scan_lm:
            tl = template(models)[2]
            d = np.array([np.linalg.norm(b.vertices[tl[n]] - scan_lm[n]) for n in scan_lm if n in tl])
            row["landmarks_mm"] = stats(d)
            row["landmark_names"] = len(d)
        rows.append(row)
        if panels is not None:
            panels.append({"vertices": b.vertices, "faces": template(models)[1], "values": b.distances,
                           "title": f"{LABEL['nricp']}: surface dist."})
    except ShapespaceError as exc:
        rows.append({"scan": item["name"], "method": "nricp", "align": align, "error": str(exc)})
