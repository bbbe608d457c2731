"""Registered training sets: T shapes with the same n vertices in correspondence."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import ShapespaceError


@dataclass
class TrainingSet:
    """T registered shapes sharing one triangle list and named landmarks.

    Attributes
    ----------
    shapes : ndarray, shape (T, n, 3), float64
        Vertex positions of every shape, in ``units``; vertex i of every
        shape corresponds.
    faces : ndarray, shape (F, 3), int64
        Triangles (vertex indices) shared by all shapes.
    landmarks : dict of str to int
        Landmark name -> vertex index.
    units : str
        Length unit of ``shapes`` (``"mm"`` throughout the project).
    names : list of str
        One name per shape (file name, identity id, ...).
    source : str
        Where the set came from (for model files and reports).
    head : HeadAsset or None
        The whole head the shapes are the face of (ICT-FaceKit sources), recorded
        by the models trained on the set.
    """

    shapes: np.ndarray
    faces: np.ndarray
    landmarks: dict = field(default_factory=dict)
    units: str = "mm"
    names: list = field(default_factory=list)
    source: str = ""
    head: object = None

    def __post_init__(self):
        self.shapes = np.asarray(self.shapes, dtype=np.float64)
        self.faces = np.asarray(self.faces, dtype=np.int64)
        if self.shapes.ndim != 3 or self.shapes.shape[2] != 3:
            raise ShapespaceError(
                f"training set: shapes must have shape (T, n, 3), got {self.shapes.shape}")
        if self.shapes.shape[0] < 2:
            raise ShapespaceError(
                f"training set: need at least 2 shapes, got {self.shapes.shape[0]}")
        n = self.shapes.shape[1]
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ShapespaceError(
                f"training set: faces must have shape (F, 3), got {self.faces.shape}")
        if self.faces.size and (self.faces.min() < 0 or self.faces.max() >= n):
            raise ShapespaceError(
                f"training set: face index out of range 0..{n - 1}")
        if not np.all(np.isfinite(self.shapes)):
            raise ShapespaceError("training set: shapes contain NaN or infinite values")
        self.landmarks = {str(k): int(v) for k, v in self.landmarks.items()}
        for name, idx in self.landmarks.items():
            if not 0 <= idx < n:
                raise ShapespaceError(
                    f"training set: landmark {name!r} index {idx} out of range 0..{n - 1}")
        if not self.names:
            self.names = [f"shape{i:03d}" for i in range(self.shapes.shape[0])]

    @property
    def n_shapes(self) -> int:
        """Number of shapes T."""
        return self.shapes.shape[0]

    @property
    def n_vertices(self) -> int:
        """Number of vertices n per shape."""
        return self.shapes.shape[1]

    def subset(self, index) -> "TrainingSet":
        """Return a new set holding the shapes selected by ``index``."""
        index = np.atleast_1d(np.arange(self.n_shapes)[index])
        return TrainingSet(self.shapes[index], self.faces, dict(self.landmarks),
                           self.units, [self.names[i] for i in index], self.source)
