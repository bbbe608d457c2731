"""The head an artist ships (issue 29 items 1 and 3, issue 30's head outputs): eyes, GLB per glTF 2.0, OBJ.

The heads here are ICT-FaceKit's own (``../shared/data/ict-facekit``) as a
:class:`~shapespace.head.mesh.Head`, without a fit: what is checked is how a
head is written, which does not depend on the fit. Khronos' glTF-Validator
runs under node from ``$SHAPESPACE_GLTF_VALIDATOR_DIR/node_modules`` (CI
installs the npm package ``gltf-validator`` there); Blender's glTF importer
runs in a bpy interpreter (``SHAPESPACE_BLENDER_PYTHON``).
"""
import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from conftest import shared_data

from shapespace.errors import ShapespaceError
from shapespace.head import eyes
from shapespace.io.head_files import node_groups, write_head

HERE = Path(__file__).resolve().parent
VALIDATE = HERE / "gltf_validate.js"


def _skip_or_fail(reason):
    if os.environ.get("SHAPESPACE_CI") == "1":
        pytest.fail(reason + " (SHAPESPACE_CI=1 requires it)")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def asset():
    from shapespace.data.ict import load_ict_head_npz
    return load_ict_head_npz(shared_data("ict-facekit", "ict_head_mm.npz"))


def _head(asset, units="mm", weights=None, rotate=False):
    from shapespace.head.mesh import Head
    scale = {"mm": 1.0, "m": 1e-3}[units]
    v = asset.neutral.astype(np.float64)
    d = asset.expression_deltas
    if rotate:                  # a scan frame: the head turned 30 degrees about y
        c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
        r = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        v, d = v @ r.T, (d.reshape(-1, 3) @ r.T).reshape(d.shape).astype(np.float32)
    return Head(vertices=v * scale, polygon_sizes=asset.polygon_sizes, polygon_vertices=asset.polygon_vertices,
                uvs=asset.uvs, polygon_uvs=asset.polygon_uvs, polygon_material=asset.polygon_material,
                material_names=list(asset.material_names),
                parts={n: (int(a), int(b)) for n, (a, b) in zip(asset.part_names, asset.part_ranges)},
                expression_names=list(asset.expression_names), expression_deltas=d * scale, units=units,
                expression_weights=dict(weights or {}))


@pytest.fixture(scope="module")
def head(asset):
    return _head(asset, weights={"eyeBlink_L": 0.8, "mouthSmile_L": 0.5})


def _glb(path):
    data = Path(path).read_bytes()
    n = int.from_bytes(data[12:16], "little")
    return json.loads(data[20:20 + n])


def _accessor(path, gltf, index):
    """A plain (non-sparse) accessor's values from the GLB's binary chunk."""
    data = Path(path).read_bytes()
    n = int.from_bytes(data[12:16], "little")
    blob = data[20 + n + 8:]
    acc = gltf["accessors"][index]
    view = gltf["bufferViews"][acc["bufferView"]]
    width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3}[acc["type"]]
    dtype = {5126: np.float32, 5125: np.uint32}[acc["componentType"]]
    return np.frombuffer(blob, dtype, acc["count"] * width, view["byteOffset"]).reshape(acc["count"], width)


# ------------------------------------------------------------------ eyes
def test_the_cornea_is_split_off_the_sclera_in_front_of_the_iris(asset, head):
    names = asset.material_names
    assert names[-2:] == ["M_CorneaLeft", "M_CorneaRight"]
    offsets = head.polygon_offsets()
    for side in ("Left", "Right"):
        centre, axis = eyes.eye_axis(head, f"M_Sclera{side}")
        shell = np.flatnonzero(np.isin(asset.polygon_material, [names.index(f"M_Sclera{side}"),
                                                                names.index(f"M_Cornea{side}")]))
        mid = np.array([head.vertices[head.polygon_vertices[offsets[p]:offsets[p] + head.polygon_sizes[p]]].mean(0)
                        for p in shell])
        d = mid - centre
        angle = np.degrees(np.arccos(d @ axis / np.linalg.norm(d, axis=1)))
        cornea = asset.polygon_material[shell] == names.index(f"M_Cornea{side}")
        # nothing opaque of the outer shell in front of the iris disc (30 degrees), no cornea beyond the limbus
        assert cornea[angle < eyes.IRIS_DEGREES].all()
        assert not cornea[angle > 45].any()
        assert 200 < cornea.sum() < 330
    assert eyes.LOOKS["M_CorneaLeft"].alpha == "BLEND" and eyes.LOOKS["M_CorneaLeft"].colour[3] < 0.2


def test_iris_texture_pupil_iris_sclera_by_angle(head):
    img = eyes.iris_texture(head, "M_IrisLeft", colour=(0.2, 0.4, 0.6), size=256)
    idx, xyz, *_ = eyes._texels(head, "M_IrisLeft", 256)
    centre, axis = eyes.eye_axis(head, "M_ScleraLeft")
    d = xyz - centre
    angle = np.degrees(np.arccos(np.clip(d @ axis / np.linalg.norm(d, axis=1), -1, 1)))
    front = (d @ axis) > 0
    px = img.reshape(-1, 3)[idx].astype(float)
    pupil = px[front & (angle < 6)]
    iris = px[front & (angle > 14) & (angle < 24)]
    white = px[front & (angle > 34) & (angle < 60)]
    assert pupil.mean() < 15
    assert iris[:, 2].mean() > iris[:, 0].mean() + 30 and 60 < iris.mean() < 200      # the colour asked for, blue
    assert iris.std(axis=0).mean() > 5                                                  # fibres, not flat
    assert white.min() > 180
    assert eyes.eye_textures(head)["M_IrisLeft"][..., 0].mean() > eyes.eye_textures(head)["M_IrisLeft"][..., 2].mean()


def test_iris_colour_from_the_scan_where_plausible(head):
    """The scan's colour over the corneas becomes the iris's; a bright one (lids, a flash) does not."""
    rng = np.random.default_rng(0)
    offsets = head.polygon_offsets()
    polys = np.flatnonzero(np.isin(head.polygon_material, [head.material_names.index("M_CorneaLeft"),
                                                           head.material_names.index("M_CorneaRight")]))
    eye = np.concatenate([head.polygon_vertices[offsets[q]:offsets[q] + 4] for q in polys])
    skin = np.arange(*head.parts["face"])
    points = np.concatenate([head.vertices[eye], head.vertices[skin]]) + rng.normal(0, 0.2, (len(eye) + len(skin), 3))
    colours = np.concatenate([np.tile([0.2, 0.3, 0.5], (len(eye), 1)), np.tile([0.8, 0.6, 0.5], (len(skin), 1))])
    got = eyes.scan_iris_colour(head, points, colours, near=2.0, skin=(0.8, 0.6, 0.5))
    np.testing.assert_allclose(got, [0.2, 0.3, 0.5], atol=0.02)
    assert eyes.scan_iris_colour(head, points, np.full_like(colours, 0.8), near=2.0, skin=(0.8, 0.6, 0.5)) is None
    assert eyes.scan_iris_colour(head, head.vertices[skin][:50] + 40.0, colours[:50], near=2.0) is None
    from dataclasses import replace
    blue = eyes.eye_textures(replace(head, info={"iris_colour": got}))["M_IrisLeft"]
    assert blue[..., 2].mean() > blue[..., 0].mean()


def test_lash_cards_have_alpha_strands_root_opaque_tips_clear(head):
    img = eyes.lash_texture(head, size=512)
    assert img.shape == (512, 512, 4)
    idx, *_ = eyes._texels(head, "M_EyeLashes", 512)
    alpha = img[..., 3].reshape(-1)[idx]
    assert 0.15 < np.mean(alpha >= 128) < 0.7                 # strands and gaps, not an opaque card
    assert np.mean(alpha == 0) > 0.25
    assert img[..., :3].reshape(-1, 3)[idx][alpha > 128].mean() < 30      # dark strands
    # along a card (rows), opaque near the root, clear near the tip
    rows = idx // 512
    covered = np.unique(rows)
    first = covered[: np.flatnonzero(np.diff(covered) > 1)[0] + 1]           # the first card's rows
    top, bottom = first[: len(first) // 4], first[-len(first) // 4:]
    a = img[..., 3]
    assert abs(a[top].mean() - a[bottom].mean()) > 40


# ------------------------------------------------------------------ GLB
def test_glb_parts_metres_normals_targets_weights(head, tmp_path):
    write_head(tmp_path / "h.glb", head)
    gltf = _glb(tmp_path / "h.glb")
    root = next(n for n in gltf["nodes"] if n["name"] == "head")
    assert gltf["scenes"][0]["nodes"] == [gltf["nodes"].index(root)]
    parts = [gltf["nodes"][c]["name"] for c in root["children"]]
    assert parts[0] == "face_and_head" and {"teeth", "gums_and_tongue", "eyeball_left", "eyeball_right",
                                            "eyelashes_left", "eyelashes_right", "eye_occlusion_left"} <= set(parts)
    assert len(parts) == 13
    lo = np.min([gltf["accessors"][m["primitives"][0]["attributes"]["POSITION"]]["min"] for m in gltf["meshes"]], 0)
    hi = np.max([gltf["accessors"][m["primitives"][0]["attributes"]["POSITION"]]["max"] for m in gltf["meshes"]], 0)
    assert 0.15 < (hi - lo).max() < 0.4                         # metres: a head, not 366 m
    skin = gltf["meshes"][0]
    normals = _accessor(tmp_path / "h.glb", gltf, skin["primitives"][0]["attributes"]["NORMAL"])
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    for mesh in gltf["meshes"]:
        names = mesh.get("extras", {}).get("targetNames", [])
        assert all(len(p.get("targets", [])) == len(names) for p in mesh["primitives"])
        if names:
            w = dict(zip(names, mesh["weights"]))
            assert all(w[n] == pytest.approx(head.expression_weights.get(n, 0.0)) for n in names)
    by_name = {m["name"]: m.get("extras", {}).get("targetNames", []) for m in gltf["meshes"]}
    assert "jawOpen" in by_name["teeth"] and "jawOpen" in by_name["face_and_head"]
    assert "eyeBlink_L" in by_name["eyelashes_left"] and "eyeBlink_R" not in by_name["eyelashes_left"]
    assert by_name["eyeball_left"] == ["PupilDilate_L"]                  # only what moves a part is its target
    looks = {m["name"]: m for m in gltf["materials"]}
    assert looks["M_CorneaLeft"]["alphaMode"] == "BLEND" and looks["M_EyeLashes"]["alphaMode"] == "MASK"
    assert looks["M_EyeLashes"]["doubleSided"] and looks["M_EyeOcclusion"]["alphaMode"] == "BLEND"
    textured = {m["name"] for m in gltf["materials"] if "baseColorTexture" in m["pbrMetallicRoughness"]}
    assert {"M_IrisLeft", "M_IrisRight", "M_EyeLashes"} <= textured
    # millimetres when asked; the neutral positions whatever the weights
    write_head(tmp_path / "mm.glb", head, glb_units="mm")
    mm = _glb(tmp_path / "mm.glb")
    pos = mm["accessors"][mm["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]
    metres = gltf["accessors"][skin["primitives"][0]["attributes"]["POSITION"]]
    np.testing.assert_allclose(pos["max"], np.array(metres["max"]) * 1000, rtol=1e-5)


def test_glb_of_a_metre_scan_is_in_metres_too(asset, tmp_path):
    write_head(tmp_path / "h.glb", _head(asset, units="m"))
    gltf = _glb(tmp_path / "h.glb")
    acc = gltf["accessors"][gltf["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]
    assert 0.15 < max(np.array(acc["max"]) - acc["min"]) < 0.4


def test_glb_animation_of_the_weights(head, tmp_path):
    times = np.linspace(0, 1, 6)
    w = np.linspace(0, 1, 12).reshape(6, 2)
    write_head(tmp_path / "a.glb", head, animation={"times": times, "weights": w, "names": ["eyeBlink_L", "jawOpen"]})
    gltf = _glb(tmp_path / "a.glb")
    (anim,) = gltf["animations"]
    nodes = {gltf["nodes"][c["target"]["node"]]["name"] for c in anim["channels"]}
    assert {"face_and_head", "teeth", "eyelashes_left"} <= nodes and "eyeball_left" not in nodes
    assert all(c["target"]["path"] == "weights" for c in anim["channels"])
    ch = next(c for c in anim["channels"] if gltf["nodes"][c["target"]["node"]]["name"] == "face_and_head")
    sampler = anim["samplers"][ch["sampler"]]
    mesh = gltf["meshes"][gltf["nodes"][ch["target"]["node"]]["mesh"]]
    names = mesh["extras"]["targetNames"]
    out = _accessor(tmp_path / "a.glb", gltf, sampler["output"]).reshape(6, len(names))
    np.testing.assert_allclose(out[:, names.index("jawOpen")], w[:, 1], atol=1e-6)
    np.testing.assert_allclose(out[:, names.index("mouthSmile_L")], 0.5, atol=1e-6)   # the static weight
    assert _accessor(tmp_path / "a.glb", gltf, sampler["input"]).ravel().tolist() == pytest.approx(times)
    with pytest.raises(ShapespaceError, match="animation weights have shape"):
        write_head(tmp_path / "b.glb", head, animation={"times": times, "weights": w[:, :1], "names": ["a", "b"]})
    with pytest.raises(ShapespaceError, match="noSuchShape"):
        write_head(tmp_path / "b.glb", head, animation={"times": [0], "weights": [[1]], "names": ["noSuchShape"]})
    with pytest.raises(ShapespaceError, match="to a .glb head only"):
        write_head(tmp_path / "b.obj", head,
                   animation={"times": times, "weights": w, "names": ["eyeBlink_L", "jawOpen"]})
    assert not list(tmp_path.glob("b*"))


def _validator():
    node = shutil.which("node")
    where = os.environ.get("SHAPESPACE_GLTF_VALIDATOR_DIR")
    if node is None:
        _skip_or_fail("no node: Khronos' glTF-Validator runs under node")
    if not where or not (Path(where) / "node_modules" / "gltf-validator").is_dir():
        _skip_or_fail("no glTF-Validator: set SHAPESPACE_GLTF_VALIDATOR_DIR to a folder where "
                      "'npm install gltf-validator' ran (.ci/run does)")
    return node


def _validate(node, path) -> dict:
    proc = subprocess.run([node, str(VALIDATE), str(path)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout)


def test_glb_heads_are_valid_gltf(asset, head, tmp_path):
    node = _validator()
    write_head(tmp_path / "h.glb", head, animation={"times": [0.0, 0.5, 1.0], "weights": [[0], [1], [0]],
                                                    "names": ["eyeBlink_R"]})
    write_head(tmp_path / "r.glb", _head(asset, units="m", rotate=True), glb_units="mm")
    for name in ("h.glb", "r.glb"):
        report = _validate(node, tmp_path / name)
        errors = [m for m in report["issues"]["messages"] if m["severity"] == 0]
        assert report["issues"]["numErrors"] == 0, errors[:5]
        assert report["issues"]["numWarnings"] == 0, report["issues"]["messages"][:5]
    # and the validator finds what it should: today's broken sparse accessor (a byteOffset, no bufferView)
    data = (tmp_path / "h.glb").read_bytes()
    n = int.from_bytes(data[12:16], "little")
    gltf = json.loads(data[20:20 + n])
    sparse = next(a for a in gltf["accessors"] if "sparse" in a)
    sparse["byteOffset"] = 0
    text = json.dumps(gltf, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    rest = data[20 + n:]
    broken = data[:8] + (12 + 8 + len(text) + len(rest)).to_bytes(4, "little") + len(text).to_bytes(4, "little") \
        + data[16:20] + text + rest
    (tmp_path / "broken.glb").write_bytes(broken)
    assert _validate(node, tmp_path / "broken.glb")["issues"]["numErrors"] >= 1


# ------------------------------------------------------------------ OBJ, PLY
def test_obj_groups_smoothing_and_the_posed_switch(head, tmp_path):
    files = write_head(tmp_path / "h.obj", head)
    assert [p.name for p in files] == ["h.obj", "h.mtl", "h_M_IrisLeft.png", "h_M_IrisRight.png",
                                       "h_M_EyeLashes.png", "h_M_EyeOcclusion.png"]
    text = (tmp_path / "h.obj").read_text()
    groups = [line.split()[1] for line in text.splitlines() if line.startswith("g ")]
    assert groups == [name for name, _, _ in node_groups(head)] and groups[0] == "face_and_head"
    assert text.count("\ns 1\n") == len(groups)
    v = np.array([line.split()[1:] for line in text.splitlines() if line.startswith("v ")], float)
    np.testing.assert_allclose(v, head.vertices, atol=1e-3)                          # neutral by default
    mtl = (tmp_path / "h.mtl").read_text()
    lashes = mtl.split("newmtl M_EyeLashes\n")[1].split("newmtl")[0]
    assert "map_Kd h_M_EyeLashes.png" in lashes and "map_d h_M_EyeLashes.png" in lashes
    cornea = mtl.split("newmtl M_CorneaLeft\n")[1].split("newmtl")[0]
    assert "\nd 0.06\n" in cornea
    from PIL import Image
    assert Image.open(tmp_path / "h_M_EyeLashes.png").mode == "RGBA"
    # posed: the fitted expression applied (the head's setting, or the keyword)
    write_head(tmp_path / "p.obj", head, posed=True)
    vp = np.array([line.split()[1:] for line in (tmp_path / "p.obj").read_text().splitlines()
                   if line.startswith("v ")], float)
    np.testing.assert_allclose(vp, head.posed_vertices(), atol=1e-3)
    assert np.abs(vp - v).max() > 1.0
    from dataclasses import replace
    write_head(tmp_path / "q.ply", replace(head, head_expression="fitted"))
    import trimesh
    ply = trimesh.load(tmp_path / "q.ply", process=False)         # split at UV seams
    tri = head.triangles()
    np.testing.assert_allclose(ply.vertices[ply.faces[:, 0]], head.posed_vertices()[tri[:, 0]], atol=1e-3)


def test_cli_head_options_reach_the_files(tmp_path):
    """--glb-units and --head-expression are HeadOptions records: on the command line, and head-only."""
    from shapespace.options import HeadOptions
    assert HeadOptions.get("glb_units").default == "m" and HeadOptions.get("glb_units").choices == ("m", "mm")
    assert HeadOptions.get("head_expression").choices == ("neutral", "fitted")
    from shapespace.cli import main
    with pytest.raises(SystemExit):
        main(["fit", "m.npz", "s.ply", "-o", str(tmp_path / "f.ply"), "--glb-units", "km"])
    assert main(["fit", "m.npz", "s.ply", "-o", str(tmp_path / "f.ply"), "--glb-units", "mm"]) != 0


# ------------------------------------------------------------------ Blender's glTF importer
def test_blender_imports_the_glb_smooth_with_parts_and_shape_keys(head, tmp_path):
    python = os.environ.get("SHAPESPACE_BLENDER_PYTHON")
    try:
        ok = python and subprocess.run([python, "-c", "import bpy"], capture_output=True, timeout=120).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        ok = False
    if not ok:
        _skip_or_fail("no bpy interpreter: set SHAPESPACE_BLENDER_PYTHON to a Python with bpy==4.5.4")
    write_head(tmp_path / "h.glb", head)
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "blender-user"), PYTHONNOUSERSITE="1")
    proc = subprocess.run([python, str(HERE / "blender" / "check_glb.py"), str(tmp_path / "h.glb"),
                           str(tmp_path / "facts.json")], capture_output=True, text=True, timeout=300, env=env,
                          cwd=tmp_path)
    assert (tmp_path / "facts.json").is_file(), proc.stderr[-3000:]
    f = json.loads((tmp_path / "facts.json").read_text())
    assert "crash" not in f, f["crash"]
    assert len(f["objects"]) == 13 and "face_and_head" in f["objects"] and "eyelashes_left" in f["objects"]
    assert 0.15 < max(f["extent"]) < 0.4                                      # metres
    skin = f["meshes"]["face_and_head"]
    assert skin["smooth"] == skin["polygons"]                                 # smooth-shaded
    assert skin["shape_keys"][0] == "Basis" and "eyeBlink_L" in skin["shape_keys"] and len(skin["shape_keys"]) > 40
    assert skin["key_values"] == {"eyeBlink_L": 0.8, "mouthSmile_L": 0.5}
    assert f["materials"]["M_CorneaLeft"]["render_method"] == "BLENDED"
    assert f["materials"]["M_EyeLashes"]["backface_culling"] is False
