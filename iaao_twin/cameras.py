"""Pinhole camera maths in the project's conventions (DESIGN.md).

Poses are camera-to-world in the OpenGL camera frame (x right, y up, z backward), as Nerfstudio writes
`transform_matrix`. Intrinsics are OpenCV-style K with pixel centres at integer + 0.5: pixel (row v,
column u) looks through image point (u + 0.5, v + 0.5).
"""

from __future__ import annotations

import numpy as np

# OpenGL camera frame -> OpenCV camera frame (flip y and z).
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def intrinsics_matrix(fl_x: float, fl_y: float, cx: float, cy: float) -> np.ndarray:
    """(3, 3) K_cv from focal lengths and principal point in pixels."""
    return np.array([[fl_x, 0.0, cx], [0.0, fl_y, cy], [0.0, 0.0, 1.0]])


def is_rigid(T: np.ndarray, tol: float = 1e-4) -> bool:
    """True when the (4, 4) matrix T is a proper rigid transform (orthonormal rotation, det +1)."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return (
        np.allclose(R @ R.T, np.eye(3), atol=tol)
        and abs(np.linalg.det(R) - 1.0) < tol
        and np.allclose(T[3], [0, 0, 0, 1], atol=tol)
    )


def backproject(depth_m: np.ndarray, K_cv: np.ndarray, T_world_cam_gl: np.ndarray,
                valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Lift a depth image to world points.

    depth_m : (H, W) float, metres along the camera's viewing axis, 0 or non-finite = no measurement.
    K_cv : (3, 3) intrinsics, pixel centres at +0.5.
    T_world_cam_gl : (4, 4) camera-to-world, OpenGL camera frame.
    valid : optional (H, W) bool, pixels to keep (e.g. the object mask).
    Returns (points_world (n, 3) float64, pixel_index (n,) int64 into the flattened image).
    """
    depth_m = np.asarray(depth_m, dtype=np.float64)
    if depth_m.ndim != 2:
        raise ValueError("depth_m must be (H, W)")
    H, W = depth_m.shape
    keep = np.isfinite(depth_m) & (depth_m > 0)
    if valid is not None:
        keep &= np.asarray(valid, dtype=bool)
    idx = np.flatnonzero(keep)
    v, u = np.divmod(idx, W)
    z = depth_m.reshape(-1)[idx]
    x_cv = (u + 0.5 - K_cv[0, 2]) / K_cv[0, 0] * z
    y_cv = (v + 0.5 - K_cv[1, 2]) / K_cv[1, 1] * z
    pts_cam_gl = np.stack([x_cv, -y_cv, -z, np.ones_like(z)], axis=1)
    pts_world = pts_cam_gl @ np.asarray(T_world_cam_gl, dtype=np.float64).T
    return pts_world[:, :3], idx


def project(points_world: np.ndarray, K_cv: np.ndarray, T_world_cam_gl: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """Project world points into an image.

    points_world : (n, 3).
    Returns (uv (n, 2) continuous image coordinates, pixel centres at +0.5; depth_m (n,) along the
    viewing axis, positive in front of the camera).
    """
    P = np.asarray(points_world, dtype=np.float64)
    T_cam_world_gl = np.linalg.inv(np.asarray(T_world_cam_gl, dtype=np.float64))
    pc = P @ T_cam_world_gl[:3, :3].T + T_cam_world_gl[:3, 3]
    z = -pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K_cv[0, 0] * pc[:, 0] / z + K_cv[0, 2]
        v = K_cv[1, 1] * (-pc[:, 1]) / z + K_cv[1, 2]
    return np.stack([u, v], axis=1), z


def look_at_gl(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) camera-to-world (OpenGL frame) of a camera at `eye` looking at `target`."""
    eye = np.asarray(eye, dtype=float)
    fwd = np.asarray(target, dtype=float) - eye
    fwd /= np.linalg.norm(fwd)
    up = np.asarray(up, dtype=float)
    if abs(np.dot(fwd, up)) > 0.999:
        up = np.array([0.0, 1.0, 0.0])
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    true_up = np.cross(right, fwd)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, true_up, -fwd, eye
    return T
