"""How well a fit completes to the whole head, on ICT identities the model was not trained on.

Test identities come from the training stream (``shapespace train SOURCE
--samples T --seed S`` draws rows 0..T-1 of ``default_rng(S)``; the test
heads are the rows after them). Each true head is turned into a scan: a
point cloud of its narrow face only (``"face"``) or of its face, scalp and
neck (``"head"``), with noise; the fit (landmark alignment from the true
landmarks) is completed to the head and compared with the true head on a
part (``head_and_neck`` by default): vertex-to-vertex distances, mm.
The baseline is the asset's generic neutral head placed on the fitted face
(rigidly), i.e. a head that ignores the identity.
"""
from __future__ import annotations

import time

import numpy as np

from ..align.similarity import fit_similarity
from ..errors import ShapespaceError
from ..geometry.surface import sample_triangles
from .errors import error_stats, surface_distance

#: scan kinds: the head parts whose surface the synthetic scan samples
SCAN_PARTS = {"face": None, "head": ("face", "head_and_neck")}


def held_out_identities(asset, n: int, samples: int, seed: int) -> np.ndarray:
    """Identity weights (n, K) of the ``n`` rows after the ``samples`` training rows of seed ``seed``."""
    w = np.random.default_rng(seed).standard_normal((samples + n, asset.identity_modes.shape[0]))
    return w[samples:]


def training_stream(model, samples=None, seed=None) -> tuple[int, int]:
    """The model's training stream ``(samples, seed)``: its training rows and the seed they were drawn with.

    Each given value is kept; else from the model's training record (``n_shapes``, default 100; the
    seed named in its ``source``, default 0). Held-out identities are the rows after them
    (:func:`held_out_identities`).
    """
    training = model.training_ or {}
    samples = int(training.get("n_shapes", 100) if samples is None else samples)
    if seed is None:                     # the training record's source names its seed
        import re
        m = re.search(r"seed=(\d+)", str(training.get("source", "")))
        seed = int(m.group(1)) if m else 0
    return samples, seed


def true_head(asset, weights) -> np.ndarray:
    """The head (N, 3) of identity ``weights`` (K,), mm."""
    return asset.neutral.astype(np.float64) + np.tensordot(weights, asset.identity_modes, axes=(0, 0))


def synthetic_scan(asset, head, kind: str = "face", n_points: int = 30000, noise: float = 0.1,
                   rng=None) -> np.ndarray:
    """A noisy point cloud (m, 3) of ``head``'s narrow face (``kind="face"``) or of face, scalp and neck."""
    if kind not in SCAN_PARTS:
        raise ShapespaceError(f"scan kind must be one of {', '.join(SCAN_PARTS)}, got {kind!r}")
    rng = np.random.default_rng(rng)
    corners = asset.triangles()
    if SCAN_PARTS[kind] is None:
        is_face = np.zeros(asset.n_vertices, bool)
        is_face[asset.face_vertices] = True
        keep = is_face[corners].all(axis=1)
    else:
        mask = asset.part_mask(SCAN_PARTS[kind])
        keep = mask[corners].all(axis=1)
    points, _ = sample_triangles(head, corners[keep], n_points, rng)
    return points + rng.normal(0.0, noise, points.shape)


def completion_errors(model, n_faces: int = 3, kinds=("face", "head"), part: str = "head_and_neck",
                      samples=None, seed=None, noise: float = 0.1, fit_kw=None) -> dict:
    """Completion error on held-out identities, per scan kind, with the neutral-head baseline.

    Parameters
    ----------
    model : ShapeModel with a head asset
    n_faces : int
        Held-out identities.
    kinds : sequence of {"face", "head"}
    part : str
        Head part the errors are measured on.
    samples, seed : int, optional
        The model's training stream (default: from its training record).
    noise : float
        Scan noise, mm (standard deviation per coordinate).
    fit_kw : dict, optional
        More arguments for :func:`shapespace.fit`.

    Returns
    -------
    dict
        Per kind: ``completed`` (vertex to true vertex), ``completed_surface``
        (vertex to the true skin surface) and ``baseline_neutral_head`` error
        statistics (mm) over all faces' part vertices; ``completed_pose_free``
        and ``baseline_pose_free``, the same after rigidly aligning each head's
        narrow face onto the true one (what remains is the predicted shape, not
        the fitted face's pose error, which tilts the whole head); ``fitted_face`` (the
        fitted narrow face, vertex to vertex), seconds
        of the completion and of the fit; and the faces and settings used.
    """
    from ..fitting.api import fit
    asset = model.require_head()
    samples, seed = training_stream(model, samples, seed)
    names = ["right_eye_outer", "right_eye_inner", "left_eye_inner", "left_eye_outer", "nose_tip",
             "mouth_right", "mouth_left", "chin"]
    lm_idx = [asset.face_vertices[_template_landmark(model, n)] for n in names]
    sl = asset.part_slice(part)
    out = {"faces": int(n_faces), "part": part, "training_samples": samples, "seed": int(seed),
           "noise_mm": noise}
    weights = held_out_identities(asset, n_faces, samples, seed)
    skin = asset.part_mask(("face", "head_and_neck"))
    skin_tri = asset.triangles()
    skin_tri = skin_tri[skin[skin_tri].all(axis=1)]
    for kind in kinds:
        comp, surf, base, face_err, head_s, fit_s = [], [], [], [], [], []
        comp_pose, base_pose = [], []
        for k, w in enumerate(weights):
            truth = true_head(asset, w)
            pts = synthetic_scan(asset, truth, kind, noise=noise, rng=1000 + k)
            t0 = time.perf_counter()
            r = fit(model, pts, landmarks=truth[lm_idx], model_landmarks=names, units="mm",
                    head=True, **(fit_kw or {}))
            fit_s.append(time.perf_counter() - t0 - r.timings.get("head", 0.0))
            head_s.append(r.timings["head"])
            h = r.head.vertices
            comp.append(np.linalg.norm(h[sl] - truth[sl], axis=1))
            surf.append(surface_distance(h[sl], truth, skin_tri))
            face_err.append(np.linalg.norm(h[asset.face_vertices] - truth[asset.face_vertices], axis=1))
            # baseline: the generic head, rigidly placed on the fitted face
            neutral = asset.neutral.astype(np.float64)
            place = fit_similarity(neutral[asset.face_vertices], h[asset.face_vertices], scale=False)
            base.append(np.linalg.norm(place.apply(neutral)[sl] - truth[sl], axis=1))
            # without the fit's pose error: both heads rigidly aligned on the true face first
            fv = asset.face_vertices
            comp_pose.append(np.linalg.norm(
                fit_similarity(h[fv], truth[fv], scale=False).apply(h)[sl] - truth[sl], axis=1))
            base_pose.append(np.linalg.norm(
                fit_similarity(neutral[fv], truth[fv], scale=False).apply(neutral)[sl] - truth[sl], axis=1))
        out[kind] = {"completed": _stats(comp), "completed_surface": _stats(surf),
                     "baseline_neutral_head": _stats(base), "completed_pose_free": _stats(comp_pose),
                     "baseline_pose_free": _stats(base_pose),
                     "fitted_face": _stats(face_err), "head_seconds": float(np.median(head_s)),
                     "fit_seconds": float(np.median(fit_s))}
    return out


def _stats(chunks) -> dict:
    d = np.concatenate(chunks)
    s = error_stats(d).to_dict()
    s["p90"] = float(np.percentile(d, 90))
    return s


def _template_landmark(model, name: str) -> int:
    """Template vertex of a model landmark (the template is the head's narrow face)."""
    lms = getattr(model, "template_landmarks_", None) or model.landmarks_
    if name not in lms:
        raise ShapespaceError(f"model has no landmark {name!r}")
    return int(lms[name])
