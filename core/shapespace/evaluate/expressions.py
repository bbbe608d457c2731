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
the gap between the lips of the neutral head (:func:`lip_gap`), and per
used shape its separable motion (:func:`identifiability`): what of it no
identity and no other shape can mimic, the evidence a scan holds of it.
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
#: ``bench expression`` splits the used shapes' weight errors at this separable motion, mm rms
SEPARABLE_SPLIT_MM = 0.1


def split_by_separable(used, split: float = SEPARABLE_SPLIT_MM) -> dict:
    """The used shapes' weight errors (:func:`expression_errors`' ``used``) below and at or above ``split``.

    Returns
    -------
    dict
        ``below`` and ``above``: ``count``, ``median_error`` and
        ``worst_error`` (None where no shape falls there) of the used shapes
        whose separable motion at their true weight is below ``split`` mm,
        or at or above it.
    """
    groups = {"below": [], "above": []}
    for face in used or []:
        for u in face:
            if u["separable_mm"] is not None:
                groups["below" if u["separable_mm"] < split else "above"].append(abs(u["fitted"] - u["true"]))
    return {k: {"count": len(v), "median_error": float(np.median(v)) if v else None,
                "worst_error": float(max(v)) if v else None} for k, v in groups.items()}


def visible_shapes(asset) -> list:
    """Names of the expressions that move the face or the head and neck by at least :data:`VISIBLE_MM`.

    The others (``eyeLook*``, ``PupilDilate_*``) move the eyeballs, which a
    scan of the skin does not see.
    """
    skin = asset.part_mask(("face", "head_and_neck"))
    reach = np.linalg.norm(asset.expression_deltas[:, skin], axis=2).max(axis=1)
    return [n for n, r in zip(asset.expression_names, reach) if r >= VISIBLE_MM]


def identifiability(model, names=None) -> list:
    """How much of each expression shape a scan of the skin can tell apart from the identity and the other shapes.

    A fit without correspondences sees a shape mostly through its motion
    along the surface's normal (point-to-plane), and a motion that the
    identity, or another shape, can make as well is not evidence of the
    shape. On the model's template (the narrow face: the PCA model's mesh,
    or a wavelet model's template with its global part as the identity),
    with the mean's vertex normals, each shape's normal motion ``b_k`` (n,)
    at weight 1 is split by least squares against the normal motions of
    the identity components and of the other shapes.

    Parameters
    ----------
    model : ShapeModel with a head asset
        A PCA model, or a wavelet model with a global part.
    names : sequence of str, optional
        The shapes to report (default: :func:`visible_shapes`).

    Returns
    -------
    list of dict, one per shape
        ``name``; ``normal_rms_mm``: the rms over the template's vertices of
        ``b_k`` (mm at weight 1); ``beyond_identity``: the fraction of
        ``|b_k|^2`` outside the span of the identity's normal motions;
        ``beyond_all``: outside the span of the identity's and every other
        shape's; ``separable_mm``: ``normal_rms_mm * sqrt(beyond_all)``, the rms
        of the part of the motion that nothing else in the model can make
        (mm at weight 1).

    Raises
    ------
    ShapespaceError
        A model without expression shapes, or a wavelet model without a global part.
    """
    from ..fitting.expression import expression_basis
    from ..geometry.surface import vertex_normals
    basis = expression_basis(model)
    if basis is None:
        raise ShapespaceError("identifiability: the model has no expression shapes (train it from an ICT head)")
    identity = model if getattr(model, "geometry_image_", None) is None else getattr(model, "global_", None)
    if identity is None:
        raise ShapespaceError("identifiability: the wavelet model has no global part (retrain it with one)")
    mean = np.asarray(identity.mean_, dtype=np.float64)
    faces = getattr(model, "template_faces_", None)
    faces = model.faces_ if faces is None else faces
    normals = vertex_normals(mean, faces)
    along = np.einsum("knj,nj->nk", np.asarray(identity.components_, np.float64), normals)    # (n, d)
    shapes = np.einsum("knj,nj->nk", basis.template, normals)                                # (n, E)
    q, _ = np.linalg.qr(along)
    own = (shapes ** 2).sum(axis=0)
    rest = shapes - q @ (q.T @ shapes)
    beyond_identity = (rest ** 2).sum(axis=0) / np.maximum(own, 1e-300)
    # |b_k| left after the other columns of M = [identity, shapes]: 1 / (M^T M)^-1_kk
    m = np.concatenate([along, shapes], axis=1)
    gram = m.T @ m
    gram[np.diag_indices_from(gram)] += 1e-12 * np.trace(gram) / len(gram)
    inv_diag = np.diag(np.linalg.inv(gram))[along.shape[1]:]
    beyond_all = np.clip(1.0 / (inv_diag * np.maximum(own, 1e-300)), 0.0, 1.0)
    rms = np.sqrt(own / len(mean))
    wanted = visible_shapes(model.require_head()) if names is None else list(names)
    rows = []
    for k, name in enumerate(basis.names):
        if name in wanted:
            rows.append({"name": name, "normal_rms_mm": float(rms[k]), "beyond_identity": float(beyond_identity[k]),
                         "beyond_all": float(beyond_all[k]),
                         "separable_mm": float(rms[k] * np.sqrt(beyond_all[k]))})
    return rows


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
        the neutral head's narrow face against the true identity; ``used``:
        per face, each used shape's true and fitted weight and its separable
        motion at the true weight, from :func:`identifiability`; that
        motion is None for a wavelet model without a global part),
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
    try:
        separable = {r["name"]: r["separable_mm"] for r in identifiability(model)}
    except ShapespaceError:              # a wavelet model without a global part
        separable = {}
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
        out[mode]["random"]["used"] = _used_shapes(rows["random"], names, separable)
    return out


def _used_shapes(rows, names, separable) -> list:
    """Per random face, each used shape: ``name``, ``true`` and ``fitted`` weight, ``separable_mm`` at that weight."""
    return [[{"name": names[i], "true": round(float(t[i]), 3), "fitted": round(float(m["weights"][i]), 3),
              "separable_mm": None if names[i] not in separable else round(float(t[i] * separable[names[i]]), 4)}
             for i in np.flatnonzero(t)] for t, m in rows]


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
