"""Blender-free conversions between the add-on's arrays and the shapespace core.

Nothing here imports ``bpy``: the operators read Blender data into numpy
arrays, call these functions, and write the arrays they return back into
Blender data. ``shapespace`` itself is imported lazily, inside the functions,
so that registering the add-on stays cheap; only its option records
(:mod:`shapespace.options`, no numpy) give the fit's defaults here.

Coordinates: Blender world coordinates are in Blender units (BU); a BU is
``scene.unit_settings.scale_length`` metres. The core infers a scan's unit
(mm, cm or m) from its size when none is given, which handles the common case
of a millimetre scan imported 1:1 into a metre scene.
"""
from __future__ import annotations

import json
import os
import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from shapespace.options import FitOptions, HeadOptions

#: unit choices: (identifier, label, tooltip)
UNIT_ITEMS = (
    ("AUTO", "Detect", "Infer mm, cm or m from the scan's size (the core's unit inference)"),
    ("SCENE", "Scene", "Blender units times the scene's unit scale are metres"),
    ("MM", "Millimetres", "One Blender unit is one millimetre"),
    ("CM", "Centimetres", "One Blender unit is one centimetre"),
    ("M", "Metres", "One Blender unit is one metre"),
)
#: alignment choices: (identifier, label, tooltip)
ALIGNMENT_ITEMS = (
    ("LANDMARKS_OR_AUTO", "Landmarks, else automatic",
     "Use landmarks (vertex groups or lmk.<name> empties) when at least 3 are found, "
     "otherwise automatic alignment"),
    ("LANDMARKS", "Landmarks", "Align by at least 3 landmarks (vertex groups or lmk.<name> empties)"),
    ("AUTO", "Automatic", "Spin images + RANSAC + robust ICP"),
    ("NONE", "None", "The scan is already in the model's frame and units"),
)
LANDMARK_EMPTY_PREFIX = "lmk."
#: distance (mm) shown as full red in the error colours (as the core's PLY output)
DEFAULT_ERROR_RANGE_MM = 5.0


class FitCancelled(Exception):
    """Raised inside the core's progress callback when the user cancels."""


class AddonError(Exception):
    """A user-facing problem found by the add-on itself (one line)."""


# ----------------------------------------------------------------------------
# models
# ----------------------------------------------------------------------------
_MODEL_CACHE: dict = {}


def load_model(path: str):
    """``shapespace.load_model``, cached by path, size and modification time."""
    import shapespace
    path = os.path.abspath(os.path.expanduser(path or ""))
    if not path or not os.path.isfile(path):
        raise AddonError(f"model file not found: {path or '(none)'}")
    st = os.stat(path)
    key = (path, st.st_size, st.st_mtime_ns)
    model = _MODEL_CACHE.get(key)
    if model is None:
        model = shapespace.load_model(path)
        _MODEL_CACHE.clear()            # keep one model in memory
        _MODEL_CACHE[key] = model
    return model


#: models bundled with the extension zip (build.py --models-from), found before the user's store
BUNDLED_MODELS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "models")
_STORE_CACHE: dict = {}


def stored_models() -> list:
    """The bundled and stored models (:class:`shapespace.store.StoredModel`), cached until a folder changes."""
    from shapespace import store
    folders = [BUNDLED_MODELS, str(store.models_folder())]
    key = tuple((f, os.stat(f).st_mtime_ns if os.path.isdir(f) else 0) for f in folders)
    if key not in _STORE_CACHE:
        _STORE_CACHE.clear()
        _STORE_CACHE[key] = store.list_models([BUNDLED_MODELS])
    return _STORE_CACHE[key]


def is_model_name(text: str) -> bool:
    """Whether the panel's model text is a stored model's name (``ict-local``), not a file path."""
    from shapespace.store import is_model_name as core_is_name
    return bool(text) and core_is_name(text) and not os.path.isfile(text)


def stored_model_file(name: str) -> str:
    """The file of a bundled or stored model; one-line error listing them when there is none."""
    from shapespace.store import resolve_model
    return os.path.abspath(resolve_model(name, folders=[BUNDLED_MODELS]))


def model_info(path: str) -> dict:
    """What the panel shows about a model: its :meth:`~shapespace.models.base.ShapeModel.summary`."""
    return load_model(path).summary()


def model_info_line(info: dict) -> str:
    """One line: kind, vertices, parameters, units, and whether it has a whole head."""
    if info["kind"] == "pca":
        return (f"global PCA: {info['vertices']} vertices, {info['parameters']} components, {info['units']}"
                + (", with head" if info.get("head") else ""))
    line = f"wavelet PCA: {info['vertices']} vertices, {info['parameters']} parameters, {info['units']}"
    if info.get("levels") is not None:
        line += f", {info['levels']} levels"
    if info.get("head"):
        line += ", with head"
    return line


# ----------------------------------------------------------------------------
# coordinates and units
# ----------------------------------------------------------------------------
def world_points(local, matrix) -> np.ndarray:
    """Apply a 4 x 4 object matrix to local coordinates (m, 3); float64."""
    local = np.asarray(local, dtype=np.float64).reshape(-1, 3)
    m = np.asarray(matrix, dtype=np.float64).reshape(4, 4)
    return local @ m[:3, :3].T + m[:3, 3]


def local_points(world, matrix) -> np.ndarray:
    """Inverse of :func:`world_points`."""
    m = np.asarray(matrix, dtype=np.float64).reshape(4, 4)
    inv = np.linalg.inv(m)
    return np.asarray(world, dtype=np.float64).reshape(-1, 3) @ inv[:3, :3].T + inv[:3, 3]


def check_matrix(matrix, name: str) -> None:
    """Refuse a degenerate object transform (zero scale) with a clear message."""
    m = np.asarray(matrix, dtype=np.float64).reshape(4, 4)
    if not np.all(np.isfinite(m)) or abs(np.linalg.det(m[:3, :3])) < 1e-12:
        raise AddonError(f"{name}: the object's transform is degenerate (zero scale); apply or fix it")


def unit_arguments(choice: str, scale_length: float) -> tuple[float, str | None]:
    """(factor, units) so that ``world * factor`` is in ``units`` (None: let the core infer)."""
    choice = str(choice).upper()
    if choice == "AUTO":
        return 1.0, None
    if choice == "SCENE":
        if not scale_length > 0:
            raise AddonError(f"the scene's unit scale must be > 0, got {scale_length}")
        return float(scale_length), "m"
    units = {"MM": "mm", "CM": "cm", "M": "m"}.get(choice)
    if units is None:
        raise AddonError(f"unknown units {choice!r} (use one of {', '.join(u[0] for u in UNIT_ITEMS)})")
    return 1.0, units


def infer_units(points, name: str = "selection") -> str:
    """The core's unit inference for (m, 3) points: 'mm', 'cm' or 'm'."""
    from shapespace.io.scans import scan_units
    return scan_units(name, np.asarray(points, dtype=np.float64))


def unit_scale_to_mm(units: str) -> float:
    """Millimetres per unit."""
    from shapespace.io.scans import UNIT_SCALES
    return float(UNIT_SCALES[units])


# ----------------------------------------------------------------------------
# landmarks
# ----------------------------------------------------------------------------
def landmarks_from_groups(points_world, groups: dict, names) -> dict:
    """Landmark positions from vertex groups named after model landmarks.

    Parameters
    ----------
    points_world : ndarray (m, 3)
    groups : dict of str to (indices (k,), weights (k,))
        Vertex groups of the scan object.
    names : iterable of str
        The model's landmark names.

    Returns
    -------
    dict of str to ndarray (3,)
        Weighted mean position of each group whose name is a model landmark.
    """
    names = set(names)
    out = {}
    for name, (idx, w) in groups.items():
        if name not in names or len(idx) == 0:
            continue
        idx = np.asarray(idx, dtype=np.int64)
        w = np.asarray(w, dtype=np.float64)
        if w.sum() <= 0:
            w = np.ones(len(idx))
        out[name] = (points_world[idx] * w[:, None]).sum(axis=0) / w.sum()
    return out


def landmarks_from_empties(empties: dict, names) -> dict:
    """Landmarks from empties named ``lmk.<name>``: dict object name -> world location."""
    names = set(names)
    out = {}
    for obj_name, loc in empties.items():
        if obj_name.startswith(LANDMARK_EMPTY_PREFIX):
            name = obj_name[len(LANDMARK_EMPTY_PREFIX):]
            if name in names:
                out[name] = np.asarray(loc, dtype=np.float64)
    return out


def choose_alignment(mode: str, n_landmarks: int) -> str:
    """The core's ``align`` for the add-on's alignment choice and the landmarks found."""
    mode = str(mode).upper()
    if mode == "LANDMARKS_OR_AUTO":
        return "landmarks" if n_landmarks >= 3 else "auto"
    if mode == "LANDMARKS":
        if n_landmarks < 3:
            raise AddonError(
                f"alignment 'Landmarks' needs at least 3 landmarks (vertex groups named after model "
                f"landmarks, or empties named {LANDMARK_EMPTY_PREFIX}<name>), found {n_landmarks}")
        return "landmarks"
    if mode == "AUTO":
        return "auto"
    if mode == "NONE":
        return "none"
    raise AddonError(f"unknown alignment {mode!r} (use one of {', '.join(a[0] for a in ALIGNMENT_ITEMS)})")


# ----------------------------------------------------------------------------
# fitting
# ----------------------------------------------------------------------------
@dataclass
class FitOutput:
    """A fit, ready to be written into Blender data (world coordinates, BU)."""

    vertices: np.ndarray            # (n, 3) world
    faces: np.ndarray               # (F, 3)
    distances: np.ndarray           # (n,) mm
    colors: np.ndarray              # (n, 4) sRGB in 0..1
    shape_keys: list                # [(name, (n, 3) world)], global model only
    figures: dict                   # scalars for custom properties and the panel
    params: np.ndarray
    transform_world: np.ndarray     # (4, 4) model frame (model units) -> world
    report: dict = field(default_factory=dict)
    result: object = None           # the core's FitResult
    head: object = None             # HeadOutput, when the fit was completed to the whole head


@dataclass
class HeadOutput:
    """The fitted whole head, ready for Blender data (world coordinates, BU)."""

    vertices: np.ndarray            # (N, 3) world
    polygon_sizes: np.ndarray       # (P,)
    polygon_vertices: np.ndarray    # (sum sizes,) loop vertex indices
    loop_uvs: np.ndarray            # (sum sizes, 2) UV per loop
    polygon_material: np.ndarray    # (P,)
    material_names: list
    parts: dict                     # name -> (start, stop) vertex range
    shape_keys: list                # [(name, (N, 3) world, slider_min, slider_max)]
    info: dict
    textures: dict = field(default_factory=dict)    # material -> (h, w, 3 or 4) uint8, row 0 at the top
    weights: dict = field(default_factory=dict)     # shape key -> its value: the scan's expression


def head_output(head, r: float) -> HeadOutput:
    """The core's :class:`~shapespace.head.mesh.Head` in world coordinates (``r``: BU per scan unit),
    with the eyes' textures (iris, lashes, occlusion) beside the scan's and the fitted expression's
    weights as the shape keys' values."""
    from shapespace.head.eyes import eye_textures
    vertices = np.asarray(head.vertices, dtype=np.float64) * r
    keys = [(name, vertices + np.asarray(d, dtype=np.float64) * r, 0.0, 1.0)
            for name, d in zip(head.expression_names, head.expression_deltas)]
    if head.identity_deltas is not None:
        keys += [(name, vertices + np.asarray(d, dtype=np.float64) * r, -3.0, 3.0)
                 for name, d in zip(head.identity_names, head.identity_deltas)]
    return HeadOutput(vertices=vertices, polygon_sizes=np.asarray(head.polygon_sizes),
                      polygon_vertices=np.asarray(head.polygon_vertices),
                      loop_uvs=np.asarray(head.uvs)[np.asarray(head.polygon_uvs)],
                      polygon_material=np.asarray(head.polygon_material),
                      material_names=list(head.material_names), parts=dict(head.parts),
                      shape_keys=keys, info=dict(head.info),
                      textures={**eye_textures(head), **head.textures},
                      weights={k: float(v) for k, v in getattr(head, "expression_weights", {}).items()})


def error_colors(distances, error_range_mm: float = DEFAULT_ERROR_RANGE_MM) -> np.ndarray:
    """The core's error colour map as (n, 4) sRGB floats in 0..1."""
    from shapespace.io.meshes import error_colors as core_colors
    rgb = core_colors(np.asarray(distances, dtype=np.float64), vmax=float(error_range_mm)) / 255.0
    return np.hstack([rgb, np.ones((len(rgb), 1))])


def legend(error_range_mm: float = DEFAULT_ERROR_RANGE_MM, steps: int = 5) -> list:
    """[(distance mm, (r, g, b) sRGB)] for the panel's colour legend."""
    values = np.linspace(0.0, float(error_range_mm), steps)
    return [(float(v), tuple(float(c) for c in rgb[:3]))
            for v, rgb in zip(values, error_colors(values, error_range_mm))]


def fit_points(model, points_world, *, alignment="LANDMARKS_OR_AUTO", landmarks=None,
               tau=FitOptions.tau, box=FitOptions.box, max_level=-1, samples=FitOptions.samples,
               units="AUTO", scale_length=1.0, shape_keys=10, error_range_mm=DEFAULT_ERROR_RANGE_MM,
               progress=None, cancel: threading.Event | None = None, triangles=None, name: str = "scan",
               head: bool = HeadOptions.head, arkit: bool = HeadOptions.arkit, colours=None) -> FitOutput:
    """Fit ``model`` to world-space points with ``shapespace.fit`` and map the result back.

    Parameters
    ----------
    model : a shapespace model
    points_world : ndarray (m, 3)
        The scan's points in world coordinates (BU).
    alignment : str
        One of :data:`ALIGNMENT_ITEMS`.
    landmarks : dict of str to (3,), optional
        Scan landmarks in world coordinates, by model landmark name.
    tau, box, max_level, samples
        The core's fit options (:class:`shapespace.options.FitOptions`, whose
        defaults these are; ``max_level`` < 0: all levels).
    units, scale_length
        One of :data:`UNIT_ITEMS` and the scene's unit scale.
    shape_keys : int
        Global model: this many leading components become shape keys (+1 sd each).
    progress : callable(stage, done, total), optional
    cancel : threading.Event, optional
        When set, the fit stops at its next progress report with :class:`FitCancelled`.
    triangles : ndarray (F, 3) of int, optional
        A mesh scan's triangles: the fit then samples its surface (as for a
        mesh file) and measures distances to it, instead of to the points.
    name : str
        What error messages call the scan (the object's name).
    head : bool
        Complete the fit to the model's whole head (:class:`HeadOutput`; the
        global model's ``shape_keys`` components become whole-head keys too).
    arkit : bool
        The head's expressions under ARKit's names.
    colours : tuple, optional
        The scan's colour for the head's texture, world coordinates: (vertices (n, 3),
        triangles (F, 3), vertex colours (n, 3) in 0..1 or None, corner UVs (F, 3, 2) or None,
        image (h, w, 3) in 0..1 (row 0 at the top) or None).
    """
    import shapespace
    pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    factor, unit_arg = unit_arguments(units, scale_length)
    landmarks = dict(landmarks or {})
    align = choose_alignment(alignment, len(landmarks))

    def report(stage, done, total):
        if cancel is not None and cancel.is_set():
            raise FitCancelled("cancelled")
        if progress is not None:
            progress(stage, done, total)

    report("start", 0, 1)
    kwargs = dict(align=align, tau=float(tau), box=float(box),
                  max_level=None if max_level is None or int(max_level) < 0 else int(max_level),
                  samples=int(samples), units=unit_arg, progress=report)
    if head:
        kwargs.update(head=True, arkit=bool(arkit),
                      head_components=int(shape_keys) if model.kind == "pca" else 0, texture=False)
        if colours is not None:
            from shapespace.io.scan_colours import ColourSource
            cv, ct, vcol, cuv, img = colours
            kwargs["texture"] = ColourSource(np.asarray(cv, dtype=np.float64) * factor, ct, vertex_colours=vcol,
                                             corner_uvs=cuv, image=img,
                                             kind="texture" if img is not None else "vertex colours")
    if align == "landmarks":
        kwargs["landmarks"] = {n: np.asarray(p, dtype=np.float64) * factor for n, p in landmarks.items()}
    t0 = time.perf_counter()
    from shapespace.errors import using_front_end
    with using_front_end("blender"):      # messages name panel fields, not command-line options
        scan = shapespace.Scan.from_arrays(pts * factor, triangles, units=kwargs.pop("units"), name=name)
        result = shapespace.fit(model, scan, **kwargs)
    seconds = time.perf_counter() - t0
    report("outputs", 1, 1)

    # the fit comes back in the scan's own frame and units (those given): 1/factor brings it to BU
    r = 1.0 / factor
    vertices = np.asarray(result.vertices, dtype=np.float64) * r
    sim = np.asarray(result.transform.matrix(), dtype=np.float64)
    to_world = np.diag([r, r, r, 1.0]) @ sim

    keys = []
    if model.kind == "pca" and shape_keys > 0:
        lin = to_world[:3, :3]
        for i in range(min(int(shape_keys), model.n_params)):
            keys.append((f"PC{i + 1:02d}", vertices + model.mode(i) @ lin.T))    # +1 sd

    stats = result.distance_stats()
    covered = result.distance_stats(covered=True)
    info = result.settings.get("alignment", {})
    used = info.get("method", align)
    if used == "landmarks":
        used = f"landmarks ({len(info.get('landmarks', []))})"
    figures = {
        "fit_kind": model.kind,
        "fit_mean_mm": stats["mean"], "fit_median_mm": stats["median"], "fit_max_mm": stats["max"],
        "fit_coverage": result.coverage(), "fit_covered_median_mm": covered["median"],
        "fit_time_s": float(result.timings.get("total", seconds)),
        "fit_alignment": used,
        "fit_units": str(result.scan.get("units")),
        "fit_units_inferred": bool(result.scan.get("units_inferred")),
        "fit_energy": float(result.energy.get("final", np.nan)),
        "fit_points": int(len(pts)),
        "fit_triangles": 0 if triangles is None else int(len(triangles)),
        "fit_tau_mm": float(tau), "fit_box": float(box),
        # the fit-quality verdict: "ok", or "poor fit: <reasons>"
        "fit_quality": quality_line(result.quality),
        "fit_quality_ok": (result.quality or {}).get("verdict") != "poor",
    }
    if unit_arg is not None and factor != 1.0:
        figures["fit_units"] = f"scene ({result.scan.get('units')} x {factor:g})"
    return FitOutput(vertices=vertices, faces=np.asarray(result.faces, dtype=np.int64),
                     distances=np.asarray(result.distances, dtype=np.float64),
                     colors=error_colors(result.distances, error_range_mm), shape_keys=keys,
                     figures=figures, params=np.asarray(result.params, dtype=np.float64),
                     transform_world=to_world, report=result.to_report(), result=result,
                     head=None if result.head is None else head_output(result.head, r))


class FitJob:
    """Run :func:`fit_points` in a worker thread; the main thread polls it.

    The worker touches no Blender data: it gets numpy copies and leaves its
    progress and its outcome in a queue, which :meth:`poll` drains.
    """

    def __init__(self, model, points_world, **kwargs):
        self.cancel_event = threading.Event()
        self._queue: queue.Queue = queue.Queue()
        self._kwargs = dict(kwargs, cancel=self.cancel_event, progress=self._progress)
        self._model = model
        self._points = np.array(points_world, dtype=np.float64, copy=True)
        self._thread = threading.Thread(target=self._run, name="shapespace-fit", daemon=True)
        self.progress = ("start", 0, 1)
        self.output: FitOutput | None = None
        self.error: BaseException | None = None
        self.done = False

    def _progress(self, stage, done, total):
        self._queue.put(("progress", (stage, done, total)))

    def _run(self):
        try:
            out = fit_points(self._model, self._points, **self._kwargs)
            self._queue.put(("done", out))
        except BaseException as exc:       # reported on the main thread
            self._queue.put(("error", exc))

    def start(self) -> "FitJob":
        self._thread.start()
        return self

    def cancel(self) -> None:
        self.cancel_event.set()

    def poll(self) -> bool:
        """Drain the queue; True once the fit has finished (output or error set)."""
        while True:
            try:
                kind, value = self._queue.get_nowait()
            except queue.Empty:
                return self.done
            if kind == "progress":
                self.progress = value
            elif kind == "done":
                self.output, self.done = value, True
            else:
                self.error, self.done = value, True

    def fraction(self) -> float:
        """Progress in 0..1 (the stage's own count)."""
        _, done, total = self.progress
        return float(done) / total if total else 0.0

    def join(self, timeout=None) -> None:
        self._thread.join(timeout)


# ----------------------------------------------------------------------------
# training and sampling
# ----------------------------------------------------------------------------
def check_same_topology(names, vertex_counts, triangles) -> None:
    """All meshes must share vertex count and triangles (registered meshes)."""
    if len(names) < 2:
        raise AddonError(f"select at least 2 meshes with identical topology to train, got {len(names)}")
    for name, n, tris in zip(names[1:], vertex_counts[1:], triangles[1:]):
        if n != vertex_counts[0]:
            raise AddonError(f"{name}: {n} vertices, but {names[0]} has {vertex_counts[0]}: "
                             f"training needs meshes with identical topology")
        if tris.shape != triangles[0].shape or not np.array_equal(tris, triangles[0]):
            raise AddonError(f"{name}: its faces differ from {names[0]}'s: "
                             f"training needs meshes with identical topology")


def train(shapes_world, faces, landmarks: dict, names, *, kind="PCA", components=20,
          base=(5, 7), levels=4, units="AUTO", scale_length=1.0, source="blender selection"):
    """Train a model from (T, n, 3) world shapes via the core; returns the fitted model (mm)."""
    import shapespace
    shapes = np.asarray(shapes_world, dtype=np.float64)
    factor, unit_arg = unit_arguments(units, scale_length)
    unit = unit_arg or infer_units(shapes[0] * factor)
    to_mm = factor * unit_scale_to_mm(unit)
    ts = shapespace.TrainingSet(shapes * to_mm, np.asarray(faces, dtype=np.int64), landmarks=landmarks,
                                units="mm", names=list(names), source=source)
    if str(kind).upper() == "PCA":
        n = min(int(components), ts.n_shapes - 1)
        return shapespace.PCAModel(n_components=n).fit(ts)
    return shapespace.WaveletModel(base=tuple(base), levels=int(levels)).fit(ts)


def sample_vertices(model, random: bool, seed: int = 0, sigma: float = 1.0) -> np.ndarray:
    """The model's mean or a random face, (n, 3) in the model's units."""
    if not random:
        return model.reconstruct(None)
    return model.sample(np.random.default_rng(int(seed)), sigma=float(sigma))


def model_to_world_factor(model_units: str, units: str, scale_length: float, last_units: str = "") -> float:
    """Blender units per model unit for a new sample.

    ``units`` is the add-on's unit choice; with "AUTO" the unit of the last fit
    is used (so a sample matches the scans being fitted), or the scene's.
    """
    mm = unit_scale_to_mm(model_units)
    choice = str(units).upper()
    if choice == "AUTO" and last_units in ("mm", "cm", "m"):
        return mm / unit_scale_to_mm(last_units)
    if choice in ("AUTO", "SCENE"):
        return mm / 1000.0 / float(scale_length)
    factor, unit = unit_arguments(choice, scale_length)
    return mm / unit_scale_to_mm(unit) / factor


def quality_line(quality) -> str:
    """The verdict in one line: "ok" or "poor fit: <reason>; <reason>"."""
    from shapespace.fitting.quality import summary_line
    return summary_line(quality) or "ok"


def number_text(value, fmt: str = ".2f", unit: str = " mm") -> str:
    """A figure for the interface; "none" where there is no value (NaN)."""
    try:
        value = float(value)
    except (TypeError, ValueError):
        return "none"
    return f"{value:{fmt}}{unit}" if np.isfinite(value) else "none"


def figures_json(output: FitOutput) -> str:
    """The core's fit report as JSON (stored on the fitted object)."""
    return json.dumps(output.report)
