"""The baseline without a statistical prior: trimesh's non-rigid ICP (Amberg et al. 2007).

:func:`nricp_fit` deforms the mean face (the template) onto a scan with
``trimesh.registration.nricp_amberg``, after the same initial similarity as
``shapespace.fit`` (landmarks, or the automatic alignment), with the same
landmarks as soft constraints, and always against the scan's *points*
(``use_faces=False``: a point cloud has no triangles, and for a mesh scan the
same points as our fit uses keep the comparison fair). It returns a
:class:`BaselineResult` with the fitted vertices (mm, the template's
topology), distances to the scan, and the time.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import ShapespaceError
from ..options import DEFAULT_TAU_MM

#: trimesh's default schedule (ws smoothness, wl landmark weight, wn normal weight, max iterations)
DEFAULT_STEPS = ((0.01, 10, 0.5, 10), (0.02, 5, 0.5, 10), (0.03, 2.5, 0.5, 10), (0.01, 0, 0.0, 10))


@dataclass
class BaselineResult:
    """``vertices`` (n, 3) mm in the template topology; ``distances`` (n,) mm to the scan."""

    vertices: np.ndarray
    distances: np.ndarray
    seconds: float
    align: str
    settings: dict = field(default_factory=dict)

    def distance_stats(self, covered=False, tau=DEFAULT_TAU_MM) -> dict:
        from .errors import error_stats
        d = self.distances[np.isfinite(self.distances)]
        if covered:
            d = d[d <= tau]
        return error_stats(d).to_dict()


def template(models: dict):
    """The baseline's template: the mean face on the training topology, with its landmarks.

    Parameters
    ----------
    models : dict
        ``"pca"`` and/or ``"wavelet"`` -> a fitted model; the global model's
        mean is used when there is one, else the wavelet model's template.

    Returns
    -------
    vertices : ndarray, shape (n, 3)
        The mean face, mm.
    faces : ndarray, shape (F, 3)
    landmarks : dict
        Name -> vertex index.
    """
    if "pca" in models:
        m = models["pca"]
        return m.mean_, m.faces_, dict(m.landmarks_)
    m = models["wavelet"]
    return m.template_mean_, m.template_faces_, dict(m.template_landmarks_)


def steps_for(max_iter=None):
    """trimesh's default schedule, with each stage's iterations capped at ``max_iter``."""
    if max_iter is None:
        return [list(s) for s in DEFAULT_STEPS]
    return [[ws, wl, wn, min(int(max_iter), it)] for ws, wl, wn, it in DEFAULT_STEPS]


def nricp_fit(template_vertices, template_faces, template_landmarks: dict, scan_points,
              scan_landmarks: dict | None = None, align: str = "landmarks", distance_mesh=None,
              max_iter=None, seed: int = 0) -> BaselineResult:
    """Fit the template to a scan by non-rigid ICP, no shape prior.

    Parameters
    ----------
    template_vertices, template_faces : the mean face (mm).
    template_landmarks : dict name -> vertex index on the template.
    scan_points : ndarray (m, 3) mm (all points the fit sees).
    scan_landmarks : dict name -> (3,) mm, optional
        For ``align="landmarks"`` (at least 3 names shared with the
        template); also passed to nricp as landmark constraints.
    align : {"landmarks", "auto"}
        Initial similarity: landmarks, or ``shapespace.align.auto.auto_align``.
    distance_mesh : (vertices (k, 3) mm, faces (F, 3)), optional
        A mesh scan: the reported distances are to its triangles (as our
        fit's); default: to ``scan_points``.
    max_iter : int, optional
        Cap on the iterations of each of trimesh's four stages.
    """
    import trimesh
    from trimesh.registration import nricp_amberg
    from .errors import surface_distance
    tv = np.asarray(template_vertices, dtype=np.float64)
    pts = np.asarray(scan_points, dtype=np.float64)
    t0 = time.perf_counter()
    names = []
    if align == "landmarks":
        if not scan_landmarks:
            raise ShapespaceError("nricp baseline: align='landmarks' needs scan landmarks")
        names = [n for n in scan_landmarks if n in template_landmarks]
        if len(names) < 3:
            raise ShapespaceError("nricp baseline: fewer than 3 landmarks shared with the template")
        from ..align.auto import landmark_align
        sim = landmark_align(tv[[template_landmarks[n] for n in names]],
                             np.array([scan_landmarks[n] for n in names], dtype=np.float64))
    elif align == "auto":
        from ..align.auto import auto_align
        sim, _ = auto_align(tv, pts, rng=seed)
    else:
        raise ShapespaceError(f"nricp baseline: align must be 'landmarks' or 'auto', got {align!r}")
    start = sim.apply(tv)
    src = trimesh.Trimesh(start, np.asarray(template_faces), process=False)
    kw = {}
    if names:
        kw = dict(source_landmarks=np.array([template_landmarks[n] for n in names]),
                  target_positions=np.array([scan_landmarks[n] for n in names], dtype=np.float64))
    out = nricp_amberg(src, pts, steps=steps_for(max_iter), use_faces=False, **kw)
    seconds = time.perf_counter() - t0
    out = np.asarray(out, dtype=np.float64)
    if distance_mesh is not None and distance_mesh[1] is not None and len(distance_mesh[1]):
        dist = surface_distance(out, distance_mesh[0], distance_mesh[1])
    else:
        dist = surface_distance(out, pts)
    return BaselineResult(out, dist, seconds, align,
                          {"steps": steps_for(max_iter), "landmarks": names, "use_faces": False})
