"""The report's protocol: identities, models, fits and timings shared by its sections.

:func:`draw_pool` draws the training identities and the held-out test faces
from one seeded stream; :func:`train_models` trains both models;
:func:`fit_model` and :func:`fit_baseline` fit a scan with the protocol's
settings; :class:`Timing` collects the fit times beside one
nearest-neighbour pass each.
"""
from __future__ import annotations

import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..speed import nn_pass

__all__ = ["Log", "stats", "fitted_mm", "Pool", "draw_pool", "replace_train", "truth_landmarks", "eval_names",
           "train_models", "model_stream", "fit_model", "fit_baseline", "align_landmarks", "Timing"]


class Log:
    """Progress lines on stderr, each with the seconds since the start (silent when ``quiet``)."""

    def __init__(self, quiet=False):
        self.t0 = time.perf_counter()
        self.quiet = quiet

    def __call__(self, msg):
        if not self.quiet:
            print(f"[{time.perf_counter() - self.t0:7.1f} s] {msg}", file=sys.stderr, flush=True)

    @property
    def elapsed(self):
        return time.perf_counter() - self.t0


def stats(values) -> dict:
    """Error statistics of ``values`` (mm) with their 80 % quantile ``q80`` (None when none is finite)."""
    from ..errors import error_stats
    v = np.asarray(values, dtype=np.float64).ravel()
    d = error_stats(v).to_dict()
    v = v[np.isfinite(v)]
    d["q80"] = float(np.quantile(v, 0.8)) if v.size else None
    return d


def fitted_mm(res):
    """The fit on the original (training) topology, mm."""
    return res.template_vertices_mm if res.template_vertices is not None else res.vertices_mm


@dataclass
class Pool:
    """Training identities ``train`` (TrainingSet) and held-out faces ``test`` (list of (n, 3))."""

    train: object
    test: list
    faces: np.ndarray
    landmarks: dict          # name -> vertex index
    source: str
    how: str                 # how disjointness is ensured


def draw_pool(source, n_train, n_test, seed) -> Pool:
    """The first ``n_train`` identities of one seeded stream for training, the ``n_test`` after them for tests."""
    from ...data.training import TrainingSet
    text = str(source)
    if text.startswith("synthetic"):
        from ...data import synthetic
        full = synthetic.training_set(n_train + n_test, seed=seed)
        how = (f"synthetic identities drawn in sequence from default_rng({seed}) "
               f"(data.synthetic.training_set): training = first {n_train}, test = the {n_test} after them")
        src = f"synthetic (seed {seed})"
    else:
        from ...data import ict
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


def truth_landmarks(pool, shape) -> dict:
    """Name -> position (3,) mm of the pool's landmarks on ``shape`` (n, 3)."""
    return {n: shape[i] for n, i in pool.landmarks.items()}


def eval_names(model_landmarks: dict, truth: dict) -> list:
    """Evaluation landmarks: the Multi-PIE 68 when present, else every named one, less those
    at the alignment landmarks (the 8 default ones are not evaluated)."""
    from ...fitting.api import DEFAULT_LANDMARKS
    digits = [str(i) for i in range(68) if str(i) in model_landmarks and str(i) in truth]
    names = digits or [n for n in model_landmarks if n in truth]
    used = np.array([truth[n] for n in DEFAULT_LANDMARKS if n in truth]).reshape(-1, 3)
    return [n for n in names if not np.any(np.all(np.abs(used - truth[n]) < 1e-9, axis=1))]


# ----------------------------------------------------------------------------
# models
# ----------------------------------------------------------------------------
def train_models(ts, cfg, like=None):
    """Both models trained on ``ts`` with the protocol's sizes, or the sizes of the models ``like``."""
    from ...models.pca import PCAModel
    from ...models.wavelet import WaveletModel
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


def model_stream(model, source=None):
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
def fit_model(model, scan, cfg, landmarks=None, align="landmarks", **kw):
    """:func:`shapespace.fit` with the protocol's settings (``kw``: further keywords)."""
    from ...fitting.api import fit
    level = min(cfg.max_level, int(np.max(model.levels_of_coef_))) if model.kind == "wavelet" else None
    kw.setdefault("detail", cfg.detail)
    kw.setdefault("start", cfg.start)
    return fit(model, scan, landmarks=landmarks, align=align, max_level=level, samples=cfg.samples,
               n_scan_samples=cfg.points, seed=cfg.seed, **kw)


def fit_baseline(models, points, cfg, landmarks=None, align="landmarks", distance_mesh=None):
    """The nricp baseline from the models' mean face, with the protocol's iteration cap and seed."""
    from ..baseline import nricp_fit, template
    tv, tf, tl = template(models)
    return nricp_fit(tv, tf, tl, points, scan_landmarks=landmarks, align=align,
                     distance_mesh=distance_mesh, max_iter=cfg.nricp_iter, seed=cfg.seed)


def align_landmarks(truth_lm):
    """The default alignment landmarks among ``truth_lm`` (name -> (3,) mm)."""
    from ...fitting.api import DEFAULT_LANDMARKS
    return {n: truth_lm[n] for n in DEFAULT_LANDMARKS if n in truth_lm}


class Timing:
    """Fit times collected over the run's cross-validation fits, with NN passes beside them."""

    def __init__(self):
        self.rows = {}

    def add_fit(self, kind, res, points):
        """Add a model fit ``res`` of ``points`` and one NN pass measured now."""
        nn = nn_pass(points, res.vertices_mm)
        r = self.rows.setdefault(kind, {"total_s": [], "fit_s": [], "nn_pass_s": [], "levels_s": [],
                                        "vertices": int(len(res.vertices)), "params": int(res.params.size)})
        r["total_s"].append(float(res.timings["total"]))
        r["fit_s"].append(float(res.timings["fit"]))
        r["nn_pass_s"].append(nn)
        if "seconds_per_level" in res.stats:
            r["levels_s"].append([float(x) for x in res.stats["seconds_per_level"]])

    def add_baseline(self, b, points):
        """Add a baseline fit ``b`` of ``points`` and one NN pass measured now."""
        nn = nn_pass(points, b.vertices)
        r = self.rows.setdefault("nricp", {"total_s": [], "fit_s": [], "nn_pass_s": [], "levels_s": [],
                                           "vertices": int(len(b.vertices)), "params": int(b.vertices.size)})
        r["total_s"].append(float(b.seconds))
        r["fit_s"].append(float(b.seconds))
        r["nn_pass_s"].append(nn)

    def summary(self):
        """Per method: fits, median seconds, NN pass and their ratio (per level for the wavelet model)."""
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


def replace_train(pool, ts):
    """``pool`` with the training identities ``ts``."""
    return Pool(ts, pool.test, pool.faces, pool.landmarks, pool.source, pool.how)
