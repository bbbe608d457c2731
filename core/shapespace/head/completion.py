"""Complete a fitted face to the whole head of the model's :class:`~shapespace.head.HeadAsset`.

The fitted face (the model's template vertices, model frame, mm) becomes the
narrow face of the head; the rest is the most likely head given that face:

1. **Identity.** A rigid transform ``A`` takes the face into the asset's
   frame, and the identity weights ``w`` of the asset's modes (``w ~ N(0, I)``)
   solve the regularised least squares
   ``|M_f w - (A face - n_f)|^2 + beta sum_b |M_b w - (q_b - n_b)|^2 + ridge |w|^2``,
   where ``b`` runs over the skin beyond the face (forehead, scalp, ears,
   neck) whose nearest scan point ``q_b`` lies within tau and faces the same
   way: the truncated energy of Eq. 12, so occluders and hair beyond tau
   change nothing. Three re-linearisations.
2. **Detail without a seam.** The face part of ``n + M w`` differs from the
   fitted face by what the modes cannot express. That difference ``d`` is
   kept exactly on the face and continued over the rest of the skin as the
   smoothest field (graph Laplacian, screened so it fades) that also pulls
   the covered skin onto the scan along its normal:
   ``alpha |L d|_edges^2 + screen |d|^2 + gamma sum_b (n_q . (H_b + d_b - q_b))^2``.
   So there is no seam: the field is continuous across the face's rim.
3. **The separate meshes** (eyeballs, teeth and gums, eyelashes, lacrimal
   fluid, eye blend and occlusion meshes) are placed by the identity modes
   and take the skin's detail field: interpolated from the nearest skin
   vertices, and as one translation per rigid group (eyeballs, teeth with
   gums) so they keep their shape; an eyeball whose lids came nearer to it
   than in the identity head moves back until they are as far as there.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from scipy.sparse.linalg import splu
from scipy.spatial import cKDTree

from ..align.similarity import Similarity, fit_similarity
from .asset import RIGID_GROUPS, SKIN_PARTS, HeadAsset

#: skin parts whose vertices may follow scan data (not the sockets behind lips and eyelids)
DATA_PARTS = ("face", "head_and_neck")


@dataclass
class CompletionSettings:
    """Weights of the completion (see the module docstring).

    Attributes
    ----------
    ridge : float
        Prior weight on the identity weights (mm^2 per unit weight): the
        variance of what the modes cannot express in a face.
    beta : float
        Weight of a covered skin vertex beyond the face in the identity solve,
        relative to a face vertex.
    alpha : float
        Smoothness of the detail field (per edge).
    screen : float
        Decay of the detail field away from the face and the scan data.
    gamma : float
        Weight of a covered skin vertex's point-to-plane distance in the detail field.
    normal_cos : float
        A scan point counts only when its normal is within ``arccos`` of the skin's.
    sideways : float
        ... and when it lies under the vertex: its offset along the scan's
        surface at most this times tau (a face-only scan's border is no data
        for the scalp beside it).
    iterations : int
        Re-linearisations of the identity solve.
    robust : float
        Huber threshold (mm): a face vertex at distance ``r`` from the identity head weighs
        1 up to it and ``robust / r`` beyond (0: all weigh 1). Only the few stray vertices
        beyond it change the normal equations, which keeps them cheap.
    """

    ridge: float = 30.0
    beta: float = 1.0
    alpha: float = 1.0
    screen: float = 1e-3
    gamma: float = 1.0
    normal_cos: float = 0.5
    sideways: float = 0.2
    iterations: int = 6
    robust: float = 3.0


@dataclass
class CompletedHead:
    """The completed head in the model frame, with what the completion found.

    Attributes
    ----------
    vertices : ndarray (N, 3)
        Model frame, mm.
    to_asset : Similarity
        Rigid transform model frame -> asset frame.
    weights : ndarray (K,)
        Identity weights of the asset's modes.
    info : dict
        Covered skin vertices, seam measure, seconds.
    """

    vertices: np.ndarray
    to_asset: Similarity
    weights: np.ndarray
    info: dict = field(default_factory=dict)
    _solver: object = field(default=None, repr=False)


class HeadCompleter:
    """Precomputed operators of one asset (built once per model, then reused).

    Parameters
    ----------
    asset : HeadAsset
    settings : CompletionSettings, optional
    """

    def __init__(self, asset: HeadAsset, settings: CompletionSettings | None = None):
        self.asset = asset
        self.settings = settings or CompletionSettings()
        n = asset.n_vertices
        self.face = asset.face_vertices
        skin = asset.part_mask(SKIN_PARTS)
        skin[self.face] = True
        is_face = np.zeros(n, bool)
        is_face[self.face] = True
        self.skin = np.flatnonzero(skin)
        self.free = np.flatnonzero(skin & ~is_face)               # skin beyond the face
        data = asset.part_mask(DATA_PARTS) & ~is_face
        self.data = np.flatnonzero(data)                          # may follow the scan
        self.neutral = asset.neutral.astype(np.float64)
        modes = asset.identity_modes                              # (K, N, 3) float32
        self.k = modes.shape[0]
        self.modes_flat = modes.reshape(self.k, -1)                # (K, 3N): a head is w @ this
        self.mf = asset.face_modes()                               # (3 n_face, K) float64
        self.md = modes[:, self.data].transpose(1, 2, 0).astype(np.float64)   # (n_data, 3, K)
        self.data_pos = np.full(n, -1, np.int64)
        self.data_pos[self.data] = np.arange(len(self.data))
        self.face_gram = asset.gram()
        self.neutral_normals = vertex_normals(self.neutral, asset)
        self._laplacian(n)
        self._accessories()

    # -- precomputation -------------------------------------------------
    def _laplacian(self, n: int) -> None:
        """Uniform graph Laplacian of the skin, split into free rows x (free, face) columns."""
        i, j = self.asset.polygon_edges()
        keep = np.isin(i, self.skin) & np.isin(j, self.skin)
        i, j = i[keep], j[keep]
        adj = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n)).tocsr()
        adj = ((adj + adj.T) > 0).astype(np.float64)
        lap = sp.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj
        self.l_ff = lap[self.free][:, self.free].tocsc()
        self.l_fn = lap[self.free][:, self.face].tocsr()
        self.free_pos = np.full(n, -1, np.int64)
        self.free_pos[self.free] = np.arange(len(self.free))

    def _accessories(self, k: int = 8) -> None:
        """Interpolation weights of every non-skin vertex from its k nearest skin vertices."""
        n = self.asset.n_vertices
        other = np.setdiff1d(np.arange(n), self.skin)
        self.other = other
        if other.size == 0:
            self.other_nbrs = np.zeros((0, k), np.int64)
            self.other_w = np.zeros((0, k))
            self.rigid = []
            return
        tree = cKDTree(self.neutral[self.skin])
        dist, idx = tree.query(self.neutral[other], k=k)
        w = 1.0 / (dist + 1e-3) ** 2
        self.other_nbrs = self.skin[idx]
        self.other_w = w / w.sum(axis=1, keepdims=True)
        # each eyeball with the skin vertices around its front (the lids): face vertices within
        # 1.3 radii of its centre and in front of it (+z is out of the face)
        self.eyes = []
        lid_candidates = np.flatnonzero(self.asset.part_mask(("face",)))
        skin_pos = self.neutral[lid_candidates]
        for part in ("eyeball_left", "eyeball_right"):
            if part in self.asset.part_names:
                ball = np.arange(*self.asset.part_ranges[self.asset.part_names.index(part)])
                centre = self.neutral[ball].mean(axis=0)
                radius = float(np.median(np.linalg.norm(self.neutral[ball] - centre, axis=1)))
                near = (np.linalg.norm(skin_pos - centre, axis=1) < 1.3 * radius) & \
                    (skin_pos[:, 2] > centre[2])
                if ball.size and near.any():
                    self.eyes.append((ball, lid_candidates[near]))
        pos = np.full(n, -1, np.int64)
        pos[other] = np.arange(other.size)
        self.rigid = []
        for group in RIGID_GROUPS:
            mask = self.asset.part_mask(group)
            rows = pos[mask & (pos >= 0)]
            if rows.size:
                self.rigid.append(rows)

    # -- the completion -------------------------------------------------------
    def complete(self, face, target=None, to_target: Similarity | None = None, *,
                 tau: float | None = None) -> CompletedHead:
        """Complete ``face`` (n_face, 3), model frame (mm), to the whole head.

        Parameters
        ----------
        face : ndarray (n_face, 3)
            The fitted face on the model's template, model frame, mm.
        target : ScanTarget, optional
            The scan the fit used; without it the head is the most likely one
            given the face alone.
        to_target : Similarity
            Model frame -> the target's frame.
        tau : float
            Truncation distance in the target's frame (the fit's, converted by
            :class:`~shapespace.fitting.truncation.Truncation`); needed with a
            ``target`` only.
        """
        import time
        if target is not None and tau is None:
            raise ValueError("complete(): a target needs its truncation distance tau")
        t0 = time.perf_counter()
        st = self.settings
        face = np.asarray(face, dtype=np.float64)
        nf = self.neutral[self.face]
        to_asset = fit_similarity(face, nf, scale=False)
        w = np.zeros(self.k)
        rows, q, qn = np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
        sel = np.zeros(0, np.int64)
        data_gram = _SelectedGram(self.md)
        face_weight = np.ones(len(self.face))
        for it in range(max(1, st.iterations)):
            face_a = to_asset.apply(face)
            gram, rhs = self._face_system(face_a - nf, face_weight)
            gram = gram + st.ridge * np.eye(self.k)
            if rows.size:
                gram = gram + st.beta * data_gram.update(sel)
                mb = self.md[sel].reshape(-1, self.k)
                rhs = rhs + st.beta * mb.T @ (q - self.neutral[rows]).ravel()
            w = scipy.linalg.solve(gram, rhs, assume_a="pos")
            head_face = nf + (self.mf @ w).reshape(-1, 3)
            # robust: face vertices the identity modes cannot follow (a fit's stray rim) count less
            if st.robust > 0:      # Huber: full weight up to `robust` mm, robust / r beyond
                r = np.sqrt(((to_asset.apply(face) - head_face) ** 2).sum(axis=1))
                face_weight = np.minimum(1.0, st.robust / np.maximum(r, 1e-12))
            to_asset = fit_similarity(face, head_face, weights=face_weight, scale=False)
            if target is not None:
                skin_a = self.neutral[self.data] + self.md @ w
                sel, q, qn = self._covered(skin_a, self.data, target, to_target, to_asset, tau)
                rows = self.data[sel]
        head = self.identity_head(w)
        face_a = to_asset.apply(face)
        d_face = face_a - head[self.face]
        detail, solver = self._detail_field(head, d_face, rows, q, qn)
        out = head.copy()
        out[self.face] = face_a
        out[self.free] += detail[self.free]
        out[self.other] += self._follow(detail)[self.other]
        self._seat_eyeballs(out, head)
        vertices = to_asset.inverse().apply(out)
        vertices[self.face] = face
        info = {"covered_skin_vertices": int(rows.size), "skin_vertices_beyond_face": int(self.data.size),
                "seconds": time.perf_counter() - t0}
        info.update(seam_measure(self.asset, out, head))
        return CompletedHead(vertices, to_asset, w, info, solver)

    def identity_head(self, weights) -> np.ndarray:
        """The head ``neutral + sum_k w_k mode_k`` (N, 3), asset frame, mm."""
        return self.neutral + (np.asarray(weights, dtype=np.float32) @ self.modes_flat).reshape(-1, 3)

    def _face_system(self, residual, weight):
        """Normal equations ``(M_f^T W M_f, M_f^T W r)`` of the face term, per-vertex weights ``weight``.

        Most weights are near 1, so the Gram matrix is the precomputed one minus the few
        vertices that weigh noticeably less.
        """
        gram = self.face_gram
        low = np.flatnonzero(weight < 0.98)
        if low.size:
            m = self.mf.reshape(-1, 3, self.k)[low].reshape(-1, self.k)
            gram = gram - m.T @ (m * np.repeat(1.0 - weight[low], 3)[:, None])
        rhs = self.mf.T @ (residual * weight[:, None]).ravel()
        return gram, rhs

    def _covered(self, skin_a, rows, target, to_target, to_asset, tau):
        """Skin vertices (asset frame ``skin_a``) with a scan point within tau facing the same way.

        Returns the covered positions in ``rows``, their scan points and scan normals in the asset frame.
        """
        from_asset = to_target.compose(to_asset.inverse())
        x = from_asset.apply(skin_a)
        d2, idx = target.nearest(x, bound=tau)
        inside = np.isfinite(d2) & (d2 < tau * tau)
        idx = idx[inside]
        normals_t = from_asset.apply_vectors(self.neutral_normals[rows[inside]])
        scan_n = target.normals_at(idx)
        ok = np.abs(np.einsum("ij,ij->i", normals_t, scan_n)) >= self.settings.normal_cos
        # the scan must lie under the vertex, not beside it: a nearest point on the scan's
        # border (a face-only scan seen from the scalp) is offset sideways, and is no data
        offset = target.points[idx] - x[inside]
        along = np.einsum("ij,ij->i", offset, scan_n)
        sideways = np.linalg.norm(offset - along[:, None] * scan_n, axis=1)
        ok &= sideways <= self.settings.sideways * tau
        back = from_asset.inverse()
        q = back.apply(target.points[idx[ok]])
        qn = back.apply_vectors(scan_n[ok])
        return np.flatnonzero(inside)[ok], q, qn

    def _detail_field(self, head, d_face, rows, q, qn):
        """The smooth skin field (N, 3) equal to ``d_face`` on the face, pulled onto the scan elsewhere."""
        st = self.settings
        nfree = len(self.free)
        gamma = np.zeros(nfree)
        rhs = -st.alpha * (self.l_fn @ d_face)
        if rows.size:
            pos = self.free_pos[rows]
            # point-to-plane: only the part of the residual along the scan normal
            along = np.einsum("ij,ij->i", q - head[rows], qn)[:, None] * qn
            gamma[pos] = st.gamma
            rhs[pos] += st.gamma * along
        a = (st.alpha * self.l_ff + sp.diags(st.screen + gamma)).tocsc()
        solver = splu(a)
        field_ = np.zeros((self.asset.n_vertices, 3))
        field_[self.face] = d_face
        field_[self.free] = solver.solve(rhs)
        return field_, (solver, gamma)

    def _seat_eyeballs(self, out, reference, rounds: int = 3) -> None:
        """Move each eyeball back until no lid vertex is closer to it than in ``reference``.

        The lids follow the fit's detail, the eyeball one translation; where a lid came
        nearer the eyeball's centre than in the identity-mode head ``reference`` (the
        eyeball would show through it), the eyeball moves back along the line from its
        lids to its centre by the largest such difference. In place, asset frame.
        """
        for ball, lids in self.eyes:
            ref_margin = np.linalg.norm(reference[lids] - reference[ball].mean(axis=0), axis=1)
            for _ in range(rounds):
                centre = out[ball].mean(axis=0)
                margin = np.linalg.norm(out[lids] - centre, axis=1)
                need = float(np.max(ref_margin - margin))
                if need <= 1e-3:
                    break
                back = centre - out[lids].mean(axis=0)
                back /= max(float(np.linalg.norm(back)), 1e-12)
                out[ball] += need * back

    def _follow(self, detail) -> np.ndarray:
        """The skin field carried onto the separate meshes (N, 3): interpolated, rigid groups translated."""
        out = np.zeros_like(detail)
        moved = np.einsum("ik,ikj->ij", self.other_w, detail[self.other_nbrs])
        for rows in self.rigid:
            moved[rows] = moved[rows].mean(axis=0)
        out[self.other] = moved
        return out

    def complete_delta(self, done: CompletedHead, delta_face) -> np.ndarray:
        """How the completed head moves (N, 3, model frame) when the face moves by ``delta_face``.

        The linearisation of :meth:`complete` at ``done`` with its covered
        skin fixed: a face-only shape key (a PCA component) becomes a whole-head one.
        """
        st = self.settings
        dfa = done.to_asset.apply_vectors(np.asarray(delta_face, dtype=np.float64))
        gram = self.face_gram + st.ridge * np.eye(self.k)
        solver, gamma = done._solver
        rows = self.free[gamma > 0]
        if rows.size:
            mb = self.md[self.data_pos[rows]].reshape(-1, self.k)
            gram = gram + st.beta * mb.T @ mb
        dw = scipy.linalg.solve(gram, self.mf.T @ dfa.ravel(), assume_a="pos")
        dh = (dw.astype(np.float32) @ self.modes_flat).reshape(-1, 3).astype(np.float64)
        rhs = -st.alpha * (self.l_fn @ (dfa - dh[self.face]))
        rhs -= gamma[:, None] * dh[self.free]
        field_ = np.zeros_like(dh)
        field_[self.face] = dfa - dh[self.face]
        field_[self.free] = solver.solve(rhs)
        out = dh + field_
        out[self.face] = dfa
        out[self.other] = dh[self.other] + self._follow(field_)[self.other]
        return done.to_asset.inverse().apply_vectors(out)


class _SelectedGram:
    """``M_S^T M_S`` of the rows ``S`` of per-vertex blocks ``M`` (n, 3, K), updated as ``S`` changes.

    Between re-linearisations only a few vertices enter or leave the covered
    set, so adding and removing their blocks costs far less than recomputing.
    """

    def __init__(self, blocks):
        self.blocks = blocks
        self.mask = np.zeros(blocks.shape[0], bool)
        self.gram = np.zeros((blocks.shape[2], blocks.shape[2]))

    def update(self, selected) -> np.ndarray:
        new = np.zeros_like(self.mask)
        new[selected] = True
        for rows, sign in ((np.flatnonzero(new & ~self.mask), 1.0), (np.flatnonzero(self.mask & ~new), -1.0)):
            if rows.size:
                m = self.blocks[rows].reshape(-1, self.blocks.shape[2])
                self.gram += sign * (m.T @ m)
        self.mask = new
        return self.gram


def completer_for(asset: HeadAsset) -> HeadCompleter:
    """The asset's :class:`HeadCompleter`, built on first use and kept with the asset."""
    c = getattr(asset, "_completer", None)
    if c is None:
        c = HeadCompleter(asset)
        object.__setattr__(asset, "_completer", c)
    return c


def vertex_normals(vertices, asset: HeadAsset) -> np.ndarray:
    """Area-weighted unit vertex normals (N, 3) of the head's polygons (fan-split)."""
    tri = asset.triangles()
    v = np.asarray(vertices, dtype=np.float64)
    cross = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
    normals = np.zeros_like(v)
    for c in range(3):
        np.add.at(normals, tri[:, c], cross)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)


def boundary_edges(asset: HeadAsset) -> np.ndarray:
    """Edges (E, 2) from a face vertex to a skin vertex outside the face: the face's rim."""
    i, j = asset.polygon_edges()
    is_face = np.zeros(asset.n_vertices, bool)
    is_face[asset.face_vertices] = True
    skin = asset.part_mask(SKIN_PARTS)
    cross = is_face[i] & ~is_face[j] & skin[j]
    e = np.sort(np.stack([i[cross], j[cross]], axis=1), axis=1)
    return np.unique(e, axis=0)


def seam_measure(asset: HeadAsset, head, reference) -> dict:
    """How much the completion bends edges at the face's rim, against the rest of the face.

    For each edge, the change of its vector between ``reference`` (the
    identity-mode head, which has no seam by construction) and ``head`` (the
    completed one), in mm. A seam shows as rim edges changing far more than
    the edges inside the face.

    Returns
    -------
    dict
        ``seam_rim_edge_change_mm`` (median and max over the rim's edges) and
        ``seam_face_edge_change_mm`` (the same inside the narrow face).
    """
    head = np.asarray(head, dtype=np.float64)
    reference = np.asarray(reference, dtype=np.float64)
    rim = boundary_edges(asset)
    tri = asset.triangles()
    fe = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    is_face = np.zeros(asset.n_vertices, bool)
    is_face[asset.face_vertices] = True
    fe = fe[is_face[fe[:, 0]] & is_face[fe[:, 1]]]

    def change(e):
        if len(e) == 0:
            return {"median": None, "max": None}
        c = np.linalg.norm((head[e[:, 1]] - head[e[:, 0]]) - (reference[e[:, 1]] - reference[e[:, 0]]), axis=1)
        return {"median": float(np.median(c)), "max": float(c.max())}

    return {"seam_rim_edge_change_mm": change(rim), "seam_face_edge_change_mm": change(fe)}
