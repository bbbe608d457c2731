"""``shapespace demo``: train on synthetic faces, fit a noisy, occluded synthetic scan.

Runs on a fresh machine with no data: everything comes from
:mod:`shapespace.synth`.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from . import synth
from .data import load_training_set
from .errors import ShapespaceError
from .fitting import DEFAULT_LANDMARKS, fit
from .io.landmarks import write_landmarks
from .io.meshes import write_ply
from .io.modelfile import save_model
from .models.pca import PCAModel
from .progress import ProgressBar
from .render import render_png


def make_demo_scan(seed: int = 7):
    """A synthetic scan: a face not in the training set, posed, noisy, a hand over one eye, outliers.

    Returns
    -------
    dict
        ``synth.scan`` output (``points``, ``landmarks``, ``vertices``, ``faces``, ...).
    """
    from .align.similarity import axis_angle_matrix
    rng = np.random.default_rng(seed)
    identity = synth.random_identity(rng, scale=0.8)
    rot = axis_angle_matrix(np.array([0.2, 1.0, 0.1]), np.deg2rad(12.0))
    pose = (1.0, rot, np.array([15.0, -8.0, 40.0]))
    return synth.scan(identity, seed=seed, n_points=30000, noise_mm=0.3, occlusion="eye",
                      outliers=0.05, pose=pose)


def run_demo(out: Path, verbose: bool = True, n_train: int = 60, wavelet: bool = True) -> dict:
    """Train, fit, and write the results into ``out``; returns a summary dict."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    say = print if verbose else (lambda *a, **k: None)
    ts = load_training_set(f"synthetic:{n_train}", seed=0)
    models = {"pca": PCAModel(n_components=20).fit(ts)}
    say(f"trained a PCA model on {ts.n_shapes} synthetic faces: {models['pca'].n_params} components, "
        f"C(20) = {100 * models['pca'].compactness()[19]:.1f} %")
    if wavelet:
        from .models.wavelet import WaveletModel
        say("training a wavelet model (5 x 7 base, 5 levels) ...")
        models["wavelet"] = WaveletModel(base=(5, 7), levels=5).fit(ts)
        say(f"trained a wavelet model: {models['wavelet'].n_vertices} grid points")
    for kind, model in models.items():
        save_model(model, out / f"model_{kind}.npz")
    scan = make_demo_scan()
    write_ply(out / "scan.ply", scan["points"])
    names = list(DEFAULT_LANDMARKS)
    lm = np.array([scan["landmarks"][n] for n in names])
    lm_path = out / "scan_landmarks.pp"
    write_landmarks(lm_path, names, lm)
    say(f"synthetic scan: {len(scan['points'])} points, noise 0.3 mm, right eye occluded, 5 % outliers")
    summary = {}
    bar = ProgressBar(enabled=verbose)
    for kind, model in models.items():
        result = fit(model, scan["points"], landmarks=lm_path, progress=bar)
        bar.close()
        result.save_ply(out / f"fit_{kind}.ply")
        result.save_report(out / f"fit_{kind}.json")
        truth_err = None
        if kind == "pca":
            truth_err = float(np.linalg.norm(result.vertices - scan["vertices"], axis=1).mean())
        else:
            result.save_ply(out / f"fit_{kind}_template.ply", topology="template")
            truth_err = float(np.linalg.norm(result.template_vertices - scan["vertices"], axis=1).mean())
        st = result.distance_stats()
        summary[kind] = {"surface_median_mm": st["median"], "v2v_mean_mm": truth_err,
                         "seconds": result.timings["total"]}
        say(f"{kind:8s} fit in {result.timings['total']:.2f} s: surface distance median "
            f"{st['median']:.3f} mm, error to the true face {truth_err:.3f} mm")
        try:
            render_png(result.vertices_model, result.faces, out / f"fit_{kind}.png",   # model frame: true views
                       values=result.distances, title=f"{kind} fit, distance to scan",
                       value_range=(0.0, 5.0), value_label="distance to the scan, mm (0 to 5, as the PLY colours)")
        except ShapespaceError as exc:
            say(f"(no picture: {exc})")
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    say(f"results in {out}")
    return summary
