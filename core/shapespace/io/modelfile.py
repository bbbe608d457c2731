"""Model files: one ``.npz`` per model, loadable with ``allow_pickle=False``.

Common keys (every kind): ``format_version`` (int), ``kind`` (str), ``units``
(str), ``mean`` (n, 3), ``faces`` (F, 3), ``landmark_names`` (k,) str,
``landmark_indices`` (k,), ``std`` (d,) and ``training`` (a JSON string with
the training settings). Each kind adds its own arrays (see the model classes'
``array_shapes`` and ``file_kinds``); a model with a whole head adds the
``head_*`` arrays of :class:`~shapespace.head.asset.HeadAsset`.

The reader opens only the members it knows, and checks each one's npy header
(dtype, shape, and the bytes that shape needs against the member's size)
before it loads anything, so that a file cannot make it allocate more than
the model it declares. Then it checks the numbers (finite, standard deviations
not negative, indices in range) before the model is built.
"""
from __future__ import annotations

import math
import tokenize
import zipfile
import zlib
from pathlib import Path

import numpy as np

from ..errors import ShapespaceError, one_line
from ..models import KINDS, file_schema, model_class
from ..models.base import FORMAT_VERSION, UNITS, training_settings
from ..models.schema import COMMON_FILE_KINDS
from .atomic import atomic_file

COMMON_KEYS = tuple(COMMON_FILE_KINDS)
#: the arrays of a whole-head asset (:class:`~shapespace.head.asset.HeadAsset`), stored as ``head_<key>``
HEAD_FILE_KINDS = {
    "neutral": "mm", "identity_modes": "f", "polygon_sizes": "i", "polygon_vertices": "i", "uvs": "f",
    "polygon_uvs": "i", "polygon_material": "i", "material_names": "U", "part_names": "U", "part_ranges": "i",
    "expression_names": "U", "expression_deltas": "f", "face_vertices": "i", "source": "U", "face_gram": "f",
}
HEAD_PREFIX = "head_"
#: largest magnitude of a model's numbers (mm, mm^2, unit directions): beyond it a fit overflows
MAX_ABS = 1e12
#: largest magnitude of a model's positions ("mm" arrays: a kilometre; a face is a few hundred mm)
MAX_MM = 1e6
#: most bytes of one text member (names, the training settings: a few kB in a real model)
MAX_TEXT_BYTES = 16 << 20
#: what a damaged file's message suggests
REBUILD = ("rebuild it ('shapespace models build --from SOURCE' for the stored ict-global / ict-local, "
           "'shapespace train' for others) or copy it again")
#: what reading a damaged archive can raise (zip structure, deflate stream, CRC, short data, npy header:
#: numpy tokenizes an old header's text)
_DAMAGED = (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, NotImplementedError, RuntimeError,
            OverflowError, tokenize.TokenError, SyntaxError)
_DTYPE_WORDS = {"f": "floats", "f+": "floats", "f>": "floats", "mm": "floats", "i": "integers", "U": "text",
                "b": "booleans"}


def save_model(model, path) -> None:
    """Write ``model`` to ``path`` atomically (a temp file, then rename)."""
    arrays = model.to_arrays()
    with atomic_file(path) as fh:
        np.savez_compressed(fh, **arrays)


class _Header:
    """A member's npy header: what loading it would give, without loading it."""

    def __init__(self, info: zipfile.ZipInfo, shape: tuple, dtype: np.dtype, offset: int):
        self.info, self.shape, self.dtype, self.offset = info, shape, dtype, offset

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def size(self) -> int:
        return math.prod(self.shape)


def read_model(path):
    """Read a model file written by :func:`save_model`.

    Store names (``"ict-local"``) are resolved by
    :func:`shapespace.load_model` (:func:`shapespace.store.catalog.load_model`),
    which then calls this reader.

    Returns the right model class (:class:`~shapespace.models.pca.PCAModel`
    or :class:`~shapespace.models.wavelet.WaveletModel`). Any problem (no
    such file, not a model file, damaged or truncated, unknown version, kind
    or units, missing key, wrong shape or dtype, numbers that are not finite,
    negative standard deviations, indices out of range) raises a
    :class:`ShapespaceError` naming the file, the field and the problem.
    Members the reader does not know are not read.

    A model from elsewhere works here too, recognised by its content, not its name: a statismo,
    Scalismo or Basel Face Model HDF5 file, or a FLAME npz
    (:func:`shapespace.io.imported_models.read_foreign`: units inferred from the size); a pickled
    model is refused in one line.
    """
    path = Path(path)
    foreign = _foreign(path)
    if foreign is not None:
        from .imported_models import read_foreign
        return read_foreign(path, fmt=foreign)
    with _archive(path) as zf:
        kind, headers = _inspect(path, zf)
        _check_memory(path, headers)
        arrays = {key: _load(path, key, h, zf) for key, h in headers.items()}
    _check_values(path, arrays, _kinds(kind))
    try:
        return model_class(kind).from_arrays(arrays)
    except ShapespaceError as exc:
        raise ShapespaceError(f"{path}: {exc}") from None
    except (KeyError, ValueError, TypeError, IndexError) as exc:
        raise ShapespaceError(f"{path}: corrupt {kind} model ({one_line(exc)})") from None


def describe_model(path, verify: bool = True) -> dict:
    """What a model file is, from its headers and small members, without loading its arrays.

    Parameters
    ----------
    path : str or Path
    verify : bool
        Also read every known member through, checking its CRC-32 (a bit
        flipped on disk), in 1 MB pieces (memory stays small).

    Returns
    -------
    dict
        ``kind`` (str), ``units`` (str), ``training`` (dict), ``head`` (bool).

    Raises
    ------
    ShapespaceError
        One line: what :func:`read_model` would say about the file's
        structure (the numbers themselves are checked only when loading).
    """
    path = Path(path)
    foreign = _foreign(path)
    if foreign is not None:              # a model from elsewhere: its facts are those of the model it becomes
        from .imported_models import read_foreign
        model = read_foreign(path, fmt=foreign)
        return {"kind": model.kind, "units": model.units_, "training": model.training_, "head": False}
    with _archive(path) as zf:
        kind, headers = _inspect(path, zf)
        small = {k: _load(path, k, headers[k], zf) for k in ("units", "training")}
        if verify:
            for key, h in headers.items():
                _read_through(path, key, h, zf)
    return {"kind": kind, "units": str(small["units"]), "training": training_settings(small["training"]),
            "head": any(k.startswith(HEAD_PREFIX) for k in headers)}


def _foreign(path: Path):
    """:func:`~shapespace.io.imported_models.foreign_format` of an existing file, else None."""
    if not path.is_file():
        return None
    from .imported_models import foreign_format
    return foreign_format(path)


def _archive(path: Path) -> zipfile.ZipFile:
    if not path.is_file():
        raise ShapespaceError(f"{path}: no such model file")
    magic = b""
    try:
        with open(path, "rb") as fh:
            magic = fh.read(4)
        zf = zipfile.ZipFile(path)
    except _DAMAGED as exc:                 # NotImplementedError too: a flipped "zip file version"
        if magic == b"PK\x03\x04":          # a zip's start without its end: truncated, or damaged
            raise ShapespaceError(f"{path}: damaged or truncated model file ({one_line(exc)}); {REBUILD}") from None
        raise ShapespaceError(f"{path}: not a shapespace model file (not an .npz archive)") from None
    return zf


def _kinds(kind: str) -> dict:
    """Every key a model file of ``kind`` may hold -> its kind of values."""
    return {**COMMON_FILE_KINDS, **file_schema(kind).kinds, **{HEAD_PREFIX + k: v for k, v in HEAD_FILE_KINDS.items()}}


def _inspect(path: Path, zf: zipfile.ZipFile):
    """The model's kind and the headers of its known members, every header checked; nothing large read."""
    members = {info.filename[:-4]: info for info in zf.infolist() if info.filename.endswith(".npy")}
    if "format_version" not in members or "kind" not in members:
        raise ShapespaceError(f"{path}: not a shapespace model file (no format_version/kind)")
    version = _scalar(path, "format_version", "i", members, zf)
    if int(version) != FORMAT_VERSION:
        raise ShapespaceError(
            f"{path}: unsupported model format version {int(version)} (this shapespace reads {FORMAT_VERSION})")
    kind = str(_scalar(path, "kind", "U", members, zf))
    if kind not in KINDS:
        raise ShapespaceError(f"{path}: unknown model kind {kind!r} (known: {', '.join(KINDS)})")
    schema = file_schema(kind)
    kinds = _kinds(kind)
    for key in COMMON_KEYS:
        if key not in members:
            raise ShapespaceError(f"{path}: missing key {key!r}")
    headers = {key: _header(path, key, kinds[key], members[key], zf) for key in kinds if key in members}
    for key in ("units", "training"):
        _check_shape(path, key, headers[key], ())
    units = str(_load(path, "units", headers["units"], zf))
    if units not in UNITS:
        raise ShapespaceError(f"{path}: units {units!r} unknown (a model is in {' or '.join(UNITS)})")
    try:
        training_settings(_load(path, "training", headers["training"], zf))
    except ShapespaceError as exc:
        raise ShapespaceError(f"{path}: {exc}") from None
    _check_common(path, headers)
    for key, shape in schema.shapes(headers).items():
        if key not in headers:
            if key in schema.optional:
                continue
            raise ShapespaceError(f"{path}: missing key {key!r} for a {kind} model")
        _check_shape(path, key, headers[key], shape)
    return kind, headers


def _scalar(path, key, kind, members, zf):
    header = _header(path, key, kind, members[key], zf)
    _check_shape(path, key, header, ())
    return _load(path, key, header, zf)


def _header(path: Path, key: str, kind: str, info: zipfile.ZipInfo, zf: zipfile.ZipFile) -> _Header:
    """The npy header of member ``key``, checked: a plain dtype of ``kind``, and as many bytes as it declares."""
    try:
        with zf.open(info) as fh:
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
            elif version == (2, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
            else:
                raise ShapespaceError(f"{path}: {key}: unsupported npy format version {version}")
            offset = fh.tell()
    except ShapespaceError:
        raise
    except _DAMAGED as exc:
        raise ShapespaceError(f"{path}: {key}: damaged member ({one_line(exc)}); {REBUILD}") from None
    if dtype.hasobject:
        raise ShapespaceError(f"{path}: {key} holds Python objects, not a shapespace model file "
                              "(pickled data are refused)")
    header = _Header(info, tuple(int(s) for s in shape), dtype, offset)
    need = offset + header.size * dtype.itemsize
    if need != info.file_size:
        raise ShapespaceError(f"{path}: {key} declares shape {header.shape} of {dtype} ({need} bytes) but holds "
                              f"{info.file_size} bytes; {REBUILD}")
    if not _dtype_fits(dtype, kind, header.size):
        raise ShapespaceError(f"{path}: {key} must be {_DTYPE_WORDS[kind]}, got {dtype}")
    if kind == "U" and need > MAX_TEXT_BYTES:
        raise ShapespaceError(f"{path}: {key} declares {need / 1e6:.0f} MB of text, more than a model's "
                              f"{MAX_TEXT_BYTES / 1e6:.0f} MB")
    return header


def _check_memory(path: Path, headers: dict) -> None:
    """Refuse, before allocating, a model whose arrays need more memory than this process can get."""
    need = sum(h.size * h.dtype.itemsize for h in headers.values())
    free = _free_memory()
    if free is not None and need > free:
        raise ShapespaceError(f"{path}: its arrays need {need / 1e9:.1f} GB, more than the {free / 1e9:.1f} GB "
                              "of memory free")


def _free_memory():
    """Bytes this process can still allocate (Linux: MemAvailable, and the address-space limit), or None."""
    free = None
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    free = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        pass
    try:
        import resource
        soft, _ = resource.getrlimit(resource.RLIMIT_AS)
        if soft != resource.RLIM_INFINITY:
            with open("/proc/self/statm", encoding="ascii") as fh:
                used = int(fh.read().split()[0]) * resource.getpagesize()
            free = max(0, soft - used) if free is None else min(free, max(0, soft - used))
    except (ImportError, OSError, ValueError, IndexError):
        pass
    return free


def _dtype_fits(dtype: np.dtype, kind: str, size: int) -> bool:
    if kind == "U":
        return dtype.kind == "U"
    if size == 0 and dtype.kind in "biuf":          # an empty list: any real dtype
        return True
    return dtype.kind in {"i": "iu", "b": "b"}.get(kind, "f")


def _load(path: Path, key: str, header: _Header, zf: zipfile.ZipFile) -> np.ndarray:
    """Member ``key`` as an array (its header already checked), its CRC checked."""
    try:
        with zf.open(header.info) as fh:
            array = np.lib.format.read_array(fh, allow_pickle=False)
            fh.read(1)                                   # at the end: zipfile checks the CRC-32
    except MemoryError:
        raise ShapespaceError(f"{path}: {key} {header.shape} needs {header.size * header.dtype.itemsize / 1e9:.1f} "
                              "GB, more memory than is free") from None
    except _DAMAGED as exc:
        raise ShapespaceError(f"{path}: {key}: damaged member ({one_line(exc)}); {REBUILD}") from None
    return array


def _read_through(path: Path, key: str, header: _Header, zf: zipfile.ZipFile) -> None:
    """Read member ``key`` to its end in 1 MB pieces: zipfile checks its CRC-32."""
    try:
        with zf.open(header.info) as fh:
            while fh.read(1 << 20):
                pass
    except _DAMAGED as exc:
        raise ShapespaceError(f"{path}: {key}: damaged member ({one_line(exc)}); {REBUILD}") from None


def _check_common(path, headers):
    """The common arrays' shapes (headers or arrays): mean (n, 3), faces (F, 3), std (d,), k landmarks."""
    _check_shape(path, "mean", headers["mean"], (None, 3))
    _check_shape(path, "faces", headers["faces"], (None, 3))
    _check_shape(path, "std", headers["std"], (None,))
    names, idx = headers["landmark_names"], headers["landmark_indices"]
    if names.shape != idx.shape or names.ndim != 1:
        raise ShapespaceError(
            f"{path}: landmark_names {names.shape} and landmark_indices {idx.shape} differ in shape")


def _check_values(path, arrays: dict, kinds: dict) -> None:
    """The numbers: floats finite and within bounds (:data:`MAX_ABS`, :data:`MAX_MM`), "f+" ones not
    negative, "f>" ones positive, the common indices in range."""
    for key, array in arrays.items():
        kind = kinds[key]
        if kind not in ("f", "f+", "f>", "mm") or array.size == 0:
            continue
        finite = np.isfinite(array)
        if not finite.all():
            raise ShapespaceError(f"{path}: {key} must be finite, holds {array.flat[int(np.argmin(finite))]}")
        top, limit = float(np.abs(array).max()), (MAX_MM if kind == "mm" else MAX_ABS)
        if top > limit:
            what = "positions in mm within a kilometre" if kind == "mm" else f"numbers within {limit:g}"
            raise ShapespaceError(f"{path}: {key} holds {top:.3g}: a model's {key} are {what}")
        low = float(array.min())
        if (kind == "f+" and low < 0) or (kind == "f>" and low <= 0):
            need = "negative" if kind == "f+" else "zero or negative"
            raise ShapespaceError(f"{path}: {key} must not be {need}, holds {low:.6g}")
    n = arrays["mean"].shape[0]
    faces, idx = arrays["faces"], arrays["landmark_indices"]
    if faces.size and (faces.min() < 0 or faces.max() >= n):
        raise ShapespaceError(f"{path}: faces index outside 0..{n - 1}")
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        raise ShapespaceError(f"{path}: landmark_indices outside 0..{n - 1}")


def _check_shape(path, key, array, shape):
    ok = array.ndim == len(shape) and all(s is None or s == a for s, a in zip(shape, array.shape))
    if not ok:
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ShapespaceError(f"{path}: {key} has shape {array.shape}, expected {want}")
