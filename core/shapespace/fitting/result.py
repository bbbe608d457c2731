"""The outcome of a fit: fitted mesh, distances, landmarks, parameters, transform, timings."""
from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from ..align.similarity import Similarity
from ..errors import ShapespaceError
from ..io.atomic import atomic_file


@dataclass
class FitResult:
    """A fitted face.

    Attributes
    ----------
    kind : str
        ``"pca"`` or ``"wavelet"``.
    vertices : ndarray (n, 3)
        Fitted shape in the model's topology, in scan coordinates (mm).
    vertices_model : ndarray (n, 3)
        The same in the model's coordinate frame.
    faces : ndarray (F, 3)
        Triangles of the model's topology.
    params : ndarray (d,)
        Model parameters.
    transform : Similarity
        Model frame -> scan coordinates (the initial alignment, refined).
    distances : ndarray (n,)
        Per-vertex distance to the scan (mm): to the nearest triangle for a
        mesh scan, to the nearest point for a point cloud.
    landmarks : dict of str to ndarray (3,)
        Fitted model landmarks in scan coordinates.
    energy : dict of str to float
        Energy (Eq. 12, mm^2) after each stage.
    timings : dict of str to float
        Seconds per stage.
    stats : dict
        Counts (nearest-neighbour queries, evaluations, ...).
    settings : dict
        The fit's settings (tau, box, ...).
    scan : dict
        What was read: path, units, whether they were inferred, points used.
    template_vertices, template_faces : ndarray or None
        Wavelet model: the fit mapped back onto the original template mesh
        (scan coordinates).
    """

    kind: str
    vertices: np.ndarray
    vertices_model: np.ndarray
    faces: np.ndarray
    params: np.ndarray
    transform: Similarity
    distances: np.ndarray
    landmarks: dict
    energy: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)
    scan: dict = field(default_factory=dict)
    template_vertices: np.ndarray | None = None
    template_faces: np.ndarray | None = None
    template_distances: np.ndarray | None = None

    def mesh(self, coords: str = "scan", topology: str = "model"):
        """Vertices and faces in ``coords`` ("scan" or "model") and ``topology`` ("model" or "template")."""
        if topology == "template":
            if self.template_vertices is None:
                raise ShapespaceError("only wavelet fits have a template-topology result")
            verts = self.template_vertices
            if coords == "model":
                verts = self.transform.inverse().apply(verts)
            return verts, self.template_faces
        return (self.vertices if coords == "scan" else self.vertices_model), self.faces

    def distance_stats(self) -> dict:
        """Mean, median, std, max of :attr:`distances` (mm)."""
        d = self.distances[np.isfinite(self.distances)]
        return {"mean": float(d.mean()), "median": float(np.median(d)), "std": float(d.std()),
                "max": float(d.max()), "n": int(d.size)}

    def landmark_errors(self, scan_landmarks, names) -> dict:
        """Distances (mm) of fitted model landmarks to scan landmarks (paper Sec. 5.2).

        Parameters
        ----------
        scan_landmarks : ndarray (k, 3)
            Landmarks on the scan (scan coordinates, mm; NaN rows = missing),
            ideally ones not used for the alignment.
        names : sequence of str
            The model landmarks they correspond to.

        Returns
        -------
        dict
            name -> distance (mm), and ``"stats"`` with mean, median, std, max.
        """
        from ..evaluate.errors import error_stats, landmark_distance
        names = list(names)
        missing = [n for n in names if n not in self.landmarks]
        if missing:
            raise ShapespaceError(f"fit result has no landmark {missing[0]!r}")
        fitted = np.array([self.landmarks[n] for n in names])
        d = landmark_distance(fitted, np.asarray(scan_landmarks, dtype=np.float64))
        out = {n: float(v) for n, v in zip(names, d)}
        out["stats"] = error_stats(d).to_dict()
        self.stats["landmark_errors_mm"] = out
        return out

    def to_report(self) -> dict:
        """A JSON-serialisable report."""
        return {
            "kind": self.kind,
            "scan": self.scan,
            "settings": self.settings,
            "transform": self.transform.to_dict(),
            "landmarks": {k: [float(x) for x in v] for k, v in self.landmarks.items()},
            "surface_distance_mm": self.distance_stats(),
            "energy": {k: float(v) for k, v in self.energy.items()},
            "timings_s": {k: float(v) for k, v in self.timings.items()},
            "stats": self.stats,
            "n_params": int(self.params.size),
            "params": [float(x) for x in self.params] if self.params.size <= 200 else None,
        }

    def save_params(self, path) -> None:
        """Write the parameters, the transform (4 x 4) and the fitted vertices as ``.npz``, atomically.

        The JSON report lists parameters only for models with at most 200 of
        them; this file holds them for any model (loads with ``allow_pickle=False``).
        """
        with atomic_file(path) as fh:
            np.savez_compressed(fh, kind=np.array(self.kind), params=self.params,
                                transform=self.transform.matrix(), vertices=self.vertices,
                                vertices_model=self.vertices_model)

    def save_report(self, path) -> None:
        """Write :meth:`to_report` as JSON, atomically."""
        with atomic_file(path, "w") as fh:
            fh.write(json.dumps(self.to_report(), indent=2))

    def save_ply(self, path, coords: str = "scan", topology: str = "model", vmax: float = 5.0) -> None:
        """Write the fitted mesh as PLY with per-vertex quality (distance, mm) and error colours."""
        from ..io.meshes import error_colors, write_ply
        verts, faces = self.mesh(coords, topology)
        dist = self.distances if topology == "model" else self.template_distances
        write_ply(path, verts, faces, colors=error_colors(dist, vmax=vmax), quality=dist)
