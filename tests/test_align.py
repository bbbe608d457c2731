"""Tests of initial alignment: similarity fit, spin images, RANSAC, ICP, auto_align."""
import json
import time

import numpy as np
import pytest
from scipy.spatial import cKDTree

from conftest import shared_data
from shapespace.align.auto import AutoAlignSettings, auto_align, landmark_align
from shapespace.align.icp import icp
from shapespace.align.ransac import match_descriptors, ransac_similarity
from shapespace.align.similarity import (Similarity, axis_angle_matrix, fit_similarity,
                                         random_rotation, rotation_angle_deg)
from shapespace.align.spin import (estimate_normals, farthest_point_sampling, spin_images,
                                   support_offset, voxel_downsample)
from shapespace.errors import ShapespaceError

LANDMARKS_5 = [39, 42, 30, 48, 54]  # order of DemoFaceLandmarks.csv


def random_similarity(rng, max_deg=180.0, scale=(0.5, 2.0), shift=100.0):
    return Similarity(rng.uniform(*scale), random_rotation(rng, max_deg), rng.uniform(-shift, shift, 3))


def pose_errors(est, truth, points):
    """Rotation difference (deg) and displacement of the moved centroid of points (mm)."""
    c = points.mean(axis=0)
    return rotation_angle_deg(est.rotation, truth.rotation), float(np.linalg.norm(est.apply(c) - truth.apply(c)))


def bumpy_surface(rng, n):
    """Random samples (n, 3) of a smooth, asymmetric height field over an ellipse (mm)."""
    u = rng.uniform(-1.0, 1.0, (3 * n, 2))
    u = u[np.einsum("ij,ij->i", u, u) < 1.0][:n]
    x, y = 70.0 * u[:, 0], 90.0 * u[:, 1]
    z = (40 * np.exp(-(x**2 + y**2) / (2 * 55**2))
         + 18 * np.exp(-((x - 5) ** 2 / (2 * 9**2) + (y + 5) ** 2 / (2 * 16**2)))
         + 8 * np.exp(-((x + 30) ** 2 + (y - 35) ** 2) / (2 * 10**2))
         - 6 * np.exp(-((x - 30) ** 2 + (y + 30) ** 2) / (2 * 14**2))
         + 4 * np.sin(x / 15.0) * np.cos(y / 25.0))
    return np.column_stack([x, y, z])


def cut_away(rng, points, fraction):
    """Drop the ``fraction`` of points beyond a random vertical plane (a partial scan)."""
    d = rng.standard_normal(3)
    d[2] = 0.0
    proj = (points - points.mean(axis=0)) @ (d / np.linalg.norm(d))
    return points[proj < np.quantile(proj, 1.0 - fraction)]


# ---------------------------------------------------------------- similarity

@pytest.mark.parametrize("seed", range(5))
def test_fit_similarity_recovers_random_similarity(seed):
    rng = np.random.default_rng(seed)
    truth = random_similarity(rng)
    src = rng.normal(0.0, 50.0, (int(rng.integers(3, 40)), 3))
    est = fit_similarity(src, truth.apply(src))
    assert est.scale == pytest.approx(truth.scale, rel=1e-10)
    assert rotation_angle_deg(est.rotation, truth.rotation) < 1e-7
    np.testing.assert_allclose(est.translation, truth.translation, atol=1e-8)
    assert np.linalg.det(est.rotation) == pytest.approx(1.0)


def test_fit_similarity_rigid_and_weighted():
    rng = np.random.default_rng(7)
    truth = Similarity(1.0, random_rotation(rng), rng.normal(0, 30, 3))
    src = rng.normal(0.0, 40.0, (20, 3))
    dst = truth.apply(src)
    dst[:5] += rng.normal(0.0, 50.0, (5, 3))  # outliers, weighted out below
    w = np.r_[np.zeros(5), np.ones(15)]
    est = fit_similarity(src, dst, weights=w, scale=False)
    assert est.scale == 1.0
    assert rotation_angle_deg(est.rotation, truth.rotation) < 1e-7
    np.testing.assert_allclose(est.apply(src[5:]), dst[5:], atol=1e-8)
    assert rotation_angle_deg(fit_similarity(src, dst).rotation, truth.rotation) > 0.1


def test_fit_similarity_never_returns_a_reflection():
    rng = np.random.default_rng(3)
    src = rng.normal(0.0, 30.0, (10, 3))
    mirrored = src * [-1.0, 1.0, 1.0]
    est = fit_similarity(src, mirrored)
    assert np.linalg.det(est.rotation) == pytest.approx(1.0)


@pytest.mark.parametrize("src, dst, match", [
    (np.zeros((2, 3)), np.zeros((2, 3)), "at least 3"),
    (np.eye(3), np.eye(4, 3), "got 4 target points for 3 source points"),
    (np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]), np.eye(3), "NaN"),
    (np.eye(3), np.array([[0, 0, 0], [1, 0, 0], [0, np.inf, 0]]), "NaN or inf"),
    (np.outer(np.arange(5.0), [1.0, 2.0, 3.0]), np.eye(5, 3), "collinear"),
    (np.ones((4, 3)), np.eye(4, 3), "collinear or coincident"),
    (np.zeros((4, 2)), np.zeros((4, 2)), r"shape \(n, 3\)"),
])
def test_fit_similarity_degenerate_inputs(src, dst, match):
    with pytest.raises(ShapespaceError, match=match):
        fit_similarity(src, dst)


def test_fit_similarity_bad_weights():
    pts = np.random.default_rng(0).normal(size=(5, 3))
    with pytest.raises(ShapespaceError, match="weights must be finite"):
        fit_similarity(pts, pts, weights=[1, 1, 1, 1, -1])
    with pytest.raises(ShapespaceError, match="weight > 0"):
        fit_similarity(pts, pts, weights=[1, 1, 0, 0, 0])


def test_landmark_align_messages():
    model = np.array([[0, 0, 0], [40, 0, 0], [20, -30, 30], [5, -60, 5], [35, -60, 5]], float)
    truth = Similarity(1.1, axis_angle_matrix([0, 1, 0], 0.3), [1.0, 2.0, 3.0])
    est = landmark_align(model, truth.apply(model))
    assert rotation_angle_deg(est.rotation, truth.rotation) < 1e-8
    assert landmark_align(model, truth.apply(model), scale=False).scale == 1.0
    with pytest.raises(ShapespaceError, match="^got 4 scan landmarks for 5 model landmarks$"):
        landmark_align(model, truth.apply(model)[:4])
    with pytest.raises(ShapespaceError, match="need at least 3 model landmarks, got 2"):
        landmark_align(model[:2], model[:2])
    with pytest.raises(ShapespaceError, match="model landmarks are collinear"):
        landmark_align(np.outer([0.0, 1.0, 2.0], [1.0, 0.0, 0.0]), model[:3])


def test_similarity_algebra_and_dict_round_trip():
    rng = np.random.default_rng(11)
    a, b = random_similarity(rng), random_similarity(rng)
    pts = rng.normal(0, 20, (7, 3))
    np.testing.assert_allclose(a.inverse().apply(a.apply(pts)), pts, atol=1e-9)
    np.testing.assert_allclose(a.compose(b).apply(pts), a.apply(b.apply(pts)), atol=1e-9)
    hom = np.c_[pts, np.ones(7)] @ a.matrix().T
    np.testing.assert_allclose(hom[:, :3], a.apply(pts), atol=1e-9)
    np.testing.assert_allclose(a.apply(pts[0]), a.apply(pts)[0])
    back = Similarity.from_dict(json.loads(json.dumps(a.to_dict())))
    np.testing.assert_allclose(back.matrix(), a.matrix())
    with pytest.raises(ShapespaceError, match="lacks key 'rotation'"):
        Similarity.from_dict({"scale": 1.0, "translation": [0, 0, 0]})
    with pytest.raises(ShapespaceError, match="not a proper rotation"):
        Similarity(1.0, np.diag([1.0, 1.0, -1.0]), np.zeros(3))
    with pytest.raises(ShapespaceError, match="scale"):
        Similarity(0.0, np.eye(3), np.zeros(3))


def test_rotation_angle_deg():
    axis = np.array([1.0, -2.0, 0.5])
    for deg in (1e-6, 0.5, 37.0, 120.0, 179.9):
        r = axis_angle_matrix(axis, np.radians(deg))
        assert rotation_angle_deg(np.eye(3), r) == pytest.approx(deg, rel=1e-6)
        assert rotation_angle_deg(r, r) == pytest.approx(0.0, abs=1e-9)
    assert rotation_angle_deg(np.diag([1.0, -1.0, -1.0])) == pytest.approx(180.0)


# ---------------------------------------------------------------- spin images

def sphere(rng, n, radius=50.0):
    v = rng.standard_normal((n, 3))
    return radius * v / np.linalg.norm(v, axis=1, keepdims=True)


@pytest.mark.parametrize("orient", ["propagate", "centroid"])
def test_estimate_normals_sphere_outward(orient):
    pts = sphere(np.random.default_rng(0), 4000)
    nrm = estimate_normals(pts, k=12, orient=orient)
    cos = np.einsum("ij,ij->i", nrm, pts / 50.0)
    assert cos.min() > 0.95


def test_estimate_normals_propagation_is_rotation_equivariant():
    rng = np.random.default_rng(1)
    pts = bumpy_surface(rng, 4000)
    r = random_rotation(rng, 180)
    n0 = estimate_normals(pts, k=16)
    n1 = estimate_normals(pts @ r.T + [30.0, -10.0, 5.0], k=16)
    assert np.mean(np.einsum("ij,ij->i", n0 @ r.T, n1) > 0.99) > 0.99
    assert np.mean(n0[:, 2] > 0) > 0.99  # the height field's outward side is +z
    n2 = estimate_normals(pts, k=16, orient="viewpoint", viewpoint=[0.0, 0.0, -1000.0])
    assert np.mean(n2[:, 2] < 0) > 0.99
    with pytest.raises(ShapespaceError, match="unknown normal orientation"):
        estimate_normals(pts, orient="up")


def test_voxel_downsample_and_fps():
    rng = np.random.default_rng(2)
    pts = rng.uniform(0, 30, (5000, 3))
    idx = voxel_downsample(pts, 3.0)
    keys = np.floor((pts - pts.min(axis=0)) / 3.0)
    occupied = len(np.unique(keys, axis=0))
    assert len(np.unique(keys[idx], axis=0)) == len(idx) == occupied > 900
    fps = farthest_point_sampling(pts, 50)
    assert len(np.unique(fps)) == 50
    d_fps = cKDTree(pts[fps]).query(pts[fps], k=2)[0][:, 1].min()
    d_rand = cKDTree(pts[:50]).query(pts[:50], k=2)[0][:, 1].min()
    assert d_fps > 2 * d_rand


def test_spin_images_invariant_and_counted():
    rng = np.random.default_rng(3)
    pts = bumpy_surface(rng, 6000)
    nrm = estimate_normals(pts)
    basis = farthest_point_sampling(pts, 40)
    si = spin_images(pts, nrm, basis, support_mm=30.0, bin_mm=5.0, max_angle_deg=None, bilinear=False)
    assert si.shape == (40, 6, 12)
    counts = np.array([len(x) for x in cKDTree(pts).query_ball_point(pts[basis], 30.0)])
    np.testing.assert_allclose(si.sum(axis=(1, 2)), counts)
    t = random_similarity(rng, scale=(1.0, 1.0))
    a = spin_images(pts, nrm, basis, 30.0, 5.0)
    b = spin_images(t.apply(pts), t.apply_vectors(nrm), basis, 30.0, 5.0)
    np.testing.assert_allclose(a, b, atol=1e-6 * a.max())
    a = spin_images(pts, nrm, basis, 30.0, 5.0, bilinear=False)
    b = spin_images(t.apply(pts), t.apply_vectors(nrm), basis, 30.0, 5.0, bilinear=False)
    assert np.mean(a != b) < 1e-3  # only points exactly on a bin edge may move


def test_spin_image_of_a_plane_lies_in_the_middle_rows():
    rng = np.random.default_rng(4)
    pts = np.c_[rng.uniform(-60, 60, (8000, 2)), np.zeros(8000)]
    nrm = np.tile([0.0, 0.0, 1.0], (8000, 1))
    basis = np.flatnonzero(np.linalg.norm(pts[:, :2], axis=1) < 20)[:5]
    si = spin_images(pts, nrm, basis, support_mm=20.0, bin_mm=4.0, bilinear=False)
    assert si.shape == (5, 5, 10)
    assert np.all(si[:, :, 5].sum(axis=1) == si.sum(axis=(1, 2)))  # beta = 0 falls in column 5
    off = support_offset(pts, nrm, [basis[0], np.argmax(pts[:, 0])], 20.0)
    assert off[0] < 0.1 < 0.3 < off[1]


# ---------------------------------------------------------------- RANSAC

def test_ransac_recovers_similarity_from_mostly_wrong_matches():
    rng = np.random.default_rng(5)
    src = bumpy_surface(rng, 400)
    truth = random_similarity(rng, scale=(0.8, 1.2))
    dst = truth.apply(src) + rng.normal(0, 0.5, src.shape)
    wrong = rng.random(len(src)) < 0.8
    dst[wrong] = truth.apply(src[rng.permutation(np.flatnonzero(wrong))])
    hyps, info = ransac_similarity(src, dst, rng, n_trials=20000, top_k=3)
    assert info["plausible"] < info["samples"]
    best = hyps[0].transform
    ang, pos = pose_errors(best, truth, src)
    assert ang < 1.0 and pos < 1.0
    assert hyps[0].n_inliers >= 0.9 * np.count_nonzero(~wrong)
    with pytest.raises(ShapespaceError, match="at least 3 correspondences"):
        ransac_similarity(src[:2], dst[:2], rng)


def test_match_descriptors_finds_identical_rows():
    rng = np.random.default_rng(6)
    scan = rng.random((200, 8, 16))
    model = scan[[3, 50, 199]] + 1e-3 * rng.random((3, 8, 16))
    mi, sj, distinct = match_descriptors(model, scan, k=1)
    assert dict(zip(mi.tolist(), sj.tolist())) == {0: 3, 1: 50, 2: 199}
    assert np.all(distinct > 0.9) and np.all(np.diff(distinct) <= 0)


# ---------------------------------------------------------------- ICP

@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("method", ["plane", "plane-estimated-normals", "point"])
def test_icp_converges_with_30_percent_outliers(seed, method):
    rng = np.random.default_rng(seed)
    src = bumpy_surface(rng, 3000)
    surf = bumpy_surface(rng, 8000) + rng.normal(0, 0.3, (8000, 3))
    lo, hi = surf.min(axis=0) - 20, surf.max(axis=0) + 20
    outliers = rng.uniform(lo, hi, (int(8000 * 0.3 / 0.7), 3))  # 30 % of the target
    truth = random_similarity(rng, scale=(0.9, 1.1))
    target = truth.apply(np.vstack([surf, outliers]))
    init = Similarity(1.0, random_rotation(rng, 8), rng.normal(0, 4, 3)).compose(truth)
    normals = estimate_normals(target) if method == "plane" else None
    est, info = icp(src, target, init, target_normals=normals, method=method[:5], max_iter=300)
    ang, pos = pose_errors(est, truth, src)
    assert info["converged"]
    if method.startswith("plane"):
        assert info["iterations"] < 60
        assert ang < 0.5 and pos < 0.5 and est.scale == pytest.approx(truth.scale, rel=3e-3)
    else:  # point-to-point converges slowly and is biased by the target's sampling
        assert ang < 2.0 and pos < 2.0 and est.scale == pytest.approx(truth.scale, rel=3e-2)
    assert 0.5 < info["inlier_fraction"] <= 1.0


def test_icp_errors():
    pts = bumpy_surface(np.random.default_rng(0), 500)
    far = Similarity(1.0, np.eye(3), [500.0, 0.0, 0.0])
    with pytest.raises(ShapespaceError, match="too far off"):
        icp(pts, pts, far)
    with pytest.raises(ShapespaceError, match="unknown ICP method"):
        icp(pts, pts, method="normal")
    with pytest.raises(ShapespaceError, match="trim"):
        icp(pts, pts, trim=0.0)


# ---------------------------------------------------------------- auto_align, synthetic

@pytest.mark.parametrize("seed", range(3))
def test_auto_align_synthetic_surface(seed):
    rng = np.random.default_rng(seed)
    model = bumpy_surface(rng, 12000)
    scan = cut_away(rng, bumpy_surface(rng, 15000), 0.25)
    scan += rng.normal(0.0, 0.3, scan.shape)
    truth = random_similarity(rng, max_deg=60.0, scale=(0.9, 1.1))
    est, info = auto_align(model, truth.apply(scan), rng=seed)
    ang, pos = pose_errors(est, truth, model)
    assert ang < 2.0 and pos < 2.0
    assert est.scale == pytest.approx(truth.scale, rel=0.01)
    assert info["inlier_fraction"] > 0.5


def test_auto_align_rejects_a_scan_without_the_shape():
    rng = np.random.default_rng(0)
    model = bumpy_surface(rng, 8000)
    blob = rng.uniform(-100, 100, (20000, 3))
    with pytest.raises(ShapespaceError, match="automatic alignment"):
        auto_align(model, blob, rng=0)
    with pytest.raises(ShapespaceError, match="scan points must have shape"):
        auto_align(model, blob[:, :2])


def test_auto_align_settings_and_keyword_overrides_agree():
    rng = np.random.default_rng(4)
    model = bumpy_surface(rng, 8000)
    scan = Similarity(1.05, random_rotation(rng, 30.0), [5.0, -3.0, 2.0]).apply(bumpy_surface(rng, 9000))
    by_kw, info_kw = auto_align(model, scan, rng=1, n_trials=2000, scale_bands=(1.0,))
    by_settings, info_s = auto_align(model, scan, rng=1,
                                     settings=AutoAlignSettings(n_trials=2000, scale_bands=(1.0,)))
    assert by_kw.scale == by_settings.scale and info_kw["energy"] == info_s["energy"]
    np.testing.assert_array_equal(by_kw.rotation, by_settings.rotation)
    with pytest.raises(TypeError):
        auto_align(model, scan, rng=1, no_such_knob=1)
    with pytest.raises(Exception):
        AutoAlignSettings().tau_mm = 5.0  # frozen


# ---------------------------------------------------------------- auto_align, ICT faces

def ict_scan(seed, path):
    """Neutral (n, 3), a random identity (n, 3), its partial noisy scan moved by T, and T."""
    import trimesh

    data = np.load(path)
    neutral = data["neutral"].astype(np.float64)
    modes = data["identity_modes"].reshape(100, -1).astype(np.float64)
    rng = np.random.default_rng(seed)
    face = neutral + (rng.standard_normal(100) @ modes).reshape(-1, 3)
    mesh = trimesh.Trimesh(face, data["faces"], process=False)
    pts = trimesh.sample.sample_surface(mesh, 15000, seed=seed)[0]
    pts = cut_away(rng, pts, 0.25)
    pts = pts + rng.normal(0.0, 0.5, pts.shape)
    transform = random_similarity(rng, max_deg=60.0, scale=(0.9, 1.1))
    return neutral, face, transform.apply(pts), transform


@pytest.mark.data
@pytest.mark.parametrize("seed", range(3))
def test_auto_align_ict_identity_exact_pose(seed, ict_npz):
    """Model = the random identity's own vertices: the applied similarity is the truth."""
    _, face, scan, truth = ict_scan(seed, ict_npz)
    est, _ = auto_align(face, scan, rng=seed)
    ang, pos = pose_errors(est, truth, face)
    assert ang < 2.0 and pos < 2.0
    assert est.scale == pytest.approx(truth.scale, rel=0.01)


@pytest.mark.data
@pytest.mark.parametrize("seed", range(3))
def test_auto_align_ict_neutral_onto_random_identity(seed, ict_npz):
    """Model = ICT neutral, scan = another face: recover the applied similarity.

    The best fit of the mean onto a different face is itself uncertain by a
    few degrees (closest-point vs corresponded Procrustes fits differ by up
    to 6 deg and 4 mm over 15 random identities), so the applied similarity T
    is checked as ``est ≈ T ∘ est0`` with ``est0`` the alignment of the
    untransformed scan, and the pose against the corresponded fit loosely.
    """
    neutral, face, scan, truth = ict_scan(seed, ict_npz)
    est, info = auto_align(neutral, scan, rng=seed)
    est0, _ = auto_align(neutral, truth.inverse().apply(scan), rng=seed + 100)
    ang, pos = pose_errors(est, truth.compose(est0), neutral)
    assert ang < 2.0 and pos < 2.0
    ang_c, pos_c = pose_errors(est, truth.compose(fit_similarity(neutral, face)), neutral)
    assert ang_c < 8.0 and pos_c < 6.0
    assert info["inlier_fraction"] > 0.4


# ---------------------------------------------------------------- auto_align, real scan

@pytest.fixture(scope="module")
def demo_face():
    import trimesh

    folder = shared_data("scans", "meshmonk")
    mesh = trimesh.load(folder / "DemoFace_10K.obj", process=False)
    dense = trimesh.sample.sample_surface(mesh, 40000, seed=0)[0]
    landmarks = np.loadtxt(folder / "DemoFaceLandmarks.csv", delimiter=",")
    return np.vstack([mesh.vertices, dense]), landmarks


@pytest.mark.data
@pytest.mark.parametrize("rot_seed", [None, 1])
def test_auto_align_ict_neutral_onto_demo_face(rot_seed, ict_npz, demo_face):
    """Finds the face on a head-and-shoulders scan with hair, neck and clothes.

    The bound of 10 mm leaves room for the mean face's own misfit (the 5-landmark
    similarity fit itself leaves 1.5-2 mm).
    """
    scan, landmarks = demo_face
    data = np.load(ict_npz)
    neutral = data["neutral"].astype(np.float64)
    model_lm = neutral[data["landmarks_multipie68"][LANDMARKS_5]]
    pose = Similarity.identity()
    if rot_seed is not None:  # any pose of the scan
        pose = random_similarity(np.random.default_rng(rot_seed), scale=(1.0, 1.0))
    t0 = time.perf_counter()
    est, info = auto_align(neutral, pose.apply(scan), rng=0)
    elapsed = time.perf_counter() - t0
    err = np.linalg.norm(pose.inverse().compose(est).apply(model_lm) - landmarks, axis=1)
    assert err.max() < 10.0, err
    assert 1.0 < est.scale < 1.2  # landmark alignment gives 1.10
    print(f"auto_align on DemoFace: {elapsed:.2f} s (timing is reported, not asserted)")
    ref = landmark_align(model_lm, landmarks)
    assert rotation_angle_deg(pose.inverse().compose(est).rotation, ref.rotation) < 5.0
