"""A fitted whole head: the asset's topology, UVs, materials and parts at the fitted shape."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ShapespaceError
from .asset import PolygonLayout


@dataclass
class Head(PolygonLayout):
    """A completed head in the scan's frame and units (like every fit output).

    Attributes
    ----------
    vertices : ndarray (N, 3)
        Scan frame, scan units.
    polygon_sizes : ndarray (P,)
        Corners of each polygon (quads and a few triangles for ICT).
    polygon_vertices, polygon_uvs : ndarray (sum(polygon_sizes),)
        Vertex and UV index of each polygon corner, polygon after polygon.
    uvs : ndarray (U, 2)
        UV coordinates (v up, as in OBJ and Blender).
    polygon_material : ndarray (P,)
        Index into ``material_names`` per polygon.
    material_names : list of str
    parts : dict of str to (int, int)
        Part name -> half-open vertex range.
    expression_names : list of str
    expression_deltas : ndarray (E, N, 3) float32
        Additive expression shapes (head + delta), scan frame and units.
    identity_names : list of str
    identity_deltas : ndarray (K, N, 3) float32
        Global (PCA) fits: the head's change for +1 standard deviation of each
        model component, scan units (the Blender add-on's ``PC01``... keys).
    units : str
    info : dict
        What the completion found (covered skin vertices, seam measure, seconds).
    textures : dict of str to ndarray (size, size, 3) uint8
        The scan's colours baked per skin material (``M_Face``, ``M_BackHead``;
        row 0 at the top, as in PNG), empty when the scan had no colour or
        none was asked for (:mod:`shapespace.head.texture`).
    expression_weights : dict of str to float
        The scan's expression: name (of ``expression_names``) -> weight, the
        values a GLB's ``mesh.weights`` and Blender's shape keys take. The
        ``vertices`` stay NEUTRAL; :meth:`posed_vertices` applies these.
    glb_units : str
        ``"m"`` or ``"mm"``: the unit :func:`~shapespace.io.head_files.write_head`
        writes a GLB's positions in unless told otherwise (glTF's is metres;
        ``HeadOptions.glb_units``).
    head_expression : str
        ``"neutral"`` or ``"fitted"``: whether an OBJ or PLY head (formats
        without shape keys) is written neutral or with ``expression_weights``
        applied, unless told otherwise (``HeadOptions.head_expression``).
    """

    vertices: np.ndarray
    polygon_sizes: np.ndarray
    polygon_vertices: np.ndarray
    uvs: np.ndarray
    polygon_uvs: np.ndarray
    polygon_material: np.ndarray
    material_names: list
    parts: dict
    expression_names: list = field(default_factory=list)
    expression_deltas: np.ndarray | None = None
    identity_names: list = field(default_factory=list)
    identity_deltas: np.ndarray | None = None
    units: str = "mm"
    info: dict = field(default_factory=dict)
    textures: dict = field(default_factory=dict)
    expression_weights: dict = field(default_factory=dict)
    glb_units: str = "m"
    head_expression: str = "neutral"

    @property
    def n_vertices(self) -> int:
        """Vertices N."""
        return int(self.vertices.shape[0])

    def part(self, name: str) -> np.ndarray:
        """Vertices (n, 3) of part ``name``."""
        if name not in self.parts:
            raise ShapespaceError(f"head has no part {name!r} (parts: {', '.join(self.parts)})")
        a, b = self.parts[name]
        return self.vertices[a:b]

    def with_expression(self, weights: dict) -> np.ndarray:
        """Vertices (N, 3) with expressions applied additively, e.g. ``{"jawOpen": 1.0}``."""
        v = self.vertices.astype(np.float64).copy()
        for name, wgt in weights.items():
            if name not in self.expression_names:
                raise ShapespaceError(f"head has no expression {name!r}")
            v += float(wgt) * self.expression_deltas[self.expression_names.index(name)]
        return v

    def posed_vertices(self) -> np.ndarray:
        """Vertices (N, 3) with :attr:`expression_weights` applied (the neutral ones when there are none)."""
        return self.with_expression(self.expression_weights)

    def texture_files(self, path) -> dict:
        """The PNG written beside a head file ``path`` for each baked material: material -> path."""
        p = Path(path)
        return {m: p.with_name(f"{p.stem}_{m}.png") for m in self.textures}

    def summary(self) -> dict:
        """JSON-ready facts for the fit report."""
        return {"vertices": self.n_vertices, "polygons": int(self.polygon_sizes.size),
                "materials": list(self.material_names), "parts": {k: list(v) for k, v in self.parts.items()},
                "expressions": list(self.expression_names), "identity_shape_keys": len(self.identity_names),
                "units": self.units,
                **({"expression_weights": {k: float(v) for k, v in self.expression_weights.items()}}
                   if self.expression_weights else {}), **self.info}
