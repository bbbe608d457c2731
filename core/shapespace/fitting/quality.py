"""Fit quality: a verdict (``ok`` or ``poor``) and its reasons in words, from what a fit already knows.

A fit that went wrong (landmarks in another markup's order, a failed
alignment, the wrong units) still gives a mesh and numbers; this module says
when those numbers are not to be trusted, and why. It looks at:

* **coverage**: the share of model vertices within tau of the scan
  (:meth:`FitResult.coverage`, the report's ``coverage``); a fit that lies
  beside the scan covers little of it;
* **energy per covered vertex**: the mean squared distance (mm^2) of the
  covered vertices, i.e. Eq. 12 over the covered part divided by its size,
  reported as an RMS distance and compared with tau; a fit that crosses the
  surface instead of following it has a large one;
* **landmark residuals**: for a landmark alignment, each scan landmark's
  distance to its fitted model landmark (mm, after the similarity and the
  shape fit). A landmark far from its model point has the wrong name or the
  file the wrong order. When a scan landmark sits on *another* landmark's
  model point, and that one on its own, the two are reported as swapped;
  when relabelling the landmarks as their mirror images (the subject's left
  and right exchanged, as between some markups) fits them far better than
  the given labels, that is reported too. The jaw contour (Multi-PIE 0-16,
  and the model landmarks at their points, such as an ICT model's ``chin``)
  has a tolerance of its own: annotators put it on the face's outline in an
  image, which moves with the view and lies on hair or a beard, 10 to 34 mm
  from the model's point on good fits;
* **scale**: the similarity's scale from model millimetres to scan
  millimetres; outside the plausible range of adult faces (or at the end of
  the automatic alignment's search range) the units or the landmarks are wrong.

The thresholds are :class:`QualityThresholds` (documented in docs/fitting.md,
"Fit quality"); :func:`assess` returns the ``quality`` block of the report.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..errors import input_name

__all__ = ["QualityThresholds", "assess", "contour_landmarks", "mirror_name", "summary_line"]

#: Multi-PIE 68 numbering: the jaw contour, 0 (subject's right, at the ear) to 16
JAW_CONTOUR = tuple(str(i) for i in range(17))

#: Multi-PIE 68 numbering: each landmark's mirror image (the subject's right <-> left)
_MIRROR_PAIRS = ([(i, 16 - i) for i in range(8)] + [(17 + i, 26 - i) for i in range(5)]
                 + [(31, 35), (32, 34), (36, 45), (37, 44), (38, 43), (39, 42), (40, 47), (41, 46),
                    (48, 54), (49, 53), (50, 52), (55, 59), (56, 58), (60, 64), (61, 63), (65, 67)])
MULTIPIE_MIRROR = {**{str(a): str(b) for a, b in _MIRROR_PAIRS}, **{str(b): str(a) for a, b in _MIRROR_PAIRS}}


@dataclass(frozen=True)
class QualityThresholds:
    """When a fit is called poor (each one is a reason of its own).

    Attributes
    ----------
    min_coverage : float
        Least share (0-1) of model vertices within tau of the scan. A half
        face covers about 0.6, a complete face 0.95 to 1.
    max_covered_rms_fraction_of_tau : float
        Largest RMS distance of the covered vertices, as a fraction of tau
        (0.4: 4 mm at the default tau of 10 mm; the report's thresholds
        also give it in mm for the fit's tau, ``max_covered_rms_mm``). Good
        fits measured here stay under 3.1 mm (fran's half face, automatic alignment), fits from
        mirrored or swapped landmarks reach 4.4 to 5.5 mm.
    max_landmark_mm : float
        Largest distance (mm) of a scan landmark from its fitted model
        landmark. On good fits landmarks stay within 7.5 mm (68 ICT
        landmarks) and 11 mm (eye corners behind glasses); swapped mouth
        corners are 50 mm off. Not for the jaw contour (below).
    max_contour_landmark_mm : float
        The same for the jaw contour (:func:`contour_landmarks`): a human
        annotator places it on the face's outline in an image, which moves
        with the view and lies on hair or a beard, so on good fits of
        realistic markups it lies 10 to 34 mm from the model's point (23 mm
        on a real bearded scan; tests/test_reliability_landmarks.py builds
        such markups on held-out ICT faces); a contour in another markup's
        order (mirrored, reversed) is 60 to 140 mm off at its ends.
    scale_range : (float, float)
        Plausible scale from model mm to scan mm (the automatic alignment
        searches the same range around its scale bands).
    """

    min_coverage: float = 0.5
    max_covered_rms_fraction_of_tau: float = 0.4
    max_landmark_mm: float = 12.0
    max_contour_landmark_mm: float = 40.0
    scale_range: tuple = (0.7, 1.4)


def mirror_name(name: str) -> str:
    """The landmark's mirror image: Multi-PIE numbers by the 68-point table, ``right``/``left`` in names.

    Examples: ``"36"`` -> ``"45"``, ``"mouth_right"`` -> ``"mouth_left"``,
    ``"right_eye_outer"`` -> ``"left_eye_outer"``, ``"nose_tip"`` -> ``"nose_tip"``.
    """
    if name in MULTIPIE_MIRROR:
        return MULTIPIE_MIRROR[name]
    parts = name.split("_")
    swapped = ["left" if p == "right" else "right" if p == "left" else p for p in parts]
    return "_".join(swapped)


def contour_landmarks(names, model_landmarks) -> list[bool]:
    """Which of ``names`` are jaw-contour landmarks: Multi-PIE 0-16, and any other name at one of their points.

    Parameters
    ----------
    names : sequence of str
        Model landmark names.
    model_landmarks : dict of str to array_like (3,)
        Every landmark of the model at the fit (:meth:`FitResult.landmarks_mm`):
        a name at exactly the point of a contour number (an ICT model's
        ``chin`` is 8) is the contour point under another name.

    Returns
    -------
    list of bool
        One per name.
    """
    contour = {tuple(np.asarray(model_landmarks[n], dtype=np.float64).tolist())
               for n in JAW_CONTOUR if n in model_landmarks}
    return [n in JAW_CONTOUR or (n in model_landmarks and
                                 tuple(np.asarray(model_landmarks[n], dtype=np.float64).tolist()) in contour)
            for n in names]


def _similarity_rms(model_pts, scan_pts) -> tuple[float, np.ndarray]:
    """RMS (mm) and per-landmark residuals of the best similarity model -> scan."""
    from ..align.similarity import fit_similarity
    from ..errors import ShapespaceError
    try:
        sim = fit_similarity(model_pts, scan_pts, scale=True)
    except ShapespaceError:
        return float("inf"), np.full(len(scan_pts), np.inf)
    r = np.linalg.norm(sim.apply(model_pts) - scan_pts, axis=1)
    return float(np.sqrt(np.mean(r ** 2))), r


def _swapped_pairs(fitted, scan, flagged, limit):
    """Swapped pairs and misplaced landmarks among the flagged scan landmarks.

    Returns ``pairs``: (i, j) where scan landmark i lies near model landmark
    j's fitted point and j near i's (both within ``limit / 2`` mm, closer
    than to their own), and ``moved``: (i, j, mm) for other flagged scan
    landmarks lying within ``limit / 2`` of another landmark's point.
    """
    d = np.linalg.norm(scan[:, None, :] - fitted[None, :, :], axis=2)       # scan i to model j
    own = np.diag(d)
    near = (d <= limit / 2) & (d < own[:, None])
    cand = [(d[i, j] + d[j, i], int(i), int(j)) for i in np.flatnonzero(flagged)
            for j in np.flatnonzero(flagged) if i < j and near[i, j] and near[j, i]]
    pairs, used = [], set()
    for _, i, j in sorted(cand):             # the tightest pairs first, each landmark once
        if i not in used and j not in used:
            pairs.append((i, j))
            used.update((i, j))
    moved = []
    for i in np.flatnonzero(flagged):
        if int(i) in used:
            continue
        j = int(np.argmin(d[i]))
        if j != i and near[i, j]:
            moved.append((int(i), j, float(d[i, j])))
    return pairs, moved


def _mirror_rms(names, scan, mean_landmarks, rms0, limits):
    """RMS after alignment of the mirror-relabelled landmarks, when it explains them far better; else None."""
    index = {n: i for i, n in enumerate(names)}
    perm = [index.get(mirror_name(n), i) for i, n in enumerate(names)]
    if sum(p != i for i, p in enumerate(perm)) < 4:     # too few mirror pairs to tell
        return None
    rms_m, r_m = _similarity_rms(mean_landmarks[perm], scan)
    return rms_m if rms_m < 0.5 * rms0 and np.all(r_m <= limits) else None


def _landmark_reasons(names, fitted, scan, mean_landmarks, th, contour=None) -> tuple[list, dict]:
    """Reasons and measures from the landmarks of a landmark alignment (all mm, scan frame).

    ``contour`` (bool per landmark) marks the jaw-contour landmarks, judged
    with ``th.max_contour_landmark_mm`` instead of ``th.max_landmark_mm``.
    """
    names = list(names)
    k = len(names)
    resid = np.linalg.norm(fitted - scan, axis=1)
    limit = th.max_landmark_mm
    contour = np.zeros(k, bool) if contour is None else np.asarray(contour, dtype=bool)
    limits = np.where(contour, max(th.max_contour_landmark_mm, limit), limit)
    flagged = resid > limits
    measures = {"landmark_residuals_mm": {n: float(r) for n, r in zip(names, resid)},
                "contour_landmarks": [n for n, c in zip(names, contour) if c]}
    if mean_landmarks is not None:
        rms0, _ = _similarity_rms(mean_landmarks, scan)
        measures["landmark_rms_after_alignment_mm"] = rms0
    pairs, moved = _swapped_pairs(fitted, scan, flagged, limit)
    measures["swapped_landmarks"] = [[names[i], names[j]] for i, j in pairs]
    if not flagged.any():
        return [], measures
    worst = int(np.argmax(np.where(flagged, resid, -np.inf)))
    tolerance = (f"{limit:g} mm (the jaw contour: {limits.max():g} mm)" if contour.any() else f"{limit:g} mm")
    many = (f"{int(flagged.sum())} of {k} landmarks are more than {tolerance} from their model points "
            f"after the fit (worst: {names[worst]} at {resid[worst]:.0f} mm)")
    mirrored = None
    if mean_landmarks is not None and flagged.sum() >= 2:
        mirrored = _mirror_rms(names, scan, mean_landmarks, rms0, limits)
    if mirrored is not None:
        measures["mirrored_landmarks"] = True
        return [f"the landmarks look mirrored (the subject's left and right exchanged, as in another "
                f"markup): relabelled as their mirror images they fit {mirrored:.1f} mm RMS after "
                f"alignment instead of {rms0:.1f} mm", many], measures
    reasons = _placed_reasons(names, resid, flagged, pairs, moved, contour)
    if len(reasons) > 4:          # a file in another markup's order: one summary, not 50 lines
        reasons = [_summary_reason(many, names, pairs, moved)]
    return reasons, measures


def _placed_reasons(names, resid, flagged, pairs, moved, contour) -> list:
    """One sentence per swapped pair, per landmark on another's point, per other far landmark."""
    reasons = [f"landmarks {names[i]} and {names[j]} look swapped: they are {resid[i]:.0f} and "
               f"{resid[j]:.0f} mm from their own model points after the fit, each near the other's"
               for i, j in pairs]
    reasons += [f"landmark {names[i]} is {resid[i]:.0f} mm from its model point after the fit but "
                f"{dij:.1f} mm from {names[j]}'s: wrong order or wrong name?" for i, j, dij in moved]
    placed = {i for p in pairs for i in p} | {i for i, _, _ in moved}
    reasons += [f"landmark {names[i]} is {resid[i]:.0f} mm from its model point after the fit"
                f"{' (far even for the jaw contour)' if contour[i] else ''}: wrong order or wrong name?"
                for i in np.flatnonzero(flagged) if int(i) not in placed]
    return reasons


def _summary_reason(many: str, names, pairs, moved) -> str:
    """One sentence for many far landmarks: a shifted numbering, or how many are swapped or misplaced."""
    offset = _numbering_offset(names, moved)
    if offset is not None:
        return (f"{many}; scan landmark N mostly lies on model landmark N{offset:+d}'s point: the file's "
                f"numbers are off by {offset:+d} (numbered from 1 instead of 0, or the other way?)")
    shown = ", ".join(f"{names[i]}/{names[j]}" for i, j in pairs[:3])
    swapped = (f"{len(pairs)} pair{'s look' if len(pairs) != 1 else ' looks'} swapped"
               + (f" ({shown}{', ...' if len(pairs) > 3 else ''})" if pairs else ""))
    return (f"{many}; {swapped}, {len(moved)} lie on other landmarks' points: the file's order or names "
            "are another markup's?")


def _numbering_offset(names, moved):
    """The offset j - i shared by most misplaced numbered landmarks (i on j's point), or None."""
    offsets = [int(names[j]) - int(names[i]) for i, j, _ in moved
               if names[i].isdigit() and names[j].isdigit()]
    if len(offsets) < 4:
        return None
    values, counts = np.unique(offsets, return_counts=True)
    best = int(np.argmax(counts))
    return int(values[best]) if counts[best] >= 0.6 * len(moved) else None


def assess(result, landmark_names=None, scan_landmarks_mm=None, mean_landmarks_mm=None,
           thresholds: QualityThresholds | None = None) -> dict:
    """The fit-quality verdict of a fit.

    Parameters
    ----------
    result : FitResult
    landmark_names : sequence of str, optional
        The model landmarks of a landmark alignment, in the order of the scan landmarks.
    scan_landmarks_mm : ndarray (k, 3), optional
        The scan landmarks, scan frame, mm.
    mean_landmarks_mm : ndarray (k, 3), optional
        The same landmarks on the model's mean (model frame, mm): used to
        test whether relabelling the scan landmarks explains them better.
    thresholds : QualityThresholds, optional

    Returns
    -------
    dict
        ``verdict`` (``"ok"`` or ``"poor"``), ``reasons`` (list of str, one
        sentence each, empty when ok), ``measures`` (coverage,
        covered_rms_mm, energy_per_covered_vertex_mm2, scale, and for
        landmark alignments landmark_residuals_mm, swapped_landmarks) and
        ``thresholds``. JSON-ready, with no NaN.
    """
    th = thresholds or QualityThresholds()
    tau = float(result.coverage_tau_mm)
    d = np.asarray(result.distances, dtype=np.float64)
    covered = d[np.isfinite(d) & (d <= tau)]
    coverage = float(covered.size / d.size) if d.size else 0.0
    energy = float(np.mean(covered ** 2)) if covered.size else None
    rms = None if energy is None else float(np.sqrt(energy))
    scale = float(result.transform.scale * result.scale_to_mm)
    align = (result.settings.get("alignment") or {}).get("method", result.settings.get("align"))
    measures = {"coverage": coverage, "covered_rms_mm": rms, "energy_per_covered_vertex_mm2": energy,
                "scale": scale}
    reasons = []
    if coverage < th.min_coverage:
        hint = {"none": f"; {input_name('align_none')} needs a scan already in the model's frame and units",
                "auto": "; give scan landmarks",
                "landmarks": "; check the landmarks"}.get(align, "")
        what = ("no model vertex is" if coverage == 0 else f"only {100 * coverage:.0f} % of the model is")
        reasons.append(f"{what} within tau ({tau:g} mm) of the scan (at least {100 * th.min_coverage:.0f} % "
                       f"expected): the alignment failed or the scan shows little of a face{hint}")
    max_rms_mm = th.max_covered_rms_fraction_of_tau * tau
    if rms is not None and rms > max_rms_mm:
        reasons.append(f"the covered part of the model is {rms:.1f} mm RMS from the scan (more than "
                       f"{max_rms_mm:.1f} mm): the fit crosses the surface instead of "
                       "following it")
    lo, hi = th.scale_range
    if not lo <= scale <= hi:
        reasons.append(f"the model had to be scaled by {scale:.2f} to match the scan (a face: {lo:g} to "
                       f"{hi:g}): wrong units, or the alignment or landmarks are wrong")
    if landmark_names is not None and scan_landmarks_mm is not None:
        fitted_all = result.landmarks_mm()
        names = [n for n in landmark_names if n in fitted_all]
        if len(names) == len(landmark_names):
            fitted = np.array([fitted_all[n] for n in names], dtype=np.float64)
            lm_reasons, lm_measures = _landmark_reasons(
                names, fitted, np.asarray(scan_landmarks_mm, dtype=np.float64),
                None if mean_landmarks_mm is None else np.asarray(mean_landmarks_mm, dtype=np.float64), th,
                contour_landmarks(names, fitted_all))
            reasons += lm_reasons
            measures.update(lm_measures)
    return {"verdict": "poor" if reasons else "ok", "reasons": reasons, "measures": measures,
            "thresholds": {**{k: list(v) if isinstance(v, tuple) else v for k, v in asdict(th).items()},
                           "max_covered_rms_mm": max_rms_mm}}


def summary_line(quality: dict | None) -> str:
    """One line: ``"ok"``, or ``"poor fit: <reason>; <reason>"`` (``""`` without a verdict)."""
    if not quality:
        return ""
    if quality.get("verdict") == "ok":
        return "ok"
    return "poor fit: " + "; ".join(quality.get("reasons") or [])
