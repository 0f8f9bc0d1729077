"""Joint axes along gravity where the data agree as well.

With gravity known (world z up, the object on the ground), the hinges and slides of furniture and
appliances are vertical or horizontal. ICP of a plate-like part can settle with its axis tilted: the
plate's face fits almost as well after a small turn within its own plane, and only its rims and handle
pin that turn (asym_desk's door with depth noise: axis 7.6 deg off vertical, 0.951 of its points matched;
the same turn about a vertical axis, refitted, matches 0.980). So a joint whose axis lies within
`max_tilt_deg` of vertical is refitted as a turn about a vertical axis (pivot and angle free, and the
slide along the axis when the free fit is a screw whose slide the data show), and one within
`max_tilt_deg` of horizontal as a turn about a horizontal axis (its heading free); a prismatic joint as a
vertical slide or a slide in the horizontal plane. The refit replaces the free motion when it lands at
least `keep` times as many of the part's points on the other state's surface: a part whose axis really is
tilted keeps its own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from . import joint_fit, part_motion
from .global_align import icp_params
from .joints import joint_transform, perpendicular_basis, transform_points


@dataclass
class AxisSnapConfig:
    max_tilt_deg: float = 10.0  # axes this close to vertical or horizontal are tried along it
    keep: float = 0.99  # the refit must match at least this share of the free motion's matched points
    max_coarse_points: int = 10_000  # the coarse ICP levels run on a sample this large


@dataclass
class Snap:
    """T (4, 4) the part's refitted start -> end motion (start world); kind "vertical"|"horizontal";
    tilt_deg how far the free axis was from that; matched_free / matched_snap the fractions of the part's
    points on the other state's surface under each; kept whether the refit replaces the free motion (it
    matches at least AxisSnapConfig.keep of the free motion's share)."""

    T: np.ndarray
    kind: str
    tilt_deg: float
    matched_free: float
    matched_snap: float
    kept: bool


def _families(model: joint_fit.JointModel, rel: np.ndarray, centre: np.ndarray, up: np.ndarray,
              max_tilt: float, screw: bool):
    """(kind, tilt_deg, motion(x) -> (4, 4) relative to the parent, x0) for each gravity-aligned family
    near the free fit `model` of the relative motion rel (4, 4)."""
    d = model.direction
    cos_up = float(d @ up)
    tilt_v = float(np.degrees(np.arccos(min(abs(cos_up), 1.0))))
    out = []
    if model.type == "revolute":
        _, o, theta, slide = joint_fit.revolute_from_transform(rel, centre)
        if tilt_v < max_tilt:
            a = up * np.sign(cos_up)
            e1, e2 = perpendicular_basis(a)

            def turn(x, a=a, e1=e1, e2=e2):
                T = joint_transform("revolute", o + x[0] * e1 + x[1] * e2, a, x[2])
                T[:3, 3] += a * (x[3] if screw else 0.0)
                return T

            out.append(("vertical", tilt_v, turn, np.array([0.0, 0.0, theta, slide])))
        if 90.0 - tilt_v < max_tilt:
            a0 = d - cos_up * up
            a0 /= np.linalg.norm(a0)
            side = np.cross(up, a0)

            def turn_h(x, a0=a0, side=side):
                a = np.cos(x[0]) * a0 + np.sin(x[0]) * side
                T = joint_transform("revolute", o + x[1] * side + x[2] * up, a, x[3])
                T[:3, 3] += a * (x[4] if screw else 0.0)
                return T

            out.append(("horizontal", 90.0 - tilt_v, turn_h, np.array([0.0, 0.0, 0.0, theta, slide])))
    else:
        t = rel[:3, 3]
        if tilt_v < max_tilt:
            out.append(("vertical", tilt_v, lambda x: joint_transform("prismatic", centre, up, x[0]),
                        np.array([float(t @ up)])))
        if 90.0 - tilt_v < max_tilt:
            e1, e2 = perpendicular_basis(up)

            def slide_h(x, e1=e1, e2=e2):
                T = np.eye(4)
                T[:3, 3] = x[0] * e1 + x[1] * e2
                return T

            out.append(("horizontal", 90.0 - tilt_v, slide_h, np.array([float(t @ e1), float(t @ e2)])))
    return out


def snap_axis(T: np.ndarray, T_parent: np.ndarray, P: np.ndarray, Pn: np.ndarray, Q: np.ndarray,
              Qn: np.ndarray, voxel: float, up: np.ndarray, cfg: AxisSnapConfig = AxisSnapConfig(),
              tree: cKDTree | None = None) -> Snap | None:
    """The part's motion refitted with its joint axis along gravity, or None when the free motion stays
    (refit_axis's refit, kept when it matches at least `cfg.keep` of the free motion's share)."""
    snap = refit_axis(T, T_parent, P, Pn, Q, Qn, voxel, up, cfg, tree)
    return snap if snap is not None and snap.kept else None


def refit_axis(T: np.ndarray, T_parent: np.ndarray, P: np.ndarray, Pn: np.ndarray, Q: np.ndarray,
               Qn: np.ndarray, voxel: float, up: np.ndarray, cfg: AxisSnapConfig = AxisSnapConfig(),
               tree: cKDTree | None = None) -> Snap | None:
    """The best refit of the part's motion with its joint axis along gravity, kept or not; None when no
    family lies within `cfg.max_tilt_deg` of the free fit.

    T, T_parent : (4, 4) start -> end motions (start world) of the part and of its parent; P, Pn (n, 3) the
    part's start points and normals; Q, Qn (m, 3) the end state's points and normals in the start world;
    up (3,) unit. The family is fitted relative to the parent (a handle on a door turns with the door)."""
    up = np.asarray(up, dtype=float) / np.linalg.norm(up)
    rel = np.linalg.inv(T_parent) @ T
    model = joint_fit.fit_joint(rel, P)
    if model is None:
        return None
    tree = tree if tree is not None else cKDTree(Q)
    tau = 2.0 * voxel

    def matched(M: np.ndarray) -> float:
        return float(np.mean(part_motion.matched(transform_points(M, P), Pn @ M[:3, :3].T, tree, Qn, tau,
                                                 min_cos=0.5)))

    f_free = matched(T)
    screw = False
    if model.type == "revolute":
        f_turn = matched(T_parent @ model.transform())
        screw = joint_fit.slide_observed(f_free, f_turn, model.residual_revolute, voxel)
    best = None
    sub = np.random.default_rng(0).choice(len(P), min(len(P), cfg.max_coarse_points), replace=False)
    for kind, tilt, motion, x0 in _families(model, rel, P.mean(0), up, cfg.max_tilt_deg, screw):
        x = x0
        for k, idx in ((3.0, sub), (2.0, sub), (1.0, slice(None))):  # as in part_motion.refine_motion
            x = icp_params(P[idx], Pn[idx], Q, Qn, lambda x: T_parent @ motion(x), x, max_dist=k * voxel,
                           tree=tree)
        M = T_parent @ motion(x)
        f = matched(M)
        if best is None or f > best.matched_snap:
            best = Snap(M, kind, tilt, f_free, f, kept=f >= cfg.keep * f_free)
    return best
