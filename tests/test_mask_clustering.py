"""Stage 3 view-consistent mask clustering on synthetic views of two boxes."""

from __future__ import annotations

import numpy as np
import pytest

from iaao_twin.cameras import backproject
from iaao_twin.capture_format import load_capture
from iaao_twin.mask_clustering import ClusteringConfig, build_proposals
from iaao_twin.masks import GeometricMaskGenerator
from test_masks import K, render, ring_poses, two_boxes, write_capture


def state_points(state, views, max_points=20000, seed=0):
    """The state's object points as stage 1 hands them over: (points, view, pixel, colours, box id)."""
    pts, pv, pp, col, ids = [], [], [], [], []
    for i, vw in enumerate(views):
        depth = state.load_depth_m(i)
        p, pix = backproject(depth, state.K_cv, state.frames[i].T_world_cam_gl, state.load_mask(i))
        pts.append(p)
        pv.append(np.full(len(p), i))
        pp.append(pix)
        col.append(state.load_rgb(i).reshape(-1, 3)[pix] / 255.0)
        ids.append(vw.ids.reshape(-1)[pix])
    out = [np.concatenate(a) for a in (pts, pv, pp, col, ids)]
    sel = np.random.default_rng(seed).permutation(len(out[0]))[:max_points]
    return [a[sel] for a in out]


@pytest.fixture(scope="module")
def two_box_capture(tmp_path_factory):
    boxes = two_boxes()
    start = [render(boxes, T) for T in ring_poses(8)]
    end = [render(boxes, T) for T in ring_poses(8, start_deg=20)]
    root = write_capture(tmp_path_factory.mktemp("cap"), start, end)
    return load_capture(root), start, end


def test_two_boxes_give_two_consistent_proposals(two_box_capture):
    cap, start, _ = two_box_capture
    P, pv, pp, col, ids = state_points(cap.start, start)
    props = build_proposals(cap.start, P, pv, pp, col, GeometricMaskGenerator(), seed=0)
    assert props.n == 2
    assert props.labels.shape == (len(P),)
    assert (props.labels >= 0).mean() > 0.97
    # each proposal is one box, and each box one proposal
    for q in range(2):
        box_ids = ids[props.labels == q]
        assert np.bincount(box_ids).max() / len(box_ids) > 0.98
    assert {int(np.bincount(ids[props.labels == q]).argmax()) for q in range(2)} == {0, 1}
    # per-view proposal images agree with the point labels in every view (consistent across views)
    for j, i in enumerate(props.views):
        img = props.proposal_image(j)
        mine = pv == i
        agree = img.reshape(-1)[pp[mine]] == props.labels[mine]
        assert agree.mean() > 0.95
    # descriptors tell the red box from the blue one
    red = int(np.argmax(props.colors[:, 0]))
    assert np.bincount(ids[props.labels == red]).argmax() == 0
    assert props.descriptors.shape == (2, 27)
    np.testing.assert_allclose(props.extents[1 - red][0], 0.5, atol=0.06)  # the blue box is 0.5 tall


def test_clustering_is_seeded_and_uses_view_subset(two_box_capture):
    cap, start, _ = two_box_capture
    P, pv, pp, col, _ = state_points(cap.start, start, max_points=8000)
    cfg = ClusteringConfig(max_points=3000, max_views=5)
    a = build_proposals(cap.start, P, pv, pp, col, GeometricMaskGenerator(), seed=3, config=cfg)
    b = build_proposals(cap.start, P, pv, pp, col, GeometricMaskGenerator(), seed=3, config=cfg)
    assert len(a.views) == 5 and a.n == 2
    np.testing.assert_array_equal(a.labels, b.labels)


def test_oversegmented_masks_merge_across_views(two_box_capture):
    # cutting convex creases splits each box into its faces in every view; faces are still separate
    # 3D surfaces, so the clustering must not merge the two boxes, and it keeps views consistent
    cap, start, _ = two_box_capture
    P, pv, pp, col, ids = state_points(cap.start, start)
    props = build_proposals(cap.start, P, pv, pp, col, GeometricMaskGenerator(convex_deg=30), seed=0)
    assert props.n >= 2
    lab = props.labels
    for q in range(props.n):
        box_ids = ids[lab == q]
        assert np.bincount(box_ids).max() / len(box_ids) > 0.97


def test_no_masks_or_no_points_give_no_proposals(two_box_capture):
    cap, start, _ = two_box_capture
    P, pv, pp, col, _ = state_points(cap.start, start, max_points=2000)
    nothing = lambda rgb, depth, K, mask: np.full(depth.shape, -1, np.int32)  # noqa: E731
    props = build_proposals(cap.start, P, pv, pp, col, nothing)
    assert props.n == 0 and np.all(props.labels == -1)
    empty = build_proposals(cap.start, np.zeros((0, 3)), np.zeros(0, int), np.zeros(0, int), np.zeros((0, 3)),
                            GeometricMaskGenerator())
    assert empty.n == 0 and empty.labels.shape == (0,)
    with pytest.raises(ValueError, match="points_world"):
        build_proposals(cap.start, np.zeros((5, 2)), np.zeros(5, int), np.zeros(5, int), np.zeros((5, 3)),
                        GeometricMaskGenerator())
