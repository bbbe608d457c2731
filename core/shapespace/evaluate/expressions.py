"""Expressive scans: how well a fit recovers a known expression and the neutral identity behind it.

Test faces are ICT identities the model was not trained on (the rows after
its training rows, :func:`~shapespace.evaluate.head_completion.held_out_identities`)
with a random sparse expression of the head's own 57 shapes (3 to 6 of them
at 0.3 to 0.8, drawn among the shapes that move the visible skin), sampled
as a noisy point cloud of the face, scalp and neck. Each is fitted with the
expression fitted (``expression="fit"``) and without (``"none"``), from its
true landmarks, and completed to the head. Measured: the weights' errors
(the worst among the shapes used, the mean over all), the neutral head's
narrow face against the true neutral identity (vertex to vertex, mm), and
the gap between the lips of the neutral head (:func:`lip_gap`).
Special faces: both eyes closed (``eyeBlink_L/R`` at 1) and the neutral
face (closed lips where the identity has them; weights should stay near 0).
"""
from __future__ import annotations

import time

import numpy as np

from ..errors import ShapespaceError
from .head_completion import _template_landmark, held_out_identities, synthetic_scan, training_stream, true_head

#: landmarks the fits are aligned by (model template names)
ALIGN_LANDMARKS = ("right_eye_outer", "right_eye_inner", "left_eye_inner", "left_eye_outer", "nose_tip",
                   "mouth_right", "mouth_left", "chin")
#: a shape may be drawn when it moves some visible skin vertex by at least this, mm
VISIBLE_MM = 1.0


def visible_shapes(asset) -> list:
    """Names of the expressions that move the face or the head and neck by at least :data:`VISIBLE_MM`.

    The others (``eyeLook*``, ``PupilDilate_*``) move the eyeballs, which a
    scan of the skin does not see.
    """
    skin = asset.part_mask(("face", "head_and_neck"))
    reach = np.linalg.norm(asset.expression_deltas[:, skin], axis=2).max(axis=1)
    return [n for n, r in zip(asset.expression_names, reach) if r >= VISIBLE_MM]


def random_expression(asset, rng, count=(3, 6), weight=(0.3, 0.8)) -> np.ndarray:
    """A random sparse expression (E,): ``count`` visible shapes at uniform weights in ``weight``."""
    rng = np.random.default_rng(rng)
    names = visible_shapes(asset)
    k = int(rng.integers(count[0], count[1] + 1))
    chosen = rng.choice(len(names), size=k, replace=False)
    e = np.zeros(len(asset.expression_names))
    for i in chosen:
        e[asset.expression_names.index(names[i])] = rng.uniform(*weight)
    return e


def expressive_head(asset, identity, weights) -> np.ndarray:
    """The head (N, 3) mm of ``identity`` weights (K,) with the expression ``weights`` (E,) added."""
    return true_head(asset, identity) + np.tensordot(np.asarray(weights, float), asset.expression_deltas,
                                                     axes=(0, 0))


def _mouth_loop(asset) -> np.ndarray:
    """Head vertices of the narrow face's mouth opening (the boundary loop between the lips)."""
    cache = asset.__dict__.get("_mouth_loop")
    if cache is not None:
        return cache
    from ..geometry.surface import border_loops
    tri = asset.triangles()
    is_face = np.zeros(asset.n_vertices, bool)
    is_face[asset.face_vertices] = True
    tri = tri[is_face[tri].all(axis=1)]
    loops = border_loops(tri, asset.n_vertices)
    neutral = asset.neutral.astype(np.float64)
    face_centre = neutral[asset.face_vertices].mean(axis=0)
    # the mouth: the loop below the face's centre nearest the midline, not the outer rim (the largest)
    loops = loops[:-1]
    below = [lp for lp in loops if neutral[lp, 1].mean() < face_centre[1]]
    if not below:
        raise ShapespaceError("head asset: no mouth opening found in the narrow face")
    mouth = np.array(min(below, key=lambda lp: abs(neutral[lp, 0].mean() - face_centre[0])), np.int64)
    asset.__dict__["_mouth_loop"] = mouth
    return mouth


def lip_gap(asset, head, half_width: float = 4.0, depth: float = 4.0) -> float:
    """The gap between the lips (mm) of ``head`` (N, 3) in the middle of the mouth; near 0: closed lips.

    ICT's lips curl inwards to the narrow face's mouth opening; where they
    meet is in front of it. The lips are the narrow face's vertices within
    ``half_width`` mm of the mouth's centre (left to right), within
    ``depth`` mm above or below the opening's centre and in front of the
    opening, split into upper and lower at that centre (all by the asset's
    neutral, so the same vertices for any head in correspondence); the gap
    is the smallest distance between an upper and a lower one.
    """
    key = ("_lips", float(half_width), float(depth))
    lips = asset.__dict__.get(key)
    if lips is None:
        loop = _mouth_loop(asset)
        neutral = asset.neutral.astype(np.float64)
        centre = neutral[loop].mean(axis=0)
        fv = asset.face_vertices
        v = neutral[fv]
        near = (np.abs(v[:, 0] - centre[0]) <= half_width) & (np.abs(v[:, 1] - centre[1]) <= depth) & \
            (v[:, 2] > neutral[loop, 2].max())
        lips = fv[near & (v[:, 1] >= centre[1])], fv[near & (v[:, 1] < centre[1])]
        if not len(lips[0]) or not len(lips[1]):
            raise ShapespaceError("head asset: no upper or lower lip in front of the mouth opening")
        asset.__dict__[key] = lips
    h = np.asarray(head, dtype=np.float64)
    upper, lower = h[lips[0]], h[lips[1]]
    return float(np.linalg.norm(upper[:, None, :] - lower[None, :, :], axis=2).min())


def _landmark_vertices(model, asset):
    """Head vertices of :data:`ALIGN_LANDMARKS` (the template is the head's narrow face)."""
    return [int(asset.face_vertices[_template_landmark(model, n)]) for n in ALIGN_LANDMARKS]


def fit_expressive(model, identity, weights, mode: str, noise: float = 0.3, rng=0, fit_kw=None) -> dict:
    """Fit one synthesised expressive face and measure it.

    Parameters
    ----------
    model : ShapeModel with a head asset
    identity : ndarray (K,)
        True identity weights.
    weights : ndarray (E,)
        True expression weights.
    mode : {"fit", "none"}
        ``FitOptions.expression``.
    noise : float
        Scan noise, mm (standard deviation per coordinate).
    rng : int
        Seed of the scan's sampling and noise.
    fit_kw : dict, optional
        More arguments for :func:`shapespace.fit`.

    Returns
    -------
    dict
        ``weights`` (fitted, E), ``face_error_mm`` (per narrow-face vertex of
        the neutral head against the true neutral), ``lip_gap_mm`` (neutral
        head) and ``true_lip_gap_mm``, ``seconds`` (fit and head).
    """
    from ..fitting.api import fit
    asset = model.require_head()
    truth = expressive_head(asset, identity, weights)
    neutral = true_head(asset, identity)
    pts = synthetic_scan(asset, truth, "head", noise=noise, rng=rng)
    lm = truth[_landmark_vertices(model, asset)]
    t0 = time.perf_counter()
    r = fit(model, pts, landmarks=lm, model_landmarks=list(ALIGN_LANDMARKS), units="mm", head=True,
            expression=mode, **(fit_kw or {}))
    seconds = time.perf_counter() - t0
    got = np.array([r.expression_weights.get(n, 0.0) for n in asset.expression_names])
    h = r.head.vertices
    fv = asset.face_vertices
    return {"weights": got, "face_error_mm": np.linalg.norm(h[fv] - neutral[fv], axis=1),
            "lip_gap_mm": lip_gap(asset, h), "true_lip_gap_mm": lip_gap(asset, neutral),
            "fit_face_median_mm": float(np.median(r.distances)), "seconds": seconds}


def expression_errors(model, n_faces: int = 3, modes=("fit", "none"), noise: float = 0.3, samples=None,
                      seed=None, fit_kw=None) -> dict:
    """The expressive-scan rows for ``modes``: random expressions, closed eyes and neutral faces.

    Parameters
    ----------
    model : ShapeModel with a head asset
    n_faces : int
        Held-out identities (each gives one random expression, one closed-eyed and one neutral face).
    modes : sequence of {"fit", "none"}
    noise : float
        Scan noise, mm.
    samples, seed : int, optional
        The model's training stream (default: from its training record).
    fit_kw : dict, optional
        More arguments for :func:`shapespace.fit` (``max_level=4``).

    Returns
    -------
    dict
        Per mode: ``random`` (``worst_used_weight_error``: the largest error
        of a used shape's weight over all faces; ``mean_weight_error``: the
        mean over the 57 weights and the faces; ``neutral_face_median_mm``:
        the neutral head's narrow face against the true identity),
        ``closed_eyes`` (``blink_weights_min``: the smaller of
        eyeBlink_L/R over the faces, the face error), ``neutral``
        (``mean_weight``, the largest weight, ``lip_gap_mm`` of the head and
        of the truth, the face error); each with ``seconds`` (median fit).
    """
    asset = model.require_head()
    samples, seed = training_stream(model, samples, seed)
    identities = held_out_identities(asset, n_faces, samples, seed)
    names = asset.expression_names
    blink = np.zeros(len(names))
    blink[[names.index("eyeBlink_L"), names.index("eyeBlink_R")]] = 1.0
    exprs = [random_expression(asset, 500 + k) for k in range(n_faces)]
    out = {"faces": int(n_faces), "noise_mm": noise, "training_samples": samples, "seed": int(seed),
           "expressions": [{n: round(float(w), 3) for n, w in zip(names, e) if w} for e in exprs]}
    for mode in modes:
        rows = {"random": [], "closed_eyes": [], "neutral": []}
        for k, identity in enumerate(identities):
            rows["random"].append((exprs[k], fit_expressive(model, identity, exprs[k], mode, noise, 1000 + k,
                                                            fit_kw)))
            rows["closed_eyes"].append((blink, fit_expressive(model, identity, blink, mode, noise, 2000 + k,
                                                              fit_kw)))
            rows["neutral"].append((np.zeros(len(names)),
                                    fit_expressive(model, identity, np.zeros(len(names)), mode, noise,
                                                   3000 + k, fit_kw)))
        out[mode] = {kind: _summary(kind, got, names) for kind, got in rows.items()}
    return out


def _summary(kind, rows, names) -> dict:
    """One row of :func:`expression_errors` from its (true weights, measured fit) pairs."""
    true = np.array([t for t, _ in rows])
    got = np.array([m["weights"] for _, m in rows])
    err = np.abs(got - true)
    used = true > 0
    face = np.concatenate([m["face_error_mm"] for _, m in rows])
    out = {"neutral_face_median_mm": float(np.median(face)),
           "neutral_face_p90_mm": float(np.percentile(face, 90)),
           "mean_weight_error": float(err.mean()),
           "worst_used_weight_error": float(err[used].max()) if used.any() else None,
           "lip_gap_mm": [round(m["lip_gap_mm"], 3) for _, m in rows],
           "true_lip_gap_mm": [round(m["true_lip_gap_mm"], 3) for _, m in rows],
           "seconds": float(np.median([m["seconds"] for _, m in rows]))}
    if kind == "closed_eyes":
        idx = [names.index("eyeBlink_L"), names.index("eyeBlink_R")]
        out["blink_weights_min"] = float(got[:, idx].min())
    if kind == "neutral":
        out["mean_weight"] = float(got.mean())
        out["max_weight"] = float(got.max())
    return out
