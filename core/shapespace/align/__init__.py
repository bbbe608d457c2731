"""Alignment: Procrustes (GPA), similarity transforms, spin images, RANSAC, ICP."""
import importlib

# name -> its module; each loads on first use (align.auto brings scipy.spatial and scipy.sparse,
# which reading a model or using a Similarity does not need)
_HOMES = {"AutoAlignSettings": "auto", "auto_align": "auto", "landmark_align": "auto", "icp": "icp",
          "ProcrustesResult": "procrustes", "generalized_procrustes": "procrustes",
          "Similarity": "similarity", "fit_similarity": "similarity", "rotation_angle_deg": "similarity"}

__all__ = list(_HOMES)


def __getattr__(name):
    if name in _HOMES:
        return getattr(importlib.import_module(f".{_HOMES[name]}", __name__), name)
    raise AttributeError(f"module 'shapespace.align' has no attribute {name!r}")
