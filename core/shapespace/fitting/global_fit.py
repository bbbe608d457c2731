"""Fitting the global PCA model: bounded Gauss-Newton, or L-BFGS-B with the hyper-box prior as bounds (Sec. 4.3).

Both stages minimise one model of the distance of a vertex ``f`` to the scan:
``lam |f - p|^2 + (1 - lam) ((f - p).n)^2`` to its nearest scan point ``p``
with the scan normal ``n`` there (mostly point-to-plane; ``lam =
tangential``, 0.1 by default), truncated at tau^2 as in Eq. 12. With
``tangential=1`` both minimise Eq. 12 itself (the paper's point-to-point
energy); the reported energies are always Eq. 12's.
"""
from __future__ import annotations

import numpy as np
from scipy.optimize import minimize


#: weight of the tangential part of the distance model of both stages
TANGENTIAL = 0.1
#: the joint fit of identity and expression stops when an iteration lowers its objective by less than
#: this fraction (its scan-to-model term keeps changing by a little as the correspondences do)
JOINT_REL_TOL = 1e-3
#: ... and halves a step that made it worse up to this many times before it undoes it and stops
JOINT_HALVINGS = 2
#: the joint fit's hyper-box on the identity is at least this many standard deviations wide: with the
#: expression modelled, a box of 1 (Eq. 14's default) clips held-out identities (about a third of their
#: coefficients lie beyond 1 sigma) and the clipped part leaks into the weights (docs/fitting.md)
JOINT_BOX = 3.0


def fit_global(model, target, tau: float, box: float | None, gaussian: float, max_evals: int, init=None,
               weights=None, pose=None, tangential: float = TANGENTIAL, offset=None):
    """Minimise the truncated energy over the PCA parameters.

    Parameters
    ----------
    model : PCAModel
    target : ScanTarget
        The scan, in the frame into which ``pose`` maps the model.
    tau : float
        Truncation distance, mm (in the target's frame).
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
    pose : Similarity, optional
        Fixed model -> target transform (identity when None).
    tangential : float
        Weight of the tangential part of the distance (see the module
        docstring); 1 minimises Eq. 12 itself.
    offset : ndarray (n, 3), optional
        A fixed displacement of every vertex added to the shape, model frame
        (mm): the fitted expression (:mod:`shapespace.fitting.expression`).

    Returns
    -------
    params : ndarray (d,)
    info : dict
        ``energy`` (Eq. 12, mm^2), ``model_energy`` (the minimised model of
        it), ``evaluations``, ``iterations``, ``message``.
    """
    d = model.n_params
    phi = model.components_.reshape(d, -1)          # (d, 3n)
    mean = model.mean_.ravel()
    if offset is not None:
        mean = mean + np.asarray(offset, dtype=np.float64).ravel()
    std = model.std_
    x0 = np.zeros(d) if init is None else np.asarray(init, dtype=np.float64).copy()
    w = None if weights is None else np.asarray(weights, dtype=np.float64)
    evals = {"n": 0}

    def place(shape):
        return shape if pose is None else pose.apply(shape)

    lam = float(tangential)

    def fun(s):
        evals["n"] += 1
        # matrix-vector products by einsum: a threaded BLAS gemv of this size costs more in thread
        # hand-offs than it computes on a busy machine
        shape = (mean + np.einsum("i,ij->j", s, phi)).reshape(-1, 3)
        energy, residual, d2, idx = target.residuals(place(shape), tau)
        t12 = np.minimum(d2, tau * tau)                 # Eq. 12 at s, kept for the final report
        evals["last"] = (s.copy(), float(t12.sum() if w is None else (w * t12).sum()))
        if lam != 1.0:                     # the same distance model as the Gauss-Newton stage
            inside = d2 < tau * tau
            nrm = np.zeros_like(residual)
            nrm[inside] = target.normals_at(idx[inside])
            rn = np.einsum("ij,ij->i", residual, nrm)
            d2 = np.where(inside, lam * np.einsum("ij,ij->i", residual, residual) + (1.0 - lam) * rn * rn,
                          np.inf)
            residual = lam * residual + (1.0 - lam) * rn[:, None] * nrm
        t = np.minimum(d2, tau * tau)
        energy = float(t.sum() if w is None else (w * t).sum())
        if w is not None:
            residual = residual * w[:, None]
        if pose is not None:       # back to the model frame: s R^T g for each row g
            residual = pose.scale * (residual @ pose.rotation)
        grad = 2.0 * np.einsum("ij,j->i", phi, residual.ravel())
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
    last = evals.get("last")
    if last is not None and np.array_equal(last[0], params):
        final = last[1]                                  # the last evaluation was at the answer
    else:
        shape = model.reconstruct(params)
        final = target.energy(place(shape if offset is None else shape + np.asarray(offset).reshape(-1, 3)),
                              tau, w)
    return params, {"energy": final, "model_energy": float(res.fun), "evaluations": evals["n"],
                    "iterations": int(res.nit), "message": str(res.message)}


def _bounded_normal_solve(h, g, lo, hi):
    """argmin x^T h x - 2 g^T x subject to lo <= x <= hi (h symmetric positive definite).

    The least-squares problem ``||a x - b||`` with ``h = a^T a``, ``g = a^T b``,
    solved through the Cholesky factor of ``h`` (a square system of the
    column count) by bounded-variable least squares.
    """
    from scipy.optimize import lsq_linear
    h = h.copy()
    h[np.diag_indices_from(h)] += 1e-9 * max(float(np.trace(h)) / len(h), 1e-300)
    chol = np.linalg.cholesky(h)
    rhs = np.linalg.solve(chol, g)
    return lsq_linear(chol.T, rhs, bounds=(lo, hi), method="bvls").x


def _normal_equations(phi, flat_phi, gram_all, w, wk, keep, r, nrm, rn, y, pose, tangential):
    """Gauss-Newton's ``h = J^T W J`` (d+7, d+7) and ``g = J^T W r`` (d+7,) without forming J.

    A vertex's Jacobian is ``J_i = [s R phi_i, P_i]``: the shape columns
    (``phi_i`` (3, d), pose scale s and rotation R) and the pose columns
    ``P_i = [-[y_i]x, I, y_i]`` (3, 7: rotation about the centroid,
    translation, scale; ``y_i`` the vertex about the centroid). With the
    metric ``W = t I + (1 - t) n n^T`` (``t = tangential``) and weights
    ``wk`` (0 for vertices left out),
    ``J^T W J = t sum wk J_i^T J_i + (1 - t) sum wk (n_i^T J_i)^T (n_i^T J_i)``,
    where ``sum wk J_i^T J_i`` has the shape block ``s^2 sum wk phi_i^T phi_i``
    (the full sum ``gram_all`` over the weights ``w``, less the vertices left
    out) and needs only products with the 7 pose columns otherwise; the
    normal parts need the rows ``n_i^T J_i`` (d+7,). Building the (k, 3, d+7)
    Jacobian itself cost most of an iteration (gathers and copies).
    """
    d = phi.shape[2]
    sc, rot = float(pose.scale), pose.rotation
    pose_cols = np.concatenate([_skew_rows(y), np.broadcast_to(np.eye(3), (len(y), 3, 3)), y[:, :, None]],
                               axis=2)                                   # (n, 3, 7)
    # products over the vertices as matrix products of (3n, .) blocks (einsum's loops are slower)
    pose_w = (pose_cols * wk[:, None, None]).reshape(-1, 7)               # wk P_i, stacked
    dropped = ~keep & (w > 0)
    if dropped.any():
        out_phi = phi[dropped].reshape(-1, d)
        left_out = np.dot(out_phi.T, out_phi * np.repeat(w[dropped], 3)[:, None])
    else:
        left_out = 0.0
    jtj = np.empty((d + 7, d + 7))
    jtj[:d, :d] = (sc * sc) * (gram_all - left_out)
    jtj[:d, d:] = sc * np.dot(flat_phi.T, np.matmul(rot.T, pose_w.reshape(-1, 3, 7)).reshape(-1, 7))
    jtj[d:, :d] = jtj[:d, d:].T
    jtj[d:, d:] = np.dot(pose_cols.reshape(-1, 7).T, pose_w)
    jtr = np.empty(d + 7)
    jtr[:d] = sc * np.dot(flat_phi.T, ((r @ rot) * wk[:, None]).ravel())
    jtr[d:] = np.dot(pose_w.T, r.ravel())
    # the normal rows n_i^T J_i, scaled by sqrt(wk)
    sw = np.sqrt(wk)
    jn = np.empty((len(y), d + 7))
    jn[:, :d] = sc * np.einsum("nc,ncd->nd", (nrm @ rot) * sw[:, None], phi)
    jn[:, d:] = np.einsum("nc,nci->ni", nrm * sw[:, None], pose_cols)
    h = tangential * jtj + (1.0 - tangential) * np.dot(jn.T, jn)
    g = tangential * jtr + (1.0 - tangential) * np.dot(jn.T, rn * sw)
    return h, g


def _skew_rows(y):
    """Jacobian (n, 3, 3) of ``omega x y`` with respect to omega: ``-[y]x``."""
    z = np.zeros(len(y))
    return -np.stack([np.stack([z, -y[:, 2], y[:, 1]], 1), np.stack([y[:, 2], z, -y[:, 0]], 1),
                      np.stack([-y[:, 1], y[:, 0], z], 1)], 1)


def _gauss_newton_step(basis, wk, keep, r, nrm, rn, f, s, pose, bound, tangential, fit_pose, prior=None,
                       move_scale=None, extra=None):
    """One bounded Gauss-Newton step from the parameters ``s`` (d,) and ``pose``.

    Parameters
    ----------
    basis : tuple
        ``(phi (n, 3, d), flat_phi (3n, d), gram_all (d, d), w (n,))`` of
        :func:`_normal_equations`.
    wk, keep, r, nrm, rn
        The iteration's weights (n,) (0 for vertices left out), kept
        vertices (n,), residuals (n, 3), scan normals (n, 3) and normal
        residuals (n,).
    f : ndarray (n, 3)
        The placed vertices.
    bound : ndarray (d,) or tuple (lo, hi) of them
        The box: ``|s_i| <= bound_i``, or ``lo_i <= s_i <= hi_i``.
    prior : tuple (h_diag (d,), g (d,)), optional
        A quadratic prior's additions to the normal equations' diagonal and
        right-hand side (:func:`~shapespace.fitting.expression.prior_terms`).
    move_scale : ndarray (d,), optional
        A bound of the largest vertex move per unit of each parameter (default 1).
    extra : tuple (w2 (n,), r2 (n, 3), columns (d,) bool), optional
        A further point-to-point term ``sum_i w2_i |f_i + J_i x - (f_i - r2_i)|^2``
        (the scan-to-model term of :func:`_scan_to_model`) in the parameters
        ``columns`` only (the others and the pose do not see it).

    Returns
    -------
    s : ndarray (d,)
    pose : Similarity
    moved : float
        A bound of the largest vertex move, mm.
    """
    from ..align.similarity import Similarity, axis_angle_matrix
    phi, flat_phi, gram_all, w = basis
    d = phi.shape[2]
    centre = (wk[:, None] * f).sum(axis=0) / wk.sum()
    y = f - centre
    h, g = _normal_equations(phi, flat_phi, gram_all, w, wk, keep, r, nrm, rn, y, pose, tangential)
    if extra is not None:
        w2, r2, columns = extra
        rows = np.flatnonzero(w2 > 0)           # the term's few vertices only: the sums are over vertices
        if rows.size:
            sub = np.ascontiguousarray(phi[rows])
            block = sub.reshape(-1, d)
            ws = w2[rows]
            gram2 = np.dot(block.T, block * np.repeat(ws, 3)[:, None])
            zero = np.zeros((rows.size, 3))
            h2, g2 = _normal_equations(sub, block, gram2, ws, ws, np.ones(rows.size, bool), r2[rows], zero,
                                       zero[:, 0], y[rows], pose, 1.0)
            only = np.r_[columns, np.zeros(7, bool)]
            h[np.ix_(only, only)] += h2[np.ix_(only, only)]
            g[only] += g2[only]
    if prior is not None:
        h[np.arange(d), np.arange(d)] += prior[0]
        g[:d] += prior[1]
    lo_s, hi_s = bound if isinstance(bound, tuple) else (-bound, bound)
    lo = np.r_[lo_s - s, np.full(7, -np.inf)]
    hi = np.r_[hi_s - s, np.full(7, np.inf)]
    lo[d:d + 3], hi[d:d + 3] = -0.2, 0.2
    lo[d + 6], hi[d + 6] = -0.2, 0.2
    if not fit_pose:
        lo[d:], hi[d:] = -1e-12, 1e-12
    step = _bounded_normal_solve(h, -g, lo, hi)
    s = np.clip(s + step[:d], lo_s, hi_s)
    omega, t, sig = step[d:d + 3], step[d + 3:d + 6], step[d + 6]
    angle = float(np.linalg.norm(omega))
    rot = axis_angle_matrix(omega / angle, angle) if angle > 0 else np.eye(3)
    delta = Similarity(1.0 + sig, rot, centre + t - (1.0 + sig) * rot @ centre)
    pose = delta.compose(pose)
    radius = float(np.sqrt((y[keep] ** 2).sum(1).max()))
    moved = (np.abs(step[:d]).sum() if move_scale is None else (move_scale * np.abs(step[:d])).sum()) + radius * (angle + abs(sig)) + np.linalg.norm(t)
    return s, pose, moved


def _truncated_residuals(f, target, w, tau):
    """Eq. 12's truncated correspondences of the posed model ``f`` (n, 3) mm, as a Gauss-Newton step uses them.

    Returns ``(nearest, energy, keep, wk, r, nrm, rn)``: the nearest scan
    points ``(d2, idx)``, the truncated energy, the vertices kept (within
    ``tau`` and of weight > 0) and, per vertex and zero where left out, the
    weight (n,), the residual to the nearest scan point (n, 3), its normal
    (n, 3) and the residual along it (n,).
    """
    n = len(f)
    d2, idx = target.nearest(f, bound=tau)
    energy = float((w * np.minimum(d2, tau * tau)).sum())
    keep = (d2 < tau * tau) & (w > 0)
    wk = np.where(keep, w, 0.0)
    r = np.zeros((n, 3))
    r[keep] = f[keep] - target.points[idx[keep]]
    nrm = np.zeros((n, 3))
    nrm[keep] = target.normals_at(idx[keep])
    rn = np.einsum("ni,ni->n", nrm, r)
    return (d2, idx), energy, keep, wk, r, nrm, rn


def _objective(tangential, wk, r, rn) -> float:
    """The linearised objective: ``tangential`` of point-to-point plus the rest of point-to-plane, weighted."""
    return float(tangential * np.einsum("n,ni,ni->", wk, r, r)
                 + (1.0 - tangential) * np.einsum("n,n,n->", wk, rn, rn))


def fit_global_gauss_newton(model, target, pose, tau: float, box: float, iterations: int,
                            tangential: float = TANGENTIAL, init=None,
                            weights=None, tol: float = 1e-3, rel_tol: float = 1e-3,
                            fit_pose: bool = True, expression=None, expression_init=None, scan_tau=None):
    """Shape and pose by bounded Gauss-Newton steps on re-linearised correspondences.

    Each iteration takes every model vertex's nearest scan point and the scan
    normal there, and solves a bounded linear least-squares problem for the
    change of the shape parameters (box bounds, Eq. 14) and of a similarity
    (rotation about the shape's centroid, translation, scale), weighting
    the normal part of each residual by 1 and the tangential part by
    ``tangential`` (a point-to-plane ICP that also fits the shape). Vertices
    farther than ``tau`` are left out, as the truncation of Eq. 12 does. It
    converges in a few iterations where sliding along the surface makes
    plain nearest-neighbour descent slow. A caller may polish the shape with
    :func:`fit_global`, which minimises the same model of the distance (same
    ``tangential``); :func:`shapespace.fit` does not by default. The normal
    equations are formed without the (k, 3, d+7) Jacobian
    (:func:`_normal_equations`), and the last iteration, which only finds
    that the objective stopped falling, builds none; a last step that made
    it worse is undone.

    Parameters
    ----------
    model : PCAModel
    target : ScanTarget
        The scan, in the frame in which ``pose`` places the model.
    pose : Similarity
        Initial model -> target-frame transform.
    tau, box, init, weights
        As :func:`fit_global`.
    iterations : int
        Maximum Gauss-Newton iterations.
    tangential : float
        Weight of the tangential residual (0 = pure point-to-plane).
    tol : float
        Stop when no vertex moves by more than ``tol`` mm in an iteration
        (bounded via the parameter steps).
    rel_tol : float
        Also stop when the linearised objective (with fresh correspondences)
        fell by less than this fraction in the last iteration.
    fit_pose : bool
        Also correct the pose (else only the shape moves).
    expression : ExpressionBasis, optional
        Fit the expression weights too (:mod:`shapespace.fitting.expression`):
        its deltas on the model's vertices are more columns of the same
        bounded problem, each weight in [0, 1], with the basis's prior; the
        identity's box is then at least :data:`JOINT_BOX`.
    expression_init : ndarray (E,), optional
        Starting weights (default 0).
    scan_tau : float, optional
        With ``expression``: the reach of its scan-to-model term
        (:func:`_scan_to_model`; default ``tau``). A closed lid lies up to
        half the eye's height from the open lids' vertices: a fit truncated
        shorter than the eye (the local model's start) still sees it.

    Returns
    -------
    params : ndarray (d,)
    pose : Similarity
    info : dict
        ``expression``: the weights (E,), or None without ``expression``;
        ``iterations``; ``energy``: Eq. 12 (mm^2, weighted) at the
        returned parameters and pose when the last iteration measured it
        there, else None, and ``nearest``: that measurement's nearest scan
        points ``(d2, idx)`` (as :meth:`ScanTarget.nearest` with
        ``bound=tau``), else None; ``initial_energy``: Eq. 12 at ``init``
        and ``pose`` (None when no iteration ran).
    """
    d = model.n_params
    n = model.n_vertices
    phi = np.ascontiguousarray(model.components_.transpose(1, 2, 0))   # (n, 3, d)
    std = model.std_
    if expression is not None:
        box = max(float(box), JOINT_BOX)
    s = np.zeros(d) if init is None else np.clip(np.asarray(init, float), -box * std, box * std)
    w = np.ones(n) if weights is None else np.asarray(weights, float)
    if expression is not None:
        return _joint_gauss_newton(model, target, pose, tau, box, iterations, tangential, s, w, tol,
                                   max(rel_tol, JOINT_REL_TOL), fit_pose, expression, expression_init, phi,
                                   tau if scan_tau is None else float(scan_tau))
    flat_phi = phi.reshape(-1, d)                                        # (3n, d), a view
    # sum_i w_i phi_i^T phi_i (d, d) over every vertex, once: the shape block of J^T J is
    # scale^2 times it (the rotation cancels), less the vertices an iteration leaves out
    gram_all = np.dot(flat_phi.T, flat_phi * np.repeat(w, 3)[:, None])
    it = 0
    last = np.inf
    previous = None              # (s, pose, Eq. 12 energy, nearest points) before the last step
    energy = None                # Eq. 12 at the returned (s, pose), when measured
    nearest = None               # and the nearest scan points (d2, idx) there
    first_energy = None
    for it in range(1, iterations + 1):
        x = model.mean_ + np.einsum("i,inj->nj", s, model.components_)     # reconstruct, without BLAS
        f = pose.apply(x)
        nearest, energy, keep, wk, r, nrm, rn = _truncated_residuals(f, target, w, tau)
        if first_energy is None:
            first_energy = energy
        if keep.sum() < d + 7:
            break
        # the stop test first: the last iteration only measures, it builds no normal equations
        objective = _objective(tangential, wk, r, rn)
        if it > 1 and objective > (1.0 - rel_tol) * last:
            if objective > last:                   # the last step made it worse: undo it
                s, pose, energy, nearest = previous
            break
        last = objective
        previous = (s.copy(), pose, energy, nearest)
        s, pose, moved = _gauss_newton_step((phi, flat_phi, gram_all, w), wk, keep, r, nrm, rn, f, s, pose,
                                            box * std, tangential, fit_pose)
        energy = nearest = None                    # (s, pose) moved since they were measured
        if moved < tol:
            break
    return s, pose, {"iterations": it, "energy": energy, "nearest": nearest, "initial_energy": first_energy,
                     "expression": None}


def _joint_gauss_newton(model, target, pose, tau, box, iterations, tangential, s, w, tol, rel_tol, fit_pose,
                        expression, expression_init, phi, scan_tau):
    """:func:`fit_global_gauss_newton` with the expression weights: identity and expression in one bounded problem.

    The unknowns are ``theta = [s (d), e (E)]``: the identity in its box
    (``|s_i| <= box sigma_i``), the weights in [0, 1]; the expression's
    deltas are further shape columns, its prior is added to the normal
    equations (:func:`~shapespace.fitting.expression.prior_terms`).
    """
    from .expression import prior_terms
    d = model.n_params
    cols = expression.columns()                                          # (n, 3, E)
    k = cols.shape[2]
    phi = np.ascontiguousarray(np.concatenate([phi, cols], axis=2))      # (n, 3, d + E)
    flat_phi = phi.reshape(-1, d + k)
    e = np.zeros(k) if expression_init is None else np.clip(np.asarray(expression_init, float), 0.0, 1.0)
    theta = np.r_[s, e]
    lo_x, hi_x = np.r_[-box * model.std_, np.zeros(k)], np.r_[box * model.std_, np.ones(k)]
    move_scale = np.r_[np.ones(d), np.sqrt((cols ** 2).sum(axis=1)).max(axis=0)]
    gram_all = np.dot(flat_phi.T, flat_phi * np.repeat(w, 3)[:, None])
    it, last, previous, halvings = 0, np.inf, None, 0
    energy = nearest = first_energy = None
    for it in range(1, iterations + 1):
        x = model.mean_ + np.einsum("i,nji->nj", theta, phi)
        f = pose.apply(x)
        nearest, energy, keep, wk, r, nrm, rn = _truncated_residuals(f, target, w, tau)
        if first_energy is None:
            first_energy = energy
        if keep.sum() < d + 7:
            break
        value, h_diag, g_prior = prior_terms(theta[d:], expression.prior)
        extra, value_s2m = _scan_to_model(expression, target, f, w, keep, scan_tau)
        if extra is not None:            # it moves the expression only: the identity and pose are Eq. 12's
            extra = extra + (np.r_[np.zeros(d, bool), np.ones(k, bool)],)
        objective = _objective(tangential, wk, r, rn) + value + value_s2m
        if it > 1 and objective > last and halvings < JOINT_HALVINGS:
            # a step that made it worse: half of it (the scan-to-model term's pairs change fast
            # when lids or lips move a lot, and a full step can overshoot)
            halvings += 1
            theta = 0.5 * (previous[0] + theta)
            pose = previous[1]
            energy = nearest = None
            continue
        if it > 1 and objective > (1.0 - rel_tol) * last:
            if objective > last:
                theta, pose, energy, nearest = previous
            break
        halvings = 0
        last = objective
        previous = (theta.copy(), pose, energy, nearest)
        prior = (np.r_[np.zeros(d), h_diag], np.r_[np.zeros(d), g_prior])
        theta, pose, moved = _gauss_newton_step((phi, flat_phi, gram_all, w), wk, keep, r, nrm, rn, f, theta,
                                                pose, (lo_x, hi_x), tangential, fit_pose, prior, move_scale,
                                                extra)
        energy = nearest = None
        if moved < tol:
            break
    return theta[:d], pose, {"iterations": it, "energy": energy, "nearest": nearest,
                             "initial_energy": first_energy, "expression": theta[d:].copy()}


def _scan_to_model(expression, target, f, w, keep, tau):
    """The scan-to-model term of the joint fit: each scan point near the face pulls its nearest vertex.

    Eq. 12 measures from the model to the scan, which cannot see a scan
    that covers more than the model: closed lids over the eye openings of
    an open-eyed model, closed lips over its mouth opening. Each scan point
    whose nearest vertex (of weight > 0, not on the model's outer rim, where
    the scan goes on beyond the face) is within ``tau`` but farther than
    :attr:`ExpressionBasis.scan_reach` adds ``(|f_j - q| - reach)^2`` (point
    to point, linearised towards ``q`` moved ``reach`` to ``f_j``); summed per vertex that is
    ``c_j |f_j - qbar_j|^2 + const``, with ``c_j`` the vertex's points and
    ``qbar_j`` their mean, scaled by :attr:`ExpressionBasis.scan_weight` times
    the model-to-scan term's vertices over the points counted (all points
    together weigh ``scan_weight`` times the vertices), and each point by
    its vertex's :attr:`ExpressionBasis.pull`: 1 near the eye and mouth
    openings, where a closed lid or closed lips are seen by this term alone,
    less elsewhere, where the term also lets the expression explain what
    the identity cannot.

    Returns
    -------
    extra : tuple (w2 (n,), r2 (n, 3)) or None
        For :func:`_gauss_newton_step` (None: no such term or no points).
    value : float
        The term's value.
    """
    rim, beta = expression.rim, float(expression.scan_weight)
    if rim is None or beta <= 0 or len(rim) != len(f):
        return None, 0.0
    from scipy.spatial import cKDTree
    lo, hi = f.min(axis=0) - tau, f.max(axis=0) + tau
    pts = target.points
    near = np.flatnonzero(np.all((pts >= lo) & (pts <= hi), axis=1))
    dq, jq = cKDTree(f).query(pts[near], distance_upper_bound=tau)
    ok = np.isfinite(dq)
    ok[ok] = ~rim[jq[ok]] & (w[jq[ok]] > 0)
    if not ok.any():
        return None, 0.0
    jq, q, dq = jq[ok], pts[near[ok]], dq[ok]
    # a hinge: a point pulls only by how much farther than `reach` from its vertex it is (within a
    # vertex's share of the surface a point is up to about an edge away, and that is no evidence)
    reach = float(expression.scan_reach)
    far = dq > reach
    if not far.any():
        return None, 0.0
    jq, q, dq = jq[far], q[far], dq[far]
    q = q + (reach / dq)[:, None] * (f[jq] - q)           # the point moved `reach` towards its vertex
    dq = dq - reach
    n = len(f)
    pull = expression.pull
    each = np.ones(len(jq)) if pull is None or len(pull) != n else pull[jq]
    count = np.bincount(jq, each, minlength=n)
    qsum = np.stack([np.bincount(jq, each * q[:, c], minlength=n) for c in range(3)], axis=1)
    scale = beta * max(int(keep.sum()), 1) / int(ok.sum())
    w2 = scale * count
    r2 = np.zeros_like(f)
    has = count > 0
    r2[has] = f[has] - qsum[has] / count[has, None]
    return (w2, r2), float(scale * (each * dq * dq).sum())
