"""Stage 10: the kinematic tree. Each moving part hangs from the base unless the data shows it rides on
another part: a stapler's second arm moves with the first, so its motion relative to the base is a
composite that no single joint explains, while its motion relative to the first arm is a clean joint.

Part k becomes a child of part j when (a) they touch in the start state, (b) the joint fitted to
M_j^-1 M_k (k's motion relative to j) leaves a much smaller model residual than the one fitted to M_k,
or, when both are clean hinges (two hinges with parallel axes compose into one), the hinge relative to j
passes through where k touches j while the hinge relative to the base misses where k touches the base (a
hinge lies where its two parts meet: 103100's stapler body rests on the base plate, but turns about its
pin on the arm), and (c) j is not itself (transitively) a child of k.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .joint_fit import fit_joint


def _touch(a: np.ndarray, b: cKDTree | None, dist: float) -> bool:
    """Whether any of the (n, 3) points a lies within dist of the other part's points (its KD-tree b)."""
    if len(a) == 0 or b is None:
        return False
    d, _ = b.query(a, distance_upper_bound=dist)
    return bool(np.isfinite(d).any())


def hinge_gap(T: np.ndarray, points: np.ndarray, other: cKDTree | None, touch: float) -> float:
    """Metres between the hinge axis of motion T of (n, 3) points and the nearest of those points within
    `touch` of the other part's points (their KD-tree); inf when T is no hinge or the parts do not touch."""
    m = fit_joint(T, points)
    if m is None or m.type != "revolute" or other is None:
        return float("inf")
    d, _ = other.query(points, distance_upper_bound=touch)
    c = points[np.isfinite(d)] - m.origin
    if len(c) == 0:
        return float("inf")
    return float(np.min(np.linalg.norm(c - np.outer(c @ m.direction, m.direction), axis=1)))


def model_residual(T: np.ndarray, points: np.ndarray) -> float:
    """Residual (metres) of the best single joint for motion T of (n, 3) points; 0 for no motion."""
    m = fit_joint(T, points)
    return 0.0 if m is None else m.residual


def build_tree(points: np.ndarray, labels: np.ndarray, motions: list[np.ndarray], voxel: float,
               gain: float = 4.0, near: float = 3.0, far: float = 10.0) -> list[int]:
    """Parent index per part (labels 0..K, 0 = base with parent -1).

    points (n, 3) start-state points, labels (n,) part per point, motions[k] (4, 4) start -> end of part k
    in the start world (motions[0] = identity). near, far : voxels between a hinge axis and the contact
    of its two parts for "through" and "missing" it (the stapler's arm: 4 from the base; its body: 48
    from the base, 0.6 from the arm).
    """
    K = len(motions)
    parents = [-1] + [0] * (K - 1)
    pts = [points[labels == k] for k in range(K)]
    trees = [cKDTree(p) if len(p) else None for p in pts]  # each part's, built once
    floor = 0.5 * voxel  # residuals below this are noise: no reason to leave the base
    for k in range(1, K):
        r_base = model_residual(motions[k], pts[k])
        on_base = _touch(pts[k], trees[0], 3 * voxel)
        touching = [j for j in range(1, K)
                    if j != k and _touch(pts[k], trees[j], 3 * voxel) and not _is_ancestor(parents, k, j)]
        # a hinge relative to the base that misses where k touches it (a slide has none: 45940's drawer under
        # depth noise touched a door whose turn, undone, is a clean hinge through their contact)
        gap = hinge_gap(motions[k], pts[k], trees[0], 3 * voxel) if touching and on_base else np.inf
        off_hinge = far * voxel < gap < np.inf
        best, best_r = 0, r_base
        for j in touching:
            rel = np.linalg.inv(motions[j]) @ motions[k]
            r = model_residual(rel, pts[k])
            # touching the base and moving cleanly relative to it: stay on the base; otherwise a part it
            # touches wins when the motion relative to it is a cleaner joint, or (two hinges with parallel
            # axes compose into one clean hinge) when its hinge lies where they touch and the hinge
            # relative to the base does not
            cleaner = r * gain < best_r and r_base > floor
            hinged_here = (off_hinge and best == 0 and r <= r_base + floor
                           and hinge_gap(rel, pts[k], trees[j], 3 * voxel) <= near * voxel)
            if cleaner or hinged_here or (not on_base and r <= best_r + floor and best == 0):
                best, best_r = j, r
        parents[k] = best
    return parents


def _is_ancestor(parents: list[int], a: int, b: int) -> bool:
    """True when a is b or an ancestor of b."""
    while b >= 0:
        if b == a:
            return True
        b = parents[b]
    return False
