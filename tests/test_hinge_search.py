"""A hinge whose fitted pivot sits a few voxels off and whose angle is a degree or two off (ICP's shallow
optimum on a door that shows little common surface in its two states) is found again by the grid search;
a right hinge is left as it is."""

from __future__ import annotations

import numpy as np

from iaao_twin import joint_fit
from iaao_twin.hinge_search import search_hinge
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
