"""A hinge that few of its seen points confirm: its pivot and angle searched again on a grid.

A door that shows the cameras little common surface in its two states (the built-in oven's: its front
closed, its inside open) leaves ICP a shallow optimum: on the misaligned oven the fitted turn put 0.064 of
the door's points on the other state's surface, its pivot 2.7 cm below the true hinge, while the true turn
puts 0.106 there (Tukey-weighted, per point: 0.038 against 0.075). Those turns differ by a shift of the
pivot across the axis and a degree or two of angle, which ICP's nearest-point matches do not cross.

So when fewer than `max_inlier_fraction` of a revolute part's points that some end camera can see land on
the end surface (the joint confidence's inlier fraction; every other part of the built-in scenes and the
17 real assets has 0.8 or more), its pivot is tried on a grid across the axis (`pivot_voxels` either way,
`pivot_step_voxels` apart) and its angle within `angle_deg` (`angle_step_deg` apart), axis direction
fixed, then on finer grids around the best (`levels`). Each turn is scored by the Tukey-weighted matches
of a sample of its points (part_motion.tukey_weight: a plain count ties every turn that keeps the points
within tolerance). No ICP after it: from the grid's best turn on the misaligned oven, point-to-plane ICP
over (pivot, angle) slid back to the shallow optimum (its pivot 0.2 mm from where it started). The search
replaces the motion when it scores higher on all of the part's points.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import product

import numpy as np
from scipy.spatial import cKDTree

from . import joint_fit, part_motion
from .joints import joint_transform, perpendicular_basis


@dataclass
class HingeSearchConfig:
    max_inlier_fraction: float = 0.6  # search only turns that confirm fewer of their seen points
    pivot_voxels: float = 8.0  # the first grid spans this many voxels either way across the axis
    angle_deg: float = 4.0  # ... and this angle either way
    pivot_step_voxels: float = 2.0  # its steps
    angle_step_deg: float = 1.0
    levels: int = 2  # each further grid spans one step of the one before either way, in steps a quarter as long
    max_points: int = 2000  # the grid scores a sample this large


@dataclass
class HingeSearch:
    """T (4, 4) the part's new start -> end motion (start world); score_before / score_after the
    Tukey-weighted shares of its points on the other state's surface (part_motion.tukey_weight per point);
    pivot_shift (metres) how far the pivot moved."""
    T: np.ndarray
    score_before: float
    score_after: float
    pivot_shift: float
    from_refit: bool = False  # the search started from the gravity-aligned refit (search_hinge_or_refit)


def hinge_frame(T: np.ndarray, P: np.ndarray):
    """(model, d, e1, e2, origin) of the turn (4, 4) T of the (n, 3) points P: its joint_fit model, unit
    axis direction d (3,), two unit vectors (3,) across it and a point on it (3,); None if T is no turn."""
    model = joint_fit.fit_joint(T, P)
    if model is None or model.type != "revolute":
        return None
    d = np.asarray(model.direction, float)
    e1, e2 = perpendicular_basis(d)
    return model, d, e1, e2, np.asarray(model.origin, float)


def search_hinge(T: np.ndarray, T_parent: np.ndarray, P: np.ndarray, Pn: np.ndarray, Q: np.ndarray,
                 Qn: np.ndarray, voxel: float, cfg: HingeSearchConfig = HingeSearchConfig(),
                 tree: cKDTree | None = None) -> HingeSearch | None:
    """The part's turn with pivot and angle searched again, or None when no turn scores higher.

    T, T_parent : (4, 4) start -> end motions (start world) of the part and of its parent; P, Pn (n, 3) the
    part's start points and normals; Q, Qn (m, 3) the end state's points and normals in the start world.
    The turn is taken relative to the parent, with its axis direction fixed."""
    frame = hinge_frame(np.linalg.inv(T_parent) @ T, P)
    if frame is None:
        return None
    model, d, e1, e2, o0 = frame
    tree = tree if tree is not None else cKDTree(Q)
    tau = 2.0 * voxel

    def motion(x):
        """x = (pivot shift along e1, along e2 (metres), angle (rad))."""
        return T_parent @ joint_transform("revolute", o0 + x[0] * e1 + x[1] * e2, d, x[2])

    def score(M, idx=slice(None)) -> float:
        """Tukey-weighted share of the points (idx) M lands on the end surface (1 = all, exactly)."""
        return part_motion.surface_share(M, P[idx], Pn[idx], tree, Qn, tau)

    sub = np.random.default_rng(0).choice(len(P), min(len(P), cfg.max_points), replace=False)
    x = np.array([0.0, 0.0, model.value])
    best_f = score(motion(x), sub)
    # coarse to fine, each grid around the best so far
    span, step = cfg.pivot_voxels * voxel, cfg.pivot_step_voxels * voxel
    a_span, a_step = np.radians(cfg.angle_deg), np.radians(cfg.angle_step_deg)
    for _ in range(cfg.levels):
        c = x.copy()
        shifts = np.arange(-span, span + 1e-12, step)
        for a, b, t in product(shifts, shifts, np.arange(-a_span, a_span + 1e-12, a_step)):
            f = score(motion(c + [a, b, t]), sub)
            if f > best_f:
                x, best_f = c + [a, b, t], f
        span, step, a_span, a_step = step, step / 4, a_step, a_step / 4
    f_before, f_after = score(T), score(motion(x))
    if f_after <= f_before:
        return None
    return HingeSearch(motion(x), f_before, f_after, float(np.hypot(x[0], x[1])))


def search_hinge_or_refit(T: np.ndarray, T_refit: np.ndarray | None, T_parent: np.ndarray, P: np.ndarray,
                          Pn: np.ndarray, Q: np.ndarray, Qn: np.ndarray, voxel: float,
                          cfg: HingeSearchConfig = HingeSearchConfig(), tree: cKDTree | None = None,
                          keep: float = 0.99) -> HingeSearch | None:
    """search_hinge from the part's turn T (4, 4), and also from T_refit (4, 4), its turn refitted with the
    axis along gravity that axis_snap did not keep (None: none). The refit's search wins when it scores
    at least `keep` times T's (axis_snap's own rule, AxisSnapConfig.keep): the snap had compared two
    shallow ICP optima (the misaligned oven's door: free 2.3 deg off horizontal, Tukey-weighted share
    0.046 against the refit's 0.036; searched, 0.0712 against 0.0717, its axis then 0.17 deg off).
    Returns the winning search, `from_refit` set when it is the refit's, or None when T stays."""
    tree = tree if tree is not None else cKDTree(Q)
    found = search_hinge(T, T_parent, P, Pn, Q, Qn, voxel, cfg, tree)
    if T_refit is None:
        return found
    score = found.score_after if found else part_motion.surface_share(T, P, Pn, tree, Qn, 2.0 * voxel)
    refit = search_hinge(T_refit, T_parent, P, Pn, Q, Qn, voxel, cfg, tree)
    if refit is None:  # no pivot nor angle beats the refit itself
        s = part_motion.surface_share(T_refit, P, Pn, tree, Qn, 2.0 * voxel)
        refit = HingeSearch(T_refit, s, s, 0.0)
    if refit.score_after < keep * score:
        return found
    refit.score_before, refit.from_refit = score, True
    return refit
