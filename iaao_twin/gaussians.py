"""Stage 1: explicit 3D Gaussians per state from RGB-D back-projection.

Every object pixel of every view is lifted to a world point (with its colour, an image-space normal and
its pixel footprint), then all views are fused on a voxel grid: one Gaussian per occupied voxel, with the
mean position, colour and normal of the pixels that fell into it. The Gaussian's tangential scale is the
pixel footprint (depth / focal length, the size one pixel covers on the surface), its normal scale a tenth
of that, its rotation turns local z onto the normal. Saved as a standard 3DGS PLY.

The pre-fusion per-pixel samples (subsampled) are kept too, since mask clustering needs to know which view
and pixel each point came from.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .cameras import backproject
from .capture_format import MIN_VIEWS, CaptureState, empty_depth_error
from .depth_filter import DepthFilterConfig, denoise
from .errors import UserError

SH_C0 = 0.28209479177387814  # zeroth spherical-harmonic constant (3DGS stores colour as (rgb-0.5)/C0)


@dataclass
class PixelSamples:
    """Back-projected object pixels of one state (before fusion).

    points (n, 3) world, colors (n, 3) float in [0, 1], normals (n, 3) unit, pointing at the camera,
    footprint (n,) metres per pixel at that depth, view (n,) int view index, pixel (n,) int flattened pixel.
    """

    points: np.ndarray
    colors: np.ndarray
    normals: np.ndarray
    footprint: np.ndarray
    view: np.ndarray
    pixel: np.ndarray

    def subset(self, idx: np.ndarray) -> "PixelSamples":
        return PixelSamples(*(getattr(self, k)[idx] for k in
                              ("points", "colors", "normals", "footprint", "view", "pixel")))


@dataclass
class Gaussians:
    """Fused explicit Gaussians of one state.

    points (n, 3), colors (n, 3) in [0, 1], normals (n, 3) unit, scales (n, 3) metres (tangent, tangent,
    normal), opacity (n,) in (0, 1), rotations (n, 4) quaternions w x y z (local z -> normal),
    n_obs (n,) number of pixels fused into each Gaussian.
    """

    points: np.ndarray
    colors: np.ndarray
    normals: np.ndarray
    scales: np.ndarray
    opacity: np.ndarray
    rotations: np.ndarray
    n_obs: np.ndarray

    @property
    def n(self) -> int:
        return len(self.points)


def image_normals(depth_m: np.ndarray, K_cv: np.ndarray) -> np.ndarray:
    """(H, W, 3) unit normals in the OpenCV camera frame from a depth image, facing the camera.

    Central differences of the back-projected points; invalid where a neighbour has no depth (zeros).
    Computed per coordinate plane ((H, W) arrays, float32), 1.4x faster than on (H, W, 3) arrays.
    """
    H, W = depth_m.shape
    u = (np.arange(W) + 0.5 - K_cv[0, 2]) / K_cv[0, 0]
    v = (np.arange(H) + 0.5 - K_cv[1, 2]) / K_cv[1, 1]
    d = depth_m.astype(np.float32)
    P = (u[None, :].astype(np.float32) * d, v[:, None].astype(np.float32) * d, d)
    dx = [np.zeros((H, W), np.float32) for _ in range(3)]
    dy = [np.zeros((H, W), np.float32) for _ in range(3)]
    for c in range(3):
        dx[c][:, 1:-1] = P[c][:, 2:] - P[c][:, :-2]
        dy[c][1:-1] = P[c][2:] - P[c][:-2]
    n = (dy[1] * dx[2] - dy[2] * dx[1], dy[2] * dx[0] - dy[0] * dx[2], dy[0] * dx[1] - dy[1] * dx[0])  # dy x dx
    norm = np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    den = np.maximum(norm, 1e-12)
    n = [np.where(norm > 0, c / den, np.float32(0)) for c in n]
    flip = (n[0] * P[0] + n[1] * P[1] + n[2] * P[2]) > 0  # the normal must point back towards the camera
    out = np.empty((H, W, 3))
    for c in range(3):
        out[..., c] = np.where(flip, -n[c], n[c])
    return out


def _edge_pixels(depth_m: np.ndarray, rel: float) -> np.ndarray:
    """(H, W) bool: pixels whose depth jumps by more than rel * depth to a 4-neighbour (or to no depth)."""
    d = depth_m
    bad = np.zeros(d.shape, dtype=bool)
    for axis in (0, 1):
        diff = np.abs(np.diff(d, axis=axis))
        jump = diff > rel * np.maximum(d.take(range(1, d.shape[axis]), axis=axis),
                                       d.take(range(0, d.shape[axis] - 1), axis=axis))
        if axis == 0:
            bad[1:] |= jump
            bad[:-1] |= jump
        else:
            bad[:, 1:] |= jump
            bad[:, :-1] |= jump
    return bad


@dataclass
class StateImages:
    """All views of one state in memory: depth_m (V, H, W) float32 (0 = none), mask (V, H, W) bool or
    None, rgb (V, H, W, 3) uint8, K_cv (3, 3), T_world_cam_gl (V, 4, 4); noise_px (V,) each view's
    estimated depth noise std in pixel footprints (nan = not estimated); free_depth: per view, the depth
    that free-space tests use (moving_parts.free_space_depth), filled in on first use."""

    depth_m: np.ndarray
    mask: np.ndarray | None
    rgb: np.ndarray
    K_cv: np.ndarray
    T_world_cam_gl: np.ndarray
    noise_px: np.ndarray | None = None
    free_depth: dict = field(default_factory=dict, repr=False, compare=False)


def backproject_state(state: CaptureState, edge_rel: float = 0.02, min_cos: float = 0.1,
                      progress=None, depth_filter: DepthFilterConfig | None = DepthFilterConfig()
                      ) -> tuple[PixelSamples, StateImages]:
    """Lift every object pixel of every view of `state` to world samples; also returns the images.

    Object pixels come from the mask when the capture has one, else from valid depth. Noisy depth is
    smoothed first (depth_filter.denoise; None = never), and the images returned hold the smoothed depth.
    Pixels at depth discontinuities (relative jump > edge_rel) and grazing pixels (|cos| of the view angle
    < min_cos) are dropped: their depth is the least reliable on a real sensor.
    The estimated noise of each view (pixel footprints, nan = unknown) is in the returned images.
    Raises UserError for a missing, unreadable or wrongly sized image, or a state without depth: this is
    where reconstruct reads and checks its images.
    """
    V = len(state.frames)
    depths = np.zeros((V, state.h, state.w), dtype=np.float32)
    rgbs = np.zeros((V, state.h, state.w, 3), dtype=np.uint8)
    masks = None if state.frames[0].mask_path is None else np.zeros((V, state.h, state.w), dtype=bool)
    K = state.K_cv
    fx = float(K[0, 0])
    out: dict[str, list[np.ndarray]] = {k: [] for k in ("points", "colors", "normals", "footprint", "view",
                                                         "pixel")}

    def read(i: int):
        return state.load_depth_m(i), state.load_mask(i), state.load_rgb(i)

    views = range(len(state.frames))
    noise = np.full(V, np.nan)
    ray = None
    # PNG decoding releases the GIL: two reader threads keep ahead of the back-projection
    pool = ThreadPoolExecutor(max_workers=2)
    try:
        loaded = pool.map(read, views)
        for i in (progress(views) if progress else views):
            depth, mask, rgb_img = next(loaded)
            if depth_filter is not None:
                depth, noise[i] = denoise(depth, fx, depth_filter)
            depths[i], rgbs[i] = depth, rgb_img
            if masks is not None and mask is not None:
                masks[i] = mask
            valid = (depth > 0) & np.isfinite(depth)
            if mask is not None:
                valid &= mask
            normals_cv = image_normals(depth, K)
            valid &= ~_edge_pixels(depth, edge_rel)
            if ray is None:  # the unit viewing ray per pixel: the same for every view of the state
                H, W = depth.shape
                uu = (np.arange(W) + 0.5 - K[0, 2]) / K[0, 0]
                vv = (np.arange(H) + 0.5 - K[1, 2]) / K[1, 1]
                ray = np.stack(np.broadcast_arrays(uu[None, :], vv[:, None], np.ones((H, W))), axis=-1)
                ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
            # cos of the angle between the normal and the viewing ray
            cos = -np.einsum("hwc,hwc->hw", ray, normals_cv)
            valid &= cos > min_cos
            T = state.frames[i].T_world_cam_gl
            pts, idx = backproject(depth, K, T, valid)
            if len(idx) == 0:
                continue
            n_cv = normals_cv.reshape(-1, 3)[idx]
            n_gl = n_cv * np.array([1.0, -1.0, -1.0])
            rgb = rgb_img.reshape(-1, 3)[idx].astype(np.float32) / 255.0
            out["points"].append(pts.astype(np.float32))
            out["colors"].append(rgb)
            out["normals"].append((n_gl @ T[:3, :3].T).astype(np.float32))
            out["footprint"].append((depth.reshape(-1)[idx] / fx).astype(np.float32))
            out["view"].append(np.full(len(idx), i, dtype=np.int32))
            out["pixel"].append(idx.astype(np.int64))
    finally:
        pool.shutdown(cancel_futures=True)
    if not np.any(depths > 0):
        raise empty_depth_error(state.name)
    if len(out["points"]) < MIN_VIEWS:  # none at all included
        raise UserError(f"state {state.name}: only {len(out['points'])} of its {V} views have object pixels with "
                        f"valid depth; at least {MIN_VIEWS} are needed (check the depth PNGs, millimetres with "
                        "0 = no measurement, and the masks)")
    images = StateImages(depths, masks, rgbs, K, np.stack([f.T_world_cam_gl for f in state.frames]), noise)
    return PixelSamples(**{k: np.concatenate(v) for k, v in out.items()}), images


def voxel_keys(points: np.ndarray, voxel: float, normals: np.ndarray | None = None) -> np.ndarray:
    """Group (n, 3) points by voxel, and by normal direction when (n, 3) normals are given (one of six
    buckets: the dominant axis and its sign), so the two faces of a plate thinner than a voxel stay apart.
    Returns (n,) the group index of each point, groups numbered 0..k-1 in key order."""
    q = np.floor(points / voxel).astype(np.int64)
    q -= q.min(axis=0)
    dims = q.max(axis=0) + 1
    key = (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]
    if normals is not None:
        ax = np.argmax(np.abs(normals), axis=1)
        sign = normals[np.arange(len(normals)), ax] > 0
        key = key * 6 + ax * 2 + sign
    # one argsort instead of np.unique(return_inverse): same groups, half the time on millions of samples
    order = np.argsort(key)
    k = key[order]
    new = np.empty(len(k), dtype=bool)
    new[:1] = True
    new[1:] = k[1:] != k[:-1]
    inverse = np.empty(len(k), dtype=np.int64)
    inverse[order] = np.cumsum(new) - 1
    return inverse


def fuse(samples: PixelSamples, voxel: float, min_obs: int = 1) -> tuple[Gaussians, np.ndarray]:
    """Fuse pixel samples on a voxel grid of edge `voxel` metres into one Gaussian per voxel.

    Voxels seen by fewer than `min_obs` pixels are dropped (isolated noise).
    Returns (the Gaussians, (n_samples,) index of each sample's Gaussian, -1 where its voxel was dropped).
    """
    if voxel <= 0:
        raise ValueError("voxel must be positive")
    inv = voxel_keys(samples.points.astype(np.float64), voxel, samples.normals)
    k = int(inv.max()) + 1
    cnt = np.bincount(inv, minlength=k).astype(np.float64)

    def mean(a: np.ndarray) -> np.ndarray:
        return np.stack([np.bincount(inv, a[:, j], minlength=k) for j in range(a.shape[1])], 1) / cnt[:, None]

    pts = mean(samples.points.astype(np.float64))
    col = np.clip(mean(samples.colors.astype(np.float64)), 0, 1)
    nrm = mean(samples.normals.astype(np.float64))
    nn = np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm = np.where(nn > 1e-9, nrm / np.maximum(nn, 1e-12), np.array([0.0, 0.0, 1.0]))
    fp = np.bincount(inv, samples.footprint.astype(np.float64), minlength=k) / cnt
    keep = cnt >= min_obs
    tangent = np.maximum(fp, voxel * 0.5)[keep]
    scales = np.stack([tangent, tangent, tangent * 0.1], axis=1)
    opacity = 1.0 - np.exp(-cnt[keep])  # more observations, more certain surface
    new_index = np.where(keep, np.cumsum(keep) - 1, -1)
    g = Gaussians(points=pts[keep], colors=col[keep], normals=nrm[keep], scales=scales,
                  opacity=np.clip(opacity, 0.05, 0.99), rotations=quat_z_to(nrm[keep]),
                  n_obs=cnt[keep].astype(np.int32))
    return g, new_index[inv]


def quat_z_to(normals: np.ndarray) -> np.ndarray:
    """(n, 4) unit quaternions (w, x, y, z) of the shortest rotation taking +z to each (n, 3) unit normal."""
    z = np.array([0.0, 0.0, 1.0])
    c = normals @ z
    axis = np.cross(np.broadcast_to(z, normals.shape), normals)
    q = np.concatenate([(1.0 + c)[:, None], axis], axis=1)
    opposite = c < -1 + 1e-9  # normal = -z: rotate 180 degrees about x
    q[opposite] = [0.0, 1.0, 0.0, 0.0]
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def auto_voxel(samples: PixelSamples, points_per_state: int = 150_000) -> float:
    """A voxel size from the data: at least the median pixel footprint, and coarse enough that the
    object's surface yields about `points_per_state` Gaussians."""
    lo, hi = np.percentile(samples.points, [1, 99], axis=0)
    ext = np.sort(hi - lo)[::-1]
    area = 2 * (ext[0] * ext[1] + ext[1] * ext[2] + ext[0] * ext[2])  # box surface as a proxy
    v_budget = float(np.sqrt(area / points_per_state))
    return max(float(np.median(samples.footprint)), v_budget)


def save_ply(path: Path, g: Gaussians) -> None:
    """Write a standard 3DGS PLY (binary little-endian): x y z nx ny nz f_dc_0..2 opacity scale_0..2
    rot_0..3 (opacity as a logit, scales as logs, as 3DGS viewers expect)."""
    names = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity"]
             + [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)])
    op = np.clip(g.opacity, 1e-6, 1 - 1e-6)
    data = np.concatenate([g.points, g.normals, (g.colors - 0.5) / SH_C0,
                           np.log(op / (1 - op))[:, None], np.log(g.scales), g.rotations], axis=1)
    rec = np.ascontiguousarray(data.astype("<f4"))
    header = "ply\nformat binary_little_endian 1.0\n" + f"element vertex {g.n}\n"
    header += "".join(f"property float {n}\n" for n in names) + "end_header\n"
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(rec.tobytes())


def load_ply(path: Path) -> Gaussians:
    """Read a PLY written by save_ply (round trip)."""
    raw = Path(path).read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    header = raw[:end].decode("ascii").splitlines()
    n = int(next(line.split()[2] for line in header if line.startswith("element vertex")))
    names = [line.split()[2] for line in header if line.startswith("property")]
    a = np.frombuffer(raw[end:], dtype="<f4", count=n * len(names)).reshape(n, len(names)).astype(np.float64)
    col = {nm: a[:, i] for i, nm in enumerate(names)}
    pts = np.stack([col["x"], col["y"], col["z"]], 1)
    op = 1 / (1 + np.exp(-col["opacity"]))
    return Gaussians(points=pts, normals=np.stack([col["nx"], col["ny"], col["nz"]], 1),
                     colors=np.stack([col[f"f_dc_{i}"] for i in range(3)], 1) * SH_C0 + 0.5,
                     opacity=op, scales=np.exp(np.stack([col[f"scale_{i}"] for i in range(3)], 1)),
                     rotations=np.stack([col[f"rot_{i}"] for i in range(4)], 1),
                     n_obs=np.ones(n, dtype=np.int32))
