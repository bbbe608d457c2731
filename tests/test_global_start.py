"""The wavelet fit's global start: a fit of the model's global part, and the local fit's pull towards it.

The local model's coefficients are independent: with them alone, a fit
moves the surface along its normal as the scan asks, but also lets it
slide along itself where the scan's planes say nothing, and features (the
eyelids, the lip line) land off their place. ``fit(start="global")`` (the
default) starts the local fit from a fit of the model's global PCA part and
pulls it towards that start (``fit_local(anchor=...)``). The real-data
tests need the shared data (they skip with a reason without it, and fail
under ``SHAPESPACE_REQUIRE_DATA=1``).
"""
import numpy as np
import pytest

import shapespace
from conftest import shared_data
from shapespace.data import load_training_set
from shapespace.errors import ShapespaceError
from shapespace.fitting.fitters import local_wavelet
from shapespace.fitting.energy import ScanTarget
from shapespace.fitting.local_fit import fit_local
from shapespace.models.wavelet import WaveletModel


@pytest.fixture(scope="module")
def synth_wavelet():
    return WaveletModel(base=(5, 7), levels=4).fit(load_training_set("synthetic:12", seed=0))


@pytest.fixture(scope="module")
def synth_scan():
    from shapespace import synth
    from shapespace.geometry.surface import sample_triangles
    verts, faces = synth.face(synth.random_identity(np.random.default_rng(5)))
    pts = sample_triangles(verts, faces, 8000, np.random.default_rng(0))[0]
    lm = {n: verts[synth.landmark_indices()[n]] for n in shapespace.fitting.DEFAULT_LANDMARKS}
    return pts, lm


def test_start_is_reported_and_switchable(synth_wavelet, synth_scan):
    pts, lm = synth_scan
    res = shapespace.fit(synth_wavelet, pts, landmarks=lm, samples=7, units="mm")
    start = res.stats["start"]
    assert start["from"] == "global" and start["components"] == synth_wavelet.global_.n_params
    assert start["gauss_newton_iterations"] >= 1 and start["nn_queries"] > 0
    assert res.settings["start"] == "global"
    plain = shapespace.fit(synth_wavelet, pts, landmarks=lm, samples=7, units="mm", start="mean")
    assert plain.stats["start"] == {"from": "mean"} and plain.settings["start"] == "mean"
    assert not np.allclose(plain.vertices, res.vertices)
    # from the start the coarse levels are swept once (START_SWEEPS), from the mean four times
    from shapespace.fitting.fitters.local_wavelet import START_SWEEPS
    from shapespace.fitting.local_fit import COARSE_SWEEPS
    assert start["coarse_sweeps"] == START_SWEEPS < COARSE_SWEEPS
    assert res.stats["batches"] < plain.stats["batches"]
    # a model without a global part (a file from before it) starts from the mean
    old = WaveletModel.from_arrays({k: v for k, v in synth_wavelet.to_arrays().items()
                                    if not k.startswith("global_")})
    again = shapespace.fit(old, pts, landmarks=lm, samples=7, units="mm")
    assert again.stats["start"] == {"from": "mean"}
    assert np.allclose(again.vertices, plain.vertices)
    with pytest.raises(ShapespaceError, match="start must be 'global' or 'mean', got 'middle'"):
        shapespace.fit(synth_wavelet, pts, landmarks=lm, start="middle")


def test_anchor_pulls_the_local_fit_to_its_start(synth_wavelet, synth_scan):
    """A huge anchor keeps the fit where it starts; none gives the paper's sampler; a negative one is refused."""
    pts, _ = synth_scan
    m = synth_wavelet
    target = ScanTarget(pts - pts.mean(0) + m.mean_.mean(0))
    init = m.project(m.mean_ + np.array([0.0, 0.0, 1.5]))          # the mean, 1.5 mm off along z
    start = m.reconstruct(init)
    held, _ = fit_local(m, target, tau=10.0, box=1.0, samples=9, init=init, anchor=1e6)
    assert np.abs(m.reconstruct(held) - start).max() < 0.05
    free, _ = fit_local(m, target, tau=10.0, box=1.0, samples=9, init=init)
    assert np.abs(m.reconstruct(free) - start).max() > 1.0
    none, _ = fit_local(m, target, tau=10.0, box=1.0, samples=9, init=init, anchor=0.0)
    assert np.array_equal(none, free)
    with pytest.raises(ShapespaceError, match="anchor must be >= 0"):
        fit_local(m, target, tau=10.0, box=1.0, samples=9, anchor=-1.0)


# ---------------------------------------------------------------------------
# real data
# ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ict_wavelet():
    return WaveletModel().fit(load_training_set(shared_data("ict-facekit", "ict_narrow_face_mm.npz"),
                                                samples=100, seed=0))


@pytest.fixture(scope="module")
def clean_inputs():
    from shapespace.evaluate import clean_scans as cs
    for parts in (("scans", "meshmonk", "DemoFace_10K.obj"), ("ict-facekit", "FaceXModel", "identity001.obj")):
        shared_data(*parts)
    return cs.clean_inputs(shared_data())


def test_default_local_fit_beats_nricp_on_clean_scans(ict_wavelet, clean_inputs):
    """``bench clean`` at the default settings: the local model's template median and p90 beat nricp's.

    Measured: DemoFace mesh 0.033 / 1.180 against 0.355 / 1.466 mm, at 4 mm
    0.067 / 1.257 against 0.361 / 1.478, the FaceXModel head 0.028 / 0.249
    against 0.063 / 0.259 (from the mean: 0.025 / 1.434, 0.063 / 1.341 and
    0.035 / 0.307 before the start and the grid pass's longer membrane).
    """
    from shapespace.evaluate import clean_scans as cs
    rows = cs.compare({"wavelet": ict_wavelet}, clean_inputs, samples=50, max_level=5)
    for v in cs.verdicts(rows):
        print(f"{v['input']}: local {v['median_mm']:.3f} / {v['p90_mm']:.3f}, "
              f"nricp {v['nricp_median_mm']:.3f} / {v['nricp_p90_mm']:.3f} mm")
        assert not v["loses"], v
    assert {r["start"] for r in rows if r["method"] == "wavelet"} == {"global"}


def test_global_start_keeps_the_head_features_in_place(ict_wavelet, clean_inputs):
    """On the FaceXModel head (the template's topology), the start halves the vertex-to-vertex p90.

    Measured: v2v p90 0.723 mm with the global start, 1.359 mm from the mean;
    the surface p90 0.249 against 0.311 mm.
    """
    from shapespace.evaluate import clean_scans as cs
    head = clean_inputs[2]
    n = ict_wavelet.template_mean_.shape[0]
    out = {}
    for start in ("global", "mean"):
        res = shapespace.fit(ict_wavelet, head.scan, landmarks=head.landmarks, align="landmarks",
                             units="mm", max_level=5, samples=50, start=start)
        v2v = np.linalg.norm(res.template_vertices_mm - head.truth_vertices[:n], axis=1)
        p90 = cs.template_errors(res.template_vertices_mm, head.truth_vertices, head.truth_faces)["p90_mm"]
        out[start] = (float(np.quantile(v2v, 0.9)), p90)
    print(f"head: v2v p90 / surface p90, global start {out['global'][0]:.3f} / {out['global'][1]:.3f}, "
          f"mean {out['mean'][0]:.3f} / {out['mean'][1]:.3f} mm")
    assert out["global"][0] < 0.65 * out["mean"][0]
    assert out["global"][1] < out["mean"][1]


def test_the_start_is_truncated_short_of_glasses(ict_wavelet, monkeypatch):
    """Glasses a few mm in front of the eyes pull a start truncated at tau; at START_TAU * tau they do not.

    Measured on 3 held-out ICT faces (``bench occlusion --conditions
    none,glasses,hair``), wavelet v2v mean: 5.53 mm with a start truncated at
    tau, 2.23 mm at 0.5 tau, 2.63 mm from the mean; on this face 2.95 and
    1.33 mm.
    """
    from shapespace.data import ict
    from shapespace.evaluate.scans_sim import occluded_scan
    neutral, modes, faces, lms = ict.load_ict_npz(shared_data("ict-facekit", "ict_narrow_face_mm.npz"))
    rng = np.random.default_rng(11)
    truth = neutral + np.tensordot(rng.standard_normal(modes.shape[0]), modes, axes=1)
    pts = occluded_scan(truth, faces, {n: truth[i] for n, i in lms.items()}, "glasses", rng,
                        n_points=35000, noise_mm=0.3).points
    lm = {n: truth[lms[n]] for n in shapespace.fitting.DEFAULT_LANDMARKS}
    v2v = {}
    for frac in (1.0, local_wavelet.START_TAU):
        monkeypatch.setattr(local_wavelet, "START_TAU", frac)
        res = shapespace.fit(ict_wavelet, pts, landmarks=lm, units="mm", max_level=5, samples=50)
        v2v[frac] = float(np.linalg.norm(res.template_vertices_mm - truth, axis=1).mean())
    print("glasses, v2v mean by the start's truncation (fraction of tau): "
          + ", ".join(f"{k:g}: {v:.3f} mm" for k, v in v2v.items()))
    assert v2v[local_wavelet.START_TAU] < 0.8 * v2v[1.0]
