"""What a fitter is: the part of a fit that depends on the model's kind.

The pipeline (:mod:`shapespace.fitting.pipeline`) reads, reduces and aligns
the scan, then hands the shape fit and the detail stage to the model kind's
:class:`Fitter`, and builds the outputs from what it returns. A fitter never
reads files or writes outputs.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class ShapeFit:
    """A fitter's model fit.

    Attributes
    ----------
    params : ndarray (d,)
        The model's parameters.
    pose : Similarity
        Model frame (mm) -> scan frame (mm).
    target : ScanTarget
        The scan in the frame the fit measured in (:attr:`Fitter.frame`).
    nearest : tuple of ndarray, optional
        ``(d2, idx)``: the fit's last nearest scan points at its answer, in
        ``target``, when it measured them there (the detail stage reuses them).
    expression : ndarray (E,), optional
        The fitted expression weights (:mod:`shapespace.fitting.expression`),
        None when the expression was not fitted; ``params`` is then the
        neutral identity.
    """

    params: np.ndarray
    pose: object
    target: object
    nearest: tuple | None = None
    expression: np.ndarray | None = None


class HeldShape:
    """A fixed shape posing as a model without parameters, for a fit of pose and expression only.

    :func:`~shapespace.fitting.global_fit.fit_global_gauss_newton` fits it
    like a PCA model with no components (``fit(..., identity=RESULT)``).

    Parameters
    ----------
    shape : ndarray (n, 3)
        The held (neutral) shape, model frame, mm.
    """

    n_params = 0

    def __init__(self, shape):
        self.mean_ = np.asarray(shape, dtype=np.float64)
        self.components_ = np.zeros((0,) + self.mean_.shape)
        self.std_ = np.zeros(0)

    @property
    def n_vertices(self) -> int:
        return int(self.mean_.shape[0])

    def reconstruct(self, params=None) -> np.ndarray:
        return self.mean_.copy()


class Fitter:
    """The model kind's part of a fit.

    A subclass sets :attr:`kind` and :attr:`frame` and implements
    :meth:`fit_shape` and :meth:`detail`; the other methods have defaults
    for a kind without a template mesh, hole fill or head components. The
    pipeline calls, in order: :meth:`weights`, :meth:`refine_automatic_pose`
    (automatic alignment only), :meth:`fit_shape`, then :meth:`detail` or
    :meth:`template`, then :meth:`template_topology`; the head stage calls
    :meth:`head_components`.

    Parameters
    ----------
    model : ShapeModel
        A fitted model of this kind.

    Attributes
    ----------
    kind : str
        The model kind (``model.kind``) this fitter fits.
    frame : {"scan", "model"}
        The frame of :attr:`ShapeFit.target`: the scan frame (mm), or the
        model frame, where lengths are scan mm over the pose's scale.
    """

    kind = ""
    frame = "scan"

    def __init__(self, model):
        self.model = model
        #: the expression basis the fit uses (set by :meth:`use_expression`), None: a neutral fit
        self.expression = None
        #: the weights the fit found (set by :meth:`fit_shape`), None without an expression
        self.expression_weights = None
        #: an earlier FitResult whose identity is held (``fit(..., identity=RESULT)``), or None
        self.identity = None

    def use_expression(self, option) -> None:
        """Fit the expression or not: ``FitOptions.expression`` (None: when the model has expressions)."""
        from ..expression import expression_basis, resolved
        self.expression = expression_basis(self.model) if resolved(option, self.model) == "fit" else None

    def reconstruct(self, shape: "ShapeFit") -> np.ndarray:
        """The fitted shape (n, 3), model frame: the model at ``shape.params`` with the expression when fitted."""
        fitted = self.model.reconstruct(shape.params)
        if shape.expression is None or self.expression is None:
            return fitted
        return fitted + self.expression.offset(shape.expression)

    def template_offset(self) -> np.ndarray | None:
        """The fitted expression on the template (n_template, 3), model frame, or None."""
        if self.expression is None or self.expression_weights is None:
            return None
        return self.expression.offset(self.expression_weights, on="template")

    def template_detail_weights(self) -> np.ndarray | None:
        """Weights (n_template,) of the detail stage on the template: 0 on the hidden inner lips, or None.

        On every model that carries the ICT head, its expression fitted or
        not: ICT's lips curl inwards from where they meet to the template's
        mouth opening; that inner surface is not seen by a scan of closed
        lips, whose mesh bridges them, and the detail stage's pull along the
        normal there pushed the lips apart (DemoFace, the store's local
        model: 3.4 mm, 0.9 mm without the stage). Those vertices
        (:func:`inner_lip_vertices`) are not pulled and keep the model fit's
        shape. None for a model without the head (its template need not be
        ICT's).
        """
        if getattr(self.model, "head_", None) is None:
            return None
        template = getattr(self.model, "template_mean_", None)
        faces = getattr(self.model, "template_faces_", None)
        if template is None:
            template, faces = self.model.mean_, self.model.faces_
        cache = self.model.__dict__.get("_template_detail_weights")
        if cache is None:
            cache = np.ones(len(template))
            cache[inner_lip_vertices(template, faces)] = 0.0
            self.model.__dict__["_template_detail_weights"] = cache
        return cache

    def weights_dict(self) -> dict:
        """The fitted expression as ``{name: weight}``, empty without one."""
        if self.expression is None or self.expression_weights is None:
            return {}
        return self.expression.as_dict(self.expression_weights)

    def weights(self) -> np.ndarray | None:
        """Per-vertex energy weights (n,) of the fit (0: a vertex the data must not move), or None for all 1."""
        return None

    def alignment_vertices(self) -> np.ndarray:
        """The model's mean vertices (k, 3) mm that a rigid alignment uses (those of weight > 0)."""
        weights = self.weights()
        mean = self.model.mean_
        return mean if weights is None else mean[weights > 0]

    def refine_automatic_pose(self, ctx, pose):
        """An automatic alignment's pose adjusted for this kind's fit: ``(pose, entries of the report's alignment)``."""
        return pose, {}

    def fit_shape(self, ctx, pose) -> ShapeFit:
        """Fit the model from ``pose`` (model -> scan mm) to ``ctx.target``.

        Records its energies (Eq. 12, scan mm^2) in ``ctx.energy`` (at least
        ``"initial"`` and ``"final"``) and its counts in ``ctx.stats``.
        """
        raise NotImplementedError

    def template(self, fitted: np.ndarray) -> np.ndarray | None:
        """The fit (n, 3) on the model's template mesh (model frame), or None for a model without one."""
        return None

    def detail(self, ctx, shape: ShapeFit, fitted: np.ndarray):
        """The detail stage: ``(fitted (n, 3), template (t, 3) or None)``, model frame, with their displacements.

        Records ``ctx.stats["detail"]`` and ``ctx.energy["detail"]`` (Eq. 12
        after the stage, scan mm^2).
        """
        raise NotImplementedError

    def template_topology(self):
        """``(faces (T, 3), landmarks {name: vertex})`` of the template mesh, or None for a model without one."""
        return None

    def head_components(self, count: int, pose):
        """``(steps, names)``: the face's displacement (k, n_face, 3), scan mm, along ``count`` components, or None."""
        return None


#: a template vertex near the mouth opening is on the hidden inner lip when its normal's forward
#: (+z) part is below this
INNER_LIP_COS = 0.3


def inner_lip_vertices(template, faces, margin: float = 2.0) -> np.ndarray:
    """Template vertices (indices) of the inner lips: near the mouth opening and not facing forward.

    The mouth opening is the template's boundary loop (other than the outer
    rim) lowest in the face (+y up); the inner lips are the vertices within
    the opening's box (``margin`` mm beyond it up and down) in front of its
    deepest point whose normal faces up, down or back (forward part below
    :data:`INNER_LIP_COS`). Empty when the template has no such loop.
    """
    from ...geometry.surface import border_loops, vertex_normals
    v = np.asarray(template, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    inner = border_loops(f, len(v))[:-1]                 # the longest is the outer rim
    if not inner:
        return np.zeros(0, np.int64)
    mouth = min(inner, key=lambda lp: v[lp, 1].mean())
    lo, hi = v[mouth].min(axis=0), v[mouth].max(axis=0)
    box = (v[:, 0] >= lo[0]) & (v[:, 0] <= hi[0]) & (v[:, 1] >= lo[1] - margin) & \
        (v[:, 1] <= hi[1] + margin) & (v[:, 2] >= lo[2])
    normals = vertex_normals(v, f)
    return np.flatnonzero(box & (normals[:, 2] < INNER_LIP_COS))
