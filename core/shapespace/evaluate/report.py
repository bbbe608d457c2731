"""``shapespace bench report``: the paper's Section 5 as one protocol and one report.

One command trains (or loads) a global PCA and a local wavelet-PCA model,
runs every experiment of the paper's evaluation with trimesh's non-rigid ICP
(:mod:`shapespace.evaluate.baseline`) as the baseline without a shape prior,
and writes ``report.md`` (tables and figures, each table naming the command
and the data that produced it), ``report.json`` (every number) and PNG
figures into one folder:

1. model measures (compactness, generalization, specificity; per level for
   the local model),
2. k-fold cross-validation over the training identities (v2v error,
   cumulative curves, 80 % quantile),
3. initialization: landmark against automatic alignment on every test scan,
4. occlusions (:mod:`shapespace.evaluate.scans_sim`), whole face and outside
   the occluded region, median-error maps on the mean face,
5. depth-sensor-like and stereo-like scans,
6. timings per model and per wavelet level, as ratios to one
   nearest-neighbour pass measured in the same run,
7. clean scans (DemoFace, DemoFace at 4 mm, a FaceXModel head): both models
   against the baseline, :mod:`shapespace.evaluate.clean_scans` (shared data
   only; not in the tiny preset).

**Disjointness of training and test faces.** Identities are drawn from one
seeded stream (ICT-FaceKit: ``neutral + w @ modes``, rows of
``default_rng(seed).standard_normal``; synthetic: ``synth.training_set``):
the first ``T`` rows are the training identities (exactly those of
``shapespace train SOURCE --samples T --seed S``), the held-out test faces
are the rows after them. With ``--models`` the report reads ``samples`` and
``seed`` from the models' training record and draws the test faces after
them; when it cannot, the report says that disjointness is not guaranteed.
Cross-validation folds split the training rows.
"""
from __future__ import annotations

import json
import os
import platform
import re
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..errors import ShapespaceError

__all__ = ["Config", "PRESETS", "run_report", "cmd_bench_report"]

#: the paper's 80 % quantiles of the cross-validation v2v error (BU-3DFE), mm
PAPER_Q80 = {"pca": 3.23, "wavelet": 3.88}
METHODS = ("pca", "wavelet", "nricp")
LABEL = {"pca": "global PCA", "wavelet": "local wavelet", "nricp": "nricp (no prior)"}


@dataclass
class Config:
    """Sizes of one protocol (see :data:`PRESETS`)."""

    name: str
    train: int               # training identities
    folds: int               # cross-validation folds
    cv_per_fold: int         # held-out faces fitted per fold (None: all)
    heldout: int             # held-out test faces for the initialization table
    occlusion_faces: int
    noisy_faces: int
    points: int              # points per simulated scan / scan samples used by the fit
    samples: int             # wavelet: values sampled per coefficient component
    levels: int              # wavelet: levels of the trained model
    max_level: int           # wavelet: finest level fitted
    components: int          # PCA components (capped at T - 1)
    spec_samples: int        # specificity samples
    nricp_iter: int | None   # cap on each of trimesh's 4 stages (None: its defaults, 10)
    occlusions: tuple = ("none", "eye", "mouth", "half", "glasses", "hand_eye", "hand_mouth", "hair")
    # the baseline's share of the fits (trimesh factorises a 4n x 4n system every iteration)
    baseline_cv_per_fold: int | None = 1     # nricp on the first k fitted faces of each fold
    baseline_heldout: int = 1                # ... on the first k held-out faces of section 3
    baseline_auto: bool = False              # ... also after the automatic alignment in section 3
    baseline_occlusion_faces: int = 1        # ... on the first k faces of section 4
    baseline_occlusions: tuple | None = None  # ... under these conditions (None: all)
    noise_mm: float = 0.3
    real_scans: bool = True
    clean_scans: bool = True                 # section 7 (with real_scans and the shared data)
    seed: int = 0
    detail: bool = True                      # the fits' detail stage (False and start "mean": the paper's plain fit)
    start: str = "global"                    # where the wavelet fits start (fitting.api.fit)
    extra: dict = field(default_factory=dict)


PRESETS = {
    "tiny": Config("tiny", train=12, folds=2, cv_per_fold=1, heldout=1, occlusion_faces=1,
                   noisy_faces=1, points=3000, samples=6, levels=4, max_level=1, components=8,
                   spec_samples=30, nricp_iter=1, occlusions=("none", "hand_eye", "glasses"),
                   real_scans=False, clean_scans=False, baseline_cv_per_fold=1,
                   baseline_occlusions=("hand_eye",)),
    "quick": Config("quick", train=40, folds=3, cv_per_fold=2, heldout=1, occlusion_faces=1,
                    noisy_faces=1, points=12000, samples=16, levels=5, max_level=3, components=30,
                    spec_samples=200, nricp_iter=2, baseline_cv_per_fold=1,
                    baseline_occlusions=("none", "eye", "hand_eye", "glasses")),
    "full": Config("full", train=100, folds=10, cv_per_fold=2, heldout=3, occlusion_faces=3,
                   noisy_faces=2, points=20000, samples=30, levels=6, max_level=4, components=30,
                   spec_samples=1000, nricp_iter=5, baseline_cv_per_fold=1, baseline_heldout=2,
                   baseline_auto=True, baseline_occlusion_faces=1),
}


# ----------------------------------------------------------------------------
# small helpers
# ----------------------------------------------------------------------------
class _Log:
    def __init__(self, quiet=False):
        self.t0 = time.perf_counter()
        self.quiet = quiet

    def __call__(self, msg):
        if not self.quiet:
            print(f"[{time.perf_counter() - self.t0:7.1f} s] {msg}", file=sys.stderr, flush=True)

    @property
    def elapsed(self):
        return time.perf_counter() - self.t0


def _stats(values) -> dict:
    from .errors import error_stats
    v = np.asarray(values, dtype=np.float64).ravel()
    d = error_stats(v).to_dict()
    v = v[np.isfinite(v)]
    d["q80"] = float(np.quantile(v, 0.8)) if v.size else None
    return d


def _f(x, nd=2):
    return "–" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{nd}f}"


def _table(headers, rows) -> str:
    out = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def _fitted_mm(res):
    """The fit on the original (training) topology, mm."""
    return res.template_vertices_mm if res.template_vertices is not None else res.vertices_mm


def _shared_data_dir():
    for cand in (Path.cwd().parent / "shared" / "data", Path(__file__).resolve().parents[4] / "shared" / "data"):
        if cand.is_dir():
            return cand
    return None


# ----------------------------------------------------------------------------
# data: training identities and held-out faces from one stream
# ----------------------------------------------------------------------------
@dataclass
class Pool:
    """Training identities ``train`` (TrainingSet) and held-out faces ``test`` (list of (n, 3))."""

    train: object
    test: list
    faces: np.ndarray
    landmarks: dict          # name -> vertex index
    source: str
    how: str                 # how disjointness is ensured


def _draw_pool(source, n_train, n_test, seed) -> Pool:
    from ..data.training import TrainingSet
    text = str(source)
    if text.startswith("synthetic"):
        from .. import synth
        full = synth.training_set(n_train + n_test, seed=seed)
        how = (f"synthetic identities drawn in sequence from default_rng({seed}) "
               f"(synth.training_set): training = first {n_train}, test = the {n_test} after them")
        src = f"synthetic (seed {seed})"
    else:
        from ..data import ict
        path = Path(text)
        if path.is_dir():
            neutral, modes, faces, lms = ict.load_ict_folder(path)
        else:
            neutral, modes, faces, lms = ict.load_ict_npz(path)
        full = ict.sample_ict(neutral, modes, faces, lms, samples=n_train + n_test, seed=seed,
                              source=str(path))
        how = (f"ICT-FaceKit identities w ~ N(0, 1) as rows of default_rng({seed}).standard_normal: "
               f"training = rows 0..{n_train - 1} (= `shapespace train {path.name} --samples {n_train} "
               f"--seed {seed}`), test = rows {n_train}..{n_train + n_test - 1}")
        src = f"{path} (seed {seed})"
    train = TrainingSet(full.shapes[:n_train].copy(), full.faces, full.landmarks, full.units,
                        list(full.names[:n_train]), full.source)
    return Pool(train, [s for s in full.shapes[n_train:]], full.faces, full.landmarks, src, how)


def _truth_landmarks(pool, shape) -> dict:
    return {n: shape[i] for n, i in pool.landmarks.items()}


def _eval_names(model_landmarks: dict, truth: dict) -> list:
    """Evaluation landmarks: the Multi-PIE 68 when present, else every named one, less those
    at the alignment landmarks (the 8 default ones are not evaluated)."""
    from ..fitting.api import DEFAULT_LANDMARKS
    digits = [str(i) for i in range(68) if str(i) in model_landmarks and str(i) in truth]
    names = digits or [n for n in model_landmarks if n in truth]
    used = np.array([truth[n] for n in DEFAULT_LANDMARKS if n in truth]).reshape(-1, 3)
    return [n for n in names if not np.any(np.all(np.abs(used - truth[n]) < 1e-9, axis=1))]


# ----------------------------------------------------------------------------
# models
# ----------------------------------------------------------------------------
def _train_models(ts, cfg, like=None):
    from ..models.pca import PCAModel
    from ..models.wavelet import WaveletModel
    comps = min(cfg.components, ts.n_shapes - 1)
    base, levels = (5, 7), cfg.levels
    if like is not None and "wavelet" in like:
        w = like["wavelet"]
        base = tuple(w.training_.get("base", base)) if getattr(w, "training_", None) else base
        levels = int(w.geometry_image_.levels)
    if like is not None and "pca" in like:
        comps = min(int(like["pca"].n_params), ts.n_shapes - 1)
    return {"pca": PCAModel(n_components=comps).fit(ts),
            "wavelet": WaveletModel(base=base, levels=levels).fit(ts)}


def _model_stream(model, source=None):
    """(samples, seed) of an ICT training record (``... (samples=T, seed=S)``), or None.

    With ``source``, None unless the record names the same file.
    """
    tr = getattr(model, "training_", None) or {}
    text = str(tr.get("source", ""))
    m = re.search(r"samples=(\d+), seed=(\d+)", text)
    if not m or (source is not None and Path(str(source)).name not in text):
        return None
    return int(m.group(1)), int(m.group(2))


# ----------------------------------------------------------------------------
# fitting helpers
# ----------------------------------------------------------------------------
def _fit(model, scan, cfg, landmarks=None, align="landmarks", **kw):
    from ..fitting.api import fit
    level = min(cfg.max_level, int(np.max(model.levels_of_coef_))) if model.kind == "wavelet" else None
    kw.setdefault("detail", cfg.detail)
    kw.setdefault("start", cfg.start)
    return fit(model, scan, landmarks=landmarks, align=align, max_level=level, samples=cfg.samples,
               n_scan_samples=cfg.points, seed=cfg.seed, **kw)


def _nn_pass(points, vertices, reps=7):
    """Seconds of one nearest-neighbour pass of ``vertices`` into ``points`` (median of reps)."""
    from ..fitting.energy import ScanTarget
    target = ScanTarget(points)
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        target.nearest(vertices)
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def _template(models):
    """The baseline's template: the mean face on the training topology, with its landmarks."""
    if "pca" in models:
        m = models["pca"]
        return m.mean_, m.faces_, dict(m.landmarks_)
    m = models["wavelet"]
    return m.template_mean_, m.template_faces_, dict(m.template_landmarks_)


def _baseline(models, points, cfg, landmarks=None, align="landmarks", distance_mesh=None):
    from .baseline import nricp_fit
    tv, tf, tl = _template(models)
    return nricp_fit(tv, tf, tl, points, scan_landmarks=landmarks, align=align,
                     distance_mesh=distance_mesh, max_iter=cfg.nricp_iter, seed=cfg.seed)


def _align_landmarks(truth_lm):
    from ..fitting.api import DEFAULT_LANDMARKS
    return {n: truth_lm[n] for n in DEFAULT_LANDMARKS if n in truth_lm}


# ----------------------------------------------------------------------------
# sections
# ----------------------------------------------------------------------------
def section_measures(models, ts, cfg, out, log):
    from . import measures
    from . import wavelet_stats as ws
    from ..align.procrustes import generalized_procrustes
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
            _figure_levels(comp, gen, res["wavelet"]["variability_rms_mm_by_level"], spec,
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


def _figure_levels(comp, gen, var, spec, path):
    from ..io.figures import pyplot, save_figure
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    axes[0].plot(comp.d, 100 * comp.mean, "o-")
    axes[0].set(xlabel="finest level l", ylabel="variance explained (%)", title="Compactness (levels 0..l)")
    axes[1].errorbar(gen.d, gen.mean, yerr=gen.std, fmt="o-", capsize=2)
    axes[1].set(xlabel="finest level l", ylabel="mean vertex distance (mm)",
                title="Generalization (leave one out)")
    axes[2].bar(np.arange(len(var)), var)
    axes[2].set(xlabel="level", ylabel="rms displacement at 1 sigma (mm)",
                title=f"Variability; specificity {spec.mean[0]:.2f} mm")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)


def section_cv(pool, models, cfg, out, log, timing):
    from .scans_sim import occluded_scan
    from .errors import figure_cumulative
    ts = pool.train
    t = ts.n_shapes
    rng = np.random.default_rng(cfg.seed + 101)
    order = rng.permutation(t)
    folds = np.array_split(order, cfg.folds)
    errors = {m: [] for m in METHODS}
    same = {m: [] for m in METHODS}          # on the faces the baseline was run on
    per_face = {m: [] for m in METHODS}
    fold_rows = []
    from ..data.training import TrainingSet
    for k, held in enumerate(folds):
        keep = np.setdiff1d(np.arange(t), held)
        sub = TrainingSet(ts.shapes[keep], ts.faces, ts.landmarks, ts.units,
                          [ts.names[i] for i in keep], ts.source)
        fold_models = _train_models(sub, cfg, like=models)
        fitted_ids = held if cfg.cv_per_fold is None else held[:cfg.cv_per_fold]
        for n_i, i in enumerate(fitted_ids):
            truth = ts.shapes[i]
            lm_all = _truth_landmarks(pool, truth)
            lm = _align_landmarks(lm_all)
            scan = occluded_scan(truth, ts.faces, lm_all, "none", np.random.default_rng(cfg.seed + 1000 + int(i)),
                                 n_points=cfg.points, noise_mm=cfg.noise_mm)
            row = {"fold": k, "face": ts.names[i]}
            with_baseline = cfg.baseline_cv_per_fold is None or n_i < cfg.baseline_cv_per_fold
            for kind, model in fold_models.items():
                res = _fit(model, scan.points, cfg, landmarks=lm, units="mm")
                e = np.linalg.norm(_fitted_mm(res) - truth, axis=1)
                errors[kind].append(e)
                if with_baseline:
                    same[kind].append(e)
                per_face[kind].append(float(e.mean()))
                row[kind] = float(e.mean())
                timing.add_fit(kind, res, scan.points)
            if with_baseline:
                b = _baseline(fold_models, scan.points, cfg, landmarks=lm)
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
           "v2v_mm": {m: _stats(np.concatenate(errors[m])) for m in METHODS if errors[m]},
           "faces_per_method": {m: len(errors[m]) for m in METHODS},
           "v2v_mm_baseline_faces": {m: _stats(np.concatenate(same[m])) for m in METHODS if same[m]},
           "per_face_mean_mm": {m: _stats(per_face[m]) for m in METHODS if per_face[m]},
           "paper_q80_mm": PAPER_Q80}
    try:
        figure_cumulative({LABEL[m]: np.concatenate(errors[m]) for m in METHODS if errors[m]},
                          out / "cv_cumulative.png",
                          title=f"{cfg.folds}-fold cross-validation, v2v error", max_mm=8.0)
        res["figure"] = "cv_cumulative.png"
    except ShapespaceError as exc:
        log(f"no figure: {exc}")
    return res


class Timing:
    """Fit times collected over the run's cross-validation fits, with NN passes beside them."""

    def __init__(self):
        self.rows = {}

    def add_fit(self, kind, res, points):
        nn = _nn_pass(points, res.vertices_mm)
        r = self.rows.setdefault(kind, {"total_s": [], "fit_s": [], "nn_pass_s": [], "levels_s": [],
                                        "vertices": int(len(res.vertices)), "params": int(res.params.size)})
        r["total_s"].append(float(res.timings["total"]))
        r["fit_s"].append(float(res.timings["fit"]))
        r["nn_pass_s"].append(nn)
        if "seconds_per_level" in res.stats:
            r["levels_s"].append([float(x) for x in res.stats["seconds_per_level"]])

    def add_baseline(self, b, points):
        nn = _nn_pass(points, b.vertices)
        r = self.rows.setdefault("nricp", {"total_s": [], "fit_s": [], "nn_pass_s": [], "levels_s": [],
                                           "vertices": int(len(b.vertices)), "params": int(b.vertices.size)})
        r["total_s"].append(float(b.seconds))
        r["fit_s"].append(float(b.seconds))
        r["nn_pass_s"].append(nn)

    def summary(self):
        out = {}
        for kind, r in self.rows.items():
            nn = float(np.median(r["nn_pass_s"]))
            tot = float(np.median(r["total_s"]))
            row = {"fits": len(r["total_s"]), "total_s": tot, "fit_s": float(np.median(r["fit_s"])),
                   "nn_pass_s": nn, "ratio_to_nn_pass": tot / nn, "vertices": r["vertices"],
                   "params": r["params"], "total_s_runs": r["total_s"]}
            if r["levels_s"]:
                n = min(len(x) for x in r["levels_s"])
                lv = np.median(np.array([x[:n] for x in r["levels_s"]]), axis=0)
                row["levels"] = [{"level": i, "s": float(s), "ratio_to_nn_pass": float(s / nn)}
                                 for i, s in enumerate(lv)]
            out[kind] = row
        return out


def _real_scans(cfg, data_dir, scans_dir, model_landmarks, log):
    """Test scans beyond the held-out faces: the shared real scans and a user's folder."""
    from ..io.scans import SCAN_SUFFIXES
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
        from ..batch.plan import find_landmarks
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
    from ..io.scans import read_scan
    from ..io.landmarks import read_landmarks
    from ..fitting.energy import scan_points_for_fit
    from .scans_sim import occluded_scan
    rows = []
    renders = []
    # held-out faces: noisy point clouds with known landmarks and correspondence
    for j in range(cfg.heldout):
        truth = pool.test[j]
        lm_all = _truth_landmarks(pool, truth)
        lm = _align_landmarks(lm_all)
        scan = occluded_scan(truth, pool.faces, lm_all, "none", np.random.default_rng(cfg.seed + 5000 + j),
                             n_points=cfg.points, noise_mm=cfg.noise_mm)
        name = f"held-out face {j + 1}"
        panels = [_scan_panel(scan.points, scan.labels, f"{name}: scan")]
        for align in ("landmarks", "auto"):
            for kind, model in models.items():
                res = _fit(model, scan.points, cfg, landmarks=lm if align == "landmarks" else None,
                           align=align, units="mm")
                names = _eval_names(res.landmarks, lm_all)
                got = res.landmarks_mm()
                lmd = np.array([np.linalg.norm(got[n] - lm_all[n]) for n in names])
                v2v = np.linalg.norm(_fitted_mm(res) - truth, axis=1)
                rows.append({"scan": name, "method": kind, "align": align,
                             "landmarks_mm": _stats(lmd), "landmark_names": len(names),
                             "surface_mm": res.distance_stats(), "covered_surface_mm": res.distance_stats(True),
                             "v2v_mm": _stats(v2v), "coverage": res.coverage(),
                             "seconds": res.timings["total"]})
                if align == "landmarks":
                    panels.append({"vertices": _fitted_mm(res), "faces": pool.faces, "values": v2v,
                                   "title": f"{LABEL[kind]}: v2v"})
            if j >= cfg.baseline_heldout or (align == "auto" and not cfg.baseline_auto):
                continue
            b = _baseline(models, scan.points, cfg, landmarks=lm if align == "landmarks" else None,
                          align=align)
            tl = _template(models)[2]
            names = [n for n in _eval_names(tl, lm_all)]
            lmd = np.array([np.linalg.norm(b.vertices[tl[n]] - lm_all[n]) for n in names])
            v2v = np.linalg.norm(b.vertices - truth, axis=1)
            rows.append({"scan": name, "method": "nricp", "align": align, "landmarks_mm": _stats(lmd),
                         "landmark_names": len(names), "surface_mm": b.distance_stats(),
                         "covered_surface_mm": b.distance_stats(True),
                         "coverage": float(np.mean(b.distances <= 10.0)),
                         "v2v_mm": _stats(v2v), "seconds": b.seconds})
            if align == "landmarks":
                panels.append({"vertices": b.vertices, "faces": pool.faces, "values": v2v,
                               "title": f"{LABEL['nricp']}: v2v"})
        renders.append((f"init_heldout_{j + 1}.png", panels, f"{name}, landmark alignment: "
                        "vertex-to-vertex error"))
        log(f"initialization: {name} done")
    # real scans and the user's folder
    for item in _real_scans(cfg, data_dir, scans_dir, model_landmarks, log):
        scan_obj = read_scan(item["path"])
        s2mm = scan_obj.scale_to_mm
        scan_lm = None
        if item["landmarks"] is not None:
            names, pts = read_landmarks(item["landmarks"])
            mnames = item["model_landmarks"] or names
            if mnames is None:
                log(f"{item['name']}: unnamed landmarks and no --model-landmarks: automatic alignment only")
            else:
                if len(mnames) != len(pts):
                    raise ShapespaceError(f"{item['landmarks']}: {len(pts)} landmarks for "
                                          f"{len(mnames)} model landmark names")
                scan_lm = {n: p * s2mm for n, p in zip(mnames, pts)}
        pts_mm, _ = scan_points_for_fit(scan_obj, cfg.points, rng=cfg.seed)
        panels = [{"vertices": None, "faces": None, "title": f"{item['name']}: scan"}]
        shown = None
        for align in (("landmarks", "auto") if scan_lm else ("auto",)):
            for kind, model in models.items():
                try:
                    res = _fit(model, scan_obj, cfg,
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
                    row["landmarks_mm"] = _stats(d)
                    row["landmark_names"] = len(d)
                rows.append(row)
                if align == ("landmarks" if scan_lm else "auto"):
                    panels.append({"vertices": res.vertices_mm, "faces": res.faces, "values": res.distances,
                                   "title": f"{LABEL[kind]}: surface dist."})
                    shown = res.vertices_mm if shown is None else shown
            if align == "auto" and scan_lm and not cfg.baseline_auto:
                continue
            try:
                b = _baseline(models, pts_mm, cfg, landmarks=scan_lm if align == "landmarks" else None,
                              align=align, distance_mesh=(scan_obj.points, scan_obj.faces))
                row = {"scan": item["name"], "method": "nricp", "align": align,
                       "surface_mm": b.distance_stats(), "covered_surface_mm": b.distance_stats(True),
                       "coverage": float(np.mean(b.distances <= 10.0)), "seconds": b.seconds}
                if scan_lm:
                    tl = _template(models)[2]
                    d = np.array([np.linalg.norm(b.vertices[tl[n]] - scan_lm[n]) for n in scan_lm if n in tl])
                    row["landmarks_mm"] = _stats(d)
                    row["landmark_names"] = len(d)
                rows.append(row)
                if align == ("landmarks" if scan_lm else "auto"):
                    panels.append({"vertices": b.vertices, "faces": _template(models)[1], "values": b.distances,
                                   "title": f"{LABEL['nricp']}: surface dist."})
            except ShapespaceError as exc:
                rows.append({"scan": item["name"], "method": "nricp", "align": align, "error": str(exc)})
        if shown is not None:
            lo, hi = shown.min(0) - 15.0, shown.max(0) + 15.0
            inside = np.all((scan_obj.points >= lo) & (scan_obj.points <= hi), axis=1)
            panels[0]["vertices"] = scan_obj.points[inside]
            stem = re.sub(r"[^A-Za-z0-9]+", "_", Path(item["path"]).stem)
            renders.append((f"init_{stem}.png", panels, f"{item['name']}: fits coloured by surface distance"))
        log(f"initialization: {item['name']} done")
    figures = _render_all(renders, out, log)
    return {"rows": rows, "figures": figures}


#: scan point colours by label: face, occluder, outlier
_LABEL_RGB = np.array([[0.35, 0.35, 0.38], [0.95, 0.45, 0.1], [0.85, 0.05, 0.1]])


def _scan_panel(points, labels, title):
    labels = np.zeros(len(points), int) if labels is None else np.asarray(labels, int)
    return {"vertices": points, "faces": None, "colors": _LABEL_RGB[np.clip(labels, 0, 2)], "title": title}


def _render_all(renders, out, log, **kw):
    from .. import synth
    done = []
    for name, panels, title in renders:
        panels = [p for p in panels if p.get("vertices") is not None and len(p["vertices"])]
        try:
            synth.render_grid_png(panels, out / name, title=title, value_range=(0.0, 5.0),
                                  value_label="error (mm)", **kw)
            done.append(name)
        except ShapespaceError as exc:
            log(f"no render {name}: {exc}")
    return done


def section_occlusion(pool, models, cfg, out, log):
    from .scans_sim import occluded_scan
    conds = list(cfg.occlusions)
    whole = {(m, c): [] for m in METHODS for c in conds}
    outside = {(m, c): [] for m in METHODS for c in conds}
    maps = {(m, c): [] for m in METHODS for c in conds}
    shares = {c: [] for c in conds}
    scans_panels = []
    first = cfg.heldout
    for j in range(cfg.occlusion_faces):
        truth = pool.test[first + j]
        lm_all = _truth_landmarks(pool, truth)
        lm = _align_landmarks(lm_all)
        for ci, cond in enumerate(conds):
            scan = occluded_scan(truth, pool.faces, lm_all, cond,
                                 np.random.default_rng(cfg.seed + 7000 + 100 * j + ci),
                                 n_points=cfg.points, noise_mm=cfg.noise_mm)
            shares[cond].append(float(scan.unseen.mean()))
            if j == 0:
                scans_panels.append(_scan_panel(scan.points, scan.labels, cond))
            fits = {}
            for kind, model in models.items():
                res = _fit(model, scan.points, cfg, landmarks=lm, units="mm")
                fits[kind] = _fitted_mm(res)
            if j < cfg.baseline_occlusion_faces and (cfg.baseline_occlusions is None
                                                      or cond in cfg.baseline_occlusions):
                fits["nricp"] = _baseline(models, scan.points, cfg, landmarks=lm).vertices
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
                         "whole_mm": _stats(np.concatenate(whole[(kind, cond)])),
                         "outside_mm": _stats(np.concatenate(outside[(kind, cond)]))})
    res = {"faces": cfg.occlusion_faces, "conditions": conds, "rows": rows}
    mean_face, mean_faces, _ = _template(models)
    panels = []
    for kind in METHODS:
        for cond in conds:
            if maps[(kind, cond)]:
                panels.append({"vertices": mean_face, "faces": mean_faces,
                               "values": np.median(np.stack(maps[(kind, cond)]), axis=0),
                               "title": f"{LABEL[kind]}, {cond}"})
    res["figures"] = _render_all([("occlusion_scans.png", scans_panels, "simulated occluded scans "
                                   "(face 1; grey: face, orange: occluder)")], out, log, ncols=len(conds),
                                 colorbar=False)
    res["figures"] += _render_all([("occlusion_median_maps.png", panels,
                                   f"median v2v error over {cfg.occlusion_faces} face(s), on the mean face")],
                                 out, log, ncols=len(conds))
    try:
        _figure_cumulative_grid({c: {LABEL[m]: np.concatenate(whole[(m, c)]) for m in METHODS
                                     if whole[(m, c)]} for c in conds}, out / "occlusion_cumulative.png")
        res["figures"].append("occlusion_cumulative.png")
    except ShapespaceError as exc:
        log(f"no figure: {exc}")
    return res


def _figure_cumulative_grid(curves, path, max_mm=8.0):
    from ..io.figures import pyplot, save_figure
    from .errors import cumulative_curve
    plt = pyplot()
    n = len(curves)
    cols = min(4, n)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.8 * rows), squeeze=False)
    for ax, (cond, data) in zip(axes.ravel(), curves.items()):
        for label, v in data.items():
            t, frac = cumulative_curve(v, max_mm=max_mm)
            ax.plot(t, 100 * frac, label=label)
        ax.set(title=cond, xlim=(0, max_mm), ylim=(0, 100), xlabel="v2v error (mm)", ylabel="% vertices")
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[n:]:
        ax.set_axis_off()
    axes.ravel()[0].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    save_figure(fig, path)


def section_noisy(pool, models, cfg, out, log):
    from .scans_sim import depth_sensor_scan, stereo_scan
    kinds = {"depth sensor": depth_sensor_scan, "stereo": stereo_scan}
    rows = []
    renders = []
    desc = {}
    first = cfg.heldout + cfg.occlusion_faces
    acc = {(m, k): {"whole": [], "seen": [], "surface": []} for m in METHODS for k in kinds}
    for j in range(cfg.noisy_faces):
        truth = pool.test[first + j]
        lm_all = _truth_landmarks(pool, truth)
        lm = _align_landmarks(lm_all)
        for si, (sk, fn) in enumerate(kinds.items()):
            scan = fn(truth, pool.faces, np.random.default_rng(cfg.seed + 9000 + 10 * j + si))
            desc[sk] = scan.description
            panels = [_scan_panel(scan.points, scan.labels, f"{sk} scan ({len(scan.points)} pts)")]
            fits = {}
            for kind, model in models.items():
                res = _fit(model, scan.points, cfg, landmarks=lm, units="mm")
                fits[kind] = (_fitted_mm(res), None)
            b = _baseline(models, scan.points, cfg, landmarks=lm)
            fits["nricp"] = (b.vertices, None)
            from .errors import surface_distance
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
                rows.append({"scan": sk, "method": kind, "whole_mm": _stats(np.concatenate(a["whole"])),
                             "seen_mm": _stats(np.concatenate(a["seen"])),
                             "surface_to_true_points_mm": _stats(np.concatenate(a["surface"]))})
    return {"faces": cfg.noisy_faces, "simulation": desc, "rows": rows,
            "figures": _render_all(renders, out, log)}


#: hyper-box sizes of section 7: the paper's c = 1, and a wider box that lets a model trained on
#: smooth ICT identities follow a real face's detail (at a cost under occlusion, section 4)
CLEAN_BOXES = (1.0, 3.0)


def section_clean_scans(models, cfg, log, data_dir=None):
    """Section 7: both models and nricp on the clean inputs of :mod:`.clean_scans`.

    Runs :func:`~shapespace.evaluate.clean_scans.compare` with the preset's
    ``samples``, ``max_level`` and ``nricp_iter`` on the three inputs of
    ``data_dir``; returns ``{"skipped": reason}`` when the preset or the
    missing data rule it out.
    """
    from . import clean_scans as cs
    if not (cfg.clean_scans and cfg.real_scans):
        return {"skipped": f"not part of the {cfg.name} protocol"}
    if data_dir is None:
        return {"skipped": "no shared data folder"}
    from ..data.ict import NARROW_FACE_VERTICES
    if len(_template(models)[0]) != NARROW_FACE_VERTICES:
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


# ----------------------------------------------------------------------------
# the report
# ----------------------------------------------------------------------------
def run_report(cfg: Config, out, models=None, scans_dir=None, source=None, data_dir=None,
               model_landmarks=None, command=None, quiet=False) -> dict:
    """Run the protocol and write ``report.md``, ``report.json`` and figures into ``out``.

    Parameters
    ----------
    cfg : Config (e.g. ``PRESETS["quick"]``).
    out : output folder (created).
    models : list of model paths, optional (default: trained here on the training identities).
    scans_dir : a folder of the user's scans with landmark files by stem, optional.
    source : training source: an ICT npz / FaceXModel folder or ``"synthetic"`` (default: the
        shared ICT data when present, else synthetic).
    data_dir : the shared data folder (default ``../shared/data`` when present); ``False``: none.
    model_landmarks : names of unnamed landmark files in ``scans_dir``.
    command : the command line, for the report.

    Returns
    -------
    dict
        What ``report.json`` holds.
    """
    log = _Log(quiet)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if data_dir is None:
        data_dir = _shared_data_dir()
    elif data_dir is False:
        data_dir = None
    else:
        data_dir = Path(data_dir)
    if source is None:
        ict_npz = None if data_dir is None else data_dir / "ict-facekit" / "ict_narrow_face_mm.npz"
        source = str(ict_npz) if ict_npz is not None and ict_npz.is_file() else "synthetic"
    loaded = {}
    if models:
        from ..io.modelfile import load_model
        for p in models:
            m = load_model(p)
            if m.kind in loaded:
                raise ShapespaceError(f"--models: two {m.kind} models given; give one global and/or one wavelet")
            loaded[m.kind] = m
            loaded.setdefault("_paths", {})[m.kind] = str(p)
    paths = loaded.pop("_paths", {})
    n_test = cfg.heldout + cfg.occlusion_faces + cfg.noisy_faces
    seed = cfg.seed
    n_train = cfg.train
    disjoint_note = None
    if loaded:
        streams = {_model_stream(m, source) for m in loaded.values()}
        if len(streams) == 1 and None not in streams:
            (n_model, seed), = streams
            n_train = n_model
            disjoint_note = (f"the given models were trained on {n_model} identities with seed {seed}; "
                             f"test faces are drawn after them")
        else:
            disjoint_note = ("the given models' training identities are unknown: test faces are drawn "
                             "after this report's own training rows; disjointness from the models' "
                             "training data is NOT guaranteed")
    log(f"drawing {n_train} training and {n_test} test identities from {source}")
    pool = _draw_pool(source, n_train, n_test, seed)
    cv_train = pool.train
    if cv_train.n_shapes > cfg.train:
        from ..data.training import TrainingSet
        k = cfg.train
        cv_train = TrainingSet(cv_train.shapes[:k], cv_train.faces, cv_train.landmarks, cv_train.units,
                               cv_train.names[:k], cv_train.source)
    if loaded:
        models_ = loaded
    else:
        t = time.perf_counter()
        models_ = _train_models(pool.train, cfg)
        log(f"trained both models on {pool.train.n_shapes} identities ({time.perf_counter() - t:.1f} s)")
        (out / "models").mkdir(exist_ok=True)
        for kind, m in models_.items():
            m.save(out / "models" / f"{kind}.npz")
            paths[kind] = str(out / "models" / f"{kind}.npz")
    models_ = {k: models_[k] for k in ("pca", "wavelet") if k in models_}
    cmd = command or f"shapespace bench report --out {out}"
    report = {"meta": {
        "command": cmd, "preset": cfg.name, "config": {k: v for k, v in vars(cfg).items() if k != "extra"},
        "source": pool.source, "disjointness": pool.how + ("; " + disjoint_note if disjoint_note else ""),
        "models": paths, "shared_data": None if data_dir is None else str(data_dir),
        "user_scans": None if scans_dir is None else str(scans_dir),
        "machine": {"cpus": os.cpu_count(), "load_average_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
                    "python": platform.python_version(), "platform": platform.platform()},
        "started": time.strftime("%Y-%m-%d %H:%M:%S")}}
    seconds = {}
    timing = Timing()

    def run(name, fn, *a, **kw):
        t = time.perf_counter()
        report[name] = fn(*a, **kw)
        seconds[name] = time.perf_counter() - t
        log(f"{name}: {seconds[name]:.1f} s")

    run("measures", section_measures, models_, pool.train, cfg, out, log)
    run("cross_validation", section_cv, replace_train(pool, cv_train), models_, cfg, out, log, timing)
    run("initialization", section_initialization, pool, models_, cfg, out, log, data_dir=data_dir,
        scans_dir=scans_dir, model_landmarks=model_landmarks)
    run("occlusion", section_occlusion, pool, models_, cfg, out, log)
    run("noisy", section_noisy, pool, models_, cfg, out, log)
    if cfg.clean_scans and cfg.real_scans and data_dir is not None:
        run("clean_scans", section_clean_scans, models_, cfg, log, data_dir=data_dir)
    report["timing"] = timing.summary()
    report["timing"]["note"] = ("medians over the cross-validation fits (same scans for all methods); "
                                "nn_pass_s: one nearest-neighbour query of the fitted vertices into "
                                "the scan's points (k-d tree built beforehand), median of 7, measured "
                                "right after each fit")
    report["meta"]["section_seconds"] = seconds
    report["meta"]["wall_s"] = log.elapsed
    report["meta"]["load_average_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    from ..io.jsontext import json_ready
    report = json_ready(report)
    (out / "report.json").write_text(json.dumps(report, indent=2, allow_nan=False))
    (out / "report.md").write_text(render_markdown(report))
    log(f"wrote {out / 'report.md'} and report.json ({log.elapsed:.0f} s)")
    return report


def replace_train(pool, ts):
    return Pool(ts, pool.test, pool.faces, pool.landmarks, pool.source, pool.how)


# ----------------------------------------------------------------------------
# markdown
# ----------------------------------------------------------------------------
def _st(d, key="mean"):
    return _f(None if not d else d.get(key))


def render_markdown(r) -> str:
    m = r["meta"]
    cfg = m["config"]
    cmd = m["command"]
    src = m["source"]
    lines = [f"# Evaluation report ({m['preset']} protocol)", "",
             f"Command: `{cmd}`  ", f"Started {m['started']}, wall time {m['wall_s']:.0f} s on "
             f"{m['machine']['cpus']} CPUs (load average at start "
             f"{', '.join(f'{x:.1f}' for x in (m['machine']['load_average_start'] or []))}; a shared machine "
             "slows every time below alike).", "",
             f"Data: {src}. {m['disjointness']}.", "",
             f"Models: {', '.join(f'{k}: `{v}`' for k, v in m['models'].items())}. Fits: landmark alignment "
             f"with the 8 default landmarks unless stated, tau 10 mm, box 1, {cfg['points']} scan points, "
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
    # 1 measures
    lines += ["## 1. Model measures (paper Fig. 8 and Fig. 3)", "",
              f"_Produced by `{cmd}`, section `measures`, on the "
              f"{r.get('measures', {}).get('training_faces', '')} training identities of "
              f"{src}; specificity from {cfg['spec_samples']} random samples._", ""]
    ms = r.get("measures", {})
    if "pca" in ms:
        g = ms["pca"]
        rows = []
        for i, d in enumerate(g["generalization"]["d"]):
            rows.append([d, _f(100 * g["compactness"]["mean"][d - 1], 1),
                         f"{_f(g['generalization']['mean'][i])} ± {_f(g['generalization']['std'][i])}",
                         f"{_f(g['specificity']['mean'][i])} ± {_f(g['specificity']['std'][i])}"])
        lines += ["**Global model**", "", _table(["d", "compactness %", "generalization", "specificity"], rows), ""]
        if g.get("figure"):
            lines += [f"![global model measures]({g['figure']})", ""]
    if "wavelet" in ms:
        w = ms["wavelet"]
        rows = [[lv, _f(100 * w["compactness_by_level"]["mean"][i], 1),
                 f"{_f(w['generalization_by_level']['mean'][i])} ± {_f(w['generalization_by_level']['std'][i])}",
                 _f(w["variability_rms_mm_by_level"][i]) if i < len(w["variability_rms_mm_by_level"]) else "–"]
                for i, lv in enumerate(w["compactness_by_level"]["d"])]
        lines += [f"**Local wavelet model** ({w['levels']} levels, {w['grid_points']} grid points; "
                  f"specificity of the full model {_f(w['specificity']['mean'][0])} ± "
                  f"{_f(w['specificity']['std'][0])} mm)", "",
                  _table(["levels 0..l", "compactness %", "generalization", "variability rms at 1 sigma"], rows), ""]
        for key in ("figure", "figure_variability"):
            if w.get(key):
                lines += [f"![local model]({w[key]})", ""]
    # 2 cv
    cv = r.get("cross_validation", {})
    lines += ["## 2. Cross-validation (paper Fig. 9)", "",
              f"_Produced by `{cmd}`, section `cross_validation`: {cv.get('folds')}-fold over "
              f"{cv.get('training_faces')} training identities of {src}; both models retrained per fold; "
              f"{cv.get('faces_fitted')} held-out faces fitted (noisy point clouds, {cv.get('points')} points, "
              f"{cv.get('noise_mm')} mm noise)._", ""]
    rows = []
    for k in METHODS:
        s = cv.get("v2v_mm", {}).get(k)
        if s:
            sb = cv.get("v2v_mm_baseline_faces", {}).get(k, {})
            rows.append([LABEL[k], cv.get("faces_per_method", {}).get(k, ""), _st(s, "mean"),
                         _st(s, "median"), _st(s, "std"), _st(s, "max"), _st(s, "q80"),
                         _f(PAPER_Q80.get(k)) if k in PAPER_Q80 else "–", _st(sb, "mean"), _st(sb, "q80")])
    lines += [_table(["method", "faces", "mean", "median", "std", "max", "q80", "paper q80 (BU-3DFE)",
                      "mean on nricp's faces", "q80 on nricp's faces"], rows), ""]
    if cv.get("figure"):
        lines += [f"![cumulative v2v error]({cv['figure']})", ""]
    # 3 init
    ini = r.get("initialization", {})
    lines += ["## 3. Initialization: landmarks against automatic alignment (paper Tables 2 and 3)", "",
              f"_Produced by `{cmd}`, section `initialization`: held-out faces of {src} as noisy point "
              f"clouds (landmark errors over the Multi-PIE / named landmarks other than the 8 used for "
              f"the alignment, v2v to the truth), the shared real scans (landmark errors over the scan's "
              f"landmarks, the same ones that align them in the landmark rows) and the user's scans; "
              f"surface distance over all fitted vertices, and over the covered ones (within tau = 10 mm "
              f"of the scan: a partial scan leaves the rest far away)._", ""]
    rows = []
    for x in ini.get("rows", []):
        if "error" in x:
            rows.append([x["scan"], LABEL[x["method"]], x["align"], "failed: " + x["error"][:60], "", "", "", "", "", "", ""])
            continue
        lm = x.get("landmarks_mm")
        sf = x.get("surface_mm")
        cov = x.get("coverage")
        rows.append([x["scan"], LABEL[x["method"]], x["align"], _st(lm, "mean"), _st(lm, "median"),
                     _st(lm, "std"), _st(lm, "max"), _st(sf, "mean"), _st(sf, "median"), _st(sf, "max"),
                     _f(None if cov is None else 100 * cov, 0), _st(x.get("covered_surface_mm"), "median"),
                     _st(x.get("v2v_mm"), "mean")])
    lines += [_table(["scan", "method", "alignment", "landmark mean", "median", "std", "max",
                      "surface mean", "median", "max", "coverage %", "covered median", "v2v mean"], rows), ""]
    for fig in ini.get("figures", []):
        lines += [f"![{fig}]({fig})", ""]
    # 4 occlusion
    oc = r.get("occlusion", {})
    lines += ["## 4. Occlusion (paper Tables 4 and 5, Fig. 10)", "",
              f"_Produced by `{cmd}`, section `occlusion`: {oc.get('faces')} held-out face(s) of {src} "
              f"per condition, {cfg['points']} points, {cfg['noise_mm']} mm noise, landmark alignment; "
              "v2v error on the whole face and outside the occluded region (vertices with genuine scan "
              "points near them; 'unseen' is the share without)._", ""]
    rows = []
    for x in oc.get("rows", []):
        w, o = x["whole_mm"], x["outside_mm"]
        rows.append([x["condition"], LABEL[x["method"]], x["faces"], _f(100 * x["unseen_share"], 0),
                     _st(w, "mean"), _st(w, "median"), _st(w, "max"), _st(o, "mean"), _st(o, "median"),
                     _st(o, "max")])
    lines += [_table(["condition", "method", "faces", "unseen %", "whole mean", "median", "max", "outside mean",
                      "median", "max"], rows), ""]
    for fig in oc.get("figures", []):
        lines += [f"![{fig}]({fig})", ""]
    # 5 noisy
    nz = r.get("noisy", {})
    lines += ["## 5. Noisy scans (paper Sec. 5.5)", "",
              f"_Produced by `{cmd}`, section `noisy`: {nz.get('faces')} held-out face(s) of {src}; "
              + "; ".join(f"{k}: {v}" for k, v in nz.get("simulation", {}).items())
              + ". v2v on the whole face and on the vertices the scan sees; surface: distance to the "
                "scan's genuine points._", ""]
    rows = []
    for x in nz.get("rows", []):
        rows.append([x["scan"], LABEL[x["method"]], _st(x["whole_mm"], "mean"), _st(x["whole_mm"], "median"),
                     _st(x["whole_mm"], "max"), _st(x["seen_mm"], "mean"), _st(x["seen_mm"], "median"),
                     _st(x["surface_to_true_points_mm"], "median")])
    lines += [_table(["scan", "method", "whole mean", "median", "max", "seen mean", "median", "surface median"],
                     rows), ""]
    for fig in nz.get("figures", []):
        lines += [f"![{fig}]({fig})", ""]
    # 6 timing
    tm = r.get("timing", {})
    lines += ["## 6. Timing (paper Fig. 7)", "",
              f"_Produced by `{cmd}`, over the cross-validation fits: {tm.get('note', '')}._", ""]
    rows = []
    for k in METHODS:
        t = tm.get(k)
        if t:
            rows.append([LABEL[k], t["fits"], t["vertices"], _f(t["total_s"]), _f(1000 * t["nn_pass_s"], 1),
                         _f(t["ratio_to_nn_pass"], 0)])
    lines += [_table(["method", "fits", "vertices", "time (s, median)", "NN pass (ms)", "time / NN pass"], rows), ""]
    w = tm.get("wavelet", {})
    if w.get("levels"):
        lines += ["Local model per level:", "",
                  _table(["level", "s (median)", "/ NN pass"],
                         [[x["level"], _f(x["s"]), _f(x["ratio_to_nn_pass"], 0)] for x in w["levels"]]), ""]
    sec = m.get("section_seconds", {})
    lines += ["Section wall times: " + ", ".join(f"{k} {v:.0f} s" for k, v in sec.items()) + ".", ""]
    lines += _markdown_clean(r, cmd, m)
    return "\n".join(lines)


def _markdown_clean(r, cmd, m) -> list:
    """Section 7's lines (empty when the section did not run)."""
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
             _f(x["median_mm"]), _f(x["p90_mm"]), _f(x["mean_mm"]), _f(x["max_mm"]),
             _f(x["output_median_mm"]) if "output_median_mm" in x else "",
             _f(x["output_p90_mm"]) if "output_p90_mm" in x else "",
             _f(100 * x["coverage"], 1), _f(x["seconds"]),
             _f(1000 * x["nn_pass_s"], 1), _f(x["passes"], 0)] for x in cl["rows"]]
    lines += [_table(["input", "method", "box", "points", "median", "p90", "mean", "max", "own mesh median",
                      "own mesh p90", "coverage %", "seconds", "NN pass (ms)", "passes"], rows), ""]
    lost = [v for v in cl.get("verdicts", []) if v["loses"]]
    if cl.get("verdicts"):
        lines += [("A shape model loses to nricp (larger median or p90) on: "
                   + "; ".join(f"{v['input']} ({LABEL[v['method']]}, box {v.get('box') or 1:g})"
                               for v in lost) + ".")
                  if lost else "Neither shape model loses to nricp (median and p90) on any clean input.", ""]
    return lines


# ----------------------------------------------------------------------------
# command line
# ----------------------------------------------------------------------------
def _command_line(args) -> str:
    """The command as typed (options in a fixed order)."""
    parts = ["shapespace bench report"]
    parts += ["--tiny"] if args.tiny else ["--quick"] if args.quick else []
    for opt in ("out", "models", "scans", "model_landmarks", "train", "data_dir"):
        v = getattr(args, opt)
        if v:
            parts.append(f"--{opt.replace('_', '-')} {v}")
    if args.no_real_scans:
        parts.append("--no-real-scans")
    from ..bench import fit_flags
    flags = fit_flags(args).strip()
    if flags:
        parts.append(flags)
    if args.seed:
        parts.append(f"--seed {args.seed}")
    return " ".join(parts)


def cmd_bench_report(args) -> int:
    name = "tiny" if args.tiny else "quick" if args.quick else "full"
    cfg = replace(PRESETS[name], seed=args.seed)
    if args.no_real_scans:
        cfg = replace(cfg, real_scans=False)
    from ..bench import model_fit_options
    cfg = replace(cfg, **model_fit_options(args))
    source = args.train
    if source is not None and source != "synthetic" and not source.startswith("synthetic:"):
        if not Path(source).exists():
            raise ShapespaceError(f"--train: {source}: no such file or folder")
    if source is not None and source.startswith("synthetic"):
        source = "synthetic"
    models = [p for p in args.models.split(",") if p] if args.models else None
    for p in models or ():
        if not Path(p).is_file():
            raise ShapespaceError(f"--models: {p}: no such file")
    names = args.model_landmarks.split(",") if args.model_landmarks else None
    data_dir = Path(args.data_dir) if args.data_dir else None
    if data_dir is not None and not data_dir.is_dir():
        raise ShapespaceError(f"--data-dir: {data_dir}: not a folder")
    command = _command_line(args)
    rep = run_report(cfg, args.out, models=models, scans_dir=args.scans, source=source,
                     data_dir=data_dir, model_landmarks=names, command=command)
    cv = rep.get("cross_validation", {}).get("v2v_mm", {})
    print(f"report -> {Path(args.out) / 'report.md'} ({rep['meta']['wall_s']:.0f} s); cross-validation q80: "
          + ", ".join(f"{LABEL[k]} {_f(v.get('q80'))} mm" for k, v in cv.items()))
    return 0
