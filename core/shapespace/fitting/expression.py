"""The scan's facial expression: the ICT head's expression shapes as a blendshape term of the fit.

A model trained from an ICT-FaceKit head carries 57 expression shapes
(:attr:`HeadAsset.expression_deltas <shapespace.head.asset.HeadAsset>`),
additive deltas in correspondence with the identity. The joint fit explains
a face as ``identity(s) + sum_k e_k E_k`` with weights ``e_k`` in [0, 1]
(box-bounded) and a small-magnitude, sparsity-favouring prior
``sum_k (mu e_k^2 + lam e_k)`` (``e >= 0``, so the second term is an L1 norm)
so that a neutral scan keeps weights near 0. The deltas are restricted to the
model's vertices once per model (:func:`expression_basis`): the template's
vertices (the head's narrow face) and, for the wavelet model, its grid.

:func:`solve_weights` is the weights' bounded linear least-squares problem
with the shape held (the local model's alternation); the global model solves
weights and identity together (:func:`~shapespace.fitting.global_fit.fit_global_gauss_newton`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: weight ``mu`` of the prior's quadratic part, per unit weight^2, times the shape's size (mm^2)
PRIOR_QUADRATIC = 0.01
#: weight ``lam`` of the prior's linear (L1) part, per unit weight, times the shape's size (mm^2)
PRIOR_LINEAR = 0.01
#: Gauss-Newton iterations of :func:`solve_weights`
WEIGHT_ITERATIONS = 6
#: weight of the scan-to-model term (all its points against all the vertices of the model-to-scan term)
SCAN_WEIGHT = 3.0
#: the scan-to-model term counts a point only by how much farther than this it is from its vertex, mm
SCAN_REACH = 0.5
#: the scan-to-model term pulls the vertices within this many edges of the template's inner openings
#: (eyes, mouth) by SCAN_WEIGHT, the others by SCAN_WEIGHT_ELSEWHERE (negative: all by SCAN_WEIGHT)
OPENING_RINGS = 5
#: weight of the scan-to-model term away from the openings
SCAN_WEIGHT_ELSEWHERE = 1.0


@dataclass
class ExpressionBasis:
    """A model's expression shapes on its own vertices, in the model frame (mm).

    Attributes
    ----------
    names : list of str
        ICT's expression names (E of them).
    template : ndarray (E, n_template, 3)
        The deltas on the template (the head's narrow face), model frame, mm.
    vertices : ndarray (E, n, 3)
        The deltas on the model's vertices (the template for the PCA model,
        the grid for the wavelet model), model frame, mm.
    prior : tuple (mu (E,), lam (E,))
        The prior's weights per shape (mm^2): :data:`PRIOR_QUADRATIC` and
        :data:`PRIOR_LINEAR` times the shape's size ``sum |E_k|^2`` on the
        template (at least the median size), so that the prior shrinks
        every shape's weight alike.
    rim : ndarray (n_template,) bool, optional
        The template's outer rim: no scan-to-model pull there (the scan goes
        on beyond the face).
    scan_reach : float
        The scan-to-model term counts a scan point only beyond this distance
        from its nearest vertex, mm (:data:`SCAN_REACH`).
    scan_weight : float
        Weight of the scan-to-model term
        (:func:`~shapespace.fitting.global_fit.fit_global_gauss_newton`);
        it applies where the vertices are the template's.
    pull : ndarray (n_template,), optional
        The scan-to-model term's weight per vertex, as a fraction of
        ``scan_weight``: 1 within :data:`OPENING_RINGS` edges of the
        template's inner openings (eyes and mouth, where only that term
        sees a closed lid or closed lips), ``SCAN_WEIGHT_ELSEWHERE /
        SCAN_WEIGHT`` elsewhere; None: 1 everywhere.
    """

    names: list
    template: np.ndarray
    vertices: np.ndarray
    prior: tuple = (PRIOR_QUADRATIC, PRIOR_LINEAR)
    rim: np.ndarray | None = None
    scan_weight: float = SCAN_WEIGHT
    scan_reach: float = 0.5
    pull: np.ndarray | None = None

    def on_template(self) -> "ExpressionBasis":
        """The same shapes with the template as the model's vertices (a fit of the template mesh)."""
        return ExpressionBasis(self.names, self.template, self.template, self.prior, self.rim, self.scan_weight,
                               self.scan_reach, self.pull)

    @property
    def count(self) -> int:
        """Expression shapes E."""
        return len(self.names)

    def columns(self) -> np.ndarray:
        """The deltas on the model's vertices as Jacobian columns (n, 3, E), C-contiguous."""
        return np.ascontiguousarray(self.vertices.transpose(1, 2, 0))

    def offset(self, weights, on: str = "vertices") -> np.ndarray:
        """``sum_k e_k E_k`` (n, 3) on the model's vertices (``on="vertices"``) or the template."""
        deltas = self.vertices if on == "vertices" else self.template
        w = np.asarray(weights, dtype=np.float64)
        return np.einsum("e,enj->nj", w, deltas)

    def as_dict(self, weights) -> dict:
        """``{name: weight}`` of every shape (floats)."""
        return {n: float(w) for n, w in zip(self.names, np.asarray(weights, dtype=np.float64))}


def has_expressions(model) -> bool:
    """Whether ``model`` carries a head asset with expression shapes."""
    head = getattr(model, "head_", None)
    return head is not None and len(head.expression_names) > 0


def resolved(option, model) -> str:
    """``FitOptions.expression`` with its default, ``"none"``: the joint fit is asked for (``"fit"``), not
    assumed, because on held-out identities its weights are not yet trustworthy (docs/fitting.md)."""
    if option is None:
        return "none"
    return str(option)


def expression_basis(model) -> ExpressionBasis | None:
    """The model's :class:`ExpressionBasis` (built once and kept on the model), or None without expressions.

    The asset's deltas (asset frame) are taken into the model frame by the
    similarity that maps the asset's neutral narrow face onto the model's
    template mean (the training's Procrustes frame: a scale near 1 and a
    small rotation), then, for a wavelet model, resampled onto its grid
    (the geometry image's linear resampling).
    """
    if not has_expressions(model):
        return None
    cached = model.__dict__.get("_expression_basis")
    if cached is not None:
        return cached
    from ..align.similarity import fit_similarity
    asset = model.head_
    template_mean = getattr(model, "template_mean_", None)
    if template_mean is None:
        template_mean = model.mean_
    to_model = fit_similarity(asset.neutral[asset.face_vertices].astype(np.float64),
                              np.asarray(template_mean, dtype=np.float64))
    linear = to_model.scale * to_model.rotation
    deltas = asset.expression_deltas[:, asset.face_vertices].astype(np.float64)
    template = np.einsum("enj,kj->enk", deltas, linear)
    is_grid = getattr(model, "geometry_image_", None) is not None
    vertices = np.asarray(model.resample(template), dtype=np.float64) if is_grid else template
    size = (template ** 2).sum(axis=(1, 2))
    size = np.maximum(size, np.median(size))
    faces = model.template_faces_ if is_grid else model.faces_
    n_template = len(template_mean)
    basis = ExpressionBasis(list(asset.expression_names), template, vertices,
                            (PRIOR_QUADRATIC * size, PRIOR_LINEAR * size), outer_rim(faces, n_template),
                            SCAN_WEIGHT, SCAN_REACH, None if OPENING_RINGS < 0 else
                            np.where(openings(faces, n_template, OPENING_RINGS), 1.0,
                                     SCAN_WEIGHT_ELSEWHERE / SCAN_WEIGHT))
    model.__dict__["_expression_basis"] = basis
    return basis


def prior_terms(weights, prior):
    """The prior's value, and its additions to Gauss-Newton's ``h`` diagonal and ``g`` at ``weights``.

    For a step ``x`` from ``e``: ``mu |e + x|^2 + lam sum(e + x)`` is
    ``const + mu x^T x + 2 (mu e + lam / 2)^T x``.

    Returns
    -------
    value : float
    h_diag : float
        ``mu`` (added to each weight's diagonal entry).
    g : ndarray (E,)
        ``mu e + lam / 2``.
    """
    mu, lam = prior
    e = np.asarray(weights, dtype=np.float64)
    mu = np.broadcast_to(np.asarray(mu, dtype=np.float64), e.shape)
    lam = np.broadcast_to(np.asarray(lam, dtype=np.float64), e.shape)
    return float((mu * e * e).sum() + (lam * e).sum()), mu, mu * e + 0.5 * lam


def solve_weights(basis: ExpressionBasis, shape, target, tau: float, weights=None, init=None,
                  iterations: int = WEIGHT_ITERATIONS):
    """The expression weights (E,) in [0, 1] with the neutral ``shape`` and the pose held.

    Bounded Gauss-Newton of the weights alone
    (:func:`~shapespace.fitting.global_fit.fit_global_gauss_newton` on a
    :class:`~shapespace.fitting.fitters.base.HeldShape`): each iteration one
    bounded linear least-squares problem (``scipy.optimize.lsq_linear``) of
    the truncated energy (Eq. 12's correspondences within ``tau``), the
    scan-to-model term where ``basis`` is on the template, and the prior.

    Parameters
    ----------
    basis : ExpressionBasis
    shape : ndarray (n, 3)
        The neutral shape on the basis' vertices, in the target's frame (mm).
    target : ScanTarget
        The scan in the same frame.
    tau : float
        Truncation distance in that frame.
    weights : ndarray (n,), optional
        Per-vertex weights of the energy (0: left out).
    init : ndarray (E,), optional
        Starting weights (default 0).
    iterations : int

    Returns
    -------
    ndarray (E,)
    """
    from ..align.similarity import Similarity
    from .fitters.base import HeldShape
    from .global_fit import fit_global_gauss_newton
    _, _, info = fit_global_gauss_newton(HeldShape(shape), target, Similarity.identity(), tau=tau, box=1.0,
                                         iterations=iterations, weights=weights, fit_pose=False,
                                         expression=basis, expression_init=init)
    return info["expression"]


def openings(faces, n: int, rings: int) -> np.ndarray:
    """The vertices (n,) bool within ``rings`` edges of a triangle mesh's inner boundary loops.

    Every boundary loop but the longest (the outer rim, :func:`outer_rim`):
    a face template's eye and mouth openings.
    """
    from ..geometry.surface import border_loops, mesh_edges
    loops = border_loops(faces, n)
    near = np.zeros(n, bool)
    if not loops:
        return near
    rim = max(loops, key=len)
    for loop in loops:
        if loop is not rim:
            near[loop] = True
    edges = mesh_edges(faces)
    for _ in range(int(rings)):
        near[edges[near[edges].any(axis=1)].ravel()] = True
    return near


def outer_rim(faces, n: int) -> np.ndarray:
    """The vertices (n,) bool of the longest boundary loop of a triangle mesh (a face's outer rim)."""
    from ..geometry.surface import border_loops
    loops = border_loops(faces, n)
    rim = np.zeros(n, bool)
    if loops:
        rim[max(loops, key=len)] = True
    return rim
