"""Class-agnostic 2D masks per view (pipeline stage 2).

A mask generator is any callable

    gen(rgb (H, W, 3) uint8, depth_m (H, W) float32, K_cv (3, 3), object_mask (H, W) bool | None)
        -> (H, W) int32 segment ids, -1 = no segment

The default, GeometricMaskGenerator, over-segments RGB-D without any learned model: it cuts the pixel grid
at depth discontinuities, at concave creases of the surface (normals from depth) and at colour edges, and
takes connected regions of what is left. Convex creases (the edges of one box) are kept inside a segment,
as in LCCP-style convexity segmentation, so one rigid part tends to be one mask; the view-consistent
clustering of stage 3 merges what one view splits.

Extension point for a SAM-like model: write a class with the same __call__ (run the model on `rgb`, return
its masks as one id image, -1 where no mask, restricted to `object_mask`) and pass an instance wherever a
mask generator is accepted. No weights are reachable offline here, so none is bundled.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy import ndimage

from .errors import UserError


class MaskGenerator(Protocol):
    def __call__(self, rgb: np.ndarray, depth_m: np.ndarray, K_cv: np.ndarray,
                 object_mask: np.ndarray | None) -> np.ndarray: ...


@dataclass
class GeometricMaskGenerator:
    """Depth + normal + colour over-segmentation, computed on a strided low-resolution grid."""

    work_size: int = 128  # segment on a grid of about this many pixels along the longer side (speed)
    depth_jump_rel: float = 0.02  # a depth step larger than this fraction of depth is a boundary ...
    depth_jump_footprints: float = 4.0  # ... when it is also larger than this many pixel footprints
    concave_deg: float = 20.0  # concave creases sharper than this are boundaries
    convex_deg: float | None = None  # None: convex creases never cut; a number: they cut above it
    color_delta_e: float = 12.0  # CIELAB difference between neighbours that is a colour edge
    min_pixels: int = 12  # segments smaller than this (on the work grid) are dropped and regrown
    grow_iters: int = 4  # label growth into boundary pixels, never across depth steps
    # Sensor noise: with neither option below, 1.5 mm-at-1 m depth noise shattered a view into ~25
    # pieces. Smoothing normals (default) kept proposals pure on clean and noisy captures alike; the
    # block median also calms noise but blurred a door/body crease more (cabinet purity 0.994 -> 0.95).
    smooth_normals: bool = True  # average normals over 3x3 grid neighbours before judging creases
    block_median: bool = False  # work-grid depth = median of each block's valid depths (else a sample)

    def __call__(self, rgb: np.ndarray, depth_m: np.ndarray, K_cv: np.ndarray,
                 object_mask: np.ndarray | None = None) -> np.ndarray:
        rgb, depth_m = _check_inputs(rgb, depth_m, object_mask)
        H, W = depth_m.shape
        s = max(1, int(np.ceil(max(H, W) / self.work_size)))
        rows = np.arange(s // 2, H, s)
        cols = np.arange(s // 2, W, s)
        if self.block_median and s > 1:
            z = _block_median_depth(depth_m, object_mask, s, len(rows), len(cols))
            # a block's median sits at the block centre: pixel coordinate s*j + s/2 (centres at +0.5)
            X = _camera_points(z, rows - s // 2 + s / 2 - 0.5, cols - s // 2 + s / 2 - 0.5, K_cv)
            valid = z > 0
        else:
            z = depth_m[np.ix_(rows, cols)].astype(np.float32)
            valid = np.isfinite(z) & (z > 0)
            if object_mask is not None:
                valid &= np.asarray(object_mask, dtype=bool)[np.ix_(rows, cols)]
            z = np.where(valid, z, np.float32(0))
            X = _camera_points(z, rows, cols, K_cv)
        footprint = z * s / K_cv[0, 0]
        lab = _lab(_block_mean(rgb, s, len(rows), len(cols)))
        steps = {ax: self._depth_steps(z, footprint, valid, ax) for ax in (0, 1)}
        ok = {ax: _pairs_valid(valid, ax) & ~steps[ax] for ax in (0, 1)}
        N = _normals(X, ok[1], ok[0])
        if self.smooth_normals:
            N = _smooth_normals(N, valid)
        cuts = {}
        for ax in (0, 1):
            a, b = _pair_slices(ax)
            color = np.linalg.norm(lab[a] - lab[b], axis=-1) > self.color_delta_e
            cuts[ax] = _pairs_valid(valid, ax) & (steps[ax] | self._creases(X, N, ok[ax], ax) | color)
        low = _segments_from_cuts(valid, cuts[1], cuts[0], self.min_pixels)
        low = _grow_labels(low, valid, ~ok[1], ~ok[0], self.grow_iters)
        full = _upsample_nearest(low, rows, cols, H, W, s)
        full_valid = np.isfinite(depth_m) & (depth_m > 0)
        if object_mask is not None:
            full_valid &= np.asarray(object_mask, dtype=bool)
        full[~full_valid] = -1
        return full

    def _depth_steps(self, z, footprint, valid, axis):
        """(h, w-1) or (h-1, w) bool: a depth discontinuity between neighbours along `axis`."""
        a, b = _pair_slices(axis)
        dz = np.abs(z[a] - z[b])
        thr = np.maximum(self.depth_jump_rel * np.minimum(z[a], z[b]),
                         self.depth_jump_footprints * np.minimum(footprint[a], footprint[b]))
        return _pairs_valid(valid, axis) & (dz > thr)

    def _creases(self, X, N, ok, axis):
        """Crease flags between neighbours along `axis`, shaped like `ok`.

        The pair (i, i+1) is judged from the normals of pixels i-1 and i+2 (central differences at i and
        i+1 straddle the crease and are mixed), falling back to i and i+1 where those are not connected.
        """
        n = X.shape[axis]
        take = lambda arr, lo, hi: np.take(arr, np.arange(lo, hi), axis=axis)  # noqa: E731
        okp = np.pad(ok, [(1, 1) if ax == axis else (0, 0) for ax in range(2)], constant_values=False)
        use_a = take(okp, 0, n - 1)[..., None]  # link (i-1, i) exists
        use_b = take(okp, 2, n + 1)[..., None]  # link (i+1, i+2) exists
        Np = np.pad(N, [(1, 1) if ax == axis else (0, 0) for ax in range(3)])
        Xp = np.pad(X, [(1, 1) if ax == axis else (0, 0) for ax in range(3)])
        na = np.where(use_a, take(Np, 0, n - 1), take(N, 0, n - 1))
        nb = np.where(use_b, take(Np, 3, n + 2), take(N, 1, n))
        xa = np.where(use_a, take(Xp, 0, n - 1), take(X, 0, n - 1))
        xb = np.where(use_b, take(Xp, 3, n + 2), take(X, 1, n))
        known = (np.einsum("...i,...i->...", na, na) > 0.25) & (np.einsum("...i,...i->...", nb, nb) > 0.25)
        cos = np.einsum("...i,...i->...", na, nb)
        # LCCP convexity: with normals facing the camera, (n_a - n_b) . (x_a - x_b) > 0 on a convex crease
        convex = np.einsum("...i,...i->...", na - nb, xa - xb) > 0
        cos_convex = -2.0 if self.convex_deg is None else np.cos(np.radians(self.convex_deg))
        return known & ok & (cos < np.where(convex, cos_convex, np.cos(np.radians(self.concave_deg))))


def _pair_slices(axis):
    """Index pairs (a, b) of each pixel and its neighbour to the right (axis 1) or below (axis 0)."""
    if axis == 1:
        return (slice(None), slice(None, -1)), (slice(None), slice(1, None))
    return (slice(None, -1), slice(None)), (slice(1, None), slice(None))


def _pairs_valid(valid, axis):
    a, b = _pair_slices(axis)
    return valid[a] & valid[b]


def _check_inputs(rgb, depth_m, object_mask):
    rgb = np.asarray(rgb)
    depth_m = np.asarray(depth_m, dtype=np.float32)
    if depth_m.ndim != 2:
        raise ValueError("depth_m must be (H, W)")
    if rgb.shape[:2] != depth_m.shape or rgb.ndim != 3 or rgb.shape[2] < 3:
        raise ValueError(f"rgb must be (H, W, 3) with the depth's size {depth_m.shape}, got {rgb.shape}")
    if object_mask is not None and np.shape(object_mask) != depth_m.shape:
        raise ValueError("object_mask must be (H, W) like depth_m")
    return rgb[..., :3], depth_m


def _camera_points(z, rows, cols, K_cv):
    """(h, w, 3) points in the OpenCV camera frame of the sampled pixels (full-resolution coordinates)."""
    u = ((cols[None, :] + 0.5 - K_cv[0, 2]) / K_cv[0, 0]).astype(z.dtype)
    v = ((rows[:, None] + 0.5 - K_cv[1, 2]) / K_cv[1, 1]).astype(z.dtype)
    return np.stack(np.broadcast_arrays(u * z, v * z, z), axis=-1)


def _normals(X, ok_r, ok_d):
    """(h, w, 3) unit normals facing the camera; zero where unknown.

    X : (h, w, 3) camera-frame points; ok_r (h, w-1) / ok_d (h-1, w): neighbour links on one surface (both
    valid, no depth step). Tangents are central differences where both links exist, else one-sided, so a
    depth step never tilts a normal.
    """
    def tangent(ok, axis):
        n = X.shape[axis]
        pad = [(1, 1) if ax == axis else (0, 0) for ax in range(2)]
        okp = np.pad(ok, pad, constant_values=False)
        fwd_ok = np.take(okp, np.arange(1, n + 1), axis=axis)[..., None]  # link (i, i+1)
        bwd_ok = np.take(okp, np.arange(0, n), axis=axis)[..., None]  # link (i-1, i)
        Xp = np.pad(X, [(1, 1) if ax == axis else (0, 0) for ax in range(3)], mode="edge")
        nxt = np.take(Xp, np.arange(2, n + 2), axis=axis)
        prv = np.take(Xp, np.arange(0, n), axis=axis)
        return (np.where(fwd_ok, nxt, X) - np.where(bwd_ok, prv, X)) * (fwd_ok | bwd_ok)

    n = np.cross(tangent(ok_r, 1), tangent(ok_d, 0))
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)
    flip = np.sum(n * X, axis=-1) > 0  # face the camera (at the origin)
    n[flip] *= -1
    return n


def _block_mean(rgb, s, h, w):
    """(h, w, 3) float32 in [0, 1]: the mean colour of each s x s block of the work grid.

    Averaging within a block calms texture without blurring across blocks, so a colour boundary stays
    a full-strength step between two neighbouring grid pixels."""
    H, W = rgb.shape[:2]
    pad = ((0, max(0, h * s - H)), (0, max(0, w * s - W)), (0, 0))
    x = rgb[: h * s, : w * s, :3]
    if pad[0][1] or pad[1][1]:
        x = np.pad(x, pad, mode="edge")
    # two reductions over contiguous axes (rows of blocks, then columns): ~4x faster than one 2-axis mean
    rows = np.ascontiguousarray(x).reshape(h, s, w * s * 3).sum(axis=1, dtype=np.uint32)
    blocks = rows.reshape(h, w, s, 3).sum(axis=2, dtype=np.uint32)
    return blocks.astype(np.float32) / np.float32(255 * s * s)


def _block_median_depth(depth_m, object_mask, s, h, w):
    """(h, w) float32: median of the valid (object) depths of each s x s block; 0 where fewer than half
    of the block's pixels are valid (a block on the silhouette takes the majority side)."""
    H, W = depth_m.shape
    d = np.where(np.isfinite(depth_m) & (depth_m > 0), depth_m, 0).astype(np.float32)
    if object_mask is not None:
        d = np.where(object_mask, d, 0)
    pad = ((0, max(0, h * s - H)), (0, max(0, w * s - W)))
    d = np.pad(d[: h * s, : w * s], pad)
    blocks = d.reshape(h, s, w, s).transpose(0, 2, 1, 3).reshape(h, w, s * s)
    blocks = np.sort(blocks, axis=-1)  # zeros (invalid) first
    n_valid = np.count_nonzero(blocks, axis=-1)
    pick = s * s - n_valid + n_valid // 2
    z = np.take_along_axis(blocks, np.minimum(pick, s * s - 1)[..., None], axis=-1)[..., 0]
    return np.where(n_valid * 2 >= s * s, z, np.float32(0))


def _smooth_normals(N, valid):
    """3x3 mean of the valid neighbours' normals, renormalised; unknown (zero) normals stay zero."""
    known = valid & (np.einsum("...i,...i->...", N, N) > 0.25)
    w = ndimage.uniform_filter(known.astype(np.float32), size=3)
    S = np.stack([ndimage.uniform_filter(np.where(known, N[..., a], 0), size=3) for a in range(3)], -1)
    norm = np.linalg.norm(S, axis=-1, keepdims=True)
    out = np.divide(S, norm, out=np.zeros_like(S), where=(norm > 1e-6) & (w[..., None] > 0))
    out[~known] = 0
    return out


def _lab(rgb01):
    from skimage.color import rgb2lab

    return rgb2lab(rgb01)


def _segments_from_cuts(valid, cut_r, cut_d, min_pixels):
    """Connected regions of pixels that touch no cut, (h, w) int32 ids 0..k-1, -1 elsewhere.

    A pixel next to a cut is a boundary pixel (this closes one-pixel gaps in the cut lines); boundary
    pixels are labelled afterwards by growth.
    """
    core = valid.copy()
    core[:, :-1] &= ~cut_r
    core[:, 1:] &= ~cut_r
    core[:-1, :] &= ~cut_d
    core[1:, :] &= ~cut_d
    lab, n = ndimage.label(core)
    sizes = np.bincount(lab.ravel(), minlength=n + 1)
    keep = sizes >= min_pixels
    keep[0] = False
    remap = np.full(n + 1, -1, dtype=np.int32)
    remap[keep] = np.arange(int(keep.sum()), dtype=np.int32)
    return remap[lab]


def _grow_labels(lab, valid, block_r, block_d, iters):
    """Spread labels into unlabelled valid pixels from 4-neighbours, never across a depth step."""
    lab = lab.copy()
    for _ in range(iters):
        todo = valid & (lab < 0)
        if not todo.any():
            break
        new = lab.copy()
        # neighbour to the right / left / below / above, where the link is not a depth step
        cand = [
            (np.s_[:, :-1], np.s_[:, 1:], block_r),
            (np.s_[:, 1:], np.s_[:, :-1], block_r),
            (np.s_[:-1, :], np.s_[1:, :], block_d),
            (np.s_[1:, :], np.s_[:-1, :], block_d),
        ]
        for dst, src, block in cand:
            take = todo[dst] & (lab[src] >= 0) & ~block & (new[dst] < 0)
            new[dst] = np.where(take, lab[src], new[dst])
        lab = new
    return lab


def _upsample_nearest(low, rows, cols, H, W, s):
    r = np.minimum(np.arange(H) // s, len(rows) - 1)
    c = np.minimum(np.arange(W) // s, len(cols) - 1)
    return low[np.ix_(r, c)].astype(np.int32)


GENERATORS = {"geometric": GeometricMaskGenerator}


def get_mask_generator(name: str = "geometric", **opts) -> MaskGenerator:
    """A mask generator by name ("geometric"), with its dataclass fields as keyword options."""
    if name not in GENERATORS:
        raise UserError(f"unknown mask generator {name!r}; choose one of {', '.join(GENERATORS)} "
                        "or pass your own object with the MaskGenerator call signature")
    try:
        return GENERATORS[name](**opts)
    except TypeError as e:
        cls = GENERATORS[name].__name__
        raise UserError(f"mask generator {name!r}: {e}; see the fields of iaao_twin.masks.{cls}") from e


class ViewReader:
    """rgb(i), depth_m(i), mask(i) of a state's views: from images already in memory when given (any
    object with (V, H, W[, 3]) arrays .rgb, .depth_m and .mask or None, like gaussians.StateImages),
    else read from the capture's files. Saves decoding every PNG once per stage."""

    def __init__(self, state, images=None):
        self.state, self.images = state, images

    def rgb(self, i: int) -> np.ndarray:
        return self.state.load_rgb(i) if self.images is None else self.images.rgb[i]

    def depth_m(self, i: int) -> np.ndarray:
        return self.state.load_depth_m(i) if self.images is None else self.images.depth_m[i]

    def mask(self, i: int) -> np.ndarray | None:
        if self.images is None:
            return self.state.load_mask(i)
        return None if self.images.mask is None else self.images.mask[i]
