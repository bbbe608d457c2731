"""Whole heads: the ICT-FaceKit head a model carries, completing a fitted face to it, the result.

* :class:`~shapespace.head.asset.HeadAsset`: the head mesh (polygons, UVs,
  materials, parts), its identity modes and expression shapes, stored in the
  model file;
* :mod:`~shapespace.head.completion`: the fitted face completed to the whole
  head (identity conditioning, a seamless detail field, the eyes, teeth and
  lashes placed on it);
* :class:`~shapespace.head.mesh.Head`: the fitted head in the scan's frame and
  units, written as glTF binary, OBJ + MTL or PLY.
"""
from .asset import HeadAsset, expression_set
from .mesh import Head

__all__ = ["HeadAsset", "Head", "expression_set", "complete_fit"]


def __getattr__(name):
    if name == "complete_fit":
        from .build import complete_fit
        return complete_fit
    raise AttributeError(f"module 'shapespace.head' has no attribute {name!r}")
