"""The fitters by model kind (``shapespace.fitting.fitters``), the options of ``fit()`` and tau's frames."""
import numpy as np
import pytest

import shapespace
from shapespace.data import load_training_set
from shapespace.errors import ShapespaceError
from shapespace.fitting.fitters import FITTERS, Fitter, fitter_for
from shapespace.fitting.fitters.global_pca import GlobalFitter
from shapespace.fitting.fitters.local_wavelet import LocalFitter
from shapespace.options import FitOptions


@pytest.fixture(scope="module")
def pca():
    return shapespace.PCAModel(8).fit(load_training_set("synthetic:16", seed=0))


@pytest.fixture(scope="module")
def truth(pca):
    return pca.sample(rng=3, sigma=0.5)


def test_each_kind_has_its_fitter(pca):
    assert FITTERS == {"pca": GlobalFitter, "wavelet": LocalFitter}
    for kind, cls in FITTERS.items():
        assert issubclass(cls, Fitter) and cls.kind == kind and cls.frame in ("scan", "model")
    fitter = fitter_for(pca)
    assert isinstance(fitter, GlobalFitter) and fitter.model is pca
    assert fitter.weights() is None and fitter.template(pca.mean_) is None


def test_an_unknown_kind_is_a_clear_error_before_any_stage(pca, truth):
    class Odd(shapespace.PCAModel):
        kind = "odd"

    odd = Odd(8).fit(load_training_set("synthetic:16", seed=0))
    stages = []
    with pytest.raises(ShapespaceError, match="no fitter for models of kind 'odd'") as exc:
        shapespace.fit(odd, truth, align="none", units="mm", progress=lambda *a: stages.append(a))
    assert "\n" not in str(exc.value) and "'pca', 'wavelet'" in str(exc.value)
    assert not stages


def test_a_new_kind_is_a_fitter_and_a_registry_entry(pca, truth, monkeypatch):
    """A model of a new kind is fitted by whatever FITTERS gives for it, through the same pipeline."""
    class Renamed(shapespace.PCAModel):
        kind = "renamed"

    class RenamedFitter(GlobalFitter):
        kind = "renamed"

    renamed = Renamed(8).fit(load_training_set("synthetic:16", seed=0))
    monkeypatch.setitem(FITTERS, "renamed", RenamedFitter)
    assert isinstance(fitter_for(renamed), RenamedFitter)
    a = shapespace.fit(pca, truth, align="none", units="mm")
    b = shapespace.fit(renamed, truth, align="none", units="mm")
    assert b.kind == "renamed"
    np.testing.assert_array_equal(a.vertices, b.vertices)
    assert a.energy == b.energy


def test_options_and_keywords_are_one_set(pca, truth):
    opts = FitOptions(tau=5.0, detail=False, align="none")
    a = shapespace.fit(pca, truth, units="mm", options=opts)
    b = shapespace.fit(pca, truth, units="mm", align="none", tau=5.0, detail=False)
    c = shapespace.fit(pca, truth, units="mm", options=FitOptions(tau=7.0, align="none"), tau=5.0, detail=False)
    for r in (a, b, c):
        assert r.settings["tau_mm"] == 5.0 and r.settings["detail"] is False and "detail" not in r.energy
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.vertices, c.vertices)
    with pytest.raises(TypeError, match="taux"):
        shapespace.fit(pca, truth, taux=3.0)
    with pytest.raises(ShapespaceError, match="max_level applies to wavelet models only"):
        shapespace.fit(pca, truth, align="none", max_level=1)


def test_align_defaults_to_the_landmarks_when_given_else_auto(pca, truth):
    res = shapespace.fit(pca, truth, units="mm", gauss_newton=5, detail=False)
    assert res.settings["align"] == "auto"
    lm = {n: truth[i] for n, i in pca.landmarks_.items()}
    res = shapespace.fit(pca, truth, landmarks=lm, units="mm", gauss_newton=5, detail=False)
    assert res.settings["align"] == "landmarks"


def test_tau_in_each_frame():
    from shapespace.fitting.detail import DETAIL_GRID_SMOOTHING, DETAIL_NOISE_MM, DETAIL_SMOOTHING, DETAIL_TAU
    from shapespace.fitting.truncation import Truncation
    from shapespace.options import PAPER_TAU_MM
    t = Truncation(5.0, to_units=0.1)
    assert t.in_frame(2.0) == 2.5 and t.fraction(0.5) == 2.5 and t.scan_units == pytest.approx(0.5)
    f = 5.0 / PAPER_TAU_MM
    assert t.detail(1.0) == {"tau": DETAIL_TAU * f, "smoothing": DETAIL_SMOOTHING * f,
                             "noise_mm": DETAIL_NOISE_MM * f, "bound": 5.0,
                             "grid_smoothing": DETAIL_GRID_SMOOTHING * f}
    assert t.detail(2.0)["bound"] == 2.5 and t.detail(2.0)["tau"] == DETAIL_TAU * f / 2.0
