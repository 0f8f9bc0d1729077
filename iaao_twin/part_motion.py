"""Stage 7 (3D): the rigid motion of one moving part from its points in the two states.

ICP alone only finds motions close to its start, and a door that swings 60-180 degrees about an edge hinge
is not reached from starts rotated about the part's own centre. So the starting poses are the motions that
articulated objects actually make, built from the two clusters' shapes: rotations about each edge of the
start cluster's oriented bounding box (a hinge is on an edge) by the angle that carries its centroid towards
the end cluster's, translations along the box axes (a drawer slides along one), principal-axes alignments
and an FPFH + RANSAC estimate (no shape prior). Each start is refined with point-to-plane ICP against all
moved end points and scored by how many points of both states it explains; near ties go to the smaller
rotation (a drawer's back must not match its front after a 180 degree flip).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from .global_align import fpfh_ransac, icp
from .joints import transform_points


@dataclass
class MotionFit:
    """T (4, 4) start -> end in the start world; score = explained points (start + end); angle_deg."""

    T: np.ndarray
    score: int
    angle_deg: float


def obb_frame(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Principal axes of (n, 3) points: (centre (3,), axes (3, 3) columns, half-extents (3,))."""
    c = points.mean(0)
    _, _, vt = np.linalg.svd(points - c, full_matrices=False)
    axes = vt.T
    loc = (points - c) @ axes
    lo, hi = loc.min(0), loc.max(0)
    centre = c + axes @ ((lo + hi) / 2)
    return centre, axes, (hi - lo) / 2


def rotation_about(axis: np.ndarray, pivot: np.ndarray, angle: float) -> np.ndarray:
    """(4, 4) rotation by `angle` rad about the line through `pivot` along unit `axis`."""
    T = np.eye(4)
    R = Rotation.from_rotvec(axis * angle).as_matrix()
    T[:3, :3] = R
    T[:3, 3] = pivot - R @ pivot
    return T


def candidate_inits(S: np.ndarray, E: np.ndarray) -> list[np.ndarray]:
    """Starting motions (4, 4) carrying the (n, 3) start cluster S towards the (m, 3) end cluster E."""
    cS, cE = S.mean(0), E.mean(0)
    centre, axes, half = obb_frame(S)
    out = [np.eye(4)]
    T = np.eye(4)
    T[:3, 3] = cE - cS
    out.append(T)
    for a in axes.T:  # slides along a box axis
        T = np.eye(4)
        T[:3, 3] = a * np.dot(cE - cS, a)
        out.append(T)
    for i in range(3):  # hinges on the box edges parallel to axis i
        a = axes[:, i]
        j, k = [x for x in range(3) if x != i]
        for sj in (-1, 1):
            for sk in (-1, 1):
                pivot = centre + axes[:, j] * sj * half[j] + axes[:, k] * sk * half[k]
                u, w = cS - pivot, cE - pivot
                u, w = u - a * (u @ a), w - a * (w @ a)
                if np.linalg.norm(u) < 1e-9 or np.linalg.norm(w) < 1e-9:
                    continue
                ang = np.arctan2(np.dot(np.cross(u, w), a), np.dot(u, w))
                out.append(rotation_about(a, pivot, ang))
    _, axes_e, _ = obb_frame(E)
    for s1, s2 in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        A = axes_e * np.array([s1, s2, 1.0])
        A[:, 2] = np.cross(A[:, 0], A[:, 1])
        B = axes.copy()
        B[:, 2] = np.cross(B[:, 0], B[:, 1])
        T = np.eye(4)
        T[:3, :3] = A @ B.T
        T[:3, 3] = cE - T[:3, :3] @ cS
        out.append(T)
    return out


def rotation_angle_deg(T: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1))))


def _matched(P: np.ndarray, Pn: np.ndarray, tree: cKDTree, Qn: np.ndarray, tau: float, min_cos: float,
             k: int = 4) -> np.ndarray:
    """(n,) bool: points with a neighbour in the tree within tau whose normal agrees (cos > min_cos)."""
    k = min(k, tree.n)
    d, j = tree.query(P, k=k, distance_upper_bound=tau)
    d, j = d.reshape(len(P), k), j.reshape(len(P), k)
    ok = np.isfinite(d)
    cos = np.einsum("nkc,nc->nk", Qn[np.where(ok, j, 0)], Pn)
    return (ok & (cos > min_cos)).any(1)


def inliers(S: np.ndarray, S_n: np.ndarray, target: np.ndarray, target_n: np.ndarray, T: np.ndarray, tau: float,
            tree: cKDTree | None = None, min_cos: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Indices of (n, 3) S that land within tau of (m, 3) target after T with agreeing normals, and of
    target within tau of T S. Normals decide between the two faces of a plate and reject flipped fits."""
    TS, TSn = transform_points(T, S), S_n @ T[:3, :3].T
    a = _matched(TS, TSn, tree or cKDTree(target), target_n, tau, min_cos)
    b = _matched(target, target_n, cKDTree(TS), TSn, tau, min_cos)
    return np.flatnonzero(a), np.flatnonzero(b)


def best_motion(S: np.ndarray, S_n: np.ndarray, E: np.ndarray, E_n: np.ndarray, target: np.ndarray,
                target_n: np.ndarray, voxel: float, seed: int = 0, max_points: int = 800,
                tie: float = 0.01) -> MotionFit:
    """Best rigid motion of start cluster S (n, 3) onto the moved end points `target` (k, 3), using the
    end cluster E (m, 3) for starting poses. Normals (same shapes) are needed for point-to-plane ICP."""
    rng = np.random.default_rng(seed)
    si = rng.choice(len(S), min(max_points, len(S)), replace=False)
    ti = rng.choice(len(target), min(4 * max_points, len(target)), replace=False)
    Ss, Sn, Tt, Tn = S[si], S_n[si], target[ti], target_n[ti]
    size = float(np.linalg.norm(np.ptp(S, axis=0)))
    coarse = max(2 * voxel, size / 40)
    inits = candidate_inits(S, E)
    ei = rng.choice(len(E), min(max_points, len(E)), replace=False)
    inits.append(fpfh_ransac(Ss, Sn, E[ei], E_n[ei], max(voxel * 2, size / 50), seed=seed))
    tau = 2 * voxel
    tree_t, tree_full = cKDTree(Tt), cKDTree(target)
    fits = []
    for T0 in inits:
        T = icp(Ss, Sn, Tt, Tn, T0, max_dist=4 * coarse, iters=10, tree=tree_t)
        T = icp(Ss, Sn, Tt, Tn, T, max_dist=coarse, iters=8, tree=tree_t)
        T = icp(Ss, Sn, Tt, Tn, T, max_dist=2 * voxel, iters=6, tree=tree_t)
        a, b = inliers(S, S_n, target, target_n, T, tau, tree_full)
        fits.append(MotionFit(T, int(len(a) + len(b)), rotation_angle_deg(T)))
    top = max(f.score for f in fits)
    near = [f for f in fits if f.score >= (1 - tie) * top]
    return min(near, key=lambda f: f.angle_deg)


def refine_motion(P: np.ndarray, P_n: np.ndarray, Q: np.ndarray, Q_n: np.ndarray, T: np.ndarray,
                  voxel: float) -> np.ndarray:
    """Refine T with ICP of a part's start points P (n, 3) against the whole end cloud Q (m, 3) (start world),
    tightening the tolerance. Returns (4, 4)."""
    tree = cKDTree(Q)
    for k in (3.0, 2.0, 1.0):
        T = icp(P, P_n, Q, Q_n, T, max_dist=k * voxel, iters=30, tree=tree)
    return T
