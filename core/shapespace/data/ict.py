"""ICT-FaceKit import: sample registered neutral faces from the ICT light model.

Two layouts are read:

* the packed npz described in ``../shared/data/README.md`` (``neutral``,
  ``faces``, ``identity_modes``, ``landmarks_multipie68``; millimetres);
* the upstream folder ``FaceXModel/`` with ``generic_neutral_mesh.obj`` and
  ``identityNNN.obj`` (centimetres, whole head, quads). Each identity file is
  neutral + one sigma-scaled mode. Only the narrow face area (vertices
  0..6705) is kept.

Identities are sampled as upstream does: ``neutral + sum_k w_k mode_k`` with
``w ~ N(0, 1)``.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import ShapespaceError
from .training import TrainingSet

#: vertices of the narrow face area in the upstream head topology
NARROW_FACE_VERTICES = 6706

#: aliases of Multi-PIE 68 landmark numbers
MULTIPIE_ALIASES = {
    "chin": 8, "nose_bridge": 27, "nose_tip": 30, "subnasale": 33,
    "right_eye_outer": 36, "right_eye_inner": 39,
    "left_eye_inner": 42, "left_eye_outer": 45,
    "mouth_right": 48, "mouth_left": 54,
}


def multipie_landmarks(indices) -> dict:
    """Landmark dict ``"0".."67"`` plus aliases from 68 vertex indices."""
    indices = np.asarray(indices, dtype=np.int64).ravel()
    if indices.shape != (68,):
        raise ShapespaceError(f"expected 68 Multi-PIE landmark indices, got {indices.shape[0]}")
    lms = {str(i): int(v) for i, v in enumerate(indices)}
    lms.update({name: int(indices[i]) for name, i in MULTIPIE_ALIASES.items()})
    return lms


def load_ict_npz(path):
    """Read the packed ICT npz.

    Returns
    -------
    neutral : ndarray (n, 3), mm
    modes : ndarray (K, n, 3), mm (sigma-scaled)
    faces : ndarray (F, 3)
    landmarks : dict
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in ("neutral", "faces", "identity_modes") if k not in data.files]
            if missing:
                raise ShapespaceError(f"{path}: not an ICT-FaceKit npz (missing {missing[0]!r})")
            neutral = data["neutral"].astype(np.float64)
            faces = data["faces"].astype(np.int64)
            modes = data["identity_modes"].astype(np.float64)
            lm = data["landmarks_multipie68"] if "landmarks_multipie68" in data.files else None
    except ShapespaceError:
        raise
    except Exception as exc:  # zip/format errors
        raise ShapespaceError(f"{path}: cannot read npz ({exc})") from None
    if modes.ndim != 3 or modes.shape[1:] != neutral.shape:
        raise ShapespaceError(f"{path}: identity_modes {modes.shape} do not match neutral {neutral.shape}")
    return neutral, modes, faces, (multipie_landmarks(lm) if lm is not None else {})


def load_ict_folder(folder):
    """Read the upstream ``FaceXModel`` layout (cm, whole head), cropped and in mm.

    Parameters
    ----------
    folder : path
        ``FaceXModel`` itself or a folder holding it.

    Returns
    -------
    neutral, modes, faces, landmarks : as :func:`load_ict_npz`. Landmarks are
    taken from a packed npz beside the folder when present (the upstream
    folder carries no landmark file), else empty.
    """
    from ..io.meshes import read_mesh
    folder = Path(folder)
    if (folder / "FaceXModel").is_dir():
        folder = folder / "FaceXModel"
    neutral_path = folder / "generic_neutral_mesh.obj"
    if not neutral_path.is_file():
        raise ShapespaceError(f"{folder}: no generic_neutral_mesh.obj (not an ICT-FaceKit FaceXModel folder)")
    ident = sorted(p for p in folder.glob("identity*.obj") if re.fullmatch(r"identity\d+\.obj", p.name))
    if not ident:
        raise ShapespaceError(f"{folder}: no identityNNN.obj files")
    verts, faces = read_mesh(neutral_path)
    n = NARROW_FACE_VERTICES
    if verts.shape[0] < n:
        raise ShapespaceError(f"{neutral_path}: {verts.shape[0]} vertices, expected at least {n}")
    keep = np.all(faces < n, axis=1)
    faces = faces[keep]
    neutral = verts[:n] * 10.0
    modes = []
    for p in ident:
        v, f = read_mesh(p)
        if v.shape != verts.shape:
            raise ShapespaceError(f"{p}: {v.shape[0]} vertices, expected {verts.shape[0]} as the neutral mesh")
        modes.append(v[:n] * 10.0 - neutral)
    landmarks = {}
    for cand in (folder.parent / "ict_narrow_face_mm.npz", folder / "ict_narrow_face_mm.npz"):
        if cand.is_file():
            with np.load(cand, allow_pickle=False) as data:
                if "landmarks_multipie68" in data.files:
                    landmarks = multipie_landmarks(data["landmarks_multipie68"])
            break
    return neutral, np.stack(modes), faces, landmarks


def sample_ict(neutral, modes, faces, landmarks, samples: int = 100, seed: int = 0,
               source: str = "ict") -> TrainingSet:
    """Draw ``samples`` identities ``neutral + w @ modes`` with ``w ~ N(0, 1)``."""
    if samples < 2:
        raise ShapespaceError(f"need at least 2 samples, got {samples}")
    rng = np.random.default_rng(seed)
    w = rng.standard_normal((samples, modes.shape[0]))
    shapes = neutral[None] + np.tensordot(w, modes, axes=(1, 0))
    names = [f"ict_seed{seed}_{i:03d}" for i in range(samples)]
    return TrainingSet(shapes, faces, landmarks, "mm", names, f"{source} (samples={samples}, seed={seed})")
