"""Bake a scan's colours onto the fitted head's UV layout, at the texture's own resolution.

ICT keeps the face in UV tile 0 (``M_Face``) and the back of the head, the
neck and the mouth and eye sockets in tile 1 (``M_BackHead``), UDIM-like.
For each tile:

1. **Texels.** The tile's triangles are drawn into a texel map of the output
   size (Pillow's polygon fill): each texel knows its triangle, so its point
   on the fitted head (the posed head, matching the scan) is exact.
2. **The scan at every texel.** The nearest point of the scan's surface
   (:class:`~shapespace.head.colour_lookup.ColourLookup`: as among all its
   samples near the surface, among fewer of them where the head lies
   millimetres off the scan) is found for every :func:`node_step`-th texel
   in each direction (the nodes: 4 texels apart up to 1024 texels, about
   1.1 mm on the face at 1024 and 2048); a texel between
   four nodes whose scan points are all within tau and continuous on the
   scan (no UV seam of the scan's atlas between them) interpolates their
   colour coordinates (the scan's UV, or its colour) and looks its colour up
   at its own UV, at the scan texture's full resolution; every other texel
   near scan data (at seams, at the data's border, at the islands' borders)
   is looked up from its own point, after those cells are halved once
   (:func:`_refine`: the halves between new nodes that are interpolable are
   interpolated). Where the mapping is smooth (it is linear within a head
   triangle and changes slowly with the scan's surface) this is the
   per-texel lookup, at a sixty-fourth of the nearest-point searches at
   2048 px (the two-photograph atlas face there: interpolated texels' colours
   against each texel's own lookup p99 4.3 levels of 255, 3.0 with nodes 4
   texels apart).
3. **Skin only on the neck.** Outside the fitted face and below the mouth's
   level (the neck and the nape: clothing, a collar), scan colours far from
   the face's skin (a Mahalanobis distance in YCbCr over :data:`SKIN_GATE`,
   luma allowed twice the spread for shading) count as unseen. Above it
   (the scalp, the ears) the scan's colours are kept: hair where the scan
   saw hair.
4. **What the scan did not see** continues the seen colours over the
   head's surface, across the tiles' borders (one fill for every tile): the
   seen colours gathered at the head's vertices, the unseen vertices
   harmonic between them (a membrane, no radial smears; on the neck only
   the skin's colours continue, not the hair's), looked up in each texel's
   triangle; with the skin's own low-frequency variation (3-D blotches, the
   same on both sides of a tile border) and high-frequency grain added
   (measured on the seen face), feathered into the seen colours over a few
   texels at the border. The mouth and eye sockets are the head's inside:
   they get a dark interior colour, never the lips' colour.
5. Texels outside the UV islands take the fill, so that texture filtering at
   island borders shows no black seams.

The two tiles' node lookups and bakes run in threads
(:func:`~shapespace.threads.thread_map`; one with ``SHAPESPACE_KDTREE_WORKERS=1``),
with the same result.
"""
from __future__ import annotations

import time

import numpy as np

from ..errors import ShapespaceError
from ..threads import thread_map

#: the head materials that get the scan's colours (the skin); the others keep their colour
SKIN_MATERIALS = ("M_Face", "M_BackHead")
#: head parts of the skin materials that lie inside the head: never scan colour, :data:`INTERIOR_COLOUR`
INTERIOR_PARTS = ("mouth_socket", "eye_socket_left", "eye_socket_right")
#: the colour of the mouth and eye sockets (a dark, reddish inside), RGB 0..1
INTERIOR_COLOUR = (0.22, 0.09, 0.09)
#: the head part whose seen colours are the skin's statistics and are never gated, when the head does
#: not say which vertices are the fitted face (``info["face_vertex_range"]``)
FACE_PART = "face"
#: texels between the nodes whose nearest scan point is searched, at least (:func:`node_step`)
STEP = 4
#: nodes a side of a tile at most, about (:func:`node_step`): about 1.1 mm apart on the face
NODES = 256
#: cells near the seen colours that cannot be interpolated are halved down to cells this many texels across
#: (halving further looks up about as many new nodes as it saves own lookups)
MIN_REFINED = STEP
#: Mahalanobis distance (YCbCr, luma spread doubled) from the face's skin beyond which a colour is not skin
SKIN_GATE = 4.5
#: the membrane's stiffness against the seen colours (:func:`_membrane`; the seen vertices' weights are 0..1)
MEMBRANE = 0.1
#: the level, as a share of the mouth-to-eyes height above the mouth's centre, below which the skin gate applies
NECK_LEVEL = 0.0
#: YCbCr (ITU-R BT.601, full range) of RGB in 0..1, rows Y, Cb, Cr
_YCBCR = np.array([[0.299, 0.587, 0.114], [-0.168736, -0.331264, 0.5], [0.5, -0.418688, -0.081312]])


def node_step(size: int) -> int:
    """Texels between the nodes of a ``size`` texture: :data:`STEP`, or more so that a tile has about
    :data:`NODES` nodes a side (8 at 2048 texels): the scan's point is searched at the nodes only, and
    interpolated between them where the mapping is smooth."""
    return max(STEP, int(size) // NODES)


def rasterize(texel_tris, size: int, max_candidates: int = 4_000_000):
    """Texels covered by triangles in texel coordinates (every covered texel listed).

    Parameters
    ----------
    texel_tris : ndarray (T, 3, 2)
        Triangle corners as (x, y) in texels (texel centres at integers).
    size : int
        Image width and height.

    Returns
    -------
    texel : ndarray (K,)
        Flat index ``y * size + x`` of each covered texel.
    tri : ndarray (K,)
        The triangle covering it.
    bary : ndarray (K, 3)
        Its barycentric coordinates in that triangle.
    """
    p = np.asarray(texel_tris, dtype=np.float64)
    lo = np.clip(np.ceil(p.min(axis=1)), 0, size - 1).astype(np.int64)
    hi = np.clip(np.floor(p.max(axis=1)), 0, size - 1).astype(np.int64)
    w = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0)
    h = np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
    counts = w * h
    a, b, c = p[:, 0], p[:, 1], p[:, 2]
    e1, e2 = b - a, c - a
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    ok = np.abs(det) > 1e-12
    counts[~ok] = 0
    out_t, out_tri, out_b = [], [], []
    cum = np.cumsum(counts)
    start = 0
    while start < len(p):                 # chunks of at most max_candidates texel candidates
        base = cum[start - 1] if start else 0
        stop = max(int(np.searchsorted(cum, base + max_candidates, side="right")), start + 1)
        sel = np.arange(start, min(stop, len(p)))
        start = stop
        cnt = counts[sel]
        if cnt.sum() == 0:
            continue
        t = np.repeat(sel, cnt)
        local = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        px = lo[t, 0] + local % w[t]
        py = lo[t, 1] + local // w[t]
        dx, dy = px - a[t, 0], py - a[t, 1]
        u = (dx * e2[t, 1] - dy * e2[t, 0]) / det[t]
        v = (e1[t, 0] * dy - e1[t, 1] * dx) / det[t]
        inside = (u >= -1e-6) & (v >= -1e-6) & (u + v <= 1 + 1e-6)
        out_t.append(py[inside] * size + px[inside])
        out_tri.append(t[inside])
        out_b.append(np.stack([1 - u[inside] - v[inside], u[inside], v[inside]], axis=1))
    if not out_t:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3))
    return np.concatenate(out_t), np.concatenate(out_tri), np.concatenate(out_b)


def triangle_ids(texel_tris, size: int) -> np.ndarray:
    """The triangle of each texel: triangles in texel coordinates drawn by Pillow's polygon fill.

    Parameters
    ----------
    texel_tris : ndarray (T, 3, 2)
        Triangle corners as (x, y) in texels (texel centres at integers).
    size : int

    Returns
    -------
    ndarray (size, size) int32
        Triangle index per texel (row 0 at the top), -1 where none.
    """
    from PIL import Image, ImageDraw
    img = Image.new("I", (size, size), 0)
    draw = ImageDraw.Draw(img)
    p = np.asarray(texel_tris, dtype=np.float64)
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    drawable = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) > 1e-12
    for t, corners in zip(np.flatnonzero(drawable).tolist(), p[drawable].reshape(-1, 6).tolist()):
        draw.polygon(corners, fill=t + 1)
    return np.asarray(img, dtype=np.int32) - 1


class _Tile:
    """One UV tile of the skin: its triangles, texel map, the head point of any texel, which are on the neck."""

    def __init__(self, head, verts, tris, size, interior_tri, face_tri, neck_at=None):
        self.size = size
        self.step = node_step(size)
        uv = head.uvs[head.polygon_uvs[tris]].astype(np.float64)                 # (T, 3, 2)
        tile = np.floor(np.median(uv[:, :, 0]))
        p = np.stack([(uv[:, :, 0] - tile) * size - 0.5, (1.0 - uv[:, :, 1]) * size - 0.5], axis=2)
        self.ids = triangle_ids(p, size)
        self.corners_xy = p
        self.vertex = head.polygon_vertices[tris]                                 # (T, 3)
        self.corners_3d = verts[self.vertex]                                      # (T, 3, 3)
        self.interior = interior_tri
        self.face = face_tri
        self.neck = neck_at

    def on_neck(self, points) -> np.ndarray:
        """Whether head points (k, 3) lie on the neck (the skin gate applies there); all of them without a neck."""
        if self.neck is None:
            return np.ones(len(points), bool)
        origin, up, level, _ = self.neck
        return (np.asarray(points) - origin) @ up < level

    def bary(self, y, x):
        """The triangle (k,) of texels (y, x) (k,) and their barycentric weights (k, 3) in it (clamped inside)."""
        t = self.ids[y, x]
        p = self.corners_xy[t]
        e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
        det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        dx, dy = x - p[:, 0, 0], y - p[:, 0, 1]
        u = np.clip((dx * e2[:, 1] - dy * e2[:, 0]) / det, 0.0, 1.0)
        v = np.clip((e1[:, 0] * dy - e1[:, 1] * dx) / det, 0.0, 1.0)
        s = np.maximum(u + v, 1.0)
        u, v = u / s, v / s
        return t, np.stack([1.0 - u - v, u, v], axis=1)

    def points(self, y, x):
        """Head points (k, 3) of texels (y, x) (k,), each inside its texel's triangle."""
        t, b = self.bary(y, x)
        return np.einsum("kc,kcj->kj", b, self.corners_3d[t])


def bake(head, source, tau: float, size: int, seed: int = 0) -> dict:
    """Textures of the skin materials from a coloured scan, at ``size`` texels a side.

    Parameters
    ----------
    head : Head
        The fitted head (scan frame and units); its posed vertices
        (:meth:`~shapespace.head.mesh.Head.posed_vertices`) are where the scan is.
    source : ColourSource
        The scan's colour (scan frame and units).
    tau : float
        Texels farther than this from the scan's surface get no scan colour (scan units).
    size : int
        Width and height of each material's texture, texels (16..16384).
    seed : int
        Seed of the fill's variation (the same inputs give the same texture).

    Returns
    -------
    dict
        ``images``: material name -> ndarray (size, size, 3) uint8 (row 0 at the top, as
        PNG); ``info``: texel counts, the share with scan colour, the share treated as not
        skin, the skin's mean colour, seconds.
    """
    from .colour_lookup import ColourLookup
    t0 = time.perf_counter()
    size = int(size)
    if not 16 <= size <= 16384:
        raise ShapespaceError(f"texture size must be within 16..16384 texels, got {size}")
    verts = np.asarray(head.posed_vertices() if hasattr(head, "posed_vertices") else head.vertices,
                       dtype=np.float64)
    corners = head.triangle_corners()
    tri_material = np.repeat(head.polygon_material, head.polygon_sizes - 2)
    tri_part = _triangle_parts(head, head.polygon_vertices[corners[:, 0]])
    names = list(head.parts)
    interior = interior_triangles(head, corners)
    narrow = head.info.get("face_vertex_range") if isinstance(head.info, dict) else None
    if narrow is not None:            # the fitted face (the face part reaches down the neck)
        tv = head.polygon_vertices[corners]
        face = ((tv >= narrow[0]) & (tv < narrow[1])).all(axis=1)
    else:
        face = tri_part == (names.index(FACE_PART) if FACE_PART in names else -2)
    neck_at = neck(head, verts)
    selected = {name: np.flatnonzero(tri_material == head.material_names.index(name))
                for name in SKIN_MATERIALS if name in head.material_names}
    selected = {name: sel for name, sel in selected.items() if len(sel)}
    if not selected:
        raise ShapespaceError(f"the head has none of the skin materials {', '.join(SKIN_MATERIALS)}")
    spacing = _texel_spacing(head, verts, corners[next(iter(selected.values()))], size)
    lo, hi = verts.min(axis=0) - tau, verts.max(axis=0) + tau
    step = node_step(size)

    def make_tiles():
        return {name: _Tile(head, verts, corners[sel], size, interior[sel], face[sel], neck_at)
                for name, sel in selected.items()}

    def make_lookup():
        return ColourLookup(source, spacing=step * spacing, bounds=(lo, hi))
    # the texel maps (Pillow, mostly holding the GIL) beside the scan's trees
    tiles, lookup = thread_map(lambda make: make(), (make_tiles, make_lookup))
    nodes = dict(zip(tiles, thread_map(lambda tile: _node_lookup(tile, lookup, tau), tiles.values())))
    stats = _skin_statistics([(n, tiles[n]) for n in tiles], nodes)
    if stats is None:
        raise ShapespaceError("the scan's colours reach no texel of the head within tau "
                              "(are they the same scan, in the same frame?)")
    rng = np.random.default_rng(seed)
    info = {"size": size, "node_step": step, "source": source.kind, "source_detail": float(source.detail()),
            "texel_spacing": float(spacing), "colour_samples": int(lookup.tree.n), "materials": {}}
    for nd in nodes.values():
        skin = nd["face"] | _is_skin(nd["colour"], stats)
        nd["seen"] = nd["hit"] & (skin | ~nd["neck"])
        nd["skin"] = nd["hit"] & skin
    fills = _fill(verts, tiles, nodes, stats, neck_at, step * spacing, rng)
    grains = {name: _grain(fills[name].shape[0], stats, rng) for name in tiles}     # drawn in order: one texture
    baked = thread_map(lambda name: _bake_tile(tiles[name], nodes[name], fills[name], grains[name], lookup, tau,
                                               stats, spacing), tiles)
    images = {}
    for name, (image, entry) in zip(tiles, baked):
        images[name], info["materials"][name] = image, entry
    info["mean_colour"] = [float(c) for c in stats["mean_rgb"]]
    info["skin_variation"] = {"low": float(stats["low"]), "high": float(stats["high"])}
    info["seconds"] = time.perf_counter() - t0
    return {"images": images, "info": info}


def neck(head, verts):
    """Where the skin gate applies: (origin (3,), up (3,) unit, level, length), ``(p - origin) @ up < level``; or None.

    The head's up direction is from the mouth socket's centre to the midpoint
    of the eyeballs' centres, made square to the line between the eyes; below
    the mouth's level (:data:`NECK_LEVEL`) lie the neck and the nape, where a
    collar or a shirt's back shows (above the chin's level at the back), and
    above it the scalp and the ears. None when the head has no eyeballs or
    mouth socket (the gate then applies everywhere outside the fitted face).
    ``length`` is the mouth-to-eyes height (scan units).
    """
    need = ("eyeball_left", "eyeball_right", "mouth_socket")
    if not all(n in head.parts for n in need):
        return None
    left, right, mouth = (verts[slice(*head.parts[n])].mean(axis=0) for n in need)
    side = left - right
    up = 0.5 * (left + right) - mouth
    up -= side * (up @ side) / max(float(side @ side), 1e-30)
    length = float(np.linalg.norm(up))
    if not length > 0:
        return None
    return mouth, up / length, NECK_LEVEL * length, length


def interior_triangles(head, corners) -> np.ndarray:
    """Whether each triangle (T, 3) of corner indices is inside the head (:data:`INTERIOR_PARTS`, by its
    first vertex): the mouth and eye sockets, which take a dark colour, not the skin's."""
    first = head.polygon_vertices[np.asarray(corners)[:, 0]]
    inside = np.zeros(len(first), bool)
    for name in INTERIOR_PARTS:
        if name in head.parts:
            a, b = head.parts[name]
            inside |= (first >= a) & (first < b)
    return inside


def _triangle_parts(head, first_vertex) -> np.ndarray:
    """Index into ``head.parts`` of the part of each triangle (by its first vertex), -1 for none."""
    out = np.full(len(first_vertex), -1)
    for k, (a, b) in enumerate(head.parts.values()):
        out[(first_vertex >= a) & (first_vertex < b)] = k
    return out


def _texel_spacing(head, verts, tris, size) -> float:
    """Surface length (scan units) of one texel of a ``size`` texture over the triangles' UV tile."""
    v = verts[head.polygon_vertices[tris]]
    area3 = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1).sum()
    uv = head.uvs[head.polygon_uvs[tris]].astype(np.float64)
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    area_uv = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
    return float(np.sqrt(area3 / max(area_uv * size * size, 1e-12)))


def _node_lookup(tile, lookup, tau) -> dict:
    """The scan at the tile's nodes (every ``tile.step``-th texel): island, interior, face, neck, hit, coordinates,
    colour.

    Arrays are (n, n) with ``n = ceil(size / step) + 1`` (the last row and column lie beyond the tile).
    """
    n = -(-tile.size // tile.step) + 1
    yy, xx = np.mgrid[0:n, 0:n] * tile.step
    inside = (yy < tile.size) & (xx < tile.size)
    tri = np.full((n, n), -1, np.int32)
    tri[inside] = tile.ids[yy[inside], xx[inside]]
    island = tri >= 0
    node_tri = np.full((n, n), -1)
    node_bary = np.zeros((n, n, 3))
    if island.any():
        node_tri[island], node_bary[island] = tile.bary(yy[island], xx[island])
    interior = np.zeros((n, n), bool)
    interior[island] = tile.interior[tri[island]]
    face = np.zeros((n, n), bool)
    face[island] = tile.face[tri[island]]
    ask = island & ~interior
    hit = np.zeros((n, n), bool)
    below = np.zeros((n, n), bool)
    coords = np.zeros((n, n, 2 if lookup.kind == "uv" else 3), np.float32)
    colour = np.zeros((n, n, 3), np.float32)
    if ask.any():
        points = tile.points(yy[ask], xx[ask])
        below[ask] = tile.on_neck(points)
        h, c = lookup.find(points, tau)
        hit[ask] = h
        coords[ask] = c
        colour[ask] = np.where(h[:, None], lookup.colour(c), 0.0)
    return {"island": island, "interior": interior, "face": face, "neck": below, "hit": hit, "coords": coords,
            "colour": colour, "tri": node_tri, "bary": node_bary}


def _ycbcr(rgb) -> np.ndarray:
    """YCbCr (..., 3) float32 of RGB (..., 3) in 0..1."""
    return np.asarray(rgb, dtype=np.float32) @ _YCBCR.T.astype(np.float32)


def _skin_statistics(tiles, nodes) -> dict | None:
    """The face's skin colour: YCbCr mean and covariance (trimmed), RGB mean, its variation; None: no colour.

    From the seen nodes of the face part (all seen nodes when the face part
    saw none); the 10 % farthest (lips, brows, stray hair) are trimmed twice.
    ``low`` and ``high`` are the luma's standard deviation above and below a
    scale of about 3 nodes (0..1 units), the fill's variation.
    """
    from scipy import ndimage
    seen = [nodes[n]["colour"][nodes[n]["hit"] & nodes[n]["face"]] for n, _ in tiles]
    col = np.concatenate(seen)
    if len(col) < 10:
        col = np.concatenate([nodes[n]["colour"][nodes[n]["hit"]] for n, _ in tiles])
    if not len(col):
        return None
    z = _ycbcr(col).astype(np.float64)
    keep = np.ones(len(z), bool)
    for _ in range(2):
        mu = z[keep].mean(axis=0)
        cov = np.cov(z[keep].T) + np.eye(3) * 1e-6
        d = _mahalanobis(z, mu, cov)
        keep = d <= np.quantile(d, 0.9)
    mu, cov = z[keep].mean(axis=0), np.cov(z[keep].T) + np.eye(3) * 1e-6
    cov[0, :] *= 2.0
    cov[:, 0] *= 2.0
    mean_rgb = col[keep].mean(axis=0)
    # the luma's variation, from the best-covered tile's face nodes
    name = max((n for n, _ in tiles), key=lambda n: int((nodes[n]["hit"] & nodes[n]["face"]).sum()))
    nd = nodes[name]
    m = (nd["hit"] & nd["face"]).astype(np.float64)
    y = _ycbcr(nd["colour"])[..., 0] * m
    if m.sum() >= 10:
        w = ndimage.gaussian_filter(m, 3.0)
        smooth = ndimage.gaussian_filter(y, 3.0) / np.maximum(w, 1e-9)
        inner = m.astype(bool) & (w > 0.8)
        if inner.sum() >= 10:
            high = float(np.std((y - smooth)[inner]))
            low = float(np.std(smooth[inner]))
        else:
            high, low = 0.01, 0.02
    else:
        high, low = 0.01, 0.02
    return {"mu": mu, "icov": np.linalg.inv(cov), "mean_rgb": mean_rgb,
            "low": float(np.clip(0.5 * low, 2 / 255, 5 / 255)), "high": float(np.clip(high, 1 / 255, 6 / 255))}


def _mahalanobis(z, mu, cov) -> np.ndarray:
    d = z - mu
    return np.sqrt(np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d))


def _is_skin(colour, stats) -> np.ndarray:
    """Whether colours (..., 3) are within :data:`SKIN_GATE` of the face's skin."""
    shape = colour.shape[:-1]
    d = _ycbcr(colour.reshape(-1, 3)) - stats["mu"].astype(np.float32)
    return (((d @ stats["icov"].astype(np.float32)) * d).sum(axis=1) <= SKIN_GATE ** 2).reshape(shape)


def _bake_tile(tile, nd, fill, grain, lookup, tau, stats, spacing):
    """One tile's texture (size, size, 3) uint8 and its info entry; ``fill`` (n, n, 3): :func:`_fill`'s at its
    nodes, ``grain`` (n, n, 1): :func:`_grain`'s."""
    size, step = tile.size, tile.step
    seen_node = nd["seen"]
    gated_nodes = int((nd["hit"] & ~seen_node).sum())
    # cells between four seen nodes whose colour coordinates are continuous: interpolated
    cell = _interpolable(seen_node, nd["coords"], lookup, step, spacing)
    near = _near_seen(seen_node)
    ids = tile.ids
    island = ids >= 0
    skin = island & ~np.append(tile.interior, False)[ids]
    interior = island & ~skin
    colour = np.zeros((3, size * size), np.float32)                    # planes: R, G, B
    seen = np.zeros(size * size, bool)
    # 1. texels inside interpolable cells: the four nodes' coordinates, bilinearly, looked up at the texel
    interp = skin & _cells_to_texels(cell, size, step)
    _interpolate(interp, nd["coords"], step, lookup, colour, seen)
    # 1b. the other cells near seen nodes, halved while the halves are MIN_REFINED texels or more across:
    #     the halves that are interpolable are interpolated, the others halved again
    refined, level = 0, (nd["seen"], nd["coords"], step, near & ~cell)
    while level[2] >= 2 * MIN_REFINED and level[2] % 2 == 0 and level[3].any():
        sub_seen, sub_coords, sub_cell, looked_up = _refine(tile, level, lookup, tau, stats, spacing)
        refined += looked_up
        half = level[2] // 2
        sub = skin & ~interp & _cells_to_texels(sub_cell, size, half)
        _interpolate(sub, sub_coords, half, lookup, colour, seen)
        interp |= sub
        halves = _cells_to_texels(level[3], 2 * len(level[3]), 2)
        level = (sub_seen, sub_coords, half, halves & _near_seen(sub_seen) & ~sub_cell)
    # 2. the other skin texels near seen nodes: each from its own point
    y, x = np.nonzero(skin & ~interp & _cells_to_texels(near, size, step))
    own = len(y)
    if own:
        points = tile.points(y, x)
        hit, coords = lookup.find(points, tau)
        col = lookup.colour(coords)
        ok = hit & (tile.face[ids[y, x]] | ~tile.on_neck(points) | _is_skin(col, stats))
        colour[:, (y * size + x)[ok]] = col[ok].T
        seen[(y * size + x)[ok]] = True
    seen = seen.reshape(size, size)
    # 3. the fill (the head's, with the skin's grain added), feathered into the seen colours; outside the
    #    islands too (their padding)
    fill = _resize(fill * (1.0 + grain / max(float(stats["mu"][0]), 0.05)), size, step)
    alpha = _resize(_feather(seen_node)[..., None], size, step)[0]
    alpha *= seen
    out = colour.reshape(3, size, size)
    out -= fill
    out *= alpha
    out += fill
    if interior.any():
        shade = fill[:, interior].mean(axis=0) / max(float(np.mean(stats["mean_rgb"])), 0.05)
        for ch in range(3):
            out[ch][interior] = INTERIOR_COLOUR[ch] * np.clip(shade, 0.7, 1.3)
    out *= 255.0
    out += 0.5
    np.clip(out, 0, 255, out=out)
    image = np.stack([pl.astype(np.uint8) for pl in out], axis=2)
    return image, {"texels": int(island.sum()), "with_scan_colour": int(seen.sum()),
                   "share_with_scan_colour": float(seen.sum() / max(int(skin.sum()), 1)),
                   "own_lookups": own, "refined_nodes": refined, "not_skin_nodes": gated_nodes,
                   "interior_texels": int(interior.sum())}


def _interpolable(seen_node, coords, lookup, step, spacing) -> np.ndarray:
    """Cells (n - 1, n - 1) between four seen nodes (n, n) whose colour coordinates (n, n, c) are continuous
    (no seam of the scan's atlas between them: no UV jump beyond 8 nodes' worth of the scan's UV per length)."""
    cell = seen_node[:-1, :-1] & seen_node[1:, :-1] & seen_node[:-1, 1:] & seen_node[1:, 1:]
    if lookup.kind == "uv":
        limit = max(8.0 * step * spacing * lookup.uv_per_length(), 4.0 / max(lookup._hw))
        h, w = cell.shape
        jump = np.zeros(cell.shape, np.float32)
        for a, b in (((0, 0), (0, 1)), ((0, 0), (1, 0)), ((1, 1), (0, 1)), ((1, 1), (1, 0)), ((0, 0), (1, 1))):
            diff = np.abs(coords[a[0]:a[0] + h, a[1]:a[1] + w] - coords[b[0]:b[0] + h, b[1]:b[1] + w])
            np.maximum(jump, np.maximum(diff[..., 0], diff[..., 1]), out=jump)     # (a max over axis 2 is slow)
        cell &= jump <= limit
    return cell


def _near_seen(seen_node) -> np.ndarray:
    """Cells (n - 1, n - 1) with at least one of their four nodes (n, n) seen."""
    return seen_node[:-1, :-1] | seen_node[1:, :-1] | seen_node[:-1, 1:] | seen_node[1:, 1:]


def _interpolate(texels, coords, step, lookup, colour, seen) -> None:
    """Colour (3, size * size) the ``texels`` (size, size) bool from node colour coordinates (n, n, c) ``step``
    texels apart, bilinearly, looked up at each texel; mark them ``seen`` (size * size,)."""
    flat = np.flatnonzero(texels)
    if len(flat):
        planes = _resize(coords, texels.shape[0], step)     # whole planes, then gathered: faster than gathering nodes
        col = lookup.colour(np.stack([pl.ravel()[flat] for pl in planes], axis=1))
        mask = texels.ravel()
        for c in range(3):                                  # a plane at a time: faster than colour[:, flat]
            colour[c][mask] = col[:, c]
        seen[mask] = True


def _refine(tile, level, lookup, tau, stats, spacing):
    """Cells halved: nodes halfway between a level's, the scan looked up at the new ones, the interpolable halves.

    Parameters
    ----------
    level : tuple
        ``(seen (n, n) bool, coords (n, n, c), step, cells (n - 1, n - 1) bool)``: the level's nodes, ``step``
        texels apart, and the cells to halve.

    Returns
    -------
    seen : ndarray (2n - 1, 2n - 1) bool
        The half-spaced nodes seen (the level's nodes at even places; False where not looked up).
    coords : ndarray (2n - 1, 2n - 1, c) float32
        Their colour coordinates.
    sub_cell : ndarray (2n - 2, 2n - 2) bool
        The interpolable halves of ``cells``.
    looked_up : int
        New nodes looked up.
    """
    node_seen, node_coords, step, cells = level
    size, half = tile.size, step // 2
    k = cells.shape[0]
    need = np.zeros((2 * k + 1, 2 * k + 1), bool)
    for a in range(3):
        for b in range(3):
            need[a:a + 2 * k:2, b:b + 2 * k:2] |= cells
    seen = np.zeros(need.shape, bool)
    coords = np.zeros(need.shape + node_coords.shape[2:], np.float32)
    seen[::2, ::2], coords[::2, ::2] = node_seen, node_coords
    need[::2, ::2] = False
    yy, xx = np.nonzero(need)
    ty, tx = yy * half, xx * half
    inside = np.flatnonzero((ty < size) & (tx < size))
    tri = tile.ids[ty[inside], tx[inside]]
    ok = tri >= 0
    ok[ok] = ~tile.interior[tri[ok]]
    inside, tri = inside[ok], tri[ok]
    if len(inside):
        points = tile.points(ty[inside], tx[inside])
        hit, c = lookup.find(points, tau)
        skin = tile.face[tri] | ~tile.on_neck(points) | _is_skin(lookup.colour(c), stats)
        seen[yy[inside], xx[inside]] = hit & skin
        coords[yy[inside], xx[inside]] = c
    sub_cell = _interpolable(seen, coords, lookup, half, spacing)
    sub_cell &= _cells_to_texels(cells, 2 * k, 2)
    return seen, coords, sub_cell, len(inside)


def _cells_to_texels(cell, size, step=STEP) -> np.ndarray:
    """A (n - 1, n - 1) mask of node cells ``step`` texels across as the (size, size) mask of their texels."""
    return np.repeat(np.repeat(cell, step, axis=0), step, axis=1)[:size, :size]


def _resize(grid, size, step=STEP) -> np.ndarray:
    """Node values (n, n, c) bilinearly at every texel, as planes: (c, size, size) float32.

    Node ``j`` lies on texel ``step * j``: texel ``step * j + k`` is
    ``(1 - k / step) * node[j] + (k / step) * node[j + 1]``, in each direction:
    ``R @ plane @ R.T`` with ``R`` the sparse (size, n) interpolation matrix of
    those weights (two a row).
    """
    from scipy import sparse
    g = np.asarray(grid, dtype=np.float32)
    t = np.arange(size)
    j, f = t // step, ((t % step) / step).astype(np.float32)
    n = g.shape[0]
    r = sparse.csr_matrix((np.concatenate([1 - f, f]), (np.concatenate([t, t]),
                                                        np.concatenate([j, np.minimum(j + 1, n - 1)]))),
                          shape=(size, n))
    out = np.empty((g.shape[2], size, size), np.float32)
    for c in range(g.shape[2]):
        out[c] = r @ (r @ g[:, :, c].T).T                 # along the rows, then down them: C order, no copy
    return out


def _push_pull(colour, weight, mean) -> np.ndarray:
    """Fill (n, n, 3) where ``weight`` (n, n) is 0 from the weighted colours around: a push-pull pyramid.

    Down: 2 x 2 weighted averages (weights summed, at most 1); up: each
    level keeps its own colour in proportion to its weight and takes the
    rest from the coarser level, interpolated. Where there is no colour at
    all, ``mean``.
    """
    levels = []
    c = np.asarray(colour, np.float32) * weight[..., None]
    w = weight.astype(np.float32)
    while True:
        levels.append((c, w))
        if max(w.shape) <= 1:
            break
        h, wd = w.shape
        ph, pw = h % 2, wd % 2
        cp = np.pad(c, ((0, ph), (0, pw), (0, 0)))
        wp = np.pad(w, ((0, ph), (0, pw)))
        c = cp.reshape(cp.shape[0] // 2, 2, cp.shape[1] // 2, 2, cp.shape[2]).sum(axis=(1, 3))
        w = wp.reshape(wp.shape[0] // 2, 2, wp.shape[1] // 2, 2).sum(axis=(1, 3))
    c, w = levels[-1]
    value = np.where(w[..., None] > 0, c / np.maximum(w, 1e-12)[..., None], np.asarray(mean, np.float32))
    for c, w in reversed(levels[:-1]):
        up = _upsample2(value, w.shape)
        own = np.where(w[..., None] > 0, c / np.maximum(w, 1e-12)[..., None], 0.0)
        a = np.minimum(w, 1.0)[..., None]
        value = a * own + (1.0 - a) * up
    return value


def _upsample2(value, shape) -> np.ndarray:
    """A pyramid level (h, w, 3) interpolated to the next finer level of ``shape`` (2h or 2h - 1 ...)."""
    def axis(v, n, ax):
        v = np.moveaxis(v, ax, 0)
        prev = np.concatenate([v[:1], v[:-1]])
        nxt = np.concatenate([v[1:], v[-1:]])
        out = np.empty((2 * len(v),) + v.shape[1:], v.dtype)
        out[0::2] = 0.75 * v + 0.25 * prev
        out[1::2] = 0.75 * v + 0.25 * nxt
        return np.moveaxis(out[:n], 0, ax)
    return axis(axis(value, shape[0], 0), shape[1], 1)


def _grain(n, stats, rng) -> np.ndarray:
    """The skin's grain for the fill: (n, n, 1) float32 luma offsets (0..1 units), about a node across."""
    from scipy import ndimage
    high = ndimage.gaussian_filter(rng.standard_normal((n, n)).astype(np.float32), 0.7, mode="wrap")
    high *= stats["high"] / max(float(high.std()), 1e-9)
    return high[..., None]


def _fill(verts, tiles, nodes, stats, neck_at, node_spacing, rng) -> dict:
    """What the scan did not see, at every tile's nodes: material name -> (n, n, 3) float32 RGB in 0..1.

    One fill over the head's surface, so both sides of a tile border get the
    same colour: the seen nodes' colours gathered at their triangles'
    vertices (barycentric weights; a vertex's confidence is the share of
    its nodes that are seen); a membrane through them, harmonic where no
    node is seen (:func:`_membrane`); on the neck (:func:`neck`) the skin's
    nodes only (hair does not run down the neck), above it every seen node,
    blended over a fifth of the mouth-to-eyes height; looked up at each node
    in its triangle, with :func:`_low_variation` (3-D, continuous across
    tiles) on top. The nodes outside the islands (their padding) take the
    islands' values around them (push-pull).
    """
    tri_vertex = np.concatenate([t.vertex[~t.interior] for t in tiles.values()])
    acc = {"seen": [], "skin": []}
    every = []
    for name, tile in tiles.items():
        nd = nodes[name]
        use = nd["island"] & ~nd["interior"]
        stride = use.shape[0] // 256                     # the vertices are far apart: every other node at 2048 px
        if stride > 1:
            sparse_grid = np.zeros_like(use)
            sparse_grid[::stride, ::stride] = True
            use &= sparse_grid
        vid = tile.vertex[nd["tri"][use]]                                        # (m, 3) the nodes' vertices
        w = nd["bary"][use]
        colour = nd["colour"][use]
        every.append((vid, w))
        for key in acc:
            s = nd[key][use]
            acc[key].append((vid[s], w[s], colour[s]))
    nv = len(verts)
    total = sum(np.bincount(vid.ravel(), w.ravel(), minlength=nv) for vid, w in every)
    columns, conf = [], []
    for key in ("seen", "skin"):
        wsum, csum = np.zeros(nv), np.zeros((nv, 3))
        for vid, w, col in acc[key]:
            wsum += np.bincount(vid.ravel(), w.ravel(), minlength=nv)
            for c in range(3):
                csum[:, c] += np.bincount(vid.ravel(), (w * col[:, c:c + 1]).ravel(), minlength=nv)
        columns.append(csum / np.maximum(wsum, 1e-12)[:, None])
        conf.append(np.where(total > 0, wsum / np.maximum(total, 1e-12), 0.0))
    same = all(np.array_equal(nodes[n]["seen"], nodes[n]["skin"]) for n in tiles)
    fills = _membrane(tri_vertex, nv, np.stack(conf[:1] if same else conf),
                      np.stack(columns[:1] if same else columns), stats["mean_rgb"])
    seen_fill, skin_fill = fills[0], fills[-1]
    if neck_at is None or same:
        vertex_fill = seen_fill
    else:
        origin, up, level, length = neck_at
        on = np.clip(0.5 - ((verts - origin) @ up - level) / (0.2 * length), 0.0, 1.0)[:, None]
        vertex_fill = on * skin_fill + (1.0 - on) * seen_fill
    low_at = _low_variation(verts, node_spacing, stats, rng)
    out = {}
    for name, tile in tiles.items():
        nd = nodes[name]
        island = nd["island"]
        value = np.zeros(island.shape + (3,), np.float32)
        t = nd["tri"][island]
        value[island] = np.einsum("kc,kcj->kj", nd["bary"][island], vertex_fill[tile.vertex[t]])
        points = np.einsum("kc,kcj->kj", nd["bary"][island], tile.corners_3d[t])
        low = np.zeros(island.shape, np.float32)
        low[island] = low_at(points)
        value[island] *= 1.0 + low[island, None] / max(float(stats["mu"][0]), 0.05)
        out[name] = _push_pull(value, island.astype(np.float32), stats["mean_rgb"])
    return out


def _membrane(tri_vertex, nv, confidence, colour, mean) -> list:
    """Colours (nv, 3) at the vertices through weighted ones, harmonic where unweighted: one per weighting.

    Minimises ``sum_v c_v |f_v - colour_v|^2 + MEMBRANE * sum_edges |f_i - f_j|^2``
    (plus a vanishing pull to ``mean``, so that vertices connected to no
    weighted one take it) over the triangles' edges; one sparse solve per
    weighting (``confidence`` (m, nv), ``colour`` (m, nv, 3)).
    """
    from scipy import sparse
    from scipy.sparse.linalg import splu
    from ..geometry.surface import mesh_edges
    e = mesh_edges(tri_vertex)
    used = np.unique(e)
    index = np.full(nv, -1)
    index[used] = np.arange(len(used))
    i, j = index[e[:, 0]], index[e[:, 1]]
    n = len(used)
    lap = sparse.coo_matrix((np.ones(len(e)), (i, j)), shape=(n, n))
    lap = lap + lap.T
    lap = sparse.diags(np.asarray(lap.sum(axis=1)).ravel()) - lap

    def solve(weighting):
        c, col = weighting
        a = (sparse.diags(c[used] + 1e-6) + MEMBRANE * lap).tocsc()
        rhs = c[used, None] * col[used] + 1e-6 * np.asarray(mean, np.float64)
        f = np.tile(np.asarray(mean, np.float64), (nv, 1))
        # symmetric positive definite: a symmetric ordering and no pivoting (a fifth faster than the defaults)
        f[used] = splu(a, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                       options={"SymmetricMode": True}).solve(rhs)
        return f
    return thread_map(solve, zip(confidence, colour))


def _low_variation(verts, node_spacing, stats, rng):
    """The skin's low-frequency variation: a function of head points (k, 3) -> luma offsets (k,) float32, 0..1 units.

    Smooth blotches about 20 nodes (about a centimetre at 2048 texels)
    across, with the face's low-frequency spread: a smoothed random field on
    a 3-D grid of 5 nodes' spacing over the head's box, interpolated
    (trilinear) at the points, so that the same point of the head gets the
    same offset in every tile.
    """
    from scipy import ndimage
    cell = 5.0 * node_spacing
    lo = verts.min(axis=0) - 2 * cell
    dims = np.ceil((verts.max(axis=0) + 2 * cell - lo) / cell).astype(int) + 1
    field = ndimage.gaussian_filter(rng.standard_normal(tuple(dims)).astype(np.float32), 2.0, mode="wrap")
    field *= stats["low"] / max(float(field.std()), 1e-9)
    return lambda points: ndimage.map_coordinates(field, ((np.asarray(points) - lo) / cell).T, order=1,
                                                  mode="nearest").astype(np.float32)


def _feather(seen_node) -> np.ndarray:
    """Weight (n, n) float32 of the seen colour at the nodes: 1 well inside the seen nodes, 0 at their border."""
    from scipy import ndimage
    blur = ndimage.gaussian_filter(seen_node.astype(np.float32), 2.0)
    return np.clip(2.0 * blur - 1.0, 0.0, 1.0) ** 0.5
