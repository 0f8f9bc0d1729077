"""Offscreen depth + segmentation of an exported MJCF from given cameras (MUJOCO_GL=egl or osmesa).

Cameras are added to the model with MjSpec at the capture's poses: MuJoCo cameras look along -z with y
up, like the OpenGL camera frame of transforms.json, so the camera quaternion is the rotation of
T_world_cam_gl. The vertical field of view comes from fl_y and h. MuJoCo cannot shift the principal
point through fovy alone, so an off-centre principal point is reported, not corrected.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation


@dataclass
class CameraSpec:
    K_cv: np.ndarray  # (3, 3) intrinsics, pixel centres at +0.5
    T_world_cam_gl: np.ndarray  # (4, 4) camera-to-world in the model's world frame (rigid)
    w: int
    h: int


@dataclass
class RenderedView:
    depth_m: np.ndarray  # (H, W) float, 0 where no geometry
    body: np.ndarray  # (H, W) int, MuJoCo body id seen at each pixel, -1 = background


def ensure_gl_backend() -> None:
    """MuJoCo picks its GL backend at import: default to EGL (headless) unless the user chose one."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


def principal_point_offset(cam: CameraSpec) -> float:
    """Pixels between the principal point and the image centre (what fovy cannot represent)."""
    return float(np.hypot(cam.K_cv[0, 2] - cam.w / 2, cam.K_cv[1, 2] - cam.h / 2))


def model_with_cameras(xml_path: Path, cameras: list[CameraSpec]):
    """Compile xml_path with one extra world camera per CameraSpec (named cam0, cam1, ...)."""
    import mujoco

    spec = mujoco.MjSpec.from_file(str(xml_path))
    w = max(c.w for c in cameras)
    h = max(c.h for c in cameras)
    spec.visual.global_.offwidth = max(int(spec.visual.global_.offwidth), w)
    spec.visual.global_.offheight = max(int(spec.visual.global_.offheight), h)
    for i, c in enumerate(cameras):
        x, y, z, qw = Rotation.from_matrix(c.T_world_cam_gl[:3, :3]).as_quat()
        fovy = float(np.degrees(2 * np.arctan(c.h / 2 / c.K_cv[1, 1])))
        spec.worldbody.add_camera(name=f"cam{i}", pos=c.T_world_cam_gl[:3, 3].tolist(), quat=[qw, x, y, z],
                                  fovy=fovy)
    return spec.compile()


def render_views(model, qpos: np.ndarray, cameras: list[CameraSpec], first_camera: int = 0
                 ) -> list[RenderedView]:
    """Render depth and body ids of the visual geoms (group 2) with the model at `qpos`.

    model : MjModel from model_with_cameras; cameras[i] is the model camera first_camera + i.
    """
    import mujoco

    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_forward(model, data)
    opt = mujoco.MjvOption()
    opt.geomgroup[:] = 0
    opt.geomgroup[2] = 1  # visual geoms only: the twin's own surface, not its hulls
    views = []
    by_size: dict[tuple[int, int], mujoco.Renderer] = {}
    try:
        for i, c in enumerate(cameras):
            r = by_size.get((c.h, c.w))
            if r is None:
                r = by_size[(c.h, c.w)] = mujoco.Renderer(model, height=c.h, width=c.w)
            r.update_scene(data, camera=first_camera + i, scene_option=opt)
            r.enable_depth_rendering()
            depth = np.array(r.render(), dtype=np.float64)
            r.disable_depth_rendering()
            r.enable_segmentation_rendering()
            seg = np.array(r.render())
            r.disable_segmentation_rendering()
            geom = seg[..., 0]
            is_geom = (geom >= 0) & (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM))
            body = np.where(is_geom, model.geom_bodyid[np.clip(geom, 0, None)], -1)
            depth = np.where(is_geom, depth, 0.0)
            views.append(RenderedView(depth, body))
    finally:
        for r in by_size.values():
            r.close()
    return views
