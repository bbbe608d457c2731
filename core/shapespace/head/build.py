"""From a fit to a :class:`~shapespace.head.mesh.Head` in the scan's frame and units."""
from __future__ import annotations

import time

import numpy as np

from .asset import expression_set
from .completion import completer_for
from .mesh import Head


def complete_fit(model, face_model, to_scan, target=None, to_target=None, tau=10.0, arkit=False,
                 identity_components=0, units="mm") -> Head:
    """The whole head of a fit.

    Parameters
    ----------
    model : ShapeModel
        A model with a head asset (:meth:`~shapespace.models.base.ShapeModel.require_head`).
    face_model : ndarray (n_face, 3)
        The fitted face on the model's template, model frame (mm).
    to_scan : Similarity
        Model frame -> scan coordinates in scan units (the fit's transform).
    target : ScanTarget, optional
        The scan points the fit used, so that the head follows the scan beyond the face.
    to_target : Similarity, optional
        Model frame -> the target's frame.
    tau : float
        Truncation distance in the target's frame.
    arkit : bool
        ARKit's expression names (see :func:`~shapespace.head.asset.expression_set`).
    identity_components : int
        Global models: the head's change along this many leading components,
        as ``identity_deltas`` (+1 sigma each).
    units : str
        The scan's unit.
    """
    t0 = time.perf_counter()
    asset = model.require_head()
    completer = completer_for(asset)
    done = completer.complete(face_model, target=target, to_target=to_target, tau=tau)
    vertices = to_scan.apply(done.vertices)
    # asset-frame deltas -> scan units: the rigid asset alignment, then the fit's similarity
    linear = to_scan.scale * to_scan.rotation @ done.to_asset.rotation.T
    names, deltas = expression_set(asset, arkit=arkit)
    expr = (deltas.reshape(-1, 3) @ linear.T.astype(np.float32)).reshape(deltas.shape)
    id_names, id_deltas = [], None
    k = min(int(identity_components), getattr(model, "n_params", 0)) if model.kind == "pca" else 0
    if k > 0:
        rows = []
        for i in range(k):
            step = model.std_[i] * model.components_[i]
            rows.append(to_scan.scale * (completer.complete_delta(done, step) @ to_scan.rotation.T))
        id_deltas = np.stack(rows).astype(np.float32)
        id_names = [f"PC{i + 1:02d}" for i in range(k)]
    info = dict(done.info)
    info["seconds"] = time.perf_counter() - t0
    return Head(vertices=vertices, polygon_sizes=asset.polygon_sizes, polygon_vertices=asset.polygon_vertices,
                uvs=asset.uvs, polygon_uvs=asset.polygon_uvs, polygon_material=asset.polygon_material,
                material_names=list(asset.material_names),
                parts={n: (int(a), int(b)) for n, (a, b) in zip(asset.part_names, asset.part_ranges)},
                expression_names=names, expression_deltas=expr.astype(np.float32),
                identity_names=id_names, identity_deltas=id_deltas, units=units, info=info)
