"""The base's unseen bottom: capped under a closed box, open under a table and under a raised floor."""

from __future__ import annotations

import numpy as np
import trimesh

from iaao_twin.cameras import backproject
from iaao_twin.gaussians import StateImages
from iaao_twin.ground_cap import ground_cap
from test_export_fixtures import box_between
from test_masks import K, render, ring_poses

VOXEL = 0.01


def _box(lo, hi):
    return box_between(lo, hi), (150, 120, 90)


def _observe(meshes, n_views=12):
    """Ring views from above (about 27 degrees of elevation): (surface points (n, 3), [(images, I)])."""
    views = [render(meshes, T) for T in ring_poses(n_views)]
    pts = np.concatenate([backproject(v.depth_m, K, v.T_world_cam_gl, v.ids >= 0)[0] for v in views])
    obs = StateImages(depth_m=np.stack([v.depth_m for v in views]), mask=np.stack([v.ids >= 0 for v in views]),
                      rgb=np.stack([v.rgb for v in views]), K_cv=K,
                      T_world_cam_gl=np.stack([v.T_world_cam_gl for v in views]))
    return pts, [(obs, np.eye(4))]


def test_a_closed_box_gets_its_bottom():
    pts, views = _observe([_box((-0.2, -0.15, 0), (0.2, 0.15, 0.3))])
    inside = (np.abs(pts[:, 0]) < 0.18) & (np.abs(pts[:, 1]) < 0.13)
    assert not np.any(inside & (pts[:, 2] < 0.01))  # no camera sees the bottom face
    cap = ground_cap(pts, None, views, VOXEL)
    assert cap is not None and np.all(cap.face_normals[:, 2] < -0.99)
    assert abs(cap.vertices[:, 2].mean() - pts[:, 2].min()) < 0.01
    assert abs(cap.area - 0.4 * 0.3) < 0.2 * 0.4 * 0.3  # the footprint, within its rim
    inner = np.c_[np.random.default_rng(0).uniform((-0.17, -0.12), (0.17, 0.12), (200, 2)), np.zeros(200)]
    d = trimesh.proximity.closest_point(cap, inner)[1]
    assert np.all(d < 0.02)


def test_a_table_is_seen_under_and_a_raised_floor_is_not_capped():
    legs = [_box((x - 0.02, y - 0.02, 0), (x + 0.02, y + 0.02, 0.28)) for x in (-0.18, 0.18) for y in (-0.13, 0.13)]
    table = legs + [_box((-0.2, -0.15, 0.28), (0.2, 0.15, 0.3))]
    pts, views = _observe(table)
    cap = ground_cap(pts, None, views, VOXEL)
    assert cap is None or cap.area < 0.15 * 0.4 * 0.3  # at most corners around the legs
    # an open-topped box on a plinth: walls to the ground, its floor 6 cm up, seen from above
    walls = [_box((-0.2, -0.15, 0), (-0.19, 0.15, 0.15)), _box((0.19, -0.15, 0), (0.2, 0.15, 0.15)),
             _box((-0.2, -0.15, 0), (0.2, -0.14, 0.15)), _box((-0.2, 0.14, 0), (0.2, 0.15, 0.15))]
    pts, views = _observe(walls + [_box((-0.19, -0.14, 0.05), (0.19, 0.14, 0.06))])
    assert np.sum(np.abs(pts[:, 2] - 0.06) < 0.003) > 100  # the floor was seen
    cap = ground_cap(pts, None, views, VOXEL)
    assert cap is None or cap.area < 0.2 * 0.4 * 0.3
