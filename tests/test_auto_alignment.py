"""Automatic alignment finds the face in any pose, at any scale and unit, and on half faces.

Issue 12, section 2 (and issue 7, bug 7: half faces). Random poses (any
rotation, upside-down and side views among them, translation up to 1 m,
scale 0.5 to 2, coordinates in mm, cm or m with ``units=`` given, since the
core would otherwise infer the unit from the size) of

* DemoFace (a head-and-shoulders mesh with hair and clothes, mm),
* a held-out synthetic face (a noisy point cloud),
* the half-face scan fran_cut.vtk (metres),

each fitted with ``align="auto"``. A posed fit passes when its error,
divided by the pose's scale, is at most 1.5 times the error of the reference
fit of the unposed scan, and when its vertices, mapped back by the inverse
pose, lie where the reference fit's do (so a fit that hugs some other part of
the scan cannot pass by its distances alone). The error is the median
surface distance over the model vertices the scan covers (within tau);
for the synthetic face, the mean vertex error against the true face. The
references: the landmark-aligned fit (DemoFace: its 5 landmarks; synthetic:
its 8 true landmarks); fran has no landmark file, so its reference is the fit
of the unposed scan aligned automatically, checked against an absolute
bound. Tau is scaled with the pose (``tau = 10 mm * scale``) so that every
posed experiment is the unposed one up to a similarity.

The default run uses 20 poses in all (7 DemoFace, 7 synthetic, 6 fran) with
a small global PCA model and 20,000 scan samples (plus the mesh vertices);
``SHAPESPACE_SLOW_TESTS=1`` runs 20 poses per scan (measured: 60 of 60 pass).
"""
import os
import time

import numpy as np
import pytest

import shapespace
from shapespace import synth
from shapespace.align.similarity import Similarity, axis_angle_matrix, random_rotation
from shapespace.data import load_training_set
from shapespace.errors import ShapespaceError
from shapespace.fitting.energy import scan_points_for_fit
from shapespace.io.scans import UNIT_SCALES, Scan

from conftest import shared_data

SLOW = os.environ.get("SHAPESPACE_SLOW_TESTS") == "1"
N_POSES = {"demoface": 20, "synthetic": 20, "fran": 20} if SLOW else {"demoface": 7, "synthetic": 7, "fran": 6}
FIT = dict(n_scan_samples=20000)
LANDMARKS_5 = ["right_eye_inner", "left_eye_inner", "nose_tip", "mouth_right", "mouth_left"]
RESULTS = []   # (scan, pose index, ok, seconds of the alignment) for the summary


def random_pose(rng, index):
    """A similarity (scale 0.5 to 2, any rotation, translation up to 1 m) and the unit of its scan.

    Poses 0 and 1 of every scan are upside-down and seen from the side; the rest are uniform.
    """
    if index == 0:
        rot = axis_angle_matrix(np.array([0.0, 0.0, 1.0]), np.pi)        # upside-down
    elif index == 1:
        rot = axis_angle_matrix(np.array([0.0, 1.0, 0.0]), np.pi / 2)    # seen from the side
    else:
        rot = random_rotation(rng)
    scale = float(np.exp(rng.uniform(np.log(0.5), np.log(2.0))))
    return Similarity(scale, rot, rng.uniform(-1000.0, 1000.0, 3)), ("mm", "cm", "m")[index % 3]


def posed(scan, pose, unit):
    """The scan moved by ``pose`` (in mm) and labelled in ``unit`` (a Scan keeps mm internally)."""
    return Scan(pose.apply(scan.points), scan.faces, unit, UNIT_SCALES[unit], f"<posed {unit}>", False)


def covered_error(result):
    return result.distance_stats(covered=True)["median"]


@pytest.fixture(scope="module")
def ict_model():
    return shapespace.PCAModel(20).fit(load_training_set(
        shared_data("ict-facekit", "ict_narrow_face_mm.npz"), samples=50, seed=0))


@pytest.fixture(scope="module")
def demoface(ict_model):
    folder = shared_data("scans", "meshmonk")
    scan = shapespace.read_scan(folder / "DemoFace_10K.obj")
    from shapespace.io.landmarks import read_landmarks
    _, lm = read_landmarks(folder / "DemoFaceLandmarks.csv")
    ref = shapespace.fit(ict_model, scan, landmarks=lm, model_landmarks=LANDMARKS_5, **FIT)
    return scan, lm, ref


@pytest.fixture(scope="module")
def fran(ict_model):
    scan = shapespace.read_scan(shared_data("scans", "fran", "fran_cut.vtk"))
    ref = shapespace.fit(ict_model, scan, align="auto", **FIT)
    return scan, ref


@pytest.fixture(scope="module")
def synthetic():
    model = shapespace.PCAModel(20).fit(load_training_set("synthetic:30", seed=0))
    truth, faces = synth.face(synth.random_identity(np.random.default_rng(1234), scale=0.7))
    pts, _ = scan_points_for_fit(Scan(truth, faces, "mm", 1.0, "<synthetic>", False), 10000, rng=0)
    cloud = pts + np.random.default_rng(0).normal(scale=0.2, size=pts.shape)
    lm = {n: truth[i] for n, i in synth.landmark_indices().items() if n in model.landmarks_}
    ref = shapespace.fit(model, cloud, landmarks=lm, units="mm")
    return model, truth, cloud, ref


def _check_posed(name, index, result, pose, unit, ref, ref_err, err, align_s, max_shift_mm=5.0):
    back = pose.inverse().apply(result.vertices * UNIT_SCALES[unit])
    cov = ref.distances <= ref.coverage_tau_mm
    shift = float(np.median(np.linalg.norm(back - ref.vertices * ref.scale_to_mm, axis=1)[cov]))
    ok = err <= 1.5 * ref_err and shift < max_shift_mm
    RESULTS.append((name, index, ok, align_s))
    print(f"{name} pose {index}: scale {pose.scale:.2f} {unit}, error {err:.3f} mm (reference {ref_err:.3f}), "
          f"back-mapped shift {shift:.2f} mm, alignment {align_s:.2f} s")
    assert result.units == unit
    assert err <= 1.5 * ref_err, (err, ref_err)
    assert shift < max_shift_mm, shift


@pytest.mark.data
@pytest.mark.parametrize("index", range(N_POSES["demoface"]))
def test_demoface_any_pose(index, ict_model, demoface):
    scan, _, ref = demoface
    pose, unit = random_pose(np.random.default_rng(100 + index), index)
    res = shapespace.fit(ict_model, posed(scan, pose, unit), align="auto", tau=10.0 * pose.scale,
                         seed=index, **FIT)
    _check_posed("DemoFace", index, res, pose, unit, ref, covered_error(ref), covered_error(res) / pose.scale,
                 res.timings["align"])


@pytest.mark.parametrize("index", range(N_POSES["synthetic"]))
def test_synthetic_face_any_pose(index, synthetic):
    model, truth, cloud, ref = synthetic
    ref_err = float(np.linalg.norm(ref.vertices - truth, axis=1).mean())
    pose, unit = random_pose(np.random.default_rng(200 + index), index)
    points = pose.apply(cloud) / UNIT_SCALES[unit]           # in the scan's unit, given explicitly
    res = shapespace.fit(model, points, align="auto", units=unit, tau=10.0 * pose.scale, seed=index)
    err = float(np.linalg.norm(pose.inverse().apply(res.vertices * UNIT_SCALES[unit]) - truth, axis=1).mean())
    _check_posed("synthetic", index, res, pose, unit, ref, ref_err, err, res.timings["align"])


@pytest.mark.data
@pytest.mark.parametrize("index", range(N_POSES["fran"]))
def test_half_face_any_pose(index, ict_model, fran):
    scan, ref = fran
    ref_err = covered_error(ref)
    # the reference (auto-aligned, unposed) must itself be a good fit of the half face
    # (measured: coverage 0.90, covered median 1.72 mm; the scan has 2,205 vertices about 3 mm apart)
    assert ref.coverage() > 0.5 and ref_err < 2.5, (ref.coverage(), ref_err)
    pose, unit = random_pose(np.random.default_rng(300 + index), index)
    res = shapespace.fit(ict_model, posed(scan, pose, unit), align="auto", tau=10.0 * pose.scale,
                         seed=index, **FIT)
    _check_posed("fran", index, res, pose, unit, ref, ref_err, covered_error(res) / pose.scale,
                 res.timings["align"])


@pytest.mark.data
@pytest.mark.parametrize("cut_mm", [10.0])
def test_demoface_cut_at_the_nose_aligns(cut_mm, ict_model, demoface):
    """Issue 7, bug 7: DemoFace's surface samples with x > nose + 10 mm (a third of the face)."""
    scan, lm, _ = demoface
    pts, _ = scan_points_for_fit(scan, 20000, rng=0)
    half = pts[pts[:, 0] > lm[2, 0] + cut_mm]
    ref = shapespace.fit(ict_model, half, landmarks=lm, model_landmarks=LANDMARKS_5, units="mm")
    pose, unit = random_pose(np.random.default_rng(400), 2)
    for p, u in ((Similarity.identity(), "mm"), (pose, unit)):
        res = shapespace.fit(ict_model, p.apply(half) / UNIT_SCALES[u], align="auto", units=u,
                             tau=10.0 * p.scale)
        # the covered third of the face leaves the fit some freedom (measured shifts 2.8-3.9 mm
        # against the landmark-aligned fit of the same cut); a wrong pose shifts by 100+ mm
        _check_posed(f"DemoFace x > nose + {cut_mm:g}", 0, res, p, u, ref, covered_error(ref),
                     covered_error(res) / p.scale, res.timings["align"], max_shift_mm=8.0)


def test_no_face_still_fails_with_the_one_message(synthetic):
    model = synthetic[0]
    noise = np.random.default_rng(0).normal(size=(5000, 3)) * 60.0
    with pytest.raises(ShapespaceError) as exc:
        shapespace.fit(model, noise, align="auto", units="mm")
    msg = str(exc.value)
    assert msg.startswith("automatic alignment found no consistent pose (") and "landmarks" in msg
    assert "\n" not in msg


def test_alignment_time_of_a_10k_point_scan(synthetic):
    """Reported, not asserted (machines differ by 4x): auto_align of a 10,000-point cloud."""
    from shapespace.align.auto import auto_align
    from shapespace.fitting.fitters import fit_vertices
    model, _, cloud, _ = synthetic
    pts = cloud[np.random.default_rng(0).choice(len(cloud), 10000, replace=False)]
    auto_align(fit_vertices(model), pts, rng=0)            # the model side is cached from here on
    times = []
    for seed in range(3):
        t0 = time.perf_counter()
        auto_align(fit_vertices(model), pts, rng=seed)
        times.append(time.perf_counter() - t0)
    print(f"auto_align, 10,000 points: median {np.median(times):.2f} s of {np.round(times, 2)}")
    if RESULTS:
        ok = sum(r[2] for r in RESULTS)
        print(f"random poses aligned so far: {ok}/{len(RESULTS)}, alignment median "
              f"{np.median([r[3] for r in RESULTS]):.2f} s")
