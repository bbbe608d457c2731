"""The whole head in Blender (bpy in its own process, as in test_blender_addon.py).

Needs the ICT-FaceKit head data (``../shared/data``) and a bpy interpreter.
"""
import json

import pytest

from conftest import shared_data
from test_blender_addon import bpy_python, read_facts, run_bpy  # noqa: F401  (fixture and helpers)

import shapespace

CHECK_HEAD = __import__("pathlib").Path(__file__).resolve().parent / "blender" / "check_head.py"


@pytest.fixture(scope="module")
def head_inputs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("blender_head")
    head_npz = shared_data("ict-facekit", "ict_head_mm.npz")
    narrow_npz = shared_data("ict-facekit", "ict_narrow_face_mm.npz")
    scan = shared_data("scans", "fran", "fran_cut.vtk")
    ts = shapespace.load_training_set(head_npz, samples=20)
    paths = {"pca": tmp / "pca.npz", "wavelet": tmp / "wavelet.npz", "narrow": tmp / "narrow.npz",
             "glb": tmp / "head.glb", "scan": scan}
    pca = shapespace.PCAModel(n_components=10).fit(ts)
    shapespace.save_model(pca, paths["pca"])
    shapespace.save_model(shapespace.WaveletModel(levels=4).fit(ts), paths["wavelet"])
    shapespace.save_model(shapespace.PCAModel(n_components=5).fit(shapespace.load_training_set(narrow_npz, samples=10)),
                          paths["narrow"])
    shapespace.fit(pca, scan, align="auto", head=True).save_head(paths["glb"])
    paths["coloured_scan"] = _coloured_scan(tmp, ts.head)
    return {k: str(v) for k, v in paths.items()}


def _coloured_scan(tmp, asset):
    """The ICT head's face and scalp with vertex colours (a colour that varies with position)."""
    import numpy as np
    from shapespace.io.meshes import write_ply
    tri = asset.triangles()
    mask = asset.part_mask(("face", "head_and_neck"))
    tri = tri[mask[tri].all(axis=1)]
    used = np.unique(tri)
    remap = np.full(asset.n_vertices, -1)
    remap[used] = np.arange(len(used))
    v = asset.neutral[used].astype(np.float64)
    colour = 0.5 + 0.4 * np.sin(np.stack([v[:, 0] / 40.0, v[:, 1] / 50.0 + 1.0, v[:, 2] / 30.0 + 2.0], axis=1))
    path = tmp / "coloured_head.ply"
    write_ply(path, v, remap[tri], colors=np.round(colour * 255).astype(np.uint8))
    return path


def test_head_in_blender(bpy_python, head_inputs, tmp_path):  # noqa: F811
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps(dict(head_inputs, out=str(tmp_path))))
    proc = run_bpy(bpy_python, [CHECK_HEAD, cfg], tmp_path, timeout=400)
    f = read_facts(proc, tmp_path / "head_facts.json")

    h = f["wavelet_head"]
    assert f["wavelet_objects"] == ["scan", "scan_fit", "scan_head"]
    assert f["wavelet_fit_points_to_head"] == "scan_head"
    assert h["vertices"] == 26719 and h["polygons"] == 26384 and h["quads"] == 25836
    assert h["uv_layers"] == ["UVMap"] and len(h["materials"]) == 14 and h["material_indices"] == list(range(14))
    assert h["vertex_groups"][:2] == ["face", "head_and_neck"] and len(h["vertex_groups"]) == 17
    assert h["shape_keys"][0] == "Basis" and len(h["shape_keys"]) == 58 and "jawOpen" in h["shape_keys"]
    assert h["key_ranges"]["jawOpen"] == [0.0, 1.0]
    looks = h["looks"]                                             # the eyes: a clear cornea, alpha lashes
    assert looks["M_CorneaLeft"]["render_method"] == "BLENDED" and looks["M_CorneaLeft"]["transparent_shadow"]
    assert looks["M_EyeLashes"]["render_method"] == "DITHERED" and not looks["M_EyeLashes"]["backface_culling"]
    assert looks["M_Face"]["render_method"] == "DITHERED" and looks["M_Face"]["backface_culling"]
    weights = f["wavelet_head_info_weights"]                       # the shape keys at the fitted expression
    assert h["key_values"] == pytest.approx({k: v for k, v in weights.items() if v}), (h["key_values"], weights)
    assert 0.005 < f["jaw_open_moves"] < 0.05                     # metres: fran is a metre scan
    assert 0.2 < f["head_extent"] < 0.5                            # a head, in metres
    assert f["head_info"]["skin_vertices_beyond_face"] > 0

    p = f["pca_head"]                                              # ARKit names + identity components
    assert len(p["shape_keys"]) == 1 + 51 + 3 and p["shape_keys"][-3:] == ["PC01", "PC02", "PC03"]
    assert "browInnerUp" in p["shape_keys"] and "PupilDilate_L" not in p["shape_keys"]
    assert p["key_ranges"]["PC01"] == [-3.0, 3.0]

    assert f["narrow_objects"] == ["scan3", "scan3_fit"]          # no head asset: the face fit only
    assert "has no head asset" in f["narrow_refused"]["message"] and f["narrow_refused"]["unchanged"]

    # the scan's vertex colours baked into the head's skin textures, packed into the .blend
    assert f["coloured_scan_attributes"], "Blender's PLY importer read no colours"
    t = f["textured_materials"]
    skin = {k: v for k, v in t.items() if k.rsplit(" ", 1)[-1] in ("M_BackHead", "M_Face")}
    assert sorted(k.rsplit(" ", 1)[-1] for k in t) == sorted(["M_BackHead", "M_Face", "M_IrisLeft", "M_IrisRight",
                                                              "M_EyeLashes", "M_EyeOcclusion"]), t
    assert len(skin) == 2 and all(v["size"] == [2048, 2048] and v["packed"] for v in skin.values()), t
    assert f["coloured_head_info"]["source"] == "vertex colours"
    assert all(0.2 < c < 0.8 for v in skin.values() for c in v["mean"]), t    # the scan's colours, not black

    g = f["glb_head"]                                              # Blender's own glTF importer
    assert f["glb_meshes"] == 13 and g["uv_layers"] and len(g["materials"]) >= 1     # a node per part
    assert g["shape_keys"][0] == "Basis" and len(g["shape_keys"]) > 40 and "eyeBlink_L" in g["shape_keys"]
