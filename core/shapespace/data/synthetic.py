"""Training sets of synthetic faces (:mod:`shapespace.synth`): the ``synthetic:N`` source."""
from __future__ import annotations

import numpy as np

from ..errors import ShapespaceError
from ..synth.generator import face, landmark_indices, random_identity, seeded_rng, template
from .training import TrainingSet


def training_set(n: int, seed: int = 0) -> TrainingSet:
    """A registered training set of ``n`` synthetic identities.

    Identities are drawn sequentially from ``np.random.default_rng(seed)``
    with :func:`shapespace.synth.random_identity`; faces stay in the
    canonical pose.

    Parameters
    ----------
    n : int
        Number of faces (>= 2).
    seed : int

    Returns
    -------
    shapespace.data.training.TrainingSet
        ``shapes`` (n, V, 3) mm, the template ``faces``, ``landmarks``,
        names ``synth{seed}_{i:03d}``, source ``synthetic:{n}``.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
        raise ShapespaceError(f"synthetic training set: n must be an integer >= 2, got {n!r}")
    rng = seeded_rng(seed, "synthetic training set")
    shapes = np.stack([face(random_identity(rng))[0] for _ in range(int(n))])
    return TrainingSet(shapes=shapes, faces=template()[1],
                       landmarks=landmark_indices(), units="mm",
                       names=[f"synth{seed}_{i:03d}" for i in range(int(n))],
                       source=f"synthetic:{int(n)}")
