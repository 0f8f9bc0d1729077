"""Stage 4 cross-state association on synthetic two-state captures with a known motion."""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from iaao_twin.association import associate, score_matrix, shape_similarity
from iaao_twin.capture_format import load_capture
from iaao_twin.mask_clustering import build_proposals
from iaao_twin.masks import GeometricMaskGenerator
from test_mask_clustering import state_points
from test_masks import render, ring_poses, two_boxes, write_capture


def motion(deg=35.0, t=(0.1, 0.15, 0.0)):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", deg, degrees=True).as_matrix()
    T[:3, 3] = t
    return T


def proposals_of(tmp_path, boxes_start, boxes_end):
    start = [render(boxes_start, T) for T in ring_poses(8)]
    end = [render(boxes_end, T) for T in ring_poses(8, start_deg=20)]
    cap = load_capture(write_capture(tmp_path, start, end))
    out = []
    for state, views in ((cap.start, start), (cap.end, end)):
        P, pv, pp, col, ids = state_points(state, views)
        props = build_proposals(state, P, pv, pp, col, GeometricMaskGenerator(), seed=0)
        box_of = [int(np.bincount(ids[props.labels == q]).argmax()) for q in range(props.n)]
        out.append((props, P, box_of))
    return out


def test_moved_box_pairs_with_itself_and_a_new_box_stays_unmatched(tmp_path):
    green = trimesh.creation.box((0.2, 0.2, 0.12))
    green.apply_translation((0.0, -0.45, 0.06))
    boxes_end = two_boxes(motion_of_b=motion()) + [(green, (40, 190, 60))]
    (ps, Ps, box_s), (pe, Pe, box_e) = proposals_of(tmp_path, two_boxes(), boxes_end)
    assert ps.n == 2 and pe.n == 3
    matches = associate(ps, Ps, pe, Pe)
    assert len(matches) == 2
    for i, j, score in matches:
        assert box_s[i] == box_e[j]
        assert score > 0.7
    assert 2 not in {box_e[j] for _, j, _ in matches}


def test_shape_alone_pairs_same_coloured_boxes(tmp_path):
    grey = lambda boxes: [(m, (150, 150, 150)) for m, _ in boxes]  # noqa: E731
    (ps, Ps, box_s), (pe, Pe, box_e) = proposals_of(tmp_path, grey(two_boxes()),
                                                    grey(two_boxes(motion_of_b=motion(-50, (0.2, -0.1, 0)))))
    assert ps.n == 2 and pe.n == 2
    S = score_matrix(ps, Ps, pe, Pe)
    matches = associate(ps, Ps, pe, Pe)
    assert len(matches) == 2 and all(box_s[i] == box_e[j] for i, j, _ in matches)
    # the right pairing beats the crossed one clearly
    right = sum(S[i, j] for i, j, _ in matches)
    wrong = S[0, 1 - matches[0][1]] + S[1, matches[0][1]]
    assert right - wrong > 0.1


def test_score_threshold_and_empty_inputs():
    a = np.array([[0.5, 0.3, 0.2]])
    np.testing.assert_allclose(shape_similarity(a, a), [[1.0]])
    assert shape_similarity(a, a * 2)[0, 0] < 0.6
    from iaao_twin.mask_clustering import Proposals
    empty = Proposals(np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 24)),
                      np.zeros((0, 3)), np.zeros(0, int))
    assert associate(empty, np.zeros((0, 3)), empty, np.zeros((0, 3))) == []


def test_position_prior_breaks_ties_between_identical_boxes(tmp_path):
    # two identical grey cubes: appearance cannot tell them apart, a prior alignment can
    def cubes(shift):
        out = []
        for x in (-0.3, 0.3):
            m = trimesh.creation.box((0.25, 0.25, 0.25))
            m.apply_translation((x + shift, 0, 0.125))
            out.append((m, (150, 150, 150)))
        return out
    (ps, Ps, box_s), (pe, Pe, box_e) = proposals_of(tmp_path, cubes(0.0), cubes(0.05))
    T = np.eye(4)
    T[0, 3] = -0.05  # end -> start
    matches = associate(ps, Ps, pe, Pe, T_start_from_end=T)
    assert len(matches) == 2 and all(box_s[i] == box_e[j] for i, j, _ in matches)
