"""The report's Markdown: ``report.md`` from what ``report.json`` holds, one function per section."""
from __future__ import annotations

import numpy as np

from ...options import DEFAULT_TAU_MM, FitOptions
from .config import LABEL, METHODS, PAPER_Q80

__all__ = ["render_markdown", "markdown_clean", "number", "table", "cell"]


def number(x, nd=2) -> str:
    """``x`` with ``nd`` decimals, or a dash for None and non-finite values."""
    return "–" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{nd}f}"


def table(headers, rows) -> str:
    """A Markdown table of ``rows`` (lists of cells) under ``headers``."""
    out = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def cell(d, key="mean") -> str:
    """One statistic of an error-statistics dict (a dash when the dict is empty or the value missing)."""
    return number(None if not d else d.get(key))


def render_markdown(r) -> str:
    """``report.md``: the header, sections 1 to 6 and (when they ran) sections 7 and 8 of the report ``r``."""
    m = r["meta"]
    cmd = m["command"]
    src = m["source"]
    lines = _markdown_header(r)
    lines += _markdown_measures(r, cmd, src)
    lines += _markdown_cv(r, cmd, src)
    lines += _markdown_initialization(r, cmd, src)
    lines += _markdown_occlusion(r, cmd, src)
    lines += _markdown_noisy(r, cmd, src)
    lines += _markdown_timing(r, cmd)
    lines += markdown_clean(r, cmd, m)
    lines += _markdown_expressions(r, cmd)
    return "\n".join(lines)


def _figures(names) -> list:
    """Lines embedding each figure file, named by itself."""
    lines = []
    for fig in names:
        lines += [f"![{fig}]({fig})", ""]
    return lines


def _markdown_header(r) -> list:
    """The title, the command, the machine, the data, the fits' settings and the baseline's share."""
    m = r["meta"]
    cfg = m["config"]
    box = FitOptions.get("box").default
    lines = [f"# Evaluation report ({m['preset']} protocol)", "",
             f"Command: `{m['command']}`  ", f"Started {m['started']}, wall time {m['wall_s']:.0f} s on "
             f"{m['machine']['cpus']} CPUs (load average at start "
             f"{', '.join(f'{x:.1f}' for x in (m['machine']['load_average_start'] or []))}; a shared machine "
             "slows every time below alike).", "",
             f"Data: {m['source']}. {m['disjointness']}.", "",
             f"Models: {', '.join(f'{k}: `{v}`' for k, v in m['models'].items())}. Fits: landmark alignment "
             f"with the 8 default landmarks unless stated, tau {DEFAULT_TAU_MM:g} mm, box {box:g}, "
             f"{cfg['points']} scan points, "
             f"wavelet levels 0..{cfg['max_level']} with {cfg['samples']} samples per coefficient. "
             f"Baseline: `trimesh.registration.nricp_amberg` (mean face as template, same landmarks and "
             f"initial similarity, `use_faces=False`, trimesh's 4-stage schedule"
             + (f" capped at {cfg['nricp_iter']} iterations per stage" if cfg["nricp_iter"] else "") + ").",
             "", f"The baseline runs on a subset (its fits cost the most): the first "
             f"{cfg['baseline_cv_per_fold'] or 'all'} fitted face(s) of each fold, the first "
             f"{cfg['baseline_heldout']} held-out face(s) and the real scans"
             f"{' (both alignments)' if cfg['baseline_auto'] else ' (landmark alignment where there are landmarks)'}, "
             f"the first {cfg['baseline_occlusion_faces']} occlusion face(s) under "
             f"{', '.join(cfg['baseline_occlusions']) if cfg['baseline_occlusions'] else 'every condition'}, "
             "and every noisy scan; tables give the face counts.",
             "", "All errors in mm. v2v: distance of each fitted vertex to its true position; "
             "surface: distance of each fitted vertex to the scan; q80: 80 % quantile.", ""]
    return lines


def _markdown_measures(r, cmd, src) -> list:
    """Section 1: the global model's measures by component count, the local model's by level."""
    cfg = r["meta"]["config"]
    lines = ["## 1. Model measures (paper Fig. 8 and Fig. 3)", "",
             f"_Produced by `{cmd}`, section `measures`, on the "
             f"{r.get('measures', {}).get('training_faces', '')} training identities of "
             f"{src}; specificity from {cfg['spec_samples']} random samples._", ""]
    ms = r.get("measures", {})
    if "pca" in ms:
        g = ms["pca"]
        rows = []
        for i, d in enumerate(g["generalization"]["d"]):
            rows.append([d, number(100 * g["compactness"]["mean"][d - 1], 1),
                         f"{number(g['generalization']['mean'][i])} ± {number(g['generalization']['std'][i])}",
                         f"{number(g['specificity']['mean'][i])} ± {number(g['specificity']['std'][i])}"])
        lines += ["**Global model**", "", table(["d", "compactness %", "generalization", "specificity"], rows), ""]
        if g.get("figure"):
            lines += [f"![global model measures]({g['figure']})", ""]
    if "wavelet" in ms:
        w = ms["wavelet"]
        var = w["variability_rms_mm_by_level"]
        rows = [[lv, number(100 * w["compactness_by_level"]["mean"][i], 1),
                 f"{number(w['generalization_by_level']['mean'][i])} ± {number(w['generalization_by_level']['std'][i])}",
                 number(var[i]) if i < len(var) else "–"]
                for i, lv in enumerate(w["compactness_by_level"]["d"])]
        lines += [f"**Local wavelet model** ({w['levels']} levels, {w['grid_points']} grid points; "
                  f"specificity of the full model {number(w['specificity']['mean'][0])} ± "
                  f"{number(w['specificity']['std'][0])} mm)", "",
                  table(["levels 0..l", "compactness %", "generalization", "variability rms at 1 sigma"], rows), ""]
        for key in ("figure", "figure_variability"):
            if w.get(key):
                lines += [f"![local model]({w[key]})", ""]
    return lines


def _markdown_cv(r, cmd, src) -> list:
    """Section 2: the cross-validation's v2v statistics per method, beside the paper's q80."""
    cv = r.get("cross_validation", {})
    lines = ["## 2. Cross-validation (paper Fig. 9)", "",
             f"_Produced by `{cmd}`, section `cross_validation`: {cv.get('folds')}-fold over "
             f"{cv.get('training_faces')} training identities of {src}; both models retrained per fold; "
             f"{cv.get('faces_fitted')} held-out faces fitted (noisy point clouds, {cv.get('points')} points, "
             f"{cv.get('noise_mm')} mm noise)._", ""]
    rows = []
    for k in METHODS:
        s = cv.get("v2v_mm", {}).get(k)
        if s:
            sb = cv.get("v2v_mm_baseline_faces", {}).get(k, {})
            rows.append([LABEL[k], cv.get("faces_per_method", {}).get(k, ""), cell(s, "mean"),
                         cell(s, "median"), cell(s, "std"), cell(s, "max"), cell(s, "q80"),
                         number(PAPER_Q80.get(k)) if k in PAPER_Q80 else "–", cell(sb, "mean"), cell(sb, "q80")])
    lines += [table(["method", "faces", "mean", "median", "std", "max", "q80", "paper q80 (BU-3DFE)",
                     "mean on nricp's faces", "q80 on nricp's faces"], rows), ""]
    if cv.get("figure"):
        lines += [f"![cumulative v2v error]({cv['figure']})", ""]
    return lines


def _markdown_initialization(r, cmd, src) -> list:
    """Section 3: landmark, surface and v2v errors per scan, method and alignment."""
    ini = r.get("initialization", {})
    lines = ["## 3. Initialization: landmarks against automatic alignment (paper Tables 2 and 3)", "",
             f"_Produced by `{cmd}`, section `initialization`: held-out faces of {src} as noisy point "
             f"clouds (landmark errors over the Multi-PIE / named landmarks other than the 8 used for "
             f"the alignment, v2v to the truth), the shared real scans (landmark errors over the scan's "
             f"landmarks, the same ones that align them in the landmark rows) and the user's scans; "
             f"surface distance over all fitted vertices, and over the covered ones (within tau = "
             f"{DEFAULT_TAU_MM:g} mm of the scan: a partial scan leaves the rest far away)._", ""]
    rows = []
    for x in ini.get("rows", []):
        if "error" in x:
            rows.append([x["scan"], LABEL[x["method"]], x["align"], "failed: " + x["error"][:60], "", "", "", "", "", "", ""])
            continue
        lm = x.get("landmarks_mm")
        sf = x.get("surface_mm")
        cov = x.get("coverage")
        rows.append([x["scan"], LABEL[x["method"]], x["align"], cell(lm, "mean"), cell(lm, "median"),
                     cell(lm, "std"), cell(lm, "max"), cell(sf, "mean"), cell(sf, "median"), cell(sf, "max"),
                     number(None if cov is None else 100 * cov, 0), cell(x.get("covered_surface_mm"), "median"),
                     cell(x.get("v2v_mm"), "mean")])
    lines += [table(["scan", "method", "alignment", "landmark mean", "median", "std", "max",
                     "surface mean", "median", "max", "coverage %", "covered median", "v2v mean"], rows), ""]
    return lines + _figures(ini.get("figures", []))


def _markdown_occlusion(r, cmd, src) -> list:
    """Section 4: v2v errors on the whole face and outside the occluder, per condition and method."""
    cfg = r["meta"]["config"]
    oc = r.get("occlusion", {})
    lines = ["## 4. Occlusion (paper Tables 4 and 5, Fig. 10)", "",
             f"_Produced by `{cmd}`, section `occlusion`: {oc.get('faces')} held-out face(s) of {src} "
             f"per condition, {cfg['points']} points, {cfg['noise_mm']} mm noise, landmark alignment; "
             "v2v error on the whole face and outside the occluded region (vertices with genuine scan "
             "points near them; 'unseen' is the share without)._", ""]
    rows = []
    for x in oc.get("rows", []):
        w, o = x["whole_mm"], x["outside_mm"]
        rows.append([x["condition"], LABEL[x["method"]], x["faces"], number(100 * x["unseen_share"], 0),
                     cell(w, "mean"), cell(w, "median"), cell(w, "max"), cell(o, "mean"), cell(o, "median"),
                     cell(o, "max")])
    lines += [table(["condition", "method", "faces", "unseen %", "whole mean", "median", "max", "outside mean",
                     "median", "max"], rows), ""]
    return lines + _figures(oc.get("figures", []))


def _markdown_noisy(r, cmd, src) -> list:
    """Section 5: errors on the depth-sensor-like and stereo-like scans."""
    nz = r.get("noisy", {})
    lines = ["## 5. Noisy scans (paper Sec. 5.5)", "",
             f"_Produced by `{cmd}`, section `noisy`: {nz.get('faces')} held-out face(s) of {src}; "
             + "; ".join(f"{k}: {v}" for k, v in nz.get("simulation", {}).items())
             + ". v2v on the whole face and on the vertices the scan sees; surface: distance to the "
               "scan's genuine points._", ""]
    rows = []
    for x in nz.get("rows", []):
        rows.append([x["scan"], LABEL[x["method"]], cell(x["whole_mm"], "mean"), cell(x["whole_mm"], "median"),
                     cell(x["whole_mm"], "max"), cell(x["seen_mm"], "mean"), cell(x["seen_mm"], "median"),
                     cell(x["surface_to_true_points_mm"], "median")])
    lines += [table(["scan", "method", "whole mean", "median", "max", "seen mean", "median", "surface median"],
                    rows), ""]
    return lines + _figures(nz.get("figures", []))


def _markdown_timing(r, cmd) -> list:
    """Section 6: fit times per method and per wavelet level, in NN passes; the sections' wall times."""
    tm = r.get("timing", {})
    lines = ["## 6. Timing (paper Fig. 7)", "",
             f"_Produced by `{cmd}`, over the cross-validation fits: {tm.get('note', '')}._", ""]
    rows = []
    for k in METHODS:
        t = tm.get(k)
        if t:
            rows.append([LABEL[k], t["fits"], t["vertices"], number(t["total_s"]), number(1000 * t["nn_pass_s"], 1),
                         number(t["ratio_to_nn_pass"], 0)])
    lines += [table(["method", "fits", "vertices", "time (s, median)", "NN pass (ms)", "time / NN pass"], rows), ""]
    w = tm.get("wavelet", {})
    if w.get("levels"):
        lines += ["Local model per level:", "",
                  table(["level", "s (median)", "/ NN pass"],
                        [[x["level"], number(x["s"]), number(x["ratio_to_nn_pass"], 0)] for x in w["levels"]]), ""]
    sec = r["meta"].get("section_seconds", {})
    lines += ["Section wall times: " + ", ".join(f"{k} {v:.0f} s" for k, v in sec.items()) + ".", ""]
    return lines


def markdown_clean(r, cmd, m) -> list:
    """Section 7's lines (empty when the section did not run); ``m``: the report's ``meta``."""
    cl = r.get("clean_scans")
    if not cl:
        return []
    lines = ["## 7. Clean scans: shape models against free-form fitting", ""]
    if "rows" not in cl:
        return lines + [f"_Not run: {cl.get('skipped', '')}._", ""]
    models = " ".join(f"{v}" for v in m.get("models", {}).values())
    same = (f"shapespace bench clean {models} --data-dir {cl['data_dir']} --spacing {cl['spacing_mm']:g} "
            f"--samples {cl['samples']} --max-level {cl['max_level']}"
            + (f" --box {','.join(f'{b:g}' for b in cl['boxes'])}" if cl.get("boxes") else "")
            + (f" --nricp-iter {cl['nricp_iter']}" if cl.get("nricp_iter") else ""))
    lines += [f"_Produced by `{cmd}`, section `clean_scans` (the same fits as `{same}`): "
              + "; ".join(f"{i['name']}: {i['description']}" for i in cl["inputs"])
              + f". Landmark alignment (DemoFace: its 5 landmarks; the head: the 8 default ones). "
              f"Errors: exact point-to-triangle distance from the fitted template vertices (the 6706 ICT "
              f"vertices for all three methods) to the dense truth mesh, over those within "
              f"{cl['cover_mm']:g} mm of it (coverage); passes: the fit's seconds over one "
              f"nearest-neighbour pass of the fitted model vertices (the wavelet's grid) into the fit's "
              f"points, measured right after each fit. Box: the hyper-box c of Eq. 14 (the paper's "
              f"c = 1 and a wider one); own mesh: the same errors on the model's own output mesh (the "
              f"wavelet's grid without its hole fill)._", ""]
    rows = [[x["input"], LABEL[x["method"]], "" if x.get("box") is None else f"{x['box']:g}", x["points"],
             number(x["median_mm"]), number(x["p90_mm"]), number(x["mean_mm"]), number(x["max_mm"]),
             number(x["output_median_mm"]) if "output_median_mm" in x else "",
             number(x["output_p90_mm"]) if "output_p90_mm" in x else "",
             number(100 * x["coverage"], 1), number(x["seconds"]),
             number(1000 * x["nn_pass_s"], 1), number(x["passes"], 0)] for x in cl["rows"]]
    lines += [table(["input", "method", "box", "points", "median", "p90", "mean", "max", "own mesh median",
                     "own mesh p90", "coverage %", "seconds", "NN pass (ms)", "passes"], rows), ""]
    lost = [v for v in cl.get("verdicts", []) if v["loses"]]
    if cl.get("verdicts"):
        lines += [("A shape model loses to nricp (larger median or p90) on: "
                   + "; ".join(f"{v['input']} ({LABEL[v['method']]}, box {v.get('box') or 1:g})"
                               for v in lost) + ".")
                  if lost else "Neither shape model loses to nricp (median and p90) on any clean input.", ""]
    return lines


def _markdown_expressions(r, cmd) -> list:
    """Section 8's lines (empty when the section did not run): expressive scans, fit against none."""
    ex = r.get("expressions")
    if not ex:
        return []
    lines = ["## 8. Expressive scans: identity and expression fitted together", "",
             f"_Produced by `{cmd}`, section `expressions` (the same fits as `shapespace bench expression "
             f"MODEL --faces {ex['faces']}`): {ex['faces']} held-out ICT identities per row with a random "
             f"sparse expression (3 to 6 of the 57 shapes at 0.3 to 0.8), both eyes closed, or neutral; "
             f"0.3 mm noise, face, scalp and neck visible, true landmarks. 'worst used': the largest weight "
             f"error among the shapes of the true expression; 'face': the neutral head's narrow face against "
             f"the true identity (mm); 'lip gap': the neutral head's, mm._", ""]
    for kind, why in ex.get("skipped", {}).items():
        lines += [f"{LABEL[kind]}: not run, {why}.", ""]
    rows = []
    for kind, res in ex.get("rows", {}).items():
        for mode in ("fit", "none"):
            for case, x in res.get(mode, {}).items():
                rows.append([LABEL[kind], mode, case, number(x["worst_used_weight_error"]),
                             number(x["mean_weight_error"], 3), number(x["neutral_face_median_mm"]),
                             number(x.get("blink_weights_min")), number(x.get("mean_weight"), 3),
                             " / ".join(f"{g:.1f}" for g in x["lip_gap_mm"]), number(x["seconds"])])
    if rows:
        lines += [table(["model", "expression", "faces", "worst used", "mean error", "face median (mm)",
                         "blink min", "mean weight", "lip gap (mm)", "fit s"], rows), ""]
    return lines
