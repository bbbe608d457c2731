"""The MeshLab filter's ``head`` option in pymeshlab: the whole head as a layer with per-wedge UVs and textures."""
import numpy as np
import pytest

from conftest import shared_data
from test_meshlab_plugin import pymeshlab  # noqa: F401  (the fixture: the plugin loaded, or skip/fail)

import shapespace


@pytest.fixture(scope="module")
def head_model(tmp_path_factory):
    path = tmp_path_factory.mktemp("ml_head") / "head_pca.npz"
    ts = shapespace.load_training_set(shared_data("ict-facekit", "ict_head_mm.npz"), samples=20)
    shapespace.save_model(shapespace.PCAModel(n_components=10).fit(ts), path)
    return path


def _coloured_scan(path):
    """The ICT head's face and scalp with vertex colours."""
    from shapespace.io.meshes import write_ply
    with np.load(shared_data("ict-facekit", "ict_head_mm.npz"), allow_pickle=False) as d:
        v = d["neutral"].astype(np.float64)
        sizes, corners = d["face_vertex_counts"], d["face_vertex_indices"]
    offsets = np.concatenate([[0], np.cumsum(sizes[:-1])])
    quads = offsets[sizes == 4][:, None] + np.arange(4)
    q = corners[quads]
    q = q[(q < 11248).all(axis=1)]                                    # face and head_and_neck
    tri = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    used = np.unique(tri)
    remap = np.full(len(v), -1)
    remap[used] = np.arange(len(used))
    vv = v[used]
    colour = 0.5 + 0.4 * np.sin(np.stack([vv[:, 0] / 40.0, vv[:, 1] / 50.0 + 1.0, vv[:, 2] / 30.0 + 2.0], axis=1))
    write_ply(path, vv, remap[tri], colors=np.round(colour * 255).astype(np.uint8))
    return path


def test_head_layer(pymeshlab, head_model, tmp_path):  # noqa: F811
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(_coloured_scan(tmp_path / "scan.ply")))
    scan_id = ms.current_mesh_id()
    out = ms.fit_statistical_shape_model(model=str(head_model), head=True)
    assert out["head_vertices"] == 26719 and out["scan_textures"] == 0           # vertex colours, no texture
    assert ms.mesh_number() == 3
    fit_id = ms.current_mesh_id()
    head = next(m for m in (ms.mesh(i) for i in range(3)) if m.id() not in (scan_id, fit_id))
    names = sorted(head.textures())             # the baked skin and the eyes' own textures (iris, lashes)
    assert out["head_textures"] == head.texture_number() == len(names) >= 2, names
    assert any("M_Face" in n for n in names) and any("M_BackHead" in n for n in names), names
    assert ms.current_mesh().vertex_number() == 6706                 # the fit layer stays current
    assert head.has_wedge_tex_coord() and head.face_number() == 52220
    uv = head.wedge_tex_coord_matrix()
    assert uv.shape == (3 * 52220, 2) and 0.0 <= uv.min()
    assert np.mean(uv[:, 0] <= 1.0) > 0.5          # the skin's two UV tiles shifted into the textures' 0..1
    # saved as OBJ: the UVs and the baked textures go with it
    ms.set_current_mesh(head.id())
    ms.save_current_mesh(str(tmp_path / "head.obj"))
    text = (tmp_path / "head.obj").read_text()
    assert text.count("\nvt ") > 20000
    mtl = next(tmp_path.glob("head.obj.mtl"), None) or next(tmp_path.glob("*.mtl"))
    assert "map_Kd" in mtl.read_text()
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert any("M_Face" in p for p in pngs), pngs
    # without head: no head layer, as before
    ms2 = pymeshlab.MeshSet()
    ms2.load_new_mesh(str(tmp_path / "scan.ply"))
    out2 = ms2.fit_statistical_shape_model(model=str(head_model))
    assert ms2.mesh_number() == 2 and "head_vertices" not in out2


def test_head_obj_round_trips_in_pymeshlab(pymeshlab, head_model, tmp_path):  # noqa: F811
    """The CLI's head OBJ read by pymeshlab: quads, and its UVs per wedge."""
    r = shapespace.fit(shapespace.load_model(head_model), shared_data("scans", "fran", "fran_cut.vtk"),
                       align="auto", head=True)
    r.save_head(tmp_path / "h.obj")
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(tmp_path / "h.obj"))
    m = ms.current_mesh()
    assert m.vertex_number() == 26719 and m.has_wedge_tex_coord()
    head = r.head
    tri = head.triangle_corners()
    want = head.uvs[head.polygon_uvs[tri]].reshape(-1, 2)
    got = m.wedge_tex_coord_matrix()
    assert got.shape == want.shape
    # MeshLab splits quads its own way: compare the sets of (vertex, uv) pairs
    faces = m.face_matrix()
    pairs_got = {(int(v), round(float(a), 4), round(float(b), 4)) for v, (a, b) in zip(faces.ravel(), got)}
    pairs_want = {(int(v), round(float(a), 4), round(float(b), 4))
                  for v, (a, b) in zip(head.polygon_vertices[tri].ravel(), want)}
    assert pairs_got == pairs_want


def _closed_eyes_scan(path):
    """The ICT neutral's face and scalp with both eyes closed (eyeBlink_L and _R at 1), and its eyelid vertices.

    Returns the scan's path, the head vertices it holds (scan vertex k is head vertex ``used[k]``) and
    the scan's vertices (mm).
    """
    from shapespace.io.meshes import write_ply
    with np.load(shared_data("ict-facekit", "ict_head_mm.npz"), allow_pickle=False) as d:
        names = list(d["expression_names"])
        v = d["neutral"].astype(np.float64) + d["expression_deltas"][names.index("eyeBlink_L")] \
            + d["expression_deltas"][names.index("eyeBlink_R")]
        sizes, corners = d["face_vertex_counts"], d["face_vertex_indices"]
    offsets = np.concatenate([[0], np.cumsum(sizes[:-1])])
    q = corners[offsets[sizes == 4][:, None] + np.arange(4)]
    q = q[(q < 11248).all(axis=1)]                                    # face and head_and_neck
    tri = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    used = np.unique(tri)
    remap = np.full(len(v), -1)
    remap[used] = np.arange(len(used))
    write_ply(path, v[used], remap[tri])
    return path, used, v[used]


def test_head_layer_expression(pymeshlab, head_model, tmp_path):  # noqa: F811
    """The head layer shows the scan's fitted expression by default; head_expression='neutral' takes it out."""
    import json
    with np.load(shared_data("ict-facekit", "ict_head_mm.npz"), allow_pickle=False) as d:
        names = list(d["expression_names"])
        deltas = d["expression_deltas"].astype(np.float64)
    blink = np.linalg.norm(deltas[names.index("eyeBlink_L")] + deltas[names.index("eyeBlink_R")], axis=1)
    scan, used, scan_v = _closed_eyes_scan(tmp_path / "closed_eyes.ply")
    lids = blink[used] > 2.0                                           # scan vertices the blink moved
    heads, weights = {}, {}
    for mode, expression in (("fitted", "fit"), ("neutral", "fit")):
        ms = pymeshlab.MeshSet()
        ms.load_new_mesh(str(scan))
        before = {ms.mesh(i).id() for i in range(ms.mesh_number())}
        kw = {} if mode == "fitted" else {"head_expression": "neutral"}  # fitted: the filter's default
        fig = ms.fit_statistical_shape_model(model=str(head_model), head=True, expression=expression,
                                             report=str(tmp_path / f"{mode}.json"), **kw)
        head_id = max({ms.mesh(i).id() for i in range(ms.mesh_number())} - before - {ms.current_mesh_id()})
        heads[mode] = ms.mesh(head_id).vertex_matrix()
        weights[mode] = json.loads((tmp_path / f"{mode}.json").read_text())["expression_weights"]
        assert fig["expression_weights"] == weights[mode]                # the MeshSet method returns them too
    assert weights["fitted"] == weights["neutral"]                     # the same fit, two head layers
    w = weights["fitted"]
    print(f"eyeBlink_L {w['eyeBlink_L']:.3f}, eyeBlink_R {w['eyeBlink_R']:.3f}, "
          f"mean of the other {len(w) - 2}: {np.mean([x for k, x in w.items() if not k.startswith('eyeBlink')]):.3f}")
    others = max(x for k, x in w.items() if not k.startswith("eyeBlink"))
    assert min(w["eyeBlink_L"], w["eyeBlink_R"]) > max(0.3, others)   # the closed eyes are what was found
    err = {m: np.linalg.norm(h[used][lids] - scan_v[lids], axis=1) for m, h in heads.items()}
    print(f"closed lids ({lids.sum()} scan vertices): head layer to the scan, median "
          f"{np.median(err['fitted']):.2f} mm fitted, {np.median(err['neutral']):.2f} mm neutral")
    assert np.median(err["fitted"]) < np.median(err["neutral"]) - 1.0  # the fitted head closes its eyes
    # the fitted layer is the neutral one plus exactly the fitted weights' expression shapes (ICT adds them);
    # lengths, as the layers are in the scan's frame (a similarity close to the model's frame here)
    moved = np.linalg.norm(heads["fitted"] - heads["neutral"], axis=1)
    want = np.linalg.norm(np.tensordot(np.array([w.get(n, 0.0) for n in names]), deltas, axes=(0, 0)), axis=1)
    print(f"fitted - neutral layer: max {moved.max():.2f} mm, against the weights' shapes {want.max():.2f} mm")
    assert moved.max() > 1.0 and np.allclose(moved, want, rtol=0.03, atol=0.02)
