"""A long lid turned about its hinge, fitted with its pivot slid along the line that slides the turned lid
along its own length: ICP stays there (only the lid's end faces would pull, and they are out of reach), the
scan along the weakest direction finds the hinge; a right hinge is left alone."""

from __future__ import annotations

import numpy as np

import trimesh

from iaao_twin import joint_fit, part_motion
from iaao_twin.hinge_valley import HingeValleyConfig, scan_hinge
from iaao_twin.joints import rotation_angle_deg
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


def test_a_shorter_lids_pivot_is_scanned_under_the_default_gate():
    # a 0.4-unit lid: its pivot's weak direction is between 5 and 20 times weaker than the other (45940's
    # noisy door measured 10); ICP leaves it 6.5 voxels off, the default gate (5) scans it, 20 did not
    P, Pn, Q, Qn, hinge = _scene((0.0, -0.1, 0.0), (0.4, 0.1, 0.03))
    stuck = part_motion.refine_motion(P, Pn, Q, Qn, _slid(hinge, 8), VOXEL)
    assert _off_axis(stuck, P, hinge) > 4 * VOXEL
    found = scan_hinge(stuck, P, Pn, Q, Qn, VOXEL)
    assert found is not None and _off_axis(found.T, P, hinge) < 0.2 * VOXEL
    assert scan_hinge(stuck, P, Pn, Q, Qn, VOXEL, HingeValleyConfig(weak_ratio=20.0)) is None
    assert scan_hinge(rotation_about(AXIS, hinge, ANGLE), P, Pn, Q, Qn, VOXEL) is None


def test_a_part_mostly_unseen_in_the_other_state_is_not_scanned():
    # the lid with an inside block that no end view sees (an oven door's inside faces into the body once
    # it turns): under a fifth of its points can land on the end surface at any pivot, too little to go
    # on; the landing is refused (min_share 0.5), though here it would be right
    P, Pn, Q, Qn, hinge = _scene((0.0, -0.1, 0.0), (0.4, 0.1, 0.03))
    H, Hn = _samples(box_between((0.05, -0.09, 0.031), (0.35, 0.09, 0.06)), 40000, 7)
    P, Pn = np.concatenate([P, H]), np.concatenate([Pn, Hn])
    stuck = part_motion.refine_motion(P, Pn, Q, Qn, _slid(hinge, 8), VOXEL)
    assert scan_hinge(stuck, P, Pn, Q, Qn, VOXEL) is None
    found = scan_hinge(stuck, P, Pn, Q, Qn, VOXEL, HingeValleyConfig(min_share=0.0))
    assert found is not None and found.score_after < 0.5


def test_a_landing_turned_another_way_is_not_a_pivot_moved():
    # the end shows the lid turned 78 degrees, the motion scanned turns it 69 about a pivot slid along the
    # weak line: landings from starts along that line swing onto it (asym_desk's noisy door landed 40
    # degrees from its turn), which is another motion, not a pivot correction
    lo, hi = (0.0, -0.1, 0.0), (1.2, 0.1, 0.03)
    P, Pn, _, _, hinge = _scene(lo, hi)
    lid = box_between(lo, hi)
    Q, Qn = _samples(lid.copy().apply_transform(rotation_about(AXIS, hinge, np.radians(78.0))), 12000, 5)
    stuck = _slid(hinge, 8)
    swung = scan_hinge(stuck, P, Pn, Q, Qn, VOXEL, HingeValleyConfig(weak_ratio=1.0, max_turn_change_deg=180.0))
    assert swung is not None and rotation_angle_deg(stuck[:3, :3].T @ swung.T[:3, :3]) > 5.0
    assert scan_hinge(stuck, P, Pn, Q, Qn, VOXEL, HingeValleyConfig(weak_ratio=1.0)) is None


def test_a_part_found_in_part_is_sought_again_once_its_pivot_is_right():
    # the lid found with its hinge half only (its far half left over under a slid pivot): its right turn
    # explains the far half too, a part's worth of points; found whole, it regains nothing
    from iaao_twin.moving_parts import MovingPart
    from iaao_twin.reconstruct import _regained

    P, Pn, Q, Qn, hinge = _scene((0.0, -0.1, 0.0), (1.2, 0.1, 0.03))
    T = rotation_about(AXIS, hinge, ANGLE)
    pool_s, pool_e = np.ones(len(P), bool), np.arange(len(Q)) >= 12000
    half = np.flatnonzero(P[:, 0] > 0.6)
    args = (P, Pn, pool_s, Q, Qn, pool_e, 2.0 * VOXEL, 3000)
    assert _regained([MovingPart(T, half, np.zeros(0, int), len(half))], [np.eye(4), T], [1], *args) == [1]
    whole = np.arange(len(P))
    assert _regained([MovingPart(T, whole, np.zeros(0, int), len(P))], [np.eye(4), T], [1], *args) == []
    assert _regained([MovingPart(T, half, np.zeros(0, int), len(half))], [np.eye(4), T], [], *args) == []
