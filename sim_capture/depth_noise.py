"""A consumer RGB-D depth sensor model (structured light / active stereo, e.g. RealSense D4xx, Kinect v1).

Applied in physical metres (world units x metres_per_unit), with SIGMA_1M = the noise standard deviation at
1 m, in millimetres (`--depth-noise`; ~1-2 mm for such cameras):
1. axial noise: Gaussian with sigma(z) = sigma_1m * z^2 (stereo depth error grows with depth squared);
2. quantisation: stereo sensors measure disparity in sub-pixel steps, so depth is quantised uniformly in
   inverse depth; the step is chosen so that the depth step at 1 m equals sigma_1m (step(z) = sigma_1m z^2);
3. dropouts at depth edges: pixels next to a depth discontinuity (or the object's silhouette) are lost with
   probability EDGE_DROPOUT (occlusion shadows, mixed pixels);
4. dropouts at grazing angles: the probability of losing a pixel rises linearly from 0 at GRAZING_DEG[0] to
   1 at GRAZING_DEG[1] between the view ray and the surface normal.
sigma_1m = 0 turns everything off.
"""

from __future__ import annotations

import numpy as np

EDGE_DROPOUT = 0.6
EDGE_REL_JUMP = 0.04  # a neighbour farther/closer by this fraction of the depth marks a discontinuity
GRAZING_DEG = (72.0, 86.0)


def describe(sigma_mm_1m: float) -> dict:
    """The model's parameters, for capture.json."""
    return {"sigma_mm_at_1m": float(sigma_mm_1m), "sigma_growth": "z^2",
            "quantisation": "uniform in inverse depth, depth step at 1 m = sigma_1m",
            "edge_dropout": EDGE_DROPOUT, "edge_relative_jump": EDGE_REL_JUMP,
            "grazing_dropout_deg": list(GRAZING_DEG), "enabled": sigma_mm_1m > 0}


def surface_normals(points_cam: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(H, W, 3) unit normals from (H, W, 3) camera-frame points by central differences (0 where unknown)."""
    p = points_cam.astype(np.float64)
    du = np.zeros_like(p)
    dv = np.zeros_like(p)
    du[:, 1:-1] = p[:, 2:] - p[:, :-2]
    dv[1:-1] = p[2:] - p[:-2]
    ok = valid.copy()
    ok[:, 1:-1] &= valid[:, 2:] & valid[:, :-2]
    ok[1:-1] &= valid[2:] & valid[:-2]
    ok[[0, -1], :] = False
    ok[:, [0, -1]] = False
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    ok &= norm[..., 0] > 0
    return np.where(ok[..., None], n / np.maximum(norm, 1e-30), 0.0)


def edge_pixels(depth: np.ndarray) -> np.ndarray:
    """(H, W) bool: valid pixels with a 4-neighbour that is empty or differs by > EDGE_REL_JUMP x depth."""
    valid = depth > 0
    pad = np.pad(depth, 1, constant_values=0.0)
    edge = np.zeros_like(valid)
    for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
        nb = pad[dy:dy + depth.shape[0], dx:dx + depth.shape[1]]
        edge |= (nb <= 0) | (np.abs(nb - depth) > EDGE_REL_JUMP * depth)
    return edge & valid


def apply_depth_noise(depth_m: np.ndarray, points_cam_m: np.ndarray, sigma_mm_1m: float,
                      rng: np.random.Generator) -> np.ndarray:
    """Noisy copy of a metric depth image.

    depth_m : (H, W) float, metres along the viewing axis, 0 = no hit.
    points_cam_m : (H, W, 3) float, surface points in the camera frame, metres (any right-handed frame).
    Returns (H, W) float32 metres, 0 = no measurement.
    """
    depth_m = np.asarray(depth_m, dtype=np.float64)
    if sigma_mm_1m <= 0:
        return depth_m.astype(np.float32)
    sigma_1m = sigma_mm_1m * 1e-3
    valid = depth_m > 0
    keep = valid.copy()
    # grazing angles: angle between the surface normal and the ray to the camera
    normals = surface_normals(points_cam_m, valid)
    rays = points_cam_m / np.maximum(np.linalg.norm(points_cam_m, axis=-1, keepdims=True), 1e-30)
    cos = np.abs(np.sum(normals * rays, axis=-1))
    angle = np.rad2deg(np.arccos(np.clip(cos, 0.0, 1.0)))
    p_graze = np.clip((angle - GRAZING_DEG[0]) / (GRAZING_DEG[1] - GRAZING_DEG[0]), 0.0, 1.0)
    p_graze[np.linalg.norm(normals, axis=-1) == 0] = 0.0
    keep &= rng.random(depth_m.shape) >= p_graze
    keep &= ~(edge_pixels(depth_m) & (rng.random(depth_m.shape) < EDGE_DROPOUT))
    z = depth_m + rng.normal(size=depth_m.shape) * sigma_1m * depth_m**2
    # quantise in inverse depth: step q (1/m) gives a depth step q z^2; q = sigma_1m makes it sigma_1m at 1 m
    with np.errstate(divide="ignore"):
        inv = np.round(1.0 / np.maximum(z, 1e-6) / sigma_1m) * sigma_1m
        z = np.where(inv > 0, 1.0 / inv, 0.0)
    return np.where(keep & (z > 0), z, 0.0).astype(np.float32)
