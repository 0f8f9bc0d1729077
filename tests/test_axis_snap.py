"""Joint axes along gravity: a door whose free fit came out tilted (its plate turned within its own plane)
gets its vertical hinge back, a drawer's slide comes out level, and a hinge that really is tilted keeps
its own axis."""

from __future__ import annotations

import numpy as np

from iaao_twin import joint_fit
from iaao_twin.axis_snap import snap_axis
from iaao_twin.part_motion import rotation_about
from test_export_fixtures import box_between, surface_samples

VOXEL = 0.008
UP = np.array([0.0, 0.0, 1.0])
BODY = ((-0.2, -0.2, 0.0), (0.2, 0.2, 0.4))
DOOR = ((0.2, -0.18, 0.02), (0.22, 0.18, 0.38))
HINGE = np.array([0.21, -0.18, 0.0])  # the door's edge at y = -0.18




def _scene(part, motion):
    """The part's start points and normals, and the end state (body + moved part) in the start world."""
    rng = np.random.default_rng(0)
    P, Pn = surface_samples([part], 6000, rng)
    B, Bn = surface_samples([box_between(*BODY)], 12000, rng)
    Qp, Qpn = surface_samples([part.copy().apply_transform(motion)], 6000, rng)
    return P, Pn, np.concatenate([B, Qp]), np.concatenate([Bn, Qpn])


def test_a_door_tilted_within_its_plane_turns_about_a_vertical_hinge_again():
    door = box_between(*DOOR)
    opened = rotation_about(UP, HINGE, np.radians(50))
    P, Pn, Q, Qn = _scene(door, opened)
    # the free fit's mistake: the plate turned 4 degrees about its own normal, its face still on the end's
    normal = opened[:3, :3] @ np.array([1.0, 0.0, 0.0])
    centre = (opened[:3, :3] @ door.bounds.mean(0)) + opened[:3, 3]
    free = rotation_about(normal, centre, np.radians(4)) @ opened
    tilted = joint_fit.fit_joint(free, P)
    assert np.degrees(np.arccos(abs(tilted.direction @ UP))) > 2.0
    snap = snap_axis(free, np.eye(4), P, Pn, Q, Qn, VOXEL, UP)
    assert snap is not None and snap.kind == "vertical"
    assert snap.matched_snap > snap.matched_free
    m = joint_fit.fit_joint(snap.T, P)
    assert m.type == "revolute" and abs(abs(m.direction @ UP) - 1) < 1e-9
    assert abs(np.degrees(m.value) - 50) < 0.2
    assert np.linalg.norm(np.cross(HINGE - m.origin, m.direction)) < 0.25 * VOXEL


def test_a_hinge_that_is_really_tilted_keeps_its_axis():
    door = box_between(*DOOR)
    axis = rotation_about(np.array([0.0, 1.0, 0.0]), np.zeros(3), np.radians(6))[:3, :3] @ UP
    opened = rotation_about(axis, HINGE, np.radians(50))
    P, Pn, Q, Qn = _scene(door, opened)
    assert snap_axis(opened, np.eye(4), P, Pn, Q, Qn, VOXEL, UP) is None


def test_a_drawer_slides_level():
    drawer = box_between((0.05, -0.15, 0.05), (0.25, 0.15, 0.15))
    pulled = np.eye(4)
    pulled[:3, 3] = [0.2, 0.0, 0.0]
    P, Pn, Q, Qn = _scene(drawer, pulled)
    # the free fit: a little tilt and a slide that climbs
    free = rotation_about(np.array([0.0, 1.0, 0.0]), drawer.bounds.mean(0), np.radians(0.5)) @ pulled
    free[:3, 3] += [0.0, 0.0, 0.006]
    assert abs(joint_fit.fit_joint(free, P).direction @ UP) > 0.02
    snap = snap_axis(free, np.eye(4), P, Pn, Q, Qn, VOXEL, UP)
    assert snap is not None and snap.kind == "horizontal"
    m = joint_fit.fit_joint(snap.T, P)
    assert m.type == "prismatic" and abs(m.direction @ UP) < 1e-9
    assert abs(m.value - 0.2) < 0.1 * VOXEL and abs(m.direction[0]) > 1 - 1e-5
