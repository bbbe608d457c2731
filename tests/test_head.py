"""The whole head: models that carry ICT-FaceKit's head, completing fits to it, its files.

Everything here runs on the real ICT-FaceKit data (``../shared/data/ict-facekit``):
the head asset exists only there.
"""
import json

import numpy as np
import pytest

from conftest import err_line, shared_data

import shapespace
from shapespace.errors import ShapespaceError

NAMES8 = ["right_eye_outer", "right_eye_inner", "left_eye_inner", "left_eye_outer", "nose_tip",
          "mouth_right", "mouth_left", "chin"]


@pytest.fixture(scope="module")
def head_npz():
    return shared_data("ict-facekit", "ict_head_mm.npz")


@pytest.fixture(scope="module")
def head_models(head_npz, tmp_path_factory):
    """PCA (20 components) and wavelet (6 levels) models of 40 ICT identities, with the head, saved and reloaded."""
    folder = tmp_path_factory.mktemp("head_models")
    ts = shapespace.load_training_set(head_npz, samples=40, seed=0)
    pca = shapespace.PCAModel(n_components=20).fit(ts)
    wav = shapespace.WaveletModel(base=(5, 7), levels=6).fit(ts)
    paths = folder / "pca.npz", folder / "wavelet.npz"
    shapespace.save_model(pca, paths[0])
    shapespace.save_model(wav, paths[1])
    return {"pca": shapespace.load_model(paths[0]), "wavelet": shapespace.load_model(paths[1]),
            "paths": paths}


@pytest.fixture(scope="module")
def demo_fit(head_models):
    """The wavelet model fitted to the DemoFace scan with its 5 landmarks, completed to the head."""
    scan = shared_data("scans", "meshmonk", "DemoFace_10K.obj")
    lms = shared_data("scans", "meshmonk", "DemoFaceLandmarks.csv")
    return shapespace.fit(head_models["wavelet"], scan, landmarks=lms, max_level=4, head=True,
                          model_landmarks=["right_eye_inner", "left_eye_inner", "nose_tip", "mouth_right",
                                           "mouth_left"])


# ------------------------------------------------------------------ the asset in the model
def test_models_record_the_head_and_keep_it_in_their_file(head_models, head_npz):
    with np.load(head_npz, allow_pickle=False) as data:
        neutral, deltas = data["neutral"], data["expression_deltas"]
        names = [str(n) for n in data["expression_names"]]
    for kind in ("pca", "wavelet"):
        head = head_models[kind].require_head()
        assert head.n_vertices == 26719 and head.n_polygons == 26384
        assert head.identity_modes.shape == (100, 26719, 3)
        assert head.expression_names == names and len(names) == 57
        np.testing.assert_array_equal(head.neutral, neutral)
        np.testing.assert_array_equal(head.expression_deltas, deltas)
        assert head.part_names[:2] == ["face", "head_and_neck"] and len(head.part_names) == 17
        assert len(head.material_names) == 14 and head.material_names[-2:] == ["M_CorneaLeft", "M_CorneaRight"]
        info = head_models[kind].summary()["head"]
        assert info["quads"] == 25836 and info["expressions"] == 57


def test_a_model_without_a_head_says_so(ict_npz, tmp_path, capsys):
    from shapespace.cli import main
    model = shapespace.PCAModel(n_components=5).fit(shapespace.load_training_set(ict_npz, samples=10))
    assert model.head_ is None
    with pytest.raises(ShapespaceError, match="no head asset") as exc:
        model.require_head()
    assert "\n" not in str(exc.value)
    path = tmp_path / "narrow.npz"
    shapespace.save_model(model, path)
    assert shapespace.load_model(path).head_ is None
    scan = shared_data("scans", "fran", "fran_cut.vtk")
    with pytest.raises(ShapespaceError, match="no head asset"):
        shapespace.fit(model, scan, align="auto", head=True)
    out = tmp_path / "fit.ply"
    assert main(["fit", str(path), str(scan), "-o", str(out), "--head", str(tmp_path / "h.glb")]) == 1
    assert "no head asset" in err_line(capsys)
    assert not out.exists() and not (tmp_path / "h.glb").exists()


def test_upstream_folder_gives_the_same_head(head_npz):
    """The FaceXModel reader: polygons, UVs, materials, landmarks, modes and expressions as upstream has them."""
    from shapespace.data.ict import load_ict_head_folder, load_ict_head_npz
    folder = shared_data("ict-facekit", "FaceXModel")
    head = load_ict_head_folder(folder)
    packed = load_ict_head_npz(head_npz)
    assert head.identity_modes.shape[0] == 3 and sorted(head.expression_names) == ["eyeBlink_L", "jawOpen",
                                                                                  "mouthSmile_R"]
    np.testing.assert_allclose(head.neutral, packed.neutral, atol=1e-3)
    np.testing.assert_array_equal(head.polygon_sizes, packed.polygon_sizes)
    np.testing.assert_array_equal(head.polygon_vertices, packed.polygon_vertices)
    np.testing.assert_array_equal(head.polygon_uvs, packed.polygon_uvs)
    np.testing.assert_allclose(head.uvs, packed.uvs, atol=1e-5)
    assert [head.material_names[m] for m in head.polygon_material[:5]] == \
        [packed.material_names[m] for m in packed.polygon_material[:5]]
    assert {head.material_names[m] for m in head.polygon_material} == set(packed.material_names)
    np.testing.assert_array_equal(head.part_ranges, packed.part_ranges)
    for i, name in enumerate(head.expression_names):
        np.testing.assert_allclose(head.expression_deltas[i], packed.expression_deltas[packed.expression_names.index(name)],
                                   atol=2e-3)
    np.testing.assert_allclose(head.identity_modes[0], packed.identity_modes[0], atol=2e-3)
    ts = shapespace.load_training_set(folder, samples=5)
    assert ts.head is not None and ts.landmarks["nose_tip"] == 4857 or ts.landmarks["nose_tip"] > 0
    with np.load(head_npz, allow_pickle=False) as data:
        assert [ts.landmarks[str(i)] for i in range(68)] == data["landmarks_multipie68"].tolist()


# ------------------------------------------------------------------ completion
@pytest.mark.parametrize("kind", ["pca", "wavelet"])
def test_completion_on_held_out_identities(head_models, kind):
    """The head beyond the face: predicted from a face-only scan, following a whole-head scan."""
    from shapespace.evaluate.head_completion import completion_errors
    r = completion_errors(head_models[kind], n_faces=2, fit_kw={"max_level": 4} if kind == "wavelet" else {})
    face, whole = r["face"], r["head"]
    # the identity given the face predicts the back of the head better than the generic head does,
    # both placed on the fitted face; and, without the fitted face's pose error, by far
    assert face["completed"]["median"] < 0.9 * face["baseline_neutral_head"]["median"], face
    assert face["completed_pose_free"]["median"] < 0.75 * face["baseline_pose_free"]["median"], face
    assert face["completed_pose_free"]["p90"] < 0.9 * face["baseline_pose_free"]["p90"], face
    # where the scan has the head, the head follows it
    assert whole["completed_surface"]["median"] < 0.3 and whole["completed_surface"]["p90"] < 1.5, whole
    assert whole["completed"]["median"] < face["completed"]["median"], (whole, face)


def test_no_seam_at_the_face_rim(demo_fit, head_models):
    """Edges across the face's rim change no more than edges inside the face; pasting would show."""
    from shapespace.head.completion import completer_for, seam_measure
    info = demo_fit.head.info
    rim, inside = info["seam_rim_edge_change_mm"], info["seam_face_edge_change_mm"]
    assert rim["median"] <= 1.5 * inside["median"], info
    # the measure sees a seam: the same fitted face pasted onto its identity head, no detail field
    comp = completer_for(head_models["wavelet"].require_head())
    face = demo_fit.transform.inverse().apply(demo_fit.head.vertices[comp.face])
    done = comp.complete(face)
    identity_head = comp.identity_head(done.weights)
    pasted = identity_head.copy()
    pasted[comp.face] = done.to_asset.apply(face)
    naive = seam_measure(comp.asset, pasted, identity_head)
    assert naive["seam_rim_edge_change_mm"]["median"] > 2 * naive["seam_face_edge_change_mm"]["median"], naive


def test_separate_meshes_stay_in_their_sockets(demo_fit, head_models):
    """Eyeballs show through the lids, and teeth and gums through the skin, no more than in the neutral head.

    Eyeballs: the face vertices within 2 radii of an eyeball's centre that lie inside its
    sphere (0.1 mm tolerance): no more of them than in the neutral head, none deeper than the
    neutral's deepest plus 0.5 mm. Teeth and gums: each vertex is paired, in the neutral head,
    with its nearest skin vertex; its offset along that vertex's normal must not cross the skin
    (0.1 mm tolerance) where it did not in the neutral head (at most 1 % of a part's vertices,
    none by more than 0.5 mm).
    """
    from scipy.spatial import cKDTree
    from shapespace.head.completion import vertex_normals
    asset = head_models["wavelet"].require_head()
    skin = np.flatnonzero(asset.part_mask(("face", "head_and_neck")))
    face = np.flatnonzero(asset.part_mask(("face",)))
    neutral = asset.neutral.astype(np.float64)
    fitted = demo_fit.transform.inverse().apply(demo_fit.head.vertices)     # model frame, mm

    def inside_sphere(v, part):
        ball = v[asset.part_slice(part)]
        centre = ball.mean(axis=0)
        radius = np.median(np.linalg.norm(ball - centre, axis=1))
        d = np.linalg.norm(v[face] - centre, axis=1)
        margin = d[d < 2 * radius] - radius
        return int(np.sum(margin < -0.1)), float(margin.min())

    for part in ("eyeball_left", "eyeball_right"):
        (n0, worst0), (n1, worst1) = inside_sphere(neutral, part), inside_sphere(fitted, part)
        assert n1 <= n0 and worst1 >= worst0 - 0.5, (part, n0, n1, worst0, worst1)

    n0, n1 = vertex_normals(neutral, asset), vertex_normals(fitted, asset)
    for part in ("teeth", "gums_and_tongue"):
        rows = np.arange(*asset.part_ranges[asset.part_names.index(part)])
        _, nearest = cKDTree(neutral[skin]).query(neutral[rows])
        pair = skin[nearest]
        s0 = np.einsum("ij,ij->i", neutral[rows] - neutral[pair], n0[pair])
        s1 = np.einsum("ij,ij->i", fitted[rows] - fitted[pair], n1[pair])
        newly = (s1 > 0.1) & (s0 <= 0.1)
        assert newly.mean() <= 0.01, (part, newly.mean())
        assert not newly.any() or s1[newly].max() <= 0.5, (part, s1[newly].max())


def test_expressions_are_the_asset_shapes_in_the_scan_frame(demo_fit, head_models):
    from shapespace.head import expression_set
    asset = head_models["wavelet"].require_head()
    head = demo_fit.head
    assert head.expression_names == asset.expression_names
    s = 1.0 / demo_fit.scale_to_mm
    # one rotation for every expression, in the scan's units: head delta = asset delta (mm) @ R^T / mm per unit
    a0, b0 = (x[30].astype(np.float64) for x in (asset.expression_deltas, head.expression_deltas))
    u, _, vt = np.linalg.svd(a0.T @ b0)
    rot = (u @ vt).T
    assert np.linalg.det(rot) > 0
    for i in (0, 14, 30, 49):
        a = asset.expression_deltas[i].astype(np.float64)
        b = head.expression_deltas[i].astype(np.float64)
        np.testing.assert_allclose(b, s * a @ rot.T, atol=2e-4)
    smile = head.with_expression({"mouthSmile_L": 1.0})
    np.testing.assert_allclose(smile - head.vertices, head.expression_deltas[head.expression_names.index("mouthSmile_L")],
                               atol=1e-5)
    names, deltas = expression_set(asset, arkit=True)
    assert len(names) == 51 and "browInnerUp" in names and "cheekPuff" in names
    assert not any(n.startswith(("PupilDilate", "cheekRaiser", "browInnerUp_", "cheekPuff_")) for n in names)
    e = asset.expression_names
    np.testing.assert_allclose(deltas[names.index("browInnerUp")],
                               asset.expression_deltas[e.index("browInnerUp_L")] +
                               asset.expression_deltas[e.index("browInnerUp_R")], atol=1e-6)


def test_global_fit_head_has_identity_shape_keys(head_models):
    """PC01...: the whole head's change along a model component; on the face it is the component itself."""
    model = head_models["pca"]
    scan = shared_data("scans", "fran", "fran_cut.vtk")
    r = shapespace.fit(model, scan, align="auto", head=True, head_components=3)
    head = r.head
    assert head.identity_names == ["PC01", "PC02", "PC03"] and head.identity_deltas.shape == (3, 26719, 3)
    step = r.transform.scale * (model.std_[0] * model.components_[0]) @ r.transform.rotation.T
    np.testing.assert_allclose(head.identity_deltas[0][:6706], step, atol=1e-6)
    # the rest of the head moves too, smoothly (no vertex moves 5x more than the face does)
    assert np.abs(head.identity_deltas[0][6706:11248]).max() > 0
    assert np.linalg.norm(head.identity_deltas[0], axis=1).max() < 5 * np.linalg.norm(step, axis=1).max()
    assert r.units == "m" and np.abs(head.vertices).max() < 1.0          # the scan's units


# ------------------------------------------------------------------ files
def test_head_files(demo_fit, tmp_path):
    import trimesh
    head = demo_fit.head
    written = demo_fit.save_head(tmp_path / "h.glb")
    assert written == [tmp_path / "h.glb"]
    scene = trimesh.load(tmp_path / "h.glb")
    geoms = list(scene.geometry.values())
    assert sum(len(g.faces) for g in geoms) == len(head.triangles())
    assert all(g.visual.uv is not None for g in geoms)
    names = {g.visual.material.name for g in geoms}
    assert names == set(head.material_names)
    gltf = json.loads(_glb_json(tmp_path / "h.glb"))
    skin = next(m for m in gltf["meshes"] if m["name"] == "face_and_head")     # the parts: tests/test_head_outputs.py
    assert set(skin["extras"]["targetNames"]) <= set(head.expression_names) and len(skin["extras"]["targetNames"]) > 40
    assert len(skin["primitives"][0]["targets"]) == len(skin["extras"]["targetNames"])

    demo_fit.save_head(tmp_path / "h.obj")
    text = (tmp_path / "h.obj").read_text()
    assert text.count("\nv ") == 26719 and text.count("\nvt ") == 28911
    assert text.count("\nf ") == 26384 and text.count("\ng ") == 13 and text.count("\ns 1\n") == 13
    assert "mtllib h.mtl" in text and (tmp_path / "h.mtl").read_text().count("newmtl") == 14
    quad = next(line for line in text.splitlines() if line.startswith("f "))
    assert len(quad.split()) == 5 and "/" in quad

    demo_fit.save_head(tmp_path / "h.ply")
    ply = trimesh.load(tmp_path / "h.ply", process=False)      # split at UV seams, like the GLB
    assert len(ply.faces) == len(head.triangles()) and ply.visual.uv is not None
    np.testing.assert_allclose(ply.vertices[ply.faces[:, 0]], head.vertices[head.triangles()[:, 0]], atol=1e-3)


def test_head_files_all_or_nothing(demo_fit, tmp_path):
    (tmp_path / "h.mtl").mkdir()                 # the OBJ's material file cannot be written
    with pytest.raises(ShapespaceError, match="h.mtl"):
        demo_fit.save_head(tmp_path / "h.obj")
    assert not (tmp_path / "h.obj").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["h.mtl"]
    with pytest.raises(ShapespaceError, match="a head is written as"):
        demo_fit.save_head(tmp_path / "h.fbx")


def test_cli_fit_and_batch_write_the_head(head_models, tmp_path, capsys):
    from shapespace.cli import main
    pca, wav = head_models["paths"]
    scan = shared_data("scans", "fran", "fran_cut.vtk")
    out = tmp_path / "fit.ply"
    assert main(["fit", str(pca), str(scan), "-o", str(out), "--head", str(tmp_path / "head.obj"),
                 "--report", str(tmp_path / "fit.json"), "--arkit"]) == 0
    assert "head: 26719 vertices" in capsys.readouterr().out
    report = json.loads((tmp_path / "fit.json").read_text())
    assert report["head"]["vertices"] == 26719 and len(report["head"]["expressions"]) == 51
    assert report["timings_s"]["head"] > 0
    assert (tmp_path / "head.mtl").is_file()
    batch_out = tmp_path / "batch"
    assert main(["batch", str(pca), str(scan), "--out", str(batch_out), "--workers", "0", "--head", "glb"]) == 0
    assert (batch_out / "fran_cut_head.glb").stat().st_size > 1_000_000
    report = json.loads((batch_out / "fran_cut.json").read_text())
    assert "fran_cut_head.glb" in report["batch"]["outputs"]


def _glb_json(path) -> str:
    data = path.read_bytes()
    length = int.from_bytes(data[12:16], "little")
    return data[20:20 + length].decode("utf-8")
