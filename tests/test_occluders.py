"""Occluders and outliers farther than tau from the face change nothing (Eq. 12's promise).

Every stage of a fit (alignment refinement, Gauss-Newton correspondences,
L-BFGS-B, the wavelet sampler, the distance bounds) must honour the
truncation: scan points more than tau from every model vertex cost a
constant and pull nothing. Each test fits a scan with a hole (an eye disc,
or the regions behind glasses) with and without an occluder placed 15 to 20
mm in front of the face, and checks that the fit does not move. (Points
within tau of the face do count in Eq. 12 by design; the occluders here are
built to stay outside it, measured on the true surface.)
"""
import numpy as np
import pytest

import shapespace
from conftest import shared_data
from shapespace import synth
from shapespace.data import load_training_set
from shapespace.evaluate.errors import surface_distance
from shapespace.fitting import DEFAULT_LANDMARKS
from shapespace.geometry.surface import sample_triangles

TAU = 10.0
#: radius of the eye hole (mm): its centre is farther from the hole's rim than the
#: occluder is from the face, so the occluder is the nearest scan point there
HOLE = 25.0


@pytest.fixture(scope="module")
def synth_models():
    ts = load_training_set("synthetic:40", seed=0)
    return {"pca": shapespace.PCAModel(15).fit(ts),
            "wavelet": shapespace.WaveletModel(base=(5, 7), levels=4).fit(ts)}


@pytest.fixture(scope="module")
def face():
    verts, faces = synth.face(synth.random_identity(np.random.default_rng(77)))
    pts = sample_triangles(verts, faces, 15000, np.random.default_rng(1))[0]
    pts = pts + np.random.default_rng(2).normal(scale=0.2, size=pts.shape)
    lm = {n: verts[synth.landmark_indices()[n]] for n in DEFAULT_LANDMARKS}
    return verts, faces, pts, lm


def _front_patch(centre_xy, radius, surface_pts, gap, rng, n=2500):
    """A disc of points (a hand) ``gap`` mm in front (+z) of the surface beneath each of them."""
    from scipy.spatial import cKDTree
    uv = rng.uniform(-1.0, 1.0, size=(n, 2)) * radius
    xy = uv[np.linalg.norm(uv, axis=1) < radius] + centre_xy
    near = cKDTree(surface_pts[:, :2]).query_ball_point(xy, 6.0)
    z = np.array([surface_pts[i, 2].max() if i else np.nan for i in near])
    keep = np.isfinite(z)
    return np.column_stack([xy[keep], z[keep] + gap])


def _ring(centre_xy, half_w, half_h, surface_pts, gap, rng, n=900):
    """A glasses-frame ellipse (a band 15 % of its size wide) ``gap`` mm in front of the surface beneath it."""
    from scipy.spatial import cKDTree
    a = rng.uniform(0, 2 * np.pi, n)
    w = 1.0 + 0.15 * rng.random(n)
    xy = np.column_stack([centre_xy[0] + half_w * w * np.cos(a), centre_xy[1] + half_h * w * np.sin(a)])
    near = cKDTree(surface_pts[:, :2]).query_ball_point(xy, 6.0)
    z = np.array([surface_pts[i, 2].max() if i else np.nan for i in near])
    keep = np.isfinite(z)
    return np.column_stack([xy[keep], z[keep] + gap])


def _fits(model, clean, dirty, **kw):
    out = []
    for pts in (clean, dirty):
        res = shapespace.fit(model, pts, units="mm", tau=TAU, **kw)
        out.append(res.template_vertices if res.template_vertices is not None else res.vertices)
    return out


def _far(points, verts, faces, at_least):
    d = surface_distance(points, verts, faces)
    assert d.min() >= at_least, d.min()           # the occluder really is outside tau
    return points


@pytest.mark.parametrize("kind", ["pca", "wavelet"])
def test_hand_in_front_of_an_eye_hole(synth_models, face, kind):
    verts, faces, pts, lm = face
    eye = 0.5 * (lm["right_eye_outer"] + lm["right_eye_inner"])
    hole = np.linalg.norm(pts[:, :2] - eye[:2], axis=1) < HOLE
    clean = pts[~hole]
    patch = _far(_front_patch(eye[:2], HOLE + 5.0, verts, 20.0, np.random.default_rng(3)), verts, faces,
                 1.1 * TAU)
    a, b = _fits(synth_models[kind], clean, np.vstack([clean, patch]), landmarks=lm)
    inside = np.linalg.norm(verts[:, :2] - eye[:2], axis=1) < HOLE
    diff = np.linalg.norm(a - b, axis=1)
    print(f"{kind}: hand 20 mm in front of the eye hole moves the fit in the hole by max {diff[inside].max():.4f} mm")
    assert diff[inside].max() < 0.1 and diff.max() < 0.1


@pytest.mark.parametrize("kind", ["pca", "wavelet"])
def test_glasses_frames_in_front_of_both_eyes(synth_models, face, kind):
    verts, faces, pts, lm = face
    rng = np.random.default_rng(4)
    eyes = [0.5 * (lm["right_eye_outer"] + lm["right_eye_inner"]),
            0.5 * (lm["left_eye_outer"] + lm["left_eye_inner"])]
    behind = np.zeros(len(pts), bool)
    for e in eyes:
        behind |= ((pts[:, 0] - e[0]) / 22.0) ** 2 + ((pts[:, 1] - e[1]) / 17.0) ** 2 < 1.0
    clean = pts[~behind]
    frames = np.vstack([_ring(e[:2], 22.0, 17.0, verts, 15.0, rng) for e in eyes])
    frames = _far(frames, verts, faces, 1.1 * TAU)
    a, b = _fits(synth_models[kind], clean, np.vstack([clean, frames]), landmarks=lm)
    diff = np.linalg.norm(a - b, axis=1)
    print(f"{kind}: glasses 15 mm in front of the eyes move the fit by max {diff.max():.4f} mm")
    assert diff.max() < 0.1


@pytest.mark.parametrize("kind", ["pca", "wavelet"])
def test_uniform_outliers_outside_tau(synth_models, face, kind):
    verts, faces, pts, lm = face
    eye = 0.5 * (lm["right_eye_outer"] + lm["right_eye_inner"])
    pts = pts[np.linalg.norm(pts[:, :2] - eye[:2], axis=1) >= HOLE]      # outliers are nearest in the hole
    rng = np.random.default_rng(5)
    lo, hi = verts.min(0) - 20.0, verts.max(0) + 20.0
    cand = lo + (hi - lo) * rng.random((6 * len(pts) // 10, 3))
    far = cand[surface_distance(cand, verts, faces) > 1.5 * TAU][: len(pts) // 10]   # 10 % outliers
    a, b = _fits(synth_models[kind], pts, np.vstack([pts, far]), landmarks=lm)
    diff = np.linalg.norm(a - b, axis=1)
    print(f"{kind}: {len(far)} outliers (10 %) farther than 1.5 tau move the fit by max {diff.max():.4f} mm")
    assert diff.max() < 0.1


def test_hand_in_front_of_an_eye_hole_on_a_sparse_real_scan(tmp_path):
    """The issue's setting: a real scan as a sparse point cloud (4 mm), right eye removed, a hand 20 mm in front."""
    from shapespace.align.spin import voxel_downsample
    from shapespace.fitting.energy import scan_points_for_fit
    from shapespace.io.landmarks import read_landmarks
    scan = shapespace.read_scan(shared_data("scans", "meshmonk", "DemoFace_10K.obj"))
    _, lm = read_landmarks(shared_data("scans", "meshmonk", "DemoFaceLandmarks.csv"))
    names = ["right_eye_inner", "left_eye_inner", "nose_tip", "mouth_right", "mouth_left"]
    ts = load_training_set(shared_data("ict-facekit", "ict_narrow_face_mm.npz"), samples=60, seed=0)
    model = shapespace.PCAModel(30).fit(ts)
    dense, _ = scan_points_for_fit(scan, 60000, rng=0)
    pts = dense[voxel_downsample(dense, 4.0)]
    eye = lm[0] + np.array([-16.0, 0.0, 0.0])          # right eye centre, beside its inner corner
    hole = (np.linalg.norm(pts[:, :2] - eye[:2], axis=1) < HOLE) & (pts[:, 2] > eye[2] - 40.0)
    clean = pts[~hole]
    face_pts = dense[(np.linalg.norm(dense[:, :2] - eye[:2], axis=1) < HOLE + 5) & (dense[:, 2] > eye[2] - 40.0)]
    patch = _front_patch(eye[:2], HOLE + 5.0, face_pts, 20.0, np.random.default_rng(3), n=900)
    a, b = _fits(model, clean, np.vstack([clean, patch]), landmarks=lm, model_landmarks=names)
    inside = np.linalg.norm(a[:, :2] - eye[:2], axis=1) < HOLE
    diff = np.linalg.norm(a - b, axis=1)
    print(f"DemoFace, {len(clean)} points at 4 mm: the hand moves the fit in the hole by max "
          f"{diff[inside].max():.4f} mm ({inside.sum()} vertices)")
    assert inside.sum() > 50 and diff.max() < 0.1


def _crop_to(verts, faces, near):
    """The sub-mesh of the triangles whose three vertices are in ``near``, re-indexed."""
    keep = near[faces].all(axis=1)
    used = np.unique(faces[keep])
    index = -np.ones(len(verts), np.int64)
    index[used] = np.arange(len(used))
    return verts[used], index[faces[keep]]


def test_hand_over_the_eye_of_a_noisy_real_scan_keeps_the_face_behind_it(monkeypatch):
    """The report's ``hand_eye`` condition on a real face with 1.5 mm noise and 10 % outliers.

    The local fit's mostly point-to-plane model took a cloud's normals from 12 neighbours; with
    1.5 mm noise those planes are mostly noise, and next to the hand they pulled the face behind it
    towards wrong surfaces. Three placements of the hand (the simulator's seeds 1 to 3) on
    DemoFace cropped to the face (the truth within 15 mm of a plain fit's grid): over them, the
    default (normals from a neighbourhood that grows with the noise, then the detail stage) must
    beat the plain point-to-point fit (Eq. 12 itself, sampled) inside the occluded region, be no
    worse there than the plain fit with 12-neighbour normals (the fit before this test), and beat
    both by 5 % on the whole face (medians over the placements). All three start from the wavelet
    model's global part (``fit(start="global")``); the crop and the simulator's landmarks come from
    the paper's plain fit from the mean, so that the scans do not change with the defaults. Measured:
    inside 1.190, 1.143 and 0.782 mm (default), 1.273, 1.435, 0.915 (12 neighbours), 1.153, 1.197,
    0.884 (point-to-point); whole face 0.917, 1.004, 0.887 against 1.122, 1.222, 1.042 and 1.047,
    1.185, 1.067 mm. (The default from the mean, before the global start, on the same scans: inside
    2.150, 1.084, 1.165 mm, whole face 0.928, 0.850, 0.834.)
    """
    import functools
    from scipy.spatial import cKDTree
    from shapespace.data import load_training_set
    from shapespace.evaluate import clean_scans as cs
    from shapespace.evaluate.scans_sim import occluded_scan
    from shapespace.fitting import local_fit
    from shapespace.fitting.fitters import fit_weights
    from shapespace.fitting.energy import ScanTarget
    model = shapespace.WaveletModel().fit(load_training_set(
        shared_data("ict-facekit", "ict_narrow_face_mm.npz"), samples=100, seed=0))
    inp = cs.demoface_scan(shared_data())
    # the simulator's landmarks (eye corners, chin) and the face's extent from a plain fit of the clean scan
    # the paper's plain fit (from the mean), so that the scans do not change with the fit's defaults
    plain = shapespace.fit(model, inp.scan, landmarks=inp.landmarks, units="mm", max_level=3, detail=False,
                           start="mean")
    near = surface_distance(inp.truth_vertices, plain.vertices_mm[fit_weights(model) > 0]) < 15.0
    verts, faces = _crop_to(inp.truth_vertices, inp.truth_faces, near)
    lm = plain.landmarks_mm()

    def errors(pts, unseen, **kw):
        res = shapespace.fit(model, pts, landmarks=inp.landmarks, units="mm", max_level=5, **kw)
        t = res.template_vertices_mm
        d = surface_distance(t, verts, faces)
        inside = unseen[cKDTree(verts).query(t)[1]] & (d < TAU)
        return float(np.median(d[inside])), float(np.median(d[d < TAU]))

    found = {"default": [], "twelve": [], "point": []}
    for seed in (1, 2, 3):
        rng = np.random.default_rng(seed)
        sim = occluded_scan(verts, faces, {n: lm[n] for n in DEFAULT_LANDMARKS}, "hand_eye", rng,
                            n_points=35000, noise_mm=1.5)
        lo, hi = verts.min(0) - 20.0, verts.max(0) + 20.0
        pts = np.vstack([sim.points, lo + (hi - lo) * rng.random((len(sim.points) // 10, 3))])
        found["default"].append(errors(pts, sim.unseen))
        with monkeypatch.context() as m:
            # 12 neighbours, all alike (the estimate's (k, width); patching normal_neighbours alone,
            # as this test did, changed nothing since the estimate stopped asking it)
            m.setattr(ScanTarget, "_normal_estimate", lambda self: (self.k_normals, np.inf))
            found["twelve"].append(errors(pts, sim.unseen, detail=False))      # the fit before this test
        with monkeypatch.context() as m:
            m.setattr(local_fit, "fit_local", functools.partial(local_fit.fit_local, tangential=1.0))
            found["point"].append(errors(pts, sim.unseen, detail=False))       # the paper's Eq. 12, sampled
    for name, rows in found.items():
        print(f"hand over the eye, 1.5 mm noise, 10 % outliers, {name}: median inside the occluded region / "
              f"whole face per placement " + ", ".join(f"{a:.3f} / {b:.3f}" for a, b in rows) + " mm")
    default, twelve, point = (np.median(np.array(found[k]), axis=0) for k in ("default", "twelve", "point"))
    assert default[0] < point[0] and default[0] < 1.05 * twelve[0], (default, twelve, point)
    assert default[1] < 0.95 * min(twelve[1], point[1]), (default, twelve, point)
