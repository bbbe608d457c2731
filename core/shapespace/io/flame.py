"""FLAME head models in their open ``.npz`` layout; FLAME's pickled files are refused, never unpickled.

The arrays read (others, such as the pose's ``posedirs``, ``J_regressor`` and ``weights``, are not):

* ``v_template`` (N, 3): the template head, in metres as FLAME ships it;
* ``shapedirs`` (N, 3, k): the blend shapes. FLAME 2020 and 2023 hold 300 identity directions
  followed by 100 expression directions (k = 400); a file with ``expressiondirs`` (N, 3, e) keeps
  them there, and then every column of ``shapedirs`` is identity;
* ``faces`` or ``f`` (M, 3): the triangles;
* ``lmk_face_idx`` (L,) and ``lmk_b_coords`` (L, 3), optional: landmarks as barycentric points on
  triangles; each becomes the triangle's corner of the largest weight, named ``"17"`` to ``"67"``
  (the 68-point Multi-PIE numbers) for FLAME's 51 static landmarks, ``"0"`` .. ``"L-1"`` otherwise.

An instance is ``v_template + shapedirs @ beta`` with FLAME's coefficients ``beta`` in standard
deviations: the model's standard deviations are 1 per coefficient (times the unit conversion) and
its basis is ``shapedirs`` as it is (not orthonormal).
"""
from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from ..errors import ShapespaceError, one_line
from .imported_models import build_model

#: FLAME 2020 / 2023's ``shapedirs``: identity then expression columns
FLAME_SPLIT = {400: 300}
#: FLAME's 51 static landmarks are the inner points 17..67 of the 68-point Multi-PIE layout
STATIC_68_FIRST = 17

#: how to turn a pickled FLAME model into the npz this reader takes (once, where chumpy is trusted)
CONVERT = ("python -c \"import pickle, numpy as np; m = pickle.load(open('generic_model.pkl', 'rb'), "
           "encoding='latin1'); np.savez('flame.npz', v_template=np.array(m['v_template']), "
           "shapedirs=np.array(m['shapedirs']), f=np.array(m['f']))\"")


def read_flame(path, units: str | None = None):
    """A FLAME npz as a :class:`~shapespace.models.pca.PCAModel` in mm (see the module docstring).

    Parameters
    ----------
    path : str or Path
    units : {"mm", "m"} or None
        The file's unit; None infers it from the size (FLAME is in metres).

    Raises
    ------
    ShapespaceError
        One line: a pickled file (with the command converting it to npz), a missing array, an array
        of the wrong shape or not finite.
    """
    path = Path(path)
    with open(path, "rb") as fh:
        head = fh.read(4)
    if head[:4] != b"PK\x03\x04":
        raise ShapespaceError(f"{path}: a pickled FLAME model is never unpickled here; convert it to npz once, "
                              f"where its pickle is trusted (needs chumpy): {CONVERT}")
    arrays = _load(path)
    template = _array(path, arrays, "v_template", 2, np.float64)
    n = template.shape[0]
    if template.shape != (n, 3):
        raise ShapespaceError(f"{path}: v_template has shape {template.shape}, expected (N, 3)")
    dirs = _array(path, arrays, "shapedirs", 3, np.float64)
    if dirs.shape[:2] != (n, 3):
        raise ShapespaceError(f"{path}: shapedirs has shape {dirs.shape}, expected ({n}, 3, k)")
    key = "faces" if "faces" in arrays else "f"
    faces = _array(path, arrays, key, 2, np.int64)
    if faces.shape[1:] != (3,):
        raise ShapespaceError(f"{path}: {key} has shape {faces.shape}, expected (M, 3)")
    identity, expression = _split(path, arrays, dirs, n)
    comps = [identity.transpose(2, 0, 1)]
    parts = {"identity": identity.shape[2]}
    if expression is not None:
        comps.append(expression.transpose(2, 0, 1))
        parts["expression"] = expression.shape[2]
    components = np.concatenate(comps)
    landmarks = _landmarks(path, arrays, faces)
    return build_model(path, mean=template, faces=faces, components=components, std=np.ones(len(components)),
                       source_format="FLAME npz", units=units, parts=parts, landmarks=landmarks,
                       extra={"landmarks_as": "nearest corner of FLAME's barycentric landmarks"} if landmarks else {})


def _load(path: Path) -> dict:
    """The npz's arrays this reader uses (never pickled objects)."""
    wanted = ("v_template", "shapedirs", "expressiondirs", "faces", "f", "lmk_face_idx", "lmk_b_coords")
    try:
        with np.load(path, allow_pickle=False) as npz:
            return {k: npz[k] for k in wanted if k in npz.files}
    except ValueError as exc:
        if "pickle" in str(exc).lower() or "object" in str(exc).lower():
            raise ShapespaceError(f"{path}: holds Python objects (chumpy arrays saved as they are), refused; "
                                  "save plain arrays: np.savez(..., shapedirs=np.array(m['shapedirs']), ...)") from None
        raise ShapespaceError(f"{path}: damaged npz ({one_line(exc)})") from None
    except (OSError, zipfile.BadZipFile, EOFError, KeyError) as exc:
        raise ShapespaceError(f"{path}: damaged npz ({one_line(exc)})") from None


def _array(path, arrays, key, ndim, dtype):
    if key not in arrays:
        raise ShapespaceError(f"{path}: no {key!r} array (a FLAME npz has v_template, shapedirs and faces or f)")
    a = arrays[key]
    if a.dtype.kind not in "fiu" or a.ndim != ndim:
        raise ShapespaceError(f"{path}: {key} must be a {ndim}-D array of numbers, got {a.dtype} {a.shape}")
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise ShapespaceError(f"{path}: {key} holds numbers that are not finite")
    return a.astype(dtype)


def _split(path, arrays, dirs, n):
    """Identity (N, 3, k) and expression (N, 3, e) or None directions."""
    if "expressiondirs" in arrays:
        expr = _array(path, arrays, "expressiondirs", 3, np.float64)
        if expr.shape[:2] != (n, 3):
            raise ShapespaceError(f"{path}: expressiondirs has shape {expr.shape}, expected ({n}, 3, e)")
        return dirs, expr
    k = FLAME_SPLIT.get(dirs.shape[2])
    if k is None:
        return dirs, None
    return dirs[:, :, :k], dirs[:, :, k:]


def _landmarks(path, arrays, faces) -> dict:
    """Landmark name -> vertex: the corner of the largest barycentric weight of each landmark's triangle."""
    if "lmk_face_idx" not in arrays and "lmk_b_coords" not in arrays:
        return {}
    idx = _array(path, arrays, "lmk_face_idx", 1, np.int64)
    bary = _array(path, arrays, "lmk_b_coords", 2, np.float64)
    if bary.shape != (len(idx), 3):
        raise ShapespaceError(f"{path}: lmk_b_coords has shape {bary.shape}, expected ({len(idx)}, 3)")
    if len(idx) and (idx.min() < 0 or idx.max() >= len(faces)):
        raise ShapespaceError(f"{path}: lmk_face_idx indexes a triangle outside 0..{len(faces) - 1}")
    corner = faces[idx, bary.argmax(axis=1)]
    first = STATIC_68_FIRST if len(idx) == 68 - STATIC_68_FIRST else 0
    return {str(first + i): int(v) for i, v in enumerate(corner)}
