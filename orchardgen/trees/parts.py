"""Pruning ground truth from the cylinder model: parts, cut points, and the part, cylinder and radius each
tree pixel shows (numpy only).

A **part** is the set of a tree's cylinders that share a ``part`` name and a kind (so a part's kind is the
class of every pixel it shows). Parts are numbered 1, 2, ... in the order their first cylinder appears in
the tree file; the id is the same in every frame of the tree. A part's **root** is its first cylinder
whose parent lies in another part (or has none); its **parent part** is that parent's part.

**Cut point** of a branch or spur: the centre of the part's base where it leaves its parent, i.e. the
first point along the part's chain of cylinders (from the root's start, following the part's own
children) where it leaves the solid of its parent part's cylinders: on the parent's surface. A part
that starts outside its parent has its start as cut point (nothing to leave); one that never leaves it
(buried) also its start. ``base_radius`` is the part's radius there (interpolated along the root's
taper); ``length`` the part's axis length beyond the cut point (all its cylinders, less the stretch of
the chain inside the parent).

**Per pixel** (:func:`frame_truth`): each tree pixel's surface point, back-projected from its depth
(the same un-antialiased sample as depth and labels, through the pixel centre), is matched to the
closest surface of the tree's cylinders *of the pixel's class* (a uniform grid over the cylinders finds
the candidates; distance = to the closed frustum's surface: side and caps). The pixel gets that
cylinder (``cylinder_ids`` = 1 + its row in the tree file, 0 elsewhere), its part (``part_ids``, 0
elsewhere) and the cylinder's radius at the point's axial position (``radius``, metres, 0 elsewhere).
Because candidates are restricted to the pixel's label class, a pixel's part kind always equals its
label.

**Visible cut point**: in front of the camera, its nearest pixel inside the frame shows the part itself
or its parent part, and the depth there agrees with the cut point's own depth: within ``2·base_radius +
one pixel's footprint + 2 mm`` where the pixel shows the part (its own thickness lies in front of the cut
point), within ``two pixels' footprint + 2 mm`` where it shows the parent (whose surface holds the cut
point; a cut point on the parent's far side is hidden by the parent).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from orchardgen.trees.model import KIND_NAMES, Tree
from orchardgen.vocab import PIXEL_MAPS

#: Extra room around each cylinder's box in the grid (the mesh lies within the true cylinder; depth noise).
MARGIN = 0.002
#: Tolerance added to a cut point's depth test (see the module docstring).
CUT_DEPTH_SLACK = 0.002


# ----------------------------------------------------------------------------------------- geometry


def signed_distance(points: np.ndarray, a: np.ndarray, u: np.ndarray, L: np.ndarray, r0: np.ndarray,
                    r1: np.ndarray) -> np.ndarray:
    """Signed distance of points to closed frusta, pairwise: points (m, 3) against cylinders given by start
    ``a`` (c, 3), unit axis ``u`` (c, 3), length ``L`` (c,) and end radii → (m, c); negative inside. Exact
    for straight cylinders; for tapered ones the radial gap at the point's axial position."""
    w = points[:, None, :] - a[None]
    ta = np.einsum("mck,ck->mc", w, u)
    d = np.linalg.norm(w - ta[..., None] * u[None], axis=2)
    return _sdf(ta, d, L[None], r0[None], r1[None])


def _sdf(ta, d, L, r0, r1):
    tc = np.clip(ta / L, 0.0, 1.0)
    q = d - (r0 + tc * (r1 - r0))
    e = np.maximum(-ta, ta - L)
    outside = np.hypot(np.maximum(q, 0.0), np.maximum(e, 0.0))
    return np.where((q > 0) | (e > 0), outside, np.maximum(q, e))


def radius_at(tree: Tree, rows: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The radius of cylinders ``rows`` at the axial position of ``points`` (tree frame), clamped to the ends."""
    a, b = tree.start[rows], tree.end[rows]
    ab = b - a
    t = np.clip(np.einsum("nk,nk->n", points - a, ab) / np.einsum("nk,nk->n", ab, ab), 0.0, 1.0)
    return tree.radius_start[rows] + t * (tree.radius_end[rows] - tree.radius_start[rows])


# -------------------------------------------------------------------------------------------- parts


@dataclass
class Parts:
    """The parts of a tree (index ``i`` = part id ``i + 1``)."""

    names: list[str]
    kinds: list[str]
    parent: np.ndarray  # (P,) parent part index, -1 for none
    root: np.ndarray  # (P,) row of the root cylinder
    of_row: np.ndarray  # (n,) part index of each cylinder row
    cut: np.ndarray  # (P, 3) cut point, tree frame; NaN for parts without a parent
    base_radius: np.ndarray  # (P,) metres
    length: np.ndarray  # (P,) metres

    def __len__(self) -> int:
        return len(self.names)


def parts_of(tree: Tree) -> Parts:
    """The tree's parts with their parents, cut points, base radii and lengths (tree frame)."""
    n = len(tree)
    key_index: dict[tuple[str, int], int] = {}
    of_row = np.empty(n, dtype=np.int64)
    names, kinds = [], []
    for i in range(n):
        key = (tree.part[i], int(tree.kind[i]))
        if key not in key_index:
            key_index[key] = len(names)
            names.append(key[0])
            kinds.append(KIND_NAMES[key[1]])
        of_row[i] = key_index[key]
    P = len(names)
    root = np.full(P, -1, dtype=np.int64)
    next_in_part: dict[int, int] = {}
    for i in range(n):
        p, q = of_row[i], int(tree.parent[i])
        if q >= 0 and of_row[q] == p:
            next_in_part.setdefault(q, i)
        elif root[p] < 0:
            root[p] = i
    for p in np.flatnonzero(root < 0):  # a part whose every cylinder hangs from the part itself (cannot be)
        root[p] = int(np.flatnonzero(of_row == p)[0])
    parent = np.array([of_row[tree.parent[r]] if tree.parent[r] >= 0 else -1 for r in root], dtype=np.int64)

    lengths = tree.lengths
    total = np.bincount(of_row, weights=lengths, minlength=P)
    axis = (tree.end - tree.start) / lengths[:, None]
    cut = np.full((P, 3), np.nan)
    base_radius = tree.radius_start[root].copy()
    length = total.copy()
    rows_of = [np.flatnonzero(of_row == p) for p in range(P)]
    brackets = []  # (part, candidate rows, inside point, outside point, s and radius at both)
    for p in np.flatnonzero(parent >= 0):
        chain = [int(root[p])]
        while chain[-1] in next_in_part and len(chain) <= n:
            chain.append(next_in_part[chain[-1]])
        found = _bracket(tree, axis, lengths, chain, rows_of[parent[p]])
        if found is None:  # starts outside its parent, or never leaves it: the start
            cut[p] = tree.start[chain[0]]
        else:
            brackets.append((p, *found))
    if brackets:
        _bisect(tree, axis, lengths, brackets, cut, base_radius, length, total)
    return Parts(names=names, kinds=kinds, parent=parent, root=root, of_row=of_row, cut=cut,
                 base_radius=base_radius, length=length)


def _bracket(tree: Tree, axis, lengths, chain: list[int], parent_rows: np.ndarray):
    """A stretch of the chain of cylinders ``chain`` (at most a quarter of the parent's thinnest radius
    long) over which it first leaves the solid of the cylinders ``parent_rows``: (nearby parent rows,
    point inside, point outside, (s, radius) inside, (s, radius) outside); None when the chain starts
    outside the parent or never leaves it."""
    a0 = tree.start[chain[0]]
    rp = np.maximum(tree.radius_start[parent_rows], tree.radius_end[parent_rows])
    near = _segment_distance(a0, tree.start[parent_rows], tree.end[parent_rows]) <= 9 * float(rp.max()) + 0.05
    rows = parent_rows[near] if near.any() else parent_rows
    A, U, Lc = tree.start[rows], axis[rows], lengths[rows]
    R0, R1 = tree.radius_start[rows], tree.radius_end[rows]

    def sdf(pts):
        return signed_distance(pts, A, U, Lc, R0, R1).min(axis=1)

    if sdf(a0[None])[0] > 1e-9:  # starts outside its parent (0: on a cap shared by two parent cylinders)
        return None
    ch = np.asarray(chain)
    seg_len = lengths[ch]
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])

    def at(s):
        k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(ch) - 1)
        off = s - cum[k]
        frac = np.clip(off / seg_len[k], 0.0, 1.0)
        r = ch[k]
        return tree.start[r] + off[:, None] * axis[r], tree.radius_start[r] + frac * (tree.radius_end[r] - tree.radius_start[r])

    step = max(float(min(R0.min(), R1.min())) / 4, 2e-4)
    s_prev = 0.0
    for lo in np.arange(0.0, cum[-1], 64 * step):
        s = np.minimum(lo + step * np.arange(1, 65), cum[-1])
        pts, rad = at(s)
        out = np.flatnonzero(sdf(pts) >= 0)
        if out.size:
            k = int(out[0])
            s_in = float(s[k - 1]) if k > 0 else s_prev
            p_in, r_in = at(np.array([s_in]))
            return rows, p_in[0], pts[k], (s_in, float(r_in[0])), (float(s[k]), float(rad[k]))
        s_prev = float(s[-1])
    return None


def _bisect(tree: Tree, axis, lengths, brackets, cut, base_radius, length, total) -> None:
    """Bisect every bracket at once (on the straight stretch between its two points) to the point where
    it leaves its parent; fill in cut point, base radius and length."""
    C = max(len(b[1]) for b in brackets)
    n = len(brackets)
    rows = np.zeros((n, C), dtype=np.int64)
    valid = np.zeros((n, C), dtype=bool)
    for i, b in enumerate(brackets):
        rows[i, :len(b[1])] = b[1]
        valid[i, :len(b[1])] = True
    p_in = np.array([b[2] for b in brackets])
    p_out = np.array([b[3] for b in brackets])
    A, U, Lc = tree.start[rows], axis[rows], lengths[rows]
    R0, R1 = tree.radius_start[rows], tree.radius_end[rows]

    def sdf(pts):
        w = pts[:, None, :] - A
        ta = np.einsum("nck,nck->nc", w, U)
        d = np.linalg.norm(w - ta[..., None] * U, axis=2)
        return np.where(valid, _sdf(ta, d, Lc, R0, R1), np.inf).min(axis=1)

    lo, hi = np.zeros(n), np.ones(n)
    for _ in range(40):  # to well under a micrometre
        mid = 0.5 * (lo + hi)
        outside = sdf(p_in + mid[:, None] * (p_out - p_in)) >= 0
        hi = np.where(outside, mid, hi)
        lo = np.where(outside, lo, mid)
    for i, b in enumerate(brackets):
        p, (s0, r0), (s1, r1) = b[0], b[4], b[5]
        cut[p] = p_in[i] + hi[i] * (p_out[i] - p_in[i])
        base_radius[p] = r0 + hi[i] * (r1 - r0)
        length[p] = max(total[p] - (s0 + hi[i] * (s1 - s0)), 0.0)


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(((p - a) * ab).sum(1) / (ab * ab).sum(1), 0.0, 1.0)
    return np.linalg.norm(a + t[:, None] * ab - p, axis=1)


# --------------------------------------------------------------------------------------- the index


class _Grid:
    """A uniform grid over some cylinders: each cell lists the cylinders whose (grown) solid may reach it."""

    def __init__(self, tree: Tree, rows: np.ndarray, cell: float):
        self.rows = rows
        a, b = tree.start[rows], tree.end[rows]
        rmax = np.maximum(tree.radius_start[rows], tree.radius_end[rows]) + MARGIN
        lo_c = np.minimum(a, b) - rmax[:, None]
        hi_c = np.maximum(a, b) + rmax[:, None]
        self.origin = lo_c.min(axis=0)
        self.cell = cell
        self.shape = np.floor((hi_c.max(axis=0) - self.origin) / cell).astype(np.int64) + 1
        i0 = np.floor((lo_c - self.origin) / cell).astype(np.int64)
        i1 = np.floor((hi_c - self.origin) / cell).astype(np.int64)
        dims = i1 - i0 + 1
        counts = dims.prod(axis=1)
        owner = np.repeat(np.arange(len(rows)), counts)
        local = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
        dy, dz = dims[owner, 1], dims[owner, 2]
        ijk = i0[owner] + np.stack([local // (dy * dz), (local // dz) % dy, local % dz], axis=1)
        # Drop cells that the cylinder cannot reach: cell centre farther than half a cell diagonal + radius.
        centre = self.origin + (ijk + 0.5) * cell
        keep = _pairwise_segment_distance(centre, a[owner], b[owner]) <= rmax[owner] + cell * np.sqrt(3) / 2
        owner, ijk = owner[keep], ijk[keep]
        keys = self._key(ijk)
        order = np.argsort(keys, kind="stable")
        self.keys, self.owner = keys[order], owner[order]
        ncells = int(np.prod(self.shape))
        self.dense = ncells <= 8_000_000  # a start/count per cell: one lookup per point
        if self.dense:
            self.count = np.bincount(self.keys, minlength=ncells).astype(np.int32)
            self.first = (np.cumsum(self.count) - self.count).astype(np.int64)

    def _key(self, ijk: np.ndarray) -> np.ndarray:
        nx, ny, nz = self.shape
        return (ijk[:, 0] * ny + ijk[:, 1]) * nz + ijk[:, 2]

    def candidates(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(point index, local cylinder index) pairs, grouped by point in ascending order."""
        ijk = np.floor((points - self.origin) / self.cell).astype(np.int64)
        inside = np.all((ijk >= 0) & (ijk < self.shape), axis=1)
        keys = self._key(np.where(inside[:, None], ijk, 0))
        if self.dense:
            lo = self.first[keys]
            n = np.where(inside, self.count[keys], 0)
        else:
            lo = np.searchsorted(self.keys, keys, side="left")
            n = np.where(inside, np.searchsorted(self.keys, keys, side="right") - lo, 0)
        pidx = np.repeat(np.arange(len(points)), n)
        entry = np.repeat(lo - (np.cumsum(n) - n), n) + np.arange(int(n.sum()))
        return pidx, self.owner[entry]


def _pairwise_segment_distance(p, a, b):
    ab = b - a
    t = np.clip(np.einsum("nk,nk->n", p - a, ab) / np.einsum("nk,nk->n", ab, ab), 0.0, 1.0)
    return np.linalg.norm(a + t[:, None] * ab - p, axis=1)


class PartIndex:
    """A tree's parts and a per-class grid of its cylinders, built once per tree and scene, for
    :func:`frame_truth`. ``class_of_kind``: the label id each rendered kind has (kinds left out are not
    rendered: no pixel is matched to them)."""

    def __init__(self, tree: Tree, class_of_kind: dict[str, int], cell: float | None = None):
        self.tree = tree
        self.parts = parts_of(tree)
        L = tree.lengths
        self.axis = (tree.end - tree.start) / L[:, None]
        self._packed = np.concatenate([tree.start, self.axis, L[:, None], tree.radius_start[:, None],
                                       tree.radius_end[:, None]], axis=1)
        self.cell = float(cell if cell is not None else np.clip(np.median(L), 0.02, 0.1))
        kind_names = np.array([KIND_NAMES[int(k)] for k in tree.kind])
        self.grids: dict[int, _Grid] = {}
        for cls in sorted(set(class_of_kind.values())):
            kinds = [k for k, c in class_of_kind.items() if c == cls]
            rows = np.flatnonzero(np.isin(kind_names, kinds))
            if rows.size:
                self.grids[int(cls)] = _Grid(tree, rows, self.cell)
        self.classes = tuple(self.grids)

    def match(self, points: np.ndarray, classes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tree-frame surface points (n, 3) and their label classes (n,) → (cylinder row, radius at the
        point, distance to that cylinder's surface); row -1 where the class has no cylinders."""
        n = len(points)
        rows = np.full(n, -1, dtype=np.int64)
        dist = np.full(n, np.inf)
        radius = np.zeros(n)
        for cls, grid in self.grids.items():
            sel = np.flatnonzero(classes == cls)
            if sel.size == 0:
                continue
            pts = points[sel]
            pidx, local = grid.candidates(pts)
            bl, bd, br = self._closest(pts, pidx, local, grid.rows)
            lost = np.flatnonzero(bl < 0)  # no candidate in its cell (not on the tree): all of the class
            for chunk in np.array_split(lost, max(1, lost.size * len(grid.rows) // 1_000_000 + 1)):
                if chunk.size:
                    m = len(grid.rows)
                    l_bl, l_bd, l_br = self._closest(pts[chunk], np.repeat(np.arange(chunk.size), m),
                                                     np.tile(np.arange(m), chunk.size), grid.rows)
                    bl[chunk], bd[chunk], br[chunk] = l_bl, l_bd, l_br
            rows[sel], dist[sel], radius[sel] = grid.rows[bl], bd, br
        return rows, radius, dist

    def _closest(self, pts, pidx, local, grid_rows):
        """Per point, the candidate cylinder whose closed surface is nearest: (local index, distance,
        radius at the point); -1, inf, 0 for points without candidates."""
        n = len(pts)
        best_local = np.full(n, -1, dtype=np.int64)
        best = np.full(n, np.inf)
        radius = np.zeros(n)
        if pidx.size == 0:
            return best_local, best, radius
        c = self._packed[grid_rows[local]]  # start, axis, length, radii: one gather
        w = pts[pidx] - c[:, 0:3]
        u = c[:, 3:6]
        ta = np.einsum("nk,nk->n", w, u)
        perp = w - ta[:, None] * u
        d = np.sqrt(np.einsum("nk,nk->n", perp, perp))
        L, r0, r1 = c[:, 6], c[:, 7], c[:, 8]
        dd = np.abs(_sdf(ta, d, L, r0, r1))
        # pidx is grouped in ascending order: each group's minimum, then its first pair at that minimum.
        starts = np.flatnonzero(np.r_[True, pidx[1:] != pidx[:-1]])
        at_min = np.flatnonzero(dd == np.minimum.reduceat(dd, starts)[np.cumsum(np.r_[False, pidx[1:] != pidx[:-1]])])
        pick = at_min[np.r_[True, pidx[at_min][1:] != pidx[at_min][:-1]]]
        q = pidx[pick]
        best_local[q], best[q] = local[pick], dd[pick]
        tc = np.clip(ta[pick] / L[pick], 0.0, 1.0)
        radius[q] = r0[pick] + tc * (r1[pick] - r0[pick])
        return best_local, best, radius


# ------------------------------------------------------------------------------------------- frames


@dataclass
class FrameTruth:
    """One frame's pruning ground truth."""

    part_ids: np.ndarray  # (H, W) int32, 0 = no tree part
    cylinder_ids: np.ndarray  # (H, W) int32, 1 + cylinder row, 0 elsewhere
    radius: np.ndarray  # (H, W) float32 metres, 0 elsewhere
    parts: list[dict]  # the parts table
    distance: np.ndarray  # (n,) surface distance of each matched pixel (diagnostics)

    def pixel_maps(self) -> dict[str, np.ndarray]:
        """The per-pixel maps by name (:data:`orchardgen.vocab.PIXEL_MAPS`: what a frame's ``.parts.exr`` holds)."""
        return {m.name: getattr(self, m.name) for m in PIXEL_MAPS}


def _camera_points(depth, mask, K, fish):
    v, u = np.nonzero(mask)
    r = depth[v, u].astype(np.float64)
    if fish is None:
        pc = np.stack([(u - K[0, 2]) / K[0, 0] * r, (v - K[1, 2]) / K[1, 1] * r, r], axis=1)
    else:
        from orchardgen import fisheye

        rays, _ = fisheye.unproject(fish, np.stack([u, v], axis=1).astype(np.float64))
        pc = rays * r[:, None]
    return v, u, pc


def frame_truth(index: PartIndex, depth: np.ndarray, labels: np.ndarray, K: np.ndarray, cam2world: np.ndarray,
                tree_to_world: np.ndarray, fish=None) -> FrameTruth:
    """Per-pixel part ids, cylinder ids and radii, and the parts table, of one frame. ``depth`` is planar z
    for a pinhole camera, range for a fisheye (``fish``: its :class:`orchardgen.fisheye.FisheyeLens`)."""
    H, W = depth.shape
    K = np.asarray(K, dtype=np.float64)
    c2w = np.asarray(cam2world, dtype=np.float64)
    t2w = np.asarray(tree_to_world, dtype=np.float64)
    mask = np.isin(labels, index.classes) & (depth > 0)
    v, u, pc = _camera_points(depth, mask, K, fish)
    cam2tree = np.linalg.inv(t2w) @ c2w
    pts = pc @ cam2tree[:3, :3].T + cam2tree[:3, 3]
    rows, rad, dist = index.match(pts, labels[v, u])
    ok = rows >= 0
    part_ids = np.zeros((H, W), dtype=np.int32)
    cylinder_ids = np.zeros((H, W), dtype=np.int32)
    radius = np.zeros((H, W), dtype=np.float32)
    part_ids[v[ok], u[ok]] = index.parts.of_row[rows[ok]] + 1
    cylinder_ids[v[ok], u[ok]] = rows[ok] + 1
    radius[v[ok], u[ok]] = rad[ok]
    table = parts_table(index.parts, part_ids, depth, K, c2w, t2w, fish)
    return FrameTruth(part_ids, cylinder_ids, radius, table, dist[ok])


def parts_table(parts: Parts, part_ids: np.ndarray, depth: np.ndarray, K: np.ndarray, cam2world: np.ndarray,
                tree_to_world: np.ndarray, fish=None) -> list[dict]:
    """The frame's parts table (see :mod:`orchardgen.dataset.columns`, column ``parts``)."""
    H, W = depth.shape
    P = len(parts)
    pixels = np.bincount(part_ids.ravel(), minlength=P + 1)[1:P + 1]
    has_cut = ~np.isnan(parts.cut[:, 0])
    cw = np.where(has_cut[:, None], parts.cut, 0.0) @ tree_to_world[:3, :3].T + tree_to_world[:3, 3]
    pc = (cw - cam2world[:3, 3]) @ cam2world[:3, :3]
    z = pc[:, 2]
    if fish is None:
        front = z > 1e-9
        uv = np.where(front[:, None], (pc @ K.T)[:, :2] / np.where(front, z, 1.0)[:, None], np.nan)
        zc = z  # the depth map holds planar z
    else:
        from orchardgen import fisheye

        uv, front = fisheye.project(fish, np.where(has_cut[:, None], pc, [[0.0, 0.0, 1.0]]))
        front &= np.linalg.norm(pc, axis=1) > 1e-9
        zc = np.linalg.norm(pc, axis=1)  # the depth map holds range
    front &= has_cut
    iu = np.floor(np.nan_to_num(uv[:, 0], nan=-1.0) + 0.5).astype(np.int64)
    iv = np.floor(np.nan_to_num(uv[:, 1], nan=-1.0) + 0.5).astype(np.int64)
    inside = front & (iu >= 0) & (iu < W) & (iv >= 0) & (iv < H)
    iu_c, iv_c = np.clip(iu, 0, W - 1), np.clip(iv, 0, H - 1)
    d_at = np.where(inside, depth[iv_c, iu_c], 0.0)
    pid_at = np.where(inside, part_ids[iv_c, iu_c], 0)
    footprint = np.abs(zc) / K[0, 0]  # a pixel's size at the cut point's depth
    own = pid_at == np.arange(1, P + 1)
    on_parent = (pid_at == parts.parent + 1) & (parts.parent >= 0)
    tol = np.where(own, 2 * parts.base_radius + footprint, 2 * footprint) + CUT_DEPTH_SLACK
    visible = inside & (d_at > 0) & (own | on_parent) & (np.abs(d_at - zc) <= tol)
    cw_l = np.round(cw, 7).tolist()
    uv_l = np.round(np.nan_to_num(uv), 4).tolist()
    z_l = np.round(z, 7).tolist()
    diam_l = np.round(2 * parts.base_radius, 7).tolist()
    len_l = np.round(parts.length, 7).tolist()
    pix_l, vis_l, cut_l, front_l = pixels.tolist(), visible.tolist(), has_cut.tolist(), front.tolist()
    par_l = (parts.parent + 1).tolist()
    out = []
    for p in range(P):
        cut = cut_l[p]
        out.append({
            "id": p + 1,
            "part": parts.names[p],
            "kind": parts.kinds[p],
            "parent": par_l[p] if par_l[p] > 0 else None,
            "cut_point_world": cw_l[p] if cut else None,
            "cut_point_px": uv_l[p] if cut and front_l[p] else None,
            "cut_point_depth": z_l[p] if cut else None,
            "base_diameter": diam_l[p],
            "length": len_l[p],
            "pixels": pix_l[p],
            "cut_visible": vis_l[p],
        })
    return out
