"""A door's twin motion (the plate turned the other way about its middle) is replaced by the turn about
its hinge, which runs along the body; a door already turning about its hinge is left alone."""

from __future__ import annotations

import numpy as np

from iaao_twin import joint_fit
from iaao_twin.gaussians import StateImages
from iaao_twin.hinge_flip import hinge_flip
from iaao_twin.part_motion import rotation_about
from test_export_fixtures import box_between, surface_samples
from test_masks import render, ring_poses

W = H = 128
K = np.array([[120.0, 0, W / 2], [0, 120.0, H / 2], [0, 0, 1]])
VOXEL = 0.008
HINGE = np.array([0.21, 0.0, 0.02])  # the door's bottom edge, along y
OPEN = rotation_about(np.array([0.0, 1.0, 0.0]), HINGE, np.radians(70))  # the top swings out and down



def _images(meshes):
    views = [render([(m, (150, 150, 150)) for m in meshes], T, K, W, H) for T in ring_poses(12, 1.4, 0.9)]
    return StateImages(depth_m=np.stack([v.depth_m for v in views]), mask=np.stack([v.ids >= 0 for v in views]),
                       rgb=np.stack([v.rgb for v in views]), K_cv=K,
                       T_world_cam_gl=np.stack([v.T_world_cam_gl for v in views]))



def _scene(seen_only: bool = False):
    """A door on a box, closed at the start and opened by OPEN at the end: the door's start points and
    normals, the end points and normals (body and door), the opened door's points, the body's, the two
    states' views and the door's twin motion (the plate turned the other way, 110 degrees about its centre
    line, lands on itself). seen_only: the door's start points are its front only and its end points its
    inside only (an oven's door seen from above)."""
    body = [box_between((-0.2, -0.2, 0), (0.2, 0.2, 0.4))]
    door = box_between((0.2, -0.18, 0.02), (0.22, 0.18, 0.38))
    opened = door.copy().apply_transform(OPEN)
    rng = np.random.default_rng(0)
    P, Pn = surface_samples([door], 6000, rng)
    Q_door, Qn_door = surface_samples([opened], 6000, rng)
    if seen_only:
        P, Pn = P[Pn[:, 0] > 0.9], Pn[Pn[:, 0] > 0.9]
        Q_door, Qn_door = Q_door[Qn_door[:, 2] > 0.5], Qn_door[Qn_door[:, 2] > 0.5]
    B, Bn = surface_samples(body, 12000, rng)
    Q, Qn = np.concatenate([B, Q_door]), np.concatenate([Bn, Qn_door])
    start, end = _images(body + [door]), _images(body + [opened])
    twin = OPEN @ rotation_about(np.array([0.0, 1.0, 0.0]), door.bounds.mean(0), np.pi)
    return P, Pn, Q, Qn, Q_door, B, start, end, twin


def test_a_doors_twin_motion_gives_way_to_its_hinge():
    P, Pn, Q, Qn, Q_door, B, start, end, twin = _scene()
    assert joint_fit.fit_joint(twin, P).type == "revolute"
    flip = hinge_flip(twin, P, Pn, Q, Qn, Q_door, B, start, end, np.eye(4), VOXEL)
    assert flip is not None
    m = joint_fit.fit_joint(flip.T, P)
    assert abs(abs(np.degrees(m.value)) - 70) < 1.0
    assert abs(abs(m.direction[1]) - 1) < 1e-3
    assert np.linalg.norm(np.cross(HINGE - m.origin, m.direction)) < 2 * VOXEL  # the axis is the hinge
    assert flip.axis_rest > 0.1 and flip.twin_axis_rest < 0.02
    # the hinge's own turn is left as it is
    assert hinge_flip(OPEN, P, Pn, Q, Qn, Q_door, B, start, end, np.eye(4), VOXEL) is None


def test_a_twin_that_icp_would_drift_is_taken_as_it_is():
    # the cameras see the closed door's front and the opened door's inside only (an oven's door seen from
    # above): ICP of the twin has little to hold on to and drifts (to about 87 degrees here), the grid
    # search goes to 75 degrees with its axis off the body, and the twin as it is turns the plate about its
    # hinge
    P, Pn, Q, Qn, Q_door, B, start, end, twin = _scene(seen_only=True)
    flip = hinge_flip(twin, P, Pn, Q, Qn, Q_door, B, start, end, np.eye(4), VOXEL)
    assert flip is not None
    m = joint_fit.fit_joint(flip.T, P)
    assert abs(abs(np.degrees(m.value)) - 70) < 0.5
    assert np.linalg.norm(np.cross(HINGE - m.origin, m.direction)) < 3 * VOXEL
