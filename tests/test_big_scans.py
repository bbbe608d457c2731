"""Big scans: the reduction of dense scans (accuracy kept, distances exact), large files read lean.

The dense scans are made here from ``../shared/data`` (DemoFace, sampled densely with 0.1 mm noise,
or subdivided) in the test's temporary folder.
"""
import json
import tracemalloc

import numpy as np
import pytest
from scipy.spatial import cKDTree

from conftest import shared_data
from shapespace.cli import main
from shapespace.evaluate.errors import TriangleDistance
from shapespace.fitting.reduction import reduce_scan, reduction_spacing
from shapespace.io.meshes import read_mesh
from shapespace.io.obj import _read_obj_arrays, _read_obj_lines
from shapespace.io.scans import Scan, read_scan
from shapespace.geometry.surface import sample_triangles

DEMO_LANDMARKS = "right_eye_inner,left_eye_inner,nose_tip,mouth_right,mouth_left"


def write_cloud_ply(path, points):
    """A binary little-endian PLY point cloud (float32 x, y, z), as scanners write them."""
    v = np.asarray(points, dtype="<f4")
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\n"
            "property float x\nproperty float y\nproperty float z\nend_header\n")
    with open(path, "wb") as fh:
        fh.write(head.encode("ascii"))
        fh.write(v.tobytes())


@pytest.fixture(scope="module")
def demoface():
    """DemoFace: vertices (mm), triangles, landmarks file."""
    v, f = read_mesh(shared_data("scans", "meshmonk", "DemoFace_10K.obj"))
    return v, f, shared_data("scans", "meshmonk", "DemoFaceLandmarks.csv")


@pytest.fixture(scope="module")
def ict_models(tmp_path_factory):
    """The global and local models trained on ICT-FaceKit, as the README trains them."""
    npz = shared_data("ict-facekit", "ict_narrow_face_mm.npz")
    folder = tmp_path_factory.mktemp("ict_models")
    pca, wav = folder / "ict_pca.npz", folder / "ict_wavelet.npz"
    assert main(["train", str(npz), "-o", str(pca)]) == 0
    assert main(["train", "--kind", "wavelet", str(npz), "-o", str(wav)]) == 0
    return pca, wav


@pytest.fixture(scope="module")
def dense_cloud(demoface, tmp_path_factory):
    """400,000 points on DemoFace with 0.1 mm noise (0.76 mm apart), as a binary PLY."""
    v, f, _ = demoface
    rng = np.random.default_rng(19)
    pts = sample_triangles(v, f, 400_000, rng)[0] + rng.normal(scale=0.1, size=(400_000, 3))
    path = tmp_path_factory.mktemp("dense") / "demoface_400k.ply"
    write_cloud_ply(path, pts)
    return path


def truth_errors(vertices_mm, demoface):
    """Median and 90th percentile distance (mm) of fitted vertices to the dense truth, within 10 mm of it."""
    v, f, _ = demoface
    d = TriangleDistance(v, f).distance(vertices_mm)
    d = d[d <= 10.0]
    return float(np.median(d)), float(np.percentile(d, 90))


def test_spacing_follows_the_model_and_tau(cli_models):
    from shapespace import load_model
    model = load_model(cli_models[0])
    v, f = model.mean_, model.faces_
    edge = float(np.median(np.linalg.norm(v[f[:, [1, 2, 0]]] - v[f], axis=2)))
    assert reduction_spacing(model, 10.0) == pytest.approx(min(0.75 * edge, 2.0))
    assert reduction_spacing(model, 1.0) == pytest.approx(min(0.75 * edge, 0.2))


def heightfield(n=240, step=0.6):
    """A wavy n x n grid mesh with ``step`` mm between its vertices (all triangles small)."""
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    x, y = i * step, j * step
    v = np.column_stack([x.ravel(), y.ravel(), (8.0 * np.sin(x / 15.0) * np.cos(y / 11.0)).ravel()])
    a = (i[:-1, :-1] * n + j[:-1, :-1]).ravel()
    f = np.concatenate([np.column_stack([a, a + n, a + 1]), np.column_stack([a + 1, a + n, a + n + 1])])
    return v, f


def test_voxel_distances_are_exact(demoface):
    """Distances through the voxels equal a search of every point or triangle, near and far."""
    import trimesh
    rng = np.random.default_rng(0)
    # a mesh of small triangles: the fit's tree is the distance index's
    hv, hf = heightfield()
    q = hv[rng.choice(len(hv), 3000)] + rng.normal(scale=1.0, size=(3000, 3))
    q[:100] += rng.normal(scale=60.0, size=(100, 3))                  # far from the scan
    q[100] = np.nan
    assert reduce_scan(Scan(hv, hf, "mm", 1.0, "grid", False), 2.0) is None     # dense but small
    grid = reduce_scan(Scan(hv, hf, "mm", 1.0, "grid", False), 2.0, force=True)
    assert grid.kind == "mesh" and grid.large_triangles == 0 and grid.tree is grid.index.tree
    exact = TriangleDistance(hv, hf).distance(q)
    got = grid.distance(q)
    assert np.isnan(got[100]) and np.isnan(exact[100])
    assert np.allclose(np.delete(got, 100), np.delete(exact, 100), atol=1e-9)
    # a real scan, subdivided once and as it is: its large triangles are measured outside the voxels
    v, f, _ = demoface
    queries = v[rng.choice(len(v), 3000)] + rng.normal(scale=1.0, size=(3000, 3))
    queries[:100] += rng.normal(scale=60.0, size=(100, 3))
    for vs, fs, h in [(*trimesh.remesh.subdivide(v, f), 3.0), (v, f, 1.0)]:
        mesh = reduce_scan(Scan(vs, fs.astype(np.int64), "mm", 1.0, "demo", False), h, force=True)
        assert mesh.large_triangles > 0
        assert np.allclose(mesh.distance(queries), TriangleDistance(vs, fs).distance(queries), atol=1e-9)
    # a cloud
    pts = sample_triangles(v, f, 250_000, rng)[0]
    cloud = reduce_scan(Scan(pts, None, "mm", 1.0, "cloud", False), 1.5)
    assert cloud.kind == "cloud" and len(cloud.points) < len(pts) / 2
    assert np.allclose(cloud.distance(queries), cKDTree(pts).query(queries)[0], atol=1e-9)


def test_sparse_scans_are_not_reduced(demoface, ict_models):
    """A scan no denser than the spacing is fitted as before, and the report says so."""
    import shapespace
    from shapespace import load_model
    v, f, _ = demoface
    model = load_model(ict_models[0])
    h = reduction_spacing(model, 10.0)
    assert reduce_scan(Scan(v, f, "mm", 1.0, "demo", False), h) is None
    res = shapespace.fit(model, shared_data("scans", "meshmonk", "DemoFace_10K.obj"),
                         landmarks=demoface[2], model_landmarks=DEMO_LANDMARKS.split(","))
    red = res.to_report()["scan"]["reduction"]
    assert red == {"reduced": False, "spacing_mm": pytest.approx(h), "input_triangles": len(f),
                   "points_used": res.stats["scan_points_used"]}


@pytest.mark.parametrize("kind", ["pca", "wavelet"])
def test_reduced_dense_cloud_fits_as_accurately(kind, ict_models, dense_cloud, demoface):
    """The same fit of a 400,000-point cloud with and without the reduction: as accurate on the dense truth."""
    import shapespace
    from shapespace import load_model
    model = load_model(ict_models[0] if kind == "pca" else ict_models[1])
    opts = dict(landmarks=demoface[2], model_landmarks=DEMO_LANDMARKS.split(","))
    if kind == "wavelet":
        opts.update(max_level=3, samples=20)
    scan = read_scan(dense_cloud)
    full = shapespace.fit(model, scan, reduce=False, **opts)
    reduced = shapespace.fit(model, scan, **opts)
    rep = reduced.to_report()["scan"]["reduction"]
    assert rep["reduced"] and rep["input_points"] == 400_000
    assert rep["spacing_mm"] == pytest.approx(reduction_spacing(model, 10.0))
    assert rep["points_used"] == reduced.stats["scan_points_used"] < 400_000 / 2
    assert full.to_report()["scan"]["reduction"] == {"reduced": False, "points_used": 400_000}
    med_full, p90_full = truth_errors(full.vertices_mm, demoface)
    med, p90 = truth_errors(reduced.vertices_mm, demoface)
    assert med <= 1.02 * med_full and p90 <= 1.02 * p90_full, (med, med_full, p90, p90_full)
    # the outputs' distances are still to the whole cloud, exactly
    every = cKDTree(scan.points).query(reduced.vertices_mm)[0]
    assert np.allclose(reduced.distances, every, atol=1e-9)


def test_large_binary_ply_is_read_lean(tmp_path):
    """3 million float32 points: read exactly, with at most about two copies of the result in memory."""
    rng = np.random.default_rng(3)
    pts = (rng.random((3_000_000, 3)) * [200.0, 250.0, 120.0]).astype(np.float32)
    path = tmp_path / "big.ply"
    write_cloud_ply(path, pts)
    tracemalloc.start()
    try:
        scan = read_scan(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert scan.faces is None and scan.units == "mm" and scan.points.shape == (3_000_000, 3)
    assert np.array_equal(scan.points, pts.astype(np.float64))
    result_bytes = scan.points.nbytes
    assert peak < 3.0 * result_bytes, f"peak {peak / 1e6:.0f} MB for {result_bytes / 1e6:.0f} MB of points"


def test_obj_is_read_by_array_operations(tmp_path):
    """The array OBJ reader gives what the line parser gives (slashes, quads, relative indices, CRLF,
    extra columns), and leaves files with a problem to the line parser's line-numbered message."""
    cases = [
        b"v 0 0 0\r\nv 1 0 0\r\nv 0 1 0\r\nv 1 1 0\r\nf 1 2 3 4\r\n",
        b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\nv 1 1 1\nf 1/1/1 2//2 -1\n",
        b"# colours\nv 0 0 0 1 0 0\nv 1 0 0 0 1 0\nv 0 1 0 0 0 1\nvt 0 0\nvn 0 0 1\nf 1/1/1 2/1/1 3/1/1\n",
        b"v\t1e-3 -2.5E+2 .5\nv 1 0 0\nv 0 1 0\ng x\nusemtl m\nf\t1 2 3",
    ]
    for data in cases:
        fast = _read_obj_arrays(data)
        assert fast is not None
        ref = _read_obj_lines(tmp_path / "x.obj", data.decode())
        assert np.array_equal(fast[0], ref[0]) and np.array_equal(fast[1], ref[1])
    assert _read_obj_arrays(b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n") is None
    bad = tmp_path / "bad.obj"
    bad.write_bytes(b"v 0 0 0\nv 1 0 x\nv 0 1 0\nf 1 2 3\n")
    from shapespace.errors import ShapespaceError
    with pytest.raises(ShapespaceError, match="line 2"):
        read_mesh(bad)
    head = shared_data("ict-facekit", "FaceXModel", "generic_neutral_mesh.obj")   # quads, uv and normal indices
    data = head.read_bytes()
    fast, ref = _read_obj_arrays(data), _read_obj_lines(head, data.decode())
    assert np.array_equal(fast[0], ref[0]) and np.array_equal(fast[1], ref[1])


def test_bench_fit_reports_stages_memory_and_reduction(ict_models, dense_cloud, tmp_path, capsys):
    js = tmp_path / "bench.json"
    assert main(["bench", "fit", str(ict_models[0]), "--scan", str(dense_cloud), "--repeat", "1",
                 "--json", str(js)]) == 0
    row = json.loads(js.read_text())[0]
    assert set(row["stages_s"]) >= {"read", "reduce", "align", "fit", "outputs"}
    assert 50 < row["peak_memory_mb"] < 1024
    assert row["reduction"]["reduced"] and row["fit_points"] == row["reduction"]["points_used"]
    out = capsys.readouterr().out
    assert "peak memory" in out and "400000 points reduced to" in out
