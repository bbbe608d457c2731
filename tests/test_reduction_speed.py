"""The reduced scan's exact distances: the bounded search of the large triangles gives the old answers.

The outputs of a fit to a dense mesh measure every fitted vertex against the whole scan: the small
triangles through the voxels, the large ones (kept outside the voxels) with a
:class:`~shapespace.geometry.triangles.TriangleDistance` that is told the nearest voxel's distance as
an upper bound, so it skips the rows no large triangle can beat. These tests compare that with the
old path (the large triangles' distance for every row, then the minimum) and with a search of all
pairs, on a small synthetic mesh whose triangles range from 0.3 to 6 mm.
"""
import numpy as np
import pytest

from shapespace.fitting.reduction import VoxelIndex, reduce_scan
from shapespace.geometry.triangles import TriangleDistance, Triangles
from shapespace.io.scans import Scan


def graded_mesh():
    """A wavy sheet (mm) whose columns are 0.3 mm apart on one side and 6 mm on the other."""
    x = np.concatenate([np.arange(0.0, 30.0, 0.3), 30.0 + np.cumsum(np.geomspace(0.4, 6.0, 12))])
    y = np.arange(0.0, 40.0, 0.4)
    gx, gy = np.meshgrid(x, y, indexing="ij")
    v = np.column_stack([gx.ravel(), gy.ravel(), (5.0 * np.sin(gx / 9.0) * np.cos(gy / 7.0)).ravel()])
    n = len(y)
    a = (np.arange(len(x) - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    f = np.concatenate([np.column_stack([a, a + n, a + 1]), np.column_stack([a + 1, a + n, a + n + 1])])
    return v, f


def queries(v, rng):
    """Points near the sheet, far from it, on it, and one NaN row."""
    q = v[rng.choice(len(v), 4000)] + rng.normal(scale=0.8, size=(4000, 3))
    q[:200] += rng.normal(scale=40.0, size=(200, 3))
    q[200:300] = v[rng.choice(len(v), 100)]
    q[300] = np.nan
    return q


def brute_force(v, f, q):
    """Distance of each row of ``q`` to the nearest of all triangles (every pair evaluated)."""
    tri = Triangles(v[f])
    out = np.full(len(q), np.nan)
    for i in np.flatnonzero(np.isfinite(q).all(axis=1)):
        out[i] = tri.distance(np.repeat(q[i:i + 1], len(f), axis=0), np.arange(len(f))).min()
    return out


@pytest.fixture(scope="module")
def case():
    v, f = graded_mesh()
    rng = np.random.default_rng(3)
    return v, f, queries(v, rng), rng


def test_bounded_triangle_distance_is_the_minimum_with_the_bound(case):
    """``distance(q, bound)`` is ``min(distance(q), bound)`` to the last bit, whatever the bounds."""
    v, f, q, rng = case
    td = TriangleDistance(v, f[::7])
    full = td.distance(q)
    for bound in (rng.uniform(0.0, 3.0, len(q)), np.full(len(q), 1e6), np.zeros(len(q)), full + 1e-3):
        got = td.distance(q, bound)
        assert np.isnan(got[300])
        assert np.array_equal(np.delete(got, 300), np.delete(np.minimum(full, bound), 300))


def test_reduced_mesh_distances_equal_the_old_path_and_a_full_search(case):
    """The reduced mesh's distances are those of the old code path (bit for bit) and of all pairs."""
    v, f, q, _ = case
    reduced = reduce_scan(Scan(v, f, "mm", 1.0, "graded", False), 1.0, force=True)
    assert reduced is not None and reduced.large_triangles > 100
    new = reduced.distance(q)
    index = reduced.index
    large = TriangleDistance(v, f[_large_faces(v, f, reduced.spacing_mm)])
    # the old path: the large triangles' exact distance for every row, then the smaller of the two
    old = VoxelIndex(index.groups, index.centres, index.reach, index.item_distance, tree=index.tree,
                     extra=lambda p, best: np.minimum(best, large.distance(p))).distance(q)
    assert np.isnan(new[300]) and np.isnan(old[300])
    assert np.array_equal(np.delete(new, 300), np.delete(old, 300))
    rows = np.r_[0:40, 180:220, 290:300, 301:461]              # far, near the cut, on the sheet, near
    assert np.allclose(new[rows], brute_force(v, f, q[rows]), rtol=0, atol=1e-12)


def _large_faces(v, f, h):
    """Indices of the triangles the reduction keeps outside the voxels (radius about the centre > h)."""
    c = v[f]
    return np.flatnonzero(np.linalg.norm(c - c.mean(axis=1)[:, None], axis=2).max(axis=1) > h)
