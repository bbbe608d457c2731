"""Fitting the global PCA model: L-BFGS-B on Eq. 12 with the hyper-box prior as bounds (Sec. 4.3)."""
from __future__ import annotations

import numpy as np
from scipy.optimize import minimize


def fit_global(model, target, tau: float = 10.0, box: float = 1.0, gaussian: float = 0.0,
               max_evals: int = 1000, init=None, weights=None):
    """Minimise the truncated energy over the PCA parameters.

    Parameters
    ----------
    model : PCAModel
    target : ScanTarget
        The scan in the model's frame.
    tau : float
        Truncation distance, mm.
    box : float or None
        Hyper-box prior ``|s_i| <= box * sigma_i`` (Eq. 14) as L-BFGS-B
        bounds; None for no bounds.
    gaussian : float
        Weight ``w`` of an optional Gaussian prior term
        ``w * sum_i (s_i / sigma_i)^2`` (mm^2 per unit Mahalanobis^2), to
        compare with the paper's argument for the hyper-box; 0 disables it.
    max_evals : int
        Energy evaluations allowed (the authors allow 1000).
    init : ndarray (d,), optional
        Starting parameters (zeros: the mean).
    weights : ndarray (n,), optional
        Per-vertex weights of the data term (e.g. 0 to ignore vertices).

    Returns
    -------
    params : ndarray (d,)
    info : dict
        ``energy`` (data term, mm^2), ``evaluations``, ``iterations``,
        ``message``.
    """
    d = model.n_params
    phi = model.components_.reshape(d, -1)          # (d, 3n)
    mean = model.mean_.ravel()
    std = model.std_
    x0 = np.zeros(d) if init is None else np.asarray(init, dtype=np.float64).copy()
    w = None if weights is None else np.asarray(weights, dtype=np.float64)
    evals = {"n": 0}

    def fun(s):
        evals["n"] += 1
        shape = (mean + s @ phi).reshape(-1, 3)
        energy, residual, d2, _ = target.residuals(shape, tau)
        if w is not None:
            energy = float((w * np.minimum(d2, tau * tau)).sum())
            residual = residual * w[:, None]
        grad = 2.0 * (phi @ residual.ravel())
        if gaussian:
            z = s / std
            energy += gaussian * float(z @ z)
            grad = grad + 2.0 * gaussian * z / std
        return energy, grad

    bounds = None if box is None else [(-box * sg, box * sg) for sg in std]
    if bounds is not None:
        x0 = np.clip(x0, -box * std, box * std)
    res = minimize(fun, x0, jac=True, method="L-BFGS-B", bounds=bounds,
                   options={"maxfun": int(max_evals), "maxiter": int(max_evals), "ftol": 1e-10,
                            "gtol": 1e-8, "maxcor": 20})
    params = res.x
    shape = model.reconstruct(params)
    final = target.energy(shape, tau, w)
    return params, {"energy": final, "evaluations": evals["n"], "iterations": int(res.nit),
                    "message": str(res.message)}


def fit_global_with_pose(model, target, tau: float = 10.0, box: float = 1.0, gaussian: float = 0.0,
                         max_evals: int = 1000, init=None, weights=None, max_angle: float = 0.35,
                         max_scale: float = 0.25):
    """Minimise the energy over the PCA parameters and a small similarity jointly.

    The model shape ``x(s)`` is moved by a linearised similarity about the
    mean's centroid ``c``: ``f = (1 + sigma) (x - c) + omega x (x - c) + c + t``
    (7 pose parameters, analytic gradient), so that the pose left by the
    initial alignment is corrected while the shape is fitted. The result is
    projected onto the nearest true similarity (polar decomposition).

    Parameters
    ----------
    model, target, tau, box, gaussian, max_evals, init, weights
        As :func:`fit_global`.
    max_angle : float
        Bound on each rotation-vector component, radians.
    max_scale : float
        Bound on the relative scale change.

    Returns
    -------
    params : ndarray (d,)
    pose : Similarity
        Correction in the model frame (apply it after the model).
    info : dict
    """
    from ..align.similarity import Similarity
    d = model.n_params
    phi = model.components_.reshape(d, -1)
    mean = model.mean_.ravel()
    std = model.std_
    centre = model.mean_.mean(axis=0)
    radius = float(np.sqrt(((model.mean_ - centre) ** 2).sum(1).mean()))
    w = None if weights is None else np.asarray(weights, dtype=np.float64)
    x0 = np.zeros(d + 7)
    if init is not None:
        x0[:d] = init
    evals = {"n": 0}

    def unpack(z):
        return z[:d], z[d:d + 3] / radius, z[d + 3:d + 6], z[d + 6] / radius

    def fun(z):
        evals["n"] += 1
        s, omega, t, sig = unpack(z)
        y = (mean + s @ phi).reshape(-1, 3) - centre
        f = (1.0 + sig) * y + np.cross(omega, y) + centre + t
        energy, residual, d2, _ = target.residuals(f, tau)
        if w is not None:
            energy = float((w * np.minimum(d2, tau * tau)).sum())
            residual = residual * w[:, None]
        g = 2.0 * residual
        gy = (1.0 + sig) * g - np.cross(omega, g)
        grad = np.empty_like(z)
        grad[:d] = phi @ gy.ravel()
        grad[d:d + 3] = np.cross(y, g).sum(axis=0) / radius
        grad[d + 3:d + 6] = g.sum(axis=0)
        grad[d + 6] = float((y * g).sum()) / radius
        if gaussian:
            zs = s / std
            energy += gaussian * float(zs @ zs)
            grad[:d] += 2.0 * gaussian * zs / std
        return energy, grad

    big = np.inf
    bounds = ([(None, None)] * d if box is None else [(-box * sg, box * sg) for sg in std])
    bounds += [(-max_angle * radius, max_angle * radius)] * 3 + [(-big, big)] * 3
    bounds += [(-max_scale * radius, max_scale * radius)]
    bounds = [(lo if lo is None or np.isfinite(lo) else None, hi if hi is None or np.isfinite(hi) else None)
              for lo, hi in bounds]
    if box is not None:
        x0[:d] = np.clip(x0[:d], -box * std, box * std)
    res = minimize(fun, x0, jac=True, method="L-BFGS-B", bounds=bounds,
                   options={"maxfun": int(max_evals), "maxiter": int(max_evals), "ftol": 1e-9,
                            "gtol": 1e-7, "maxcor": 20})
    s, omega, t, sig = unpack(res.x)
    a = (1.0 + sig) * np.eye(3) + np.array([[0, -omega[2], omega[1]], [omega[2], 0, -omega[0]],
                                            [-omega[1], omega[0], 0]])
    u, sv, vt = np.linalg.svd(a)
    rot = u @ vt
    if np.linalg.det(rot) < 0:
        u[:, -1] *= -1
        rot = u @ vt
    scale = float(sv.mean())
    pose = Similarity(scale, rot, centre + t - scale * rot @ centre)
    return s, pose, {"evaluations": evals["n"], "iterations": int(res.nit), "message": str(res.message)}
