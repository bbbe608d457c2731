"""``shapespace.fit``: the fit's workflow: the pipeline of stages, then the whole head and its texture."""
from __future__ import annotations

import os
import time

from ..errors import ShapespaceError
from . import pipeline
from .fitters import fit_weights, fitter_for  # noqa: F401  (fit_weights: public name)
from .head_stage import bake_texture, complete_head
from .landmarks import DEFAULT_LANDMARKS  # noqa: F401
from .pipeline import fit_points  # noqa: F401  (public: bench measures a pass over the fit's points)
from .result import FitResult


def fit(model, scan, landmarks=None, *, options=None, head_options=None, progress=None, name=None,
        identity=None, **settings) -> FitResult:
    """Fit a shape model to a scan (paper Sec. 4), and complete it to the whole head when asked.

    Parameters
    ----------
    model : PCAModel or WaveletModel, or str or path
        A model of a kind with a fitter (:data:`shapespace.fitting.fitters.FITTERS`),
        or what the command line takes: a model file (``.npz``) or the name
        of a stored model (``"ict-local"``), loaded by
        :func:`shapespace.store.load_model`.
    scan : path, Scan or ndarray (m, 3)
        Point cloud or mesh (PLY, OBJ, OFF, STL, XYZ/TXT, VTK legacy).
    landmarks : path or ndarray (k, 3) or dict, optional
        Scan landmarks (k >= 3) for a landmark alignment, in the scan's units
        (a file's landmarks in the scan file's units).
    options : FitOptions, optional
        How the fit is made (:class:`shapespace.options.FitOptions`: the
        alignment, ``tau`` in scan mm, the ``box`` prior, the optimisers,
        the detail stage, the wavelet start, the reduction of dense scans).
        Default: the defaults. ``align`` None: landmarks when ``landmarks``
        are given, else automatic.
    head_options : HeadOptions, optional
        The whole-head outputs (:class:`shapespace.options.HeadOptions`:
        ``head``, ``arkit``, ``head_components``, ``texture``,
        ``texture_size``); ``head`` needs a model with a head asset
        (:mod:`shapespace.head.completion`). ``texture`` True reads the
        colours from the scan file; a
        :class:`~shapespace.io.scan_colours.ColourSource` gives them.
    progress : callable(stage, done, total), optional
        Called with the stage's name ("alignment", "global fit",
        "level k of 0..L", "detail", "head") and how much of it is done.
    name : str, optional
        What error messages and the report call an array scan (default
        ``"<array>"``; a file is named by its path).
    identity : FitResult, optional
        An earlier fit of the same model (e.g. a sequence's first or neutral
        frame): its identity (``params``) is held and only the pose and the
        expression (``expression="fit"``, the default with a held identity
        for a model with expressions) are fitted, which costs less than a plain fit. The
        detail stage and the outputs are as usual.
    **settings
        Any field of :class:`FitOptions` or :class:`HeadOptions` by name
        (``tau=5.0``, ``head=True``), over ``options`` and ``head_options``.

    Returns
    -------
    FitResult
        Fitted mesh, landmarks and transform in the scan's own frame and
        units (``result.units``); distances and energies in millimetres;
        ``expression_weights`` the scan's expression (name -> weight in
        [0, 1], empty with ``expression="none"``). The fitted mesh shows
        the expression; ``result.head`` is the neutral head with the weights
        as its ``expression_weights``.

    Raises
    ------
    ShapespaceError
        An option out of range (before any stage runs), a model file or
        name that cannot be loaded, a model kind without a fitter, or an
        input that cannot be fitted.
    TypeError
        A keyword that is no option.
    """
    model = resolve_model(model)
    fitter = fitter_for(model)
    opts, head = fit_options(model, options, head_options, settings)
    expression = opts.expression
    if expression is None and identity is not None:       # a held identity: the frame differs by its expression
        from .expression import has_expressions
        expression = "fit" if has_expressions(model) else None
    fitter.use_expression(expression)
    if identity is not None and fitter.expression is None:
        raise ShapespaceError("identity= holds the identity and fits the expression: it needs expression='fit' "
                              "and a model with ICT expression shapes")
    fitter.identity = held_identity(model, identity)
    result, ctx = pipeline.run(fitter, scan, landmarks, opts, progress=progress, name=name)
    result.expression_weights = fitter.weights_dict()
    result.settings["expression"] = "fit" if fitter.expression is not None else "none"
    if identity is not None:
        result.settings["identity"] = "held"
    if head.head:
        ctx.report("head", 0, 1)
        complete_head(ctx, result, head)
        if head.texture is not False and head.texture is not None:
            bake_texture(result, scan, head.texture, ctx.tau.scan_units, head.texture_size)
        ctx.report("head", 1, 1)
    result.timings["total"] = time.perf_counter() - ctx.t0
    return result


def held_identity(model, identity):
    """``identity`` checked as an earlier fit of ``model`` whose identity a fit may hold (None passes).

    Raises
    ------
    ShapespaceError
        Not a FitResult, or a fit of another kind or parameter count.
    """
    if identity is None:
        return None
    from ..errors import ShapespaceError
    params = getattr(identity, "params", None)
    if not isinstance(identity, FitResult) or params is None:
        raise ShapespaceError(f"identity must be an earlier FitResult, got {type(identity).__name__}")
    if identity.kind != model.kind or params.size != model.n_params:
        raise ShapespaceError(f"identity is a fit of a {identity.kind} model with {params.size} parameters; "
                              f"this {model.kind} model has {model.n_params}")
    return identity


def resolve_model(model):
    """``model`` itself, or the model a file path or store name (str or path) names.

    Raises
    ------
    ShapespaceError
        No such file or stored model, or a file that is no model (one line).
    """
    if isinstance(model, (str, os.PathLike)):
        from ..store import load_model
        return load_model(model)
    return model


def fit_options(model, options=None, head_options=None, settings=None):
    """The validated options of a fit of ``model``: ``options`` and ``head_options`` with ``settings`` over them.

    Parameters
    ----------
    model : ShapeModel
    options : FitOptions, optional
    head_options : HeadOptions, optional
    settings : dict, optional
        Fields of either, by name.

    Returns
    -------
    FitOptions, HeadOptions
        Checked against the model (:meth:`FitOptions.validate`).

    Raises
    ------
    TypeError
        A setting that is a field of neither.
    ShapespaceError
        A value out of range, or an option the model's kind does not take.
    """
    from ..options import FitOptions, HeadOptions
    settings = dict(settings or {})
    head_names = set(HeadOptions.names())
    head_settings = {k: settings.pop(k) for k in list(settings) if k in head_names}
    base = {} if options is None else options.as_dict()
    opts = FitOptions.from_kwargs({**base, **settings})
    head = (head_options or HeadOptions()).replace(**head_settings)
    return opts.validate(model), head.validate(model)
