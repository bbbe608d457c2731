"""The whole-head asset a model carries: ICT-FaceKit's head with UVs, materials, parts and expressions.

A model trained from an ICT-FaceKit source records the head it came from
(:class:`HeadAsset`), so that a fit of the narrow face can be completed to an
artist's head (:mod:`shapespace.head.completion`). The asset lives inside the
model file as plain arrays whose keys start with ``head_`` (loadable with
``allow_pickle=False``); models from other sources have no head.

Polygons are stored flattened, as upstream's OBJ has them: polygon ``k`` has
``polygon_sizes[k]`` corners, ``polygon_vertices`` and ``polygon_uvs`` list
the corners' vertex and UV indices one polygon after the other.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ShapespaceError
from ..geometry.polygons import fan_triangles as _fan_triangles

#: parts of the head that form the connected skin surface (face, scalp, neck and the
#: sockets behind the lips and eyelids); the rest are separate meshes placed on it
SKIN_PARTS = ("face", "head_and_neck", "mouth_socket", "eye_socket_left", "eye_socket_right")
#: parts that move as rigid bodies with the skin around them (one translation per group)
RIGID_GROUPS = (("gums_and_tongue", "teeth"), ("eyeball_left",), ("eyeball_right",))

#: the upstream README's geometries of the ICT-FaceKit head, as half-open vertex ranges
ICT_PARTS = (
    ("face", 0, 9409), ("head_and_neck", 9409, 11248), ("mouth_socket", 11248, 13294),
    ("eye_socket_left", 13294, 13678), ("eye_socket_right", 13678, 14062),
    ("gums_and_tongue", 14062, 17039), ("teeth", 17039, 21451),
    ("eyeball_left", 21451, 23021), ("eyeball_right", 23021, 24591),
    ("lacrimal_fluid_left", 24591, 24795), ("lacrimal_fluid_right", 24795, 24999),
    ("eye_blend_left", 24999, 25023), ("eye_blend_right", 25023, 25047),
    ("eye_occlusion_left", 25047, 25199), ("eye_occlusion_right", 25199, 25351),
    ("eyelashes_left", 25351, 26035), ("eyelashes_right", 26035, 26719),
)

#: ICT expressions that ARKit does not have, and ICT's split pairs that ARKit has as one shape
ARKIT_EXTRAS = ("cheekRaiser_L", "cheekRaiser_R", "PupilDilate_L", "PupilDilate_R")
ARKIT_MERGED = {"browInnerUp": ("browInnerUp_L", "browInnerUp_R"),
                "cheekPuff": ("cheekPuff_L", "cheekPuff_R")}

class PolygonLayout:
    """Polygons stored flattened (``polygon_sizes`` corners each, ``polygon_vertices`` listing
    them polygon after polygon): their offsets, fan triangles and edges. Shared by the asset and
    the fitted :class:`~shapespace.head.mesh.Head`."""

    def polygon_offsets(self) -> np.ndarray:
        """Start of each polygon in the corner arrays, shape (P,)."""
        return np.concatenate([[0], np.cumsum(self.polygon_sizes[:-1], dtype=np.int64)])

    def triangle_corners(self) -> np.ndarray:
        """Corner indices (T, 3) (into the corner arrays) of a fan split of the polygons."""
        return _fan_triangles(np.arange(int(self.polygon_sizes.sum())), self.polygon_sizes)

    def triangles(self) -> np.ndarray:
        """Vertex indices (T, 3) of the fan-split polygons."""
        return self.polygon_vertices[self.triangle_corners()]

    def polygon_edges(self) -> tuple[np.ndarray, np.ndarray]:
        """Each polygon's edges as vertex pairs (corner, next corner around the polygon), (C,) each."""
        offsets = self.polygon_offsets()
        nxt = np.arange(self.polygon_vertices.size) + 1
        nxt[offsets + self.polygon_sizes - 1] = offsets
        return self.polygon_vertices.astype(np.int64), self.polygon_vertices[nxt].astype(np.int64)


_KEYS = ("neutral", "identity_modes", "polygon_sizes", "polygon_vertices", "uvs", "polygon_uvs",
         "polygon_material", "material_names", "part_names", "part_ranges", "expression_names",
         "expression_deltas", "face_vertices", "source")


@dataclass
class HeadAsset(PolygonLayout):
    """A head mesh in correspondence with a model's face, with its identity and expression spaces.

    Attributes
    ----------
    neutral : ndarray (N, 3) float32
        Generic neutral head, mm, in the frame of the model's training data.
    identity_modes : ndarray (K, N, 3) float32
        Identity directions scaled by their standard deviation (a head is
        ``neutral + sum_k w_k mode_k`` with ``w ~ N(0, 1)``), mm.
    polygon_sizes : ndarray (P,) int32
        Corners of each polygon (3 or 4 for ICT).
    polygon_vertices, polygon_uvs : ndarray (sum(polygon_sizes),) int32
        Vertex and UV index of each corner.
    uvs : ndarray (U, 2) float32
        UV coordinates (OBJ convention: v up).
    polygon_material : ndarray (P,) int16
        Material of each polygon, an index into ``material_names``.
    material_names : list of str
    part_names : list of str
    part_ranges : ndarray (n_parts, 2) int32
        Half-open vertex range of each part.
    expression_names : list of str
    expression_deltas : ndarray (E, N, 3) float32
        Expression shapes minus the neutral (mm), applied additively on any identity.
    face_vertices : ndarray (n_face,) int64
        Head vertex of each vertex of the model's template (the narrow face).
    source : str
        Where the asset came from.
    face_gram : ndarray (K, K) float64, optional
        ``M_f^T M_f`` of the modes on the face vertices (flattened), kept in the
        model file so that a fit's completion need not compute it (computed on
        first use otherwise).
    """

    neutral: np.ndarray
    identity_modes: np.ndarray
    polygon_sizes: np.ndarray
    polygon_vertices: np.ndarray
    uvs: np.ndarray
    polygon_uvs: np.ndarray
    polygon_material: np.ndarray
    material_names: list
    part_names: list
    part_ranges: np.ndarray
    expression_names: list
    expression_deltas: np.ndarray
    face_vertices: np.ndarray
    source: str = ""
    face_gram: np.ndarray | None = None

    def __post_init__(self):
        self.neutral = np.asarray(self.neutral, dtype=np.float32)
        self.identity_modes = np.asarray(self.identity_modes, dtype=np.float32)
        self.polygon_sizes = np.asarray(self.polygon_sizes, dtype=np.int32)
        self.polygon_vertices = np.asarray(self.polygon_vertices, dtype=np.int32)
        self.uvs = np.asarray(self.uvs, dtype=np.float32)
        self.polygon_uvs = np.asarray(self.polygon_uvs, dtype=np.int32)
        self.polygon_material = np.asarray(self.polygon_material, dtype=np.int16)
        self.material_names = [str(n) for n in self.material_names]
        self.part_names = [str(n) for n in self.part_names]
        self.part_ranges = np.asarray(self.part_ranges, dtype=np.int32).reshape(-1, 2)
        self.expression_names = [str(n) for n in self.expression_names]
        self.expression_deltas = np.asarray(self.expression_deltas, dtype=np.float32)
        self.face_vertices = np.asarray(self.face_vertices, dtype=np.int64)
        if self.face_gram is not None:
            self.face_gram = np.asarray(self.face_gram, dtype=np.float64)
            k = self.identity_modes.shape[0]
            if self.face_gram.shape != (k, k):
                raise ShapespaceError(f"head asset: face_gram has shape {self.face_gram.shape}, expected ({k}, {k})")
        self._validate()
        from .eyes import split_cornea         # the cornea: the sclera shell's front, transparent
        self.material_names, self.polygon_material = split_cornea(
            self.material_names, self.polygon_material, self.polygon_sizes, self.polygon_uvs, self.uvs)

    def face_modes(self) -> np.ndarray:
        """The modes on the face vertices as a (3 n_face, K) float64 matrix."""
        k = self.identity_modes.shape[0]
        return self.identity_modes[:, self.face_vertices].reshape(k, -1).T.astype(np.float64)

    def gram(self) -> np.ndarray:
        """:attr:`face_gram`, computed and kept on first use."""
        if self.face_gram is None:
            mf = self.face_modes()
            self.face_gram = mf.T @ mf
        return self.face_gram

    # -- facts ------------------------------------------------------------
    @property
    def n_vertices(self) -> int:
        """Head vertices N."""
        return int(self.neutral.shape[0])

    @property
    def n_polygons(self) -> int:
        """Polygons P."""
        return int(self.polygon_sizes.shape[0])

    def part_slice(self, name: str) -> slice:
        """The vertex range of part ``name`` as a slice."""
        if name not in self.part_names:
            raise ShapespaceError(f"head has no part {name!r} (parts: {', '.join(self.part_names)})")
        a, b = self.part_ranges[self.part_names.index(name)]
        return slice(int(a), int(b))

    def part_mask(self, names) -> np.ndarray:
        """Boolean mask (N,) of the vertices in any of the parts ``names`` (missing parts ignored)."""
        mask = np.zeros(self.n_vertices, dtype=bool)
        for name in names:
            if name in self.part_names:
                mask[self.part_slice(name)] = True
        return mask

    def summary(self) -> dict:
        """Facts for ``shapespace info``: vertices, polygons, parts, materials, expressions, modes."""
        return {"vertices": self.n_vertices, "polygons": self.n_polygons,
                "quads": int(np.sum(self.polygon_sizes == 4)), "uvs": int(self.uvs.shape[0]),
                "materials": list(self.material_names), "parts": list(self.part_names),
                "expressions": len(self.expression_names),
                "identity_modes": int(self.identity_modes.shape[0]), "source": self.source}

    # -- model-file arrays ---------------------------------------------------
    def to_arrays(self, prefix: str = "head_") -> dict:
        """Plain arrays (no objects) for a model file, keys prefixed with ``prefix``."""
        arrays = {
            "neutral": self.neutral, "identity_modes": self.identity_modes,
            "polygon_sizes": self.polygon_sizes, "polygon_vertices": self.polygon_vertices,
            "uvs": self.uvs, "polygon_uvs": self.polygon_uvs,
            "polygon_material": self.polygon_material,
            "material_names": np.array(self.material_names, dtype=np.str_),
            "part_names": np.array(self.part_names, dtype=np.str_),
            "part_ranges": self.part_ranges,
            "expression_names": np.array(self.expression_names, dtype=np.str_),
            "expression_deltas": self.expression_deltas,
            "face_vertices": self.face_vertices, "source": np.array(self.source),
            "face_gram": self.gram(),
        }
        return {prefix + k: v for k, v in arrays.items()}

    @classmethod
    def from_arrays(cls, arrays: dict, prefix: str = "head_") -> "HeadAsset | None":
        """The asset stored in a model file's arrays, or None when it has none.

        Raises
        ------
        ShapespaceError
            Some ``head_`` keys are present but not all, or they do not fit together.
        """
        present = [k for k in _KEYS if prefix + k in arrays]
        if not present:
            return None
        missing = [k for k in _KEYS if prefix + k not in arrays]
        if missing:
            raise ShapespaceError(f"head asset incomplete (missing {prefix + missing[0]!r})")
        a = {k: arrays[prefix + k] for k in _KEYS}
        if prefix + "face_gram" in arrays:
            a["face_gram"] = arrays[prefix + "face_gram"]
        for key in ("material_names", "part_names", "expression_names"):
            a[key] = [str(x) for x in np.atleast_1d(a[key])]
        a["source"] = str(a["source"])
        return cls(**a)

    def _validate(self) -> None:
        n = self.n_vertices
        problems = []
        if self.neutral.ndim != 2 or self.neutral.shape[1] != 3:
            problems.append(f"neutral has shape {self.neutral.shape}, expected (N, 3)")
        elif self.identity_modes.ndim != 3 or self.identity_modes.shape[1:] != self.neutral.shape:
            problems.append(f"identity_modes {self.identity_modes.shape} do not match neutral {self.neutral.shape}")
        elif self.expression_deltas.shape[1:] != self.neutral.shape or \
                self.expression_deltas.shape[0] != len(self.expression_names):
            problems.append(f"expression_deltas {self.expression_deltas.shape} do not match "
                            f"{len(self.expression_names)} names and neutral {self.neutral.shape}")
        corners = int(self.polygon_sizes.sum())
        if self.polygon_sizes.size and self.polygon_sizes.min() < 3:
            problems.append("a polygon has fewer than 3 corners")
        if self.polygon_vertices.shape != (corners,) or self.polygon_uvs.shape != (corners,):
            problems.append(f"polygon_vertices {self.polygon_vertices.shape} / polygon_uvs "
                            f"{self.polygon_uvs.shape} do not match {corners} corners")
        elif corners and (self.polygon_vertices.min() < 0 or self.polygon_vertices.max() >= n):
            problems.append(f"polygon vertex index outside 0..{n - 1}")
        elif corners and (self.polygon_uvs.min() < 0 or self.polygon_uvs.max() >= len(self.uvs)):
            problems.append(f"polygon UV index outside 0..{len(self.uvs) - 1}")
        if self.polygon_material.shape != self.polygon_sizes.shape:
            problems.append("polygon_material does not match the polygons")
        elif self.polygon_material.size and (self.polygon_material.min() < 0 or
                                             self.polygon_material.max() >= len(self.material_names)):
            problems.append("polygon material index outside material_names")
        if self.part_ranges.shape[0] != len(self.part_names):
            problems.append("part_ranges do not match part_names")
        elif self.part_ranges.size and (self.part_ranges.min() < 0 or self.part_ranges.max() > n):
            problems.append(f"part range outside 0..{n}")
        if self.face_vertices.size and (self.face_vertices.min() < 0 or self.face_vertices.max() >= n):
            problems.append(f"face_vertices outside 0..{n - 1}")
        if problems:
            raise ShapespaceError(f"head asset: {problems[0]}")


def expression_set(asset: HeadAsset, arkit: bool = False) -> tuple[list, np.ndarray]:
    """The expression names and deltas (E, N, 3) to export.

    Parameters
    ----------
    asset : HeadAsset
    arkit : bool
        ARKit's names instead of ICT's: the split ``browInnerUp``/``cheekPuff``
        pairs merged (their deltas summed), the shapes ARKit has not
        (``cheekRaiser_L/R``, ``PupilDilate_L/R``) left out. ICT has no
        ``tongueOut``, so 51 of ARKit's 52 shapes come out.
    """
    names = list(asset.expression_names)
    deltas = asset.expression_deltas
    if not arkit:
        return names, deltas
    out_names, out = [], []
    merged_done = set()
    for i, name in enumerate(names):
        if name in ARKIT_EXTRAS:
            continue
        target = next((m for m, pair in ARKIT_MERGED.items() if name in pair), None)
        if target is None:
            out_names.append(name)
            out.append(deltas[i])
        elif target not in merged_done and all(p in names for p in ARKIT_MERGED[target]):
            merged_done.add(target)
            out_names.append(target)
            out.append(sum(deltas[names.index(p)] for p in ARKIT_MERGED[target]))
        elif target not in merged_done:
            out_names.append(name)
            out.append(deltas[i])
    order = np.argsort(np.array(out_names, dtype=str), kind="stable")
    stacked = np.stack(out) if out else np.zeros((0,) + deltas.shape[1:], np.float32)
    return [out_names[i] for i in order], stacked[order]
