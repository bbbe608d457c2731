"""Closed lips (issue 29, item 4; issue 30): a scan with closed lips gives a head with closed lips.

ICT's lips curl inwards from where they meet to the template's mouth opening. A scanner does not
see that inner surface, and its mesh bridges the closed lips; the detail stage, pulling every
vertex along its normal towards the nearest compatible scan plane, used to pull the inner lips
onto the outer lips' surface and push the lips apart (DemoFace, the local model: 3.4 mm).
The inner lips now keep the model fit's shape for every model that carries the ICT head,
whether the expression is fitted or not.

The models are the store's recipes (``shapespace models build``: 100 ICT identities of seed 0,
global 30 components, local 6 levels), trained here from the shared data; the synthesised faces
are ICT identities after those 100 (held out), whose neutral lips are closed.
"""
import numpy as np
import pytest

from conftest import shared_data

import shapespace
from shapespace.evaluate.expressions import ALIGN_LANDMARKS, _landmark_vertices, lip_gap
from shapespace.evaluate.head_completion import held_out_identities, synthetic_scan, true_head

pytestmark = pytest.mark.data

#: the store's recipe: its training rows and seed (held-out identities are the rows after them)
SAMPLES, SEED = 100, 0
#: the synthesised scans' grid spacing (mm) and noise (mm, per coordinate)
PITCH_MM, NOISE_MM = 2.0, 0.3
#: closed lips: ICT's own neutral lips are 0.81 mm apart by :func:`lip_gap`, the two held-out truths
#: here 1.27 and 0.64 mm
CLOSED_MM = 1.3
#: the bar per model kind, mm: measured global 1.02 and 0.37 (its model fit's own gaps: 1.02 and
#: 0.31 without the detail stage), local 0.12 and 0.19; before (the detail stage pulling the inner
#: lips) 2.42 and 1.12, and 1.24 and 1.13
GAP_MM = {"pca": 1.2, "wavelet": 0.6}
ALIGN = list(ALIGN_LANDMARKS)


@pytest.fixture(scope="module")
def models():
    """The store's two ICT models with the head, trained from ``ict_head_mm.npz``."""
    ts = shapespace.load_training_set(shared_data("ict-facekit", "ict_head_mm.npz"), samples=SAMPLES, seed=SEED)
    return {"pca": shapespace.PCAModel(n_components=30).fit(ts),
            "wavelet": shapespace.WaveletModel(base=(5, 7), levels=6).fit(ts)}


def range_scan(surface, pitch=PITCH_MM, jump=3.0):
    """A frontal range scan of surface points (k, 3), +z to the scanner, as a grid mesh.

    One vertex per ``pitch`` mm grid cell (the cell's frontmost point) and two triangles per
    square of four cells whose depths differ by less than ``jump`` mm: as a structured-light
    scanner's mesh, it bridges closed lips and does not see behind them.

    Returns
    -------
    points : ndarray (m, 3), faces : ndarray (F, 3)
    """
    ij = np.floor(surface[:, :2] / pitch).astype(np.int64)
    ij -= ij.min(axis=0)
    nx, ny = ij.max(axis=0) + 1
    key = ij[:, 0] * ny + ij[:, 1]
    order = np.lexsort((-surface[:, 2], key))
    first = np.ones(len(order), bool)
    first[1:] = key[order][1:] != key[order][:-1]
    front = order[first]
    grid = np.full(nx * ny, -1)
    grid[key[front]] = np.arange(len(front))
    points, g = surface[front], grid.reshape(nx, ny)
    a, b, c, d = g[:-1, :-1].ravel(), g[1:, :-1].ravel(), g[:-1, 1:].ravel(), g[1:, 1:].ravel()
    faces = np.concatenate([np.stack(t, axis=1) for t in ((a, b, d), (a, d, c))])
    faces = faces[(faces >= 0).all(axis=1)]
    z = points[faces, 2]
    faces = faces[z.max(axis=1) - z.min(axis=1) < jump]
    used = np.unique(faces)
    remap = np.full(len(points), -1)
    remap[used] = np.arange(len(used))
    return points[used], remap[faces]


def closed_lips_scan(asset, k):
    """Held-out identity ``k``'s true head (N, 3) and its range scan (a Scan, mm, 0.3 mm noise)."""
    from shapespace.io.scans import Scan
    truth = true_head(asset, held_out_identities(asset, k + 1, SAMPLES, SEED)[k])
    surface = synthetic_scan(asset, truth, "head", n_points=400000, noise=0.0, rng=k)
    points, faces = range_scan(surface)
    points = points + np.random.default_rng(1000 + k).normal(0.0, NOISE_MM, points.shape)
    return truth, Scan(points, faces, "mm", 1.0, f"held-out identity {k}", False)


def _landmarks(model, truth):
    return truth[_landmark_vertices(model, model.head_)]


@pytest.mark.parametrize("kind", ["pca", "wavelet"])
def test_a_synthesised_closed_lips_scan_gives_a_head_with_closed_lips(models, kind):
    model = models[kind]
    asset = model.head_
    assert lip_gap(asset, asset.neutral) < 1.0                    # ICT's neutral lips are closed
    kw = {"max_level": 4} if kind == "wavelet" else {}
    for k in (0, 1):
        truth, scan = closed_lips_scan(asset, k)
        assert lip_gap(asset, truth) < CLOSED_MM
        fit = shapespace.fit(model, scan, landmarks=_landmarks(model, truth), model_landmarks=ALIGN, units="mm",
                             head=True, expression="none", **kw)
        gap = lip_gap(asset, fit.head.vertices)
        assert gap < GAP_MM[kind], (kind, k, gap)


def test_the_hidden_inner_lips_are_not_pulled_whatever_the_expression(models):
    """The detail stage's weights: 0 on ICT's inner lips, 1 elsewhere, with or without the expression."""
    from shapespace.fitting.fitters import fitter_for
    from shapespace.fitting.fitters.base import inner_lip_vertices
    for model in models.values():
        fitter = fitter_for(model)
        template = getattr(model, "template_mean_", model.mean_)
        inner = inner_lip_vertices(template, getattr(model, "template_faces_", model.faces_))
        assert 100 < len(inner) < 0.2 * len(template)
        # the inner lips lie behind the lips' front, within the mouth's width
        assert np.ptp(template[inner, 0]) < 60 and template[inner, 2].max() < template[:, 2].max() - 10
        for option in ("none", "fit"):
            fitter.use_expression(option)
            w = fitter.template_detail_weights()
            assert w.shape == (len(template),) and set(np.unique(w)) == {0.0, 1.0}
            assert np.array_equal(np.flatnonzero(w == 0), np.sort(inner))
    bare = shapespace.PCAModel(n_components=3).fit(shapespace.load_training_set(
        shared_data("ict-facekit", "ict_head_mm.npz"), samples=8, seed=0))
    bare.head_ = None
    assert fitter_for(bare).template_detail_weights() is None     # no ICT head: no lips to know of


@pytest.mark.parametrize("kind", ["pca", "wavelet"])
def test_demoface_closed_lips_stay_closed(models, kind):
    """DemoFace's lips are closed: the detail stage parts them no more than the model fit has them."""
    model = models[kind]
    asset = model.head_
    scan = shared_data("scans", "meshmonk", "DemoFace_10K.obj")
    kw = dict(landmarks=shared_data("scans", "meshmonk", "DemoFaceLandmarks.csv"), head=True,
              model_landmarks=["right_eye_inner", "left_eye_inner", "nose_tip", "mouth_right", "mouth_left"],
              **({"max_level": 4} if kind == "wavelet" else {}))
    gap = {d: lip_gap(asset, shapespace.fit(model, scan, expression="none", detail=d, **kw).head.vertices)
           for d in (True, False)}
    assert gap[True] < {"pca": 1.6, "wavelet": 1.1}[kind], gap      # before: 1.87 and 3.50 mm
    assert gap[True] <= gap[False] + 0.1, gap
