"""Clean scans (``shapespace bench clean`` and report section 7): inputs, comparison, command.

The inputs and the comparison need the shared data (they skip with a reason
without it, and fail under ``SHAPESPACE_REQUIRE_DATA=1``); the fits run at a
small setting (wavelet levels 0..1 with 6 samples, nricp 1 iteration per
stage) on models of 12 ICT identities.
"""
import json
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from conftest import err_line, shared_data
from shapespace.cli import main
from shapespace.errors import ShapespaceError
from shapespace.io.modelfile import save_model
from shapespace.evaluate import clean_scans as cs

KEYS = {"input", "method", "points", "fit_points", "median_mm", "p90_mm", "mean_mm", "max_mm",
        "coverage", "seconds", "nn_vertices", "nn_pass_s", "passes"}


def _nn_median(points):
    return float(np.median(cKDTree(points).query(points, k=2)[0][:, 1]))


@pytest.fixture(scope="module")
def inputs():
    for parts in (("scans", "meshmonk", "DemoFace_10K.obj"), ("scans", "meshmonk", "DemoFaceLandmarks.csv"),
                  ("ict-facekit", "ict_narrow_face_mm.npz"), ("ict-facekit", "FaceXModel", "identity001.obj")):
        shared_data(*parts)                            # skip (fail under CI) naming the missing file
    return cs.clean_inputs(shared_data())


@pytest.fixture(scope="module")
def small_models():
    """A PCA (8 components) and a wavelet model (4 levels) of 12 ICT identities."""
    from shapespace.data import ict
    from shapespace.models.pca import PCAModel
    from shapespace.models.wavelet import WaveletModel
    ts = ict.sample_ict(*ict.load_ict_npz(shared_data("ict-facekit", "ict_narrow_face_mm.npz")),
                        samples=12, seed=0)
    return {"pca": PCAModel(n_components=8).fit(ts),
            "wavelet": WaveletModel(base=(5, 7), levels=4).fit(ts)}


@pytest.fixture(scope="module")
def rows(small_models, inputs):
    return cs.compare(small_models, [inputs[1]], samples=6, max_level=1, nricp_iter=1)


def test_dense_cloud_spacing_without_data():
    square = np.array([[0, 0, 0], [100, 0, 0], [100, 100, 0], [0, 100, 0]], float)
    pts = cs.dense_cloud(square, np.array([[0, 1, 2], [0, 2, 3]]), spacing_mm=4.0, samples=50000)
    assert 500 <= len(pts) <= 700                      # (100 / 4)^2 = 625 voxels
    assert 2.0 < _nn_median(pts) < 6.0
    with pytest.raises(ShapespaceError, match="spacing"):
        cs.dense_cloud(square, np.array([[0, 1, 2]]), spacing_mm=0)


def test_inputs(inputs):
    from shapespace.evaluate.errors import surface_distance
    from shapespace.io.scans import Scan
    mesh, cloud, head = inputs
    assert [i.name for i in inputs] == ["DemoFace_10K", "DemoFace_10K at 4 mm",
                                        "FaceXModel identity001 at 4 mm"]
    assert isinstance(mesh.scan, Scan) and mesh.scan.faces is not None and mesh.n_points == 10000
    assert [len(i.landmarks) for i in inputs] == [5, 5, 8]
    for inp in (cloud, head):
        assert inp.scan.shape[1] == 3 and 10000 < inp.n_points < 40000
        assert 2.0 < _nn_median(inp.scan) < 6.0, inp.name
        # the cloud lies on its truth mesh
        assert np.max(surface_distance(inp.scan[::50], inp.truth_vertices, inp.truth_faces)) < 1e-6
    # millimetres: a head is 20 to 40 cm tall, its eyes 2 to 4 cm apart
    assert 200 < np.ptp(head.truth_vertices[:, 1]) < 400
    for inp in inputs:
        eyes = np.linalg.norm(inp.landmarks["left_eye_inner"] - inp.landmarks["right_eye_inner"])
        assert 20 < eyes < 45, inp.name
    assert np.max(surface_distance(np.array(list(head.landmarks.values())), head.truth_vertices,
                                   head.truth_faces)) < 1e-6


def test_compare_rows(rows, small_models):
    assert [r["method"] for r in rows] == ["pca", "wavelet", "nricp"]
    for r in rows:
        assert KEYS <= set(r), r["method"]
        assert all(math.isfinite(r[k]) for k in KEYS - {"input", "method"}), r
        assert 0.5 < r["coverage"] <= 1.0
        assert 0 <= r["median_mm"] <= r["p90_mm"] <= r["max_mm"] <= cs.COVER_MM
        assert r["passes"] > 1 and r["points"] == r["fit_points"]
        if r["method"] != "nricp":            # the fit stage is part of the whole fit
            assert 0 < r["fit_passes"] < r["passes"] and 0 < r["fit_seconds"] < r["seconds"]
    n = {r["method"]: r["nn_vertices"] for r in rows}
    assert n == {"pca": 6706, "wavelet": small_models["wavelet"].n_vertices, "nricp": 6706}
    assert rows[1]["max_level"] == 1
    v = cs.verdicts(rows)
    assert [x["method"] for x in v] == ["pca", "wavelet"] and all(isinstance(x["loses"], bool) for x in v)
    assert len(cs.format_table(rows).splitlines()) == 2 + len(rows)


def test_report_section(rows, small_models, inputs):
    from shapespace.evaluate.report import PRESETS
    from shapespace.evaluate.report.markdown import markdown_clean
    from shapespace.evaluate.report.sections import section_clean_scans
    tiny = section_clean_scans(small_models, PRESETS["tiny"], print, data_dir=shared_data())
    assert "skipped" in tiny                           # CI's preset does not run it
    rep = {"clean_scans": {"data_dir": "D", "spacing_mm": 4.0, "samples": 6, "max_level": 1,
                           "nricp_iter": 1, "cover_mm": 10.0, "rows": rows, "verdicts": cs.verdicts(rows),
                           "inputs": [{"name": inputs[1].name, "points": inputs[1].n_points,
                                       "description": inputs[1].description}]}}
    md = "\n".join(markdown_clean(rep, "shapespace bench report", {"models": {"pca": "p.npz"}}))
    assert "## 7. Clean scans: shape models against free-form fitting" in md
    assert "_Produced by `shapespace bench report`" in md and "shapespace bench clean p.npz" in md
    assert md.count("| DemoFace_10K at 4 mm |") == 3 and "nricp (no prior)" in md


def test_cli_runs_and_writes_json(small_models, inputs, tmp_path, monkeypatch, capsys):
    paths = []
    for kind, model in small_models.items():
        paths.append(tmp_path / f"{kind}.npz")
        save_model(model, paths[-1])
    monkeypatch.setattr(cs, "clean_inputs", lambda *a, **kw: [inputs[1]])
    js = tmp_path / "clean.json"
    assert main(["bench", "clean", *map(str, paths), "--data-dir", str(shared_data()), "--no-nricp",
                 "--samples", "6", "--max-level", "1", "--repeat", "2", "--json", str(js)]) == 0
    out = capsys.readouterr().out
    assert "DemoFace_10K at 4 mm" in out and "passes" in out
    doc = json.loads(js.read_text())
    assert [r["method"] for r in doc["rows"]] == ["pca", "wavelet"] and doc["spacing_mm"] == 4.0
    # the rows follow one fit per model that paid the imports and the model's caches, reported apart
    assert set(doc["first_fit_s"]) == {"pca", "wavelet"} and all(v > 0 for v in doc["first_fit_s"].values())
    assert all(r["repeats"] == 2 for r in doc["rows"]) and "--repeat 2" in doc["command"]
    assert "not in the table" in out and f"wavelet {doc['first_fit_s']['wavelet']:.2f} s" in out


def test_cli_errors(tmp_path, monkeypatch, capsys):
    from shapespace.evaluate import shared_data
    monkeypatch.setattr(shared_data, "shared_data_dir", lambda: None)
    assert main(["bench", "clean", "model.npz"]) == 1
    assert "--data-dir" in err_line(capsys)
    assert main(["bench", "clean", "model.npz", "--data-dir", str(tmp_path / "nope")]) == 1
    assert "not a folder" in err_line(capsys)
    assert main(["bench", "clean", "model.npz", "--data-dir", str(tmp_path)]) == 1
    assert "DemoFace_10K.obj: not found" in err_line(capsys)
    assert main(["bench", "clean", "model.npz", "--data-dir", str(tmp_path), "--repeat", "0"]) == 1
    assert "--repeat must be >= 1, got 0" in err_line(capsys)


def _truth_normals(inp, points):
    """Unit normals (m, 3) of the truth mesh at its vertex nearest to each point, and that vertex."""
    from shapespace.geometry.surface import vertex_normals
    _, nearest = cKDTree(inp.truth_vertices).query(points)
    return vertex_normals(inp.truth_vertices, inp.truth_faces)[nearest], nearest


def test_sparse_cloud_normals_weigh_near_neighbours(inputs):
    """On the 4 mm head cloud, distance-weighted normals are closer to the truth on the face than plain planes."""
    from shapespace.align.spin import unoriented_normals
    from shapespace.data.ict import NARROW_FACE_VERTICES
    head = inputs[2]
    pts = np.asarray(head.scan)
    truth, nearest = _truth_normals(head, pts)
    face = nearest < NARROW_FACE_VERTICES
    tree = cKDTree(pts)
    errors = {}
    for name, width in (("plain", np.inf), ("weighted", 1.0)):
        n = unoriented_normals(pts, np.flatnonzero(face), k=12, tree=tree, width=width)
        errors[name] = np.degrees(np.arccos(np.clip(np.abs((n * truth[face]).sum(axis=1)), 0, 1)))
    q = {k: float(np.quantile(v, 0.9)) for k, v in errors.items()}
    print(f"face normals, angle to the truth, p90: plain {q['plain']:.1f}, weighted {q['weighted']:.1f} deg")
    assert q["weighted"] < 0.9 * q["plain"]


def test_sparse_clean_cloud_fit_uses_weighted_normals(inputs, monkeypatch):
    """The global fit of the 4 mm head cloud: the weighted normals lower the template p90 (0.269 -> 0.216 mm measured)."""
    import shapespace
    from shapespace.data import ict
    from shapespace.fitting import energy
    from shapespace.models.pca import PCAModel
    head = inputs[2]
    ts = ict.sample_ict(*ict.load_ict_npz(shared_data("ict-facekit", "ict_narrow_face_mm.npz")),
                        samples=100, seed=0)
    model = PCAModel(n_components=30).fit(ts)
    p90 = {}
    for name, ratio in (("weighted", energy.NORMAL_WIDTH_RATIO), ("plain", 0.0)):
        monkeypatch.setattr(energy, "NORMAL_WIDTH_RATIO", ratio)
        res = shapespace.fit(model, np.asarray(head.scan), landmarks=head.landmarks, align="landmarks",
                             units="mm", seed=0)
        p90[name] = cs.template_errors(res.vertices_mm, head.truth_vertices, head.truth_faces)["p90_mm"]
    print(f"head cloud, global model, template p90: plain normals {p90['plain']:.3f}, "
          f"weighted {p90['weighted']:.3f} mm")
    assert p90["weighted"] < 0.9 * p90["plain"]
