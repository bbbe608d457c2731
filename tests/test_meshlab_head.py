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
    assert out["head_vertices"] == 26719 and out["head_textures"] == 2
    assert ms.mesh_number() == 3
    fit_id = ms.current_mesh_id()
    head = next(m for m in (ms.mesh(i) for i in range(3)) if m.id() not in (scan_id, fit_id))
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
