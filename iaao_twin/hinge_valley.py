"""A hinge whose pivot the surfaces barely pin down: scanned along its least constrained direction.

A long plate turned about a hinge (a stapler's lid) fits the other state almost as well with its pivot
shifted along one line across the axis: the shift slides the turned plate along its own length, and
point-to-plane ICP sees only the few points at the plate's ends and its hinge change. ICP then stops in
a shallow optimum short of the true pivot (103100's lid, misaligned capture: 0.064 units off along that
line, putting 0.861 of a sample on the end surface, Tukey-weighted, against 0.914 for the true turn, whose
own ICP stays put).

The line is the weakest direction of the point-to-plane fit's curvature in the pivot (the smallest
eigenvector of the 2 x 2 Gauss-Newton matrix of the pivot's two coordinates across the axis). When it is
`weak_ratio` or more times weaker than the other, ICP is started from pivots shifted along it (`steps`
voxels either way, angle and axis kept), and the best landing replaces the motion when it puts
`min_gain` more of the part's points on the other state's surface (Tukey-weighted share), and at least
`min_share` of them. Landings turned more than `max_turn_change_deg` from the motion scanned are other
motions and are not taken.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from . import joint_fit, part_motion
from .global_align import correspondences, icp
from .hinge_search import hinge_frame
from .joints import joint_transform, rotation_angle_deg, transform_points


@dataclass
class HingeValleyConfig:
    # scan when the pivot's weak direction is this many times weaker than the other (20 until the twenty-third
    # session: 45940's noisy door, ratio 10, kept its pivot 0.028 units off after its labels)
    weak_ratio: float = 5.0
    steps: tuple[float, ...] = (3.0, 6.0, 9.0, 12.0)  # voxels along it, either way
    min_gain: float = 0.01  # a landing must put this much more of the points on the surface to replace
    max_points: int = 2000  # the scan's sample
    iters: int = 10  # ICP iterations from each start, at each of its two tolerances
    # a landing turned more than this from the motion scanned is another motion, not its pivot moved: far
    # along the line ICP can swing a door onto other surface (asym_desk with depth noise: its 50-degree
    # door landed at 90 degrees, 0.231 units off, on the desk's side, share 0.770 -> 0.811)
    max_turn_change_deg: float = 5.0
    # a landing must put at least this share of the part's points on the other state's surface: a door whose
    # states share little surface gives the scan nothing to go on (the built-in oven's, misaligned: 0.038 ->
    # 0.049, and its axis 0.18 -> 2.12 degrees off); every landing kept on the real and built-in benches had
    # 0.77 or more
    min_share: float = 0.5


@dataclass
class HingeValley:
    """T (4, 4) the part's new start -> end motion (start world); score_before / score_after the
    Tukey-weighted shares of its points on the other state's surface; pivot_shift (metres)."""
    T: np.ndarray
    score_before: float
    score_after: float
    pivot_shift: float


def scan_hinge(T: np.ndarray, P: np.ndarray, Pn: np.ndarray, Q: np.ndarray, Qn: np.ndarray, voxel: float,
               cfg: HingeValleyConfig = HingeValleyConfig(), tree: cKDTree | None = None) -> HingeValley | None:
    """The part's turn with its pivot scanned along the weakest direction, or None when no landing is
    better (see the module docstring).

    T (4, 4) the part's start -> end motion (start world), a turn; P, Pn (n, 3) its start points and
    normals; Q, Qn (m, 3) the end state's points and normals in the start world."""
    frame = hinge_frame(T, P) if len(P) >= 6 else None
    if frame is None:
        return None
    model, d, e1, e2, o0 = frame
    tree = tree if tree is not None else cKDTree(Q)
    tau = 2.0 * voxel

    def turn(shift: np.ndarray) -> np.ndarray:
        """The fitted turn about the pivot shifted by (2,) metres along (e1, e2)."""
        return joint_transform("revolute", o0 + shift[0] * e1 + shift[1] * e2, d, model.value)

    sub = np.random.default_rng(0).choice(len(P), min(len(P), cfg.max_points), replace=False)
    Ps, Pns = P[sub], Pn[sub]

    def score(M, X=Ps, Xn=Pns) -> float:
        return part_motion.surface_share(M, X, Xn, tree, Qn, tau)

    def turned_alike(M) -> bool:  # M turns the part as T does, within max_turn_change_deg
        return rotation_angle_deg(T[:3, :3].T @ M[:3, :3]) <= cfg.max_turn_change_deg

    M0 = turn(np.zeros(2))
    p = transform_points(M0, Ps)
    c = correspondences(p, Pns @ M0[:3, :3].T, tree, Q, Qn, voxel, 0.3, 4)
    if c is None:
        return None
    sel, _, nq, _, w = c
    # the residuals' derivatives along each pivot coordinate, by forward differences
    h = 1e-4
    A = np.stack([np.einsum("nc,nc->n", (transform_points(turn(h * e), Ps[sel]) - p[sel]) / h, nq)
                  for e in np.eye(2)], 1)
    lam, vec = np.linalg.eigh((A * w[:, None]).T @ A)
    if lam[1] < cfg.weak_ratio * max(lam[0], 1e-12):
        return None
    u = vec[:, 0]
    best_f, best_T = score(T), None
    for s in cfg.steps:
        for sign in (-1.0, 1.0):
            M = turn(sign * s * voxel * u)
            for k in (2.0, 1.0):
                M = icp(Ps, Pns, Q, Qn, M, max_dist=k * voxel, iters=cfg.iters, tree=tree)
            f = score(M)
            if f > best_f and turned_alike(M):
                best_f, best_T = f, M
    if best_T is None:
        return None
    best_T = part_motion.refine_motion(P, Pn, Q, Qn, best_T, voxel)
    f_before, f_after = score(T, P, Pn), score(best_T, P, Pn)
    if f_after < max(f_before + cfg.min_gain, cfg.min_share) or not turned_alike(best_T):
        return None
    shift = joint_fit.fit_joint(best_T, P)
    moved = 0.0 if shift is None else float(np.linalg.norm(np.cross(shift.origin - o0, d)))
    return HingeValley(best_T, f_before, f_after, moved)
