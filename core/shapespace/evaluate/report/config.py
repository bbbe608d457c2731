"""The report's protocols: the sizes of each (:class:`Config`, :data:`PRESETS`) and the method labels."""
from __future__ import annotations

from dataclasses import dataclass, field

from ..occlusions import OCCLUSIONS

__all__ = ["Config", "PRESETS", "PAPER_Q80", "METHODS", "LABEL"]

#: the paper's 80 % quantiles of the cross-validation v2v error (BU-3DFE), mm
PAPER_Q80 = {"pca": 3.23, "wavelet": 3.88}
METHODS = ("pca", "wavelet", "nricp")
LABEL = {"pca": "global PCA", "wavelet": "local wavelet", "nricp": "nricp (no prior)"}


@dataclass
class Config:
    """Sizes of one protocol (see :data:`PRESETS`)."""

    name: str
    train: int               # training identities
    folds: int               # cross-validation folds
    cv_per_fold: int         # held-out faces fitted per fold (None: all)
    heldout: int             # held-out test faces for the initialization table
    occlusion_faces: int
    noisy_faces: int
    points: int              # points per simulated scan / scan samples used by the fit
    samples: int             # wavelet: values sampled per coefficient component
    levels: int              # wavelet: levels of the trained model
    max_level: int           # wavelet: finest level fitted
    components: int          # PCA components (capped at T - 1)
    spec_samples: int        # specificity samples
    nricp_iter: int | None   # cap on each of trimesh's 4 stages (None: its defaults, 10)
    occlusions: tuple = OCCLUSIONS
    # the baseline's share of the fits (trimesh factorises a 4n x 4n system every iteration)
    baseline_cv_per_fold: int | None = 1     # nricp on the first k fitted faces of each fold
    baseline_heldout: int = 1                # ... on the first k held-out faces of section 3
    baseline_auto: bool = False              # ... also after the automatic alignment in section 3
    baseline_occlusion_faces: int = 1        # ... on the first k faces of section 4
    baseline_occlusions: tuple | None = None  # ... under these conditions (None: all)
    noise_mm: float = 0.3
    real_scans: bool = True
    clean_scans: bool = True                 # section 7 (with real_scans and the shared data)
    expression_faces: int = 0                # section 8: held-out identities per expressive-scan row
    seed: int = 0
    detail: bool = True                      # the fits' detail stage (False and start "mean": the paper's plain fit)
    start: str = "global"                    # where the wavelet fits start (fitting.api.fit)
    extra: dict = field(default_factory=dict)


PRESETS = {
    "tiny": Config("tiny", train=12, folds=2, cv_per_fold=1, heldout=1, occlusion_faces=1,
                   noisy_faces=1, points=3000, samples=6, levels=4, max_level=1, components=8,
                   spec_samples=30, nricp_iter=1, occlusions=("none", "hand_eye", "glasses"),
                   real_scans=False, clean_scans=False, baseline_cv_per_fold=1,
                   baseline_occlusions=("hand_eye",), expression_faces=1),
    "quick": Config("quick", train=40, folds=3, cv_per_fold=2, heldout=1, occlusion_faces=1,
                    noisy_faces=1, points=12000, samples=16, levels=5, max_level=3, components=30,
                    spec_samples=200, nricp_iter=2, baseline_cv_per_fold=1,
                    baseline_occlusions=("none", "eye", "hand_eye", "glasses"), expression_faces=2),
    "full": Config("full", train=100, folds=10, cv_per_fold=2, heldout=3, occlusion_faces=3,
                   noisy_faces=2, points=20000, samples=30, levels=6, max_level=4, components=30,
                   spec_samples=1000, nricp_iter=5, baseline_cv_per_fold=1, baseline_heldout=2,
                   baseline_auto=True, baseline_occlusion_faces=1, expression_faces=3),
}
