"""Tests of the template-to-grid resampling (shapespace.models.geometry_image)."""
import io
import time

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.spatial import cKDTree
from trimesh.triangles import closest_point

from conftest import shared_data
from shapespace.errors import ShapespaceError
from shapespace.models import geometry_image as gi
from shapespace.models import lifting


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------
def _distance_to_mesh(points, vertices, faces, k=16):
    """Upper bound of each point's distance (mm) to a triangle mesh.

    Exact closest points on the k triangles with the nearest centroids; a
    value near 0 proves the point lies on the mesh.
    """
    tri = vertices[faces]
    _, cand = cKDTree(tri.mean(axis=1)).query(points, k=k)
    close = closest_point(tri[cand.ravel()], np.repeat(points, k, axis=0))
    d = np.linalg.norm(close - np.repeat(points, k, axis=0), axis=1).reshape(-1, k)
    return d.min(axis=1)


def _vector_area(vertices, faces):
    """Sum of triangle area vectors (3,), mm^2; depends only on the boundary."""
    p = vertices[faces]
    return 0.5 * np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]).sum(axis=0)


def _bumpy_square(holes=((-20.0, 15.0), (20.0, -15.0)), radius=8.0, n=41):
    """A bumpy 100 x 100 mm patch (normals +z, planar rim) with round holes cut out.

    The holes are point-symmetric about the origin, so the vertex centroid
    is the origin and the rim's corners are the square's corners.
    """
    x = np.linspace(-50.0, 50.0, n)
    X, Y = np.meshgrid(x, x)  # row index along y
    window = (1.0 - (X / 50.0) ** 2) * (1.0 - (Y / 50.0) ** 2)  # flat rim at z = 0
    Z = window * (20.0 * np.exp(-(X**2 + Y**2) / 1000.0) + 2.0 * np.sin(X / 7.0) * np.cos(Y / 9.0))
    v = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
    i, j = np.mgrid[0 : n - 1, 0 : n - 1]
    p00 = (i * n + j).ravel()
    f = np.concatenate([np.stack([p00, p00 + 1, p00 + n + 1], 1), np.stack([p00, p00 + n + 1, p00 + n], 1)])
    inside = np.zeros(len(v), dtype=bool)
    for cx, cy in holes:
        inside |= np.hypot(v[:, 0] - cx, v[:, 1] - cy) < radius
    f = f[~inside[f].any(axis=1)]
    used = np.unique(f)
    remap = np.full(len(v), -1)
    remap[used] = np.arange(used.size)
    return v[used], remap[f]


@pytest.fixture(scope="module")
def square():
    v, f = _bumpy_square()
    return v, f, gi.GeometryImage.build(v, f, base=(3, 3), levels=5)


@pytest.fixture(scope="module")
def ict():
    data = np.load(shared_data("ict-facekit", "ict_narrow_face_mm.npz"), allow_pickle=False)
    v, f = data["neutral"].astype(np.float64), data["faces"].astype(np.int64)
    t0 = time.perf_counter()
    image = gi.GeometryImage.build(v, f, base=(5, 7), levels=6)
    seconds = time.perf_counter() - t0
    modes = data["identity_modes"].astype(np.float64)
    rng = np.random.default_rng(7)
    faces3 = v + np.tensordot(rng.normal(size=(3, modes.shape[0])), modes, axes=1)  # (3, n, 3)
    return {"v": v, "f": f, "image": image, "seconds": seconds, "random": faces3,
            "landmarks": data["landmarks_multipie68"].astype(np.int64)}


# ---------------------------------------------------------------------------
# synthetic disc (no data needed)
# ---------------------------------------------------------------------------
def test_square_hole_filling_topology():
    v, f = _bumpy_square()
    loops = gi.boundary_loops(f)
    assert len(loops) == 3
    E, ff, outer = gi.fill_holes(v, f)
    n = len(v)
    # the outer rim: all vertices on the square's boundary, 4 * 40 edges
    assert outer.size == 160 and np.all(np.abs(v[outer, :2]).max(axis=1) == 50.0)
    assert E.shape[1] == n and E.shape[0] > n
    assert (E[:n] != sp.identity(n)).nnz == 0
    np.testing.assert_allclose(np.asarray(E.sum(axis=1)).ravel(), 1.0, atol=1e-12)
    # membrane fill: convex combinations of the hole's own loop vertices
    fill = E[n:].tocoo()
    assert fill.data.min() >= 0.0
    hole_vertices = np.concatenate([lp for lp in loops if lp.size != 160])
    assert np.isin(fill.col, hole_vertices).all()
    new_loops = gi.boundary_loops(ff)
    assert len(new_loops) == 1 and set(new_loops[0]) == set(outer)
    assert gi._euler_characteristic(ff) == 1
    assert ff.max() == E.shape[0] - 1 and np.array_equal(ff[: len(f)], f)


def test_square_boundary_is_arc_length_on_rectangle(square):
    v, f, image = square
    outer = [lp for lp in gi.boundary_loops(f) if lp.size == 160][0]
    # the rim is the planar square with uniform spacing: uv is affine in xy
    expect = (v[outer, :2] + 50.0) / 100.0 * 2.0  # base (3, 3): [0, 2] x [0, 2]
    np.testing.assert_allclose(image.uv[outer], expect, atol=1e-12)


def test_square_no_flips_and_interior_inside(square):
    v, f, image = square
    area = gi.signed_areas(image.uv, f)
    assert area.min() > 0.0
    assert image.uv.min() >= 0.0 and image.uv.max() <= 2.0


def test_square_resampling_round_trip(square):
    v, f, image = square
    assert image.R.shape == (33 * 33, len(v)) and image.G.shape == (len(v), 33 * 33)
    grid = image.resample(v)
    err = np.linalg.norm(image.to_template(grid) - v, axis=1)
    # mesh spacing 2.5 mm, grid spacing ~3 mm, bumps of curvature radius >= 7 mm
    assert err.mean() < 0.1 and err.max() < 0.5, (err.mean(), err.max())


def test_square_grid_points_lie_on_surface(square):
    v, f, image = square
    other = v + np.c_[np.zeros((len(v), 2)), 3.0 * np.sin(v[:, 0] / 11.0 + v[:, 1] / 5.0)]
    grid = image.resample(other)
    on_face = ~image.hole_mask
    assert 0 < image.hole_mask.sum() < 0.1 * image.n_grid
    assert np.all(_distance_to_mesh(grid[on_face], other, f) < 1e-9)
    # and the hole points lie on the filled surface, never on the face
    E, ff, _ = gi.fill_holes(v, f)
    assert np.all(_distance_to_mesh(grid[image.hole_mask], E @ other, ff) < 1e-9)
    # hole grid points are those in the cut discs (radius 8 mm, mesh edges
    # up to 2.5 * sqrt(2) mm: the loops lie within 11.6 mm of the centres)
    xy = image.resample(v)[:, :2]
    d = np.minimum(np.hypot(xy[:, 0] + 20, xy[:, 1] - 15), np.hypot(xy[:, 0] - 20, xy[:, 1] + 15))
    assert d[image.hole_mask].max() < 8.0 + 3.6
    assert np.all(image.hole_mask[d < 8.0 - 3.6])


def test_square_grid_faces_orientation(square):
    v, f, image = square
    grid = image.resample(v)
    gf = image.grid_faces()
    assert gf.shape == (2 * 32 * 32, 3) and gf.min() == 0 and gf.max() == image.n_grid - 1
    va = _vector_area(grid, gf)
    # the vector area only depends on the boundary: the 100 x 100 square, +z
    np.testing.assert_allclose(va, [0.0, 0.0, 1e4], atol=1e-6)


def test_batch_resample_and_to_template(square):
    v, f, image = square
    rng = np.random.default_rng(1)
    batch = v[None] + rng.normal(size=(4, 1, 3))
    out = image.resample(batch)
    assert out.shape == (4, image.n_grid, 3)
    np.testing.assert_allclose(out[2], image.resample(batch[2]), atol=1e-12)
    back = image.to_template(out)
    assert back.shape == (4, len(v), 3)
    np.testing.assert_allclose(back[3], image.to_template(out[3]), atol=1e-12)
    # a rigid translation is reproduced exactly (all rows of R and G sum to 1)
    np.testing.assert_allclose(out[1] - out[0], np.broadcast_to(batch[1, 0] - batch[0, 0], out[0].shape), atol=1e-9)


def test_arrays_round_trip_through_npz(square):
    v, f, image = square
    arrays = image.to_arrays()
    assert all(k.startswith("gi_") for k in arrays)
    assert all(isinstance(a, np.ndarray) and a.dtype != object for a in arrays.values())
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    buf.seek(0)
    with np.load(buf, allow_pickle=False) as data:
        back = gi.GeometryImage.from_arrays(data)
    assert back.base == (3, 3) and back.levels == 5 and (back.rows, back.cols) == (33, 33)
    assert (back.R != image.R).nnz == 0 and (back.G != image.G).nnz == 0
    assert np.array_equal(back.uv, image.uv) and np.array_equal(back.hole_mask, image.hole_mask)
    # grid point layout matches the wavelet grid
    coeffs = lifting.forward(back.resample(v).reshape(back.rows, back.cols, 3), back.levels)
    assert coeffs.shape == (33, 33, 3)
    del arrays["gi_R_indptr"]
    with pytest.raises(ShapespaceError, match="gi_R_indptr"):
        gi.GeometryImage.from_arrays(arrays)


def test_bad_meshes_and_inputs_raise():
    closed = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    tet = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    with pytest.raises(ShapespaceError, match="no boundary"):
        gi.GeometryImage.build(closed, tet, base=(2, 2), levels=2)
    with pytest.raises(ShapespaceError, match="used by no face"):
        gi.fill_holes(np.vstack([closed, [[5, 5, 5]]]), tet)
    with pytest.raises(ShapespaceError, match="shape"):
        gi.fill_holes(closed[:, :2], tet)
    v, f = _bumpy_square(n=9, holes=())
    image = gi.GeometryImage.build(v, f, base=(2, 2), levels=3)
    with pytest.raises(ShapespaceError, match="vertices must have shape"):
        image.resample(v[:-1])
    with pytest.raises(ShapespaceError, match="grid_points must have shape"):
        image.to_template(np.zeros((3, 3)))


# ---------------------------------------------------------------------------
# ICT-FaceKit narrow face
# ---------------------------------------------------------------------------
@pytest.mark.data
def test_ict_hole_filling_topology(ict):
    v, f = ict["v"], ict["f"]
    loops = gi.boundary_loops(f)
    assert sorted(lp.size for lp in loops) == [42, 42, 74, 138]
    E, ff, outer = gi.fill_holes(v, f)
    assert outer.size == 138
    assert len(gi.boundary_loops(ff)) == 1 and gi._euler_characteristic(ff) == 1
    np.testing.assert_allclose(np.asarray(E.sum(axis=1)).ravel(), 1.0, atol=1e-12)


@pytest.mark.data
def test_ict_build_is_unflipped(ict):
    image, f = ict["image"], ict["f"]
    print(f"ICT geometry image build: {ict['seconds']:.2f} s (reported, not asserted)")
    assert (image.rows, image.cols) == (193, 129)
    assert gi.signed_areas(image.uv, f).min() > 0.0
    # orientation: +u is +x (subject's left), +v is +y (up)
    v = ict["v"]
    assert np.corrcoef(image.uv[:, 0], v[:, 0])[0, 1] > 0.9
    assert np.corrcoef(image.uv[:, 1], v[:, 1])[0, 1] > 0.9


@pytest.mark.data
def test_ict_round_trip_error(ict):
    """Resample, then map back bilinearly: measured 0.10-0.11 mm mean, 1.1-1.3 mm max (nostril wings)."""
    image, v = ict["image"], ict["v"]
    for face in [v, *ict["random"]]:
        err = np.linalg.norm(image.to_template(image.resample(face)) - face, axis=1)
        print(f"ICT grid round trip: mean {err.mean():.3f} mm, max {err.max():.3f} mm")
        assert err.mean() < 0.15 and err.max() < 2.0, (err.mean(), err.max())
    lm = ict["landmarks"]
    err = np.linalg.norm(image.G[lm] @ image.resample(v) - v[lm], axis=1)
    assert err.max() < 0.5, err.max()


@pytest.mark.data
def test_ict_grid_points_lie_on_other_faces(ict):
    image, f = ict["image"], ict["f"]
    face = ict["random"][0]
    grid = image.resample(face)
    idx = np.flatnonzero(~image.hole_mask)
    idx = np.random.default_rng(3).choice(idx, 3000, replace=False)
    assert np.all(_distance_to_mesh(grid[idx], face, f) < 1e-6)
    assert 0 < image.hole_mask.sum() < 0.05 * image.n_grid


@pytest.mark.data
def test_ict_grid_faces_orientation(ict):
    image, v, f = ict["image"], ict["v"], ict["f"]
    E, ff, _ = gi.fill_holes(v, f)
    va_template = _vector_area(E @ v, ff)
    va_grid = _vector_area(image.resample(v), image.grid_faces())
    assert va_template[2] > 0
    np.testing.assert_allclose(va_grid, va_template, rtol=0, atol=0.01 * np.linalg.norm(va_template))


def test_square_reversed_orientation_gives_same_parametrization(square):
    """A template with normals -z has its rim clockwise: same uv, same grid points."""
    v, f, image = square
    flipped = gi.GeometryImage.build(v, f[:, ::-1], base=(3, 3), levels=5)
    np.testing.assert_allclose(flipped.uv, image.uv, atol=1e-9)
    np.testing.assert_allclose(flipped.resample(v), image.resample(v), atol=1e-9)
