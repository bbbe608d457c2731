"""The wavelet model's coarse-to-fine sampler: fast vs reference, bounds, levels, real scans."""
import numpy as np
import pytest

import shapespace
from shapespace import synth
from shapespace.data import load_training_set
from shapespace.fitting.fitters import fit_weights
from shapespace.fitting.energy import ScanTarget, scan_points_for_fit
from shapespace.fitting.local_fit import (coefficient_batches, fit_local, fit_local_reference,
                                          synthesis_csc)
from shapespace.io.scans import Scan
from shapespace.models.wavelet import WaveletModel

from conftest import shared_data


@pytest.fixture(scope="module")
def training():
    return load_training_set("synthetic:20", seed=0)


def _cloud(verts, faces, n=20000, noise=0.3, seed=0):
    pts, _ = scan_points_for_fit(Scan(verts, faces, "mm", 1.0, "<t>", False), n, rng=seed)
    return pts + np.random.default_rng(seed).normal(scale=noise, size=pts.shape)


def _held_out(seed):
    return synth.face(synth.random_identity(np.random.default_rng(seed), scale=0.8))


@pytest.mark.parametrize("base, levels", [((3, 4), 4), ((5, 7), 4)])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_fast_sampler_matches_or_beats_reference(training, base, levels, seed):
    model = WaveletModel(base=base, levels=levels).fit(training)
    target = ScanTarget(_cloud(*_held_out(seed), seed=seed))
    w = fit_weights(model)
    _, ref = fit_local_reference(model, target, tau=10.0, box=1.0, samples=11, weights=w)
    _, fast = fit_local(model, target, tau=10.0, box=1.0, samples=11, weights=w, tangential=1.0)   # Eq. 12 itself
    print(f"grid {model.grid_shape} seed {seed}: fast {fast['energy']:.1f} ({fast['nn_queries']} NN queries)"
          f" vs reference {ref['energy']:.1f} ({ref['nn_queries']} queries)")
    assert fast["energy"] <= ref["energy"]
    assert fast["nn_queries"] < 0.25 * ref["nn_queries"]


@pytest.mark.parametrize("seed", [1, 2])
def test_point_to_plane_reaches_the_surface_of_a_sparse_cloud(training, seed):
    """Between the points of a 4 mm cloud the default (mostly point-to-plane) model halves the error."""
    from shapespace.align.spin import voxel_downsample
    from shapespace.evaluate.errors import surface_distance
    from shapespace.geometry.surface import sample_triangles
    model = WaveletModel(base=(5, 7), levels=5).fit(training)
    w = fit_weights(model)
    verts, faces = _held_out(seed)
    dense, _ = sample_triangles(verts, faces, 200000, seed)
    cloud = dense[voxel_downsample(dense, 4.0)]
    median = {}
    for name, lam in (("point-to-point", 1.0), ("default", None)):
        kw = {} if lam is None else {"tangential": lam}
        params, _ = fit_local(model, ScanTarget(cloud), tau=10.0, box=1.0, samples=20, weights=w, **kw)
        d = surface_distance(model.reconstruct(params), verts, faces)
        d = d if w is None else d[w > 0]
        median[name] = float(np.median(d))
    print(f"seed {seed}, {len(cloud)} points: median error {median}")
    assert median["default"] < 0.7 * median["point-to-point"]


def test_batches_have_disjoint_supports(training):
    model = WaveletModel(base=(5, 7), levels=4).fit(training)
    csc = synthesis_csc(model)
    for level in range(4):
        batches = coefficient_batches(model, level)
        cols = np.concatenate(batches)
        assert sorted(cols) == sorted(np.flatnonzero(model.levels_of_coef_ == level))
        for batch in batches[:5]:
            rows = np.concatenate([csc.indices[csc.indptr[k]:csc.indptr[k + 1]] for k in batch])
            assert len(rows) == len(np.unique(rows))


def test_bounds_levels_and_recovery(training):
    model = WaveletModel(base=(5, 7), levels=4).fit(training)
    rng = np.random.default_rng(4)
    std = model.std_
    truth_params = rng.uniform(-0.7, 0.7, std.size) * std
    truth = model.reconstruct(truth_params)
    target = ScanTarget(_cloud(truth, model.faces_, noise=0.1))
    params, info = fit_local(model, target, tau=10.0, samples=21, box=1.0, weights=fit_weights(model))
    assert np.all(np.abs(params) <= std + 1e-12)
    err = np.linalg.norm(model.reconstruct(params) - truth, axis=1).mean()
    mean_err = np.linalg.norm(model.mean_ - truth, axis=1).mean()
    print(f"wavelet recovery: v2v {err:.3f} mm (mean {mean_err:.3f} mm)")
    assert err < 0.4 * mean_err and err < 0.4
    # energies fall level by level
    assert np.all(np.diff(info["energy_per_level"]) <= 1e-9)
    coarse, cinfo = fit_local(model, target, tau=10.0, box=1.0, samples=21, max_level=1)
    finer = model.levels_of_coef_ > 1
    assert np.all(coarse.reshape(-1, 3)[finer] == 0)
    assert cinfo["energy"] >= info["energy"]
    small, _ = fit_local(model, target, tau=10.0, samples=21, box=0.2)
    assert np.all(np.abs(small) <= 0.2 * std + 1e-12)


def test_fit_api_wavelet_outputs(training, tmp_path):
    model = WaveletModel(base=(5, 7), levels=4).fit(training)
    verts, faces = _held_out(9)
    lm = {n: verts[synth.landmark_indices()[n]] for n in shapespace.fitting.DEFAULT_LANDMARKS}
    res = shapespace.fit(model, _cloud(verts, faces), landmarks=lm, samples=11)
    assert res.template_vertices.shape == verts.shape
    err = np.linalg.norm(res.template_vertices - verts, axis=1).mean()
    print(f"wavelet fit, held-out synthetic face on the template: v2v {err:.3f} mm")
    assert err < 2.0
    res.save_ply(tmp_path / "grid.ply")
    res.save_ply(tmp_path / "template.ply", topology="template")
    assert set(res.energy) >= {"initial", "level0", "level3", "final"}


@pytest.fixture(scope="module")
def ict_wavelet():
    return WaveletModel().fit(load_training_set(shared_data("ict-facekit", "ict_narrow_face_mm.npz"),
                                                samples=100, seed=0))


def test_real_scan_demoface_wavelet(ict_wavelet):
    scan = shared_data("scans", "meshmonk", "DemoFace_10K.obj")
    lm = shared_data("scans", "meshmonk", "DemoFaceLandmarks.csv")
    res = shapespace.fit(ict_wavelet, scan, landmarks=lm, max_level=5, samples=50,
                         model_landmarks=["right_eye_inner", "left_eye_inner", "nose_tip",
                                          "mouth_right", "mouth_left"])
    st = res.distance_stats()
    print(f"DemoFace wavelet fit to level 5: surface median {st['median']:.3f} mm, "
          f"mean {st['mean']:.3f} mm, {res.timings['fit']:.1f} s, {res.stats['nn_queries']} NN queries")
    assert st["median"] <= 0.5


@pytest.mark.parametrize("lam", [1.0, 0.1, 0.0, "per vertex"])
def test_grouped_quadratic_is_the_local_energy_model(lam):
    """g and H reproduce sum vw [(o'.n)^2 + lam (|o'|^2 - (o'.n)^2)] for any step t of each coefficient.

    ``lam`` is one value for all vertices or one per vertex (the plane trusted at some, point-to-point
    at the others); the function gets the normals scaled by sqrt(1 - lam).
    """
    from types import SimpleNamespace
    from shapespace.fitting.local_fit import _Support, _grouped_quadratic
    rng = np.random.default_rng(7)
    nb, per = 4, 9
    owner = np.repeat(np.arange(nb), per)
    owner = np.delete(owner, np.flatnonzero(owner == 2))          # one coefficient with no scored rows
    p = len(owner)
    wts, vw = rng.uniform(0.1, 1.0, p), rng.uniform(0.0, 1.0, p)
    offset = rng.normal(size=(p, 3))
    normal = rng.normal(size=(p, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    rot_b = np.linalg.qr(rng.normal(size=(nb, 3, 3)))[0]         # orthonormal columns
    grouped = rng.random(p) < 0.8
    lam = np.where(rng.random(p) < 0.5, 0.1, 1.0) if lam == "per vertex" else np.full(p, lam)
    st = SimpleNamespace(tangential=None)
    scaled = normal * np.sqrt(1.0 - lam)[:, None]
    g, h = _grouped_quadratic(st, grouped, vw, wts, _Support(np.arange(p), wts, owner, nb), offset,
                              None if np.all(lam == 1.0) else scaled, rot_b, lam)

    def energy(t):                                                 # t: (nb, 3) steps
        moved = offset + wts[:, None] * np.einsum("pjc,pc->pj", rot_b[owner], t[owner])
        on = np.einsum("pj,pj->p", moved, normal)
        q = on ** 2 + lam * (np.einsum("pj,pj->p", moved, moved) - on ** 2)
        return np.bincount(owner, np.where(grouped, vw * q, 0.0), minlength=nb)

    for _ in range(3):
        t = rng.normal(size=(nb, 3))
        expect = energy(t) - energy(np.zeros((nb, 3)))
        got = 2.0 * np.einsum("bc,bc->b", g, t) + np.einsum("bc,bcd,bd->b", t, h, t)
        np.testing.assert_allclose(got, expect, rtol=1e-10, atol=1e-10)
    assert np.all(g[2] == 0) and np.all(h[2] == 0)
