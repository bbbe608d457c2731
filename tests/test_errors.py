"""Fit error measures (paper Sec. 5.2): shapespace.evaluate.errors."""
import time

import numpy as np
import pytest
import trimesh

from conftest import shared_data
from shapespace.errors import ShapespaceError
from shapespace.evaluate.errors import (
    ErrorStats, TriangleDistance, crop_half, cumulative_curve, error_stats,
    figure_cumulative, fraction_below, landmark_distance, mask_mesh,
    occlusion_mask, surface_distance, vertex_to_vertex)


# ----------------------------------------------------------------------------
# brute-force oracles (independent of the implementation)
# ----------------------------------------------------------------------------
def brute_triangles(points, vertices, faces):
    """Min over ALL triangles of trimesh's closest-point distance, (n,)."""
    tris = vertices[faces]
    n, f = len(points), len(faces)
    pts = np.repeat(points, f, axis=0)
    closest = trimesh.triangles.closest_point(np.tile(tris, (n, 1, 1)), pts)
    return np.linalg.norm(closest - pts, axis=1).reshape(n, f).min(axis=1)


def brute_segments(points, a, b):
    """Distance of each point to each segment [a_j, b_j] (scalar loops), (n, s)."""
    out = np.empty((len(points), len(a)))
    for i, p in enumerate(points):
        for j, (s, e) in enumerate(zip(a, b)):
            d = e - s
            L = float(d @ d)
            t = 0.0 if L == 0 else min(1.0, max(0.0, float((p - s) @ d) / L))
            out[i, j] = np.linalg.norm(p - (s + t * d))
    return out


def random_mesh(rng, n_vertices=40, n_faces=70):
    """Random triangles with three distinct corners (non-degenerate a.s.)."""
    v = rng.normal(size=(n_vertices, 3)) * rng.uniform(0.2, 3.0, size=(n_vertices, 1))
    f = np.array([rng.choice(n_vertices, 3, replace=False) for _ in range(n_faces)])
    return v, f


def probe_points(rng, v, f, n=60):
    """Points on / near vertices, edges and faces, plus far-off ones."""
    tri = v[f[rng.integers(0, len(f), n)]]
    w = rng.dirichlet([1, 1, 1], n)
    t = rng.uniform(size=(n, 1))
    on_edge = tri[:, 0] + t * (tri[:, 1] - tri[:, 0])
    jitter = rng.normal(size=(n, 3))
    return np.concatenate([
        v,                                            # exactly on vertices
        v + 1e-6 * rng.normal(size=v.shape),          # just off vertices
        on_edge,                                      # exactly on edges
        on_edge + 1e-4 * jitter,                      # just off edges
        np.einsum("ij,ijk->ik", w, tri),              # on faces
        np.einsum("ij,ijk->ik", w, tri) + 0.3 * jitter,
        rng.normal(size=(n, 3)) * 3.0,                # around the mesh
        rng.normal(size=(20, 3)) * 40.0,              # far away
    ])


# ----------------------------------------------------------------------------
# surface_distance: exactness
# ----------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mesh_distance_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    v, f = random_mesh(rng)
    p = probe_points(rng, v, f)
    got = surface_distance(p, v, f)
    want = brute_triangles(p, v, f)
    assert got.shape == (len(p),)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)


@pytest.mark.parametrize("k", [1, 3, 100000])
def test_candidate_count_does_not_change_result(k):
    # k=1 forces the second round for nearly every point; a huge k checks all
    rng = np.random.default_rng(7)
    v, f = random_mesh(rng, 60, 100)
    p = probe_points(rng, v, f, n=40)
    td = TriangleDistance(v, f, k=k)
    np.testing.assert_allclose(td.distance(p), brute_triangles(p, v, f), rtol=0, atol=1e-9)


def test_large_triangles_are_subdivided_and_still_exact():
    # a fine patch next to a few huge triangles: samples must cover the big ones
    rng = np.random.default_rng(3)
    g = np.stack(np.meshgrid(np.arange(6.0), np.arange(6.0), indexing="ij"), -1).reshape(-1, 2)
    fine_v = np.column_stack([g, 0.1 * rng.normal(size=len(g))])
    idx = np.arange(36).reshape(6, 6)
    quads = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    fine_f = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    big_v = np.array([[-100.0, -100, 5], [100, -100, 5], [0, 150, 5], [0, 0, -80]])
    v = np.concatenate([fine_v, big_v])
    f = np.concatenate([fine_f, [[36, 37, 38], [36, 37, 39], [37, 38, 39]]])
    td = TriangleDistance(v, f)
    assert td.tree.n > len(f)                      # the huge triangles got subdivided
    p = np.concatenate([probe_points(rng, v, f, 40), rng.uniform(-120, 120, (200, 3))])
    np.testing.assert_allclose(td.distance(p), brute_triangles(p, v, f), rtol=0, atol=1e-9)


def test_degenerate_triangles_are_segments_without_nan():
    rng = np.random.default_rng(5)
    v = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0],      # collinear
                  [0, 3, 0], [0, 3, 0], [1, 4, 1],        # two equal corners
                  [5, 5, 5],                              # all three equal
                  [3, 0, 0], [4, 0, 0], [3, 1, 0]])       # a proper triangle
    degenerate = np.array([[0, 1, 2], [3, 4, 5], [6, 6, 6]])
    proper = np.array([[7, 8, 9]])
    f = np.concatenate([degenerate, proper])
    p = np.concatenate([rng.normal(size=(80, 3)) * 3 + 1.5, v, [[1.5, 0, 0], [0.5, 3.5, 0.5]]])
    got = surface_distance(p, v, f)
    assert np.isfinite(got).all()
    # a degenerate triangle is the union of its edges (for [6,6,6]: a point)
    a = v[degenerate].reshape(-1, 3)
    b = v[np.roll(degenerate, -1, axis=1)].reshape(-1, 3)
    want = np.minimum(brute_segments(p, a, b).min(axis=1), brute_triangles(p, v, proper))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    assert got[-2] == pytest.approx(0.0, abs=1e-12)       # on the collinear one


def test_only_degenerate_triangles():
    v = np.array([[0.0, 0, 0], [2, 0, 0], [1, 0, 0]])
    got = surface_distance([[1.0, 1, 0], [3, 0, 0], [-1, 0, 0]], v, [[0, 1, 2]])
    np.testing.assert_allclose(got, [1.0, 1.0, 1.0], atol=1e-12)


def test_point_cloud_and_empty_faces_use_nearest_point():
    rng = np.random.default_rng(11)
    scan = rng.normal(size=(300, 3))
    p = rng.normal(size=(50, 3)) * 2
    want = np.linalg.norm(p[:, None] - scan[None], axis=2).min(axis=1)
    np.testing.assert_allclose(surface_distance(p, scan), want, atol=1e-12)
    np.testing.assert_allclose(surface_distance(p, scan, np.zeros((0, 3), int)), want, atol=1e-12)


def test_mesh_distance_never_exceeds_vertex_distance():
    rng = np.random.default_rng(12)
    v, f = random_mesh(rng)
    p = rng.normal(size=(200, 3)) * 2
    used = np.unique(f)
    assert np.all(surface_distance(p, v, f) <= surface_distance(p, v[used]) + 1e-12)


def test_nan_query_rows_give_nan():
    rng = np.random.default_rng(13)
    v, f = random_mesh(rng)
    p = rng.normal(size=(10, 3))
    p[[2, 7], 1] = np.nan
    for got in (surface_distance(p, v, f), surface_distance(p, v)):
        assert np.isnan(got[[2, 7]]).all()
        assert np.isfinite(np.delete(got, [2, 7])).all()
    assert surface_distance(np.zeros((0, 3)), v, f).shape == (0,)


@pytest.mark.parametrize("args, match", [
    ((np.zeros((4, 2)), np.zeros((3, 3))), "points"),
    ((np.zeros((4, 3)), np.zeros((3, 2))), "scan_points"),
    ((np.zeros((4, 3)), np.zeros((0, 3))), "empty"),
    ((np.zeros((4, 3)), np.full((3, 3), np.nan)), "NaN"),
    ((np.zeros((4, 3)), np.eye(3), [[0, 1, 3]]), "out of range"),
    ((np.zeros((4, 3)), np.eye(3), [[0, 1, -1]]), "out of range"),
    ((np.zeros((4, 3)), np.eye(3), [[0, 1, 2, 0]]), "scan_faces"),
    ((np.zeros((4, 3)), np.eye(3), [[0, 1, 1.5]]), "integers"),
])
def test_surface_distance_bad_input(args, match):
    with pytest.raises(ShapespaceError, match=match):
        surface_distance(*args)


def test_speed_sanity_25k_points_20k_triangles():
    # a wavy 100 x 100 grid (10k vertices, 19.6k triangles, ~1 mm edges)
    rng = np.random.default_rng(21)
    x, y = np.meshgrid(np.linspace(0, 99, 100), np.linspace(0, 99, 100), indexing="ij")
    v = np.column_stack([x.ravel(), y.ravel(), (5 * np.sin(x / 7) * np.cos(y / 11)).ravel()])
    v[:, :2] += rng.uniform(-0.2, 0.2, (len(v), 2))
    idx = np.arange(10000).reshape(100, 100)
    q = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    f = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    p = v[rng.integers(0, len(v), 25000)] + rng.normal(size=(25000, 3)) * 1.5
    t0 = time.perf_counter()
    got = surface_distance(p, v, f)
    elapsed = time.perf_counter() - t0
    print(f"surface_distance 25k points x {len(f)} triangles: {elapsed:.3f} s")
    check = rng.choice(len(p), 60, replace=False)
    np.testing.assert_allclose(got[check], brute_triangles(p[check], v, f), rtol=0, atol=1e-9)


# ----------------------------------------------------------------------------
# surface_distance on the real scan
# ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def demoface():
    path = shared_data("scans", "meshmonk", "DemoFace_10K.obj")
    from shapespace.io.meshes import read_mesh
    return read_mesh(path)


def test_demoface_own_vertices_are_on_the_mesh(demoface):
    v, f = demoface
    used = np.unique(f)
    d = surface_distance(v[used], v, f)
    assert d.max() < 1e-9


def test_demoface_normal_offsets(demoface):
    v, f = demoface
    used = np.unique(f)
    normals = trimesh.Trimesh(v, f, process=False).vertex_normals[used]
    p = v[used] + 2.0 * normals
    d = surface_distance(p, v, f)
    # the source vertex lies on the mesh, so never more than 2 mm ...
    assert d.max() <= 2.0 + 1e-9
    # ... and exactly 2 mm where the surface is locally flat enough
    assert np.median(d) > 1.95
    assert np.mean(d > 1.9) > 0.85
    # the mesh is nearer than its vertices alone
    assert np.all(d <= surface_distance(p, v) + 1e-9)
    rng = np.random.default_rng(0)
    check = rng.choice(len(p), 25, replace=False)
    np.testing.assert_allclose(d[check], brute_triangles(p[check], v, f), rtol=0, atol=1e-9)


# ----------------------------------------------------------------------------
# correspondence distances
# ----------------------------------------------------------------------------
def test_vertex_to_vertex():
    a = np.zeros((3, 3))
    b = np.array([[3.0, 4, 0], [0, 0, 0], [1, 2, 2]])
    np.testing.assert_allclose(vertex_to_vertex(a, b), [5.0, 0.0, 3.0])
    with pytest.raises(ShapespaceError, match="must match"):
        vertex_to_vertex(a, b[:2])
    with pytest.raises(ShapespaceError, match=r"\(n, 3\)"):
        vertex_to_vertex(a[:, :2], b[:, :2])


def test_landmark_distance_propagates_missing():
    fitted = np.array([[0.0, 0, 0], [1, 1, 1], [2, 2, 2]])
    scan = np.array([[0.0, 3, 4], [np.nan, np.nan, np.nan], [2, 2, np.nan]])
    d = landmark_distance(fitted, scan)
    assert d[0] == pytest.approx(5.0)
    assert np.isnan(d[1:]).all()
    assert error_stats(d).n == 1
    with pytest.raises(ShapespaceError, match="must match"):
        landmark_distance(fitted, scan[:2])
    with pytest.raises(ShapespaceError, match="scan_landmarks"):
        landmark_distance(fitted, scan[:, :2])


# ----------------------------------------------------------------------------
# statistics and cumulative curves
# ----------------------------------------------------------------------------
def test_error_stats_known_values_and_nan():
    s = error_stats([1.0, 2.0, np.nan, 3.0, 4.0])
    assert isinstance(s, ErrorStats)
    assert (s.mean, s.median, s.max, s.n) == (2.5, 2.5, 4.0, 4)
    assert s.std == pytest.approx(np.sqrt(1.25))
    assert s.to_dict() == {"mean": 2.5, "median": 2.5, "std": pytest.approx(np.sqrt(1.25)),
                           "max": 4.0, "n": 4}
    empty = error_stats([np.nan, np.nan])
    assert empty.n == 0 and np.isnan(empty.mean)
    assert empty.to_dict() == {"mean": None, "median": None, "std": None, "max": None, "n": 0}


def test_cumulative_curve_known_values():
    t, frac = cumulative_curve([0.0, 1.0, 2.0, 3.0, np.nan], max_mm=3.0, n=4)
    np.testing.assert_allclose(t, [0, 1, 2, 3])
    np.testing.assert_allclose(frac, [0.25, 0.5, 0.75, 1.0])
    t, frac = cumulative_curve(np.random.default_rng(0).exponential(size=500))
    assert t.shape == frac.shape == (200,)
    assert frac[-1] == 1.0 and np.all(np.diff(frac) >= 0)
    t, frac = cumulative_curve([0.0, 0.0])
    assert t[-1] == 1.0 and np.all(frac == 1.0)


def test_fraction_below():
    v = [1.0, 2.0, 3.0, np.nan]
    assert fraction_below(v, 2.0) == pytest.approx(2 / 3)
    assert fraction_below(v, 0.5) == 0.0
    np.testing.assert_allclose(fraction_below(v, [1.0, 3.0]), [1 / 3, 1.0])


@pytest.mark.parametrize("kwargs, match", [
    ({"values": [np.nan]}, "no finite"),
    ({"values": [1.0], "n": 1}, "n:"),
    ({"values": [1.0], "max_mm": -2.0}, "max_mm"),
])
def test_cumulative_curve_errors(kwargs, match):
    with pytest.raises(ShapespaceError, match=match):
        cumulative_curve(**kwargs)


def test_figure_cumulative_writes_png(tmp_path):
    pytest.importorskip("matplotlib")
    rng = np.random.default_rng(0)
    out = figure_cumulative({"global": rng.exponential(1.0, 300),
                             "local": rng.exponential(0.7, 300)},
                            tmp_path / "cum.png", title="surface distance")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ShapespaceError, match="nothing"):
        figure_cumulative({}, tmp_path / "none.png")


# ----------------------------------------------------------------------------
# occlusion helpers
# ----------------------------------------------------------------------------
def test_occlusion_mask():
    p = np.array([[0.0, 0, 0], [1, 0, 0], [0, 2, 0], [3, 3, 3]])
    np.testing.assert_array_equal(occlusion_mask(p, [0, 0, 0], 1.0), [True, True, False, False])
    with pytest.raises(ShapespaceError, match="center"):
        occlusion_mask(p, [0, 0], 1.0)
    with pytest.raises(ShapespaceError, match="radius_mm"):
        occlusion_mask(p, [0, 0, 0], -1.0)


def test_crop_half():
    p = np.array([[-1.0, 5, 0], [0, 0, 0], [2, -1, 0]])
    np.testing.assert_array_equal(crop_half(p), [True, True, False])
    np.testing.assert_array_equal(crop_half(p, keep="positive"), [False, True, True])
    np.testing.assert_array_equal(crop_half(p, axis=1, keep="positive", at=1.0), [True, False, False])
    with pytest.raises(ShapespaceError, match="keep"):
        crop_half(p, keep="left")
    with pytest.raises(ShapespaceError, match="axis"):
        crop_half(p, axis=3)


def test_mask_mesh_reindexes_kept_triangles():
    rng = np.random.default_rng(4)
    v, f = random_mesh(rng, 30, 50)
    keep = ~occlusion_mask(v, v[0], 1.5)
    nv, nf = mask_mesh(v, f, keep)
    np.testing.assert_array_equal(nv, v[keep])
    kept = f[keep[f].all(axis=1)]
    np.testing.assert_array_equal(nv[nf], v[kept])
    with pytest.raises(ShapespaceError, match="keep"):
        mask_mesh(v, f, keep[:-1])
