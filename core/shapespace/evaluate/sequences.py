"""Synthesised sequences: one held-out identity, an expression per frame, a slowly moving head.

:func:`sequence_frames` makes the frames (noisy point clouds of the face,
scalp and neck of one ICT identity the model was not trained on, each with
a random sparse expression of the head's own shapes: 3 to 6 at 0.3 to 0.8,
:func:`~shapespace.evaluate.expressions.random_expression`; the first frame
neutral), turned and shifted a little from frame to frame as a head moves
during a take. :func:`sequence_errors` fits them as a sequence
(:func:`shapespace.fitting.sequence.fit_frames`) and, frame by frame, as
plain fits, and measures the weights' errors (the worst among the shapes
used, the mean over all), whether every frame has the one identity, and the
seconds of each frame both ways (``shapespace bench sequence``).
"""
from __future__ import annotations

import time

import numpy as np

from ..align.similarity import Similarity
from .expressions import expressive_head, random_expression
from .head_completion import held_out_identities, synthetic_scan, training_stream, true_head

#: the head's turn (degrees about the vertical) and shift (mm, sideways) per frame of a synthesised take
TURN_DEG_PER_FRAME = 0.3
SHIFT_MM_PER_FRAME = 0.2


def _rotation_y(degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def sequence_frames(asset, identity, n_frames: int, rng=0, noise: float = 0.3, n_points: int = 30000,
                    turn_deg: float = TURN_DEG_PER_FRAME, shift_mm: float = SHIFT_MM_PER_FRAME):
    """The frames of a synthesised take of one identity.

    Parameters
    ----------
    asset : HeadAsset
    identity : ndarray (K,)
        The identity's weights (one for every frame).
    n_frames : int
    rng : int or Generator
        Seed of the expressions, the sampling and the noise.
    noise : float
        Scan noise, mm (standard deviation per coordinate).
    n_points : int
        Points per frame.
    turn_deg, shift_mm : float
        The head's turn about the vertical axis and sideways shift per frame.

    Returns
    -------
    frames : list of ndarray (n_points, 3)
        Point clouds of the face, scalp and neck, mm.
    weights : ndarray (n_frames, E)
        Each frame's true expression (frame 0: neutral, all 0).
    """
    rng = np.random.default_rng(rng)
    weights = np.zeros((n_frames, len(asset.expression_names)))
    frames = []
    for i in range(n_frames):
        if i > 0:
            weights[i] = random_expression(asset, rng)
        head = expressive_head(asset, identity, weights[i]) if i else true_head(asset, identity)
        pts = synthetic_scan(asset, head, "head", n_points=n_points, noise=noise, rng=rng)
        centre = pts.mean(axis=0)
        move = Similarity(1.0, _rotation_y(turn_deg * i), np.array([shift_mm * i, 0.0, 0.0]))
        frames.append(move.apply(pts - centre) + centre)
    return frames, weights


def weight_errors(asset, true_weights, fitted: dict) -> dict:
    """A frame's weight errors: ``worst_used`` (the worst among the shapes with a true weight > 0, 0
    without any) and ``mean`` (over all E shapes)."""
    got = np.array([float(fitted.get(n, 0.0)) for n in asset.expression_names])
    err = np.abs(got - np.asarray(true_weights, dtype=np.float64))
    used = np.asarray(true_weights) > 0
    return {"worst_used": float(err[used].max()) if used.any() else 0.0, "mean": float(err.mean())}


def sequence_errors(model, n_frames: int = 30, noise: float = 0.3, samples=None, seed=None, rng=0,
                    plain: bool = True, fit_kw=None) -> dict:
    """Fit a synthesised take as a sequence (and each frame alone); the weights' errors and the seconds.

    Parameters
    ----------
    model : ShapeModel with a head asset
    n_frames : int
    noise : float
        Scan noise, mm.
    samples, seed : int, optional
        The ICT identities the model was trained on (rows ``0..samples-1``
        of ``seed``'s draw); the take's identity is the row after them.
        Default: the model's training record, else 100 and 0.
    rng : int
        Seed of the frames.
    plain : bool
        Also fit every frame after the first alone (the plain fit the
        sequence's frames are timed against).
    fit_kw : dict, optional
        More options for the fits (``tau``, ``expression``...).

    Returns
    -------
    dict
        ``frames``: per frame ``worst_used``, ``mean``, ``seconds`` (in the
        sequence) and ``plain_seconds``; ``summary``: the worst of
        ``worst_used`` over the frames, the mean of ``mean``, whether every
        frame has the neutral frame's identity (``same_identity``), the
        frames aligned again after a poor tracked fit (``realigned``), the
        plain fits' ``plain_worst_used`` and ``plain_mean``, the mean
        seconds of the frames after the first in the sequence and alone, and
        their ratio.
    """
    from ..fitting.api import fit
    from ..fitting.sequence import expression_weights, fit_frames
    asset = model.require_head()
    samples, seed = training_stream(model, samples, seed)
    identity = held_out_identities(asset, 1, samples, seed)[0]
    frames, truth = sequence_frames(asset, identity, n_frames, rng=rng, noise=noise)
    kw = dict({"expression": "fit"}, **(fit_kw or {}), units="mm")     # the plain fits fit it too
    rows, first = [], None
    for it in fit_frames(model, frames, **kw):        # each frame's plain fit right after it: the same load
        first = it.result if first is None else first
        row = {"frame": it.index, "status": it.status, "error": it.error, "seconds": it.seconds}
        if it.status == "ok":
            row.update(weight_errors(asset, truth[it.index], expression_weights(it.result)))
            row["identity_change"] = float(np.abs(np.asarray(it.result.params) - first.params).max())
            row["realigned"] = "tracking" in it.result.settings.get("alignment", {})
        if plain and it.index > 0:
            t0 = time.perf_counter()
            alone = fit(model, frames[it.index], **kw)
            row["plain_seconds"] = time.perf_counter() - t0
            errors = weight_errors(asset, truth[it.index], expression_weights(alone))
            row.update(plain_worst_used=errors["worst_used"], plain_mean=errors["mean"])
        rows.append(row)
    rows.sort(key=lambda r: r["frame"])
    ok = [r for r in rows if r["status"] == "ok"]
    later = [r for r in rows if r["frame"] > 0]
    seq_s = float(np.mean([r["seconds"] for r in later])) if later else None
    plain_s = float(np.mean([r["plain_seconds"] for r in later])) if plain and later else None
    summary = {"frames": n_frames, "fitted": len(ok),
               "worst_used": max(r["worst_used"] for r in ok), "mean": float(np.mean([r["mean"] for r in ok])),
               "same_identity": all(r["identity_change"] == 0.0 for r in ok),
               "realigned": sum(r["realigned"] for r in ok),
               "plain_worst_used": max((r["plain_worst_used"] for r in later if "plain_worst_used" in r), default=None),
               "plain_mean": float(np.mean([r["plain_mean"] for r in later])) if plain and later else None,
               "neutral_frame_s": rows[0]["seconds"], "sequence_frame_s": seq_s, "plain_frame_s": plain_s,
               "ratio": seq_s / plain_s if seq_s and plain_s else None, "noise_mm": noise}
    return {"frames": rows, "summary": summary}
