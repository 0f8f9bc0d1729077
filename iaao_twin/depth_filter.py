"""Depth denoising before back-projection: estimate each view's depth noise, smooth only noisy views.

A consumer RGB-D camera at 2.5 m has ~1 cm of depth noise per pixel, more than the pixel footprint; its
central-difference normals are then nearly random and one surface fuses into a shell several voxels thick,
which breaks everything downstream that checks normals or distances (measured: `capture --depth-noise 1.5`
lost two of storage's three drawers). As in KinectFusion, each view's depth is smoothed with an
edge-preserving bilateral filter first; here only when the view's estimated noise is a sizeable fraction of
the pixel footprint, so clean captures (depth PNGs quantised to 1 mm) pass through untouched.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class DepthFilterConfig:
    min_noise_footprints: float = 0.25  # filter a view when its noise std exceeds this many pixel footprints
    range_sigmas: float = 3.0  # bilateral range kernel, in noise standard deviations
    space_sigma_px: float = 1.5  # bilateral spatial kernel, pixels (1, 2 and 3 px were less accurate)
    edge_rel: float = 0.02  # second differences across a relative depth jump this large are edges, not noise


def noise_sigma(depth_m: np.ndarray, edge_rel: float = 0.02) -> float:
    """Robust std (metres) of the depth noise of one (H, W) depth image (0 = no depth), nan if unknown.

    The second difference d[x-1] - 2 d[x] + d[x+1] of a smooth surface is ~0; of iid noise it has std
    sqrt(6) sigma. Pixels next to no depth or a depth jump are left out; the median absolute value makes
    the estimate robust to the creases that remain.
    """
    d = np.asarray(depth_m, dtype=np.float64)
    r = []
    for a, b, c in ((d[:, :-2], d[:, 1:-1], d[:, 2:]), (d[:-2], d[1:-1], d[2:])):
        ok = (a > 0) & (b > 0) & (c > 0)
        ok &= (np.abs(a - b) < edge_rel * b) & (np.abs(c - b) < edge_rel * b)
        r.append((a - 2 * b + c)[ok])
    r = np.concatenate(r)
    if len(r) < 100:
        return float("nan")
    return float(1.4826 * np.median(np.abs(r)) / np.sqrt(6.0))


def denoise(depth_m: np.ndarray, fx: float, cfg: DepthFilterConfig | None = None) -> tuple[np.ndarray, float]:
    """Bilateral-filtered copy of one (H, W) float depth image (metres, 0 = none) when it is noisy.

    fx : focal length in pixels (the footprint of a pixel at depth z is z / fx).
    Returns ((H, W) float32 depth, the estimated noise std in pixel footprints; nan when unknown).
    Pixels without depth stay without depth; neighbours without depth do not leak into valid ones.
    """
    import cv2

    cfg = cfg or DepthFilterConfig()
    d = np.asarray(depth_m, dtype=np.float32)
    sigma = noise_sigma(d, cfg.edge_rel)
    valid = d > 0
    if not np.isfinite(sigma) or not valid.any():
        return d, float("nan")
    footprint = float(np.median(d[valid])) / fx
    ratio = sigma / footprint
    if ratio < cfg.min_noise_footprints:
        return d, ratio
    radius = int(np.ceil(2.5 * cfg.space_sigma_px))
    # empty pixels are given a depth 10 range kernels behind the farthest surface, so they get no weight
    # (not much farther: OpenCV tabulates the range kernel over the image's value range in 4096 bins)
    s_range = cfg.range_sigmas * sigma
    far = np.where(valid, d, float(d[valid].max()) + 10 * s_range).astype(np.float32)
    out = cv2.bilateralFilter(far, 2 * radius + 1, s_range, cfg.space_sigma_px)
    return np.where(valid, out, 0).astype(np.float32), ratio
