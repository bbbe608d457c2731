"""Model statistics: compactness, generalization, specificity."""
import numpy as np
import pytest

from shapespace.data import load_training_set
from shapespace.errors import ShapespaceError
from shapespace.evaluate import measures
from shapespace.models.pca import PCAModel


@pytest.fixture(scope="module")
def synthetic():
    return load_training_set("synthetic:30", seed=2)


def test_generalization_falls_with_d_and_matches_a_direct_refit(synthetic):
    gen = measures.generalization(synthetic, ds=[1, 3, 10, 28])
    assert np.all(np.diff(gen.mean) < 0)
    # subject 0 by a direct refit on the other 29 aligned shapes (same alignment as the function)
    from shapespace.align.procrustes import generalized_procrustes
    aligned = generalized_procrustes(synthetic.shapes).aligned
    rest = aligned[1:]
    mean = rest.mean(0)
    _, _, vt = np.linalg.svd((rest - mean).reshape(29, -1), full_matrices=False)
    coef = vt[:10] @ (aligned[0] - mean).ravel()
    recon = mean.ravel() + coef @ vt[:10]
    direct = measures.mean_vertex_distance(recon.reshape(-1, 3), aligned[0])
    assert direct > 0
    errors = []
    for i in range(30):
        r = np.delete(aligned, i, 0)
        m = r.mean(0)
        _, _, v = np.linalg.svd((r - m).reshape(29, -1), full_matrices=False)
        c = v[:10] @ (aligned[i] - m).ravel()
        errors.append(measures.mean_vertex_distance((m.ravel() + c @ v[:10]).reshape(-1, 3), aligned[i]))
    assert gen.at(10)[0] == pytest.approx(np.mean(errors), rel=1e-9)


def test_specificity_candidates_agree_with_exhaustive_search(synthetic):
    model = PCAModel(None).fit(synthetic)
    ref = model.procrustes_.aligned
    fast = measures.specificity(model, ref, ds=[2, 10], n_samples=60, candidates=5)
    exact = measures.specificity(model, ref, ds=[2, 10], n_samples=60, candidates=None)
    np.testing.assert_allclose(fast.mean, exact.mean, rtol=1e-12)
    assert np.all(fast.mean > 0)


def test_compactness_curve(synthetic):
    c = measures.compactness(PCAModel(5).fit(synthetic))
    assert c.d[0] == 1 and c.d[-1] == 29 and c.mean[-1] == pytest.approx(1.0)
    with pytest.raises(ShapespaceError):
        measures.generalization(synthetic, ds=[40])


def test_figure(synthetic, tmp_path):
    model = PCAModel(None).fit(synthetic)
    gen = measures.generalization(synthetic, ds=[1, 5, 10])
    spec = measures.specificity(model, model.procrustes_.aligned, ds=[1, 5, 10], n_samples=20)
    measures.figure_model_statistics(measures.compactness(model), gen, spec, tmp_path / "f.png")
    assert (tmp_path / "f.png").read_bytes()[:4] == b"\x89PNG"


def test_ict_statistics(ict_npz):
    ts = load_training_set(ict_npz, samples=100, seed=0)
    model = PCAModel(None).fit(ts)
    gen = measures.generalization(ts, ds=[5, 30, 60])
    spec = measures.specificity(model, model.procrustes_.aligned, ds=[5, 30], n_samples=500)
    print(f"ICT 100: C(30) {model.compactness()[29]:.4f}, generalization(30) {gen.at(30)[0]:.3f} +/- "
          f"{gen.at(30)[1]:.3f} mm, specificity(30) {spec.at(30)[0]:.3f} +/- {spec.at(30)[1]:.3f} mm")
    assert gen.at(60)[0] < gen.at(30)[0] < gen.at(5)[0]
    assert spec.at(5)[0] < spec.at(30)[0]          # more components: less specific, as in the paper
    assert 0.3 < gen.at(30)[0] < 2.0 and 1.0 < spec.at(30)[0] < 4.0
