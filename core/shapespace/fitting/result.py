"""The outcome of a fit: fitted mesh, distances, landmarks, parameters, transform, timings."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..align.similarity import Similarity
from ..errors import ShapespaceError
from ..io.atomic import atomic_file
from ..options import DEFAULT_TAU_MM


@dataclass
class FitResult:
    """A fitted face.

    Attributes
    ----------
    kind : str
        ``"pca"`` or ``"wavelet"``.
    vertices : ndarray (n, 3)
        Fitted shape in the model's topology, in the scan's own frame and
        units (:attr:`units`): it overlays the scan as read.
    vertices_model : ndarray (n, 3)
        The same in the model's coordinate frame (mm).
    faces : ndarray (F, 3)
        Triangles of the model's topology.
    params : ndarray (d,)
        Model parameters.
    transform : Similarity
        Model frame (mm) -> scan coordinates in the scan's units (the initial
        alignment, refined; its scale includes the unit conversion).
    distances : ndarray (n,)
        Per-vertex distance to the scan (mm): to the nearest triangle for a
        mesh scan, to the nearest point for a point cloud.
    landmarks : dict of str to ndarray (3,)
        Fitted model landmarks in scan coordinates (scan units).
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
        (scan coordinates, scan units).
    units : str
        The scan's unit (``"mm"``, ``"cm"`` or ``"m"``), of :attr:`vertices`,
        :attr:`landmarks`, :attr:`template_vertices` and :attr:`transform`.
    scale_to_mm : float
        Millimetres per scan unit.
    coverage_tau_mm : float
        A model vertex counts as covered by the scan when its distance is at
        most this (the fit's truncation distance tau).
    head : Head or None
        The fit completed to the model's whole head (``fit(..., head=True)``):
        polygons, UVs, materials, parts and expressions, scan frame and units.
    quality : dict or None
        The fit-quality verdict (:func:`shapespace.fitting.quality.assess`):
        ``verdict`` ``"ok"`` or ``"poor"``, ``reasons`` in words, ``measures``.
    expression_weights : dict of str to float
        The scan's expression (``expression="fit"``): the ICT expression
        name -> weight in [0, 1] that the fitted mesh shows; empty when the
        expression was not fitted (:mod:`shapespace.fitting.expression`).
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
    units: str = "mm"
    scale_to_mm: float = 1.0
    coverage_tau_mm: float = DEFAULT_TAU_MM
    head: object = None
    quality: dict | None = None
    expression_weights: dict = field(default_factory=dict)

    @property
    def vertices_mm(self) -> np.ndarray:
        """:attr:`vertices` in millimetres (scan frame), shape (n, 3)."""
        return self.vertices * self.scale_to_mm

    @property
    def template_vertices_mm(self) -> np.ndarray | None:
        """:attr:`template_vertices` in millimetres (scan frame), or None."""
        return None if self.template_vertices is None else self.template_vertices * self.scale_to_mm

    def landmarks_mm(self) -> dict:
        """:attr:`landmarks` in millimetres (scan frame)."""
        return {k: np.asarray(v) * self.scale_to_mm for k, v in self.landmarks.items()}

    def mesh(self, coords: str = "scan", topology: str = "model"):
        """Vertices and faces in ``coords`` and ``topology``.

        Parameters
        ----------
        coords : {"scan", "model"}
            The scan's own frame and units, or the model frame (mm).
        topology : {"model", "template"}
            The model's mesh, or (wavelet models) the original template mesh.

        Returns
        -------
        vertices : ndarray (n, 3)
        faces : ndarray (F, 3)
        """
        if coords not in ("scan", "model"):
            raise ShapespaceError(f"coords must be 'scan' or 'model', got {coords!r}")
        if topology == "template":
            if self.template_vertices is None:
                raise ShapespaceError("only wavelet fits have a template-topology result")
            verts = self.template_vertices
            if coords == "model":
                verts = self.transform.inverse().apply(verts)
            return verts, self.template_faces
        return (self.vertices if coords == "scan" else self.vertices_model), self.faces

    def distance_stats(self, covered: bool = False) -> dict:
        """Mean, median, std, max of :attr:`distances` (mm).

        Parameters
        ----------
        covered : bool
            Only over the vertices the scan covers (distance <= tau): on a
            partial scan the overall figures count vertices with no data near.
        """
        d = self.distances[np.isfinite(self.distances)]
        if covered:
            d = d[d <= self.coverage_tau_mm]
        if d.size == 0:
            nan = float("nan")
            return {"mean": nan, "median": nan, "std": nan, "max": nan, "n": 0}
        return {"mean": float(d.mean()), "median": float(np.median(d)), "std": float(d.std()),
                "max": float(d.max()), "n": int(d.size)}

    def coverage(self) -> float:
        """Share (0-1) of model vertices within tau (:attr:`coverage_tau_mm`) of the scan."""
        d = self.distances
        return float(np.mean(np.isfinite(d) & (d <= self.coverage_tau_mm))) if d.size else 0.0

    def landmark_errors(self, scan_landmarks, names) -> dict:
        """Distances (mm) of fitted model landmarks to scan landmarks (paper Sec. 5.2).

        Parameters
        ----------
        scan_landmarks : ndarray (k, 3)
            Landmarks on the scan (scan coordinates in the scan's units, as
            :attr:`landmarks`; NaN rows = missing), ideally ones not used for
            the alignment.
        names : sequence of str
            The model landmarks they correspond to.

        Returns
        -------
        dict
            name -> distance (mm), and ``"stats"`` with mean, median, std, max.
        """
        from ..geometry.point_errors import error_stats, landmark_distance
        names = list(names)
        missing = [n for n in names if n not in self.landmarks]
        if missing:
            raise ShapespaceError(f"fit result has no landmark {missing[0]!r}")
        fitted = np.array([self.landmarks[n] for n in names]) * self.scale_to_mm
        d = landmark_distance(fitted, np.asarray(scan_landmarks, dtype=np.float64) * self.scale_to_mm)
        out = {n: float(v) for n, v in zip(names, d)}
        out["stats"] = error_stats(d).to_dict()
        self.stats["landmark_errors_mm"] = out
        return out

    def to_report(self) -> dict:
        """A report that strict JSON can hold (``None`` where there is no value, never NaN).

        Coordinates (``transform``, ``landmarks``) are in the scan's units
        (``units``); distances and energies in mm, as their keys say;
        ``quality`` is the fit-quality verdict.
        """
        from ..io.jsontext import json_ready
        return json_ready({
            "kind": self.kind,
            "units": self.units,
            "scale_to_mm": float(self.scale_to_mm),
            "scan": self.scan,
            "settings": self.settings,
            "transform": self.transform.to_dict(),
            "transform_matrix": self.transform.matrix().tolist(),
            "landmarks": {k: [float(x) for x in v] for k, v in self.landmarks.items()},
            "surface_distance_mm": self.distance_stats(),
            "coverage": self.coverage(),
            "covered_surface_distance_mm": self.distance_stats(covered=True),
            "energy": {k: float(v) for k, v in self.energy.items()},
            "timings_s": {k: float(v) for k, v in self.timings.items()},
            "stats": self.stats,
            "n_params": int(self.params.size),
            "params": [float(x) for x in self.params] if self.params.size <= 200 else None,
            "quality": self.quality,
            "expression_weights": {k: float(v) for k, v in self.expression_weights.items()},
            **({"head": self.head.summary()} if self.head is not None else {}),
        })

    def save_params(self, path) -> None:
        """Write the parameters, the transform (4 x 4) and the fitted vertices as ``.npz``, atomically.

        ``transform`` and ``vertices`` are in the scan's units (``units``),
        ``vertices_model`` in the model frame (mm). The JSON report lists
        parameters only for models with at most 200 of them; this file holds
        them for any model (loads with ``allow_pickle=False``).
        """
        with atomic_file(path) as fh:
            np.savez_compressed(fh, kind=np.array(self.kind), params=self.params,
                                transform=self.transform.matrix(), vertices=self.vertices,
                                vertices_model=self.vertices_model, units=np.array(self.units),
                                scale_to_mm=np.array(self.scale_to_mm))

    def save_head(self, path, stage=None) -> list:
        """Write the whole head (:attr:`head`) as ``.glb``, ``.obj`` (+ ``.mtl``) or ``.ply``.

        All its files are written atomically together; returns their paths.
        See :func:`shapespace.io.head_files.write_head`.
        """
        if self.head is None:
            raise ShapespaceError("this fit has no head: fit with head=True (--head on the command line) "
                                  "and a model trained from an ICT-FaceKit head source")
        from ..io.head_files import write_head
        return write_head(path, self.head, stage=stage)

    def save_report(self, path) -> None:
        """Write :meth:`to_report` as JSON, atomically."""
        from ..io.jsontext import dumps
        with atomic_file(path, "w") as fh:
            fh.write(dumps(self.to_report(), indent=2))

    def save_mesh(self, path, coords: str = "scan", topology: str = "model", vmax: float = 5.0,
                  fmt=None) -> None:
        """Write the fitted mesh in the format of the file's suffix (PLY, OBJ, OFF, STL).

        PLY carries per-vertex quality (distance, mm) and error colours
        (blue 0 mm to red ``vmax`` mm); OBJ and OFF colours only; STL neither.
        """
        from ..io.meshes import error_colors, write_mesh
        verts, faces = self.mesh(coords, topology)
        dist = self.distances if topology == "model" else self.template_distances
        write_mesh(path, verts, faces, colors=error_colors(dist, vmax=vmax), quality=dist, fmt=fmt)

    def save_ply(self, path, coords: str = "scan", topology: str = "model", vmax: float = 5.0) -> None:
        """Write the fitted mesh as PLY with per-vertex quality (distance, mm) and error colours."""
        self.save_mesh(path, coords=coords, topology=topology, vmax=vmax, fmt="ply")
