"""The paper's evaluation metrics as pure functions (DESIGN.md, "Metrics").

They follow the PARIS / DigitalTwinArt evaluation code that the IAAO paper's tables use:

- Axis Ang (degrees): angle between the axis directions, sign-invariant, min(theta, 180 - theta).
- Axis Pos (units of 0.1): distance between the two axis lines, times 10; the skew-line formula, or the
  point-to-line distance when the directions are parallel (|d1 x d2| < 1e-6). Revolute joints only.
- Part Motion: revolute: geodesic angle (degrees) between the predicted and GT rotations start -> end;
  prismatic: |t_pred - t_gt| of the translation vectors start -> end, in object units.
- Chamfer distance: 10,000 area-weighted samples per mesh, squared L2 nearest-neighbour distance, mean in
  each direction, the two directions summed, times 1000.

Directions need not be unit length on input; they are normalised here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from .joints import Joint, joint_transform, transform_points

PARALLEL_EPS = 1e-6  # |d1 x d2| below this: the lines are parallel (DESIGN.md)
AXIS_POS_SCALE = 10.0  # Axis Pos is reported in units of 0.1
CD_SCALE = 1000.0  # Chamfer distance is reported x1000
CD_SAMPLES = 10_000  # points sampled per mesh
# the accuracy target's floor: a part that moves more than 5 degrees or 2 % of the object's size must be
# found; below it (buttons, keys) it may go undetected, but never come out as a wrong joint (allowed_missing)
FLOOR_DEG = 5.0
FLOOR_REL = 0.02
SYMMETRY_RATIO = 1.5  # see maps_onto_itself


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    v = np.asarray(v, dtype=float).reshape(3)
    n = np.linalg.norm(v)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"{what} must be a finite non-zero 3-vector")
    return v / n


def axis_angle_deg(d_pred: np.ndarray, d_gt: np.ndarray) -> float:
    """Angle in degrees between two axis directions (3,), sign-invariant: in [0, 90]."""
    a, b = _unit(d_pred, "d_pred"), _unit(d_gt, "d_gt")
    # atan2 of |cross| and |dot| is accurate at small angles, where arccos(dot) is not
    theta = np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), abs(float(a @ b))))
    return float(theta)


def line_distance(o1: np.ndarray, d1: np.ndarray, o2: np.ndarray, d2: np.ndarray) -> float:
    """Distance between the lines (o1, d1) and (o2, d2), all (3,): skew-line formula, or the
    point-to-line distance when |d1 x d2| < PARALLEL_EPS."""
    d1, d2 = _unit(d1, "d1"), _unit(d2, "d2")
    w = np.asarray(o1, dtype=float).reshape(3) - np.asarray(o2, dtype=float).reshape(3)
    c = np.cross(d1, d2)
    nc = np.linalg.norm(c)
    if nc < PARALLEL_EPS:
        return float(np.linalg.norm(w - (w @ d2) * d2))
    return float(abs(w @ c) / nc)


def axis_position(o_pred: np.ndarray, d_pred: np.ndarray, o_gt: np.ndarray, d_gt: np.ndarray) -> float:
    """Axis Pos: line distance times 10 (units of 0.1 object units)."""
    return AXIS_POS_SCALE * line_distance(o_pred, d_pred, o_gt, d_gt)


def rotation_geodesic_deg(R_pred: np.ndarray, R_gt: np.ndarray) -> float:
    """Geodesic angle in degrees between two (3, 3) rotations: arccos((tr(R_p R_g^T) - 1) / 2).

    Computed as the rotation-vector norm of R_p R_g^T, which is the same angle without arccos's loss of
    precision near 0.
    """
    R = np.asarray(R_pred, dtype=float) @ np.asarray(R_gt, dtype=float).T
    return float(np.degrees(Rotation.from_matrix(R).magnitude()))


def relative_rotation(direction: np.ndarray, delta_rad: float) -> np.ndarray:
    """(3, 3) rotation by `delta_rad` about `direction` (3,)."""
    return Rotation.from_rotvec(_unit(direction, "direction") * float(delta_rad)).as_matrix()


def part_motion_error(pred: Joint, gt: Joint) -> float:
    """Part Motion of one matched pair of same-type joints: revolute: geodesic angle (degrees) between the
    start -> end rotations; prismatic: |t_pred - t_gt| (object units) of the start -> end translations."""
    if pred.type != gt.type:
        raise ValueError(f"part motion needs joints of one type, got {pred.type} and {gt.type}")
    dp, dg = pred.value_end - pred.value_start, gt.value_end - gt.value_start
    if gt.type == "revolute":
        return rotation_geodesic_deg(relative_rotation(pred.direction, dp), relative_rotation(gt.direction, dg))
    # translation vectors, so a flipped axis with a negated value is no error
    return float(np.linalg.norm(dp * _unit(pred.direction, "pred") - dg * _unit(gt.direction, "gt")))


def below_floor(joint: Joint, object_diagonal: float) -> bool:
    """Whether `joint` moves start -> end by at most FLOOR_DEG degrees (revolute) or FLOOR_REL x
    `object_diagonal` (prismatic): a part the accuracy target allows to go undetected."""
    delta = abs(joint.value_end - joint.value_start)
    if joint.type == "revolute":
        return bool(np.degrees(delta) <= FLOOR_DEG)
    return bool(delta <= FLOOR_REL * object_diagonal)


def maps_onto_itself(joint: Joint, mesh: trimesh.Trimesh, n: int = 5000, seed: int = 0) -> bool:
    """Whether `joint`'s own start -> end motion leaves its part `mesh` (start state) on its own surface: a
    wheel spinning on its axle, a round cap turning about its own axis. Samples of the surface, moved, lie
    no farther from the samples than a second, independent sample does (within SYMMETRY_RATIO); on 179,
    3763, 101773, 102442, 12428, 41083 and 45940 the self-mapping turns gave 0.98-1.03, every other joint
    1.66 or more (a button pressed 1.7 mm into its hole), a drawer sliding along itself 4.0."""
    pts = sample_surface(mesh, n, seed)
    moved = transform_points(joint_transform(joint.type, joint.origin, joint.direction,
                                             joint.value_end - joint.value_start), pts)
    tree = cKDTree(pts)
    floor = tree.query(sample_surface(mesh, n, seed + 1))[0].mean()
    return bool(tree.query(moved)[0].mean() <= SYMMETRY_RATIO * floor)


def allowed_missing(joint: Joint, part_mesh: Callable[[], trimesh.Trimesh | None],
                    object_diagonal: float) -> str | None:
    """Why a GT joint may go undetected: "small" (below_floor), "symmetric" (maps_onto_itself: its surface
    ends where it began, so the motion shows in colour at most), or None: a part the twin must have.
    part_mesh() gives the joint's GT part at the start state, or None; it is called only for a joint that
    is not small (a keyboard's 115 keys need no mesh)."""
    if below_floor(joint, object_diagonal):
        return "small"
    mesh = part_mesh()
    if mesh is not None and len(mesh.faces) and maps_onto_itself(joint, mesh):
        return "symmetric"
    return None


@dataclass
class JointErrors:
    axis_ang: float  # degrees
    axis_pos: float | None  # units of 0.1; None for prismatic joints
    part_motion: float  # degrees (revolute) or object units (prismatic)

    @property
    def cost(self) -> float:
        """The matching cost: Axis Ang + Axis Pos + Part Motion (DESIGN.md)."""
        return self.axis_ang + (self.axis_pos or 0.0) + self.part_motion


def joint_errors(pred: Joint, gt: Joint) -> JointErrors:
    """All joint metrics of a predicted joint against a GT joint of the same type."""
    pos = axis_position(pred.origin, pred.direction, gt.origin, gt.direction) if gt.type == "revolute" else None
    return JointErrors(axis_angle_deg(pred.direction, gt.direction), pos, part_motion_error(pred, gt))


def sample_surface(mesh: trimesh.Trimesh, n: int = CD_SAMPLES, seed: int = 0) -> np.ndarray:
    """(n, 3) points sampled uniformly by area on `mesh`, seeded."""
    if len(mesh.faces) == 0 or not np.isfinite(mesh.area) or mesh.area <= 0:
        raise ValueError("mesh has no surface area to sample")
    pts, _ = trimesh.sample.sample_surface(mesh, int(n), seed=np.random.default_rng(seed))
    return np.asarray(pts, dtype=float)


def chamfer_points(a: np.ndarray, b: np.ndarray) -> float:
    """Chamfer distance of point sets a (n, 3) and b (m, 3): mean squared NN distance a->b plus b->a, x1000."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3 or b.ndim != 2 or b.shape[1] != 3 or len(a) == 0 or len(b) == 0:
        raise ValueError("points must be non-empty (n, 3) arrays")
    d_ab, _ = cKDTree(b).query(a, k=1)
    d_ba, _ = cKDTree(a).query(b, k=1)
    return float(CD_SCALE * (np.mean(d_ab ** 2) + np.mean(d_ba ** 2)))


def chamfer_distance(mesh_a: trimesh.Trimesh, mesh_b: trimesh.Trimesh, n: int = CD_SAMPLES,
                     seed: int = 0) -> float:
    """Chamfer distance x1000 of two meshes from `n` area-weighted samples each (same seed for both, so
    identical meshes give exactly 0)."""
    return chamfer_points(sample_surface(mesh_a, n, seed), sample_surface(mesh_b, n, seed))
