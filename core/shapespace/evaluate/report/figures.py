"""The report's figures: plots of the measures and error curves, and rendered panels of scans and fits."""
from __future__ import annotations

import numpy as np

from ...errors import ShapespaceError

__all__ = ["figure_levels", "figure_cumulative_grid", "scan_panel", "render_all"]


def figure_levels(comp, gen, var, spec, path):
    """Section 1's local-model figure: compactness, generalization and variability by level, to a PNG."""
    from ...io.figures import pyplot, save_figure
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    axes[0].plot(comp.d, 100 * comp.mean, "o-")
    axes[0].set(xlabel="finest level l", ylabel="variance explained (%)", title="Compactness (levels 0..l)")
    axes[1].errorbar(gen.d, gen.mean, yerr=gen.std, fmt="o-", capsize=2)
    axes[1].set(xlabel="finest level l", ylabel="mean vertex distance (mm)",
                title="Generalization (leave one out)")
    axes[2].bar(np.arange(len(var)), var)
    axes[2].set(xlabel="level", ylabel="rms displacement at 1 sigma (mm)",
                title=f"Variability; specificity {spec.mean[0]:.2f} mm")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)


#: scan point colours by label: face, occluder, outlier
_LABEL_RGB = np.array([[0.35, 0.35, 0.38], [0.95, 0.45, 0.1], [0.85, 0.05, 0.1]])


def scan_panel(points, labels, title):
    """A render panel of scan points (m, 3) mm coloured by label (0 face, 1 occluder, 2 outlier)."""
    labels = np.zeros(len(points), int) if labels is None else np.asarray(labels, int)
    return {"vertices": points, "faces": None, "colors": _LABEL_RGB[np.clip(labels, 0, 2)], "title": title}


def render_all(renders, out, log, **kw) -> list:
    """Render each ``(file name, panels, title)`` into ``out``: the names written (a failure is logged)."""
    from ...render import render_grid_png
    done = []
    for name, panels, title in renders:
        panels = [p for p in panels if p.get("vertices") is not None and len(p["vertices"])]
        try:
            render_grid_png(panels, out / name, title=title, value_range=(0.0, 5.0),
                            value_label="error (mm)", **kw)
            done.append(name)
        except ShapespaceError as exc:
            log(f"no render {name}: {exc}")
    return done


def figure_cumulative_grid(curves, path, max_mm=8.0):
    """Cumulative v2v error curves, one small plot per condition (``{condition: {label: errors}}``), to a PNG."""
    from ...io.figures import pyplot, save_figure
    from ..errors import cumulative_curve
    plt = pyplot()
    n = len(curves)
    cols = min(4, n)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.8 * rows), squeeze=False)
    for ax, (cond, data) in zip(axes.ravel(), curves.items()):
        for label, v in data.items():
            t, frac = cumulative_curve(v, max_mm=max_mm)
            ax.plot(t, 100 * frac, label=label)
        ax.set(title=cond, xlim=(0, max_mm), ylim=(0, 100), xlabel="v2v error (mm)", ylabel="% vertices")
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[n:]:
        ax.set_axis_off()
    axes.ravel()[0].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    save_figure(fig, path)
