"""Synthetic two-state RGB-D captures ray-cast with open3d (no SAPIEN), for per-stage reconstruction tests.

`make_capture` writes a DESIGN.md capture folder (start/, end/, gt/gt.json) of a procedural object made
of boxes: a cabinet (body + revolute door + prismatic drawer), or a laptop (base + revolute lid). Colours
are a per-part hue with a stripe texture, so appearance cues exist. The tests at the bottom check the
generator itself against its own geometry (back-projection lands on the boxes).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

from iaao_twin.cameras import backproject, look_at_gl
from iaao_twin.capture_format import load_capture, save_depth_png, save_transforms
from iaao_twin.fsutil import write_json
from iaao_twin.joints import Joint, joint_transform
from test_export_fixtures import box_between



def cabinet_parts() -> tuple[dict[str, list[trimesh.Trimesh]], dict[str, np.ndarray]]:
    """Boxes per part (body, door, drawer) in the closed pose, and a base colour per part."""
    t = 0.02
    body = [box_between([-0.25, -0.3, 0], [0.25, 0.3, t]), box_between([-0.25, -0.3, 0.8 - t], [0.25, 0.3, 0.8]),
            box_between([-0.25, -0.3, 0], [0.25, -0.3 + t, 0.8]), box_between([-0.25, 0.3 - t, 0], [0.25, 0.3, 0.8]),
            box_between([-0.25, -0.3, 0], [-0.25 + t, 0.3, 0.8]), box_between([-0.25, -0.3, 0.34], [0.25, 0.3, 0.36]),
            box_between([-0.15, -0.35, 0], [0.15, -0.3, 0.1])]  # a foot on one side: the base is not symmetric
    door = [box_between([0.25, -0.3, 0.36], [0.27, 0.3, 0.8]), box_between([0.27, 0.2, 0.5], [0.3, 0.24, 0.7])]
    drawer = [box_between([0.25, -0.28, 0.02], [0.27, 0.28, 0.33]), box_between([-0.2, -0.28, 0.02], [0.25, 0.28, 0.04]),
              box_between([-0.2, -0.28, 0.02], [0.25, -0.26, 0.3]), box_between([-0.2, 0.26, 0.02], [0.25, 0.28, 0.3]),
              box_between([-0.2, -0.28, 0.02], [-0.18, 0.28, 0.3]), box_between([0.27, -0.08, 0.16], [0.3, 0.08, 0.2])]
    colours = {"body": np.array([0.75, 0.7, 0.6]), "door": np.array([0.8, 0.25, 0.2]),
               "drawer": np.array([0.2, 0.35, 0.8])}
    return {"body": body, "door": door, "drawer": drawer}, colours


def cabinet_joints(door_rad: float, drawer_m: float) -> list[Joint]:
    return [Joint("door", "revolute", "body", "door", [0.26, -0.3, 0.0], [0, 0, -1], 0.0, door_rad, (0, 2.0)),
            Joint("drawer", "prismatic", "body", "drawer", [0, 0, 0], [1, 0, 0], 0.0, drawer_m, (0, 0.4))]


def laptop_parts():
    base = [box_between([-0.3, -0.2, 0], [0.3, 0.2, 0.03]), box_between([-0.25, -0.15, 0.03], [0.25, 0.1, 0.035])]
    lid = [box_between([-0.3, 0.19, 0.03], [0.3, 0.21, 0.43]), box_between([-0.25, 0.185, 0.08], [0.25, 0.19, 0.38])]
    return {"base": base, "lid": lid}, {"base": np.array([0.5, 0.5, 0.55]), "lid": np.array([0.3, 0.6, 0.4])}


def laptop_joints(lid_rad: float) -> list[Joint]:
    return [Joint("lid", "revolute", "base", "lid", [0.0, 0.2, 0.03], [1, 0, 0], 0.0, lid_rad, (-1.5, 1.5))]


def _texture(points: np.ndarray, base: np.ndarray) -> np.ndarray:
    """(n, 3) colours: the part colour modulated by stripes and a checker so that features exist."""
    s = 0.5 + 0.5 * np.sin(points[:, 0] * 40) * np.sin(points[:, 1] * 37 + points[:, 2] * 23)
    chk = (np.floor(points * 12).sum(axis=1) % 2) * 0.15
    return np.clip(base[None] * (0.6 + 0.4 * s[:, None]) + chk[:, None], 0, 1)


def _render(meshes, colours, K, T_world_cam_gl, res):
    """Ray-cast one view. Returns depth (H, W) m, rgb (H, W, 3) uint8, mask (H, W) bool."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    part_of = []
    for name, m in meshes:
        scene.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)),
                            o3d.core.Tensor(m.faces.astype(np.uint32)))
        part_of.append(name)
    v, u = np.mgrid[0:res, 0:res]
    d_cv = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0], (v + 0.5 - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    d_gl = d_cv * np.array([1.0, -1.0, -1.0])
    d_w = d_gl.reshape(-1, 3) @ T_world_cam_gl[:3, :3].T
    o_w = np.broadcast_to(T_world_cam_gl[:3, 3], d_w.shape)
    rays = o3d.core.Tensor(np.concatenate([o_w, d_w], 1).astype(np.float32))
    hit = scene.cast_rays(rays)
    t = hit["t_hit"].numpy()
    gid = hit["geometry_ids"].numpy()
    ok = np.isfinite(t)
    depth = np.where(ok, t, 0).reshape(res, res)
    rgb = np.zeros((res * res, 3))
    pts = o_w + d_w * np.where(ok, t, 0)[:, None]
    for g, name in enumerate(part_of):
        sel = ok & (gid == g)
        rgb[sel] = _texture(pts[sel], colours[name])
    return depth.astype(np.float32), (rgb.reshape(res, res, 3) * 255).astype(np.uint8), ok.reshape(res, res)


def _cameras(n: int, centre: np.ndarray, radius: float, rng) -> list[np.ndarray]:
    poses = []
    for i in range(n):
        az = 2 * np.pi * (i + rng.uniform(0, 0.5)) / n
        el = np.deg2rad(rng.uniform(15, 65))
        eye = centre + radius * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        poses.append(look_at_gl(eye, centre))
    return poses


def make_capture(out: Path, kind: str = "cabinet", views: int = 12, res: int = 128, values=None,
                 misalign_deg: float = 0.0, misalign_t=(0.0, 0.0, 0.0), seed: int = 0,
                 fov_deg: float = 45.0) -> list[Joint]:
    """Write a synthetic capture folder at `out`; returns the GT joints (also in out/gt/gt.json)."""
    rng = np.random.default_rng(seed)
    if kind == "cabinet":
        parts, colours = cabinet_parts()
        joints = cabinet_joints(*(values or (np.deg2rad(50), 0.18)))
    elif kind == "laptop":
        parts, colours = laptop_parts()
        joints = laptop_joints(*(values or (np.deg2rad(-40),)))
    else:
        raise ValueError(kind)
    base = next(k for k in parts if all(j.child != k for j in joints))
    G = np.eye(4)  # end-state world -> start-state world
    c, s = np.cos(np.deg2rad(misalign_deg)), np.sin(np.deg2rad(misalign_deg))
    M = np.eye(4)
    M[:2, :2] = [[c, -s], [s, c]]
    M[:3, 3] = misalign_t
    G = np.linalg.inv(M)
    f = res / 2 / np.tan(np.deg2rad(fov_deg) / 2)
    K = np.array([[f, 0, res / 2], [0, f, res / 2], [0, 0, 1]])
    all_v = np.concatenate([m.vertices for ms in parts.values() for m in ms])
    centre = (all_v.min(0) + all_v.max(0)) / 2
    radius = 2.2 * np.linalg.norm(all_v.max(0) - all_v.min(0))
    for state in ("start", "end"):
        meshes = []
        for name, ms in parts.items():
            T = np.eye(4)
            for j in joints:
                if j.child == name and state == "end":
                    T = j.motion()
            if state == "end":
                T = M @ T
            meshes += [(name, m.copy().apply_transform(T)) for m in ms]
        sd = Path(out) / state
        for sub in ("rgb", "depth", "mask"):
            (sd / sub).mkdir(parents=True, exist_ok=True)
        c_state = M[:3, :3] @ centre + M[:3, 3] if state == "end" else centre
        poses = _cameras(views, c_state, radius, rng)
        for i, T in enumerate(poses):
            depth, rgb, mask = _render(meshes, colours, K, T, res)
            save_depth_png(sd / "depth" / f"{i:04d}.png", depth)
            Image.fromarray(rgb).save(sd / "rgb" / f"{i:04d}.png")
            Image.fromarray((mask * 255).astype(np.uint8)).save(sd / "mask" / f"{i:04d}.png")
        save_transforms(sd, res, res, K, poses)
    (Path(out) / "gt").mkdir(exist_ok=True)
    write_json(Path(out) / "capture.json", {"asset": f"synthetic:{kind}", "seed": seed})
    write_json(Path(out) / "gt" / "gt.json", {"joints": [j.to_dict() for j in joints],
                                              "global_motion": G.tolist(), "base": base})
    return joints


def test_synthetic_backprojection_lands_on_boxes(tmp_path):
    make_capture(tmp_path / "cap", views=4, res=64)
    cap = load_capture(tmp_path / "cap")
    parts, _ = cabinet_parts()
    mesh = trimesh.util.concatenate([m for ms in parts.values() for m in ms])
    st = cap.start
    pts, _ = backproject(st.load_depth_m(0), st.K_cv, st.frames[0].T_world_cam_gl, st.load_mask(0))
    _, dist, _ = trimesh.proximity.closest_point(mesh, pts[::7])
    assert np.percentile(dist, 90) < 1e-3  # depth PNG quantisation is 1 mm
