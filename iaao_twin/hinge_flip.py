"""A turning plate's other explanation: turned the other way about an axis through its middle (stage 8).

Cameras that look down see one face of a door in each state: the closed oven door's front, the opened
door's inside. The door turned 70 degrees about its bottom hinge takes the seen front to the outside of
the opened door, which faces down and no camera sees; the same plate turned 110 degrees the other way
about an axis through its middle takes the seen front onto the seen inside, a plate's thickness away.
With depth noise that thickness is lost in the tolerance and the second motion fits the data better (the
built-in oven with `--depth-noise 1.5`: 0.954 of its points matched against 0.068; the part's axis then
floats 0.29 units in front of the oven). Every door has such a twin motion (cabinet, fridge, laptop:
0.87-0.99 as well matched as their own), but a hinge joins the part to the rest of the object: the axis
of a real turn runs along the rest (within 0.01 of the part's size for every door above, 0.06-0.36 for
their twins).

So when a revolute part's axis lies farther than `far` of the part's size from every other point of the
object, its twin (the motion composed with a half turn about the part's centre line along the axis,
refined with ICP) replaces it if that axis lies within `near` of the part's size from the rest and its
moved points do not land where the other state saw free space (at most `max_contradicted` of them, in
either direction: the oven's true turn lands 0.045 / 0.017 there). When the refined twin fails those
tests, the twin with its pivot and angle searched on hinge_search's grid is tried, then the twin as it is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from . import joint_fit, part_motion
from .gaussians import StateImages
from .hinge_search import search_hinge
from .joints import transform_points
from .moving_parts import visibility_votes


@dataclass
class HingeFlipConfig:
    far: float = 0.1  # an axis this far from the rest of the object (fraction of the part's size) is doubted
    near: float = 0.05  # ... and its twin replaces it when the twin's axis is this close
    max_contradicted: float = 0.1  # ... and lands at most this fraction of the moved points in free space
    margin_voxels: float = 3.0  # depth tolerance of that test (as moving-part discovery's)


@dataclass
class Flip:
    T: np.ndarray  # (4, 4) the twin motion, start -> end in the start world
    axis_rest: float  # the doubted axis's distance from the rest of the object (units)
    twin_axis_rest: float  # the twin's


def axis_rest_distance(model: joint_fit.JointModel, points: np.ndarray, rest: cKDTree) -> float:
    """Median distance from the rest of the object (a tree of its points) to a revolute model's axis,
    over the stretch of the axis that the part's points (n, 3) span."""
    t = (points - model.origin) @ model.direction
    line = model.origin + np.linspace(t.min(), t.max(), 20)[:, None] * model.direction
    return float(np.median(rest.query(line)[0]))


def hinge_flip(T: np.ndarray, P: np.ndarray, Pn: np.ndarray, Q: np.ndarray, Qn: np.ndarray,
               Q_part: np.ndarray, rest: np.ndarray, images_start: StateImages, images_end: StateImages,
               T_end_from_start: np.ndarray, voxel: float, config: HingeFlipConfig | None = None) -> Flip | None:
    """The part's twin motion when it should replace T (see the module docstring), else None.

    T : (4, 4) the part's motion, start -> end in the start world. P, Pn : (n, 3) its start points and
    normals. Q, Qn : (m, 3) every end point and normal in the start world; Q_part (k, 3) the part's.
    rest : (r, 3) the points of everything else, start world (reconstruct passes the other start points
    and the end state's base points: a closed door hides the body's edge at its hinge).
    T_end_from_start : (4, 4) the start world into the end state's world (for its cameras).
    """
    cfg = config or HingeFlipConfig()
    model = joint_fit.fit_joint(T, P)
    if model is None or model.type != "revolute" or len(rest) == 0 or len(P) < 10:
        return None
    size = float(np.linalg.norm(np.ptp(P, axis=0)))
    tree = cKDTree(rest)
    d = axis_rest_distance(model, P, tree)
    if d <= cfg.far * size:
        return None
    half = T @ part_motion.rotation_about(model.direction, P.mean(0), np.pi)
    # refined by ICP, or else by the hinge search's grid, or else as it is: ICP of a door whose two states
    # share little surface can drift (the misaligned oven at 64 x 512 px: from 70.1 deg about its hinge to
    # 56.7 deg, the axis 0.21 units from the rest), and the half turn about the seen points' middle leaves the
    # pivot off by about half the plate's thickness (that oven: 2.7 cm)
    refits = (lambda: part_motion.refine_motion(P, Pn, Q, Qn, half, voxel),
              lambda: _searched(half, P, Pn, Q, Qn, voxel), lambda: half)
    for refit in refits:
        T2 = refit()
        twin = joint_fit.fit_joint(T2, P)
        if twin is None or twin.type != "revolute":
            continue
        d2 = axis_rest_distance(twin, P, tree)
        if d2 <= cfg.near * size and _uncontradicted(T2, P, Q_part, images_start, images_end, T_end_from_start,
                                                     cfg.margin_voxels * voxel, cfg.max_contradicted):
            return Flip(T2, d, d2)
    return None


def _searched(T: np.ndarray, P: np.ndarray, Pn: np.ndarray, Q: np.ndarray, Qn: np.ndarray, voxel: float) -> np.ndarray:
    """The turn T (4, 4) with its pivot and angle searched on hinge_search's grid (T itself when no turn
    there scores higher)."""
    found = search_hinge(T, np.eye(4), P, Pn, Q, Qn, voxel)
    return T if found is None else found.T


def _uncontradicted(T: np.ndarray, P: np.ndarray, Q_part: np.ndarray, images_start: StateImages,
                    images_end: StateImages, T_end_from_start: np.ndarray, margin: float, max_share: float) -> bool:
    """Whether the motion T (4, 4) lands at most max_share of the part's start points P (n, 3) where the end
    cameras saw free space, and of its end points Q_part (k, 3, start world) moved back where the start
    cameras did."""
    for pts, M, obs in ((P, T_end_from_start @ T, images_end), (Q_part, np.linalg.inv(T), images_start)):
        if len(pts) == 0:
            continue
        free, occ = visibility_votes(transform_points(M, pts), obs, margin)
        if np.mean((free >= 2) & (free > occ)) > max_share:
            return False
    return True
