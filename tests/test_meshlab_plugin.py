"""The shapespace MeshLab filter plugin in real pymeshlab (PyPI), and in MeshLab's PluginManager.

Skips with a reason when pymeshlab or the built plugin is missing (build it:
``python -m shapespace_meshlab build``); fails instead under ``SHAPESPACE_CI=1``
in an environment that .ci/meshlab.sh set up (or with SHAPESPACE_REQUIRE_MESHLAB=1).
"""
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import shared_data

ROOT = Path(__file__).resolve().parents[1]
SCAN = ROOT / "samples" / "data" / "synthetic_scan.ply"
PP = ROOT / "samples" / "data" / "synthetic_scan_landmarks.pp"
FIGURES = {"median_distance_mm", "mean_distance_mm", "max_distance_mm", "std_distance_mm",
           "energy", "seconds", "scale_to_mm", "vertices", "coverage", "quality", "quality_ok",
           "quality_reasons"}


def meshlab_required() -> bool:
    """CI requires the plugin where .ci/meshlab.sh prepared this environment."""
    if os.environ.get("SHAPESPACE_REQUIRE_MESHLAB") == "1":
        return True
    marker = Path(sys.prefix) / "share" / "shapespace_meshlab" / "CI_REQUIRED"
    return os.environ.get("SHAPESPACE_CI") == "1" and (
        marker.is_file() or importlib.util.find_spec("pymeshlab") is not None)


def need(reason: str):
    if meshlab_required():
        pytest.fail(reason + " (SHAPESPACE_CI=1 requires the MeshLab plugin here)")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def pymeshlab():
    if importlib.util.find_spec("pymeshlab") is None:
        need("pymeshlab is not installed: pip install -e '.[meshlab]'")
    os.environ["SHAPESPACE_MESHLAB_AUTOBUILD"] = "0"  # tests never build implicitly
    try:
        import shapespace_meshlab  # noqa: F401  (loads the plugin, binds the filters)
    except ImportError as exc:
        need(f"{exc}")
    import pymeshlab as pml
    return pml


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    import shapespace
    path = tmp_path_factory.mktemp("ml_model") / "pca.npz"
    shapespace.save_model(shapespace.PCAModel(n_components=20).fit(shapespace.load_training_set("synthetic:40")), path)
    return path


def cli_fit(model, scan, out_dir, *args):
    """The same fit from the shapespace command line: (vertices, quality, report)."""
    import json
    ply, rep = out_dir / "cli_fit.ply", out_dir / "cli_fit.json"
    proc = subprocess.run([sys.executable, "-m", "shapespace", "fit", str(model), str(scan), "-o", str(ply),
                           "--report", str(rep), *map(str, args)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    import pymeshlab
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(ply))
    return ms.current_mesh().vertex_matrix(), ms.current_mesh().vertex_scalar_array(), json.loads(rep.read_text())


def meshlab_style_pp(path):
    """The sample's landmarks written the way MeshLab 2025.07's PickPoints editor writes a .pp."""
    import xml.etree.ElementTree as ET
    pts = [(p.get("name"), p.get("x"), p.get("y"), p.get("z")) for p in ET.parse(PP).getroot().iter("point")]
    rows = ["<!DOCTYPE PickedPoints>", "<PickedPoints>", " <DocumentData>",
            '  <DateTime date="2026-12-16" time="10:30:00"/>', '  <User name="meshlab"/>',
            f'  <DataFileName name="{SCAN.name}"/>', '  <templateName name=""/>', " </DocumentData>"]
    rows += [f' <point z="{z}" active="1" y="{y}" name="{n}" x="{x}"/>' for n, x, y, z in pts]
    rows.append(' <point z="999" active="0" y="999" name="forehead" x="999"/>')  # unchecked: ignored
    rows.append("</PickedPoints>")
    path.write_text("\n".join(rows) + "\n")
    return path


def state(ms):
    return ms.mesh_number(), ms.current_mesh_id(), ms.current_mesh().vertex_number()


def test_filters_are_listed_and_bound(pymeshlab, capfd):
    import shapespace_meshlab
    for name, params in shapespace_meshlab.FILTERS.items():  # the Python signatures match the plugin
        capfd.readouterr()
        pymeshlab.print_filter_parameter_list(name)
        listed = [ln.strip().split(" : ")[0] for ln in capfd.readouterr().out.splitlines()
                  if ln.startswith("\t") and " : " in ln]
        assert listed == list(params), name
    names = set(pymeshlab.filter_list())
    for name in ("fit_statistical_shape_model", "generate_statistical_shape_model_sample",
                 "train_statistical_shape_model"):
        assert name in names
        assert callable(getattr(pymeshlab.MeshSet, name))
    import inspect
    sig = inspect.signature(pymeshlab.MeshSet.fit_statistical_shape_model)
    assert sig.parameters["alignment"].default == "automatic"
    assert sig.parameters["tau"].default == 10.0


def _cpp_fit_enums() -> dict:
    """The fit filter's enum parameters as the C++ plugin declares them: name -> (choices, default)."""
    import re
    text = (ROOT / "meshlab_plugin" / "src" / "filter_shapespace.cpp").read_text()
    names = dict(re.findall(r'const char\* (P_\w+) = "(\w+)";', text))
    lists = {k: re.findall(r'"([^"]*)"', v) for k, v in re.findall(r"const QStringList (\w+) = \{([^}]*)\};", text)}
    body = text[text.index("case FP_FIT:", text.index("initParameterList")):]
    body = body[:body.index("break;")]
    return {names[p]: (lists[lst], lists[lst][int(i)])
            for p, i, lst in re.findall(r"RichEnum\((P_\w+), (\d+), (\w+),", body)}


def test_cpp_enums_are_the_options():
    """The plugin's enums (units, expression, head_expression) are the core's choices, with its MeshLab defaults.

    An option whose core default is None (decided by the fit) has a first
    choice "auto" that passes nothing to the command line.
    """
    from shapespace.options import FitOptions, HeadOptions
    spec = importlib.util.spec_from_file_location("shapespace_enum_test_plugin",
                                                  ROOT / "meshlab_plugin" / "shapespace_meshlab" / "_plugin.py")
    plugin = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(plugin)
    fit = plugin.FILTERS["fit_statistical_shape_model"]
    enums = _cpp_fit_enums()
    assert {"units", "expression", "head_expression", "alignment"} <= set(enums), enums
    for name in ("units", "expression", "head_expression"):
        opt = (HeadOptions if name in HeadOptions.names() else FitOptions).get(name)
        choices, default = enums[name]
        want = opt.default_for("meshlab")
        if want is None:
            assert choices[0] == "auto" and sorted(choices[1:]) == sorted(opt.choices), name
            assert default == "auto" == fit[name], name
        else:
            assert sorted(choices) == sorted(opt.choices) and default == want == fit[name], name
    assert enums["head_expression"][1] == "fitted"            # MeshLab shows the scan's expression
    text = (ROOT / "meshlab_plugin" / "src" / "filter_shapespace.cpp").read_text()
    for name in ("expression", "head_expression"):       # the help texts say the default
        choices, default = enums[name]
        assert f"Default: {default}." in text, name


def test_fit_by_method_and_by_apply_filter(pymeshlab, model, tmp_path):
    """Landmark alignment from MeshLab's .pp: the layer, quality = the core's distances, colours, the dict."""
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(SCAN))
    scan_before = ms.current_mesh().vertex_matrix().copy()
    out = ms.fit_statistical_shape_model(model=str(model), alignment="landmarks", landmarks=str(PP))
    assert FIGURES <= set(out)
    assert ms.mesh_number() == 2 and ms.current_mesh_id() == 1
    fit = ms.current_mesh()
    assert fit.label() == f"{SCAN.name} fit"
    assert fit.vertex_number() == 7651 == out["vertices"]
    assert fit.has_vertex_scalar() and fit.has_vertex_color()
    q = fit.vertex_scalar_array().copy()
    colors = fit.vertex_color_matrix()
    assert np.ptp(colors[:, 0]) > 0.1  # a colour map, not one colour
    np.testing.assert_array_equal(ms.mesh(0).vertex_matrix(), scan_before)  # source untouched
    assert not ms.mesh(0).has_vertex_scalar() or ms.mesh(0).vertex_number() == len(scan_before)

    verts, q_cli, rep = cli_fit(model, SCAN, tmp_path, "--align", "landmarks", "--landmarks", PP)
    np.testing.assert_allclose(q, q_cli, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(fit.vertex_matrix(), verts, atol=1e-6)
    d = rep["surface_distance_mm"]
    assert out["median_distance_mm"] == pytest.approx(d["median"], rel=1e-6)
    assert out["mean_distance_mm"] == pytest.approx(d["mean"], rel=1e-6)
    assert out["max_distance_mm"] == pytest.approx(d["max"], rel=1e-6)
    assert out["energy"] == pytest.approx(rep["energy"]["final"], rel=1e-6)
    assert out["scale_to_mm"] == 1.0 and out["seconds"] > 0
    assert out["median_distance_mm"] < 2.0
    assert float(np.median(q)) == pytest.approx(out["median_distance_mm"], rel=1e-4)

    # the same filter by name, on the scan layer again, with the points as MeshLab's
    # PickPoints editor saves them (its attribute order, date and user, an inactive point)
    ms.set_current_mesh(0)
    pp = meshlab_style_pp(tmp_path / "picked.pp")
    out2 = ms.apply_filter("fit_statistical_shape_model", model=str(model), alignment="landmarks",
                           landmarks=str(pp))
    assert ms.mesh_number() == 3 and ms.current_mesh_id() == 2
    np.testing.assert_allclose(ms.current_mesh().vertex_scalar_array(), q, rtol=1e-6, atol=1e-6)
    assert out2["median_distance_mm"] == pytest.approx(out["median_distance_mm"], rel=1e-6)

    # save and read the quality back
    saved = tmp_path / "fit_saved.ply"
    ms.save_current_mesh(str(saved))
    back = pymeshlab.MeshSet()
    back.load_new_mesh(str(saved))
    np.testing.assert_allclose(back.current_mesh().vertex_scalar_array(), q, rtol=1e-6, atol=1e-5)
    assert back.current_mesh().has_vertex_color()


def test_fit_automatic_in_metres(pymeshlab, model):
    """Automatic alignment (the default) on a scan in metres: unit scale reported, fit overlays in metres."""
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(SCAN))
    ms.compute_matrix_from_scaling_or_normalization(axisx=0.001, axisy=0.001, axisz=0.001,
                                                     uniformflag=True, freeze=True)
    scan_bb = ms.current_mesh().bounding_box()
    out = ms.fit_statistical_shape_model(model=str(model))
    assert out["scale_to_mm"] == 1000.0
    assert out["median_distance_mm"] < 2.0
    bb = ms.current_mesh().bounding_box()
    assert bb.diagonal() == pytest.approx(scan_bb.diagonal(), rel=0.3)  # metres, on the scan
    assert np.linalg.norm(bb.center() - scan_bb.center()) < 0.02


def test_sample_and_train_filters(pymeshlab, model, tmp_path):
    import shapespace
    ms = pymeshlab.MeshSet()
    out = ms.generate_statistical_shape_model_sample(model=str(model), sigma=0.0)
    assert out["vertices"] == 7651 and ms.mesh_number() == 1
    m = shapespace.load_model(model)
    mean = m.reconstruct(np.zeros(m.n_params))
    np.testing.assert_allclose(ms.current_mesh().vertex_matrix(), mean, atol=1e-6)
    assert ms.current_mesh().label() == "pca mean"
    for seed in (1, 2, 3, 4):
        ms.generate_statistical_shape_model_sample(model=str(model), seed=seed, sigma=1.0)
    assert ms.mesh_number() == 5
    assert ms.current_mesh().label() == "pca sample 4"
    assert not np.allclose(ms.current_mesh().vertex_matrix(), mean)

    out_model = tmp_path / "trained.npz"
    res = ms.train_statistical_shape_model(output=str(out_model), kind="global", components=3)
    assert res["shapes"] == 5 and res["vertices"] == 7651 and res["components"] == 3
    assert 0.0 < res["compactness"] <= 1.0
    trained = shapespace.load_model(out_model)
    assert trained.n_params == 3 and ms.mesh_number() == 5

    # hidden layers are not training shapes
    ms.set_mesh_visibility(1, False)
    res = ms.train_statistical_shape_model(output=str(out_model), kind="global", components=2)
    assert res["shapes"] == 4


def test_train_wavelet(pymeshlab, model, tmp_path):
    ms = pymeshlab.MeshSet()
    for seed in range(4):
        ms.generate_statistical_shape_model_sample(model=str(model), seed=seed)
    res = ms.train_statistical_shape_model(output=str(tmp_path / "w.npz"), kind="wavelet", base="5x7", levels=3)
    assert res["shapes"] == 4 and (res["grid_rows"], res["grid_cols"]) in ((17, 25), (25, 17))
    assert res["levels"] == 3

    # the one wavelet fit: automatic alignment (the default), coarse levels only
    scan = pymeshlab.MeshSet()
    scan.load_new_mesh(str(SCAN))
    out = scan.fit_statistical_shape_model(model=str(tmp_path / "w.npz"), max_level=1, samples=10)
    assert out["vertices"] == 17 * 25 == scan.current_mesh().vertex_number()
    assert scan.mesh_number() == 2 and out["median_distance_mm"] < 3.0


@pytest.mark.parametrize("case", ["bad_model", "missing_model", "too_few_landmarks", "no_landmarks_file",
                                  "bad_python", "scan_of_no_size", "unnamed_landmarks", "report_folder"])
def test_failing_filter_leaves_the_meshset(pymeshlab, model, tmp_path, case):
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(SCAN))
    ms.load_new_mesh(str(SCAN))
    ms.set_current_mesh(0)
    before = state(ms)
    kw = dict(model=str(model), alignment="landmarks", landmarks=str(PP))
    if case == "bad_model":
        bad = tmp_path / "bad.npz"
        bad.write_text("not a model")
        kw["model"], expect = str(bad), "not a shapespace model file"
    elif case == "missing_model":
        kw["model"], expect = str(tmp_path / "nope.npz"), "parameter 'model': file not found"
    elif case == "too_few_landmarks":
        pp = tmp_path / "two.pp"
        text = PP.read_text().splitlines()
        keep = [ln for ln in text if "<point" not in ln]
        pts = [ln for ln in text if "<point" in ln][:2]
        pp.write_text("\n".join(keep[:-1] + pts + keep[-1:]) + "\n")
        kw["landmarks"], expect = str(pp), "landmark"
    elif case == "no_landmarks_file":
        kw["landmarks"], expect = "", "parameter 'landmarks' is empty"
    elif case == "bad_python":
        kw["python"], expect = str(tmp_path / "no-python"), "cannot start"
    elif case == "unnamed_landmarks":     # the core's hint names the filter's parameter, not a CLI option
        txt = tmp_path / "nine.txt"
        np.savetxt(txt, np.random.default_rng(0).normal(size=(9, 3)) * 30)
        kw["landmarks"], expect = str(txt), "give model_landmarks (the filter's 'model_landmarks' parameter"
    elif case == "report_folder":
        kw["report"], expect = str(tmp_path / "no" / "r.json"), "parameter 'report': folder"
    else:  # the core's message names the layer, not the temporary file
        ms.compute_matrix_from_scaling_or_normalization(axisx=1e-6, axisy=1e-6, axisz=1e-6, freeze=True)
        kw["alignment"], expect = "automatic", f"layer '{SCAN.name}': cannot infer units"
    with pytest.raises(pymeshlab.PyMeshLabException) as err:
        ms.fit_statistical_shape_model(**kw)
    msg = str(err.value)
    print(msg)
    assert expect in msg
    assert "command line" not in msg
    assert state(ms) == before
    if case == "too_few_landmarks":
        assert "shapespace: error:" in msg and "3" in msg


def test_loader_like_the_gui(pymeshlab, model, tmp_path):
    """MeshLab's PluginManager scans a folder with the plugin (as the GUI does) and runs the fit."""
    import shapespace_meshlab
    prog = shapespace_meshlab.loader_test_program()
    if prog is None:
        need("the PluginManager loader test program is not built: python -m shapespace_meshlab build")
    gui_dir = tmp_path / "MeshLabExtraPlugins" / "2025.07d"
    proc = subprocess.run([sys.executable, "-m", "shapespace_meshlab", "install-gui", "--precision", "double",
                           "--dir", str(gui_dir)],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert (gui_dir / "libfilter_shapespace.so").is_file()
    assert (gui_dir / "shapespace_python.txt").read_text().strip() == sys.executable
    out = tmp_path / "loader.txt"
    env = {k: v for k, v in os.environ.items() if k != "SHAPESPACE_PYTHON"}  # the GUI has no venv
    proc = subprocess.run([str(prog), str(gui_dir), str(SCAN), str(model), str(out),
                           "--alignment", "landmarks", "--landmarks", str(PP)],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    rows = dict(line.split(" ", 1) for line in out.read_text().splitlines())
    assert rows["plugins"] == "1" and rows["layers"] == "2" and rows["current"] == "scan fit"
    assert rows["has_quality"] == "1" and rows["has_color"] == "1" and rows["vertices"] == "7651"
    q = np.array(rows["quality"].split(), float)
    _, q_cli, rep = cli_fit(model, SCAN, tmp_path, "--align", "landmarks", "--landmarks", PP)
    np.testing.assert_allclose(q, q_cli, rtol=1e-6, atol=1e-6)
    assert float(rows["median_distance_mm"]) == pytest.approx(rep["surface_distance_mm"]["median"], rel=1e-6)


@pytest.mark.data
def test_fit_real_scan_with_csv_landmarks(pymeshlab, ict_npz, tmp_path):
    """The MeshMonk scan (OBJ, mm) with its 5 CSV landmarks and an ICT PCA model."""
    scan = shared_data("scans", "meshmonk", "DemoFace_10K.obj")
    lms = shared_data("scans", "meshmonk", "DemoFaceLandmarks.csv")
    model = tmp_path / "ict_pca.npz"
    proc = subprocess.run([sys.executable, "-m", "shapespace", "train", str(ict_npz), "-o", str(model),
                           "--components", "20", "--samples", "40"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(scan))
    n_scan = ms.current_mesh().vertex_number()
    out = ms.fit_statistical_shape_model(
        model=str(model), alignment="landmarks", landmarks=str(lms),
        model_landmarks="right_eye_inner,left_eye_inner,nose_tip,mouth_right,mouth_left")
    print(out)
    assert ms.mesh_number() == 2 and ms.mesh(0).vertex_number() == n_scan
    assert out["scale_to_mm"] == 1.0 and out["median_distance_mm"] < 3.0


_FAILING_FILTER_LOOP = r"""
import sys, pymeshlab, shapespace_meshlab
scan = sys.argv[1]
for i in range(12):
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(scan)
    try:
        ms.fit_statistical_shape_model(model=scan + ".missing.npz")
    except pymeshlab.PyMeshLabException:
        pass
    try:
        ms.apply_filter("fit_statistical_shape_model", model="")
    except pymeshlab.PyMeshLabException:
        pass
print("survived", i + 1)
"""


def test_failed_filters_do_not_crash_later_loads(pymeshlab):
    """pymeshlab 2025.7 can segfault loading a mesh after a filter raised (PyMeshLab#384, #399):
    shapespace_meshlab clears that state whenever one of our filters fails."""
    proc = subprocess.run([sys.executable, "-c", _FAILING_FILTER_LOOP, str(SCAN)], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0 and "survived 12" in proc.stdout, proc.stderr[-2000:]


def test_fit_of_a_fit_is_refused(pymeshlab, model):
    """The fit layer becomes current; fitting it again is refused with what to do, nothing changed."""
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(SCAN))
    out = ms.fit_statistical_shape_model(model=str(model), alignment="landmarks", landmarks=str(PP))
    assert out["quality"] == "ok" and out["quality_ok"] is True and out["quality_reasons"] == 0
    assert ms.current_mesh_id() == 1
    with pytest.raises(pymeshlab.PyMeshLabException) as err:
        ms.fit_statistical_shape_model(model=str(model), alignment="landmarks", landmarks=str(PP))
    assert f"the current layer '{SCAN.name} fit' is a shapespace fit" in str(err.value)
    assert "ms.set_current_mesh" in str(err.value)
    assert ms.mesh_number() == 2
    ms.set_current_mesh(0)                     # the scan again: fits
    ms.fit_statistical_shape_model(model=str(model), alignment="landmarks", landmarks=str(PP))
    assert ms.mesh_number() == 3


def test_poor_fit_is_returned_and_logged(pymeshlab, model, tmp_path):
    """A plane with alignment none: no value -> null in the report (it used to be NaN, which the plugin
    could not parse); the filter returns the verdict and saves the report where asked."""
    import json
    g = np.mgrid[-100:100:2.0, -100:100:2.0].reshape(2, -1).T
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.c_[g, np.full(len(g), 300.0)]), "plane")
    report = tmp_path / "plane.json"
    out = ms.fit_statistical_shape_model(model=str(model), alignment="none", report=str(report))
    assert out["coverage"] == 0.0 and out["quality_ok"] is False and out["quality_reasons"] >= 1
    assert out["quality"].startswith("poor fit: no model vertex is within tau")
    rep = json.loads(report.read_text(), parse_constant=lambda c: pytest.fail(f"{c} in the report"))
    assert rep["covered_surface_distance_mm"]["median"] is None and rep["quality"]["verdict"] == "poor"
    assert ms.mesh_number() == 2
