"""Correspondence RANSAC, articulation sweeps and yaw-only ICP on synthetic inputs with known answers."""

from __future__ import annotations

import numpy as np

from iaao_twin import part_motion
from iaao_twin.global_align import icp, rot_z
from iaao_twin.joints import transform_points


def _motion_err(A: np.ndarray, B: np.ndarray, pts: np.ndarray) -> float:
    return float(np.abs(transform_points(A, pts) - transform_points(B, pts)).max())


def test_kabsch_recovers_a_rigid_motion():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(50, 3))
    T = part_motion.rotation_about(np.array([0.0, 0.6, 0.8]), np.array([0.2, 0.0, 0.1]), 1.1)
    assert _motion_err(part_motion.kabsch(p, transform_points(T, p)), T, p) < 1e-9


def test_ransac_separates_two_motions_among_outliers():
    rng = np.random.default_rng(1)
    door = rng.uniform([0, 0, 0], [0.02, 0.4, 0.6], size=(60, 3))
    drawer = rng.uniform([0, 0.42, 0], [0.02, 0.8, 0.3], size=(40, 3))
    T_door = part_motion.rotation_about(np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, 0.0]), np.deg2rad(60))
    T_drawer = np.eye(4)
    T_drawer[:3, 3] = [-0.25, 0.0, 0.0]
    junk = rng.uniform(0, 0.8, size=(40, 3))
    p = np.concatenate([door, drawer, junk])
    q = np.concatenate([transform_points(T_door, door), transform_points(T_drawer, drawer),
                        rng.uniform(-0.5, 0.8, size=(40, 3))])
    found = part_motion.ransac_motions(p, q, thr=0.01, min_inliers=12, seed=0)
    assert len(found) == 2
    assert found[0][1] == 60 and found[1][1] == 40
    assert _motion_err(found[0][0], T_door, door) < 1e-6
    assert _motion_err(found[1][0], T_drawer, drawer) < 1e-6


def test_sweep_contains_the_edge_hinge_and_the_slide():
    rng = np.random.default_rng(2)
    plate = rng.uniform([0, 0, 0], [0.01, 0.5, 0.8], size=(2000, 3))  # a door front: hinge at y = 0 edge
    T_hinge = part_motion.rotation_about(np.array([0.0, 0.0, 1.0]), np.array([0.005, 0.0, 0.4]), np.deg2rad(-42))
    hyps = part_motion.sweep_hypotheses(plate, size=1.0, angle_step_deg=3.0, slide_step=0.01)
    assert min(_motion_err(T, T_hinge, plate) for T in hyps) < 0.02  # within one grid step at the far edge
    T_slide = np.eye(4)
    T_slide[:3, 3] = [-0.203, 0.0, 0.0]
    assert min(_motion_err(T, T_slide, plate) for T in hyps) < 0.006


def test_yaw_only_icp_keeps_z_up_and_fix_z_keeps_the_height():
    rng = np.random.default_rng(3)
    # an L-shaped corner of two vertical walls plus a floor: a rigid yaw + shift is fully determined
    a = np.c_[rng.uniform(0, 1, 800), np.zeros(800), rng.uniform(0, 0.5, 800)]
    b = np.c_[np.zeros(800), rng.uniform(0, 1, 800), rng.uniform(0, 0.5, 800)]
    c = np.c_[rng.uniform(0, 1, 800), rng.uniform(0, 1, 800), np.zeros(800)]
    P = np.concatenate([a, b, c])
    N = np.concatenate([np.tile([0, 1.0, 0], (800, 1)), np.tile([1.0, 0, 0], (800, 1)), np.tile([0, 0, 1.0], (800, 1))])
    T = rot_z(np.deg2rad(4))
    T[:3, 3] = [0.02, -0.01, 0.01]
    Q, Qn = transform_points(T, P), N @ T[:3, :3].T
    est = icp(P, N, Q, Qn, np.eye(4), max_dist=0.1, iters=50, yaw_only=True)
    assert _motion_err(est, T, P) < 1e-4
    assert abs(est[2, 2] - 1) < 1e-12
    flat = icp(P, N, Q, Qn, np.eye(4), max_dist=0.1, iters=50, yaw_only=True, fix_z=True)
    assert abs(flat[2, 3]) < 1e-12
