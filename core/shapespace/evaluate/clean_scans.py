"""Clean scans: both shape models against free-form non-rigid ICP.

Three clean (complete, noise-free, unoccluded) inputs built from the shared
data folder (see :func:`clean_inputs`):

* ``DemoFace_10K``: the MeshMonk mesh scan itself, with its 5 landmarks;
* ``DemoFace_10K at 4 mm``: a point cloud made by sampling the same surface
  densely and keeping one point per ``spacing_mm`` voxel;
* ``FaceXModel identity001 at 4 mm``: the ICT-FaceKit head (whole head and
  neck, cm converted to mm) sampled the same way, with the 8 default
  landmarks taken from its narrow face (its first 6706 vertices).

:func:`compare` fits the global PCA model, the local wavelet model and
trimesh's ``nricp_amberg`` (:func:`~shapespace.evaluate.baseline.nricp_fit`,
no shape prior) to each input with landmark alignment and measures every
method on the same 6706 ICT template vertices: the exact point-to-triangle
distance to the dense truth mesh (the mesh the cloud came from), over the
vertices within 10 mm of it. Speed is given in units of one
nearest-neighbour pass (all fitted model vertices queried against the
k-d tree of the points the fit used), measured in the same run right after
each fit, because machines differ in speed.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ShapespaceError
from ..options import FitOptions

#: the fit's defaults (samples, box), from the options home
_DEFAULTS = FitOptions()

__all__ = ["CleanInput", "clean_inputs", "demoface_scan", "demoface_cloud", "facex_head",
           "dense_cloud", "check_data", "as_models", "fit_points", "template_errors", "compare", "verdicts",
           "format_table",
           "DEMOFACE_LANDMARKS", "COVER_MM", "SPACING_MM"]

#: model landmarks of the 5 unnamed points of DemoFaceLandmarks.csv, in file order
DEMOFACE_LANDMARKS = ("right_eye_inner", "left_eye_inner", "nose_tip", "mouth_right", "mouth_left")
#: truncation / coverage distance: template vertices farther than this from the truth are left out, mm
COVER_MM = 10.0
#: dense surface samples drawn before the voxel subsampling
DENSE_SAMPLES = 400_000
#: default point spacing of the subsampled clouds, mm
SPACING_MM = 4.0

_DEMO = ("scans", "meshmonk", "DemoFace_10K.obj")
_DEMO_LM = ("scans", "meshmonk", "DemoFaceLandmarks.csv")
_NPZ = ("ict-facekit", "ict_narrow_face_mm.npz")
_FACEX = ("ict-facekit", "FaceXModel")


@dataclass
class CleanInput:
    """One clean input and the surface its fits are measured against.

    Attributes
    ----------
    name : str
        Row label, e.g. ``"DemoFace_10K at 4 mm"``.
    scan : Scan or ndarray, shape (m, 3)
        What the fit gets: a mesh :class:`~shapespace.io.scans.Scan` (mm) or
        points in mm.
    landmarks : dict of str to ndarray (3,)
        Model landmark name -> scan position, mm (for landmark alignment).
    truth_vertices : ndarray, shape (k, 3)
        The dense truth mesh, mm (the mesh scan itself, or the mesh the cloud
        was sampled from).
    truth_faces : ndarray, shape (F, 3)
        Its triangles.
    description : str
        Where the input comes from and how it was made.
    """

    name: str
    scan: object
    landmarks: dict
    truth_vertices: np.ndarray
    truth_faces: np.ndarray
    description: str

    @property
    def n_points(self) -> int:
        """Points of the input itself (a mesh scan: its vertices)."""
        return int(len(self.scan.points) if hasattr(self.scan, "points") else len(self.scan))


def _need(data_dir, *parts) -> Path:
    """``data_dir/parts``, or a ShapespaceError naming the missing file."""
    path = Path(data_dir).joinpath(*parts)
    if not path.exists():
        raise ShapespaceError(f"{path}: not found (the clean-scan inputs need the shared data "
                              f"folder, see docs/evaluation.md: Real data)")
    return path


def dense_cloud(vertices, faces, spacing_mm: float = SPACING_MM, samples: int = DENSE_SAMPLES,
                seed: int = 0) -> np.ndarray:
    """A point cloud of a mesh surface, about ``spacing_mm`` apart.

    Parameters
    ----------
    vertices : ndarray, shape (n, 3)
        Mesh vertices, mm.
    faces : ndarray, shape (F, 3)
        Triangles.
    spacing_mm : float
        Voxel edge of the subsampling, mm (> 0).
    samples : int
        Area-uniform surface samples drawn first
        (:func:`~shapespace.geometry.surface.sample_triangles`, seed ``seed``).
    seed : int

    Returns
    -------
    ndarray, shape (m, 3)
        One sample per occupied voxel (:func:`~shapespace.align.spin.voxel_downsample`), mm.
    """
    from ..align.spin import voxel_downsample
    from ..geometry.surface import sample_triangles
    if not spacing_mm > 0:
        raise ShapespaceError(f"spacing must be > 0 mm, got {spacing_mm}")
    pts, _ = sample_triangles(np.asarray(vertices, dtype=np.float64), np.asarray(faces), int(samples), seed)
    return pts[voxel_downsample(pts, float(spacing_mm))]


def _demoface(data_dir):
    """The DemoFace mesh (Scan, mm) and its 5 landmarks (dict, mm)."""
    from ..io.landmarks import read_landmarks
    from ..io.scans import read_scan
    scan = read_scan(_need(data_dir, *_DEMO), units="mm")
    _, pts = read_landmarks(_need(data_dir, *_DEMO_LM))
    if len(pts) != len(DEMOFACE_LANDMARKS):
        raise ShapespaceError(f"{Path(data_dir).joinpath(*_DEMO_LM)}: {len(pts)} landmarks, expected "
                              f"{len(DEMOFACE_LANDMARKS)}")
    return scan, {n: np.asarray(p, dtype=np.float64) for n, p in zip(DEMOFACE_LANDMARKS, pts)}


def demoface_scan(data_dir) -> CleanInput:
    """``DemoFace_10K``: the MeshMonk mesh scan itself (10,000 vertices, mm), 5 landmarks.

    Parameters
    ----------
    data_dir : path
        The shared data folder (holding ``scans/meshmonk``).
    """
    scan, lm = _demoface(data_dir)
    return CleanInput("DemoFace_10K", scan, lm, scan.points, scan.faces,
                      f"MeshMonk mesh scan, {len(scan.points)} vertices, fitted as a mesh")


def demoface_cloud(data_dir, spacing_mm: float = SPACING_MM, samples: int = DENSE_SAMPLES,
                   seed: int = 0) -> CleanInput:
    """``DemoFace_10K at <spacing> mm``: the DemoFace surface as a point cloud.

    ``samples`` area-uniform samples of the mesh, one per ``spacing_mm``
    voxel (:func:`dense_cloud`); the truth is the mesh.
    """
    scan, lm = _demoface(data_dir)
    pts = dense_cloud(scan.points, scan.faces, spacing_mm, samples, seed)
    return CleanInput(f"DemoFace_10K at {spacing_mm:g} mm", pts, lm, scan.points, scan.faces,
                      f"{samples} surface samples of DemoFace_10K (seed {seed}), one per "
                      f"{spacing_mm:g} mm voxel")


def facex_head(data_dir, spacing_mm: float = SPACING_MM, samples: int = DENSE_SAMPLES, seed: int = 0,
               identity: str = "identity001.obj") -> CleanInput:
    """A FaceXModel head (whole head and neck, cm -> mm) as a point cloud.

    The 8 default landmarks (``fitting.api.DEFAULT_LANDMARKS``) are the
    head's vertices at the npz's ``landmarks_multipie68`` (the head's first
    6706 vertices are the narrow face of the npz).

    Parameters
    ----------
    data_dir : path
        The shared data folder (``ict-facekit/FaceXModel/<identity>`` and
        ``ict-facekit/ict_narrow_face_mm.npz``).
    spacing_mm, samples, seed : as :func:`dense_cloud`.
    identity : str
        The upstream OBJ (centimetres).
    """
    from ..data.ict import NARROW_FACE_VERTICES, multipie_landmarks
    from ..fitting.api import DEFAULT_LANDMARKS
    from ..io.meshes import read_mesh
    obj = _need(data_dir, *_FACEX, identity)
    npz = _need(data_dir, *_NPZ)
    verts, faces = read_mesh(obj)
    verts = verts * 10.0                                       # cm -> mm
    if len(verts) < NARROW_FACE_VERTICES:
        raise ShapespaceError(f"{obj}: {len(verts)} vertices, expected a whole ICT head")
    with np.load(npz, allow_pickle=False) as data:
        if "landmarks_multipie68" not in data.files:
            raise ShapespaceError(f"{npz}: no landmarks_multipie68")
        lms = multipie_landmarks(data["landmarks_multipie68"])
    face = verts[:NARROW_FACE_VERTICES]
    lm = {n: face[lms[n]].copy() for n in DEFAULT_LANDMARKS}
    pts = dense_cloud(verts, faces, spacing_mm, samples, seed)
    stem = Path(identity).stem
    return CleanInput(f"FaceXModel {stem} at {spacing_mm:g} mm", pts, lm, verts, faces,
                      f"ICT-FaceKit {identity} (whole head and neck, {len(verts)} vertices, cm -> mm): "
                      f"{samples} surface samples (seed {seed}), one per {spacing_mm:g} mm voxel")


def check_data(data_dir) -> None:
    """Raise a ShapespaceError naming the first file of the clean inputs missing from ``data_dir``."""
    for parts in (_DEMO, _DEMO_LM, _NPZ, (*_FACEX, "identity001.obj")):
        _need(data_dir, *parts)


def clean_inputs(data_dir, spacing_mm: float = SPACING_MM, samples: int = DENSE_SAMPLES,
                 seed: int = 0) -> list:
    """The three clean inputs: DemoFace mesh, DemoFace cloud, FaceXModel head cloud.

    Parameters
    ----------
    data_dir : path
        The shared data folder.
    spacing_mm, samples, seed : as :func:`dense_cloud`.

    Returns
    -------
    list of CleanInput

    Raises
    ------
    ShapespaceError
        Naming the first missing file of ``data_dir``.
    """
    check_data(data_dir)
    return [demoface_scan(data_dir), demoface_cloud(data_dir, spacing_mm, samples, seed),
            facex_head(data_dir, spacing_mm, samples, seed)]


def fit_points(inp: CleanInput, seed: int = 0) -> np.ndarray:
    """The points (m, 3) mm a fit of ``inp`` uses (a mesh: ``scan_points_for_fit``'s samples)."""
    from ..fitting.energy import scan_points_for_fit
    if hasattr(inp.scan, "points"):
        return scan_points_for_fit(inp.scan, rng=seed)[0]
    return np.asarray(inp.scan, dtype=np.float64)


def template_errors(vertices, truth_vertices, truth_faces, cover_mm: float = COVER_MM) -> dict:
    """Point-to-triangle distances of fitted template vertices to the truth mesh.

    Parameters
    ----------
    vertices : ndarray, shape (n, 3)
        Fitted vertices on the ICT template topology, mm.
    truth_vertices, truth_faces : the truth mesh, mm.
    cover_mm : float
        Only vertices within this distance count.

    Returns
    -------
    dict
        ``median_mm``, ``p90_mm``, ``mean_mm``, ``max_mm`` over the covered
        vertices, and ``coverage`` (their fraction of the ``n`` vertices).
    """
    from .errors import surface_distance
    d = surface_distance(vertices, truth_vertices, truth_faces)
    ok = np.isfinite(d) & (d <= cover_mm)
    v = d[ok]
    if not v.size:
        return {"median_mm": np.nan, "p90_mm": np.nan, "mean_mm": np.nan, "max_mm": np.nan,
                "coverage": 0.0}
    return {"median_mm": float(np.median(v)), "p90_mm": float(np.quantile(v, 0.9)),
            "mean_mm": float(v.mean()), "max_mm": float(v.max()), "coverage": float(ok.mean())}


def as_models(models) -> dict:
    """``{"pca": ..., "wavelet": ...}`` from a dict or a sequence of models (one per kind)."""
    if isinstance(models, dict):
        return dict(models)
    out = {}
    for m in models:
        if m.kind in out:
            raise ShapespaceError(f"two {m.kind} models given; give one global and/or one wavelet model")
        out[m.kind] = m
    return out


def first_fits(models, inp: CleanInput, samples: int = _DEFAULTS.samples, max_level: int = 5, seed: int = 0,
               box: float = _DEFAULTS.box, detail: bool = True, start: str = "global") -> dict:
    """One fit per model of ``inp``, outside the table: run it before :func:`compare`.

    The first fit in a process pays once for what later fits reuse: module
    imports (scipy.optimize for the bounded solves) and the model's own
    caches (the wavelet model's synthesis matrix and coefficient batches).
    ``compare`` after this measures every row alike, as a batch of fits
    does; the cost of the first fit is returned to be reported beside it.

    Returns
    -------
    dict
        kind -> seconds of that first fit (its ``timings["total"]``).
    """
    return {kind: float(_fit_input(model, inp, box, samples, max_level, seed, detail, start).timings["total"])
            for kind, model in as_models(models).items()}


def _wavelet_level(model, max_level):
    """The finest level a wavelet model is fitted to (``max_level`` capped at its own); None otherwise."""
    if model.kind != "wavelet":
        return None
    return min(int(max_level), int(np.max(model.levels_of_coef_)))


def _fit_input(model, inp: CleanInput, box, samples, max_level, seed, detail, start="global"):
    """One fit of a clean input as the comparison makes it (landmark alignment, mm)."""
    from ..fitting.api import fit
    return fit(model, inp.scan, landmarks=inp.landmarks, align="landmarks", units="mm",
               max_level=_wavelet_level(model, max_level), samples=samples, seed=seed, box=box,
               detail=detail, start=start)


def compare(models, inputs, samples: int = _DEFAULTS.samples, max_level: int = 5, nricp: bool = True,
            nricp_iter=None, log=None, seed: int = 0, boxes=(_DEFAULTS.box,), detail: bool = True,
            start: str = "global",
            repeat: int = 1) -> list:
    """Fit every model (and nricp) to every input; errors on the template and speed.

    Parameters
    ----------
    models : dict kind -> model, or sequence of PCAModel / WaveletModel
        On the ICT template topology (the wavelet's ``to_template``).
    inputs : sequence of CleanInput
    samples : int
        Wavelet: values sampled per coefficient component.
    max_level : int
        Wavelet: finest level fitted (capped at the model's finest level).
    nricp : bool
        Also run ``nricp_amberg`` from the template of the models (the PCA
        mean, else the wavelet's template mean).
    nricp_iter : int, optional
        Cap on each of trimesh's 4 stages (None: its defaults).
    log : callable(str), optional
        Progress messages.
    seed : int
        Seed of the fits' surface sampling of a mesh scan.
    boxes : sequence of float
        Hyper-box sizes c (Eq. 14) to fit each model with (a row per value;
        the paper's c = 1 first).
    detail : bool
        The shape models' detail stage (:mod:`~shapespace.fitting.detail`);
        False (with ``start="mean"``): the paper's plain fits.
    start : {"global", "mean"}
        Where the wavelet model's fit starts (:func:`~shapespace.fitting.api.fit`).
    repeat : int
        Fits per shape-model row: the errors are the first fit's (the fits
        are deterministic), the seconds and the nearest-neighbour pass are
        medians over the repeats (a pass on a shared machine varies from
        one measurement to the next).

    Returns
    -------
    list of dict
        One row per input and method: ``input``, ``method`` ("pca",
        "wavelet", "nricp"), ``points`` (of the input), ``fit_points`` (that
        the fit used), ``median_mm``, ``p90_mm``, ``mean_mm``, ``max_mm``,
        ``coverage`` (see :func:`template_errors`; on the 6706 template
        vertices), ``seconds`` (the fit, alignment included),
        ``nn_vertices`` and ``nn_pass_s`` (one nearest-neighbour pass of the
        fitted model vertices, the wavelet's grid, into the fit's points,
        median of 7) and ``passes`` = seconds / nn_pass_s. Shape-model rows
        also give ``box`` and, as ``output_median_mm`` / ``output_p90_mm``,
        the same errors on the model's own output mesh (the wavelet's grid
        without its hole fill; the global model's is its template).
    """
    from .baseline import nricp_fit, template
    from .speed import nn_pass
    models = as_models(models)
    if not models:
        raise ShapespaceError("no models to compare")
    log = log or (lambda msg: None)
    rows = []
    for inp in inputs:
        pts = fit_points(inp, seed)
        base = {"input": inp.name, "points": inp.n_points, "fit_points": int(len(pts))}
        for kind in ("pca", "wavelet"):
            if kind not in models:
                continue
            for box in boxes:
                rows.append(_model_row(models[kind], inp, pts, base, float(box), samples, max_level, seed,
                                       detail, repeat, start))
                log(f"{inp.name}: {kind} (box {box:g}) median {rows[-1]['median_mm']:.3f} mm "
                    f"({rows[-1]['seconds']:.1f} s)")
        if nricp:
            tv, tf, tl = template(models)
            b = nricp_fit(tv, tf, tl, pts, scan_landmarks=inp.landmarks, align="landmarks",
                          max_iter=nricp_iter, seed=seed)
            nn = nn_pass(pts, b.vertices)
            row = {**base, "method": "nricp",
                   **template_errors(b.vertices, inp.truth_vertices, inp.truth_faces),
                   "seconds": float(b.seconds), "nn_vertices": int(len(b.vertices)), "nn_pass_s": nn,
                   "passes": float(b.seconds) / nn, "nricp_iter": nricp_iter}
            rows.append(row)
            log(f"{inp.name}: nricp median {row['median_mm']:.3f} mm ({b.seconds:.1f} s)")
    return rows


def _model_row(model, inp, pts, base, box, samples, max_level, seed, detail=True, repeat=1,
               start="global") -> dict:
    """One shape model's fit of one input: errors on the template and on its own mesh, speed."""
    from ..fitting.api import fit_weights
    from .speed import nn_pass
    level = _wavelet_level(model, max_level)
    totals, fits, passes = [], [], []
    for _ in range(max(1, int(repeat))):
        r = _fit_input(model, inp, box, samples, max_level, seed, detail, start)
        totals.append(float(r.timings["total"]))
        fits.append(float(r.timings["fit"]))
        passes.append(nn_pass(pts, r.vertices_mm))
        if len(totals) == 1:
            res = r                          # the errors: the fits are deterministic
    nn = float(np.median(passes))
    tv = res.template_vertices_mm if res.template_vertices is not None else res.vertices_mm
    own = res.vertices_mm
    w = fit_weights(model)
    if w is not None:
        own = own[w > 0]
    own_err = template_errors(own, inp.truth_vertices, inp.truth_faces)
    seconds = float(np.median(totals))
    # the global model has no start; the wavelet model's says where it started from
    start_from = res.stats.get("start", {}).get("from")
    row = {**base, "method": model.kind, "box": box, "detail": bool(detail), "start": start_from,
           **template_errors(tv, inp.truth_vertices, inp.truth_faces),
           "output_median_mm": own_err["median_mm"], "output_p90_mm": own_err["p90_mm"],
           "output_vertices": int(len(own)),
           "seconds": seconds, "nn_vertices": int(len(res.vertices_mm)), "nn_pass_s": nn,
           "passes": seconds / nn, "nn_queries": int(res.stats.get("nn_queries", 0)),
           "fit_seconds": float(np.median(fits)), "fit_passes": float(np.median(fits)) / nn,
           "repeats": len(totals)}
    if level is not None:
        row["max_level"] = level
        row["samples"] = int(samples)
    return row


def verdicts(rows) -> list:
    """Per input and shape model: does it lose to nricp (median or p90 larger)?

    Returns
    -------
    list of dict
        ``input``, ``method``, ``median_mm``, ``p90_mm``, ``nricp_median_mm``,
        ``nricp_p90_mm`` and ``loses`` (True when the model's median or p90 is
        larger than nricp's); empty without nricp rows.
    """
    out = []
    for name in dict.fromkeys(r["input"] for r in rows):
        ref = [r for r in rows if r["input"] == name and r["method"] == "nricp"]
        if not ref:
            continue
        b = ref[0]
        for r in rows:
            if r["input"] == name and r["method"] != "nricp":
                out.append({"input": name, "method": r["method"], "box": r.get("box"),
                            "median_mm": r["median_mm"],
                            "p90_mm": r["p90_mm"], "nricp_median_mm": b["median_mm"],
                            "nricp_p90_mm": b["p90_mm"],
                            "loses": bool(r["median_mm"] > b["median_mm"] or r["p90_mm"] > b["p90_mm"])})
    return out


def format_table(rows) -> str:
    """The rows as a fixed-width text table (one line per input and method)."""
    head = f"{'input':32s} {'method':8s} {'box':>4s} {'points':>7s} {'median':>7s} {'p90':>7s} " \
           f"{'own med':>7s} {'own p90':>7s} {'cover%':>7s} {'seconds':>8s} {'passes':>7s} {'fit p':>6s}"
    lines = [head, "-" * len(head)]
    for r in rows:
        box = f"{r['box']:4g}" if r.get("box") is not None else f"{'':4s}"
        own = (f"{r['output_median_mm']:7.3f} {r['output_p90_mm']:7.3f}" if "output_median_mm" in r
               else f"{'':7s} {'':7s}")
        lines.append(f"{r['input'][:32]:32s} {r['method']:8s} {box} {r['points']:7d} {r['median_mm']:7.3f} "
                     f"{r['p90_mm']:7.3f} {own} {100 * r['coverage']:7.1f} {r['seconds']:8.2f} "
                     f"{r['passes']:7.0f} " + (f"{r['fit_passes']:6.0f}" if "fit_passes" in r else f"{'':6s}"))
    return "\n".join(lines)

