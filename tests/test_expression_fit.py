"""The joint fit of identity and expression (issue 30); closed lips (issue 29, item 4) in test_lips.py.

Everything here runs on the real ICT-FaceKit data (``../shared/data/ict-facekit``): the
expression shapes exist only in its head asset.
"""
import copy
import json

import numpy as np
import pytest

from conftest import shared_data

import shapespace
from shapespace.errors import ShapespaceError


@pytest.fixture(scope="module")
def models():
    """PCA (20 components) and wavelet (6 levels) models of 40 ICT identities, with the head."""
    ts = shapespace.load_training_set(shared_data("ict-facekit", "ict_head_mm.npz"), samples=40, seed=0)
    return {"pca": shapespace.PCAModel(n_components=20).fit(ts),
            "wavelet": shapespace.WaveletModel(base=(5, 7), levels=6).fit(ts)}


def _expressive_scan(model, weights: dict, n_points=30000, seed=0):
    """Points (m, 3) sampled on the model's mean template with an expression, model frame, and the weights (E,)."""
    from shapespace.fitting.expression import expression_basis
    from shapespace.geometry.surface import sample_triangles
    basis = expression_basis(model)
    e = np.zeros(basis.count)
    for name, w in weights.items():
        e[basis.names.index(name)] = w
    template = getattr(model, "template_mean_", model.mean_)
    faces = getattr(model, "template_faces_", model.faces_)
    points, _ = sample_triangles(template + basis.offset(e, on="template"), faces, n_points,
                                 np.random.default_rng(seed))
    return points, e, basis


def _weights(result, names):
    return np.array([result.expression_weights.get(n, 0.0) for n in names])


KW = {"pca": {}, "wavelet": {"max_level": 3}}
SMILE_JAW = {"mouthSmile_L": 0.6, "mouthSmile_R": 0.6, "jawOpen": 0.4}


@pytest.mark.parametrize("kind", ["pca", "wavelet"])
def test_an_expressive_face_gives_its_weights_a_face_that_shows_them_and_a_neutral_head(models, kind):
    model = models[kind]
    points, truth, basis = _expressive_scan(model, SMILE_JAW)
    fit = shapespace.fit(model, points, align="none", units="mm", head=True, expression="fit", **KW[kind])
    none = shapespace.fit(model, points, align="none", units="mm", expression="none", **KW[kind])
    got = _weights(fit, basis.names)
    assert set(fit.expression_weights) == set(basis.names) and none.expression_weights == {}
    assert fit.settings["expression"] == "fit" and none.settings["expression"] == "none"
    # the smile is found, as a smile or as the dimples beside it: a scan's surface shows much the same for
    # both (the skin slides along itself), and the prior does not know which
    smile = sum(got[basis.names.index(n)] for n in ("mouthSmile_L", "mouthSmile_R", "mouthDimple_L",
                                                     "mouthDimple_R"))
    assert smile > 0.6, fit.expression_weights
    assert np.abs(got - truth).mean() < 0.05, fit.expression_weights
    # the fitted face overlays the expressive scan better than a neutral fit can
    assert np.median(fit.distances) < np.median(none.distances)
    # the head is the neutral identity (its face near the model's mean face, which the scan's identity is),
    # with the weights to pose it; posed, it is the scan's face
    head = fit.head
    assert head.expression_weights == pytest.approx(fit.expression_weights)
    template = getattr(model, "template_mean_", model.mean_)
    face = head.vertices[model.head_.face_vertices]
    posed = head.with_expression(head.expression_weights)[model.head_.face_vertices]
    expressive = template + basis.offset(truth, on="template")
    moved = np.linalg.norm(expressive - template, axis=1) > 1.0          # where the expression shows
    assert np.median(np.linalg.norm(face - template, axis=1)[moved]) < \
        0.5 * np.median(np.linalg.norm(expressive - template, axis=1)[moved])
    assert np.median(np.linalg.norm(posed - expressive, axis=1)[moved]) < \
        np.median(np.linalg.norm(face - expressive, axis=1)[moved])
    report = json.loads(json.dumps(fit.to_report()))
    assert report["expression_weights"] == pytest.approx(fit.expression_weights)
    assert report["head"]["expression_weights"] == pytest.approx(fit.expression_weights)


def test_closed_eyes_are_found(models):
    model = models["pca"]
    points, truth, basis = _expressive_scan(model, {"eyeBlink_L": 1.0, "eyeBlink_R": 1.0})
    fit = shapespace.fit(model, points, align="none", units="mm", expression="fit")
    assert fit.expression_weights["eyeBlink_L"] >= 0.6 and fit.expression_weights["eyeBlink_R"] >= 0.6, \
        fit.expression_weights
    others = [w for n, w in fit.expression_weights.items() if not n.startswith("eyeBlink")]
    assert max(others) < 0.2, fit.expression_weights


def test_a_short_truncation_still_sees_closed_lids_through_scan_tau(models):
    """The local model's start is truncated at half of tau, shorter than half the eye's height: the
    scan-to-model term reaches as far as ``scan_tau`` (the full tau) and finds the closed lids."""
    from shapespace.align.similarity import Similarity
    from shapespace.fitting.energy import ScanTarget
    from shapespace.fitting.fitters.base import HeldShape
    from shapespace.fitting.global_fit import fit_global_gauss_newton
    model = models["pca"]
    points, _, basis = _expressive_scan(model, {"eyeBlink_L": 1.0, "eyeBlink_R": 1.0})
    held, target = HeldShape(model.mean_), ScanTarget(points)
    blink = [basis.names.index("eyeBlink_L"), basis.names.index("eyeBlink_R")]
    kw = dict(tau=2.0, box=1.0, iterations=30, fit_pose=False, expression=basis)
    short = fit_global_gauss_newton(held, target, Similarity.identity(), **kw)[2]["expression"]
    reach = fit_global_gauss_newton(held, target, Similarity.identity(), scan_tau=10.0, **kw)[2]["expression"]
    assert reach[blink].min() >= 0.6 and reach[blink].min() > short[blink].max() + 0.1, (short[blink], reach[blink])


def test_the_joint_fit_widens_the_identity_box(models):
    """A face 2 sigma out on two modes: the plain fit clips it to the box of 1, the joint fit (box at least
    JOINT_BOX) reaches it, with the weights of the neutral face near 0."""
    from shapespace.fitting.global_fit import JOINT_BOX
    from shapespace.geometry.surface import sample_triangles
    model = models["pca"]
    std = model.std_
    p = np.zeros(model.n_params)
    p[0], p[1] = 2.0 * std[0], -2.0 * std[1]
    points, _ = sample_triangles(model.reconstruct(p), model.faces_, 20000, np.random.default_rng(0))
    fit = shapespace.fit(model, points, align="none", units="mm", expression="fit")
    none = shapespace.fit(model, points, align="none", units="mm", expression="none")
    assert JOINT_BOX >= 2.0
    assert np.abs(none.params[:2] / std[:2]).max() == pytest.approx(1.0)
    assert fit.params[:2] / std[:2] == pytest.approx([2.0, -2.0], abs=0.05)
    assert max(fit.expression_weights.values()) < 0.2, fit.expression_weights


def test_the_scan_to_model_term_pulls_hardest_at_the_eyes_and_mouth(models):
    """Full weight within OPENING_RINGS edges of the template's three inner openings, the rest less."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from shapespace.fitting import expression as X
    model = models["pca"]
    basis = X.expression_basis(model)
    near = basis.pull == 1.0
    assert np.all(basis.pull[~near] == pytest.approx(X.SCAN_WEIGHT_ELSEWHERE / X.SCAN_WEIGHT))
    assert not (near & basis.rim).any() and 0 < near.sum() < 0.25 * len(near)
    f = model.faces_[near[model.faces_].all(axis=1)]
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]])
    _, label = connected_components(coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(near),) * 2),
                                    directed=False)
    centres = sorted((model.mean_[label == k].mean(axis=0) for k in np.unique(label[near])), key=lambda c: c[0])
    assert len(centres) == 3                           # right eye, mouth, left eye (+x left, +y up)
    assert centres[0][1] > 0 and centres[2][1] > 0 and centres[1][1] < 0 and abs(centres[1][0]) < 5.0
    # the fits of a template (the wavelet model's alternation, held identities) keep the weights
    assert basis.on_template().pull is basis.pull


def test_a_neutral_face_gets_weights_near_zero(models):
    model = models["pca"]
    points, _, _ = _expressive_scan(model, {})
    fit = shapespace.fit(model, points, align="none", units="mm", expression="fit")
    w = np.array(list(fit.expression_weights.values()))
    assert w.mean() < 0.01 and w.max() < 0.1, fit.expression_weights


@pytest.mark.parametrize("kind", ["pca", "wavelet"])
def test_none_is_the_fit_of_a_model_without_expressions(models, kind, monkeypatch):
    """expression="none" adds no expression term: the same numbers as the model with its head taken away, once
    the closed-lips detail weights (which every model with the head has, test_lips.py) are left out too."""
    from shapespace.fitting.fitters.base import Fitter
    monkeypatch.setattr(Fitter, "template_detail_weights", lambda self: None)
    model = models[kind]
    bare = copy.copy(model)
    bare.head_ = None
    points, _, _ = _expressive_scan(model, SMILE_JAW, n_points=8000)
    a = shapespace.fit(model, points, units="mm", expression="none", **KW[kind])
    b = shapespace.fit(bare, points, units="mm", **KW[kind])
    assert b.settings["expression"] == "none" and b.expression_weights == {}
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.params, b.params)
    assert a.energy == b.energy


@pytest.mark.parametrize("kind", ["pca", "wavelet"])
def test_identity_held_fits_pose_and_expression_only(models, kind):
    model = models[kind]
    neutral, _, basis = _expressive_scan(model, {}, n_points=15000, seed=1)
    first = shapespace.fit(model, neutral, align="none", units="mm", **KW[kind])
    points, truth, _ = _expressive_scan(model, SMILE_JAW, n_points=15000, seed=2)
    frame = shapespace.fit(model, points, align="none", units="mm", identity=first, **KW[kind])
    assert np.array_equal(frame.params, first.params)
    assert frame.settings["identity"] == "held" and frame.stats["identity"] == "held"
    assert "batches" not in frame.stats                   # no wavelet sampling: cheaper than a plain fit
    got = _weights(frame, basis.names)
    assert np.abs(got - truth).mean() < 0.05, got
    assert sum(frame.expression_weights.values()) > 0.6, frame.expression_weights
    with pytest.raises(ShapespaceError, match="identity"):
        shapespace.fit(models["wavelet" if kind == "pca" else "pca"], points, align="none", units="mm",
                       identity=first)
    with pytest.raises(ShapespaceError, match="identity must be"):
        shapespace.fit(model, points, align="none", units="mm", identity={"params": first.params})


def test_expression_fit_needs_expression_shapes(models):
    bare = copy.copy(models["pca"])
    bare.head_ = None
    points, _, _ = _expressive_scan(models["pca"], {}, n_points=2000)
    with pytest.raises(ShapespaceError, match="expression") as err:
        shapespace.fit(bare, points, units="mm", expression="fit")
    assert "\n" not in str(err.value)


def test_arkit_maps_the_weights_as_it_maps_the_shapes():
    from shapespace.head.build import expression_weight_set
    ict = {"browInnerUp_L": 0.2, "browInnerUp_R": 0.6, "cheekRaiser_L": 0.5, "jawOpen": 0.3,
           "PupilDilate_L": 0.1, "cheekPuff_L": 0.4}
    assert expression_weight_set(ict) == ict
    arkit = expression_weight_set(ict, arkit=True)
    assert arkit == pytest.approx({"browInnerUp": 0.4, "jawOpen": 0.3, "cheekPuff_L": 0.4})


def test_bench_expression_command(models, tmp_path, capsys):
    from shapespace.cli import main
    path = tmp_path / "pca.npz"
    shapespace.save_model(models["pca"], path)
    out = tmp_path / "expr.json"
    assert main(["bench", "expression", str(path), "--faces", "1", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "closed_eyes" in text and "worst used" in text
    rows = json.loads(out.read_text())[str(path)]
    for mode in ("fit", "none"):
        assert set(rows[mode]) == {"random", "closed_eyes", "neutral"}
        assert rows[mode]["random"]["worst_used_weight_error"] is not None
    assert rows["none"]["neutral"]["mean_weight"] == 0.0
    used = rows["fit"]["random"]["used"]
    assert len(used) == 1 and 3 <= len(used[0]) <= 6
    assert all(u["true"] > 0 and 0 <= u["fitted"] <= 1 and u["separable_mm"] > 0 for u in used[0])
    assert "used shapes by separable motion" in text


def test_identifiability_measures_what_neither_the_identity_nor_the_other_shapes_can_make(models):
    """A shape that is the sum of two others is not separable at all; a shape the identity can make is not
    beyond the identity; both measured on the real ICT shapes and identity components."""
    from shapespace.evaluate.expressions import identifiability
    from shapespace.fitting.expression import expression_basis
    model = copy.deepcopy(models["pca"])
    rows = {r["name"]: r for r in identifiability(model)}
    assert set(rows) >= {"jawOpen", "eyeBlink_L", "mouthSmile_L"}
    for r in rows.values():
        assert 0 <= r["beyond_all"] <= r["beyond_identity"] + 1e-9 <= 1 + 1e-9
        assert r["separable_mm"] == pytest.approx(r["normal_rms_mm"] * np.sqrt(r["beyond_all"]))
    # jawOpen moves the skin most; the eyes' looks least
    assert rows["jawOpen"]["normal_rms_mm"] > 3 * rows["eyeBlink_L"]["normal_rms_mm"]
    basis = expression_basis(model)
    names = basis.names
    k, a, b = names.index("mouthSmile_L"), names.index("mouthSmile_R"), names.index("jawOpen")
    basis.template[k] = basis.template[a] + basis.template[b]          # a smile that is two other shapes
    i = names.index("eyeBlink_L")
    basis.template[i] = 2.0 * model.components_[0]                      # a blink that is an identity mode
    rows = {r["name"]: r for r in identifiability(model)}
    assert rows["mouthSmile_L"]["beyond_all"] < 1e-6 and rows["mouthSmile_L"]["separable_mm"] < 1e-3
    assert rows["eyeBlink_L"]["beyond_identity"] < 1e-6
    assert rows["mouthSmile_R"]["beyond_all"] < 1e-6          # and the pair's others with it
    assert rows["eyeBlink_R"]["beyond_identity"] > 0.1


def test_bench_expression_identifiability_prints_a_table_without_fitting(models, tmp_path, capsys):
    from shapespace.cli import main
    path = tmp_path / "pca.npz"
    shapespace.save_model(models["pca"], path)
    out = tmp_path / "ident.json"
    assert main(["bench", "expression", str(path), "--identifiability", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "separable" in text and "jawOpen" in text
    rows = json.loads(out.read_text())[str(path)]
    assert {r["name"] for r in rows} >= {"jawOpen", "eyeBlink_L"}


def test_a_held_identity_without_expression_is_one_line(models):
    """fit(..., identity=R, expression="none") has nothing left to fit but the pose: refused in one line."""
    model = models["pca"]
    neutral, _, _ = _expressive_scan(model, {}, n_points=5000, seed=3)
    first = shapespace.fit(model, neutral, align="none", units="mm")
    with pytest.raises(ShapespaceError, match="expression='fit'"):
        shapespace.fit(model, neutral, align="none", units="mm", identity=first, expression="none")
