"""The scan landmarks of a landmark alignment: which model landmarks they are, in millimetres."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ShapespaceError, input_name

#: the authors' 8 alignment landmarks, by name (subject's right first)
DEFAULT_LANDMARKS = ("right_eye_outer", "right_eye_inner", "left_eye_inner", "left_eye_outer",
                     "nose_tip", "mouth_right", "mouth_left", "chin")


def scan_landmarks(landmarks, model, model_landmarks, scale_to_mm):
    """The scan landmarks of a landmark alignment: (model landmark names, (k, 3) positions in mm).

    Parameters
    ----------
    landmarks : path, ndarray (k, 3) or dict
        A landmark file, points, or name -> point, in the scan's units.
    model : ShapeModel
    model_landmarks : sequence of str, optional
        The model landmarks they are, in order (default: the names in the
        file or dict, or :data:`DEFAULT_LANDMARKS` for 8 unnamed points).
    scale_to_mm : float
        Millimetres per scan unit.
    """
    names = None
    if isinstance(landmarks, (str, Path)):
        from ..io.landmarks import read_landmarks
        names, pts = read_landmarks(landmarks)
        pts = pts * scale_to_mm
        source = str(landmarks)
    elif isinstance(landmarks, dict):
        names = list(landmarks)
        pts = np.asarray([landmarks[n] for n in names], dtype=np.float64).reshape(-1, 3) * scale_to_mm
        source = "landmarks"
    else:
        pts = np.asarray(landmarks, dtype=np.float64) * scale_to_mm
        source = "landmarks"
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ShapespaceError(f"{source}: landmarks must be (k, 3) points, got {pts.shape}")
    if model_landmarks is not None:
        model_names = [str(n) for n in model_landmarks]
        if len(model_names) != len(pts):
            raise ShapespaceError(
                f"{source}: {len(pts)} scan landmarks for {len(model_names)} model landmarks")
    elif names is not None and all(n in model.landmarks_ for n in names):
        model_names = names
    elif names is not None and not all(n.isdigit() for n in names):
        unknown = [n for n in names if n not in model.landmarks_]
        raise ShapespaceError(
            f"{source}: landmark {unknown[0]!r} is not a landmark of the model; rename it or give "
            f"model_landmarks ({input_name('model_landmarks')}; e.g. {','.join(DEFAULT_LANDMARKS[:3])},...)")
    elif len(pts) == len(DEFAULT_LANDMARKS) and all(n in model.landmarks_ for n in DEFAULT_LANDMARKS):
        model_names = list(DEFAULT_LANDMARKS)
    else:
        raise ShapespaceError(
            f"{source}: cannot tell which model landmarks the {len(pts)} scan landmarks are: "
            f"name them in the file or give model_landmarks ({input_name('model_landmarks')}; default order: "
            f"{','.join(DEFAULT_LANDMARKS)})")
    model.landmark_index(model_names)   # clear error for unknown names
    if len(pts) < 3:
        raise ShapespaceError(f"{source}: need at least 3 landmarks for an alignment, got {len(pts)}")
    if not np.all(np.isfinite(pts)):
        raise ShapespaceError(f"{source}: landmarks contain NaN or infinite values")
    sv = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
    if sv[0] == 0 or sv[1] < 1e-6 * sv[0]:
        raise ShapespaceError(f"{source}: the scan landmarks are collinear or coincide (degenerate alignment)")
    return model_names, pts
