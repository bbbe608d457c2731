"""Tests of the procedural synthetic face generator (no data needed)."""

import numpy as np
import pytest

from shapespace import synth
from shapespace.data import synthetic
from shapespace.errors import ShapespaceError


def _boundary_edges(faces):
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1)
    uniq, count = np.unique(edges, axis=0, return_counts=True)
    return uniq[count == 1], count


def _count_loops(edges):
    """Connected components of the boundary-edge graph."""
    parent = {}

    def find(a):
        while parent.setdefault(a, a) != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b in edges:
        parent[find(a)] = find(b)
    return len({find(a) for a in parent})


def test_template_is_cached_and_copied():
    uv, faces = synth.template()
    uv2, faces2 = synth.template()
    assert uv.shape[1] == 2 and faces.shape[1] == 3 and faces.dtype == np.int64
    assert 4000 <= len(uv) <= 8000
    np.testing.assert_array_equal(faces, faces2)
    uv[0] = 99.0                      # a copy: the cache is untouched
    assert synth.template()[0][0, 0] != 99.0
    assert np.all(np.hypot(uv2[:, 0], uv2[:, 1]) <= 1.0 + 1e-12)


def test_determinism():
    a = synthetic.training_set(4, seed=3)
    b = synthetic.training_set(4, seed=3)
    c = synthetic.training_set(4, seed=4)
    np.testing.assert_array_equal(a.shapes, b.shapes)
    assert not np.allclose(a.shapes, c.shapes)
    assert not np.allclose(a.shapes[0], a.shapes[1])
    ia = synth.random_identity(np.random.default_rng(7))
    ib = synth.random_identity(np.random.default_rng(7))
    assert ia == ib
    np.testing.assert_array_equal(synth.face(ia)[0], synth.face(ib)[0])


def test_training_set_fields():
    ts = synthetic.training_set(5, seed=2)
    v, f = synth.face()
    assert ts.shapes.shape == (5,) + v.shape
    np.testing.assert_array_equal(ts.faces, f)
    assert ts.landmarks == synth.landmark_indices()
    assert ts.units == "mm" and ts.source == "synthetic:5"
    assert ts.names == [f"synth2_{i:03d}" for i in range(5)]


def test_correspondence():
    rng = np.random.default_rng(0)
    v0, f0 = synth.face()
    for _ in range(3):
        v, f = synth.face(synth.random_identity(rng, scale=2.0))
        assert v.shape == v0.shape and v.dtype == np.float64
        np.testing.assert_array_equal(f, f0)
        assert np.all(np.isfinite(v))


def test_disc_topology_and_orientation():
    v, f = synth.face()
    boundary, count = _boundary_edges(f)
    assert count.max() == 2                               # manifold edges
    assert _count_loops(boundary) == 1
    n_edges = len(count)
    assert len(v) - n_edges + len(f) == 1                 # Euler characteristic
    assert len(np.unique(f)) == len(v)                    # no unused vertex
    # consistent orientation: every interior edge is used once in each direction
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    assert len(np.unique(directed, axis=0)) == len(directed)
    tri = v[f]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    mean = normals.sum(0) / np.linalg.norm(normals, axis=1).sum()
    assert mean[2] > 0.5
    # no slivers
    e = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2)
    area = 0.5 * np.linalg.norm(normals, axis=1)
    quality = 4.0 * np.sqrt(3.0) * area / (e ** 2).sum(1)
    assert quality.min() > 0.3


def test_plausible_size():
    rng = np.random.default_rng(1)
    for identity in [None] + [synth.random_identity(rng) for _ in range(5)]:
        v, _ = synth.face(identity)
        width, height, depth = np.ptp(v, axis=0)
        assert 120 <= width <= 170
        assert 160 <= height <= 230
        assert 60 <= depth <= 130
    v, _ = synth.face()
    assert abs(v.mean(0)).max() < 10.0                   # origin near the face centre
    tip = v[synth.landmark_indices()["nose_tip"]]
    assert tip[2] > 20 and abs(tip[0]) < 1e-9 and abs(tip[1]) < 5


def test_parameters_and_limits():
    assert set(synth.PARAMETERS) >= {
        "face_width", "face_height", "forehead_height", "forehead_slope", "brow_ridge",
        "eye_depth", "eye_spacing", "nose_length", "nose_width", "nose_projection",
        "cheekbones", "lip_fullness", "mouth_width", "chin_prominence", "jaw_width"}
    for name, (default, std) in synth.PARAMETERS.items():
        assert std > 0
    ident = synth.random_identity(np.random.default_rng(0), scale=0.0)
    assert ident == {k: v[0] for k, v in synth.PARAMETERS.items()}
    np.testing.assert_array_equal(synth.face(ident)[0], synth.face()[0])
    # partial identity: missing names take their defaults
    wide = synth.face({"face_width": 150.0})[0]
    assert np.ptp(wide[:, 0]) > np.ptp(synth.face()[0][:, 0]) + 5
    with pytest.raises(ShapespaceError, match="unknown identity parameter"):
        synth.face({"nose_lenght": 50.0})
    with pytest.raises(ShapespaceError, match="outside"):
        synth.face({"nose_length": 500.0})
    with pytest.raises(ShapespaceError):
        synth.face({"nose_length": "long"})
    with pytest.raises(ShapespaceError):
        synth.random_identity(np.random.default_rng(0), scale=-1.0)
    with pytest.raises(ShapespaceError):
        synth.random_identity(0)
    with pytest.raises(ShapespaceError):
        synthetic.training_set(1)
    with pytest.raises(ShapespaceError, match="bad seed"):
        synthetic.training_set(3, seed=-1)


def test_extreme_identities_stay_valid():
    """Every parameter at its limits keeps a front-facing, fold-free mesh."""
    f = synth.template()[1]
    for name in synth.PARAMETERS:
        for end in synth.generator._limits(name):
            v, _ = synth.face({name: end})
            tri = v[f]
            n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            n /= np.linalg.norm(n, axis=1, keepdims=True)
            assert np.all(np.isfinite(v)), name
            # neighbouring triangles never flip against each other
            assert np.mean(n[:, 2] < -0.3) < 0.01, name


def test_variation_is_nonlinear():
    # the face of the mean parameters is not the mean of the faces
    rng = np.random.default_rng(5)
    for _ in range(3):
        a, b = synth.random_identity(rng), synth.random_identity(rng)
        mid = {k: 0.5 * (a[k] + b[k]) for k in a}
        gap = synth.face(mid)[0] - 0.5 * (synth.face(a)[0] + synth.face(b)[0])
        assert np.linalg.norm(gap, axis=1).max() > 0.1
    # vertices are not an affine function of the parameters
    rng = np.random.default_rng(0)
    ids = [synth.random_identity(rng) for _ in range(120)]
    params = np.array([[d[k] for k in synth.PARAMETERS] for d in ids])
    shapes = np.stack([synth.face(d)[0].ravel() for d in ids])
    design = np.column_stack([np.ones(len(ids)), params])
    coef, *_ = np.linalg.lstsq(design, shapes, rcond=None)
    residual = (shapes - design @ coef).reshape(len(ids), -1, 3)
    assert np.sqrt((residual ** 2).sum(2).mean()) > 0.15
    # and PCA on T=60 faces needs more components than there are parameters
    x = shapes[:60] - shapes[:60].mean(0)
    energy = np.linalg.svd(x, compute_uv=False) ** 2
    needed = np.searchsorted(np.cumsum(energy) / energy.sum(), 0.9999) + 1
    assert needed > len(synth.PARAMETERS)


def test_landmarks_where_expected():
    lm = synth.landmark_indices()
    assert tuple(lm) == synth.LANDMARK_NAMES
    assert synth.LANDMARK_NAMES[:8] == (
        "right_eye_outer", "right_eye_inner", "left_eye_inner", "left_eye_outer",
        "nose_tip", "mouth_right", "mouth_left", "chin")
    uv, _ = synth.template()
    rng = np.random.default_rng(2)
    for identity in [None] + [synth.random_identity(rng) for _ in range(4)]:
        v, _ = synth.face(identity)
        p = {k: v[i] for k, i in lm.items()}
        x = [p[k][0] for k in ("right_eye_outer", "right_eye_inner",
                               "left_eye_inner", "left_eye_outer")]
        assert x[0] < x[1] < 0 < x[2] < x[3]
        assert 25 < x[2] - x[1] < 45                      # inner canthal distance
        central = np.flatnonzero(np.hypot(uv[:, 0], uv[:, 1]) < 0.35)
        assert p["nose_tip"][2] >= v[central, 2].max() - 0.5
        for side in ("mouth_right", "mouth_left"):
            assert p[side][1] < p["subnasale"][1] < p["nose_tip"][1]
            assert p["chin"][1] < p[side][1]
        assert p["mouth_right"][0] < 0 < p["mouth_left"][0]
        assert p["chin"][1] < min(q[1] for k, q in p.items() if k != "chin")
        assert p["nose_bridge"][1] > p["nose_tip"][1] + 20
        for name in ("nose_tip", "chin", "nose_bridge", "subnasale"):
            assert abs(p[name][0]) < 1e-6


# ---------------------------------------------------------------------------
# scans
# ---------------------------------------------------------------------------
def test_scan_basic_and_pose():
    s = synth.scan(seed=1, n_points=5000, noise_mm=0.0)
    v, f = synth.face()
    assert s["points"].shape == (5000, 3)
    assert np.all(s["labels"] == 0)
    np.testing.assert_array_equal(s["vertices"], v)
    np.testing.assert_array_equal(s["faces"], f)
    assert set(s["landmarks"]) == set(synth.LANDMARK_NAMES)
    # points lie on the surface: every point is near some vertex
    from scipy.spatial import cKDTree
    d, _ = cKDTree(v).query(s["points"])
    assert d.max() < 4.0
    noisy = synth.scan(seed=1, n_points=5000, noise_mm=0.5)
    assert np.std(noisy["points"] - s["points"]) == pytest.approx(0.5, rel=0.1)
    again = synth.scan(seed=1, n_points=5000, noise_mm=0.5)
    np.testing.assert_array_equal(noisy["points"], again["points"])
    # pose maps everything
    a = np.radians(20.0)
    rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t = np.array([5.0, -3.0, 100.0])
    posed = synth.scan(seed=1, n_points=5000, noise_mm=0.0, pose=(1.1, rot, t))
    np.testing.assert_allclose(posed["points"], 1.1 * s["points"] @ rot.T + t, atol=1e-9)
    np.testing.assert_allclose(posed["vertices"], 1.1 * v @ rot.T + t, atol=1e-9)
    np.testing.assert_allclose(posed["landmarks"]["nose_tip"],
                               1.1 * rot @ s["landmarks"]["nose_tip"] + t, atol=1e-9)
    with pytest.raises(ShapespaceError):
        synth.scan(pose=(1.0, np.eye(2), t))
    with pytest.raises(ShapespaceError):
        synth.scan(occlusion="beard")


def _face_points(s):
    return s["points"][s["labels"] == 0]


def test_scan_occlusions():
    clean = synth.scan(seed=2, n_points=8000, noise_mm=0.0)
    lm = clean["landmarks"]
    eye_c = 0.5 * (lm["right_eye_outer"] + lm["right_eye_inner"])
    mouth_c = 0.5 * (lm["mouth_right"] + lm["mouth_left"])

    def near(points, centre, r):
        return np.linalg.norm(points[:, :2] - centre[:2], axis=1) < r

    assert near(clean["points"], eye_c, 20).sum() > 100
    eye = synth.scan(seed=2, n_points=8000, noise_mm=0.0, occlusion="eye")
    assert near(eye["points"], eye_c, 20).sum() == 0
    assert near(eye["points"], eye_c * [-1, 1, 1], 20).sum() > 100   # left eye kept
    mouth = synth.scan(seed=2, n_points=8000, noise_mm=0.0, occlusion="mouth")
    assert near(mouth["points"], mouth_c, 18).sum() == 0
    assert len(mouth["points"]) < len(clean["points"])

    glasses = synth.scan(seed=2, n_points=8000, noise_mm=0.0, occlusion="glasses")
    pts = _face_points(glasses)
    assert near(pts, eye_c, 10).sum() == 0
    frame = glasses["points"][glasses["labels"] == 1]
    assert len(frame) > 100
    assert frame[:, 2].min() > eye_c[2] + 5                 # in front of the eyes

    hair = synth.scan(seed=2, n_points=8000, noise_mm=0.0, occlusion="hair")
    pts = _face_points(hair)
    top = clean["vertices"][:, 1].max()
    assert pts[:, 1].max() < top - 20
    blob = hair["points"][hair["labels"] == 1]
    assert len(blob) > 100 and blob[:, 1].mean() > lm["left_eye_outer"][1] + 20


def test_scan_outliers():
    base = synth.scan(seed=3, n_points=4000, noise_mm=0.2)
    s = synth.scan(seed=3, n_points=4000, noise_mm=0.2, outliers=0.1)
    assert len(s["points"]) == len(base["points"]) + 400
    assert (s["labels"] == 2).sum() == 400
    out = s["points"][s["labels"] == 2]
    lo, hi = s["vertices"].min(0) - 20.0, s["vertices"].max(0) + 20.0
    assert np.all((out >= lo) & (out <= hi))
    with pytest.raises(ShapespaceError):
        synth.scan(outliers=-0.1)


def test_render_png(tmp_path):
    pytest.importorskip("matplotlib")
    v, f = synth.face()
    path = tmp_path / "face.png"
    out = synth.render_png(v, f, path)
    assert out == str(path)
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    assert [p.name for p in tmp_path.iterdir()] == ["face.png"]    # no temp left
    synth.render_png(v, f, tmp_path / "err.png", views=("front",), values=v[:, 2],
                     title="depth")
    with pytest.raises(ShapespaceError, match="does not exist"):
        synth.render_png(v, f, tmp_path / "nope" / "x.png")
    with pytest.raises(ShapespaceError, match="unknown view"):
        synth.render_png(v, f, tmp_path / "x.png", views=("top",))


def test_colour_bar_label_is_not_cut_off(tmp_path):
    """The demo's and the report's pictures: the colour bar's label is drawn, and whole.

    Drawn: the picture differs from the same one without a label (a label
    entirely below the figure would not). Whole: nothing touches the bottom rows.
    """
    mi = pytest.importorskip("matplotlib.image")
    v, f = synth.face()
    values = np.abs(v[:, 0]) / 20
    for label in ("distance to the scan, mm (0 to 5, as the PLY colours)", " "):     # the demo's, and none
        tag = "blank" if label == " " else "label"
        synth.render_png(v, f, tmp_path / f"one_{tag}.png", values=values, value_range=(0.0, 5.0),
                         value_label=label, title="pca fit, distance to scan")
        synth.render_grid_png([{"vertices": v, "faces": f, "values": values, "title": "a"}] * 2,
                              tmp_path / f"grid_{tag}.png", value_label=label)
    for name in ("one", "grid"):
        rgb = mi.imread(tmp_path / f"{name}_label.png")[..., :3]
        blank = mi.imread(tmp_path / f"{name}_blank.png")[..., :3]
        assert rgb[-3:].min() == 1.0, f"{name}: something is drawn on its bottom rows (cut off)"
        assert np.abs(rgb - blank).max() > 0.5, f"{name}: the label is not in the picture"
