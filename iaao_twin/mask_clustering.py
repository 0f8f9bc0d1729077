"""View-consistent mask clustering into 3D proposals (pipeline stage 3), after MaskClustering (CVPR 2024).

Every 2D mask of every view is a graph node, represented by the 3D points (a subsample of the state's
point cloud) that fall inside it where that view sees them (projection + depth test). Two nodes are joined
when their view consensus rate is high: of the frames that observe both (see a good part of each node's
points), the fraction in which both fall inside one single mask. Clustering is iterative: first only pairs
seen by many frames and fully consistent may merge (reliable evidence), then the observer and consensus
thresholds drop step by step; merged nodes take the union of their points and their statistics are
recomputed. Final clusters are 3D proposals;
each point takes the proposal most of its masks belong to, so labels agree across views.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from . import neighbours
from .cameras import project
from .capture_format import CaptureState
from .masks import ViewReader

NOT_SEEN = -2  # point outside the view or hidden behind the view's depth
NO_MASK = -1  # point seen, but in no mask


@dataclass
class ClusteringConfig:
    max_points: int = 12000  # points used for the mask graph (a seeded random subsample)
    max_views: int | None = None  # use at most this many views (evenly spaced); None = all
    lookup_size: int = 160  # depth / segment lookups on a grid of about this many pixels (speed)
    depth_tol_rel: float = 0.02  # a projected point is visible when within this fraction of the depth ...
    depth_tol_abs: float = 0.005  # ... or this many metres of the view's depth
    visible_ratio: float = 0.3  # a frame observes a node when it sees this fraction of its points
    contained_ratio: float = 0.8  # a mask contains a node when it holds this fraction of its seen points
    # the iterations: (percentile of the pairs' observer counts a pair needs, consensus rate it needs).
    # Well-observed, fully consistent pairs merge first; the last steps accept majority consensus, since
    # geometric masks split a part in some views that keep it whole in others (a closed door).
    schedule: tuple[tuple[float, float], ...] = (
        (95, 0.9), (85, 0.9), (75, 0.9), (60, 0.9), (45, 0.85), (30, 0.8), (15, 0.75), (0, 0.7), (0, 0.6))
    min_observers: int = 2  # never join on the evidence of fewer frames than this
    min_mask_points: int = 8  # masks holding fewer graph points are ignored
    min_proposal_points: int = 30  # final clusters with fewer graph points are dropped
    min_proposal_views: int = 2  # ... or with masks from fewer views


@dataclass
class Proposals:
    """3D proposals of one state.

    labels : (n,) int, proposal of each input point, -1 = none.
    centroids (k, 3), colors (k, 3) mean colour in [0, 1], color_hists (k, 24) per-channel RGB histograms
    (8 bins each, each channel sums to 1), extents (k, 3) robust PCA extents in metres (5-95 percentile
    spread, descending), point_counts (k,) input points per proposal.
    descriptors (k, 27) = [color_hists, extents]: what association compares.
    view_segments : per used view, (H, W) int32 segment ids of the mask generator (-1 = none);
    segment_proposal : per used view, (n_segments,) proposal of each segment (-1 = dropped).
    """

    labels: np.ndarray
    centroids: np.ndarray
    colors: np.ndarray
    color_hists: np.ndarray
    extents: np.ndarray
    point_counts: np.ndarray
    views: list[int] = field(default_factory=list)
    view_segments: list[np.ndarray] = field(default_factory=list)
    segment_proposal: list[np.ndarray] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(self.point_counts)

    @property
    def descriptors(self) -> np.ndarray:
        return np.concatenate([self.color_hists, self.extents], axis=1)

    def proposal_image(self, j: int) -> np.ndarray:
        """(H, W) int32 proposal id per pixel of the j-th used view (self.views[j]), -1 = none."""
        seg = self.view_segments[j].astype(np.int64)
        lut = np.append(self.segment_proposal[j], -1)  # index -1 -> -1
        return lut[np.where(seg >= 0, seg, len(lut) - 1)].astype(np.int32)


@dataclass
class _Views:
    """Per used view: full-resolution segments, and a strided lookup grid of depth and segments."""

    index: list[int]
    segments: np.ndarray  # (F, H, W) int32 segment ids of the used views
    lookup_depth: list[np.ndarray]
    lookup_seg: list[np.ndarray]
    mask_offset: np.ndarray  # (F + 1,) global id of each view's first mask; last = total
    stride: int


def build_proposals(state: CaptureState, points_world: np.ndarray, point_view: np.ndarray,
                    point_pixel: np.ndarray, colors: np.ndarray, mask_generator, seed: int = 0,
                    config: ClusteringConfig | None = None, progress: bool = False, images=None) -> Proposals:
    """Cluster the per-view masks of one state into 3D proposals.

    points_world : (n, 3) the state's object points (world frame).
    point_view : (n,) int, view each point was back-projected from (-1 = unknown).
    point_pixel : (n,) int, its flattened pixel index in that view (row * W + col).
    colors : (n, 3) float in [0, 1] (or 0-255, detected).
    mask_generator : a masks.MaskGenerator.
    images : optional views already in memory (see masks.ViewReader), else read from the files.
    """
    cfg = config or ClusteringConfig()
    P = np.asarray(points_world, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError("points_world must be (n, 3)")
    n = len(P)
    point_view = np.asarray(point_view, dtype=np.int64).reshape(n)
    point_pixel = np.asarray(point_pixel, dtype=np.int64).reshape(n)
    colors = np.asarray(colors, dtype=np.float64).reshape(n, 3)
    if colors.size and colors.max() > 1.5:
        colors = colors / 255.0
    t0 = time.perf_counter()
    views = _segment_views(state, ViewReader(state, images), mask_generator, cfg, progress)
    t1 = time.perf_counter()
    rng = np.random.default_rng(seed)
    sub = np.sort(rng.choice(n, cfg.max_points, replace=False)) if n > cfg.max_points else np.arange(n)
    M = _point_masks(state, views, P[sub], point_view[sub], point_pixel[sub], cfg)
    members, node_points = _cluster(M, views, cfg)
    mask_prop, n_prop = _proposals_from_clusters(members, node_points, views, cfg)
    sub_labels = _vote_labels(M, mask_prop)
    own = _own_mask_labels(views, mask_prop, point_view, point_pixel, state.w)
    labels = _spread_labels(P, own, sub, sub_labels)
    t2 = time.perf_counter()
    props = _describe(P, colors, labels, n_prop, seed)
    props.views = views.index
    props.view_segments = list(views.segments)
    props.segment_proposal = [mask_prop[views.mask_offset[j]:views.mask_offset[j + 1]]
                              for j in range(len(views.index))]
    props.timings = {"masks_s": t1 - t0, "clustering_s": t2 - t1, "describe_s": time.perf_counter() - t2}
    return props


def _segment_views(state: CaptureState, reader: ViewReader, gen, cfg: ClusteringConfig, progress: bool
                   ) -> _Views:
    from tqdm import tqdm

    F = len(state.frames)
    if cfg.max_views is not None and F > cfg.max_views:
        index = sorted({int(round(x)) for x in np.linspace(0, F - 1, cfg.max_views)})
    else:
        index = list(range(F))
    s = max(1, int(np.ceil(max(state.w, state.h) / cfg.lookup_size)))
    rows, cols = np.arange(s // 2, state.h, s), np.arange(s // 2, state.w, s)
    segs = np.empty((len(index), state.h, state.w), dtype=np.int32)
    depths, lsegs, counts = [], [], []
    for j, i in enumerate(tqdm(index, desc=f"masks {state.name}", disable=not progress, leave=False)):
        depth = reader.depth_m(i)
        seg = np.asarray(gen(reader.rgb(i), depth, state.K_cv, reader.mask(i)), dtype=np.int32)
        if seg.shape != depth.shape:
            raise ValueError(f"mask generator returned {seg.shape} for a {depth.shape} view")
        seg = _compact(seg)
        segs[j] = seg
        depths.append(depth[np.ix_(rows, cols)])
        lsegs.append(seg[np.ix_(rows, cols)])
        counts.append(int(seg.max(initial=-1)) + 1)
    offset = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return _Views(index, segs, depths, lsegs, offset, s)


def _compact(seg: np.ndarray) -> np.ndarray:
    """Renumber segment ids to 0..k-1, -1 stays (generators may return any non-negative ids).

    A lookup table over the id range: O(pixels), unlike np.unique's sort."""
    seg = np.asarray(seg)
    ok = seg >= 0
    if not ok.any():
        return np.full(seg.shape, -1, dtype=np.int32)
    present = np.bincount(seg[ok].ravel()) > 0
    lut = np.full(len(present) + 1, -1, dtype=np.int32)
    lut[:-1][present] = np.arange(int(present.sum()), dtype=np.int32)
    return lut[np.where(ok, seg, len(present))]


def _point_masks(state, views: _Views, P, pview, ppix, cfg) -> np.ndarray:
    """(p, F) int64: global mask id of each point in each used view, NO_MASK or NOT_SEEN."""
    s = views.stride
    M = np.full((len(P), len(views.index)), NOT_SEEN, dtype=np.int64)
    for j, i in enumerate(views.index):
        uv, z = project(P, state.K_cv, state.frames[i].T_world_cam_gl)
        d, lseg = views.lookup_depth[j], views.lookup_seg[j]
        with np.errstate(invalid="ignore"):
            c = np.floor(uv[:, 0] / s).astype(np.int64, copy=False)
            r = np.floor(uv[:, 1] / s).astype(np.int64, copy=False)
        inside = (z > 0) & (r >= 0) & (r < d.shape[0]) & (c >= 0) & (c < d.shape[1])
        r, c = np.where(inside, r, 0), np.where(inside, c, 0)
        dv = d[r, c]
        seen = inside & (dv > 0) & (np.abs(z - dv) < np.maximum(cfg.depth_tol_abs, cfg.depth_tol_rel * dv))
        seg = lseg[r, c]
        M[:, j] = np.where(seen, np.where(seg >= 0, seg + views.mask_offset[j], NO_MASK), NOT_SEEN)
        # a point is always seen in its own view, at its own pixel (voxel averaging may have moved it)
        own = pview == i
        if own.any():
            vv, uu = np.divmod(ppix[own], state.w)
            sg = views.segments[j][vv, uu].astype(np.int64)
            M[own, j] = np.where(sg >= 0, sg + views.mask_offset[j], NO_MASK)
    return M


def _incidence(M: np.ndarray, n_masks: int) -> sparse.csr_matrix:
    """(n_masks, p) 0/1 sparse: mask m holds point p."""
    p_idx, f_idx = np.nonzero(M >= 0)
    m_idx = M[p_idx, f_idx]
    return sparse.csr_matrix((np.ones(len(m_idx), np.float32), (m_idx, p_idx)), shape=(n_masks, len(M)))


def _cluster(M: np.ndarray, views: _Views, cfg: ClusteringConfig):
    """Iterative consensus clustering. Returns (members (n_masks,) node of each mask or -1,
    node_points (k, p) sparse 0/1 point sets of the final nodes)."""
    n_masks = int(views.mask_offset[-1])
    frame_of_mask = np.searchsorted(views.mask_offset, np.arange(n_masks), side="right") - 1
    A_mask = _incidence(M, n_masks)
    sizes = np.asarray(A_mask.sum(axis=1)).ravel()
    keep = np.flatnonzero(sizes >= cfg.min_mask_points)
    members = np.full(n_masks, -1, dtype=np.int64)
    members[keep] = np.arange(len(keep))
    A = A_mask[keep]
    seen = (M != NOT_SEEN).astype(np.float32)
    thresholds, stats = None, None
    for pct, consensus in cfg.schedule:
        if stats is None:  # recomputed only after a merge
            stats = _pair_consensus(A, A_mask, seen, frame_of_mask, len(views.index), cfg)
        pairs, n_obs, rate = stats
        if thresholds is None:
            base = n_obs if len(n_obs) else np.array([cfg.min_observers])
            thresholds = {q: max(cfg.min_observers, float(np.percentile(base, q)))
                          for q, _ in cfg.schedule}
        join = (n_obs >= thresholds[pct]) & (rate >= consensus)
        if not join.any():
            continue
        k = A.shape[0]
        g = sparse.csr_matrix((np.ones(int(join.sum())), (pairs[0][join], pairs[1][join])), shape=(k, k))
        n_comp, comp = connected_components(g, directed=False)
        G = sparse.csr_matrix((np.ones(k), (comp, np.arange(k))), shape=(n_comp, k))
        A = (G @ A).astype(bool).astype(np.float32).tocsr()
        members = np.where(members >= 0, comp[np.maximum(members, 0)], -1)
        stats = None
    return members, A


def _pair_consensus(A, A_mask, seen, frame_of_mask, F, cfg):
    """For node pairs that share points: (pairs (2, q), observer counts (q,), consensus rates (q,))."""
    size = np.asarray(A.sum(axis=1)).ravel()
    V = np.asarray((A @ sparse.csr_matrix(seen)).todense())  # (k, F) seen points per node and frame
    observe = V >= cfg.visible_ratio * np.maximum(size, 1)[:, None]
    container = _containers(A, A_mask, V, frame_of_mask, F, cfg)
    S = sparse.triu(A @ A.T, k=1).tocoo()
    i, j = S.row, S.col
    obs = observe[i] & observe[j]
    support = obs & (container[i] == container[j]) & (container[i] >= 0)
    n_obs = obs.sum(axis=1)
    rate = support.sum(axis=1) / np.maximum(n_obs, 1)
    return (i, j), n_obs, rate


def _containers(A, A_mask, V, frame_of_mask, F, cfg) -> np.ndarray:
    """(k, F) int: the mask of frame f holding >= contained_ratio of node k's seen points, else -1."""
    C = (A @ A_mask.T).tocoo()  # (k, n_masks): node points inside each mask
    node, mask, cnt = C.row, C.col, C.data
    frame = frame_of_mask[mask]
    order = np.lexsort((-cnt, frame, node))  # per (node, frame), the largest count first
    node, mask, cnt, frame = node[order], mask[order], cnt[order], frame[order]
    first = np.ones(len(node), bool)
    first[1:] = (node[1:] != node[:-1]) | (frame[1:] != frame[:-1])
    node, mask, cnt, frame = node[first], mask[first], cnt[first], frame[first]
    out = np.full(V.shape, -1, dtype=np.int64)
    ok = cnt >= cfg.contained_ratio * np.maximum(V[node, frame], 1)
    out[node[ok], frame[ok]] = mask[ok]
    return out


def _proposals_from_clusters(members, node_points, views: _Views, cfg):
    """(n_masks,) proposal of each mask (-1 = none) and the number of proposals, dropping weak clusters."""
    n_masks = len(members)
    frame_of_mask = np.searchsorted(views.mask_offset, np.arange(n_masks), side="right") - 1
    k = node_points.shape[0]
    npts = np.asarray(node_points.sum(axis=1)).ravel()
    nviews = np.zeros(k, dtype=np.int64)
    ok = members >= 0
    if ok.any():
        pairs = np.unique(np.stack([members[ok], frame_of_mask[ok]], 1), axis=0)
        nviews = np.bincount(pairs[:, 0], minlength=k)
    good = (npts >= cfg.min_proposal_points) & (nviews >= cfg.min_proposal_views)
    # number proposals by size, largest first, so ids are stable and readable
    order = np.argsort(-npts * good, kind="stable")[: int(good.sum())]
    new_id = np.full(k + 1, -1, dtype=np.int64)  # the extra entry serves masks of no node
    new_id[order] = np.arange(len(order))
    return np.where(ok, new_id[np.where(ok, members, k)], -1), len(order)


def _vote_labels(M: np.ndarray, mask_prop: np.ndarray) -> np.ndarray:
    """(p,) majority proposal over the masks holding each point, -1 when none votes."""
    p_idx, f_idx = np.nonzero(M >= 0)
    lab = mask_prop[M[p_idx, f_idx]]
    good = lab >= 0
    out = np.full(len(M), -1, dtype=np.int64)
    if not good.any():
        return out
    V = sparse.csr_matrix((np.ones(int(good.sum())), (p_idx[good], lab[good])),
                          shape=(len(M), int(lab.max()) + 1))
    has = np.asarray(V.sum(axis=1)).ravel() > 0
    out[has] = np.asarray(V.argmax(axis=1)).ravel()[has]
    return out


def _own_mask_labels(views: _Views, mask_prop, point_view, point_pixel, W) -> np.ndarray:
    """(n,) proposal of the mask each point was seen in by its own view (-1 = view unused / no proposal).

    This is what makes labels agree with the per-view proposal images."""
    out = np.full(len(point_view), -1, dtype=np.int64)
    lut = np.full(max(int(point_view.max(initial=-1)), max(views.index)) + 2, -1, dtype=np.int64)
    lut[views.index] = np.arange(len(views.index))
    jv = lut[point_view]  # point_view -1 hits the last entry, -1
    sel = np.flatnonzero(jv >= 0)
    if len(sel) == 0:
        return out
    v, u = np.divmod(point_pixel[sel], W)
    seg = views.segments[jv[sel], v, u].astype(np.int64)
    ok = seg >= 0
    out[sel[ok]] = mask_prop[seg[ok] + views.mask_offset[jv[sel[ok]]]]
    return out


def _spread_labels(P: np.ndarray, own: np.ndarray, sub: np.ndarray, sub_labels: np.ndarray) -> np.ndarray:
    """(n,) labels for all points: the own-view mask's proposal where there is one, else the graph
    point's vote, else the nearest labelled graph point's within a few point spacings (or -1)."""
    labels = own.copy()
    fill = labels[sub] < 0
    labels[sub[fill]] = sub_labels[fill]
    src = sub[labels[sub] >= 0]
    rest = np.flatnonzero(labels < 0)
    if len(src) == 0 or len(rest) == 0:
        return labels
    spacing = np.median(cKDTree(P[sub]).query(P[sub], k=2)[0][:, 1]) if len(sub) > 1 else 0.0
    d, nn = neighbours.query(cKDTree(P[src]), P[rest], k=1, distance_upper_bound=max(4.0 * spacing, 1e-9))
    got = np.isfinite(d)
    labels[rest[got]] = labels[src[nn[got]]]
    return labels


def _describe(P, colors, labels, k, seed=0, max_points=200_000) -> Proposals:
    """Per-proposal statistics. Counts use every point; the rest a seeded subsample of at most
    max_points labelled points (n may be millions; means and percentiles of that many are stable)."""
    ok = np.flatnonzero(labels >= 0)
    counts = np.bincount(labels[ok], minlength=k)[:k] if k else np.zeros(0, np.int64)
    rng = np.random.default_rng(seed)
    if len(ok) > max_points:
        ok = np.sort(rng.choice(ok, max_points, replace=False))
    lab, Ps, Cs = labels[ok], P[ok], colors[ok]
    n_sub = np.bincount(lab, minlength=k)[:k]
    denom = np.maximum(n_sub, 1)[:, None]
    cent = np.stack([np.bincount(lab, Ps[:, a], minlength=k)[:k] for a in range(3)], 1) / denom
    col = np.stack([np.bincount(lab, Cs[:, a], minlength=k)[:k] for a in range(3)], 1) / denom
    bins = np.clip((Cs * 8).astype(np.int64), 0, 7)
    hist = np.concatenate([np.bincount(lab * 8 + bins[:, ch], minlength=8 * k)[: 8 * k].reshape(k, 8)
                           for ch in range(3)], axis=1) / denom
    order = np.argsort(lab, kind="stable")
    starts = np.concatenate([[0], np.cumsum(n_sub)])
    ext = np.zeros((k, 3))
    for q in range(k):
        members = order[starts[q]:starts[q + 1]]
        if len(members) > 5000:
            members = rng.choice(members, 5000, replace=False)
        ext[q] = robust_extents(Ps[members])
    return Proposals(labels=labels, centroids=cent, colors=col, color_hists=hist, extents=ext,
                     point_counts=counts)


def robust_extents(pts: np.ndarray) -> np.ndarray:
    """(3,) spread of (n, 3) points along their principal axes (5-95 percentiles), descending."""
    if len(pts) < 4:
        return np.zeros(3)
    X = pts - pts.mean(0)
    _, _, Vt = np.linalg.svd(X, full_matrices=False)
    proj = X @ Vt.T
    e = np.percentile(proj, 95, axis=0) - np.percentile(proj, 5, axis=0)
    return np.sort(e)[::-1]
