"""Tests of the local wavelet-PCA model and its statistics."""
import time

import numpy as np
import pytest

from conftest import shared_data
from shapespace.align.procrustes import batch_rotations
from shapespace.data import load_training_set
from shapespace.errors import ShapespaceError
from shapespace.evaluate import wavelet_stats as ws
from shapespace.evaluate.measures import specificity
from shapespace import load_model, save_model
from shapespace.models import lifting
from shapespace.models.pca import PCAModel
from shapespace.models.wavelet import WaveletModel, coefficient_pca


# ---------------------------------------------------------------------------
# fixtures and helpers
# ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def synth():
    """13 synthetic faces: 12 to train on, the last one held out."""
    return load_training_set("synthetic:13", seed=0)


@pytest.fixture(scope="module")
def train(synth):
    return synth.subset(slice(0, 12))


@pytest.fixture(scope="module")
def model4(train):
    """Base (5, 7), 4 levels: a 49 x 33 grid."""
    return WaveletModel(levels=4).fit(train)


@pytest.fixture(scope="module")
def model6(train):
    """The paper's grid: base (5, 7), 6 levels, 193 x 129."""
    return WaveletModel(levels=6).fit(train)


def _onto(shape, target):
    """Similarity-align ``shape`` (n, 3) onto ``target`` (n, 3)."""
    sc = shape - shape.mean(axis=0)
    tc = target.mean(axis=0)
    rot = batch_rotations(sc[None], target - tc)[0]
    rotated = sc @ rot.T
    return (rotated * (target - tc)).sum() / (rotated ** 2).sum() * rotated + tc


def _training_grids(model):
    return model.resample(model.procrustes_.aligned)


# ---------------------------------------------------------------------------
# the learned model
# ---------------------------------------------------------------------------
def test_fit_shapes_and_attributes(model4, train):
    m = model4
    rows, cols = lifting.grid_shape((5, 7), 4)
    n = rows * cols
    assert m.grid_shape == (rows, cols) == (49, 33)
    assert m.mean_.shape == (n, 3) and m.coef_mean_.shape == (n, 3)
    assert m.rotations_.shape == (n, 3, 3) and m.std_.shape == (3 * n,) and m.n_params == 3 * n
    assert m.faces_.shape == (2 * (rows - 1) * (cols - 1), 3)
    assert np.array_equal(np.bincount(m.levels_of_coef_), lifting.level_counts((5, 7), 4))
    assert m.template_mean_.shape == train.shapes.shape[1:]
    assert np.array_equal(m.template_faces_, train.faces)
    assert m.template_landmarks_ == train.landmarks
    assert set(m.landmarks_) == set(train.landmarks)
    # mean_ = D^-1 s_bar = mean of the resampled aligned faces
    assert np.allclose(m.mean_, _training_grids(m).mean(axis=0), atol=1e-10)
    assert m.training_["n_shapes"] == 12 and m.training_["levels"] == 4


def test_grid_landmarks_near_template_landmarks(model4, model6):
    for m, tol in ((model4, 3.0), (model6, 1.0)):  # grid spacing about 4.3 and 1.1 mm
        names = list(m.landmarks_)
        grid = m.landmark_positions(m.mean_, names)
        tmpl = m.template_mean_[[m.template_landmarks_[k] for k in names]]
        assert np.linalg.norm(grid - tmpl, axis=1).max() < tol


def test_training_faces_reconstructed_exactly(model4):
    grids = _training_grids(model4)
    for g in grids[[0, 5, 11]]:
        p = model4.project(g)
        assert p.shape == (model4.n_params,)
        assert np.abs(model4.reconstruct(p) - g).max() < 1e-9
        assert np.abs(model4.reconstruct(p.reshape(-1, 3)) - g).max() < 1e-9


def test_parameters_are_decorrelated_with_std(model4):
    """Projected training parameters: zero mean, sample std std_, diagonal 3x3 covariances."""
    params = np.stack([model4.project(g) for g in _training_grids(model4)])  # (T, 3N)
    scale = np.abs(params).max()
    assert np.abs(params.mean(axis=0)).max() < 1e-9 * scale
    assert np.allclose(params.std(axis=0, ddof=1), model4.std_, atol=1e-9 * scale)
    r = params.reshape(len(params), -1, 3)
    cov = np.einsum("tki,tkj->kij", r, r) / (len(r) - 1)
    off = cov - np.einsum("kii->ki", cov)[:, :, None] * np.eye(3)
    assert np.abs(off).max() < 1e-8 * scale ** 2


def test_rotations_orthonormal_det_one_and_std_sorted(model4):
    U = model4.rotations_
    assert np.abs(np.einsum("kji,kjl->kil", U, U) - np.eye(3)).max() < 1e-12
    assert np.allclose(np.linalg.det(U), 1.0, atol=1e-12)
    std = model4.std_.reshape(-1, 3)
    assert np.all(std >= 0) and np.all(np.diff(std, axis=1) <= 1e-12)
    assert std[:, 0].max() > 0


def test_coefficient_pca_matches_per_coefficient_svd():
    rng = np.random.default_rng(3)
    s = rng.standard_normal((9, 5, 3)) * [3.0, 1.0, 0.2] + rng.standard_normal((5, 3))
    mean, U, std = coefficient_pca(s)
    for k in range(5):
        sv = np.linalg.svd(s[:, k] - s[:, k].mean(axis=0), compute_uv=False)
        assert np.allclose(std[k], sv / np.sqrt(8))
        assert np.allclose(U[k] @ np.diag(std[k] ** 2) @ U[k].T, np.cov(s[:, k].T))
    assert np.allclose(mean, s.mean(axis=0))
    with pytest.raises(ShapespaceError, match="T >= 2"):
        coefficient_pca(s[:1])


def test_rank_deficient_training_set_still_orthonormal(synth):
    m = WaveletModel(levels=3).fit(synth.subset([0, 1]))
    std = m.std_.reshape(-1, 3)
    assert np.allclose(std[:, 1:], 0.0, atol=1e-9) and std[:, 0].max() > 0
    assert np.allclose(np.linalg.det(m.rotations_), 1.0, atol=1e-12)
    g = _training_grids(m)[1]
    assert np.abs(m.reconstruct(m.project(g)) - g).max() < 1e-9


def test_max_level_matches_lifting_inverse(model4):
    m = model4
    rng = np.random.default_rng(0)
    p = rng.standard_normal(m.n_params) * m.std_ * 2.0
    rows, cols = m.grid_shape
    coeffs = m.coefficients(p).reshape(rows, cols, 3)
    for level in range(4):
        # truncate: finer details zero, exactly lifting.inverse with max_level
        want = lifting.inverse(coeffs, 4, max_level=level).reshape(-1, 3)
        assert np.allclose(m.reconstruct(p, max_level=level, truncate=True), want, atol=1e-10)
        # default: finer parameters zero (mean details kept)
        q = np.where(np.repeat(m.levels_of_coef_ > level, 3), 0.0, p)
        assert np.allclose(m.reconstruct(p, max_level=level), m.reconstruct(q), atol=1e-10)
    assert np.allclose(m.reconstruct(p, max_level=3), m.reconstruct(p), atol=1e-12)
    assert np.allclose(m.reconstruct(None, max_level=0), m.mean_, atol=1e-10)
    assert not np.allclose(m.reconstruct(None, max_level=0, truncate=True), m.mean_, atol=0.1)


def test_synthesis_matrix_is_the_inverse_transform(model4):
    S = model4.synthesis_matrix
    assert S.shape == (model4.n_vertices,) * 2 and S.format == "csr"
    assert model4.synthesis_matrix is S  # cached
    assert np.allclose(S @ model4.coef_mean_, model4.mean_, atol=1e-10)


def test_bad_inputs_raise(model4, train):
    with pytest.raises(ShapespaceError, match="parameters"):
        model4.reconstruct(np.zeros(7))
    with pytest.raises(ShapespaceError, match="grid shape"):
        model4.project(np.zeros((10, 3)))
    with pytest.raises(ShapespaceError, match="max_level"):
        model4.reconstruct(None, max_level=4)
    with pytest.raises(ShapespaceError, match="not fitted"):
        WaveletModel().reconstruct()
    with pytest.raises(ShapespaceError, match="base"):
        WaveletModel(base=(1, 7)).fit(train)
    with pytest.raises(ShapespaceError, match="levels"):
        WaveletModel(levels=0).fit(train)


def test_sample_and_to_template(model4):
    shape, params = model4.sample(rng=1, sigma=0.5, return_params=True)
    assert shape.shape == model4.mean_.shape
    assert np.allclose(model4.reconstruct(params), shape)
    assert np.allclose(model4.project(shape), params, atol=1e-9)
    back = model4.to_template(model4.mean_)
    assert back.shape == model4.template_mean_.shape
    # bilinear grid -> template loses little on a 49 x 33 grid
    assert np.linalg.norm(back - model4.template_mean_, axis=1).mean() < 0.3


def test_describe(model6, model4):
    d = model6.describe()
    assert d["grid"] == "193x129" and d["base"] == "5x7" and d["levels"] == 6
    assert d["template_vertices"] == model6.template_mean_.shape[0]
    assert d["coefficients_per_level"] == lifting.level_counts((5, 7), 6).tolist()
    assert model4.describe()["grid"] == "49x33"


# ---------------------------------------------------------------------------
# Sec. 3.3: a finer grid captures finer detail
# ---------------------------------------------------------------------------
def test_finer_grid_represents_fine_detail(synth, model4, model6, train):
    """A held-out face plus a small bump pattern (0.5 mm, 8 mm wavelength).

    Measured (synthetic:13, seed 0): mean template-vertex error 0.23 mm on
    the 49 x 33 grid, 0.06 mm on 193 x 129; a global PCA on the same 12
    faces (all 11 components) leaves 0.93 mm.
    """
    face = _onto(synth.shapes[12], model6.template_mean_)
    x, y = face[:, 0], face[:, 1]
    bump = 0.5 * np.sin(2 * np.pi * x / 8.0) * np.sin(2 * np.pi * y / 8.0)
    bumped = face + np.stack([0 * x, 0 * x, bump], axis=1)
    errors = {}
    for name, m in (("coarse", model4), ("fine", model6)):
        rec = m.to_template(m.reconstruct(m.project(m.resample(bumped))))
        errors[name] = np.linalg.norm(rec - bumped, axis=1).mean()
    pca = PCAModel(n_components=None).fit(train)
    target = _onto(bumped, pca.mean_)
    errors["pca"] = np.linalg.norm(pca.reconstruct(pca.project(target)) - target, axis=1).mean()
    print(f"bumped held-out face, mean error on the template (mm): {errors}")
    assert errors["fine"] < 0.4 * errors["coarse"], errors
    assert errors["fine"] < 0.5 * np.abs(bump).mean(), errors
    assert errors["pca"] > 5 * errors["fine"], errors


# ---------------------------------------------------------------------------
# statistics per level
# ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def stats4(model4, train):
    return {
        "comp": ws.compactness_by_level(model4, train),
        "comp_zero": ws.compactness_by_level(model4, train, truncate=True),
        "gen": ws.generalization_by_level(model4, train),
        "gen_zero": ws.generalization_by_level(model4, train, truncate=True),
    }


def test_aligned_grids_match_the_training_alignment(model4, train):
    assert np.abs(ws.aligned_grids(model4, train) - _training_grids(model4)).max() < 1e-8


def test_full_levels_compactness_one_generalization_zero(stats4):
    for key in ("comp", "comp_zero"):
        c = stats4[key]
        assert np.array_equal(c.d, np.arange(4))
        assert abs(c.mean[-1] - 1.0) < 1e-12
    for key in ("gen", "gen_zero"):
        assert stats4[key].mean[-1] < 1e-9 and stats4[key].std[-1] < 1e-9


def test_truncated_levels_monotone(stats4):
    assert np.all(np.diff(stats4["comp"].mean) > 0)
    assert np.all(np.diff(stats4["comp_zero"].mean) > 0)
    assert np.all(np.diff(stats4["gen"].mean) < 0)
    assert np.all(np.diff(stats4["gen_zero"].mean) < 0)
    assert 0.0 < stats4["comp"].mean[0] < 1.0
    # removing the mean details costs more than keeping them
    assert np.all(stats4["gen_zero"].mean[:-1] > stats4["gen"].mean[:-1])


def test_generalization_equals_closed_form(model4, train, stats4):
    """With full-rank U the held-out face keeps its own coefficients up to level l
    and gets the others' mean above, so the residual is T/(T-1) (s_i - s_bar) there."""
    grids = ws.aligned_grids(model4, train)
    coeffs = ws._coefficients(model4, grids)
    t = len(coeffs)
    for level in (0, 2):
        res = np.where((model4.levels_of_coef_ > level)[None, :, None],
                       t / (t - 1) * (coeffs - coeffs.mean(axis=0)), 0.0)
        err = np.linalg.norm(ws._synthesize(model4, res), axis=-1).mean(axis=-1)
        assert np.isclose(stats4["gen"].mean[level], err.mean(), rtol=1e-9)
        assert np.isclose(stats4["gen"].std[level], err.std(), rtol=1e-7)


def test_leave_one_out_downdate_matches_refit(model4, train):
    coeffs = ws._coefficients(model4, ws.aligned_grids(model4, train))
    dev = coeffs - coeffs.mean(axis=0)
    x = dev.transpose(1, 2, 0)
    scatter = x @ x.transpose(0, 2, 1)
    for i in (0, 7):
        rot, std = ws._loo_scatter_axes(dev, scatter, i)
        _, rot_ref, std_ref = coefficient_pca(np.delete(coeffs, i, axis=0))
        assert np.allclose(std, std_ref, atol=1e-9)
        cov = np.einsum("kij,kj,klj->kil", rot, std ** 2, rot)
        cov_ref = np.einsum("kij,kj,klj->kil", rot_ref, std_ref ** 2, rot_ref)
        assert np.allclose(cov, cov_ref, atol=1e-8)


def test_variability_by_level_formula(model4):
    var = ws.variability_by_level(model4)
    n = model4.n_vertices
    assert var.shape == (4, n) and np.all(var >= 0)
    # dense evaluation of the per-vertex covariance trace for a few vertices
    S = model4.synthesis_matrix.toarray()
    std = model4.std_.reshape(-1, 3)
    U = model4.rotations_
    for i in (0, n // 2, n - 7):
        for level in range(4):
            k = np.flatnonzero(model4.levels_of_coef_ == level)
            cov = np.einsum("k,kab,kb,kcb->ac", S[i, k] ** 2, U[k], std[k] ** 2, U[k])
            assert np.isclose(var[level, i], np.sqrt(np.trace(cov)), rtol=1e-10, atol=1e-12)
    # Monte Carlo: rms displacement of the whole model = sqrt(sum over levels)
    rng = np.random.default_rng(5)
    samples = np.stack([model4.sample(rng) for _ in range(400)])
    rms = np.sqrt(((samples - model4.mean_) ** 2).sum(axis=-1).mean(axis=0))
    total = np.sqrt((var ** 2).sum(axis=0))
    assert abs(rms.mean() / total.mean() - 1.0) < 0.05


def test_figure_variability_writes_png_and_plys(model4, tmp_path):
    pytest.importorskip("matplotlib")
    from shapespace.io.meshes import read_ply_vertex_data
    written = ws.figure_variability(model4, tmp_path / "var.png", ply_prefix=tmp_path / "var")
    assert written[0] == str(tmp_path / "var.png") and len(written) == 5
    assert (tmp_path / "var.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = read_ply_vertex_data(tmp_path / "var_level2.ply")
    assert np.allclose(data["quality"], ws.variability_by_level(model4)[2], rtol=1e-6)
    with pytest.raises(ShapespaceError, match="levels"):
        ws.figure_variability(model4, tmp_path / "x.png", levels=[4])


def test_specificity_batches_pool_exactly(model4, train):
    ref = _training_grids(model4)
    one = ws.wavelet_specificity(model4, reference_grids=ref, n_samples=30, batch=30, candidates=3)
    direct = specificity(model4, ref, n_samples=30, seed=0, candidates=3)
    assert np.isclose(one.mean[0], direct.mean[0]) and np.isclose(one.std[0], direct.std[0])
    assert one.d[0] == model4.n_params
    pooled = ws.wavelet_specificity(model4, train, n_samples=30, batch=10, candidates=3)
    parts = [specificity(model4, ref, n_samples=10, seed=b, candidates=3) for b in range(3)]
    assert np.isclose(pooled.mean[0], np.mean([p.mean[0] for p in parts]))
    with pytest.raises(ShapespaceError, match="exactly one"):
        ws.wavelet_specificity(model4)


# ---------------------------------------------------------------------------
# model files
# ---------------------------------------------------------------------------
def test_save_load_round_trip(model4, tmp_path):
    path = tmp_path / "w.npz"
    save_model(model4, path)
    m = load_model(path)
    assert isinstance(m, WaveletModel) and m.kind == "wavelet"
    for key in ("mean_", "faces_", "coef_mean_", "rotations_", "std_", "levels_of_coef_",
                "template_mean_", "template_faces_"):
        assert np.array_equal(getattr(m, key), getattr(model4, key)), key
    assert m.landmarks_ == model4.landmarks_ and m.template_landmarks_ == model4.template_landmarks_
    assert m.describe() == model4.describe() and m.training_ == model4.training_
    p = model4.sample(rng=2, return_params=True)[1]
    assert np.array_equal(m.reconstruct(p, max_level=2), model4.reconstruct(p, max_level=2))
    g = _training_grids(model4)[3]
    assert np.allclose(m.to_template(g), model4.to_template(g))
    assert np.allclose(m.resample(model4.template_mean_), model4.resample(model4.template_mean_))


def test_corrupted_files_refused(model4, tmp_path):
    arrays = model4.to_arrays()
    bad = dict(arrays, rotations=arrays["rotations"][:, :2])
    np.savez(tmp_path / "rot.npz", **bad)
    with pytest.raises(ShapespaceError, match="rotations has shape"):
        load_model(tmp_path / "rot.npz")
    missing = {k: v for k, v in arrays.items() if k != "coef_mean"}
    np.savez(tmp_path / "miss.npz", **missing)
    with pytest.raises(ShapespaceError, match="coef_mean"):
        load_model(tmp_path / "miss.npz")
    wrong = dict(arrays, levels=np.array(5))
    np.savez(tmp_path / "lev.npz", **wrong)
    with pytest.raises(ShapespaceError, match="levels"):
        load_model(tmp_path / "lev.npz")


def test_global_part_is_the_pca_of_the_same_aligned_faces(model4, train):
    part = model4.global_
    assert isinstance(part, PCAModel) and part.n_params == train.n_shapes - 1     # 30 capped at T - 1
    assert np.array_equal(part.mean_, model4.template_mean_)
    assert part.faces_ is not None and np.array_equal(part.faces_, model4.template_faces_)
    # the same as a PCA model of the same faces, aligned the same way
    ref = PCAModel(n_components=None)
    ref._fit_aligned(model4.procrustes_.aligned, train.faces, train.landmarks, train.units)
    assert np.allclose(part.std_, ref.std_)
    assert np.allclose(np.abs(np.einsum("knc,knc->k", part.components_, ref.components_)), 1.0)
    # a training face is in its span: projected and rebuilt, it comes back
    face = model4.procrustes_.aligned[4]
    assert np.abs(part.reconstruct(part.project(face)) - face).max() < 1e-6
    assert model4.training_["global_components"] == part.n_params
    assert WaveletModel(levels=4, global_components=None).fit(train).global_ is None
    assert WaveletModel(levels=4, global_components=5).fit(train).global_.n_params == 5


def test_global_part_saved_loaded_and_optional(model4, tmp_path):
    path = tmp_path / "w.npz"
    save_model(model4, path)
    part = load_model(path).global_
    for key in ("mean_", "components_", "std_", "all_variance_", "faces_"):
        assert np.array_equal(getattr(part, key), getattr(model4.global_, key)), key
    # a file without one (written before it) loads without one
    arrays = {k: v for k, v in model4.to_arrays().items() if not k.startswith("global_")}
    np.savez(tmp_path / "old.npz", **arrays)
    assert load_model(tmp_path / "old.npz").global_ is None


def test_corrupted_global_part_refused(model4, tmp_path):
    arrays = model4.to_arrays()
    cases = {
        "partial": ({k: v for k, v in arrays.items() if k != "global_std"}, "lacks global_std"),
        "shape": (dict(arrays, global_components=arrays["global_components"][:, :-1]), "global_components"),
        "nan": (dict(arrays, global_std=np.full_like(arrays["global_std"], np.nan)), "finite"),
    }
    for name, (bad, match) in cases.items():
        np.savez(tmp_path / f"{name}.npz", **bad)
        with pytest.raises(ShapespaceError, match=match) as info:
            load_model(tmp_path / f"{name}.npz")
        assert f"{name}.npz" in str(info.value)


# ---------------------------------------------------------------------------
# real data: ICT-FaceKit, 100 faces at 193 x 129
# ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ict_model():
    path = shared_data("ict-facekit", "ict_narrow_face_mm.npz")
    ts = load_training_set(str(path), samples=100, seed=0)
    t0 = time.perf_counter()
    model = WaveletModel().fit(ts)
    return model, ts, time.perf_counter() - t0


def test_ict_training_time_and_exactness(ict_model):
    """Measured: 1.0-1.3 s for 100 faces on an idle machine, up to 3.3 s under load (target < 5 s)."""
    model, ts, seconds = ict_model
    print(f"ICT wavelet training: {seconds:.2f} s (reported, not asserted)")
    assert model.describe()["grid"] == "193x129" and model.n_params == 3 * 193 * 129
    g = _training_grids(model)[[0, 99]]
    for face in g:
        assert np.abs(model.reconstruct(model.project(face)) - face).max() < 1e-9
    assert len(model.landmarks_) == len(ts.landmarks)


def test_ict_variability_decreases_with_level(ict_model):
    """Paper Fig. 3: finer levels vary less (ICT: max 8.8, 3.0, 2.2, 1.4, 0.8, 0.5 mm)."""
    var = ws.variability_by_level(ict_model[0])
    assert np.all(np.diff(var.max(axis=1)) < 0) and np.all(np.diff(var.mean(axis=1)) < 0)


@pytest.mark.data
def test_to_template_keeps_the_templates_fine_shape():
    """Grid -> template interpolates the difference from the mean grid, not the grid itself.

    ICT-FaceKit's eyelids and lip line are finer than the 193 x 129 grid:
    interpolating the grid itself loses them. Measured on two held-out ICT
    faces mapped to the grid and back (model of 30 identities): vertex error
    p90 0.09 mm this way, 0.29 mm by plain bilinear interpolation of the grid.
    """
    npz = shared_data("ict-facekit", "ict_narrow_face_mm.npz")
    m = WaveletModel().fit(load_training_set(npz, samples=30, seed=0))
    for face in load_training_set(npz, samples=2, seed=7).shapes:
        face = _onto(face, m.template_mean_)
        grid = m.resample(face)
        ours = np.linalg.norm(m.to_template(grid) - face, axis=1)
        plain = np.linalg.norm(m.geometry_image_.to_template(grid) - face, axis=1)
        p90, p90_plain = np.quantile(ours, 0.9), np.quantile(plain, 0.9)
        print(f"ICT round trip, vertex error p90: {p90:.3f} mm (plain bilinear {p90_plain:.3f} mm)")
        assert p90 < 0.15 and p90 < 0.5 * p90_plain, (p90, p90_plain)
    assert np.allclose(m.to_template(m.mean_), m.template_mean_)
    with pytest.raises(ShapespaceError, match="grid shape"):
        m.to_template(np.zeros((10, 3)))
