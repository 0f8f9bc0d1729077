"""Stage 2 masks on synthetic RGB-D, and the synthetic renderer the other segmentation tests share.

The renderer ray-casts coloured trimesh boxes with open3d's RaycastingScene: exact depth, flat colours,
per-pixel box ids, in the project's camera conventions (K_cv with pixel centres at +0.5, OpenGL poses).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import trimesh

from iaao_twin.cameras import GL_TO_CV, backproject, look_at_gl
from iaao_twin.capture_format import save_depth_png, save_transforms
from iaao_twin.errors import UserError
from iaao_twin.masks import GeometricMaskGenerator, get_mask_generator

# open3d's OpenMP threads spin when idle, which is very slow on a busy machine (see part_mesh.import_open3d)
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

W = H = 96
K = np.array([[90.0, 0, W / 2], [0, 90.0, H / 2], [0, 0, 1]])


@dataclass
class View:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth_m: np.ndarray  # (H, W) float32
    ids: np.ndarray  # (H, W) int, box index, -1 = background
    T_world_cam_gl: np.ndarray


def two_boxes(motion_of_b: np.ndarray | None = None):
    """A red box and a larger blue box side by side on z = 0; optionally move the blue one."""
    a = trimesh.creation.box((0.3, 0.3, 0.3))
    a.apply_translation((-0.25, 0, 0.15))
    b = trimesh.creation.box((0.25, 0.4, 0.5))
    b.apply_translation((0.25, 0.05, 0.25))
    if motion_of_b is not None:
        b.apply_transform(motion_of_b)
    return [(a, (200, 40, 40)), (b, (40, 60, 200))]


def ring_poses(n=8, radius=1.6, height=1.0, target=(0, 0, 0.2), start_deg=0.0, span_deg=360.0):
    poses = []
    for k in range(n):
        t = np.radians(start_deg + span_deg * k / (n if span_deg >= 360 else max(n - 1, 1)))
        eye = np.array([radius * np.cos(t), radius * np.sin(t), height])
        poses.append(look_at_gl(eye, np.asarray(target, float)))
    return poses


def render(boxes, T_world_cam_gl, K_cv=K, w=W, h=H) -> View:
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    for mesh, _ in boxes:
        scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                            o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    v, u = np.mgrid[0:h, 0:w]
    d_cv = np.stack([(u + 0.5 - K_cv[0, 2]) / K_cv[0, 0], (v + 0.5 - K_cv[1, 2]) / K_cv[1, 1],
                     np.ones_like(u, float)], -1).reshape(-1, 3)
    T_cv = T_world_cam_gl @ GL_TO_CV
    d_w = d_cv @ T_cv[:3, :3].T  # unnormalised: the hit distance t is the depth along the viewing axis
    rays = np.concatenate([np.broadcast_to(T_cv[:3, 3], d_w.shape), d_w], 1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    t = hit["t_hit"].numpy().reshape(h, w)
    gid = hit["geometry_ids"].numpy().reshape(h, w).astype(np.int64)
    ok = np.isfinite(t)
    ids = np.where(ok, gid, -1)
    colors = np.array([c for _, c in boxes] + [(0, 0, 0)], np.uint8)
    rgb = colors[np.where(ok, ids, len(boxes))]
    return View(rgb, np.where(ok, t, 0).astype(np.float32), ids, T_world_cam_gl)


def write_capture(root: Path, views_start: list[View], views_end: list[View], K_cv=K, w=W, h=H) -> Path:
    """A DESIGN.md capture folder from rendered views (masks = any box), rendered with K_cv at w x h."""
    from PIL import Image

    for name, views in (("start", views_start), ("end", views_end)):
        d = root / name
        for sub in ("rgb", "depth", "mask"):
            (d / sub).mkdir(parents=True, exist_ok=True)
        for i, vw in enumerate(views):
            Image.fromarray(vw.rgb).save(d / "rgb" / f"{i:04d}.png")
            save_depth_png(d / "depth" / f"{i:04d}.png", vw.depth_m)
            Image.fromarray(((vw.ids >= 0) * 255).astype(np.uint8)).save(d / "mask" / f"{i:04d}.png")
        save_transforms(d, w, h, K_cv, [vw.T_world_cam_gl for vw in views])
    return root


def _purity(seg, ids):
    """Fraction of segmented pixels whose segment's majority box is their own box."""
    ok = seg >= 0
    good = 0
    for s in np.unique(seg[ok]):
        m = seg == s
        good += np.bincount(ids[m]).max()
    return good / max(ok.sum(), 1)


def test_geometric_masks_separate_boxes_and_cover_them():
    boxes = two_boxes()
    gen = get_mask_generator("geometric")
    for T in ring_poses(4):
        vw = render(boxes, T)
        seg = gen(vw.rgb, vw.depth_m, K, vw.ids >= 0)
        assert seg.shape == (H, W) and seg.dtype == np.int32
        assert np.all(seg[vw.ids < 0] == -1)
        assert _purity(seg, vw.ids) > 0.99
        assert (seg[vw.ids >= 0] >= 0).mean() > 0.95
        # convex creases do not cut: each visible box is mostly one segment
        for b in np.unique(vw.ids[vw.ids >= 0]):
            counts = np.bincount(seg[(vw.ids == b) & (seg >= 0)])
            assert counts.max() / counts.sum() > 0.9


def test_geometry_alone_separates_same_coloured_boxes():
    # same colour: only the depth step / concave crease between the boxes can separate them
    boxes = [(m, (128, 128, 128)) for m, _ in two_boxes()]
    gen = GeometricMaskGenerator()
    vw = render(boxes, ring_poses(8)[1])
    seg = gen(vw.rgb, vw.depth_m, K, None)
    assert _purity(seg, vw.ids) > 0.97


def test_normals_cut_convex_creases_when_asked():
    boxes = [(two_boxes()[0][0], (128, 128, 128))]
    vw = render(boxes, ring_poses(8)[1])
    n_default = len(np.unique(GeometricMaskGenerator()(vw.rgb, vw.depth_m, K, None))) - 1
    n_convex = len(np.unique(GeometricMaskGenerator(convex_deg=30)(vw.rgb, vw.depth_m, K, None))) - 1
    assert n_default == 1 and n_convex >= 2  # one box; with convex cuts, its visible faces


def test_unknown_generator_is_a_user_error():
    with pytest.raises(UserError, match="unknown mask generator"):
        get_mask_generator("sam")
    with pytest.raises(UserError, match="geometric"):
        get_mask_generator("geometric", bogus=1)


def test_renderer_depth_matches_backprojection():
    boxes = two_boxes()
    vw = render(boxes, ring_poses(8)[0])
    pts, _ = backproject(vw.depth_m, K, vw.T_world_cam_gl, vw.ids >= 0)
    m = boxes[0][0]
    _, dist, _ = trimesh.proximity.closest_point(m + boxes[1][0], pts[::7])
    assert np.max(dist) < 1e-4


def test_empty_depth_and_bad_shapes():
    gen = GeometricMaskGenerator()
    rgb = np.zeros((H, W, 3), np.uint8)
    assert np.all(gen(rgb, np.zeros((H, W), np.float32), K, None) == -1)
    with pytest.raises(ValueError, match="rgb"):
        gen(rgb[:10], np.ones((H, W), np.float32), K, None)
    with pytest.raises(ValueError, match="object_mask"):
        gen(rgb, np.ones((H, W), np.float32), K, np.ones((3, 3), bool))


def test_depth_noise_does_not_shatter_the_masks():
    # 1 cm depth noise on a 19 mm pixel footprint tilts raw normals by tens of degrees
    boxes = two_boxes()
    vw = render(boxes, ring_poses(8)[1])
    noisy = vw.depth_m + np.random.default_rng(0).normal(0, 0.01, vw.depth_m.shape).astype(np.float32)
    noisy[vw.ids < 0] = 0
    counts = {}
    for smooth in (False, True):
        seg = GeometricMaskGenerator(smooth_normals=smooth)(vw.rgb, noisy, K, vw.ids >= 0)
        assert _purity(seg, vw.ids) > 0.97
        counts[smooth] = len(np.unique(seg[seg >= 0]))
        covered = (seg[vw.ids >= 0] >= 0).mean()
    assert counts[True] <= 3 and covered > 0.95
    assert counts[False] > counts[True]
