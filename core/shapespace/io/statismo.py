"""statismo HDF5 model files, as statismo and Scalismo read and write them, and the Basel Face Model's layout.

A statismo file (format versions 0.8 and 0.9) holds one model:

* ``model/mean`` (3N): the mean shape, ``x0 y0 z0 x1 ...``;
* ``model/pcaBasis`` (3N x k), ``model/pcaVariance`` (k), ``model/noiseVariance``;
* ``representer/points`` (3 x N) and ``representer/cells`` (3 x M triangles), or in 0.8 files
  written by the VTK representer ``representer/reference``, a legacy VTK file as bytes;
* ``version/majorVersion``, ``version/minorVersion`` (0.8 files may lack them: then their
  representer's ``name`` attribute says ``vtkPolyDataRepresenter`` or ``itkMeshRepresenter``);
* ``modelinfo/``: build time, scores, the builders' parameters.

An instance is ``mean + pcaBasis @ (sqrt(pcaVariance) * alpha)`` in 0.9; a 0.8 file stores
``pcaBasis * sqrt(pcaVariance)`` (Scalismo divides it out, and so does this reader). The basis is
kept as the file has it, orthonormal or not. The Basel Face Model (2017, 2019) puts three such
models in groups ``shape/``, ``expression/`` and ``color/``: the shape model is the identity, the
expression model's mean and basis are added to it as more components (its parameters follow the
identity's), and the colour model is carried as the model's per-vertex colours.

Reading and writing need h5py (``pip install "shapespace[statismo]"``).
"""
from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np

from ..errors import ShapespaceError, one_line
from .imported_models import build_model

#: statismo format versions this module reads; it writes the last
VERSIONS = ((0, 8), (0, 9))
#: representers whose 0.8 files may lack a version group
_OLD_REPRESENTERS = ("vtkPolyDataRepresenter", "itkMeshRepresenter")


def _h5py(path=None):
    try:
        import h5py
    except ImportError:
        where = f"{path}: " if path is not None else ""
        raise ShapespaceError(f"{where}statismo / Basel Face Model HDF5 files need h5py: "
                              "pip install \"shapespace[statismo]\" (or pip install h5py)") from None
    return h5py


def _text(value) -> str:
    if isinstance(value, np.ndarray):
        value = value.item() if value.size == 1 else value.tobytes()
    return value.decode("utf-8", "replace") if isinstance(value, (bytes, np.bytes_)) else str(value)


def _dataset(path, f, key, ndim=None):
    """Dataset ``key`` of ``f`` as float64 / int64 numbers; one line when missing, not numeric or of the wrong rank."""
    h5py = _h5py()
    item = f.get(key)
    if not isinstance(item, h5py.Dataset):
        raise ShapespaceError(f"{path}: no dataset {key!r} (not a statismo model file, or not its layout)")
    if item.dtype.kind not in "fiu":
        raise ShapespaceError(f"{path}: {key} must hold numbers, holds {item.dtype}")
    _check_memory(path, key, item)
    array = np.asarray(item[()])
    array = array.astype(np.int64 if array.dtype.kind in "iu" else np.float64)
    if ndim is not None and array.ndim != ndim:
        raise ShapespaceError(f"{path}: {key} has shape {array.shape}, expected {ndim} dimensions")
    return array


def _check_memory(path, key, item) -> None:
    from .modelfile import _free_memory
    need = int(np.prod(item.shape, dtype=np.float64)) * 8
    free = _free_memory()
    if free is not None and need > free:
        raise ShapespaceError(f"{path}: {key} {item.shape} needs {need / 1e9:.1f} GB, more than the "
                              f"{free / 1e9:.1f} GB of memory free")


def _version(path, f, group: str) -> tuple[int, int]:
    """The statismo version of a model group: its ``version/`` (or the file's), else 0.8 for an old representer."""
    for prefix in (group, ""):
        if f"{prefix}version/majorVersion" in f and f"{prefix}version/minorVersion" in f:
            major = int(np.asarray(f[f"{prefix}version/majorVersion"][()]).ravel()[0])
            minor = int(np.asarray(f[f"{prefix}version/minorVersion"][()]).ravel()[0])
            if (major, minor) not in VERSIONS:
                raise ShapespaceError(f"{path}: statismo format version {major}.{minor} is not read "
                                      f"(this reads {', '.join(f'{a}.{b}' for a, b in VERSIONS)})")
            return major, minor
    rep = f.get(f"{group}representer")
    name = _text(rep.attrs.get("name", "")) if rep is not None else ""
    if name in _OLD_REPRESENTERS:
        return 0, 8
    raise ShapespaceError(f"{path}: no {group}version/majorVersion and minorVersion (a statismo file has them)")


def _representer(path, f, group: str):
    """Points (N, 3) and triangles (M, 3) of a group's representer (0.9 arrays, or a 0.8 VTK reference)."""
    rep = f"{group}representer"
    if f"{rep}/points" in f:
        points = _dataset(path, f, f"{rep}/points", 2)
        if points.shape[0] != 3:
            raise ShapespaceError(f"{path}: {rep}/points has shape {points.shape}, expected (3, N)")
        cells = np.zeros((0, 3), dtype=np.int64)
        if f"{rep}/cells" in f:
            cells = _dataset(path, f, f"{rep}/cells", 2)
            if cells.shape[0] != 3:
                raise ShapespaceError(f"{path}: {rep}/cells has shape {cells.shape}, expected (3, M) triangles")
            cells = cells.T
        return points.T.copy(), cells
    if f"{rep}/reference" in f:
        return _vtk_reference(path, f, f"{rep}/reference")
    raise ShapespaceError(f"{path}: no {rep}/points (nor a 0.8 {rep}/reference)")


def _vtk_reference(path, f, key):
    """A 0.8 reference mesh: a legacy VTK file stored as bytes, read by :func:`~shapespace.io.vtk.read_vtk`."""
    from .vtk import read_vtk
    raw = np.asarray(f[key][()])
    data = raw.tobytes() if raw.dtype.kind in "iuS" or raw.dtype == np.uint8 else _text(raw).encode()
    with tempfile.TemporaryDirectory() as tmp:
        ref = Path(tmp) / "reference.vtk"
        ref.write_bytes(data)
        try:
            points, faces = read_vtk(ref)
        except ShapespaceError as exc:
            raise ShapespaceError(f"{path}: {key}: {str(exc).replace(str(ref) + ': ', '')}") from None
    return np.asarray(points, dtype=np.float64), np.asarray(faces if faces is not None else np.zeros((0, 3)),
                                                           dtype=np.int64)


def _pca(path, f, group: str, n: int):
    """A group's model: mean (n, 3), basis (k, n, 3) with ``instance = mean + sum_i sqrt(var_i) alpha_i basis_i``,
    variances (k,), noise variance and version."""
    version = _version(path, f, group)
    key = f"{group}model"
    mean = _dataset(path, f, f"{key}/mean").ravel()
    basis = _dataset(path, f, f"{key}/pcaBasis", 2)
    var = _dataset(path, f, f"{key}/pcaVariance").ravel()
    noise = float(_dataset(path, f, f"{key}/noiseVariance").ravel()[0]) if f"{key}/noiseVariance" in f else 0.0
    if mean.shape != (3 * n,):
        raise ShapespaceError(f"{path}: {key}/mean has {mean.size} values, expected 3 x {n} representer points")
    if basis.shape != (3 * n, var.size):
        raise ShapespaceError(f"{path}: {key}/pcaBasis has shape {basis.shape}, expected ({3 * n}, {var.size}) "
                              "(3N x k for k variances)")
    if np.isfinite(var).all() and (var < 0).any():
        raise ShapespaceError(f"{path}: {key}/pcaVariance holds a negative variance {float(var.min()):.6g}")
    if version == (0, 8):                       # 0.8 stores pcaBasis * sqrt(pcaVariance)
        root = np.sqrt(np.maximum(var, 0.0))
        basis = basis / np.where(root > 1e-12, root, 1.0)
    return {"mean": mean.reshape(n, 3), "basis": basis.T.reshape(var.size, n, 3), "var": var,
            "noise": noise, "version": version}


def read_statismo(path, units: str | None = None):
    """A statismo or Basel Face Model HDF5 file as a :class:`~shapespace.models.pca.PCAModel` in mm.

    Parameters
    ----------
    path : str or Path
    units : {"mm", "m"} or None
        The file's length unit (None: the one shapespace wrote in ``modelinfo``, else inferred from
        the size).

    Raises
    ------
    ShapespaceError
        One line naming the file and the field.
    """
    path = Path(path)
    h5py = _h5py(path)
    try:
        with h5py.File(path, "r") as f:
            return _read_open(path, f, units)
    except ShapespaceError:
        raise
    except (OSError, KeyError, ValueError, TypeError, IndexError, RuntimeError) as exc:
        raise ShapespaceError(f"{path}: damaged or unreadable HDF5 file ({one_line(exc)})") from None


def _read_open(path, f, units):
    bfm = "shape/model" in f
    group = "shape/" if bfm else ""
    points, cells = _representer(path, f, group)
    n = len(points)
    shape = _pca(path, f, group, n)
    parts = {"identity": shape["var"].size}
    mean, comps, var = shape["mean"], [shape["basis"]], [shape["var"]]
    if bfm and "expression/model" in f:
        expr = _pca(path, f, "expression/", n)
        mean = mean + expr["mean"]                     # the expression mean is a mean deformation
        comps.append(expr["basis"])
        var.append(expr["var"])
        parts["expression"] = expr["var"].size
    color = None
    if "color/model" in f:
        col = _pca(path, f, "color/", n)
        color = {"mean": col["mean"], "components": col["basis"], "std": np.sqrt(col["var"])}
    info = _shapespace_info(f)
    version = ".".join(map(str, shape["version"]))
    fmt = f"Basel Face Model (statismo {version})" if bfm else f"statismo {version}"
    model = build_model(path, mean=mean, faces=cells, components=np.concatenate(comps),
                        std=np.sqrt(np.concatenate(var)), source_format=fmt,
                        units=units or info.get("units"), parts=parts, landmarks=info.get("landmarks"),
                        color=color, extra={"noise_variance": shape["noise"],
                                            **({"units_from": "written in the file (modelinfo/shapespace/units)"}
                                               if units is None and info.get("units") else {})})
    if info.get("training"):
        model.training_["written_from"] = info["training"]
    return model


def _shapespace_info(f) -> dict:
    """What shapespace's writer adds under ``modelinfo/shapespace`` (units, landmarks), or nothing."""
    out = {}
    for key in ("units", "landmarks", "training"):
        item = f.get(f"modelinfo/shapespace/{key}")
        if item is None:
            continue
        text = _text(item[()])
        try:
            out[key] = json.loads(text) if key != "units" else text
        except ValueError:
            continue
    if out.get("units") not in (None, "mm", "m"):
        out.pop("units")
    if not isinstance(out.get("landmarks"), dict):
        out.pop("landmarks", None)
    return out


def write_statismo(path, model) -> None:
    """Write a global PCA model as a statismo 0.9 file (Scalismo reads it), atomically.

    The file holds the model at its root (``model/``, ``representer/``, ``version/``,
    ``modelinfo/``), in millimetres and float32 as Scalismo writes them, the model's colour model
    (if any) as a ``color/`` group, and under ``modelinfo/shapespace`` the units, landmarks and
    training settings (statismo and Scalismo ignore them; :func:`read_statismo` reads them back).

    Raises
    ------
    ShapespaceError
        A local (wavelet) model, which has no statismo form, or an unwritable path.
    """
    from .atomic import OutputSet
    if model.kind != "pca":
        raise ShapespaceError(f"a {model.kind} (local) model has no statismo form: statismo holds one global "
                              "PCA basis; convert a global (pca) model, e.g. ict-global")
    path = Path(path)
    h5py = _h5py(path)
    with OutputSet([path]) as outs:
        staging = outs.staging(path)
        with h5py.File(staging, "w") as f:
            _write_group(f, "", model.mean_, model.components_, model.std_ ** 2, model.faces_)
            if model.color_ is not None:
                c = model.color_
                _write_group(f, "color/", c["mean"], c["components"], c["std"] ** 2, model.faces_, points=model.mean_)
            f.create_dataset("version/majorVersion", data=np.int32(0))
            f.create_dataset("version/minorVersion", data=np.int32(9))
            _write_modelinfo(f, model)
        outs.commit()


def _write_group(f, group, mean, components, variance, faces, points=None) -> None:
    """One statismo model under ``group``: model/, representer/ (points 3 x N, cells 3 x M)."""
    d = components.shape[0]
    f.create_dataset(f"{group}model/mean", data=np.asarray(mean, dtype=np.float32).ravel())
    f.create_dataset(f"{group}model/pcaBasis", data=np.asarray(components, dtype=np.float32).reshape(d, -1).T)
    f.create_dataset(f"{group}model/pcaVariance", data=np.asarray(variance, dtype=np.float32))
    f.create_dataset(f"{group}model/noiseVariance", data=np.float32(0.0))
    rep = f.create_group(f"{group}representer")
    rep.attrs["name"] = "itkStandardMeshRepresenter"
    rep.attrs["datasetType"] = "POLYGON_MESH"
    rep.attrs["version/majorVersion"] = "0"
    rep.attrs["version/minorVersion"] = "9"
    ref = mean if points is None else points
    rep.create_dataset("points", data=np.asarray(ref, dtype=np.float32).T)
    if len(faces):
        rep.create_dataset("cells", data=np.asarray(faces, dtype=np.int32).T)


def _write_modelinfo(f, model) -> None:
    from .. import __version__
    now = time.strftime("%a %b %d %H:%M:%S %Y", time.gmtime())
    f.create_dataset("modelinfo/build-time", data=now)
    f.create_dataset("modelinfo/scores", data=np.zeros((model.n_params, 0), dtype=np.float32))
    builder = "modelinfo/modelBuilder-0"
    f.create_dataset(f"{builder}/buildTime", data=now)
    f.create_dataset(f"{builder}/builderName", data=f"shapespace {__version__} (global PCA model)")
    params = f.create_group(f"{builder}/parameters")
    for key in ("n_components", "scale", "procrustes_iterations", "n_shapes"):
        value = model.training_.get(key)
        if value is not None:
            params.create_dataset(key, data=str(value))
    data = f.create_group(f"{builder}/dataInfo")
    data.create_dataset("source", data=str(model.training_.get("source", "?")))
    f.create_dataset("modelinfo/shapespace/units", data="mm")
    f.create_dataset("modelinfo/shapespace/landmarks", data=json.dumps(model.landmarks_))
    f.create_dataset("modelinfo/shapespace/training", data=json.dumps(model.training_))
