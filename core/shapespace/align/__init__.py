"""Alignment: Procrustes (GPA), similarity transforms, spin images, RANSAC, ICP."""
from .auto import auto_align, landmark_align  # noqa: F401
from .icp import icp  # noqa: F401
from .procrustes import ProcrustesResult, generalized_procrustes  # noqa: F401
from .similarity import Similarity, fit_similarity, rotation_angle_deg  # noqa: F401
