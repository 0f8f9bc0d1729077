"""Small parts: an L-shaped handle on a plinth that swivels 60 degrees about a vertical stem, moving its
points by one or two voxels, is found among the base's points with its turn; the same scene unmoved, or
with the handle turned by less than min_turn_deg, gives no part."""

from __future__ import annotations

import numpy as np
import trimesh

from iaao_twin.gaussians import StateImages
from iaao_twin.joints import rotation_angle_deg, transform_points
from iaao_twin.part_motion import rotation_about
from iaao_twin.small_parts import find_small_parts
from test_export_fixtures import box_between, surface_samples
from test_masks import render, ring_poses

W = H = 160
K = np.array([[150.0, 0, W / 2], [0, 150.0, H / 2], [0, 0, 1]])
VOXEL = 0.008
STEM = np.array([0.02, 0.0, 0.1])  # the handle swivels about the vertical through this point


def _handle() -> trimesh.Trimesh:
    bar = box_between((-0.01, -0.012, 0.10), (0.045, 0.012, 0.13))
    foot = box_between((0.025, -0.012, 0.13), (0.045, 0.04, 0.16))
    return trimesh.util.concatenate([bar, foot])


def _state(meshes, rng: np.random.Generator, n_per_m2: float = 40000.0):
    """Points and normals (n_per_m2 surface samples per square unit) and 16 views of the meshes."""
    n = int(n_per_m2 * sum(m.area for m in meshes))
    P, Pn = surface_samples(meshes, n, rng)
    views = [render([(m, (150, 150, 150)) for m in meshes], T, K, W, H)
             for T in ring_poses(16, 1.2, 0.9, target=(0, 0, 0.08))]
    obs = StateImages(depth_m=np.stack([v.depth_m for v in views]), mask=np.stack([v.ids >= 0 for v in views]),
                      rgb=np.stack([v.rgb for v in views]), K_cv=K,
                      T_world_cam_gl=np.stack([v.T_world_cam_gl for v in views]))
    return P, Pn, obs


def _find(turn_deg: float):
    plinth = box_between((-0.4, -0.4, 0.0), (0.4, 0.4, 0.1))
    handle = _handle()
    turned = handle.copy().apply_transform(rotation_about(np.array([0.0, 0.0, 1.0]), STEM, np.radians(turn_deg)))
    rng = np.random.default_rng(0)
    P, Pn, start = _state([plinth, handle], rng)
    Q, Qn, end = _state([plinth, turned], rng)
    parts = find_small_parts(P, Pn, np.ones(len(P), bool), Q, Qn, np.ones(len(Q), bool), start, end, np.eye(4),
                             VOXEL, [np.eye(4)])
    return parts, P, handle


def test_a_handle_swivelling_by_a_voxel_or_two_is_a_small_part():
    parts, P, handle = _find(60.0)
    assert len(parts) == 1
    p = parts[0]
    assert abs(rotation_angle_deg(p.T) - 60.0) < 2.0
    R = p.T[:3, :3]
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    assert abs(axis[2]) / np.linalg.norm(axis) > np.cos(np.radians(1.0))  # refitted about the vertical
    # the stem stays where it is
    assert np.linalg.norm(transform_points(p.T, STEM[None])[0] - STEM) < VOXEL
    # its points are the handle's (the plinth's top around it may come along)
    d = np.abs(trimesh.proximity.signed_distance(handle, P[p.idx_start]))
    assert np.mean(d < 1.5 * VOXEL) > 0.6
    assert p.share - p.share_still > 0.2


def test_nothing_turned_or_too_little_turned_is_no_part():
    assert _find(0.0)[0] == []
    assert _find(3.0)[0] == []


def test_a_twin_wheel_caster_found_half_round_is_turned_back():
    # two wheels on an axle, symmetric by a half turn about the vertical through their centre, under a
    # stem off that centre: the true swivel about the stem and the swivel plus a half turn about the
    # wheels' centre put the wheels in the same place, and only the stem and fork tell them apart
    from scipy.spatial import cKDTree

    from iaao_twin.small_parts import SmallPartsConfig, _half_turn

    stem = np.array([0.0, 0.0, 0.1])
    wheels_at = np.array([0.03, 0.0, 0.03])
    tf = trimesh.transformations
    wheels = [trimesh.creation.cylinder(radius=0.03, height=0.02, transform=tf.translation_matrix(
        wheels_at + [0.0, y, 0.0]) @ tf.rotation_matrix(np.pi / 2, [1, 0, 0])) for y in (-0.025, 0.025)]
    caster = wheels + [box_between((-0.01, -0.01, 0.07), (0.01, 0.01, 0.1)),  # the stem
                       box_between((-0.01, -0.04, 0.06), (0.04, 0.04, 0.07))]  # the fork's top
    true = rotation_about(np.array([0.0, 0.0, 1.0]), stem, np.radians(70.0))
    rng = np.random.default_rng(0)
    P, Pn = surface_samples(caster, 3000, rng)
    Q, Qn = surface_samples([m.copy().apply_transform(true) for m in caster], 3000, rng)
    half_round = true @ rotation_about(np.array([0.0, 0.0, 1.0]), wheels_at, np.pi)
    H = _half_turn(half_round, P, Pn, Q, Qn, cKDTree(Q), 0.005, SmallPartsConfig())
    assert rotation_angle_deg(H @ np.linalg.inv(true)) < 2.0
    assert np.linalg.norm(transform_points(H, stem[None])[0] - transform_points(true, stem[None])[0]) < 0.005
