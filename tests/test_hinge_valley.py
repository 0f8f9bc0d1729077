"""A long lid turned about its hinge, fitted with its pivot slid along the line that slides the turned lid
along its own length: ICP stays there (only the lid's end faces would pull, and they are out of reach), the
scan along the weakest direction finds the hinge; a right hinge is left alone."""

from __future__ import annotations

import numpy as np

import trimesh

from iaao_twin import joint_fit, part_motion
from iaao_twin.hinge_valley import scan_hinge
from iaao_twin.part_motion import rotation_about
from test_export_fixtures import box_between

VOXEL = 0.008
AXIS = np.array([0.0, 1.0, 0.0])
ANGLE = np.radians(69.0)


def _samples(mesh, n: int, seed: int):
    """n area-weighted points on the mesh and their faces' normals, seeded: ((n, 3), (n, 3))."""
    p, f = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return p, mesh.face_normals[f]


def _scene(lid_lo, lid_hi, seed: int = 0):
    """The lid's start points, and the end cloud: the base under it and the lid turned about its far
    bottom edge; returns (P, Pn, Q, Qn, hinge (3,))."""
    hinge = np.array([lid_hi[0], 0.0, lid_lo[2]])
    lid = box_between(lid_lo, lid_hi)
    base = box_between((lid_lo[0], lid_lo[1], lid_lo[2] - 0.05), (lid_hi[0] + 0.1, lid_hi[1], lid_lo[2] - 0.01))
    P, Pn = _samples(lid, 12000, seed)
    B, Bn = _samples(base, 12000, seed + 1)
    L, Ln = _samples(lid.copy().apply_transform(rotation_about(AXIS, hinge, ANGLE)), 12000, seed + 2)
    return P, Pn, np.concatenate([B, L]), np.concatenate([Bn, Ln]), hinge


def _slid(hinge, voxels):
    """The turn with its pivot moved so that the turned lid slides `voxels` along its own length."""
    R = rotation_about(AXIS, hinge, ANGLE)[:3, :3]
    shift = np.linalg.lstsq(np.eye(3) - R, R @ [1.0, 0.0, 0.0] * voxels * VOXEL, rcond=None)[0]
    return rotation_about(AXIS, hinge + shift, ANGLE)


def _off_axis(T, P, hinge) -> float:
    r = joint_fit.fit_joint(T, P).origin - hinge
    return float(np.linalg.norm(r - (r @ AXIS) * AXIS))


def test_a_long_lids_pivot_slid_along_its_length_is_found_again():
    P, Pn, Q, Qn, hinge = _scene((0.0, -0.1, 0.0), (1.2, 0.1, 0.03))
    stuck = part_motion.refine_motion(P, Pn, Q, Qn, _slid(hinge, 8), VOXEL)
    assert _off_axis(stuck, P, hinge) > 4 * VOXEL  # what ICP alone leaves
    found = scan_hinge(stuck, P, Pn, Q, Qn, VOXEL)
    assert found is not None and found.score_after > found.score_before
    assert _off_axis(found.T, P, hinge) < 0.2 * VOXEL
    m = joint_fit.fit_joint(found.T, P)
    assert m.type == "revolute" and abs(np.degrees(m.value) - 69.0) < 0.05


def test_a_right_hinge_is_left_alone():
    # a long lid (scanned: its pivot's weak direction) and a part as deep as it is long
    for lo, hi in (((0.0, -0.1, 0.0), (1.2, 0.1, 0.03)), ((0.0, -0.15, 0.0), (0.3, 0.15, 0.3))):
        P, Pn, Q, Qn, hinge = _scene(lo, hi)
        assert scan_hinge(rotation_about(AXIS, hinge, ANGLE), P, Pn, Q, Qn, VOXEL) is None
