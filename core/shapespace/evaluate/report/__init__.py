"""``shapespace bench report``: the paper's Section 5 as one protocol and one report.

One command trains (or loads) a global PCA and a local wavelet-PCA model,
runs every experiment of the paper's evaluation with trimesh's non-rigid ICP
(:mod:`shapespace.evaluate.baseline`) as the baseline without a shape prior,
and writes ``report.md`` (tables and figures, each table naming the command
and the data that produced it), ``report.json`` (every number) and PNG
figures into one folder:

1. model measures (compactness, generalization, specificity; per level for
   the local model),
2. k-fold cross-validation over the training identities (v2v error,
   cumulative curves, 80 % quantile),
3. initialization: landmark against automatic alignment on every test scan,
4. occlusions (:mod:`shapespace.evaluate.scans_sim`), whole face and outside
   the occluded region, median-error maps on the mean face,
5. depth-sensor-like and stereo-like scans,
6. timings per model and per wavelet level, as ratios to one
   nearest-neighbour pass measured in the same run,
7. clean scans (DemoFace, DemoFace at 4 mm, a FaceXModel head): both models
   against the baseline, :mod:`shapespace.evaluate.clean_scans` (shared data
   only; not in the tiny preset).

**Disjointness of training and test faces.** Identities are drawn from one
seeded stream (ICT-FaceKit: ``neutral + w @ modes``, rows of
``default_rng(seed).standard_normal``; synthetic: ``data.synthetic.training_set``):
the first ``T`` rows are the training identities (exactly those of
``shapespace train SOURCE --samples T --seed S``), the held-out test faces
are the rows after them. With ``--models`` the report reads ``samples`` and
``seed`` from the models' training record and draws the test faces after
them; when it cannot, the report says that disjointness is not guaranteed.
Cross-validation folds split the training rows.

The package: :mod:`~.config` (the protocols), :mod:`~.protocol` (identities,
models, fits, timings), :mod:`~.sections` and :mod:`~.initialization` (the
experiments), :mod:`~.figures`, :mod:`~.markdown` (``report.md``) and
:mod:`~.run` (:func:`run_report`). The command is
:func:`shapespace.cli.bench_commands.cmd_bench_report`.
"""
from .config import PRESETS, Config
from .markdown import render_markdown
from .run import run_report

__all__ = ["Config", "PRESETS", "run_report", "render_markdown"]
