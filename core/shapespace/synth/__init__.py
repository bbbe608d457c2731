"""Synthetic faces and scans, needing no data: the default training source of the demo and the tests.

* :mod:`~shapespace.synth.generator`: the face generator (a fixed template
  mapped onto a face of named identity parameters, landmarks on it);
* :mod:`~shapespace.synth.scans`: simulated scans of those faces (noise,
  occluders, outliers, a pose).

Training sets of synthetic faces are :func:`shapespace.data.synthetic.training_set`
(``load_training_set("synthetic:N")``); pictures of meshes are
:mod:`shapespace.render` (its two functions are also importable from here).
"""
from .generator import (LANDMARK_NAMES, PARAMETERS, default_identity, face, landmark_indices,
                        random_identity, template)
from .scans import OCCLUSIONS, scan

__all__ = ["PARAMETERS", "LANDMARK_NAMES", "template", "default_identity", "random_identity", "face",
           "landmark_indices", "OCCLUSIONS", "scan", "render_png", "render_grid_png"]


def __getattr__(name):
    if name in ("render_png", "render_grid_png"):          # the renderer's home is shapespace.render
        from .. import render
        return getattr(render, name)
    raise AttributeError(f"module 'shapespace.synth' has no attribute {name!r}")
