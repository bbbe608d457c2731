"""Fitting a sequence of scans of one face (a performance): one identity for all frames, an expression per frame.

The identity comes from one frame, the neutral frame (the first unless told
otherwise): it gets the whole fit (identity, expression and pose, and the
head when asked for). Every other frame is fitted with that identity held
(``fit(..., identity=RESULT)``: only the pose and the expression are
fitted), so that the frames differ by their expression and pose alone and a
frame costs less than a plain fit of it. A frame that cannot be fitted gives
a failed :class:`FrameFit` with one line naming it; the others go on.

:func:`animation` turns the frames' weights into the keyframes of one
animation of the head's morph weights (the GLB's animation, the Blender
action). Nothing here writes files (:mod:`shapespace.batch.sequence` does).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..errors import ShapespaceError, one_line

#: frames per second of a sequence's animation unless told otherwise
DEFAULT_FPS = 30.0
#: Multi-PIE 68 landmarks that expressions barely move (the jaw line by the ears, the nose, the eye
#: corners): a frame is aligned by the previous frame's fitted ones
STABLE_LANDMARKS = tuple(str(i) for i in (0, 1, 15, 16, 27, 28, 29, 30, 31, 33, 35, 36, 39, 42, 45))


@dataclass
class FrameFit:
    """The outcome of one frame of a sequence.

    Attributes
    ----------
    index : int
        Position of the frame in the sequence (0-based).
    scan : str
        The frame's scan (a path, or what an array frame is called).
    status : {"ok", "failed"}
    result : FitResult or None
        The fit, when ``status == "ok"``; the neutral frame's carries the
        head when one was asked for.
    error : str
        One line naming the frame and the problem, when ``status == "failed"``.
    seconds : float
        Wall time of the frame's fit.
    neutral : bool
        Whether this is the neutral frame (the one the identity comes from).
    """

    index: int
    scan: str
    status: str
    result: object = None
    error: str = ""
    seconds: float = 0.0
    neutral: bool = False


def check_neutral_frame(neutral_frame: int, count: int) -> int:
    """``neutral_frame`` as an index into ``count`` frames (negative counts from the end).

    Raises
    ------
    ShapespaceError
        No frames, or an index outside them (one line).
    """
    if count <= 0:
        raise ShapespaceError("a sequence needs at least one frame")
    k = int(neutral_frame)
    if not -count <= k < count:
        raise ShapespaceError(f"neutral frame must be within 0..{count - 1} (the {count} frames), "
                              f"got {neutral_frame}")
    return k % count


def _frame_name(frame) -> str:
    return str(frame) if not isinstance(frame, np.ndarray) else "<array>"


def _attempt(index, frame, fit_one, neutral=False) -> FrameFit:
    """Run ``fit_one()``; every exception becomes a failed frame with one line naming it."""
    t0 = time.perf_counter()
    name = _frame_name(frame)
    try:
        result = fit_one()
        return FrameFit(index, name, "ok", result=result, seconds=time.perf_counter() - t0, neutral=neutral)
    except ShapespaceError as exc:
        error = one_line(exc)
    except MemoryError:
        error = "MemoryError: out of memory while fitting this frame"
    except Exception as exc:              # one bad frame never stops the sequence
        error = f"{type(exc).__name__}: {one_line(exc)}"
    if not error.startswith(name):
        error = f"{name}: {error}"
    return FrameFit(index, name, "failed", error=error, seconds=time.perf_counter() - t0, neutral=neutral)


def sequence_options(model, options=None, head_options=None, settings=None):
    """The validated options of a sequence's fits (:func:`shapespace.fitting.api.fit_options`).

    Raises
    ------
    ShapespaceError
        A value out of range, ``align="landmarks"`` (a sequence is aligned
        automatically, then frame by frame), a model without the ICT
        expressions, or ``expression="none"``. The expression is fitted
        whatever ``FitOptions.expression``'s default.
    """
    from .api import fit_options
    from .expression import has_expressions
    opts, head = fit_options(model, options, head_options, settings)
    if opts.align == "landmarks":
        raise ShapespaceError("a sequence is aligned automatically (the neutral frame) and then frame by "
                              "frame; align='landmarks' needs landmark files (use 'auto' or 'none')")
    if not has_expressions(model):
        raise ShapespaceError("a sequence fits an expression per frame: the model needs the ICT head's "
                              "expressions (train it from an ICT-FaceKit head source)")
    if opts.expression == "none":
        raise ShapespaceError("expression='none' would leave a sequence's frames nothing but their pose to "
                              "fit; leave it out (a sequence fits the expressions)")
    return opts.replace(expression="fit"), head


def fit_frames(model, frames, *, neutral_frame: int = 0, skip=(), options=None, head_options=None,
               progress=None, **settings):
    """Fit a sequence: the neutral frame first (its identity), then every other frame with that identity held.

    Parameters
    ----------
    model : ShapeModel, or str or path
        A model (or a model file or stored model name, as for
        :func:`shapespace.fit`); the expressions need one that carries the
        ICT head.
    frames : sequence of path, Scan or ndarray (m, 3)
        The frames, in order, read like any scan.
    neutral_frame : int
        The frame the identity is fitted from (negative: from the end).
    skip : iterable of int
        Frames not to fit (done earlier: a resumed run). The neutral frame
        is fitted even when listed (the others need its identity); its item
        then comes with the others' order unchanged.
    options : FitOptions, optional
        How each frame is fitted (as for :func:`shapespace.fit`). With
        ``align`` automatic (the default), the neutral frame is aligned
        automatically and every other frame by the fitted landmarks of the
        last frame fitted well before it (:func:`tracking_landmarks`: no
        search, so a frame costs less than a plain fit; a poor fit from
        there is aligned again automatically); ``"none"``: every frame is in
        model coordinates.
    head_options : HeadOptions, optional
        The neutral frame's head (``head=True``): the neutral identity whose
        shape keys the frames' weights animate. The other frames get no head.
    progress : callable(frame_index, frame_count, FrameFit or None), optional
        Called before each frame's fit (with None) and after it.
    **settings
        Fields of :class:`FitOptions` / :class:`HeadOptions` by name, over
        ``options`` and ``head_options``.

    Yields
    ------
    FrameFit
        The neutral frame's first, then the others in order.

    Raises
    ------
    ShapespaceError
        An option out of range or a bad ``neutral_frame`` (before any fit),
        or a neutral frame that cannot be fitted (one line naming it: no
        other frame can be fitted without its identity).
    """
    from .api import fit, resolve_model
    frames = list(frames)
    k = check_neutral_frame(neutral_frame, len(frames))
    model = resolve_model(model)
    opts, head = sequence_options(model, options, head_options, settings)
    skip = {int(i) % len(frames) for i in skip}

    def report(i, item=None):
        if progress is not None:
            progress(i, len(frames), item)

    report(k)
    first = _attempt(k, frames[k], lambda: fit(model, frames[k], options=opts, head_options=head), neutral=True)
    report(k, first)
    if first.status != "ok":
        raise ShapespaceError(f"{first.error} (the neutral frame {k}: the other frames need its identity)")
    yield first
    track = opts.align in (None, "auto")
    start = first
    for i, frame in enumerate(frames):
        if i == k or i in skip:
            continue
        report(i)
        item = _attempt(i, frame, lambda: _held_fit(fit, model, frame, opts, first, start if track else None))
        report(i, item)
        if item.status == "ok" and (item.result.quality or {}).get("verdict") != "poor":
            start = item
        yield item


def tracking_landmarks(model, result) -> dict:
    """A fit's landmarks that align the next frame: :data:`STABLE_LANDMARKS` (all, for a model without
    them), name -> point (3,) in the scan's units."""
    names = [n for n in STABLE_LANDMARKS if n in result.landmarks and n in model.landmarks_]
    if len(names) < 4:
        names = [n for n in result.landmarks if n in model.landmarks_]
    return {n: np.asarray(result.landmarks[n], dtype=np.float64) for n in names}


def _held_fit(fit, model, frame, opts, first, start):
    """A frame's fit with the neutral frame's identity held, aligned by ``start``'s (an earlier frame's)
    fitted landmarks when given; a poor fit from there is fitted again with the automatic alignment."""
    if start is None:
        return fit(model, frame, options=opts, identity=first.result)
    result = fit(model, frame, landmarks=tracking_landmarks(model, start.result),
                 options=opts.replace(align="landmarks", model_landmarks=None), identity=first.result)
    if (result.quality or {}).get("verdict") == "poor":
        result = fit(model, frame, options=opts.replace(align="auto"), identity=first.result)
        result.settings["alignment"]["tracking"] = f"frame {start.index}'s pose gave a poor fit: aligned again"
    else:
        result.settings["alignment"]["tracked_from"] = start.index
    return result


def expression_weights(result) -> dict:
    """A frame's fitted expression weights: name -> weight in [0, 1] (empty for a fit without them)."""
    return dict(getattr(result, "expression_weights", None) or {})


def animation(frame_weights, names, fps: float = DEFAULT_FPS) -> dict:
    """The keyframes of one animation of the morph weights: frame ``i`` at ``i / fps`` seconds.

    Parameters
    ----------
    frame_weights : iterable of (int, dict)
        ``(frame index, {expression name: weight})`` of the frames fitted;
        frames left out (failed) get no keyframe (the animation interpolates
        over them).
    names : sequence of str
        The head's expression names (its morph targets / shape keys), in
        their order; a name a frame lacks is weight 0 there.
    fps : float
        Frames per second (> 0).

    Returns
    -------
    dict
        ``times`` (F,) seconds, increasing; ``weights`` (F, E) float in
        [0, 1]; ``names`` list of E: what
        :func:`shapespace.io.head_files.write_head` takes as ``animation``.

    Raises
    ------
    ShapespaceError
        ``fps`` not above 0, or no frame.
    """
    fps = float(fps)
    if not np.isfinite(fps) or fps <= 0:
        raise ShapespaceError(f"fps must be > 0, got {fps:g}")
    names = list(names)
    rows = sorted((int(i), dict(w)) for i, w in frame_weights)
    if not rows:
        raise ShapespaceError("no fitted frame to animate")
    times = np.array([i for i, _ in rows], dtype=np.float64) / fps
    weights = np.array([[float(w.get(n, 0.0)) for n in names] for _, w in rows], dtype=np.float64)
    weights = np.clip(weights.reshape(len(rows), len(names)), 0.0, 1.0)
    return {"times": times, "weights": weights, "names": names}


def frame_seconds(items) -> dict:
    """Timings of a sequence's frames: the neutral frame's fit and the others' (mean, max), seconds.

    Parameters
    ----------
    items : iterable of FrameFit
        The frames fitted in this run (failed ones count too).
    """
    items = list(items)
    first = [it.seconds for it in items if it.neutral]
    rest = np.array([it.seconds for it in items if not it.neutral], dtype=np.float64)
    return {"neutral_frame_s": first[0] if first else None,
            "other_frames": int(rest.size),
            "other_frames_mean_s": float(rest.mean()) if rest.size else None,
            "other_frames_max_s": float(rest.max()) if rest.size else None}
