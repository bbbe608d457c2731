"""A software renderer for meshes and point clouds: shaded, optionally colour-coded PNG pictures (needs matplotlib).

Triangles are drawn back to front (painter's order) with Lambert shading
for a camera on +z; vertices in mm, x left, y up, z towards the camera.
"""
from __future__ import annotations

import numpy as np

from .errors import ShapespaceError
from .geometry.surface import vertex_normals
from .io.figures import write_png

__all__ = ["render_png", "render_grid_png"]

_VIEWS = {"front": 0.0, "three_quarter": -45.0, "profile": -90.0}


def _view_rotation(yaw_deg):
    """Rotation about y (degrees) that turns the face for a camera on +z."""
    a = np.radians(yaw_deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _shade(vertices, faces, values=None, cmap=None, norm=None):
    """Per-triangle shaded RGB, depth and visibility for a camera on +z.

    Lambert key light plus a weak fill and specular term, evaluated with the
    mean of the triangle's smooth vertex normals (hides the faceting).
    """
    vn = vertex_normals(vertices, faces)
    nrm = vn[faces].mean(1)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    key = np.array([-0.45, 0.5, 0.74])
    key /= np.linalg.norm(key)
    fill = np.array([0.6, -0.1, 0.8])
    fill /= np.linalg.norm(fill)
    half = (key + [0.0, 0.0, 1.0]) / np.linalg.norm(key + [0.0, 0.0, 1.0])
    lam = 0.72 * np.clip(nrm @ key, 0, 1) + 0.2 * np.clip(nrm @ fill, 0, 1)
    spec = 0.12 * np.clip(nrm @ half, 0, 1) ** 24
    if values is None:
        albedo = np.array([[0.88, 0.74, 0.64]])
    else:
        albedo = cmap(norm(values[faces].mean(1)))[:, :3]
    rgb = albedo * (0.18 + lam[:, None]) + spec[:, None]
    tri = vertices[faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return np.clip(rgb, 0, 1), tri[:, :, 2].mean(1), face_n[:, 2] > -1e-9


def _matplotlib(what: str):
    """The matplotlib pieces the offscreen renders use, or a one-line error naming ``what``."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.collections import PolyCollection
        from matplotlib.figure import Figure
        import matplotlib.colors as mcolors
        import matplotlib as mpl
    except ImportError:
        raise ShapespaceError(f"{what} needs matplotlib: pip install 'shapespace[figures]'") from None
    return FigureCanvasAgg, PolyCollection, Figure, mcolors, mpl


def render_png(vertices, faces, path, views=("front", "three_quarter"), values=None,
               title=None, value_range=None, value_label=None):
    """Render a mesh to a PNG with simple Lambert shading (needs matplotlib).

    Parameters
    ----------
    vertices : array_like, shape (n, 3)
        Vertex positions, mm (x left, y up, z towards the camera).
    faces : array_like, shape (F, 3)
        Triangles.
    path : str or os.PathLike
        Output PNG, written atomically (temporary file + ``os.replace``).
    views : sequence of {'front', 'three_quarter', 'profile'}
        One panel per view.
    values : array_like, shape (n,), optional
        Per-vertex scalars (e.g. errors in mm) drawn with a colour map.
    title : str, optional
        Figure title.
    value_range : (float, float), optional
        Values mapped to the colour map's ends (values outside are clipped);
        default: the values' own minimum and maximum. Give a fixed range
        (e.g. ``(0, 5)`` mm) to compare pictures.
    value_label : str, optional
        Label of the colour bar.

    Returns
    -------
    str
        The path written.
    """
    FigureCanvasAgg, PolyCollection, Figure, mcolors, mpl = _matplotlib("render_png")
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ShapespaceError(
            f"render_png: need vertices (n, 3) and faces (F, 3), got {vertices.shape} "
            f"and {faces.shape}")
    views = (views,) if isinstance(views, str) else tuple(views)
    bad = [v for v in views if v not in _VIEWS]
    if bad or not views:
        raise ShapespaceError(f"render_png: unknown view {bad[0] if bad else None!r} "
                              f"(known: {', '.join(_VIEWS)})")
    cmap = norm = None
    if values is not None:
        values = np.asarray(values, dtype=np.float64).ravel()
        if values.shape != (len(vertices),):
            raise ShapespaceError(f"render_png: values must have shape ({len(vertices)},), "
                                  f"got {values.shape}")
        cmap = mpl.colormaps["viridis"]
        lo, hi = (np.nanmin(values), np.nanmax(values)) if value_range is None else value_range
        norm = mcolors.Normalize(float(lo), float(hi), clip=True)
    used = vertices[np.unique(faces)]
    centre = 0.5 * (used.min(0) + used.max(0))
    rotated = [(vertices - centre) @ _view_rotation(_VIEWS[view]).T for view in views]
    half = 0.52 * max(np.ptp(r[np.unique(faces), :2], axis=0).max() for r in rotated)
    fig = Figure(figsize=(4.2 * len(views), 4.6 if values is None else 5.1), dpi=120)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.17 if values is not None else 0.01,
                        top=0.9 if title else 0.95, wspace=0.02)
    for k, (view, v) in enumerate(zip(views, rotated)):
        ax = fig.add_subplot(1, len(views), k + 1)
        rgb, depth, visible = _shade(v, faces, values, cmap, norm)
        order = np.argsort(depth, kind="stable")
        order = order[visible[order]]
        ax.add_collection(PolyCollection(v[faces[order]][:, :, :2], facecolors=rgb[order],
                                         edgecolors=rgb[order], linewidths=0.3))
        ax.set_xlim(-half, half)
        ax.set_ylim(-half, half)
        ax.set_aspect("equal")
        ax.set_axis_off()
        ax.set_title(view.replace("_", " "), fontsize=9)
    if values is not None:
        cax = fig.add_axes([0.3, 0.1, 0.4, 0.025])     # room below for the ticks and the label
        bar = fig.colorbar(mpl.cm.ScalarMappable(norm=norm, cmap=cmap), cax=cax,
                           orientation="horizontal", extend="max" if value_range is not None else "neither")
        if value_label:
            bar.set_label(value_label, fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return write_png(fig, path, facecolor="white")


def render_grid_png(panels, path, ncols=None, value_range=(0.0, 5.0), value_label="error (mm)",
                    title=None, view="front", panel_size=2.6, colorbar=True):
    """Several meshes (or point clouds) colour-coded by per-vertex values, one shared colour bar.

    Parameters
    ----------
    panels : sequence of dict
        Each with ``vertices`` (n, 3) mm, ``faces`` (F, 3) or None (then the
        vertices are drawn as dots, e.g. a scan), optional ``values`` (n,)
        (None: skin colour for meshes, depth-shaded grey for points) and
        ``title``.
    path : output PNG, written atomically.
    ncols : int, optional
        Panels per row (default: all in one row, at most 6).
    value_range : (float, float)
        Values mapped to the ends of the colour map (clipped beyond).
    value_label : str
        Label of the colour bar.
    view : {'front', 'three_quarter', 'profile'}
    panel_size : float
        Inches per panel.
    colorbar : bool
        Draw the colour bar of ``value_range``.

    Returns
    -------
    str
        The path written.
    """
    FigureCanvasAgg, PolyCollection, Figure, mcolors, mpl = _matplotlib("render_grid_png")
    panels = list(panels)
    if not panels:
        raise ShapespaceError("render_grid_png: no panels")
    if view not in _VIEWS:
        raise ShapespaceError(f"render_grid_png: unknown view {view!r} (known: {', '.join(_VIEWS)})")
    ncols = int(ncols or min(len(panels), 6))
    nrows = (len(panels) + ncols - 1) // ncols
    cmap = mpl.colormaps["viridis"]
    norm = mcolors.Normalize(float(value_range[0]), float(value_range[1]), clip=True)
    rot = _view_rotation(_VIEWS[view])
    bottom = 0.85 if colorbar else 0.25          # inches below the panels: the colour bar, its ticks and label
    height = panel_size * nrows + bottom + 0.1
    fig = Figure(figsize=(panel_size * ncols, height), dpi=110)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=bottom / height + 0.02,
                        top=1.0 - (0.55 if title else 0.25) / height,
                        wspace=0.02, hspace=0.12)
    for k, panel in enumerate(panels):
        verts = np.asarray(panel["vertices"], dtype=np.float64)
        faces = panel.get("faces")
        values = panel.get("values")
        ax = fig.add_subplot(nrows, ncols, k + 1)
        ax.set_axis_off()
        ax.set_title(str(panel.get("title", "")), fontsize=7)
        if len(verts) == 0:
            continue
        if faces is not None:
            faces = np.asarray(faces, dtype=np.int64)
            used = verts[np.unique(faces)]
        else:
            used = verts
        centre = 0.5 * (used.min(0) + used.max(0))
        v = (verts - centre) @ rot.T
        u = (used - centre) @ rot.T
        half = 0.52 * np.ptp(u[:, :2], axis=0).max()
        if faces is not None:
            vals = None if values is None else np.asarray(values, dtype=np.float64).ravel()
            rgb, depth, visible = _shade(v, faces, vals, cmap if vals is not None else None, norm)
            order = np.argsort(depth, kind="stable")
            order = order[visible[order]]
            ax.add_collection(PolyCollection(v[faces[order]][:, :, :2], facecolors=rgb[order],
                                             edgecolors=rgb[order], linewidths=0.3))
        else:
            order = np.argsort(v[:, 2], kind="stable")
            if panel.get("colors") is not None:
                colours = np.asarray(panel["colors"], dtype=np.float64)[order]
            elif values is None:
                z = v[order, 2]
                g = 0.65 - 0.5 * (z - z.min()) / max(float(np.ptp(z)), 1e-9)   # nearer: darker
                colours = np.column_stack([g, g, g])
            else:
                colours = cmap(norm(np.asarray(values, dtype=np.float64).ravel()[order]))
            ax.scatter(v[order, 0], v[order, 1], s=0.5, c=colours, linewidths=0)
        ax.set_xlim(-half, half)
        ax.set_ylim(-half, half)
        ax.set_aspect("equal")
    if colorbar:
        cax = fig.add_axes([0.3, 0.5 / height, 0.4, 0.18 / height])
        bar = fig.colorbar(mpl.cm.ScalarMappable(norm=norm, cmap=cmap), cax=cax, orientation="horizontal",
                           extend="max")
        bar.set_label(value_label, fontsize=8)
        bar.ax.tick_params(labelsize=7)
    if title:
        fig.suptitle(title, fontsize=9)
    return write_png(fig, path, facecolor="white")
