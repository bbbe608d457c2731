"""Models from elsewhere (issue 31): statismo 0.8 / 0.9, the Basel Face Model layout and FLAME npz files,
written here from the formats' definitions with h5py and numpy (not through shapespace's writer), read,
converted, imported into the store and fitted."""
import json
import pickle

import numpy as np
import pytest

h5py = pytest.importorskip("h5py", reason="h5py (pip install 'shapespace[statismo]') reads statismo files")

from conftest import err_line  # noqa: E402
from shapespace.cli import main  # noqa: E402
from shapespace.errors import ShapespaceError  # noqa: E402
from shapespace.io.modelfile import read_model  # noqa: E402
from shapespace.synth import generator  # noqa: E402

K = 6
VAR_MM2 = np.array([36.0, 16.0, 9.0, 4.0, 1.0, 0.25])          # pcaVariance in mm^2 (file in metres: x 1e-6)


@pytest.fixture(scope="module")
def face():
    """The synthetic face's mean (n, 3) mm and triangles, and K directions that are not orthonormal."""
    mean, faces = generator.face()
    rng = np.random.default_rng(1)
    dirs = np.stack([generator.face(generator.random_identity(rng))[0] - mean for _ in range(K)])
    basis = dirs.reshape(K, -1).T / 40.0                  # 3N x K: neither unit length nor orthogonal
    return mean, np.asarray(faces), basis


def _statismo_group(f, group, mean_m, basis, var_m2, faces, version=(0, 9), points=None):
    """One statismo model under ``group`` as statismo documents it (float32, points 3 x N, cells 3 x M)."""
    f[f"{group}model/mean"] = np.asarray(mean_m, np.float32).ravel()
    f[f"{group}model/pcaBasis"] = np.asarray(basis, np.float32)
    f[f"{group}model/pcaVariance"] = np.asarray(var_m2, np.float32)
    f[f"{group}model/noiseVariance"] = np.float32(0.0)
    rep = f.create_group(f"{group}representer")
    rep.attrs["name"] = "itkStandardMeshRepresenter"
    rep.attrs["datasetType"] = "POLYGON_MESH"
    f[f"{group}representer/points"] = np.asarray(mean_m if points is None else points, np.float32).T
    f[f"{group}representer/cells"] = np.asarray(faces, np.int32).T
    f[f"{group}version/majorVersion"] = np.int32(version[0])
    f[f"{group}version/minorVersion"] = np.int32(version[1])


def _instance(mean, basis, var, alpha):
    """statismo's definition: mean + pcaBasis @ (sqrt(pcaVariance) * alpha), as (n, 3)."""
    return mean + (basis @ (np.sqrt(var) * alpha)).reshape(-1, 3)


@pytest.fixture(scope="module")
def statismo_file(face, tmp_path_factory):
    mean, faces, basis = face
    path = tmp_path_factory.mktemp("statismo") / "face.h5"
    with h5py.File(path, "w") as f:
        _statismo_group(f, "", mean / 1000.0, basis, VAR_MM2 * 1e-6, faces)
        f["modelinfo/build-time"] = "today"
    return path


@pytest.fixture(scope="module")
def bfm_file(face, tmp_path_factory):
    """The Basel Face Model layout: shape/, expression/ (a mean deformation and 2 directions), color/, in mm."""
    mean, faces, basis = face
    rng = np.random.default_rng(2)
    expr_mean = rng.normal(0, 0.2, mean.shape)
    expr_basis = np.linalg.qr(rng.normal(size=(mean.size, 2)))[0]          # orthonormal, as BFM's are
    col_mean = np.clip(0.5 + 0.1 * rng.normal(size=mean.shape), 0, 1)
    col_basis = np.linalg.qr(rng.normal(size=(mean.size, 3)))[0]
    path = tmp_path_factory.mktemp("bfm") / "bfm_like.h5"
    with h5py.File(path, "w") as f:
        _statismo_group(f, "shape/", mean, basis[:, :4], VAR_MM2[:4], faces)
        _statismo_group(f, "expression/", expr_mean, expr_basis, [25.0, 4.0], faces, points=mean)
        _statismo_group(f, "color/", col_mean, col_basis, [1e-3, 5e-4, 1e-4], faces, points=mean)
    return path, {"expr_mean": expr_mean, "expr_basis": expr_basis, "col_mean": col_mean}


@pytest.fixture(scope="module")
def flame_file(face, tmp_path_factory):
    """A FLAME-layout npz from the synthetic face (metres): 4 identity and 2 expression directions, 3 landmarks."""
    mean, faces, basis = face
    dirs = basis[:, :4].reshape(-1, 3, 4) / 1000.0 * 2.0                      # N x 3 x k, metres per unit beta
    expr = basis[:, 4:6].reshape(-1, 3, 2) / 1000.0
    path = tmp_path_factory.mktemp("flame") / "flame_like.npz"
    np.savez(path, v_template=mean / 1000.0, shapedirs=dirs, expressiondirs=expr, f=faces.astype(np.uint32),
             lmk_face_idx=np.array([10, 500, 9000]), lmk_b_coords=np.array([[0.7, 0.2, 0.1], [0.1, 0.8, 0.1],
                                                                          [0.2, 0.2, 0.6]]),
             posedirs=np.zeros((3, 2)))
    return path


def test_statismo_09_keeps_a_non_orthonormal_basis(face, statismo_file):
    mean, _, basis = face
    model = read_model(statismo_file)
    tr = model.training_
    assert tr["source_format"] == "statismo 0.9" and tr["source_units"] == "m" and "inferred" in tr["units_from"]
    assert tr["orthonormal"] is False and tr["orthonormality_error"] > 1.0
    assert model.units_ == "mm" and model.n_params == K
    np.testing.assert_allclose(model.mean_, mean, atol=1e-4)
    np.testing.assert_allclose(model.std_, np.sqrt(VAR_MM2), rtol=1e-6)
    alpha = np.array([0.5, -0.4, 0.3, 0.1, 0.6, -0.2])
    want = _instance(mean, basis, VAR_MM2, alpha)
    np.testing.assert_allclose(model.reconstruct(model.std_ * alpha), want, atol=1e-3)
    np.testing.assert_allclose(model.project(want) / model.std_, alpha, atol=1e-5)


def _legacy_vtk(points, faces) -> bytes:
    lines = ["# vtk DataFile Version 3.0", "reference", "ASCII", "DATASET POLYDATA", f"POINTS {len(points)} float"]
    lines += [" ".join(f"{v:.9g}" for v in p) for p in points]
    lines += [f"POLYGONS {len(faces)} {4 * len(faces)}"] + [f"3 {a} {b} {c}" for a, b, c in faces]
    return ("\n".join(lines) + "\n").encode()


def test_statismo_08_basis_scaled_by_the_deviations_and_a_vtk_reference(face, statismo_file, tmp_path):
    """0.8 stores pcaBasis * sqrt(pcaVariance), and the VTK representer its reference mesh as VTK bytes."""
    mean, faces, basis = face
    path = tmp_path / "old.h5"
    var = VAR_MM2 * 1e-6
    with h5py.File(path, "w") as f:
        f["model/mean"] = (mean / 1000.0).astype(np.float32).ravel()
        f["model/pcaBasis"] = (basis * np.sqrt(var)).astype(np.float32)
        f["model/pcaVariance"] = var.astype(np.float32)
        f["model/noiseVariance"] = np.float32(0)
        rep = f.create_group("representer")
        rep.attrs["name"] = "vtkPolyDataRepresenter"
        rep["reference"] = np.frombuffer(_legacy_vtk(mean / 1000.0, faces), dtype=np.uint8)
    old, new = read_model(path), read_model(statismo_file)
    assert old.training_["source_format"] == "statismo 0.8"
    assert np.array_equal(old.faces_, new.faces_)
    alpha = np.array([0.3, 0.2, -0.5, 0.4, -0.1, 0.9])
    np.testing.assert_allclose(old.reconstruct(old.std_ * alpha), new.reconstruct(new.std_ * alpha), atol=1e-3)


def test_bfm_layout_identity_expression_and_colour(face, bfm_file, tmp_path, capsys):
    mean, _, basis = face
    path, parts = bfm_file
    model = read_model(path)
    tr = model.training_
    assert tr["source_format"] == "Basel Face Model (statismo 0.9)" and tr["source_units"] == "mm"
    assert tr["parts"] == {"identity": 4, "expression": 2} and model.n_params == 6
    s = np.array([0.5, -0.3, 0.2, 0.1])
    e = np.array([0.4, -0.6])
    want = (_instance(mean, basis[:, :4], VAR_MM2[:4], s) + parts["expr_mean"]
            + (parts["expr_basis"] @ (np.sqrt([25.0, 4.0]) * e)).reshape(-1, 3))
    np.testing.assert_allclose(model.reconstruct(model.std_ * np.r_[s, e]), want, atol=1e-3)
    np.testing.assert_allclose(model.colors(), parts["col_mean"], atol=1e-6)
    assert model.color_["components"].shape == (3, model.n_vertices, 3)
    # info names the parts and the colour model; export writes the mean colour
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "identity 4, expression 2" in out and "colour model, 3 components" in out and "basis        orthonormal" not in out
    assert main(["export", str(path), "--out", str(tmp_path / "modes")]) == 0
    from shapespace.io.ply import read_ply
    _, _, colors = _ply_colours(tmp_path / "modes" / "mean.ply", read_ply)
    assert np.abs(colors / 255.0 - parts["col_mean"]).max() <= 0.5 / 255 + 1e-9


def _ply_colours(path, read_ply):
    import trimesh
    mesh = trimesh.load(path, process=False)
    return mesh.vertices, mesh.faces, np.asarray(mesh.visual.vertex_colors)[:, :3].astype(float)


def test_flame_npz(face, flame_file):
    mean, faces, basis = face
    model = read_model(flame_file)
    tr = model.training_
    assert tr["source_format"] == "FLAME npz" and tr["source_units"] == "m"
    assert tr["parts"] == {"identity": 4, "expression": 2} and tr["orthonormal"] is False
    beta = np.array([0.5, -0.5, 0.2, 0.3, -0.4, 0.6])
    dirs = np.concatenate([basis[:, :4] * 2.0, basis[:, 4:6]], axis=1)            # mm per unit beta
    np.testing.assert_allclose(model.reconstruct(model.std_ * beta), mean + (dirs @ beta).reshape(-1, 3), atol=1e-6)
    # each barycentric landmark is its triangle's corner of the largest weight
    assert model.landmarks_ == {"0": int(faces[10, 0]), "1": int(faces[500, 1]), "2": int(faces[9000, 2])}


def test_flame_400_directions_split_300_100(tmp_path):
    """FLAME 2020's shapedirs: 300 identity, then 100 expression directions."""
    rng = np.random.default_rng(3)
    verts = rng.normal(0, 0.05, (40, 3))
    path = tmp_path / "generic.npz"
    np.savez(path, v_template=verts, shapedirs=rng.normal(0, 1e-4, (40, 3, 400)), faces=np.array([[0, 1, 2]]))
    model = read_model(path)
    assert model.training_["parts"] == {"identity": 300, "expression": 100} and model.n_params == 400


def test_pickled_flame_is_refused_in_one_line(tmp_path, capsys):
    path = tmp_path / "generic_model.pkl"
    path.write_bytes(pickle.dumps({"v_template": [[0.0, 0.0, 0.0]]}, protocol=2))
    with pytest.raises(ShapespaceError) as exc:
        read_model(path)
    msg = str(exc.value)
    assert "\n" not in msg and "never unpickled" in msg and "np.savez" in msg and str(path) in msg
    assert main(["info", str(path)]) == 1
    assert "never unpickled" in err_line(capsys)


def test_units_given_and_ambiguous(face, statismo_file, tmp_path):
    from shapespace.io.imported_models import read_foreign
    mm = read_foreign(statismo_file, units="mm")          # told mm: no conversion
    np.testing.assert_allclose(mm.mean_, face[0] / 1000.0, atol=1e-6)
    assert mm.training_["units_from"] == "given"
    path = tmp_path / "cm.h5"
    with h5py.File(path, "w") as f:
        _statismo_group(f, "", face[0] / 10.0, face[2], VAR_MM2, face[1])          # a face in centimetres
    with pytest.raises(ShapespaceError, match="--units"):
        read_model(path)


def test_round_trip_ours_statismo_ours(cli_models, tmp_path, capsys):
    """ours -> statismo 0.9 (convert) -> ours gives the same instances, landmarks and triangles."""
    pca, wavelet = cli_models
    ours = read_model(pca)
    h5, back = tmp_path / "pca.h5", tmp_path / "back.npz"
    assert main(["convert", str(pca), str(h5)]) == 0
    assert main(["convert", str(h5), str(back)]) == 0
    with h5py.File(h5, "r") as f:                         # the layout Scalismo reads
        assert int(f["version/majorVersion"][()]) == 0 and int(f["version/minorVersion"][()]) == 9
        assert f["representer"].attrs["datasetType"] == "POLYGON_MESH"
        assert f["representer/points"].shape == (3, ours.n_vertices)
        assert f["representer/cells"].shape == (3, len(ours.faces_))
        assert f["model/pcaBasis"].shape == (3 * ours.n_vertices, ours.n_params)
        assert "modelinfo/build-time" in f and "modelinfo/modelBuilder-0/builderName" in f
    again = read_model(back)
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(5):
        params = rng.standard_normal(ours.n_params) * ours.std_
        worst = max(worst, float(np.abs(again.reconstruct(params) - ours.reconstruct(params)).max()))
    with capsys.disabled():
        print(f"round trip ours -> statismo -> ours: largest instance difference {worst:.2e} mm (float32 file)")
    assert worst < 1e-3
    assert again.landmarks_ == ours.landmarks_ and np.array_equal(again.faces_, ours.faces_)
    assert again.training_["orthonormal"] is True
    # the local model has no statismo form
    assert main(["convert", str(wavelet), str(tmp_path / "w.h5")]) == 1
    assert "no statismo form" in err_line(capsys)
    assert not (tmp_path / "w.h5").exists()


def _fit_error(model_spec, shape, faces, tmp_path, tag, extra=()):
    from shapespace.io.ply import write_ply
    scan, out = tmp_path / f"{tag}_scan.ply", tmp_path / f"{tag}_fit.ply"
    write_ply(scan, shape, faces)
    assert main(["fit", str(model_spec), str(scan), "-o", str(out), "--align", "none", *extra]) == 0
    import trimesh
    fitted = np.asarray(trimesh.load(out, process=False).vertices)
    return float(np.linalg.norm(fitted - shape, axis=1).max())


@pytest.mark.parametrize("which", ["statismo", "bfm", "flame"])
def test_fit_a_sampled_instance_back(which, statismo_file, bfm_file, flame_file, tmp_path):
    path = {"statismo": statismo_file, "bfm": bfm_file[0], "flame": flame_file}[which]
    model = read_model(path)
    rng = np.random.default_rng(7)
    alpha = np.clip(rng.standard_normal(model.n_params) * 0.4, -0.9, 0.9)       # inside the box prior
    shape = model.reconstruct(model.std_ * alpha)
    err = _fit_error(path, shape, model.faces_, tmp_path, which)
    print(f"fit of a sampled {which} instance, --align none: largest vertex error {err:.4f} mm")
    assert err < 0.1


def test_import_with_landmarks_then_fit_by_landmarks(face, statismo_file, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("SHAPESPACE_HOME", str(tmp_path / "home"))
    mean = face[0]
    ids = {"nose": 100, "chin": 2000, "left": 4000, "right": 6000}
    lm = tmp_path / "face.json"                                   # Scalismo's landmarks, in the file's metres
    lm.write_text(json.dumps([{"id": k, "coordinates": (mean[v] / 1000.0).tolist()} for k, v in ids.items()]))
    assert main(["models", "import", str(statismo_file), "--name", "scal", "--landmarks", str(lm)]) == 0
    out = capsys.readouterr().out
    assert "-> scal" in out and "4 landmarks" in out and "not orthonormal" in out
    model = read_model(tmp_path / "home" / "models" / "scal.npz")
    assert model.landmarks_ == ids
    assert main(["models", "import", str(statismo_file), "--name", "scal"]) == 1     # the name is taken
    assert "exists already" in err_line(capsys)
    assert main(["models", "list"]) == 0
    assert "statismo 0.9: face.h5" in capsys.readouterr().out
    assert main(["info", "scal"]) == 0
    info = capsys.readouterr().out
    assert "file units   m (inferred" in info and "not orthonormal" in info and "from face.json" in info
    # a moved scan with its landmarks: the landmark alignment finds it
    from shapespace.io.landmarks import write_landmarks
    from shapespace.io.ply import write_ply
    shape = model.reconstruct(model.std_ * np.array([0.3, -0.2, 0.1, 0.0, 0.4, -0.3]))
    angle = np.radians(20)
    rot = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    moved = shape @ rot.T + [30.0, -10.0, 5.0]
    write_ply(tmp_path / "moved.ply", moved, model.faces_)
    write_landmarks(tmp_path / "moved.csv", list(ids), moved[list(ids.values())])
    out_ply = tmp_path / "moved_fit.ply"
    assert main(["fit", "scal", str(tmp_path / "moved.ply"), "--landmarks", str(tmp_path / "moved.csv"),
                 "-o", str(out_ply)]) == 0
    import trimesh
    err = np.linalg.norm(np.asarray(trimesh.load(out_ply, process=False).vertices) - moved, axis=1)
    with capsys.disabled():
        print(f"landmark-aligned fit of the imported model: median {np.median(err):.4f} mm, max {err.max():.4f} mm")
    assert np.median(err) < 0.1
    # the whole head needs the ICT head
    assert main(["fit", "scal", str(tmp_path / "moved.ply"), "-o", str(tmp_path / "h.ply"),
                 "--head", str(tmp_path / "h.glb")]) == 1
    assert "no head asset" in err_line(capsys)


def test_sample_stats_and_batch_of_an_imported_model(bfm_file, tmp_path, capsys):
    path = bfm_file[0]
    assert main(["sample", str(path), "-o", str(tmp_path / "s.ply"), "--seed", "2", "--sigma", "0.5"]) == 0
    import trimesh
    mesh = trimesh.load(tmp_path / "s.ply", process=False)
    assert len(mesh.vertices) == read_model(path).n_vertices
    assert np.ptp(np.asarray(mesh.visual.vertex_colors)[:, :3]) > 0          # the colour model's colours
    capsys.readouterr()
    assert main(["stats", str(path)]) == 0
    assert "d=  6  compactness 100.00 %" in capsys.readouterr().out
    assert main(["batch", str(path), str(tmp_path / "s.ply"), "--out", str(tmp_path / "fits"), "--workers", "0",
                 "--align", "none"]) == 0
    summary = json.loads((tmp_path / "fits" / "summary.json").read_text())
    assert summary["counts"]["ok"] == 1 and summary["scans"][0]["distance_median_mm"] < 0.1
    assert (tmp_path / "fits" / "s.ply").is_file()


@pytest.mark.data
def test_flame_layout_whole_head_fits_a_real_head_scan(tmp_path):
    """ICT-FaceKit's whole head written in FLAME's layout (metres, sigma-scaled directions, barycentric
    Multi-PIE landmarks) fits the real head-and-shoulders scan by its landmarks."""
    from conftest import shared_data
    import shapespace
    from shapespace.geometry.polygons import fan_triangles
    z = np.load(shared_data("ict-facekit", "ict_head_mm.npz"), allow_pickle=False)
    faces = fan_triangles(z["face_vertex_indices"].astype(np.int64), z["face_vertex_counts"].astype(np.int64))
    lm = z["landmarks_multipie68"].astype(np.int64)
    tri = np.array([int(np.nonzero((faces == v).any(axis=1))[0][0]) for v in lm])
    path = tmp_path / "ict_head_flame.npz"
    np.savez(path, v_template=z["neutral"] / 1000.0, shapedirs=z["identity_modes"][:40].transpose(1, 2, 0) / 1000.0,
             f=faces, lmk_face_idx=tri, lmk_b_coords=(faces[tri] == lm[:, None]).astype(float))
    model = read_model(path)
    assert model.training_["source_units"] == "m" and model.n_vertices == 26719
    assert [model.landmarks_[str(i)] for i in range(68)] == lm.tolist()
    result = shapespace.fit(model, shared_data("scans", "meshmonk", "DemoFace_10K.obj"),
                            landmarks=shared_data("scans", "meshmonk", "DemoFaceLandmarks.csv"),
                            model_landmarks=("39", "42", "30", "48", "54"), align="landmarks")
    d = result.distance_stats()
    print(f"FLAME-layout whole head on DemoFace_10K (landmarks): median {d['median']:.2f} mm, mean {d['mean']:.2f} mm")
    assert result.quality["verdict"] == "ok" and d["median"] < 6.0


def _one_line_error(path, match):
    with pytest.raises(ShapespaceError) as exc:
        read_model(path)
    msg = str(exc.value)
    assert "\n" not in msg and str(path) in msg and match in msg, msg


def test_damaged_or_wrong_files_are_one_line(face, statismo_file, tmp_path, monkeypatch):
    mean, faces, basis = face
    cut = tmp_path / "cut.h5"
    cut.write_bytes(statismo_file.read_bytes()[:4000])                       # truncated
    _one_line_error(cut, "damaged or unreadable HDF5")
    wrong = tmp_path / "wrong.h5"
    with h5py.File(wrong, "w") as f:
        _statismo_group(f, "", mean / 1000.0, basis[:-3], VAR_MM2 * 1e-6, faces)   # basis one point short
    _one_line_error(wrong, "pcaBasis has shape")
    future = tmp_path / "future.h5"
    with h5py.File(future, "w") as f:
        _statismo_group(f, "", mean / 1000.0, basis, VAR_MM2 * 1e-6, faces, version=(2, 0))
    _one_line_error(future, "version 2.0 is not read")
    bad_cells = tmp_path / "cells.h5"
    with h5py.File(bad_cells, "w") as f:
        _statismo_group(f, "", mean / 1000.0, basis, VAR_MM2 * 1e-6, np.where(faces == 0, len(mean), faces))
    _one_line_error(bad_cells, "outside")
    no_dirs = tmp_path / "no_dirs.npz"
    np.savez(no_dirs, v_template=mean / 1000.0, shapedirs=np.zeros((len(mean), 3, 2)))     # no faces
    _one_line_error(no_dirs, "no 'f' array")
    monkeypatch.setitem(__import__("sys").modules, "h5py", None)           # h5py not installed
    _one_line_error(statismo_file, "shapespace[statismo]")
