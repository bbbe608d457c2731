"""The synthesised occlusion conditions of the paper's Sec. 5.4, by name (no numpy: the command line's help lists them).

:func:`shapespace.evaluate.scans_sim.occluded_scan` makes a scan under each.
"""
from __future__ import annotations

__all__ = ["OCCLUSIONS"]

#: occlusion conditions, in the order of the report's tables
OCCLUSIONS = ("none", "eye", "mouth", "half", "glasses", "hand_eye", "hand_mouth", "hair")
