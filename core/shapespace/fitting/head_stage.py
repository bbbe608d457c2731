"""The stages after a fit for a model with a head asset: the whole head, then the scan's colours on its UVs."""
from __future__ import annotations

import time
from pathlib import Path

from ..align.similarity import Similarity


def complete_head(ctx, result, head_options) -> None:
    """``result.head``: the fit completed to the model's whole head (:func:`shapespace.head.build.complete_fit`).

    The fitted face (on the template mesh when the model has one, with its
    detail) is completed in the scan frame (mm), following the scan's points
    (the reduced ones for a dense scan) beyond the face within tau. With a
    fitted expression the face is made neutral first (the expression's
    deltas taken off): the head is the neutral identity, and the fitted
    weights are its ``expression_weights``.

    Parameters
    ----------
    ctx : FitContext
        The fit's stages (:func:`shapespace.fitting.pipeline.run`).
    result : FitResult
    head_options : HeadOptions
        Validated.
    """
    from ..head.build import complete_fit
    t = time.perf_counter()
    face = ctx.template if ctx.template is not None else ctx.fitted
    offset = ctx.fitter.template_offset()          # the fitted expression: the head is the neutral identity
    if offset is not None:
        face = face - offset
    pose = ctx.shape.pose
    components = ctx.fitter.head_components(head_options.head_components, pose)
    result.head = complete_fit(ctx.model, pose.apply(face), target=ctx.target, to_target=Similarity.identity(),
                               tau=ctx.tau.scan_mm, to_units=ctx.to_units, arkit=head_options.arkit,
                               identity_components=components, units=ctx.scan.units,
                               expression_weights=ctx.fitter.weights_dict())
    result.head.glb_units, result.head.head_expression = head_options.glb_units, head_options.head_expression
    result.timings["head"] = time.perf_counter() - t


def bake_texture(result, scan, texture, tau_units: float, size: int) -> None:
    """Bake the scan's colours onto ``result.head`` (in place); the head's report says where they came from.

    Parameters
    ----------
    result : FitResult
        With its :attr:`~FitResult.head`.
    scan : path, Scan or ndarray
        The scan as given to the fit (True reads the colours of a scan file).
    texture : True or ColourSource
        Where the colours come from.
    tau_units : float
        tau in the scan's units.
    size : int
        Width and height of each texture, texels.
    """
    t0 = time.perf_counter()
    source, warnings = texture, []
    if texture is True:
        from ..io.scan_colours import read_scan_colours
        source = read_scan_colours(scan, warnings=warnings) if isinstance(scan, (str, Path)) else None
    elif texture is not None:
        warnings = list(getattr(texture, "warnings", None) or [])
    head = result.head
    if source is None:
        head.info["texture"] = no_colour(warnings)
        return
    from ..head.texture import bake
    baked = bake(head, source, tau=tau_units, size=size)
    head.textures = baked["images"]
    head.info["texture"] = baked["info"]
    from ..head.eyes import iris_box, iris_front, scan_iris_colour    # the iris's colour, where the scan shows one
    near, front = 0.2 * tau_units, iris_front(head)
    box = iris_box(head, near, front)
    head.info["iris_colour"] = None if box is None else scan_iris_colour(
        head, *source.samples(n=200_000, bounds=box), near=near, skin=baked["info"].get("mean_colour"),
        front=front)
    if warnings:
        head.info["texture"]["not_read"] = warnings
    result.timings["texture"] = time.perf_counter() - t0


def no_colour(warnings=()) -> str:
    """The head report's ``texture`` line when no scan colour is baked (the skin keeps its flat materials).

    Parameters
    ----------
    warnings : list of str
        What of the scan's colours could not be read
        (:func:`~shapespace.io.scan_colours.read_scan_colours`); none: the scan has no colour.
    """
    if warnings:
        return "none: the scan's colours could not be read (" + "; ".join(warnings) + ")"
    return "none: the scan has no colour (vertex colours or a texture)"
