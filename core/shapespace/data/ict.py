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


#: keys of the packed whole-head npz (``ict_head_mm.npz``)
HEAD_NPZ_KEYS = ("neutral", "face_vertex_counts", "face_vertex_indices", "uvs", "face_uv_indices",
                 "face_material", "material_names", "part_names", "part_vertex_ranges",
                 "identity_modes", "expression_names", "expression_deltas")


def _narrow_face_triangles(sizes, corners, n=NARROW_FACE_VERTICES) -> np.ndarray:
    """Fan-split triangles (F, 3) of the polygons whose vertices all lie in the narrow face (< n)."""
    sizes = np.asarray(sizes, dtype=np.int64)
    corners = np.asarray(corners, dtype=np.int64)
    poly = np.repeat(np.arange(len(sizes)), sizes)
    outside = np.zeros(len(sizes), dtype=bool)
    np.logical_or.at(outside, poly, corners >= n)
    from ..geometry.polygons import fan_triangles as _fan_triangles
    return _fan_triangles(corners[~outside[poly]], sizes[~outside])


def load_ict_npz(path):
    """Read a packed ICT npz: the narrow face (``ict_narrow_face_mm.npz``) or the whole head
    (``ict_head_mm.npz``, cropped to the narrow face here; :func:`load_ict_head_npz` reads the rest).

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
            head = "faces" not in data.files and "face_vertex_counts" in data.files
            need = ("neutral", "face_vertex_indices", "identity_modes") if head else \
                ("neutral", "faces", "identity_modes")
            missing = [k for k in need if k not in data.files]
            if missing:
                raise ShapespaceError(f"{path}: not an ICT-FaceKit npz (missing {missing[0]!r})")
            n = NARROW_FACE_VERTICES if head else None
            neutral = data["neutral"][:n].astype(np.float64)
            modes = data["identity_modes"][:, :n].astype(np.float64)
            faces = (_narrow_face_triangles(data["face_vertex_counts"], data["face_vertex_indices"])
                     if head else data["faces"].astype(np.int64))
            lm = data["landmarks_multipie68"] if "landmarks_multipie68" in data.files else None
    except ShapespaceError:
        raise
    except Exception as exc:  # zip/format errors
        raise ShapespaceError(f"{path}: cannot read npz ({exc})") from None
    if modes.ndim != 3 or modes.shape[1:] != neutral.shape:
        raise ShapespaceError(f"{path}: identity_modes {modes.shape} do not match neutral {neutral.shape}")
    return neutral, modes, faces, (multipie_landmarks(lm) if lm is not None else {})


def load_ict_head_npz(path):
    """The whole head of a packed ``ict_head_mm.npz`` as a :class:`~shapespace.head.HeadAsset`,
    or None for an npz without it (the narrow-face npz)."""
    from ..head.asset import HeadAsset
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            if "face_vertex_counts" not in data.files:
                return None
            missing = [k for k in HEAD_NPZ_KEYS if k not in data.files]
            if missing:
                raise ShapespaceError(f"{path}: whole-head npz lacks {missing[0]!r}")
            a = {k: data[k] for k in HEAD_NPZ_KEYS}
    except ShapespaceError:
        raise
    except Exception as exc:
        raise ShapespaceError(f"{path}: cannot read npz ({exc})") from None
    try:
        return HeadAsset(
            neutral=a["neutral"], identity_modes=a["identity_modes"],
            polygon_sizes=a["face_vertex_counts"], polygon_vertices=a["face_vertex_indices"],
            uvs=a["uvs"], polygon_uvs=a["face_uv_indices"], polygon_material=a["face_material"],
            material_names=list(a["material_names"]), part_names=list(a["part_names"]),
            part_ranges=a["part_vertex_ranges"], expression_names=list(a["expression_names"]),
            expression_deltas=a["expression_deltas"],
            face_vertices=np.arange(NARROW_FACE_VERTICES), source=str(path))
    except ShapespaceError as exc:
        raise ShapespaceError(f"{path}: {exc}") from None


def read_head_obj(path):
    """Upstream's head OBJ with its UVs and materials.

    Returns
    -------
    vertices : ndarray (N, 3), file units (cm upstream)
    sizes : ndarray (P,) corners per polygon
    corner_vertices, corner_uvs : ndarray (sum(sizes),) 0-based indices
    uvs : ndarray (U, 2)
    polygon_material : ndarray (P,) index into ``material_names``
    material_names : list of str, in order of first use
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as exc:
        raise ShapespaceError(f"{path}: cannot read ({exc.strerror})") from None
    v, vt, toks, sizes, mats, names = [], [], [], [], [], []
    current = 0
    for line in lines:
        if line.startswith("v "):
            v.append(line[2:])
        elif line.startswith("vt "):
            vt.append(line[3:])
        elif line.startswith("f "):
            parts = line[2:].split()
            toks.extend(parts)
            sizes.append(len(parts))
            mats.append(current)
        elif line.startswith("usemtl "):
            name = line[7:].strip()
            if name not in names:
                names.append(name)
            current = names.index(name)
    try:
        vertices = np.array(" ".join(v).split(), dtype=np.float64).reshape(-1, 3)
        uvs = np.array(" ".join(vt).split(), dtype=np.float64).reshape(-1, 2) if vt else np.zeros((0, 2))
        pairs = np.array([t.split("/")[:2] for t in toks], dtype=np.int64)
    except ValueError:
        raise ShapespaceError(f"{path}: not an OBJ head with v/vt corners (f v/vt ...)") from None
    if pairs.ndim != 2 or pairs.shape[1] != 2:
        raise ShapespaceError(f"{path}: polygon corners need vertex and UV indices (f v/vt ...)")
    return (vertices, np.array(sizes, dtype=np.int32), pairs[:, 0] - 1, pairs[:, 1] - 1, uvs,
            np.array(mats, dtype=np.int16), names or ["default"])


def load_ict_head_folder(folder):
    """The whole head of an upstream ``FaceXModel`` folder as a :class:`~shapespace.head.HeadAsset`.

    Reads ``generic_neutral_mesh.obj`` (polygons, UVs, materials), every
    ``identityNNN.obj`` (one sigma-scaled mode each) and the expression OBJs
    that are there (any other OBJ of the neutral's vertex count, named by its
    stem: upstream's ARKit names), all cm converted to mm. Parts are the
    upstream README's vertex ranges.
    """
    from ..head.asset import HeadAsset, ICT_PARTS
    from ..io.meshes import read_mesh
    folder = Path(folder)
    if (folder / "FaceXModel").is_dir():
        folder = folder / "FaceXModel"
    neutral_path = folder / "generic_neutral_mesh.obj"
    verts, sizes, cv, cu, uvs, pmat, mnames = read_head_obj(neutral_path)
    n = len(verts)
    if n != ICT_PARTS[-1][2]:
        raise ShapespaceError(f"{neutral_path}: {n} vertices, expected {ICT_PARTS[-1][2]} (the ICT head)")
    neutral = verts * 10.0
    modes, expr_names, exprs = [], [], []
    for p in sorted(folder.glob("*.obj")):
        if p.name == neutral_path.name:
            continue
        v, _ = read_mesh(p)
        if v.shape != verts.shape:
            raise ShapespaceError(f"{p}: {v.shape[0]} vertices, expected {n} as the neutral mesh")
        if re.fullmatch(r"identity\d+\.obj", p.name):
            modes.append(v * 10.0 - neutral)
        else:
            expr_names.append(p.stem)
            exprs.append(v * 10.0 - neutral)
    if not modes:
        raise ShapespaceError(f"{folder}: no identityNNN.obj files")
    return HeadAsset(
        neutral=neutral, identity_modes=np.stack(modes), polygon_sizes=sizes,
        polygon_vertices=cv, uvs=uvs, polygon_uvs=cu, polygon_material=pmat,
        material_names=mnames, part_names=[p[0] for p in ICT_PARTS],
        part_ranges=np.array([p[1:] for p in ICT_PARTS]), expression_names=expr_names,
        expression_deltas=np.stack(exprs) if exprs else np.zeros((0, n, 3)),
        face_vertices=np.arange(NARROW_FACE_VERTICES), source=str(folder))


def load_ict_folder(folder):
    """Read the upstream ``FaceXModel`` layout (cm, whole head), cropped and in mm.

    Parameters
    ----------
    folder : path
        ``FaceXModel`` itself or a folder holding it.

    Returns
    -------
    neutral, modes, faces, landmarks : as :func:`load_ict_npz`. Landmarks come
    from upstream's ``vertex_indices.json`` (``idx_to_landmark_verts``, the
    Multi-PIE 68 points), else from a packed npz beside the folder, else empty.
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
    landmarks = _folder_landmarks(folder)
    for cand in () if landmarks else (folder.parent / "ict_narrow_face_mm.npz",
                                      folder / "ict_narrow_face_mm.npz"):
        if cand.is_file():
            with np.load(cand, allow_pickle=False) as data:
                if "landmarks_multipie68" in data.files:
                    landmarks = multipie_landmarks(data["landmarks_multipie68"])
            break
    return neutral, np.stack(modes), faces, landmarks


def _folder_landmarks(folder: Path) -> dict:
    """Multi-PIE 68 landmarks from upstream's ``vertex_indices.json`` (``idx_to_landmark_verts``), or {}."""
    import json
    path = folder / "vertex_indices.json"
    if not path.is_file():
        return {}
    try:
        idx = json.loads(path.read_text()).get("idx_to_landmark_verts")
    except (OSError, ValueError, AttributeError):
        raise ShapespaceError(f"{path}: not valid JSON with idx_to_landmark_verts") from None
    if idx is None:
        return {}
    if len(idx) != 68 or not all(isinstance(i, int) and 0 <= i < NARROW_FACE_VERTICES for i in idx):
        raise ShapespaceError(f"{path}: idx_to_landmark_verts must be 68 narrow-face vertex indices")
    return multipie_landmarks(idx)


def sample_ict(neutral, modes, faces, landmarks, samples: int = 100, seed: int = 0,
               source: str = "ict", head=None) -> TrainingSet:
    """Draw ``samples`` identities ``neutral + w @ modes`` with ``w ~ N(0, 1)``.

    ``head`` (a :class:`~shapespace.head.HeadAsset`) is recorded with the set, so that
    models trained from it can complete fits to the whole head.
    """
    if samples < 2:
        raise ShapespaceError(f"need at least 2 samples, got {samples}")
    rng = np.random.default_rng(seed)
    w = rng.standard_normal((samples, modes.shape[0]))
    shapes = neutral[None] + np.tensordot(w, modes, axes=(1, 0))
    names = [f"ict_seed{seed}_{i:03d}" for i in range(samples)]
    return TrainingSet(shapes, faces, landmarks, "mm", names, f"{source} (samples={samples}, seed={seed})",
                       head=head)
