"""The fuzzed reader suite: every reader, on generated and mutated files (Hypothesis).

For every reader of the package (PLY ASCII and binary, OBJ + MTL, OFF, STL,
VTK, point lists, every landmark format, scan colours and textures, model
files and the model store):

* a *valid* file (written by the package's writers or by hand-written
  variants of the format, :mod:`fuzz_files`) reads back the arrays written;
* a *mutated* file (truncated, bytes flipped, header counts and numbers made
  huge / negative / NaN, junk lines, types and encodings swapped) either
  loads consistently (finite where the reader promises it, shapes and
  indices right, as many vertices as its header declares) or raises a
  :class:`~shapespace.errors.ShapespaceError` of one line naming the file;
  any other exception (IndexError, numpy's ValueError, MemoryError,
  UnicodeDecodeError, zlib.error ...) fails the test;
* no read takes more than a bounded amount of memory: each runs under a
  lowered soft ``RLIMIT_AS`` (the process's address space now plus
  :data:`ADDRESS_HEADROOM`) and its ``tracemalloc`` peak must stay under
  :data:`PEAK_BYTES` for these small files, so a header declaring 2**40 rows
  fails instead of allocating.

Every test has explicit, derandomized settings, so CI runs the same examples
each time in well under two minutes. ``SHAPESPACE_FUZZ_EXAMPLES=K`` runs K
times as many examples of each test (a longer local run, e.g. ``K=20``)::

    SHAPESPACE_FUZZ_EXAMPLES=20 python -m pytest -q tests/test_fuzz_readers.py \\
        --hypothesis-show-statistics
"""
from __future__ import annotations

import io
import json
import os
import resource
import tracemalloc
import zipfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import fuzz_files as ff
from shapespace.errors import ShapespaceError

#: how many times the default example counts to run (``SHAPESPACE_FUZZ_EXAMPLES``)
SCALE = max(1, int(os.environ.get("SHAPESPACE_FUZZ_EXAMPLES", "1") or 1))
#: address space a read may add to the process (the soft RLIMIT_AS while it runs)
ADDRESS_HEADROOM = 1 << 30
#: Python-heap peak (tracemalloc) allowed to one read of the small files generated here
PEAK_BYTES = 200 << 20
SLOW = [HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much,
        HealthCheck.function_scoped_fixture]


def examples(n: int) -> int:
    """A test's example count, times :data:`SCALE`."""
    return n * SCALE


# ----------------------------------------------------------------------------
# running a reader: bounded memory, only ShapespaceError lines
# ----------------------------------------------------------------------------
def _address_space() -> int:
    """This process's virtual memory size (bytes)."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmSize in /proc/self/status")


@contextmanager
def bounded_memory(peak_bytes: int = PEAK_BYTES, headroom: int = ADDRESS_HEADROOM):
    """Run a block with at most ``headroom`` more address space and a tracemalloc peak under ``peak_bytes``."""
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    cap = _address_space() + headroom
    if hard != resource.RLIM_INFINITY:
        cap = min(cap, hard)
    resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
    tracemalloc.start()
    try:
        yield
    except MemoryError:
        raise AssertionError(f"MemoryError: the read needed more than {headroom >> 20} MB") from None
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
    assert peak < peak_bytes, f"the read peaked at {peak >> 20} MB (limit {peak_bytes >> 20} MB)"


def attempt(read, path: Path, *args, peak_bytes: int = PEAK_BYTES, **kwargs):
    """``read(path, ...)`` under :func:`bounded_memory`: ``(True, result)`` or ``(False, message)``.

    Only a :class:`ShapespaceError` of one non-empty line that names the file
    counts as a refusal; any other exception propagates (and fails the test).
    """
    try:
        with bounded_memory(peak_bytes):
            return True, read(path, *args, **kwargs)
    except ShapespaceError as exc:
        message = str(exc)
        assert message.strip() and "\n" not in message and "\r" not in message, repr(message)
        assert path.name in message, f"the message does not name the file {path.name}: {message!r}"
        return False, message


def write_case(folder: Path, case: ff.Case, data: bytes | None = None, companions=None) -> Path:
    """Write a case's main file (``data`` instead of its bytes when given) and its companions."""
    for stale in folder.iterdir():
        stale.unlink()
    for name, blob in (case.companions if companions is None else companions).items():
        (folder / name).write_bytes(blob)
    path = folder / case.name
    path.write_bytes(case.data if data is None else data)
    return path


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """A scratch folder by name, made once (the examples of a test overwrite its files)."""
    made = {}

    def folder(name: str) -> Path:
        if name not in made:
            made[name] = tmp_path_factory.mktemp(name)
        return made[name]
    return folder


def canonical(faces: np.ndarray) -> list:
    """Triangles as a sorted list, each rotated to start at its smallest index (orientation kept)."""
    out = []
    for t in np.asarray(faces, dtype=np.int64).reshape(-1, 3).tolist():
        out.append(min(tuple(t[k:] + t[:k]) for k in range(3)))
    return sorted(out)


# ----------------------------------------------------------------------------
# what a loaded result must be
# ----------------------------------------------------------------------------
def check_mesh(v, f, finite: bool = False, empty: bool = False) -> None:
    """A reader's (vertices, faces): float64 (n, 3) (n > 0 unless ``empty``), int64 (F, 3) indices in range."""
    assert isinstance(v, np.ndarray) and v.dtype == np.float64 and v.ndim == 2 and v.shape[1] == 3, v
    assert empty or len(v) > 0
    assert isinstance(f, np.ndarray) and f.dtype == np.int64 and f.ndim == 2 and f.shape[1] == 3, f
    if f.size:
        assert f.min() >= 0 and f.max() < len(v)
    if finite:
        assert np.isfinite(v).all()


def declared_vertices(name: str, data: bytes) -> int | None:
    """The vertex count a mutated file's header declares, when it can be told simply."""
    import re
    text = data[:4096].decode("latin-1")
    suffix = Path(name).suffix
    if suffix == ".ply":
        m = re.search(r"^element vertex (\d+)\s*$", text, re.M)
        if m and text.count("element vertex") == 1 and "end_header" in text:
            return int(m.group(1))
    elif suffix == ".vtk":
        m = re.findall(r"^POINTS (\d+) ", text, re.M)
        return int(m[0]) if len(m) == 1 else None
    return None


def check_scan(scan) -> None:
    """A :class:`~shapespace.io.scans.Scan`: finite mm points, faces in range."""
    assert scan.points.dtype == np.float64 and scan.points.ndim == 2 and scan.points.shape[1] == 3
    assert len(scan.points) > 0 and np.isfinite(scan.points).all()
    if scan.faces is not None:
        assert scan.faces.min() >= 0 and scan.faces.max() < len(scan.points)
    assert scan.units in ("mm", "cm", "m")


# ----------------------------------------------------------------------------
# meshes, scans and point lists
# ----------------------------------------------------------------------------
MESHES = {
    "ply-hand": ff.ply_cases(),
    "ply-writer": ff.ply_writer_cases(),
    "obj-hand": ff.obj_cases(),
    "obj-writer": ff.obj_writer_cases(),
    "off": ff.off_cases(),
    "stl": ff.stl_cases(),
    "vtk": ff.vtk_cases(),
    "points": ff.point_list_cases(),
}
#: text writers round to 9 significant digits (OFF) or 8 decimals (trimesh's OBJ)
TOLERANCE = {"obj-writer": 1e-7, "off": 1e-6}


def read_any(path: Path):
    """The registered scan reader of ``path``'s suffix, its arrays checked (:func:`checked_mesh`)."""
    from shapespace.io import formats
    from shapespace.io.mesh_arrays import checked_mesh
    fmt = formats.find(path, "read-scan")
    return checked_mesh(path, *fmt.read(path))


@pytest.mark.parametrize("kind", list(MESHES))
@settings(max_examples=examples(25), deadline=None, derandomize=True, database=None, suppress_health_check=SLOW)
@given(data=st.data())
def test_mesh_round_trip(kind, work, data):
    """A valid file of every mesh / cloud variant reads back the vertices and triangles written."""
    from shapespace.io.meshes import read_mesh
    from shapespace.io.scans import read_scan
    case = data.draw(MESHES[kind], label="case")
    path = write_case(work(f"rt-{kind}"), case)
    ok, got = attempt(read_any, path)
    assert ok, got
    v, f = got
    check_mesh(v, f)
    tol = TOLERANCE.get(kind, 0.0)
    assert v.shape == case.vertices.shape
    assert np.allclose(v, case.vertices, rtol=tol, atol=tol) if tol else np.array_equal(v, case.vertices)
    if case.ordered_faces:
        assert np.array_equal(f, case.faces)
    else:
        assert canonical(f) == canonical(case.faces)
    if kind != "points":
        ok, got = attempt(read_mesh, path)
        assert ok, got
        assert np.array_equal(got[0], v) and np.array_equal(got[1], f)
    diag = np.linalg.norm(np.ptp(v, axis=0))
    if 80 <= diag <= 1500:           # a plausible face scan in mm: read_scan keeps it as it is
        ok, scan = attempt(read_scan, path, units="mm")
        assert ok, scan
        check_scan(scan)
        if path.suffix != ".stl":
            assert np.array_equal(scan.points, v)


@pytest.mark.parametrize("kind", list(MESHES))
@settings(max_examples=examples(80), deadline=None, derandomize=True, database=None, suppress_health_check=SLOW)
@given(data=st.data(), mutations=ff.MUTATIONS)
def test_mesh_mutated(kind, work, data, mutations):
    """A mutated file loads consistently (as many vertices as its header declares) or is refused in
    one line, within bounded memory, by the format's reader, read_mesh and read_scan."""
    from shapespace.io.meshes import read_mesh
    from shapespace.io.scans import read_scan
    case = data.draw(MESHES[kind], label="case")
    blob = ff.mutate(case.data, mutations)
    path = write_case(work(f"mut-{kind}"), case, blob)
    ok, got = attempt(read_any, path)
    if ok:
        check_mesh(*got, empty=True)
        declared = declared_vertices(path.name, blob)
        if declared is not None:
            assert len(got[0]) == declared, f"{len(got[0])} vertices read, the header declares {declared}"
    if kind != "points":
        ok2, got2 = attempt(read_mesh, path)
        assert ok2 == (ok and len(got[0]) > 0)
        if ok2:
            check_mesh(*got2)
            assert np.array_equal(got2[0], got[0], equal_nan=True) and np.array_equal(got2[1], got[1])
    for units in (None, "mm"):
        ok, scan = attempt(read_scan, path, units=units)
        if ok:
            check_scan(scan)


#: counts a header declares in :func:`test_declared_huge_sizes`
HUGE = [10 ** 12, 2 ** 31 - 1, 2 ** 32 + 3, 2 ** 40, 2 ** 62, 9223372036854775807, 123456789]


@pytest.mark.parametrize("kind,pattern", [
    ("ply-hand", rb"element vertex \d+"), ("ply-hand", rb"element face \d+"),
    ("ply-writer", rb"element vertex \d+"), ("ply-writer", rb"element face \d+"),
    ("off", rb"\n\d+ \d+ 0"), ("vtk", rb"POINTS \d+"), ("vtk", rb"(POLYGONS|TRIANGLE_STRIPS) \d+ \d+"),
    ("stl", None), ("points", None)],
    ids=["ply-vertices", "ply-faces", "ply-writer-vertices", "ply-writer-faces", "off", "vtk-points", "vtk-cells",
         "stl", "points"])
@settings(max_examples=examples(12), deadline=None, derandomize=True, database=None, suppress_health_check=SLOW)
@given(data=st.data(), count=st.sampled_from(HUGE), second=st.sampled_from(HUGE))
def test_declared_huge_sizes(kind, pattern, work, data, count, second):
    """A header declaring 10**12 (or 2**62) rows is refused in one line, allocating nothing of that size."""
    import re
    from shapespace.io.meshes import read_mesh
    case = data.draw(MESHES[kind], label="case")
    blob = case.data
    if kind == "stl":
        if blob.startswith(b"solid"):
            return
        blob = blob[:80] + (count % 2 ** 32).to_bytes(4, "little") + blob[84:]
    elif kind == "points":
        blob = f"{count}\n".encode() + blob
    else:
        m = re.search(pattern, blob)
        if m is None:
            return
        words = m.group(0).split()
        if words[0] == b"element":
            words[2] = str(count).encode()
        else:
            words[-2 if kind == "off" else 1] = str(count).encode()
            if len(words) == 3:
                words[-1 if kind != "off" else 1] = str(second).encode()
        blob = blob[:m.start()] + (b"\n" if kind == "off" else b"") + b" ".join(words) + blob[m.end():]
    path = write_case(work(f"huge-{kind}"), case, blob)
    ok, got = attempt(read_any, path)
    if ok:
        check_mesh(*got, empty=True)
        declared = declared_vertices(path.name, blob)
        assert declared is None or len(got[0]) == declared
    if kind != "points":
        attempt(read_mesh, path)


# ----------------------------------------------------------------------------
# PLY per-vertex properties
# ----------------------------------------------------------------------------
@settings(max_examples=examples(40), deadline=None, derandomize=True, database=None, suppress_health_check=SLOW)
@given(case=ff.ply_writer_cases(), mutations=st.one_of(st.just([]), ff.MUTATIONS))
def test_ply_vertex_data(work, case, mutations):
    """read_ply_vertex_data: the properties written (valid) or one line (mutated)."""
    from shapespace.io.ply import read_ply_vertex_data
    path = write_case(work("plydata"), case, ff.mutate(case.data, mutations))
    ok, props = attempt(read_ply_vertex_data, path)
    if not mutations:
        assert ok, props
        for k, axis in enumerate("xyz"):
            assert np.array_equal(props[axis], case.vertices[:, k])
        if case.extra["quality"] is not None:
            assert np.array_equal(props["quality"], case.extra["quality"])
        if case.extra["colors"] is not None:
            assert np.array_equal(props["red"], case.extra["colors"][:, 0])
    elif ok:
        assert isinstance(props, dict) and props
        assert len({len(np.asarray(a)) for a in props.values()}) == 1


# ----------------------------------------------------------------------------
# landmarks
# ----------------------------------------------------------------------------
LANDMARKS = {"written": ff.landmark_cases(), "hand": ff.landmark_hand_cases(), "ljson": ff.ljson_cases()}


def check_landmarks(names, points) -> None:
    """``read_landmarks``'s result: None or k unique non-empty names, (k, 3) finite float64 points."""
    assert isinstance(points, np.ndarray) and points.dtype == np.float64 and points.ndim == 2
    assert points.shape[1] == 3 and len(points) > 0 and np.isfinite(points).all()
    if names is not None:
        assert len(names) == len(points) and len(set(names)) == len(names)
        assert all(isinstance(n, str) and n for n in names)


@pytest.mark.parametrize("kind", list(LANDMARKS))
@settings(max_examples=examples(100), deadline=None, derandomize=True, database=None, suppress_health_check=SLOW)
@given(data=st.data(), mutations=st.one_of(st.just([]), ff.MUTATIONS, ff.MUTATIONS))
def test_landmarks(kind, work, data, mutations):
    """Every landmark format: the names and points written come back; mutated files load or give one line."""
    from shapespace.io.landmarks import read_landmarks
    case = data.draw(LANDMARKS[kind], label="case")
    path = write_case(work(f"lmk-{kind}"), case, ff.mutate(case.data, mutations))
    ok, got = attempt(read_landmarks, path)
    if not mutations:
        assert ok, got
        names, pts = got
        assert np.array_equal(pts, case.vertices)
        assert names == case.extra["names"]
    if ok:
        check_landmarks(*got)


# ----------------------------------------------------------------------------
# scan colours and textures
# ----------------------------------------------------------------------------
def check_colours(src) -> None:
    """A :class:`~shapespace.io.scan_colours.ColourSource`: shapes consistent, colours in 0..1."""
    v = np.asarray(src.vertices)
    assert v.ndim == 2 and v.shape[1] == 3 and len(v) > 0
    if src.faces is not None:
        f = np.asarray(src.faces)
        assert f.ndim == 2 and f.shape[1] == 3 and (f.size == 0 or (f.min() >= 0 and f.max() < len(v)))
    if src.vertex_colours is not None:
        c = np.asarray(src.vertex_colours, dtype=np.float64)
        assert c.shape == (len(v), 3) and np.isfinite(c).all() and c.min() >= 0 and c.max() <= 1
    if src.image is not None:
        img = np.asarray(src.image)
        assert img.ndim == 3 and img.shape[2] == 3 and img.shape[0] > 0 and img.shape[1] > 0
        if img.dtype != np.uint8:
            assert np.isfinite(img).all() and img.min() >= 0 and img.max() <= 1
        uv = np.asarray(src.corner_uvs)
        assert src.faces is not None and uv.shape == (len(src.faces), 3, 2)


def _image01(img) -> np.ndarray:
    img = np.asarray(img)
    return img / 255.0 if img.dtype == np.uint8 else img


@st.composite
def _textured(draw):
    """A textured OBJ whose faces use every vertex (trimesh drops unused vertices of a textured OBJ)."""
    case = draw(ff.textured_obj_cases())
    n = len(case.vertices)
    cover = [[i % n, (i + 1) % n, (i + 2) % n] for i in range(0, n, 3)]
    faces = np.concatenate([case.faces, np.array(cover, np.int64)])
    lines = case.data.decode().splitlines() + ["f " + " ".join(f"{i + 1}/{i + 1}" for i in t) for t in cover]
    return ff.Case(case.name, ("\n".join(lines) + "\n").encode(), case.companions, case.vertices, faces,
                   case.extra)


COLOURED = st.one_of(_textured(), ff.textured_glb_cases(), ff.ply_writer_cases())


@settings(max_examples=examples(15), deadline=None, derandomize=True, database=None, suppress_health_check=SLOW)
@given(case=COLOURED)
def test_textures_round_trip(work, case):
    """An OBJ + MTL + PNG or a GLB gives its texture and per-corner UVs; a PLY with colours its vertex colours."""
    from shapespace.io.scan_colours import read_scan_colours
    path = write_case(work("tex-rt"), case)
    ok, src = attempt(read_scan_colours, path)
    assert ok, src
    if path.suffix == ".ply" and case.extra["colors"] is None:
        assert src is None
        return
    assert src is not None
    check_colours(src)
    assert np.array_equal(np.asarray(src.vertices), case.vertices.astype(np.float64))
    if path.suffix in (".obj", ".glb"):
        assert src.kind == "texture"
        assert np.allclose(_image01(src.image), ff.TEXTURE / 255.0)
        assert np.allclose(src.corner_uvs, case.extra["uv"][src.faces], atol=1e-7)
        assert canonical(src.faces) == canonical(case.faces)
    else:
        assert np.allclose(src.vertex_colours, case.extra["colors"][:, :3] / 255.0)


@settings(max_examples=examples(60), deadline=None, derandomize=True, database=None, suppress_health_check=SLOW)
@given(case=COLOURED, which=st.sampled_from(["scan.obj", "scan.mtl", "scan.png", "scan.png"]),
       mutations=ff.MUTATIONS)
def test_textures_mutated(work, case, which, mutations):
    """A mutated OBJ, MTL, PNG or GLB (or a PLY's colours): colours read consistently, or one line."""
    from shapespace.io.scan_colours import read_scan_colours
    files = {case.name: case.data, **case.companions}
    which = which if which in files else case.name
    files[which] = ff.mutate(files[which], mutations)
    path = write_case(work("tex-mut"), case, files.pop(case.name), files)
    ok, src = attempt(read_scan_colours, path)
    if ok and src is not None:
        check_colours(src)


@settings(max_examples=examples(3), deadline=None, derandomize=True, database=None, suppress_health_check=SLOW)
@given(case=_textured(), size=st.sampled_from([(12000, 12000, None), (30000, 200, None), (20000, 20000, 10)]))
def test_texture_declared_huge(work, case, size):
    """A small PNG of 12000 x 12000 pixels (or a 20000 x 20000 one, which Pillow calls a bomb) is read
    within bounded memory, in uint8 at most (an RGB float64 copy of the first would take 3.4 GB)."""
    from shapespace.io.scan_colours import read_scan_colours
    files = dict(case.companions, **{"scan.png": ff.png_declaring(*size)})
    path = write_case(work("tex-huge"), case, None, files)
    ok, src = attempt(read_scan_colours, path, peak_bytes=1 << 30)
    if ok and src is not None:
        check_colours(src)


# ----------------------------------------------------------------------------
# model files and the store
# ----------------------------------------------------------------------------
@st.composite
def pca_models(draw):
    """A tiny PCA model (3 to 6 aligned random shapes of 4 to 30 vertices, named landmarks)."""
    from shapespace.models.pca import PCAModel
    n = draw(st.integers(4, 30))
    t = draw(st.integers(3, 6))
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 16)))
    shapes = rng.normal(scale=draw(st.sampled_from([1.0, 50.0])), size=(t, n, 3))
    faces = rng.integers(0, n, size=(draw(st.integers(0, 20)), 3))
    lmk = {f"p{i}": int(i) for i in draw(st.lists(st.integers(0, n - 1), unique=True, max_size=6))}
    return PCAModel.from_aligned(shapes, faces, lmk, n_components=draw(st.integers(1, t - 1)))


@pytest.fixture(scope="module")
def wavelet_model():
    """A small trained wavelet model (6 synthetic faces, 2 levels: about half a second)."""
    from shapespace.data.synthetic import training_set
    from shapespace.models.wavelet import WaveletModel
    return WaveletModel(levels=2).fit(training_set(6))


def same_arrays(a: dict, b: dict) -> bool:
    return set(a) == set(b) and all(np.array_equal(a[k], b[k]) for k in a)


def check_model(model) -> None:
    """A model that loaded: finite mean, finite non-negative std, landmarks in range, a finite mean shape."""
    n = model.n_vertices
    assert model.mean_.shape == (n, 3) and np.isfinite(model.mean_).all()
    assert np.isfinite(model.std_).all() and (model.std_ >= 0).all(), "std must be finite and >= 0"
    assert all(isinstance(i, int) and 0 <= i < n for i in model.landmarks_.values())
    assert model.units_ in ("mm", "cm", "m")
    assert isinstance(model.training_, dict)
    shape = model.reconstruct()
    assert shape.shape[-1] == 3 and np.isfinite(shape).all()


@settings(max_examples=examples(20), deadline=None, derandomize=True, database=None, suppress_health_check=SLOW)
@given(model=pca_models())
def test_model_round_trip(work, model):
    """save_model then read_model: the same arrays (tiny generated PCA models)."""
    from shapespace.io.modelfile import read_model, save_model
    path = work("model-rt") / "model.npz"
    save_model(model, path)
    ok, back = attempt(read_model, path)
    assert ok, back
    check_model(back)
    assert same_arrays(back.to_arrays(), model.to_arrays())


def test_wavelet_round_trip(wavelet_model, work):
    """The trained wavelet model's file reads back the same arrays (within bounded memory)."""
    from shapespace.io.modelfile import read_model, save_model
    path = work("wav-rt") / "wavelet.npz"
    save_model(wavelet_model, path)
    ok, back = attempt(read_model, path)
    assert ok, back
    check_model(back)
    assert same_arrays(back.to_arrays(), wavelet_model.to_arrays())


def _npy(array: np.ndarray) -> bytes:
    out = io.BytesIO()
    np.save(out, array, allow_pickle=False)
    return out.getvalue()


def npy_declaring(shape, dtype="<f8", data=b"\x00" * 64) -> bytes:
    """An .npy member whose header declares ``shape`` but whose data is a few bytes."""
    header = repr({"descr": dtype, "fortran_order": False, "shape": tuple(shape)}).encode("latin-1")
    header += b" " * ((64 - (10 + len(header) + 1) % 64) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header + data


def _pickled_npy() -> bytes:
    out = io.BytesIO()
    np.save(out, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    return out.getvalue()


#: how one member of a model file is replaced
MEMBER_EDITS = st.one_of(
    st.tuples(st.just("drop")),
    st.tuples(st.just("nan"), st.sampled_from([np.nan, np.inf, -np.inf, 1e308, -1.0, 0.5])),
    st.tuples(st.just("dtype"), st.sampled_from(["complex128", "float32", "int64", "bool", "U5", "int8"])),
    st.tuples(st.just("shape"), st.sampled_from(["scalar", "flat", "extra-dim", "empty", "one-more"])),
    st.tuples(st.just("declared"), st.sampled_from([(2 ** 40, 3), (10 ** 9,), (3, 2 ** 35), (-1, 3), (0, 3)])),
    st.tuples(st.just("pickle")),
    st.tuples(st.just("text"), st.sampled_from(["[1, 2]", "{", "null", "\"x\"", "{\"source\": [1]}", "furlong",
                                                "NaN", "3", ""])),
)


def edit_member(value: np.ndarray, edit) -> bytes | None:
    """The .npy bytes of ``value`` edited by ``edit`` (a :data:`MEMBER_EDITS` draw), None to drop it."""
    op = edit[0]
    v = np.asarray(value)
    if op == "drop":
        return None
    if op == "nan":
        out = np.array(v, copy=True)
        if out.dtype.kind in "iu" and out.size:
            out = out.astype(np.float64)
        if out.dtype.kind in "fc" and out.size:
            out.flat[0] = edit[1]
        return _npy(out)
    if op == "dtype":
        try:
            return _npy(v.astype(edit[1]))
        except (ValueError, TypeError, OverflowError):
            return _npy(np.zeros(3, dtype=edit[1]))
    if op == "shape":
        new = {"scalar": lambda: v.ravel()[:1].reshape(()) if v.size else np.zeros(()),
               "flat": lambda: v.ravel(), "extra-dim": lambda: v[None],
               "empty": lambda: v[:0] if v.ndim else np.zeros(0, v.dtype),
               "one-more": lambda: np.concatenate([v, v[:1]]) if v.ndim and len(v) else v.reshape(1)}[edit[1]]()
        return _npy(new)
    if op == "declared":
        return npy_declaring(edit[1], v.dtype.str if v.dtype.kind in "fiu" else "<f8")
    if op == "pickle":
        return _pickled_npy()
    return _npy(np.array(edit[1]))


def model_members(data: bytes) -> dict:
    """The raw .npy bytes of each member of a model file's bytes."""
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        return {n[:-4]: z.read(n) for n in z.namelist()}


def write_members(path: Path, members: dict, compress: bool) -> None:
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED) as z:
        for k, blob in members.items():
            z.writestr(k + ".npy", blob)


def edited_members(source: bytes, edits) -> dict:
    """A model file's members with ``edits`` ((member or 'extra', edit) pairs) applied."""
    original = model_members(source)
    members = dict(original)
    for key, edit in edits:
        value = np.load(io.BytesIO(original[key]), allow_pickle=False) if key in original else np.zeros((2, 3))
        blob = edit_member(value, edit)
        if blob is None:
            members.pop(key, None)
        else:
            members[key] = blob
    return members


@pytest.fixture(scope="module")
def model_sources(wavelet_model, tmp_path_factory):
    """Model files (bytes) to mutate: a tiny PCA and the small wavelet model; and their member names."""
    from shapespace.io.modelfile import save_model
    from shapespace.models.pca import PCAModel
    rng = np.random.default_rng(1)
    pca = PCAModel.from_aligned(rng.normal(size=(5, 12, 3)), rng.integers(0, 12, (8, 3)), {"a": 0, "b": 5},
                                n_components=3)
    folder = tmp_path_factory.mktemp("model-src")
    out = {}
    for kind, model in (("pca", pca), ("wavelet", wavelet_model)):
        save_model(model, folder / f"{kind}.npz")
        out[kind] = (folder / f"{kind}.npz").read_bytes()
    return out


#: member names of the two source models (for the strategies; checked against the files in the tests)
PCA_KEYS = ["all_variance", "components", "faces", "format_version", "kind", "landmark_indices",
            "landmark_names", "mean", "std", "training", "units"]
WAVELET_KEYS = PCA_KEYS[2:] + ["base", "coef_mean", "gi_G_data", "gi_G_indices", "gi_G_indptr", "gi_G_shape",
                               "gi_R_data", "gi_R_indices", "gi_R_indptr", "gi_R_shape", "gi_base",
                               "gi_hole_mask", "gi_levels", "gi_uv", "global_all_variance", "global_components",
                               "global_std", "levels", "rotations", "template_faces",
                               "template_landmark_indices", "template_landmark_names", "template_mean"]
MEMBER_KEYS = {"pca": PCA_KEYS, "wavelet": WAVELET_KEYS}


@pytest.mark.parametrize("kind", ["pca", "wavelet"])
@settings(max_examples=examples(50), deadline=None, derandomize=True, database=None, suppress_health_check=SLOW)
@given(data=st.data(), compress=st.booleans())
def test_model_members_mutated(kind, model_sources, work, data, compress):
    """A model file with one or two members dropped, made NaN / negative / complex, reshaped, declared
    huge, pickled, or an extra member: it loads as a consistent model or gives one line, in bounded memory."""
    from shapespace.io.modelfile import read_model
    assert set(model_members(model_sources[kind])) == set(MEMBER_KEYS[kind])
    key = st.sampled_from(MEMBER_KEYS[kind] + ["extra"])
    edits = data.draw(st.lists(st.tuples(key, MEMBER_EDITS), min_size=1, max_size=2), label="edits")
    path = work(f"model-mem-{kind}") / "model.npz"
    write_members(path, edited_members(model_sources[kind], edits), compress)
    ok, model = attempt(read_model, path)
    if ok:
        check_model(model)


@pytest.mark.parametrize("kind", ["pca", "wavelet"])
@settings(max_examples=examples(30), deadline=None, derandomize=True, database=None, suppress_health_check=SLOW)
@given(mutations=st.lists(st.one_of(st.tuples(st.just("truncate"), ff._AT),
                                    st.tuples(st.just("flip"), ff._AT, st.integers(1, 255))),
                          min_size=1, max_size=3))
def test_model_bytes_mutated(kind, model_sources, work, mutations):
    """A model file truncated or with flipped bytes (in the zip structure or the compressed data)."""
    from shapespace.io.modelfile import read_model
    path = work(f"model-bytes-{kind}") / "model.npz"
    path.write_bytes(ff.mutate(model_sources[kind], mutations))
    ok, model = attempt(read_model, path)
    if ok:
        check_model(model)


@pytest.fixture(scope="module")
def store_home(model_sources, tmp_path_factory):
    """A model store holding ``good.npz`` (the tiny PCA model)."""
    home = tmp_path_factory.mktemp("store")
    (home / "models").mkdir()
    (home / "models" / "good.npz").write_bytes(model_sources["pca"])
    return home


@settings(max_examples=examples(40), deadline=None, derandomize=True, database=None, suppress_health_check=SLOW)
@given(edit=st.one_of(st.tuples(st.sampled_from(PCA_KEYS + ["extra"]), MEMBER_EDITS),
                      st.tuples(st.just("bytes"), ff.MUTATIONS)))
def test_store_with_bad_files(model_sources, store_home, monkeypatch, edit):
    """A store with one mutated model beside a good one: ``list_models`` lists both, the good one loads
    by name, the bad one loads consistently or gives one line (by name and by path)."""
    from shapespace.store import catalog
    monkeypatch.setenv("SHAPESPACE_HOME", str(store_home))
    bad = store_home / "models" / "bad.npz"
    if edit[0] == "bytes":
        bad.write_bytes(ff.mutate(model_sources["pca"], edit[1]))
    else:
        write_members(bad, edited_members(model_sources["pca"], [edit]), compress=True)
    with bounded_memory():
        listed = {m.name: m for m in catalog.list_models()}
    assert set(listed) == {"good", "bad"}
    assert listed["good"].kind == "pca"
    for spec in (bad, "bad"):
        ok, model = attempt(lambda p, spec=spec: catalog.load_model(spec), bad)
        if ok:
            check_model(model)
    good = catalog.load_model("good")
    assert same_arrays(good.to_arrays(), catalog.load_model(store_home / "models" / "good.npz").to_arrays())


# ----------------------------------------------------------------------------
# the bugs this suite found, each pinned by a plain example
# ----------------------------------------------------------------------------
def test_obj_point_cloud_written_reads_back(tmp_path):
    """write_obj of a point cloud wrote trimesh's empty ``f`` line, which read_obj then refused."""
    from shapespace.io.meshes import read_mesh, write_mesh
    v = np.array([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]])
    write_mesh(tmp_path / "cloud.obj", v)
    back, faces = read_mesh(tmp_path / "cloud.obj")
    assert np.allclose(back, v) and faces.shape == (0, 3)


@pytest.mark.parametrize("order", ["<", ">"])
def test_binary_ply_with_triangles_and_quads(tmp_path, order):
    """A binary PLY mixing triangles and quads (Blender writes these) was refused: trimesh reads binary
    lists of one length only ("PLY is unexpected length")."""
    from shapespace.io.meshes import read_mesh
    fmt = "binary_little_endian" if order == "<" else "binary_big_endian"
    header = (f"ply\nformat {fmt} 1.0\nelement vertex 5\nproperty float x\nproperty float y\nproperty float z\n"
              "element face 2\nproperty uchar flags\nproperty list uchar int vertex_indices\n"
              "property float quality\nend_header\n").encode()
    v = np.arange(15, dtype=np.float32).reshape(5, 3)
    body = v.astype(order + "f4").tobytes()
    for poly in ([0, 1, 2], [1, 2, 3, 4]):
        body += bytes([9, len(poly)]) + np.array(poly, order + "i4").tobytes() + np.array([0.5], order + "f4").tobytes()
    (tmp_path / "mixed.ply").write_bytes(header + body)
    back, faces = read_mesh(tmp_path / "mixed.ply")
    assert np.array_equal(back, v)
    assert faces.tolist() == [[0, 1, 2], [1, 2, 3], [1, 3, 4]]


@pytest.mark.parametrize("cells,values", [("2147483647 16", "3 0 1 2 5 0 1 2 3 4 5 0 1 2 3 4"),
                                          ("3 0", ""), ("2 4", "2 0 1 -1")])
def test_vtk_cell_counts_checked(tmp_path, cells, values):
    """VTK legacy cells: 2**31-1 cells announced for 16 values allocated 16 GB (MemoryError), an empty
    cell list gave an IndexError, a negative point count numpy's ValueError; now one line each."""
    from shapespace.io.meshes import read_mesh
    path = tmp_path / "cells.vtk"
    path.write_text("# vtk DataFile Version 3.0\nx\nASCII\nDATASET POLYDATA\nPOINTS 3 float\n0 0 0 1 0 0 0 1 0\n"
                    f"TRIANGLE_STRIPS {cells}\n{values}\n")
    with bounded_memory(), pytest.raises(ShapespaceError, match=r"cells\.vtk: TRIANGLE_STRIPS: ") as err:
        read_mesh(path)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("name", ["a\x85b", "a\u2028b", "a\x0cb", "a\xa0b", "a\u2003b"])
def test_text_landmark_names_that_read_back_only(tmp_path, name):
    """write_landmarks wrote names holding a line separator (NEL, U+2028, form feed) or a non-ASCII blank
    to .csv / .txt, which read_landmarks then split into other lines or fields; now refused."""
    from shapespace.io.landmarks import read_landmarks, write_landmarks
    pts = np.eye(3)
    for suffix in (".csv", ".txt"):
        path = tmp_path / f"marks{suffix}"
        try:
            write_landmarks(path, [name, "b", "c"], pts)
        except ShapespaceError as exc:
            assert "cannot be written" in str(exc) and not path.exists()
            continue
        names, back = read_landmarks(path)      # what the writer accepts reads back
        assert names == [name, "b", "c"] and np.array_equal(back, pts)


def test_model_file_with_a_flipped_zip_version(tmp_path):
    """A bit flip in a model file's central directory ("version needed to extract") made zipfile raise
    NotImplementedError ("zip file version 10.9"), a traceback; now the damaged-file line."""
    from shapespace.io.modelfile import read_model, save_model
    from shapespace.models.pca import PCAModel
    rng = np.random.default_rng(1)
    model = PCAModel.from_aligned(rng.normal(size=(5, 12, 3)), rng.integers(0, 12, (8, 3)), {"a": 0, "b": 5},
                                  n_components=3)
    save_model(model, tmp_path / "m.npz")
    data = bytearray((tmp_path / "m.npz").read_bytes())
    at = data.rfind(b"PK\x01\x02")                  # the last central directory entry
    assert at > 0
    data[at + 6] ^= 64                              # its "version needed to extract": 4.5 -> 10.9
    (tmp_path / "bad.npz").write_bytes(bytes(data))
    with pytest.raises(ShapespaceError, match=r"bad\.npz: damaged or truncated model file") as err:
        read_model(tmp_path / "bad.npz")
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("name,text,match", [
    ("big.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9223372036854775808\n",
     r"big\.obj line 4: face index 9223372036854775808 out of range"),
    ("big.vtk", "# vtk DataFile Version 3.0\nx\nASCII\nDATASET POLYDATA\nPOINTS 3 float\n0 0 0 1 0 0 0 1 0\n"
                "POLYGONS 1 4\n3 0 1 9223372036854775808\n", r"big\.vtk line 8: POLYGONS: an integer beyond"),
    ("short.ply", "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
                  "property float z\nend_header\n0.0 0.0\n0.0 0.0 0.0\n", r"short\.ply: cannot read PLY file"),
])
def test_numbers_out_of_range_or_missing(tmp_path, name, text, match):
    """An index beyond 64 bits (OBJ, VTK: OverflowError) and an ASCII PLY row short of a number (an
    object array of ragged rows: numpy's ValueError in checked_mesh) were tracebacks; now one line."""
    from shapespace.io.meshes import read_mesh
    (tmp_path / name).write_text(text)
    with pytest.raises(ShapespaceError, match=match) as err:
        read_mesh(tmp_path / name)
    assert "\n" not in str(err.value)


def test_colours_of_a_truncated_obj(tmp_path):
    """An OBJ cut inside its first ``v`` line: trimesh gave (1, 1) vertices and the colour reader's
    reshape raised numpy's ValueError; now one line."""
    from shapespace.io.scan_colours import read_scan_colours
    (tmp_path / "scan.obj").write_text("mtllib scan.mtl\nv 0.0")
    (tmp_path / "scan.mtl").write_text("newmtl skin\nKd 1 1 1\nmap_Kd scan.png\n")
    (tmp_path / "scan.png").write_bytes(ff.png_bytes(ff.TEXTURE))
    with pytest.raises(ShapespaceError, match=r"scan\.obj: cannot read its colours") as err:
        read_scan_colours(tmp_path / "scan.obj")
    assert "\n" not in str(err.value)


def test_colours_of_a_glb_with_3d_uvs(tmp_path):
    """A GLB whose TEXCOORD_0 names a VEC3 accessor (here the positions'): trimesh gave (n, 3) UVs and
    the colour reader's reshape raised numpy's ValueError; now one line."""
    import trimesh
    from PIL import Image
    from shapespace.io.scan_colours import read_scan_colours
    v = np.array([[0.0, 0, 0], [100, 0, 0], [0, 100, 0]])
    visual = trimesh.visual.TextureVisuals(uv=np.array([[0.0, 0], [1, 0], [0, 1]]), image=Image.fromarray(ff.TEXTURE))
    glb = trimesh.Trimesh(v, [[0, 1, 2]], visual=visual, process=False).export(file_type="glb")
    doc = json.loads(glb[20:20 + int.from_bytes(glb[12:16], "little")])
    attributes = doc["meshes"][0]["primitives"][0]["attributes"]
    old = f'"TEXCOORD_0":{attributes["TEXCOORD_0"]}'.encode()
    assert glb.count(old) == 1 and len(str(attributes["POSITION"])) == len(str(attributes["TEXCOORD_0"]))
    (tmp_path / "scan.glb").write_bytes(glb.replace(old, f'"TEXCOORD_0":{attributes["POSITION"]}'.encode()))
    with pytest.raises(ShapespaceError, match=r"scan\.glb: cannot read its colours") as err:
        read_scan_colours(tmp_path / "scan.glb")
    assert "\n" not in str(err.value)
