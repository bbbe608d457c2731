"""The detail stage (``shapespace.fitting.detail``): it follows a close, clean scan and nothing else."""
import numpy as np
import pytest

import shapespace
from conftest import shared_data
from shapespace.fitting.detail import DETAIL_TAU, detail_displacement
from shapespace.fitting.energy import ScanTarget


def _sheet(n=60, spacing=1.0):
    """A flat square mesh (n x n vertices, ``spacing`` mm apart) in the plane z = 0."""
    i, j = np.mgrid[0:n, 0:n]
    v = np.column_stack([i.ravel() * spacing, j.ravel() * spacing, np.zeros(n * n)])
    p = (i[:-1, :-1] * n + j[:-1, :-1]).ravel()
    faces = np.concatenate([np.stack([p, p + n, p + n + 1], 1), np.stack([p, p + n + 1, p + 1], 1)])
    return v, faces


def _bump(xy, centre, height, radius):
    return height * np.exp(-((xy - centre) ** 2).sum(axis=1) / (2.0 * radius ** 2))


def test_follows_a_close_surface_and_ignores_a_far_one():
    """A 1.5 mm bump is followed; a patch farther than tau (an occluder) moves nothing under it."""
    v, faces = _sheet()
    rng = np.random.default_rng(0)
    xy = rng.uniform(0.0, 59.0, size=(20000, 2))
    z = _bump(xy, np.array([20.0, 30.0]), 1.5, 5.0)
    occluder = np.hypot(xy[:, 0] - 45.0, xy[:, 1] - 30.0) < 8.0
    z[occluder] = DETAIL_TAU + 5.0                                  # in front, beyond the stage's reach
    moved, info = detail_displacement(v, faces, ScanTarget(np.column_stack([xy, z])), bound=10.0)
    got = v[:, 2] + moved[:, 2]
    want = _bump(v[:, :2], np.array([20.0, 30.0]), 1.5, 5.0)
    near_bump = np.hypot(v[:, 0] - 20.0, v[:, 1] - 30.0) < 4.0
    under = np.hypot(v[:, 0] - 45.0, v[:, 1] - 30.0) < 5.0
    print(f"bump: error {np.abs(got - want)[near_bump].max():.3f} mm (was up to 1.5); under the occluder: "
          f"max move {np.abs(moved[under]).max():.4f} mm; noise {info['noise_mm']:.3f} mm")
    assert np.abs(got - want)[near_bump].max() < 0.25
    assert np.abs(moved[under]).max() < 0.05
    assert np.allclose(moved[:, :2], 0.0)                            # along the normal only


def test_smoother_is_one_solve_with_the_longer_membrane():
    """``smoother`` gives the first pass of a stage with that membrane, from the same nearest points."""
    v, faces = _sheet()
    rng = np.random.default_rng(3)
    xy = rng.uniform(0.0, 59.0, size=(20000, 2))
    target = ScanTarget(np.column_stack([xy, _bump(xy, np.array([30.0, 30.0]), 1.0, 1.5)]))
    moved, info = detail_displacement(v, faces, target, smoothing=1.5, smoother=4.0, bound=10.0)
    one, _ = detail_displacement(v, faces, target, smoothing=4.0, iterations=1, bound=10.0)
    assert np.allclose(info["smoother"], one, atol=1e-9)
    assert np.allclose(info["smoother"][:, :2], 0.0)
    # the longer membrane spreads the narrow bump: lower at its top, higher beside it
    top = np.argmin(np.hypot(v[:, 0] - 30.0, v[:, 1] - 30.0))
    beside = np.argmin(np.hypot(v[:, 0] - 34.0, v[:, 1] - 30.0))
    assert info["smoother"][top, 2] < moved[top, 2] and info["smoother"][beside, 2] > moved[beside, 2]
    assert "smoother" not in detail_displacement(v, faces, target, bound=10.0)[1]


def test_noise_lowers_its_confidence():
    """On a noisy scan of the same surface it moves much less: the noise is measured, not followed."""
    v, faces = _sheet()
    rng = np.random.default_rng(1)
    xy = rng.uniform(0.0, 59.0, size=(3500, 2))                      # 1 point per mm^2, as a face scan
    flat = np.column_stack([xy, np.zeros(len(xy))])
    clean, info_c = detail_displacement(v, faces, ScanTarget(flat + [0.0, 0.0, 0.5]), bound=10.0)
    noisy = flat + [0.0, 0.0, 0.5] + rng.normal(scale=[0.0, 0.0, 1.5], size=flat.shape)
    moved, info_n = detail_displacement(v, faces, ScanTarget(noisy), bound=10.0)
    print(f"clean: confidence {info_c['confidence']:.2f}, median move {np.median(clean[:, 2]):.3f} mm; "
          f"1.5 mm noise: noise {info_n['noise_mm']:.2f} mm, confidence {info_n['confidence']:.2f}, "
          f"move std {moved[:, 2].std():.3f} mm")
    assert np.median(clean[:, 2]) > 0.4
    assert 0.8 < info_n["noise_mm"] < 2.0 and info_n["confidence"] < 0.15
    assert moved[:, 2].std() < 0.1


@pytest.fixture(scope="module")
def ict_wavelet():
    from shapespace.data import load_training_set
    return shapespace.WaveletModel().fit(load_training_set(
        shared_data("ict-facekit", "ict_narrow_face_mm.npz"), samples=100, seed=0))


def test_demoface_detail_beats_the_plain_fit(ict_wavelet):
    """On the clean DemoFace mesh the stage lowers the template's median and p90 error, measured on the mesh."""
    from shapespace.evaluate import clean_scans as cs
    inp = cs.demoface_scan(shared_data())
    errors = {}
    for detail in (False, True):
        res = shapespace.fit(ict_wavelet, inp.scan, landmarks=inp.landmarks, units="mm", max_level=3,
                             samples=11, detail=detail)
        errors[detail] = cs.template_errors(res.template_vertices_mm, inp.truth_vertices, inp.truth_faces)
    print(f"DemoFace template: plain median {errors[False]['median_mm']:.3f} p90 {errors[False]['p90_mm']:.3f}, "
          f"detail median {errors[True]['median_mm']:.3f} p90 {errors[True]['p90_mm']:.3f} mm; "
          f"stage {res.timings['detail']:.2f} s, {res.stats['detail']['nn_queries']} NN queries")
    assert errors[True]["median_mm"] < 0.5 * errors[False]["median_mm"]
    assert errors[True]["p90_mm"] < 0.8 * errors[False]["p90_mm"]
    assert set(res.energy) >= {"final", "detail"} and res.settings["detail"] is True


def test_membrane_system_matches_its_definition():
    """The cached-pattern system equals ``sum_e w_e (u_i - u_j)^2 + diag(d)`` assembled term by term.

    On a mesh with shared edges (each summed once per triangle side), a vertex in no triangle
    and a second topology of the same size (the cache must not mix them up).
    """
    from shapespace.fitting.detail import _mesh_operators
    rng = np.random.default_rng(0)
    v, faces = _sheet(n=7)
    v = np.vstack([v + rng.normal(0.0, 0.1, v.shape), [[100.0, 100.0, 0.0]]])   # an isolated vertex
    for f in (faces, faces[:, [0, 2, 1]][::-1].copy()):
        area, pattern, w = _mesh_operators(v, f)
        d = rng.random(len(v))
        got = pattern.system(w, d).toarray()
        want = np.diag(d)
        for e, (i, j) in enumerate(zip(np.concatenate([f[:, 0], f[:, 1], f[:, 2]]),
                                       np.concatenate([f[:, 1], f[:, 2], f[:, 0]]))):
            want[i, i] += w[e]
            want[j, j] += w[e]
            want[i, j] -= w[e]
            want[j, i] -= w[e]
        assert np.allclose(got, want, rtol=0, atol=1e-12)
        assert np.isclose(area.sum(), 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]],
                                                                    v[f[:, 2]] - v[f[:, 0]]), axis=1).sum())
