"""Cross-state association of 3D proposals (pipeline stage 4).

Proposals of the start and end states are compared by appearance and shape only (a moving part moves, so
position is no cue unless the caller passes a prior alignment): per-channel colour histograms
(Bhattacharyya coefficient), robust PCA extents (size ratios) and the mean FPFH histogram of the
proposal's surface (histogram intersection). The weighted similarities form a score matrix in [0, 1];
the Hungarian method picks the best one-to-one pairing and pairs below `min_score` are dropped, so a
proposal seen in one state only stays unmatched.

A learned feature backend plugs in through `feature_fn(proposals, points) -> (k, d)` features whose cosine
similarity joins the score.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.optimize import linear_sum_assignment

from .joints import transform_points
from .mask_clustering import Proposals
from .part_mesh import import_open3d


@dataclass
class AssociationConfig:
    w_color: float = 0.45
    w_shape: float = 0.30
    w_fpfh: float = 0.25
    w_feature: float = 0.5  # weight of feature_fn's cosine similarity, when given
    w_position: float = 0.3  # weight of the centroid distance term, when a prior alignment is given
    position_scale: float = 0.1  # metres: the position similarity is exp(-distance / scale)
    extent_floor: float = 0.01  # metres added to extents so thin proposals compare sanely
    min_score: float = 0.5  # pairs scoring lower stay unmatched
    fpfh_points: int = 1000  # subsample per proposal for FPFH


def associate(props_start: Proposals, pts_start: np.ndarray, props_end: Proposals, pts_end: np.ndarray,
              config: AssociationConfig | None = None, T_start_from_end: np.ndarray | None = None,
              feature_fn: Callable[[Proposals, np.ndarray], np.ndarray] | None = None, seed: int = 0
              ) -> list[tuple[int, int, float]]:
    """One-to-one matches [(id_start, id_end, score)], sorted by id_start.

    pts_start : (n, 3) the points props_start.labels refers to; pts_end : (m, 3) likewise.
    T_start_from_end : optional (4, 4) prior alignment end -> start; adds a centroid-distance term.
    """
    cfg = config or AssociationConfig()
    S = score_matrix(props_start, pts_start, props_end, pts_end, cfg, T_start_from_end, feature_fn, seed)
    if S.size == 0:
        return []
    rows, cols = linear_sum_assignment(-S)
    return [(int(i), int(j), float(S[i, j])) for i, j in zip(rows, cols) if S[i, j] >= cfg.min_score]


def score_matrix(props_start: Proposals, pts_start: np.ndarray, props_end: Proposals, pts_end: np.ndarray,
                 config: AssociationConfig | None = None, T_start_from_end: np.ndarray | None = None,
                 feature_fn=None, seed: int = 0) -> np.ndarray:
    """(k_start, k_end) similarity in [0, 1] (weighted mean of the terms in the module docstring)."""
    cfg = config or AssociationConfig()
    if props_start.n == 0 or props_end.n == 0:
        return np.zeros((props_start.n, props_end.n))
    terms = [
        (cfg.w_color, color_similarity(props_start.color_hists, props_end.color_hists)),
        (cfg.w_shape, shape_similarity(props_start.extents, props_end.extents, cfg.extent_floor)),
        (cfg.w_fpfh, _hist_intersection(fpfh_means(props_start, pts_start, cfg.fpfh_points, seed),
                                        fpfh_means(props_end, pts_end, cfg.fpfh_points, seed))),
    ]
    if T_start_from_end is not None:
        ce = transform_points(np.asarray(T_start_from_end, float), props_end.centroids)
        d = np.linalg.norm(props_start.centroids[:, None] - ce[None], axis=-1)
        terms.append((cfg.w_position, np.exp(-d / cfg.position_scale)))
    if feature_fn is not None:
        fa, fb = (np.asarray(feature_fn(p, x), float) for p, x in
                  ((props_start, pts_start), (props_end, pts_end)))
        fa /= np.maximum(np.linalg.norm(fa, axis=1, keepdims=True), 1e-12)
        fb /= np.maximum(np.linalg.norm(fb, axis=1, keepdims=True), 1e-12)
        terms.append((cfg.w_feature, np.clip(fa @ fb.T, 0.0, 1.0)))
    wsum = sum(w for w, _ in terms)
    return sum(w * t for w, t in terms) / wsum


def color_similarity(h_a: np.ndarray, h_b: np.ndarray) -> np.ndarray:
    """(k, 24) x (l, 24) per-channel histograms (8 bins, each channel sums to 1) -> (k, l) mean
    Bhattacharyya coefficient over the three channels."""
    ra, rb = np.sqrt(np.asarray(h_a, float)), np.sqrt(np.asarray(h_b, float))
    return (ra @ rb.T) / 3.0


def shape_similarity(e_a: np.ndarray, e_b: np.ndarray, floor: float = 0.01) -> np.ndarray:
    """(k, 3) x (l, 3) descending extents -> (k, l) mean over the axes of min/max size ratios."""
    a = np.asarray(e_a, float)[:, None, :] + floor
    b = np.asarray(e_b, float)[None, :, :] + floor
    return np.mean(np.minimum(a, b) / np.maximum(a, b), axis=-1)


def fpfh_means(props: Proposals, pts: np.ndarray, max_points: int = 1000, seed: int = 0) -> np.ndarray:
    """(k, 33) mean FPFH histogram (normalised to sum 1) of each proposal's points."""
    o3d = import_open3d()
    rng = np.random.default_rng(seed)
    out = np.zeros((props.n, 33))
    pts = np.asarray(pts, float)
    labels = np.asarray(props.labels)
    idx = np.flatnonzero(labels >= 0)
    order = idx[np.argsort(labels[idx], kind="stable")]
    starts = np.searchsorted(labels[order], np.arange(props.n + 1))
    for q in range(props.n):
        members = order[starts[q]:starts[q + 1]]
        if len(members) < 10:
            continue
        if len(members) > max_points:
            members = rng.choice(members, max_points, replace=False)
        P = pts[members]
        # scale-free radii: a fixed fraction of the proposal's size, so a part compares with itself
        size = float(np.linalg.norm(P.max(0) - P.min(0)))
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.1 * size, max_nn=20))
        f = o3d.pipelines.registration.compute_fpfh_feature(
            pc, o3d.geometry.KDTreeSearchParamHybrid(radius=0.25 * size, max_nn=50))
        h = np.asarray(f.data).mean(axis=1)
        out[q] = h / max(h.sum(), 1e-12)
    return out


def _hist_intersection(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.minimum(a[:, None, :], b[None, :, :]).sum(axis=-1)
