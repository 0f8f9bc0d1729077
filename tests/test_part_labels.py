"""Tests of the per-point part labels (part_labels)."""

from __future__ import annotations

import numpy as np

from iaao_twin import gaussians as gs
from iaao_twin import part_labels


def _floor_scene():
    """Two cameras 1 m above a floor at z=0 (depth 1 everywhere), floor points (100, 3) at x, y in
    [0.2, 0.5], and a lift by 0.5 along z as part 1's motion."""
    K = np.array([[50.0, 0, 32], [0, 50.0, 32], [0, 0, 1]])
    cams = np.stack([np.eye(4), np.eye(4)])
    cams[:, 2, 3] = 1.0
    cams[1, 0, 3] = 0.02
    obs = gs.StateImages(depth_m=np.ones((2, 64, 64), np.float32), mask=np.ones((2, 64, 64), bool),
                         rgb=np.zeros((2, 64, 64, 3), np.uint8), K_cv=K, T_world_cam_gl=cams)
    g = np.linspace(0.2, 0.5, 10)
    floor = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    floor = np.c_[floor, np.zeros(len(floor))]
    lift = np.eye(4)
    lift[2, 3] = 0.5
    return obs, floor, lift


def test_points_seen_in_one_state_only_take_a_label_the_other_state_allows():
    # two cameras look down at a floor (the base, at z=0, seen in both states). The end state also shows
    # a point at z=0.5 that no motion explains; its neighbours are base points, but the base motion
    # (identity) would put it where the start cameras saw through to the floor, while part 1's motion
    # (a lift by 0.5) carries it back onto the floor: it must take label 1. A point that every label
    # would put in free space is left out (-1).
    obs, floor, lift = _floor_scene()
    ps = floor
    qe = np.vstack([floor, [[0.0, 0.0, 0.5], [0.05, 0.0, 0.75]]])
    motions = [np.eye(4), lift]
    _, lab_e = part_labels.assign_labels(ps, qe, motions, {}, {}, tau=0.02,
                                          visibility=(obs, obs, np.eye(4), 0.01))
    assert lab_e[:-2].tolist() == [0] * len(floor)
    assert lab_e[-2:].tolist() == [1, -1]
    _, lab_plain = part_labels.assign_labels(ps, qe, motions, {}, {}, tau=0.02)
    assert lab_plain[-2] == 0  # the neighbour vote alone gets it wrong


def test_backed_marks_labels_with_evidence_and_not_bare_votes():
    # floor points fit the base motion (backed); a point no motion explains is backed when the visibility
    # rule leaves it one label, and not backed when the neighbour vote alone decided it (no visibility)
    obs, floor, lift = _floor_scene()
    qe = np.vstack([floor, [[0.0, 0.0, 0.5]]])
    _, lab_e, _, backed_e = part_labels.assign_labels_backed(floor, qe, [np.eye(4), lift], {}, {}, tau=0.02,
                                                             visibility=(obs, obs, np.eye(4), 0.01))
    assert lab_e[-1] == 1 and backed_e.all()
    _, lab_v, _, backed_v = part_labels.assign_labels_backed(floor, qe, [np.eye(4), lift], {}, {}, tau=0.02)
    assert lab_v[-1] == 0 and backed_v[:-1].all() and not backed_v[-1]
