"""The report's run: draw the identities, train or load the models, run each section, write the files."""
from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

from ...errors import ShapespaceError
from ..shared_data import shared_data_dir
from .config import Config
from .initialization import section_initialization
from .markdown import render_markdown
from .protocol import Log, Timing, draw_pool, model_stream, replace_train, train_models
from .sections import (section_clean_scans, section_cv, section_expressions, section_measures, section_noisy,
                       section_occlusion)

__all__ = ["run_report"]

#: what ``report.json`` says of the timing section's figures
_TIMING_NOTE = ("medians over the cross-validation fits (same scans for all methods); "
                "nn_pass_s: one nearest-neighbour query of the fitted vertices into "
                "the scan's points (k-d tree built beforehand), median of 7, measured "
                "right after each fit")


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
    log = Log(quiet)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if data_dir is None:
        data_dir = shared_data_dir()
    elif data_dir is False:
        data_dir = None
    else:
        data_dir = Path(data_dir)
    if source is None:
        ict_npz = None if data_dir is None else data_dir / "ict-facekit" / "ict_narrow_face_mm.npz"
        source = str(ict_npz) if ict_npz is not None and ict_npz.is_file() else "synthetic"
    loaded, paths = _load_models(models)
    n_test = cfg.heldout + cfg.occlusion_faces + cfg.noisy_faces
    n_train, seed, disjoint_note = _training_stream(loaded, source, cfg)
    log(f"drawing {n_train} training and {n_test} test identities from {source}")
    pool = draw_pool(source, n_train, n_test, seed)
    cv_train = _cv_training_set(pool, cfg)
    if loaded:
        models_ = loaded
    else:
        t = time.perf_counter()
        models_ = train_models(pool.train, cfg)
        log(f"trained both models on {pool.train.n_shapes} identities ({time.perf_counter() - t:.1f} s)")
        paths.update(_save_models(models_, out))
    models_ = {k: models_[k] for k in ("pca", "wavelet") if k in models_}
    report = {"meta": _meta(cfg, command or f"shapespace bench report --out {out}", pool, disjoint_note, paths,
                            data_dir, scans_dir)}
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
    if cfg.expression_faces > 0:
        run("expressions", section_expressions, models_, cfg, log)
    report["timing"] = timing.summary()
    report["timing"]["note"] = _TIMING_NOTE
    report["meta"]["section_seconds"] = seconds
    report["meta"]["wall_s"] = log.elapsed
    report["meta"]["load_average_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    return _write(report, out, log)


def _load_models(models):
    """The given model files by kind, and kind -> path (both empty without ``models``)."""
    loaded, paths = {}, {}
    if models:
        from ...store import load_model
        for p in models:
            m = load_model(p)
            if m.kind in loaded:
                raise ShapespaceError(f"--models: two {m.kind} models given; give one global and/or one wavelet")
            loaded[m.kind] = m
            paths[m.kind] = str(p)
    return loaded, paths


def _training_stream(loaded, source, cfg):
    """``(n_train, seed, note)``: where the test faces start in the stream, and what that guarantees.

    Given models trained on one known ICT stream fix it (their ``samples``
    and ``seed``); otherwise the protocol's own training rows do, and the
    note says that disjointness from the models' training data is not
    guaranteed (None without given models).
    """
    if not loaded:
        return cfg.train, cfg.seed, None
    streams = {model_stream(m, source) for m in loaded.values()}
    if len(streams) == 1 and None not in streams:
        (n_model, seed), = streams
        return n_model, seed, (f"the given models were trained on {n_model} identities with seed {seed}; "
                               f"test faces are drawn after them")
    return cfg.train, cfg.seed, ("the given models' training identities are unknown: test faces are drawn "
                                 "after this report's own training rows; disjointness from the models' "
                                 "training data is NOT guaranteed")


def _cv_training_set(pool, cfg):
    """The cross-validation's identities: the pool's training rows, at most the protocol's ``train``."""
    cv_train = pool.train
    if cv_train.n_shapes > cfg.train:
        from ...data.training import TrainingSet
        k = cfg.train
        cv_train = TrainingSet(cv_train.shapes[:k], cv_train.faces, cv_train.landmarks, cv_train.units,
                               cv_train.names[:k], cv_train.source)
    return cv_train


def _save_models(models, out) -> dict:
    """Write the models trained here into ``out/models``: kind -> path."""
    from ...io.modelfile import save_model
    (out / "models").mkdir(exist_ok=True)
    paths = {}
    for kind, m in models.items():
        save_model(m, out / "models" / f"{kind}.npz")
        paths[kind] = str(out / "models" / f"{kind}.npz")
    return paths


def _meta(cfg, cmd, pool, disjoint_note, paths, data_dir, scans_dir) -> dict:
    """The report's ``meta``: command, protocol, data, models and the machine at the start."""
    return {
        "command": cmd, "preset": cfg.name, "config": {k: v for k, v in vars(cfg).items() if k != "extra"},
        "source": pool.source, "disjointness": pool.how + ("; " + disjoint_note if disjoint_note else ""),
        "models": paths, "shared_data": None if data_dir is None else str(data_dir),
        "user_scans": None if scans_dir is None else str(scans_dir),
        "machine": {"cpus": os.cpu_count(), "load_average_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
                    "python": platform.python_version(), "platform": platform.platform()},
        "started": time.strftime("%Y-%m-%d %H:%M:%S")}


def _write(report, out, log) -> dict:
    """Write ``report.json`` and ``report.md``; the report as written (JSON-ready)."""
    from ...io.jsontext import json_ready
    report = json_ready(report)
    (out / "report.json").write_text(json.dumps(report, indent=2, allow_nan=False))
    (out / "report.md").write_text(render_markdown(report))
    log(f"wrote {out / 'report.md'} and report.json ({log.elapsed:.0f} s)")
    return report
