"""The global PCA model's fitter: bounded Gauss-Newton in the scan frame, L-BFGS-B when asked, then the detail stage.

The model is fitted in the scan frame (mm): shape and pose by bounded
Gauss-Newton on re-linearised correspondences
(:func:`~shapespace.fitting.global_fit.fit_global_gauss_newton`), then, when
asked for, L-BFGS-B on the same model of the distance at that pose
(:func:`~shapespace.fitting.global_fit.fit_global`; the paper's fit when the
Gauss-Newton stage is off).
"""
from __future__ import annotations

import numpy as np

from .base import Fitter, ShapeFit

#: L-BFGS-B's evaluations without a Gauss-Newton stage (the authors' budget)
AUTHORS_MAX_EVALS = 1000
#: L-BFGS-B's evaluations after the Gauss-Newton stage with a Gaussian prior (which only L-BFGS-B minimises)
GAUSSIAN_POLISH_EVALS = 5
#: scales of the automatic alignment's pose that :func:`auto_start_by_energy` tries
AUTO_START_FACTORS = (1.0, 1.03, 0.97)
#: Gauss-Newton iterations of each of those short fits
AUTO_START_ITERATIONS = 3


def lbfgsb_evaluations(max_evals, gauss_newton: int, gaussian: float) -> int:
    """L-BFGS-B's evaluations for the global fit (:attr:`FitOptions.max_evals <shapespace.options.FitOptions>`).

    None: :data:`AUTHORS_MAX_EVALS` without a Gauss-Newton stage (the
    paper's fit), none after it (it minimises the same model of the
    distance, bounded by the same box), :data:`GAUSSIAN_POLISH_EVALS` after
    it with a Gaussian prior.
    """
    if max_evals is None:
        return AUTHORS_MAX_EVALS if gauss_newton <= 0 else (GAUSSIAN_POLISH_EVALS if gaussian else 0)
    return int(max_evals)


def auto_start_by_energy(model, target, transform, tau, box, weights, factors=AUTO_START_FACTORS,
                         iterations=AUTO_START_ITERATIONS):
    """The automatic alignment's pose, or it rescaled by 3 %, whichever a short fit likes best.

    The alignment fits the model's mean, whose best scale differs from the
    face's by a few per cent; from a slightly wrong scale the bounded
    Gauss-Newton fit can settle in a local minimum. Each start gets
    ``iterations`` Gauss-Newton steps and is scored by the truncated energy
    (Eq. 12, ``tau`` mm in the target's frame) there.

    Returns
    -------
    pose : Similarity
        The best start.
    factor : float
        Its scale factor.
    """
    from ...align.similarity import Similarity
    from ..global_fit import fit_global_gauss_newton
    centre = transform.apply(model.mean_.mean(axis=0))
    best = None
    for f in factors:  # three short fits
        start = Similarity(f, np.eye(3), (1.0 - f) * centre).compose(transform)
        params, pose, _ = fit_global_gauss_newton(model, target, start, tau=tau, box=box,
                                                  weights=weights, iterations=iterations)
        e = target.energy(pose.apply(model.reconstruct(params)), tau, weights)
        if best is None or e < best[0]:
            best = (e, start, f)
    return best[1], float(best[2])


class GlobalFitter(Fitter):
    """The fitter of :class:`~shapespace.models.pca.PCAModel` (kind ``"pca"``), in the scan frame."""

    kind = "pca"
    frame = "scan"

    def refine_automatic_pose(self, ctx, pose):
        """With the Gauss-Newton stage on: the best of three scales (:func:`auto_start_by_energy`), ``start_scale``."""
        if ctx.options.gauss_newton <= 0:
            return pose, {}
        pose, factor = auto_start_by_energy(self.model, ctx.target, pose, ctx.tau.scan_mm, ctx.options.box,
                                            ctx.weights)
        return pose, {"start_scale": factor}

    def fit_shape(self, ctx, pose) -> ShapeFit:
        """Gauss-Newton (shape, and the pose unless the alignment is ``"none"``), then L-BFGS-B when asked.

        Energies ``initial`` (at the mean and the alignment), ``lbfgsb`` or
        ``gauss_newton``, and ``final``; stats ``gauss_newton_iterations``
        and ``evaluations``. Progress: ``"global fit"``, 0 to 2.
        """
        from ..global_fit import fit_global, fit_global_gauss_newton
        if self.identity is not None:
            return self._fit_held_identity(ctx, pose)
        model, opts, target, weights = self.model, ctx.options, ctx.target, ctx.weights
        tau = ctx.tau.scan_mm
        energy = ctx.energy
        ctx.report("global fit", 0, 2)
        params, fitted, gn = fit_global_gauss_newton(
            model, target, pose, tau=tau, box=opts.box, weights=weights,
            iterations=opts.gauss_newton, fit_pose=ctx.align != "none", expression=self.expression)
        self.expression_weights = gn["expression"]
        offset = None if self.expression_weights is None else self.expression.offset(self.expression_weights)
        # Eq. 12 at the mean and the alignment: the Gauss-Newton stage's first measurement
        energy["initial"] = gn["initial_energy"] if gn["initial_energy"] is not None else \
            target.energy(pose.apply(model.mean_), tau, weights)
        ctx.report("global fit", 1, 2)
        evals = lbfgsb_evaluations(opts.max_evals, opts.gauss_newton, opts.gaussian)
        nearest = None
        if evals > 0:
            params, info = fit_global(model, target, tau=tau, box=opts.box, gaussian=opts.gaussian,
                                      max_evals=evals, weights=weights, init=params, pose=fitted, offset=offset)
            energy["lbfgsb"] = energy["final"] = info["energy"]
        else:
            info = {"evaluations": 0}
            nearest = gn["nearest"]
            e = gn["energy"]
            shape = model.reconstruct(params)
            energy["gauss_newton"] = energy["final"] = (
                e if e is not None else target.energy(fitted.apply(shape if offset is None else shape + offset),
                                                      tau, weights))
        ctx.stats.update(gauss_newton_iterations=gn["iterations"], evaluations=info["evaluations"])
        ctx.report("global fit", 2, 2)
        return ShapeFit(params, fitted, target, nearest, self.expression_weights)

    def _fit_held_identity(self, ctx, pose) -> ShapeFit:
        """Pose and expression only, the identity of :attr:`identity` (an earlier FitResult) held.

        Bounded Gauss-Newton on the held shape (:class:`~.base.HeldShape`):
        the rigid pose and scale, and the expression weights when fitted.
        """
        from ..global_fit import fit_global_gauss_newton
        from .base import HeldShape
        params = np.asarray(self.identity.params, dtype=np.float64)
        held = HeldShape(self.model.reconstruct(params))
        tau = ctx.tau.scan_mm
        ctx.report("global fit", 0, 1)
        _, fitted, gn = fit_global_gauss_newton(
            held, ctx.target, pose, tau=tau, box=ctx.options.box, weights=ctx.weights,
            iterations=max(int(ctx.options.gauss_newton), 1), fit_pose=ctx.align != "none",
            expression=self.expression)
        self.expression_weights = gn["expression"]
        shape = held.mean_ if self.expression is None else held.mean_ + self.expression.offset(gn["expression"])
        final = gn["energy"] if gn["energy"] is not None else ctx.target.energy(fitted.apply(shape), tau, ctx.weights)
        ctx.energy["initial"] = gn["initial_energy"] if gn["initial_energy"] is not None else final
        ctx.energy["gauss_newton"] = ctx.energy["final"] = final
        ctx.stats.update(gauss_newton_iterations=gn["iterations"], evaluations=0, identity="held")
        ctx.report("global fit", 1, 1)
        return ShapeFit(params, fitted, ctx.target, gn["nearest"], self.expression_weights)

    def detail(self, ctx, shape: ShapeFit, fitted):
        """The detail stage on the model's mesh, placed in the scan frame; no template."""
        from ..detail import detail_displacement
        lengths = ctx.tau.detail(1.0)            # the scan frame
        placed = shape.pose.apply(fitted)
        weights, lips = ctx.weights, self.template_detail_weights()
        if lips is not None:                 # the hidden inner lips follow their neighbours
            weights = lips if weights is None else weights * lips
        moved, info = detail_displacement(placed, self.model.faces_, shape.target, tau=lengths["tau"],
                                          smoothing=lengths["smoothing"], noise_mm=lengths["noise_mm"],
                                          weights=weights, bound=lengths["bound"], nearest=shape.nearest)
        if lips is not None:                 # ... and keep the model fit's shape, as the scan does not see them
            moved[lips == 0] = 0.0
        ctx.energy["detail"] = shape.target.energy(placed + moved, ctx.tau.scan_mm, ctx.weights)
        ctx.stats["detail"] = info
        return shape.pose.inverse().apply(placed + moved), None

    def head_components(self, count: int, pose):
        """The first ``count`` components at one standard deviation, placed by ``pose``'s scale and rotation."""
        model = self.model
        k = min(int(count), model.n_params)
        if k <= 0:
            return None
        steps = [pose.scale * (model.std_[i] * model.components_[i]) @ pose.rotation.T for i in range(k)]
        return steps, [f"PC{i + 1:02d}" for i in range(k)]
