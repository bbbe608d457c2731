import time

import numpy as np
import pytest

from shapespace.data import load_training_set
from shapespace.errors import ShapespaceError
from shapespace.models.pca import PCAModel


def _synthetic(n=25, seed=0):
    return load_training_set(f"synthetic:{n}", seed=seed)


def test_all_components_reconstruct_training_shapes():
    ts = _synthetic(20)
    model = PCAModel(n_components=None).fit(ts)
    assert model.n_params == 19
    aligned = model.procrustes_.aligned
    params = model.project(aligned)
    recon = model.reconstruct(params)
    scale = np.abs(aligned).max()
    assert np.abs(recon - aligned).max() < 1e-9 * scale
    # fitted attributes end in _ and fit returns self
    assert isinstance(model.fit(ts), PCAModel)


def test_components_orthonormal_and_std_sorted():
    model = PCAModel(10).fit(_synthetic())
    v = model.components_.reshape(10, -1)
    np.testing.assert_allclose(v @ v.T, np.eye(10), atol=1e-10)
    assert np.all(np.diff(model.std_) <= 0)


def test_compactness_non_decreasing_and_ends_at_one():
    model = PCAModel(5).fit(_synthetic(30))
    c = model.compactness()
    assert len(c) == 29
    assert np.all(np.diff(c) >= -1e-15)
    assert c[-1] == pytest.approx(1.0, abs=1e-12)


def test_variance_fraction_selects_d():
    ts = _synthetic(30)
    full = PCAModel(None).fit(ts)
    model = PCAModel(0.95).fit(ts)
    c = full.compactness()
    d = model.n_params
    assert c[d - 1] >= 0.95 and (d == 1 or c[d - 2] < 0.95)


def test_sample_is_seeded_and_plausible():
    model = PCAModel(10).fit(_synthetic())
    a = model.sample(np.random.default_rng(3))
    b = model.sample(np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    shape, params = model.sample(4, sigma=2.0, return_params=True)
    np.testing.assert_allclose(model.project(shape), params, atol=1e-8)


def test_bad_arguments():
    ts = _synthetic(10)
    with pytest.raises(ShapespaceError, match="exceeds"):
        PCAModel(20).fit(ts)
    with pytest.raises(ShapespaceError, match="fraction"):
        PCAModel(-0.5).fit(ts)
    model = PCAModel(5).fit(ts)
    with pytest.raises(ShapespaceError, match="parameters"):
        model.reconstruct(np.zeros(4))
    with pytest.raises(ShapespaceError, match="not fitted"):
        PCAModel(5).reconstruct()


def test_ict_training_is_fast_and_accurate(ict_npz):
    ts = load_training_set(ict_npz, samples=100, seed=0)
    t0 = time.perf_counter()
    model = PCAModel(30).fit(ts)
    seconds = time.perf_counter() - t0
    print(f"ICT 100 faces PCA training: {seconds:.2f} s")
    assert model.n_vertices == 6706 and model.n_params == 30
    # ICT identities are a 100-dim Gaussian: 30 components explain most of it
    assert 0.9 < model.compactness()[29] < 1.0


def test_mode_is_the_reconstruction_step_of_one_component():
    import shapespace
    model = shapespace.PCAModel(5).fit(shapespace.load_training_set("synthetic:10"))
    params = np.zeros(5)
    params[2] = -2.0 * model.std_[2]
    np.testing.assert_allclose(model.reconstruct(params) - model.mean_, model.mode(2, -2.0), atol=1e-9)
    with pytest.raises(shapespace.ShapespaceError, match="component must be in 0..4"):
        model.mode(5)


def test_gauss_newton_normal_equations_match_the_explicit_jacobian():
    """The global fit's J^T W J and J^T W r, formed without J, equal those of the stacked Jacobian."""
    from shapespace.align.similarity import Similarity, axis_angle_matrix
    from shapespace.fitting.global_fit import _normal_equations, _skew_rows
    rng = np.random.default_rng(4)
    n, d, t = 200, 6, 0.1
    phi = rng.normal(size=(n, 3, d))
    w = rng.random(n)
    w[:10] = 0.0
    keep = (rng.random(n) > 0.2) & (w > 0)
    wk = np.where(keep, w, 0.0)
    r, y = rng.normal(size=(n, 3)), rng.normal(size=(n, 3)) * 30.0
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    rn = np.einsum("ni,ni->n", nrm, r)
    pose = Similarity(1.3, axis_angle_matrix(np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0), 0.7), np.zeros(3))
    flat_phi = phi.reshape(-1, d)
    gram_all = np.dot(flat_phi.T, flat_phi * np.repeat(w, 3)[:, None])
    h, g = _normal_equations(phi, flat_phi, gram_all, w, wk, keep, r, nrm, rn, y, pose, t)
    # the explicit Jacobian of the kept vertices, (k, 3, d+7), and the metric t I + (1 - t) n n^T
    k = keep
    jac = np.concatenate([np.matmul(pose.scale * pose.rotation, phi[k]), _skew_rows(y[k]),
                          np.broadcast_to(np.eye(3), (k.sum(), 3, 3)), y[k][:, :, None]], axis=2)
    metric = t * np.eye(3) + (1.0 - t) * np.einsum("ni,nj->nij", nrm[k], nrm[k])
    h_ref = np.einsum("n,nci,ncd,ndj->ij", w[k], jac, metric, jac)
    g_ref = np.einsum("n,nci,ncd,nd->i", w[k], jac, metric, r[k])
    assert np.allclose(h, h_ref, rtol=1e-10, atol=1e-8 * np.abs(h_ref).max())
    assert np.allclose(g, g_ref, rtol=1e-10, atol=1e-8 * np.abs(g_ref).max())
