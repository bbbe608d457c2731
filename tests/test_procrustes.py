import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from shapespace.align.procrustes import generalized_procrustes
from shapespace.errors import ShapespaceError


def _shapes(seed=0, t=12, n=80):
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(n, 3)) * [40, 60, 20]
    return np.stack([base + rng.normal(size=base.shape) for _ in range(t)])


def _random_similarities(shapes, seed):
    rng = np.random.default_rng(seed)
    t = len(shapes)
    rot = Rotation.random(t, random_state=seed).as_matrix()
    s = rng.uniform(0.5, 2.0, t)
    tr = rng.normal(size=(t, 3)) * 100
    return np.einsum("tij,tnj->tni", rot, shapes) * s[:, None, None] + tr[:, None]


def _match_frames(a, b):
    """Align flattened shape set b onto a by one global similarity; return max residual."""
    from shapespace.align.procrustes import batch_rotations
    fa, fb = a.reshape(-1, 3), b.reshape(-1, 3)
    fa, fb = fa - fa.mean(0), fb - fb.mean(0)
    rot = batch_rotations(fb[None], fa)[0]
    fb = fb @ rot.T
    s = (fb * fa).sum() / (fb ** 2).sum()
    return np.abs(s * fb - fa).max()


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_gpa_invariant_to_random_similarities(seed):
    shapes = _shapes(seed)
    ref = generalized_procrustes(shapes)
    moved = generalized_procrustes(_random_similarities(shapes, seed + 10))
    assert ref.converged and moved.converged
    # the aligned sets agree up to one global similarity
    assert _match_frames(ref.aligned, moved.aligned) < 1e-8


def test_gpa_transforms_reproduce_aligned_shapes():
    shapes = _random_similarities(_shapes(4), 5)
    res = generalized_procrustes(shapes)
    again = np.einsum("tij,tnj->tni", res.rotations, shapes) * res.scales[:, None, None] \
        + res.translations[:, None]
    np.testing.assert_allclose(again, res.aligned, atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(res.rotations), 1.0, atol=1e-12)


def test_gpa_without_scale_keeps_sizes():
    shapes = _random_similarities(_shapes(6), 7)
    res = generalized_procrustes(shapes, scale=False)
    np.testing.assert_array_equal(res.scales, 1.0)
    size_in = np.sqrt(((shapes - shapes.mean(1, keepdims=True)) ** 2).sum((1, 2)))
    size_out = np.sqrt(((res.aligned - res.aligned.mean(1, keepdims=True)) ** 2).sum((1, 2)))
    np.testing.assert_allclose(size_in, size_out, rtol=1e-12)


def test_gpa_bad_input():
    with pytest.raises(ShapespaceError, match="shape"):
        generalized_procrustes(np.zeros((3, 5)))
    bad = _shapes()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ShapespaceError, match="NaN"):
        generalized_procrustes(bad)
