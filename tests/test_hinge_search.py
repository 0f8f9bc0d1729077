"""A hinge whose fitted pivot sits a few voxels off and whose angle is a degree or two off (ICP's shallow
optimum on a door that shows little common surface in its two states) is found again by the grid search;
a right hinge is left as it is."""

from __future__ import annotations

import numpy as np

from iaao_twin import joint_fit
from iaao_twin.hinge_search import search_hinge, search_hinge_or_refit
from iaao_twin.part_motion import rotation_about
from test_export_fixtures import box_between, surface_samples

VOXEL = 0.008
AXIS = np.array([0.0, -1.0, 0.0])
BODY = ((-0.2, -0.2, 0.0), (0.2, 0.2, 0.4))
DOOR = ((0.2, -0.18, 0.02), (0.22, 0.18, 0.38))
HINGE = np.array([0.21, 0.0, 0.02])  # the door's bottom edge: an oven's door


def _scene(motion):
    door = box_between(*DOOR)
    rng = np.random.default_rng(0)
    P, Pn = surface_samples([door], 6000, rng)
    B, Bn = surface_samples([box_between(*BODY)], 12000, rng)
    Qp, Qpn = surface_samples([door.copy().apply_transform(motion)], 6000, rng)
    return P, Pn, np.concatenate([B, Qp]), np.concatenate([Bn, Qpn])


def test_a_hinge_fitted_off_its_edge_is_found_again():
    opened = rotation_about(AXIS, HINGE, np.radians(70))
    P, Pn, Q, Qn = _scene(opened)
    off = rotation_about(AXIS, HINGE + [0.0, 0.0, -3 * VOXEL], np.radians(68.5))
    found = search_hinge(off, np.eye(4), P, Pn, Q, Qn, VOXEL)
    assert found is not None and found.score_after > found.score_before
    m = joint_fit.fit_joint(found.T, P)
    assert m.type == "revolute" and abs(np.degrees(m.value) - 70) < 0.2
    # the pivot lies on the true hinge line (a point on the axis, measured across it)
    r = m.origin - HINGE
    assert np.linalg.norm(r - (r @ AXIS) * AXIS) < 0.5 * VOXEL


def test_a_right_hinge_is_left_alone():
    opened = rotation_about(AXIS, HINGE, np.radians(70))
    P, Pn, Q, Qn = _scene(opened)
    found = search_hinge(opened, np.eye(4), P, Pn, Q, Qn, VOXEL)
    if found is not None:  # a sample's tie broken by a hair: the turn must stay where it was
        m = joint_fit.fit_joint(found.T, P)
        assert abs(np.degrees(m.value) - 70) < 0.1 and found.pivot_shift < 0.5 * VOXEL


def _tilted(deg: float) -> np.ndarray:
    """AXIS tilted by deg towards world z."""
    t = np.radians(deg)
    return np.cos(t) * AXIS + np.sin(t) * np.array([0.0, 0.0, 1.0])


def _axis_off_deg(T: np.ndarray, P: np.ndarray, axis: np.ndarray) -> float:
    d = np.asarray(joint_fit.fit_joint(T, P).direction)
    return float(np.degrees(np.arccos(min(1.0, abs(d @ axis)))))


def test_a_tilted_fit_gives_way_to_its_gravity_refit_searched():
    # the free fit tilted 2.5 deg off horizontal (axis_snap kept it: its ICP optimum was shallow), the
    # horizontal refit 3 voxels below the hinge and 1.5 deg short: searched, the refit fits as well
    P, Pn, Q, Qn = _scene(rotation_about(AXIS, HINGE, np.radians(70)))
    free = rotation_about(_tilted(2.5), HINGE + [0.0, 0.0, -VOXEL], np.radians(69.0))
    refit = rotation_about(AXIS, HINGE + [0.0, 0.0, -3 * VOXEL], np.radians(68.5))
    alone = search_hinge(free, np.eye(4), P, Pn, Q, Qn, VOXEL)
    assert alone is None or _axis_off_deg(alone.T, P, AXIS) > 2.0  # the search alone keeps the tilt
    found = search_hinge_or_refit(free, refit, np.eye(4), P, Pn, Q, Qn, VOXEL)
    assert found is not None and found.from_refit
    assert _axis_off_deg(found.T, P, AXIS) < 0.1
    assert abs(np.degrees(joint_fit.fit_joint(found.T, P).value) - 70) < 0.3


def test_a_hinge_that_really_is_tilted_keeps_its_axis():
    axis = _tilted(6.0)
    P, Pn, Q, Qn = _scene(rotation_about(axis, HINGE, np.radians(70)))
    free = rotation_about(axis, HINGE + [0.0, 0.0, -2 * VOXEL], np.radians(69.0))
    refit = rotation_about(AXIS, HINGE + [0.0, 0.0, -2 * VOXEL], np.radians(69.0))
    found = search_hinge_or_refit(free, refit, np.eye(4), P, Pn, Q, Qn, VOXEL)
    assert found is not None and not found.from_refit
    assert _axis_off_deg(found.T, P, axis) < 0.01
