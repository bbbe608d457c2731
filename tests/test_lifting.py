"""Tests of the linear B-spline lifting wavelets (shapespace.models.lifting)."""
import time

import numpy as np
import pytest

from shapespace.errors import ShapespaceError
from shapespace.models import lifting

CASES = [((2, 2), 1), ((2, 2), 2), ((2, 2), 3), ((2, 2), 4), ((3, 4), 3), ((4, 3), 2), ((5, 7), 6)]


def _random_grid(base, levels, channels, seed=0):
    rows, cols = lifting.grid_shape(base, levels)
    shape = (rows, cols) if channels is None else (rows, cols, channels)
    return np.random.default_rng(seed).normal(scale=10.0, size=shape)


def test_grid_shape_and_paper_counts():
    assert lifting.grid_shape((5, 7), 6) == (193, 129)
    assert lifting.grid_shape((2, 2), 1) == (2, 2)
    counts = lifting.level_counts((5, 7), 6)
    assert counts.tolist() == [35, 82, 308, 1192, 4688, 18592]
    assert counts.sum() == 193 * 129


def test_coefficient_levels_layout():
    lev = lifting.coefficient_levels((3, 4), 3)  # stride 4 at level 0
    assert lev.shape == (13, 9)
    assert np.all(lev[::4, ::4] == 0)
    assert np.all(lev[2::4, ::2] == 1) and np.all(lev[::2, 2::4] == 1)
    assert np.all(lev[1::2, :] == 2) and np.all(lev[:, 1::2] == 2)
    assert np.bincount(lev.ravel()).tolist() == [12, 7 * 5 - 12, 13 * 9 - 7 * 5]


@pytest.mark.parametrize("base,levels", CASES)
@pytest.mark.parametrize("channels", [None, 3])
def test_perfect_reconstruction(base, levels, channels):
    g = _random_grid(base, levels, channels, seed=1)
    c = lifting.forward(g, levels)
    assert c.shape == g.shape
    np.testing.assert_allclose(lifting.inverse(c, levels), g, rtol=0, atol=1e-12)
    # the other way round: arbitrary coefficients synthesise and analyse back
    c2 = _random_grid(base, levels, channels, seed=2)
    np.testing.assert_allclose(lifting.forward(lifting.inverse(c2, levels), levels), c2, rtol=0, atol=1e-12)


def test_inputs_are_not_modified():
    g = _random_grid((3, 4), 3, 3)
    before = g.copy()
    c = lifting.forward(g, 3)
    lifting.inverse(c, 3, max_level=1)
    assert np.array_equal(g, before)


@pytest.mark.parametrize("base,levels", [((3, 4), 4), ((5, 7), 6)])
def test_bilinear_functions_have_zero_details(base, levels):
    """Linear prediction reproduces bilinear data: details vanish exactly."""
    rows, cols = lifting.grid_shape(base, levels)
    v, u = np.mgrid[0:rows, 0:cols].astype(float)
    g = 3.0 + 0.5 * u - 0.25 * v + 0.01 * u * v
    c = lifting.forward(g, levels)
    lev = lifting.coefficient_levels(base, levels)
    np.testing.assert_allclose(c[lev > 0], 0.0, atol=1e-11)
    st = 2 ** (levels - 1)
    np.testing.assert_allclose(c[::st, ::st], g[::st, ::st], atol=1e-11)


def test_truncated_inverse_is_bilinear_interpolation_of_level0():
    base, levels = (3, 4), 4
    c = _random_grid(base, levels, 3, seed=3)
    st = 2 ** (levels - 1)
    coarse = c[::st, ::st]
    rows, cols = lifting.grid_shape(base, levels)
    v, u = np.mgrid[0:rows, 0:cols] / st
    i0 = np.minimum(np.floor(v).astype(int), coarse.shape[0] - 2)
    j0 = np.minimum(np.floor(u).astype(int), coarse.shape[1] - 2)
    fv, fu = (v - i0)[..., None], (u - j0)[..., None]
    expect = ((1 - fv) * (1 - fu) * coarse[i0, j0] + (1 - fv) * fu * coarse[i0, j0 + 1]
              + fv * (1 - fu) * coarse[i0 + 1, j0] + fv * fu * coarse[i0 + 1, j0 + 1])
    np.testing.assert_allclose(lifting.inverse(c, levels, max_level=0), expect, atol=1e-12)


def test_truncated_inverse_drops_finer_levels():
    base, levels = (3, 4), 4
    c = _random_grid(base, levels, 3, seed=4)
    lev = lifting.coefficient_levels(base, levels)
    for k in range(levels):
        cz = c.copy()
        cz[lev > k] = 0.0
        np.testing.assert_allclose(lifting.inverse(c, levels, max_level=k), lifting.inverse(cz, levels), atol=1e-12)
    np.testing.assert_array_equal(lifting.inverse(c, levels, max_level=levels - 1), lifting.inverse(c, levels))


@pytest.mark.parametrize("base,levels", [((2, 2), 3), ((3, 4), 3), ((5, 7), 6)])
def test_matrices_agree_with_transforms(base, levels):
    rows, cols = lifting.grid_shape(base, levels)
    n = rows * cols
    c = _random_grid(base, levels, 3, seed=5)
    S = lifting.synthesis_matrix(base, levels)
    D = lifting.analysis_matrix(base, levels)
    assert S.shape == (n, n) and D.shape == (n, n)
    g = lifting.inverse(c, levels)
    np.testing.assert_allclose(S @ c.reshape(n, 3), g.reshape(n, 3), atol=1e-11)
    np.testing.assert_allclose(D @ g.reshape(n, 3), c.reshape(n, 3), atol=1e-11)


def test_synthesis_matrix_full_size():
    t0 = time.perf_counter()
    S = lifting.synthesis_matrix((5, 7), 6)
    elapsed = time.perf_counter() - t0
    print(f"synthesis_matrix (5,7) L=6: {elapsed:.3f} s, {S.nnz} non-zeros (timing not asserted)")
    assert S.shape == (24897, 24897)
    # every column is a basis function with at least one non-zero, and the sparse product
    # agrees with the lifting transform on a random coefficient field
    c = np.random.default_rng(0).normal(size=(193, 129, 3))
    np.testing.assert_allclose(S @ c.reshape(-1, 3), lifting.inverse(c, 6).reshape(-1, 3), atol=1e-9)


def test_wavelets_have_zero_mean_including_boundary():
    """Under the trapezoid rule every wavelet integrates to 0, scaling functions do not.

    This checks the boundary update weight 1/2: with 1/4 (or 0) the wavelets
    next to the grid boundary would have non-zero mean.
    """
    base, levels = (3, 4), 4
    rows, cols = lifting.grid_shape(base, levels)
    wy, wx = np.ones(rows), np.ones(cols)
    wy[[0, -1]] = wx[[0, -1]] = 0.5
    weights = np.outer(wy, wx).ravel()
    S = lifting.synthesis_matrix(base, levels)
    integrals = S.T @ weights
    lev = lifting.coefficient_levels(base, levels).ravel()
    np.testing.assert_allclose(integrals[lev > 0], 0.0, atol=1e-12)
    assert np.all(integrals[lev == 0] > 0)
    # interior level-0 scaling function: hat of half-width 2**(L-1) in both axes
    assert np.isclose(integrals[lev == 0].max(), (2 ** (levels - 1)) ** 2)


# ---------------------------------------------------------------------------
# support of the basis functions
# ---------------------------------------------------------------------------
def _hat_count(half_width):
    """Non-zero grid points of a hat function of the given half-width (grid steps)."""
    return 2 * half_width - 1


def _wavelet_count(s):
    """Non-zero grid points of a 1D wavelet on a subgrid of spacing ``s`` fine steps.

    Inverse step on a unit detail at odd subgrid index p (interior: both
    even neighbours have update weight 1/4): evens p +- 1 get -1/4, then
    odd p gets 1 + (-1/4 - 1/4)/2 = 3/4 and odds p +- 2 get (0 - 1/4)/2 =
    -1/8; p +- 3 stay 0. Finer levels subdivide linearly, so the function
    is piecewise linear on the subgrid knots with values
    0, -1/8, -1/4, 3/4, -1/4, -1/8, 0 at offsets -3..3: open support of
    6 s fine steps, i.e. 6 s - 1 points, except that the segments from -1/4
    to 3/4 cross zero 1/4 of the way along, which is a fine grid point
    (an exact zero, dyadic arithmetic) when 4 divides s.
    """
    return 6 * s - 1 - (2 if s % 4 == 0 else 0)


def _expected_supports(levels):
    """{(level, kind): count} for interior coefficients; kind in 'scaling', 'xy', 'x', 'y'."""
    out = {(0, "scaling"): _hat_count(2 ** (levels - 1)) ** 2}
    for j in range(1, levels):
        s = 2 ** (levels - 1 - j)
        # detail at (odd col, even row): wavelet along x times the hat of the
        # level-(j-1) subgrid (half-width 2 s) along y; and transposed.
        out[(j, "x")] = _wavelet_count(s) * _hat_count(2 * s)
        out[(j, "y")] = _hat_count(2 * s) * _wavelet_count(s)
        out[(j, "xy")] = _wavelet_count(s) ** 2
    return out


def _central(n, parity, margin):
    """Index with the given parity nearest n//2, at least ``margin`` from both ends."""
    k = n // 2
    if k % 2 != parity:
        k += 1
    assert margin <= k <= n - 1 - margin
    return k


def _interior_index(base, levels, j, kind):
    """Flat grid index of an interior coefficient of level j and given kind."""
    rows, cols = lifting.grid_shape(base, levels)
    st = 2 ** (levels - 1 - j) if j > 0 else 2 ** (levels - 1)
    r_j, c_j = (rows - 1) // st + 1, (cols - 1) // st + 1
    if kind == "scaling":
        r, c = r_j // 2, c_j // 2  # any node off the boundary
    else:
        # odd index: even neighbours must not be boundary evens -> margin 3
        # even index: not a boundary point of subgrid j-1 -> margin 2
        r = _central(r_j, 1, 3) if kind in ("y", "xy") else _central(r_j, 0, 2)
        c = _central(c_j, 1, 3) if kind in ("x", "xy") else _central(c_j, 0, 2)
    return (r * st) * cols + c * st


@pytest.mark.parametrize("base,levels", [((5, 7), 6), ((4, 4), 4)])
def test_interior_support_sizes(base, levels):
    S = lifting.synthesis_matrix(base, levels).tocsc()
    lev = lifting.coefficient_levels(base, levels).ravel()
    rows, cols = lifting.grid_shape(base, levels)
    for (j, kind), expected in _expected_supports(levels).items():
        k = _interior_index(base, levels, j, kind)
        assert lev[k] == j
        column = S[:, k].toarray().ravel()
        assert np.count_nonzero(column) == expected, (j, kind)
        # the support is centred on the coefficient
        ri, ci = np.nonzero(column.reshape(rows, cols))
        assert ri.min() + ri.max() == 2 * (k // cols) and ci.min() + ci.max() == 2 * (k % cols)
        # value at the centre: 1 (hat), 3/4 (wavelet), products of those in 2D
        assert np.isclose(column[k], {"scaling": 1.0, "x": 0.75, "y": 0.75, "xy": 0.5625}[kind])


def test_paper_grid_support_numbers():
    """The derivation, evaluated for the 5 x 7, L = 6 grid (strides 32 .. 1)."""
    sup = _expected_supports(6)
    assert [sup[(0, "scaling")]] + [sup[(j, "x")] for j in range(1, 6)] == [3969, 5859, 1395, 315, 77, 15]
    assert [sup[(j, "xy")] for j in range(1, 6)] == [8649, 2025, 441, 121, 25]


def test_bad_input_raises_one_line_error():
    with pytest.raises(ShapespaceError, match="does not fit"):
        lifting.forward(np.zeros((10, 9, 3)), 3)
    with pytest.raises(ShapespaceError, match="levels"):
        lifting.forward(np.zeros((5, 5)), 0)
    with pytest.raises(ShapespaceError, match="shape"):
        lifting.inverse(np.zeros(5), 1)
    with pytest.raises(ShapespaceError, match="max_level"):
        lifting.inverse(np.zeros((5, 5)), 3, max_level=3)
    with pytest.raises(ShapespaceError, match="base"):
        lifting.grid_shape((1, 5), 2)
