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
