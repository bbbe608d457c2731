"""From a fit to a :class:`~shapespace.head.mesh.Head` in the scan's frame and units."""
from __future__ import annotations

import time

import numpy as np

from .asset import expression_set
from .completion import completer_for
from .mesh import Head


def complete_fit(model, face_mm, target=None, to_target=None, *, tau: float, to_units=1.0, arkit=False,
                 identity_components=None, units="mm", expression_weights=None) -> Head:
    """The whole head of a fit.

    The completion works in the scan's frame in millimetres, where the fitted
    face has its true size (a model trained with scale normalisation leaves
    the face's size to the fit's similarity; ICT's identity modes know how a
    head's size goes with its face's).

    Parameters
    ----------
    model : ShapeModel
        A model with a head asset (:meth:`~shapespace.models.base.ShapeModel.require_head`).
    face_mm : ndarray (n_face, 3)
        The fitted face on the model's template, scan frame, mm.
    target : ScanTarget, optional
        The scan points the fit used, so that the head follows the scan beyond the face.
    to_target : Similarity, optional
        Scan frame (mm) -> the target's frame.
    tau : float
        Truncation distance in the target's frame.
    to_units : float
        Scan units per mm.
    arkit : bool
        ARKit's expression names (see :func:`~shapespace.head.asset.expression_set`).
    identity_components : tuple (steps, names), optional
        Face displacements (k, n_face, 3), scan frame mm, whose whole-head
        versions become ``identity_deltas`` (the global model's components).
    units : str
        The scan's unit.
    expression_weights : dict of str to float, optional
        The scan's fitted expression (ICT names); the head's
        ``expression_weights`` (ARKit's names with ``arkit``: see
        :func:`expression_weight_set`). ``face_mm`` is the neutral face.
    """
    t0 = time.perf_counter()
    asset = model.require_head()
    completer = completer_for(asset)
    done = completer.complete(face_mm, target=target, to_target=to_target, tau=tau)
    vertices = done.vertices * to_units
    # asset-frame deltas (mm) -> scan units: the rigid alignment's rotation back, and the units
    linear = (to_units * done.to_asset.rotation.T).astype(np.float32)
    names, deltas = expression_set(asset, arkit=arkit)
    expr = (deltas.reshape(-1, 3) @ linear.T).reshape(deltas.shape)
    id_names, id_deltas = [], None
    if identity_components is not None and len(identity_components[0]):
        steps, id_names = identity_components
        id_deltas = np.stack([completer.complete_delta(done, step) * to_units for step in steps]).astype(np.float32)
        id_names = list(id_names)
    info = dict(done.info)
    fv = np.asarray(asset.face_vertices)
    if len(fv) and np.array_equal(fv, np.arange(fv[0], fv[0] + len(fv))):
        info["face_vertex_range"] = [int(fv[0]), int(fv[0] + len(fv))]     # the fitted face's vertices
    info["seconds"] = time.perf_counter() - t0
    head = Head(vertices=vertices, polygon_sizes=asset.polygon_sizes, polygon_vertices=asset.polygon_vertices,
                uvs=asset.uvs, polygon_uvs=asset.polygon_uvs, polygon_material=asset.polygon_material,
                material_names=list(asset.material_names),
                parts={n: (int(a), int(b)) for n, (a, b) in zip(asset.part_names, asset.part_ranges)},
                expression_names=names, expression_deltas=expr.astype(np.float32),
                identity_names=id_names, identity_deltas=id_deltas, units=units, info=info)
    head.expression_weights = expression_weight_set(expression_weights or {}, arkit=arkit)
    return head


def expression_weight_set(weights: dict, arkit: bool = False) -> dict:
    """Fitted expression weights (ICT names) as the head's shapes name them (:func:`expression_set`).

    With ``arkit`` the split pairs ``browInnerUp_L/R`` and ``cheekPuff_L/R``
    become ARKit's one shape at the pair's mean weight (its delta is the
    pair's sum, so a symmetric expression is kept exactly), and the shapes
    ARKit has not (``cheekRaiser_L/R``, ``PupilDilate_L/R``) are left out.

    Parameters
    ----------
    weights : dict of str to float
    arkit : bool

    Returns
    -------
    dict of str to float
    """
    from .asset import ARKIT_EXTRAS, ARKIT_MERGED
    weights = {str(k): float(v) for k, v in weights.items()}
    if not arkit:
        return weights
    out = {}
    for name, w in weights.items():
        if name in ARKIT_EXTRAS:
            continue
        target = next((m for m, pair in ARKIT_MERGED.items() if name in pair), None)
        if target is None:
            out[name] = w
        elif all(p in weights for p in ARKIT_MERGED[target]):
            out[target] = float(np.mean([weights[p] for p in ARKIT_MERGED[target]]))
        else:
            out[name] = w
    return out
