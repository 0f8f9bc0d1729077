"""Stage 8: a joint model per moving part from its rigid motion.

A rigid motion T = (R, t) is a screw: rotation by theta about an axis line plus a slide along it. A
revolute joint is a screw without slide, a prismatic one a screw without rotation. Both models are fitted
and judged by how far they move the part's own points from where T puts them (the model residual, in
metres): the revolute residual is the slide |t . d|, the prismatic one the RMS of the rotation's effect on
the points. A tiny rotation with a slide fits a revolute joint about a far-away axis exactly, so a
revolute joint also needs a rotation above `min_angle_deg` and its axis near the part.

A screw (a cap that turns and rises, a swivel seat that turns and lifts) is neither: when the turn's
slide is seen in the data (`slide_observed`), it becomes two joints, a slide along the axis and a turn
about it (`split_screw`), with a helper link between them, as PartNet-Mobility models it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .joints import Joint, joint_transform, transform_points


@dataclass
class JointFitConfig:
    min_angle_deg: float = 1.0  # below this a motion is a translation
    max_axis_dist: float = 1.5  # revolute axis within this many part sizes of the part's centre
    min_motion: float = 1e-4  # metres; a smaller motion is no motion
    max_slide_turn_voxels: float = 4.0  # a slide whose motion also turns the points more (RMS) fits no joint
    # a motion carrying 95 % of a part's points less than this (the change test's tolerance) gets no joint:
    # the smallest real one in the benches reaches 2.4 (100015's lid at capture seed 2), a wrong one 1.4
    min_seen_motion_voxels: float = 2.0


@dataclass
class JointModel:
    """type revolute|prismatic; direction (3,), origin (3,), value (rad or m, >= 0); residual_* in metres."""

    type: str
    direction: np.ndarray
    origin: np.ndarray
    value: float
    residual_revolute: float
    residual_prismatic: float
    revolute_eligible: bool = True  # False: the rotation was too small or its axis too far for a hinge

    @property
    def residual(self) -> float:
        return self.residual_revolute if self.type == "revolute" else self.residual_prismatic

    def transform(self) -> np.ndarray:
        return joint_transform(self.type, self.origin, self.direction, self.value)


def revolute_from_transform(T: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Screw decomposition of (4, 4) T: (unit axis d, point o on the axis nearest `centre`, angle >= 0 rad,
    slide along d in metres)."""
    rv = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    theta = float(np.linalg.norm(rv))
    d = rv / theta if theta > 1e-12 else np.array([0.0, 0.0, 1.0])
    t = T[:3, 3]
    slide = float(t @ d)
    t_perp = t - slide * d
    o, *_ = np.linalg.lstsq(np.eye(3) - T[:3, :3], t_perp, rcond=None)
    o = o + d * float((centre - o) @ d)
    return d, o, theta, slide


def fit_joint(T: np.ndarray, points: np.ndarray, cfg: JointFitConfig = JointFitConfig()) -> JointModel | None:
    """Choose and fit the joint model of a part that moved by (4, 4) T (start -> end, start world).

    points : (n, 3) the part's start-state points. Returns None when the part did not move.
    """
    P = np.asarray(points, dtype=float)
    c = P.mean(0)
    size = float(np.linalg.norm(np.ptp(P, axis=0)))
    moved = transform_points(T, P)
    disp = moved - P
    if np.sqrt(np.mean(np.sum(disp ** 2, 1))) < cfg.min_motion:
        return None
    d, o, theta, slide = revolute_from_transform(T, c)
    res_rev = abs(slide)
    t_pri = disp.mean(0)
    res_pri = float(np.sqrt(np.mean(np.sum((disp - t_pri) ** 2, 1))))
    axis_dist = float(np.linalg.norm(np.cross(c - o, d)))
    revolute = (np.degrees(theta) >= cfg.min_angle_deg and axis_dist <= cfg.max_axis_dist * size
                and res_rev < res_pri)
    if revolute:
        return JointModel("revolute", d, o, theta, res_rev, res_pri)
    dist = float(np.linalg.norm(t_pri))
    eligible = np.degrees(theta) >= cfg.min_angle_deg and axis_dist <= cfg.max_axis_dist * size
    return JointModel("prismatic", t_pri / max(dist, 1e-12), c, dist, res_rev, res_pri, bool(eligible))


def fits_a_joint(model: JointModel, voxel: float, cfg: JointFitConfig = JointFitConfig()) -> bool:
    """False for a slide whose motion also turns the part, moving its points more than
    cfg.max_slide_turn_voxels voxels (RMS) away from the slide: no hinge fits it (the turn is too small or
    its axis too far from the part) and no slide does. On 103100 (a stapler) 6,163 points of its lid got
    a 1.63-unit "slide" that left 0.123 units (15 voxels) of turn; every slide the benches matched to the
    ground truth left under 1e-12. A revolute fit's residual is its slide along the axis, which
    split_screw turns into a second joint where the data show it."""
    return model.type != "prismatic" or model.residual_prismatic <= cfg.max_slide_turn_voxels * voxel


def split_screw(T: np.ndarray, points: np.ndarray) -> tuple[JointModel, JointModel]:
    """(slide, turn) of the screw motion (4, 4) T of a part whose (n, 3) start points are `points`: a
    prismatic joint along the axis, then a revolute joint about the axis line at its start position
    (the two commute, so turn-then-slide gives the same motion). Both fit T exactly."""
    P = np.asarray(points, dtype=float)
    d, o, theta, slide = revolute_from_transform(T, P.mean(0))
    moved = transform_points(T, P)
    res_pri = float(np.sqrt(np.mean(np.sum((moved - P - (moved - P).mean(0)) ** 2, 1))))
    s = 1.0 if slide >= 0 else -1.0
    return (JointModel("prismatic", s * d, o, abs(slide), abs(slide), 0.0, revolute_eligible=False),
            JointModel("revolute", d, o, theta, 0.0, res_pri))


def slide_observed(matched_screw: float, matched_turn: float, slide: float, voxel: float,
                   keep: float = 0.9) -> bool:
    """Is a revolute fit's slide along its axis real? It must exceed a voxel and dropping it must lose
    more than 1 - keep of the part's matched points (matched_* : fractions of the part's points on the
    other state's surface under the full motion and under the turn alone). A door's front slides along
    itself: its 2 cm slide (fridge, 3 voxels, only its edges face along the axis) loses 0.2 % of the
    matches; 179's seat lifting 5 cm loses 53 %."""
    return abs(slide) > voxel and matched_turn < keep * matched_screw


def confidence(model: JointModel, fit_rmse: float, inlier_fraction: float, voxel: float) -> float:
    """A number in [0, 1]: high when the data fit is tight (rmse well under a voxel), most of the part's
    points are explained, and the chosen model beats the other clearly."""
    other = model.residual_prismatic if model.type == "revolute" else model.residual_revolute
    margin = 1.0 - np.exp(-max(other - model.residual, 0.0) / max(voxel, 1e-9))
    if not model.revolute_eligible:
        # a slide with a rotation below the hinge threshold: a far-away "hinge" fits it exactly but was
        # ruled out by the rule, so it is no competitor that makes the choice doubtful
        margin = 1.0
    data = float(np.exp(-max(fit_rmse, 0.0) / max(voxel, 1e-9)))
    return float(np.clip(data * np.clip(inlier_fraction, 0, 1) ** 0.5 * margin, 0.0, 1.0))


def to_joint(model: JointModel, name: str, parent: str, child: str, **kw) -> Joint:
    """A Joint record: value_start 0, value_end the fitted value, limits covering both states."""
    return Joint(name=name, type=model.type, parent=parent, child=child, origin=model.origin,
                 direction=model.direction, value_start=0.0, value_end=float(model.value),
                 limit=(min(0.0, float(model.value)), max(0.0, float(model.value))), **kw)
