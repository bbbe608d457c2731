"""Linear B-spline lifting wavelets on a regular 2D grid.

This is the linear case of the generalized B-spline wavelets of Bertram et
al. used by the wavelet-PCA model (Brunton et al., section 3.3): a
tensor-product (separable) lifting scheme in the 5/3 (CDF 2,2) form.

Grid convention
---------------
A base size ``(w, h)`` is (columns along x, rows along y) of the coarsest
grid; with ``levels`` = L the full grid has ``rows = (h - 1) * 2**(L-1) + 1``
and ``cols = (w - 1) * 2**(L-1) + 1``. Grid arrays have shape
``(rows, cols)`` or ``(rows, cols, C)``; flattening is row-major (C order),
so grid point ``(i, j)`` has flat index ``i * cols + j``.

Subgrid ``j`` (``j = 0 .. L-1``) is the set of points whose row and column
indices are multiples of the stride ``2**(L-1-j)``; subgrid ``L-1`` is the
full grid. Coefficients are stored in place at grid positions:

* level 0: the ``w * h`` scaling coefficients at the points of subgrid 0;
* level ``j >= 1``: the detail coefficients at the points of subgrid ``j``
  that are not in subgrid ``j - 1``.

1D lifting step (one level, ``n = 2 m + 1`` samples, even samples kept)
-----------------------------------------------------------------------
Forward (analysis)::

    predict:  d[2k+1] = x[2k+1] - (x[2k] + x[2k+2]) / 2
    update:   s[2k]   = x[2k]   + (d[2k-1] + d[2k+1]) / 4     (0 < k < m)
              s[0]    = x[0]    + d[1] / 2
              s[2m]   = x[2m]   + d[2m-1] / 2

The odd-length signal always ends on even samples, so the prediction needs
no boundary rule. The boundary update uses weight 1/2 on the single
neighbouring detail: this is the whole-sample symmetric extension
(``d[-1] = d[1]``) and makes every wavelet have zero mean under the
trapezoid rule, also at the boundary. The inverse undoes the two steps in
reverse order, so reconstruction is exact up to rounding.

One 2D level applies the 1D step along x (every row of the subgrid) and
then along y (every column); the inverse applies y then x.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from shapespace.errors import ShapespaceError

__all__ = [
    "grid_shape",
    "coefficient_levels",
    "level_counts",
    "forward",
    "inverse",
    "synthesis_matrix",
    "analysis_matrix",
]


# --------------------------------------------------------------------------
# shapes and validation
# --------------------------------------------------------------------------
def _check_levels(levels) -> int:
    """Return ``levels`` as an int >= 1 or raise ShapespaceError."""
    if isinstance(levels, bool) or not isinstance(levels, (int, np.integer)):
        raise ShapespaceError(f"levels must be an integer >= 1, got {levels!r}")
    if levels < 1:
        raise ShapespaceError(f"levels must be an integer >= 1, got {levels}")
    return int(levels)


def _check_base(base) -> tuple[int, int]:
    """Return ``base`` as ``(w, h)`` ints >= 2 or raise ShapespaceError."""
    try:
        w, h = (int(b) for b in base)
    except (TypeError, ValueError):
        raise ShapespaceError(f"base must be a pair (w, h) of integers, got {base!r}") from None
    if w < 2 or h < 2:
        raise ShapespaceError(f"base (w, h) must both be >= 2, got {base!r}")
    return w, h


def grid_shape(base, levels) -> tuple[int, int]:
    """Shape of the full grid for a base size and number of levels.

    Parameters
    ----------
    base : (int, int)
        ``(w, h)``: columns along x and rows along y of the coarsest grid.
    levels : int
        Number of levels L >= 1 (L = 1: the base grid itself, no details).

    Returns
    -------
    (rows, cols) : (int, int)
        ``((h - 1) * 2**(L-1) + 1, (w - 1) * 2**(L-1) + 1)``.
    """
    w, h = _check_base(base)
    step = 2 ** (_check_levels(levels) - 1)
    return (h - 1) * step + 1, (w - 1) * step + 1


def _base_from_shape(shape, levels) -> tuple[int, int]:
    """Base ``(w, h)`` of a grid of shape ``(rows, cols)``; raise if none fits."""
    step = 2 ** (levels - 1)
    rows, cols = int(shape[0]), int(shape[1])
    if (rows - 1) % step or (cols - 1) % step or rows < step + 1 or cols < step + 1:
        raise ShapespaceError(
            f"grid of shape ({rows}, {cols}) does not fit {levels} levels: "
            f"rows - 1 and cols - 1 must be positive multiples of {step}"
        )
    return (cols - 1) // step + 1, (rows - 1) // step + 1


def _as_grid(array, levels, name) -> tuple[np.ndarray, bool]:
    """Copy ``array`` to float64 (rows, cols, C); also return whether it was 2D."""
    a = np.asarray(array, dtype=np.float64)
    if a.ndim not in (2, 3):
        raise ShapespaceError(f"{name} must have shape (rows, cols) or (rows, cols, C), got {a.shape}")
    _base_from_shape(a.shape, levels)
    flat = a.ndim == 2
    return (a[:, :, None] if flat else a).copy(), flat


def _axis_levels(n, levels) -> np.ndarray:
    """Level (0 .. L-1) at which each of ``n`` indices along one axis appears."""
    idx = np.arange(n)
    lev = np.full(n, levels - 1, dtype=np.int64)
    for j in range(levels - 2, -1, -1):
        lev[idx % 2 ** (levels - 1 - j) == 0] = j
    return lev


def coefficient_levels(base, levels) -> np.ndarray:
    """Level of the coefficient stored at every grid position.

    Parameters
    ----------
    base : (int, int)
        ``(w, h)`` of the coarsest grid.
    levels : int
        Number of levels L.

    Returns
    -------
    numpy.ndarray, shape (rows, cols), int64
        0 for the scaling coefficients, ``j`` for the details of level j.
    """
    rows, cols = grid_shape(base, levels)
    ly = _axis_levels(rows, levels)
    lx = _axis_levels(cols, levels)
    return np.maximum(ly[:, None], lx[None, :])


def level_counts(base, levels) -> np.ndarray:
    """Number of coefficients per level, shape (L,) int64 (sums to rows*cols)."""
    lev = coefficient_levels(base, levels)
    return np.bincount(lev.ravel(), minlength=_check_levels(levels))


# --------------------------------------------------------------------------
# 1D lifting on axis 0 of a (strided) view, in place
# --------------------------------------------------------------------------
def _predict(a, sign) -> None:
    """``odd += sign * (left even + right even) / 2`` along axis 0, in place."""
    even = a[0::2]
    a[1::2] += sign * 0.5 * (even[:-1] + even[1:])


def _update(a, sign) -> None:
    """``even += sign * update(odd)`` along axis 0 with the boundary rule, in place."""
    even, odd = a[0::2], a[1::2]
    even[1:-1] += sign * 0.25 * (odd[:-1] + odd[1:])
    even[0] += sign * 0.5 * odd[0]
    even[-1] += sign * 0.5 * odd[-1]


def _forward_axis0(a) -> None:
    """One forward 1D lifting level along axis 0 of view ``a`` (in place)."""
    _predict(a, -1.0)
    _update(a, +1.0)


def _inverse_axis0(a) -> None:
    """One inverse 1D lifting level along axis 0 of view ``a`` (in place)."""
    _update(a, -1.0)
    _predict(a, +1.0)


# --------------------------------------------------------------------------
# 2D transforms
# --------------------------------------------------------------------------
def forward(grid, levels) -> np.ndarray:
    """Forward wavelet transform (analysis) of grid values.

    Parameters
    ----------
    grid : array_like, shape (rows, cols) or (rows, cols, C)
        Samples on the full grid (e.g. point coordinates in mm, C = 3).
    levels : int
        Number of levels L; ``rows - 1`` and ``cols - 1`` must be multiples
        of ``2**(L-1)``.

    Returns
    -------
    numpy.ndarray, same shape as ``grid``, float64
        Coefficients stored in place (see the module docstring).
    """
    levels = _check_levels(levels)
    c, flat = _as_grid(grid, levels, "grid")
    for j in range(levels - 1, 0, -1):
        st = 2 ** (levels - 1 - j)
        sub = c[::st, ::st]
        _forward_axis0(sub.swapaxes(0, 1))  # along x (columns)
        _forward_axis0(sub)  # along y (rows)
    return c[:, :, 0] if flat else c


def inverse(coeffs, levels, max_level=None) -> np.ndarray:
    """Inverse wavelet transform (synthesis), optionally truncated.

    Parameters
    ----------
    coeffs : array_like, shape (rows, cols) or (rows, cols, C)
        Coefficients stored in place, as returned by :func:`forward`.
    levels : int
        Number of levels L.
    max_level : int, optional
        Use only levels ``0 .. max_level``; finer details are treated as
        zero (progressive reconstruction). Default: all levels.

    Returns
    -------
    numpy.ndarray, same shape as ``coeffs``, float64
        Grid values.
    """
    levels = _check_levels(levels)
    c, flat = _as_grid(coeffs, levels, "coeffs")
    if max_level is not None:
        if not isinstance(max_level, (int, np.integer)) or not 0 <= max_level < levels:
            raise ShapespaceError(f"max_level must be an integer in 0..{levels - 1}, got {max_level!r}")
        if max_level < levels - 1:
            w, h = _base_from_shape(c.shape, levels)
            c[coefficient_levels((w, h), levels) > max_level] = 0.0
    for j in range(1, levels):
        st = 2 ** (levels - 1 - j)
        sub = c[::st, ::st]
        _inverse_axis0(sub)  # along y (rows)
        _inverse_axis0(sub.swapaxes(0, 1))  # along x (columns)
    return c[:, :, 0] if flat else c


# --------------------------------------------------------------------------
# sparse matrices
# --------------------------------------------------------------------------
def _predict_matrix(n) -> sp.csr_matrix:
    """P (n, n): odd rows get 1/2 of each even neighbour (no identity)."""
    odd = np.arange(1, n, 2)
    rows = np.repeat(odd, 2)
    cols = np.stack([odd - 1, odd + 1], axis=1).ravel()
    return sp.csr_matrix((np.full(rows.size, 0.5), (rows, cols)), shape=(n, n))


def _update_matrix(n) -> sp.csr_matrix:
    """U (n, n): even rows get the update weights of odd neighbours (no identity)."""
    odd = np.arange(1, n, 2)
    rows = np.concatenate([odd - 1, odd + 1])
    cols = np.concatenate([odd, odd])
    vals = np.full(rows.size, 0.25)
    vals[(rows == 0) | (rows == n - 1)] = 0.5
    return sp.csr_matrix((vals, (rows, cols)), shape=(n, n))


def _step_1d(n, inverse_step) -> sp.csr_matrix:
    """One 1D lifting level on ``n`` samples as a sparse (n, n) matrix."""
    eye = sp.identity(n, format="csr")
    P, U = _predict_matrix(n), _update_matrix(n)
    if inverse_step:
        return ((eye + P) @ (eye - U)).tocsr()
    return ((eye + U) @ (eye - P)).tocsr()


def _level_step(base, levels, j, inverse_step) -> sp.csr_matrix:
    """Level-``j`` 2D step as an (N, N) matrix on the full grid.

    The step acts as ``kron(Y, X)`` on the row-major subgrid ``j`` and as
    the identity on all other grid points.
    """
    rows, cols = grid_shape(base, levels)
    st = 2 ** (levels - 1 - j)
    r_j, c_j = (rows - 1) // st + 1, (cols - 1) // st + 1
    step = sp.kron(_step_1d(r_j, inverse_step), _step_1d(c_j, inverse_step), format="coo")
    sub = (np.arange(r_j)[:, None] * st * cols + np.arange(c_j)[None, :] * st).ravel()
    n = rows * cols
    rest = np.setdiff1d(np.arange(n), sub, assume_unique=True)
    r = np.concatenate([sub[step.row], rest])
    c = np.concatenate([sub[step.col], rest])
    v = np.concatenate([step.data, np.ones(rest.size)])
    return sp.csr_matrix((v, (r, c)), shape=(n, n))


def synthesis_matrix(base, levels) -> sp.csr_matrix:
    """Sparse inverse transform ``S`` (the paper's D^-1 of Eq. 9).

    Parameters
    ----------
    base : (int, int)
        ``(w, h)`` of the coarsest grid.
    levels : int
        Number of levels L.

    Returns
    -------
    scipy.sparse.csr_matrix, shape (N, N), N = rows * cols
        ``inverse(c, levels).reshape(N, C) == S @ c.reshape(N, C)`` with
        row-major flattening. Column k is the basis function (scaling or
        wavelet) of the coefficient stored at flat grid index k.

    Notes
    -----
    Built as the chained product of the per-level steps, each the
    Kronecker product of two 1D lifting matrices on its subgrid; exact
    zeros are removed.
    """
    levels = _check_levels(levels)
    rows, cols = grid_shape(base, levels)
    S = sp.identity(rows * cols, format="csr")
    for j in range(1, levels):
        S = _level_step(base, levels, j, True) @ S
    S = S.tocsr()
    S.eliminate_zeros()
    return S


def analysis_matrix(base, levels) -> sp.csr_matrix:
    """Sparse forward transform ``D`` (inverse of :func:`synthesis_matrix`).

    Returns
    -------
    scipy.sparse.csr_matrix, shape (N, N), N = rows * cols
        ``forward(g, levels).reshape(N, C) == D @ g.reshape(N, C)``.
    """
    levels = _check_levels(levels)
    rows, cols = grid_shape(base, levels)
    D = sp.identity(rows * cols, format="csr")
    for j in range(levels - 1, 0, -1):
        D = _level_step(base, levels, j, False) @ D
    D = D.tocsr()
    D.eliminate_zeros()
    return D
