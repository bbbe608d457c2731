"""The local wavelet model's fitter: a global start, coarse-to-fine sampling in the model frame, the detail stage.

The local fit (:func:`~shapespace.fitting.local_fit.fit_local`) measures in
the model frame, where distances are scan distances over the pose's scale.
With ``start="global"`` it starts from a fit of the model's global PCA part
(:attr:`WaveletModel.global_ <shapespace.models.wavelet.WaveletModel>`) and
is pulled towards it; the detail stage runs on the grid, and the template
mesh gets a pass of its own.
"""
from __future__ import annotations

import time

import numpy as np

from .base import Fitter, ShapeFit

#: weight of the local fit's pull towards the global part's fit (``start="global"``; the data rows
#: weigh 1 along the scan normal and 0.1 along the scan)
START_ANCHOR = 3.0
#: truncation of the global part's fit for the start, a fraction of tau: an occluder a few mm in
#: front of the face (glasses, hair) would pull a start truncated at tau
START_TAU = 0.5
#: sweeps of the local fit over each of its 3 coarsest levels from the global start, which has placed
#: the coarse shape already (from the mean: ``local_fit.COARSE_SWEEPS``)
START_SWEEPS = 1


class LocalFitter(Fitter):
    """The fitter of :class:`~shapespace.models.wavelet.WaveletModel` (kind ``"wavelet"``), in the model frame."""

    kind = "wavelet"
    frame = "model"

    def weights(self):
        """0 for the grid points inside the template's filled holes (eyes, mouth), else None (all 1)."""
        mask = getattr(self.model.geometry_image_, "hole_mask", None)
        if mask is None or not np.any(mask):
            return None
        return (~np.asarray(mask, bool).ravel()).astype(np.float64)

    def fit_shape(self, ctx, pose) -> ShapeFit:
        """The global start (when asked for and the model has a global part), then the local fit.

        Records ``stats["start"]``, ``batches``, ``sampled_values``,
        ``seconds_per_level``; energies ``initial``, ``level<k>`` and
        ``final`` (scan mm^2). Progress: ``"level k of 0..L"``, by batches.
        """
        from ..local_fit import COARSE_SWEEPS, fit_local
        if self.identity is not None:
            return self._fit_held_identity(ctx, pose)
        model, opts, stats = self.model, ctx.options, ctx.stats
        init, anchor, sweeps = None, 0.0, COARSE_SWEEPS
        basis, weights_e = self.expression, None
        if opts.start == "global" and getattr(model, "global_", None) is not None:
            init, pose, weights_e = self._global_start(ctx, pose)
            anchor, sweeps = START_ANCHOR, START_SWEEPS
            stats["start"]["coarse_sweeps"] = sweeps
        else:
            stats["start"] = {"from": "mean"}
        scale = pose.scale
        tau = ctx.tau.in_frame(scale)
        target = ctx.target.in_frame(pose.inverse())
        ctx.energy["initial"] = target.energy(model.mean_, tau, ctx.weights) * scale ** 2
        cb = None if ctx.progress is None else (
            lambda done, total, lv, top: ctx.progress(f"level {lv} of 0..{top}", done, total))
        if basis is not None and weights_e is None:
            weights_e = np.zeros(basis.count)
        offset = None if basis is None else basis.offset(weights_e)
        params, info = fit_local(model, target, tau=tau, box=opts.box, samples=int(opts.samples),
                                 max_level=opts.max_level, weights=ctx.weights, progress=cb, init=init,
                                 anchor=anchor, sweeps=sweeps, offset=offset)
        stats.update(batches=info["batches"], sampled_values=info["sampled_values"],
                     seconds_per_level=info["seconds_per_level"])
        for lv, e in enumerate(info["energy_per_level"]):
            ctx.energy[f"level{lv}"] = e * scale ** 2
        ctx.energy["final"] = info["energy"] * scale ** 2
        if basis is not None:
            # the alternation's second half: the weights with the wavelet shape held
            from ..expression import solve_weights
            weights_e = solve_weights(basis.on_template(), model.to_template(model.reconstruct(params)), target,
                                      tau, init=weights_e)
            ctx.energy["final"] = target.energy(model.reconstruct(params) + basis.offset(weights_e), tau,
                                                ctx.weights) * scale ** 2
        self.expression_weights = weights_e
        return ShapeFit(params, pose, target, expression=weights_e)

    def _fit_held_identity(self, ctx, pose) -> ShapeFit:
        """Pose and expression only, the identity of :attr:`identity` (an earlier FitResult) held.

        Bounded Gauss-Newton of the pose (and the expression weights when
        fitted) on the held identity's template shape (no wavelet sampling).
        """
        from ..global_fit import fit_global_gauss_newton
        from .base import HeldShape
        model = self.model
        params = np.asarray(self.identity.params, dtype=np.float64)
        held = HeldShape(model.to_template(model.reconstruct(params)))
        basis = self.expression
        on_template = None if basis is None else basis.on_template()
        _, pose, gn = fit_global_gauss_newton(
            held, ctx.target, pose, tau=ctx.tau.scan_mm, box=ctx.options.box, weights=None,
            iterations=max(int(ctx.options.gauss_newton), 1), fit_pose=ctx.align != "none",
            expression=on_template)
        self.expression_weights = gn["expression"]
        scale = pose.scale
        target = ctx.target.in_frame(pose.inverse())
        tau = ctx.tau.in_frame(scale)
        fitted = ShapeFit(params, pose, target, expression=self.expression_weights)
        e = target.energy(self.reconstruct(fitted), tau, ctx.weights) * scale ** 2
        ctx.energy["initial"] = gn["initial_energy"] if gn["initial_energy"] is not None else e
        ctx.energy["final"] = e
        ctx.stats.update(gauss_newton_iterations=gn["iterations"], identity="held")
        return fitted

    def _global_start(self, ctx, pose):
        """The local fit's start from the global part: parameters (3N,), the pose, the expression weights.

        The global part (a PCA of the template, in the model frame) is fitted
        by the global model's bounded Gauss-Newton stage in the scan frame
        (shape, and the pose unless the alignment is ``"none"``), truncated
        at ``START_TAU`` times tau, so that an occluder in front of the face
        does not pull the start. Its shape is resampled to the grid and
        projected on the wavelet parameters (exact: the transform has full
        rank). Records ``stats["start"]``; with the expression fitted, its
        weights are fitted with the global part's identity (returned, else None).
        """
        from ..global_fit import fit_global_gauss_newton
        t0 = time.perf_counter()
        model, target = self.model, ctx.target
        part = model.global_
        q0 = target.n_queries
        basis = self.expression
        on_template = None if basis is None else basis.on_template()
        params, pose, gn = fit_global_gauss_newton(
            part, target, pose, tau=ctx.tau.fraction(START_TAU), box=ctx.options.box, weights=None,
            iterations=max(int(ctx.options.gauss_newton), 1), fit_pose=ctx.align != "none",
            expression=on_template, scan_tau=ctx.tau.scan_mm)
        init = model.project(model.resample(part.reconstruct(params)))
        ctx.stats["start"] = {"from": "global", "components": int(part.n_params),
                              "gauss_newton_iterations": int(gn["iterations"]),
                              "nn_queries": int(target.n_queries - q0),
                              "seconds": time.perf_counter() - t0}
        return init, pose, gn["expression"]

    def template(self, fitted):
        """The grid fit mapped to the template mesh (:meth:`WaveletModel.to_template`).

        With a fitted expression the neutral grid is mapped and the
        expression added on the template itself: its eyelids and lip line are
        finer than the grid.
        """
        return self._to_template(fitted)

    def _to_template(self, grid):
        offset = self.template_offset()
        if offset is None:
            return self.model.to_template(grid)
        return self.model.to_template(grid - self.expression.offset(self.expression_weights)) + offset

    def detail(self, ctx, shape: ShapeFit, fitted):
        """The detail stage on the grid, then on the template mesh.

        The template's own pass (its eye and mouth openings are real holes,
        which the grid's hole fill is not) adds the fine part to a template
        mapped from a smoother grid displacement (one solve of membrane
        ``DETAIL_GRID_SMOOTHING`` on the grid pass's first data term): the
        grid's fine displacement, interpolated, is wrong at the eyelids and
        lips.
        """
        from ..detail import detail_displacement
        model, target, weights = self.model, shape.target, ctx.weights
        s = shape.pose.scale
        kw = ctx.tau.detail(s)
        smoother = kw.pop("grid_smoothing")
        lips = self.template_detail_weights()
        if lips is not None:                 # the hidden inner lips, resampled to the grid, are not pulled
            on_grid = np.asarray(model.resample(np.repeat(1.0 - lips[:, None], 3, axis=1)))[:, 0] < 0.5
            weights = on_grid.astype(np.float64) if weights is None else weights * on_grid
        moved, info = detail_displacement(fitted, model.geometry_image_.grid_faces(), target,
                                          weights=weights, smoother=smoother, **kw)
        out = fitted + moved
        ctx.energy["detail"] = target.energy(out, ctx.tau.in_frame(s), weights) * s ** 2
        template = self._to_template(fitted + info.pop("smoother"))
        moved_t, info_t = detail_displacement(template, model.template_faces_, target,
                                              weights=self.template_detail_weights(), **kw)
        info["template"] = info_t
        info["nn_queries"] += info_t["nn_queries"]
        info["seconds"] += info_t["seconds"]
        ctx.stats["detail"] = info
        template = template + moved_t
        if lips is not None:                 # ... and keep the model fit's shape, as the scan does not see them
            hidden = lips == 0
            template[hidden] = self._to_template(fitted)[hidden]
        return out, template

    def template_topology(self):
        """The template mesh's triangles and landmarks."""
        return self.model.template_faces_, getattr(self.model, "template_landmarks_", {})
