"""Nearest-neighbour helpers for a 2-core machine.

`query` is cKDTree.query on both cores only for batches large enough to gain from them. scipy starts its
worker threads on every call, which cost 0.4-0.8 ms here, more than a batch of 2,000 points takes on one core
(500 points: 0.8 ms on one core, 1.5 ms on two; 2,000: 4.9 / 5.3 ms; 5,000: 9.1 / 6.3 ms; 50,000: 122 / 65 ms),
and ICP asks about 2,000 points thousands of times per reconstruction. The answers do not depend on the
number of workers.

`NearGrid` rules out, without the tree, the places that have no cloud point within a radius.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

PARALLEL_MIN_POINTS = 3000


def query(tree: cKDTree, points: np.ndarray, **kwargs):
    """tree.query(points, **kwargs), on all cores for at least PARALLEL_MIN_POINTS points (m, 3)."""
    return tree.query(points, workers=-1 if len(points) >= PARALLEL_MIN_POINTS else 1, **kwargs)


class NearGrid:
    """Which places may have one of a cloud's points within `radius`: the cloud's cells on a grid of cells
    a little wider than radius, grown by one cell. A place in an empty cell has no point within radius
    (each coordinate is off by less than one cell); one in a full cell may have."""

    def __init__(self, points: np.ndarray, radius: float, pad: int = 3, max_cells: int = 2 ** 24) -> None:
        self.cell = 1.001 * radius  # wider than radius, so rounding cannot lose a neighbour
        while True:  # wider cells rule out less but stay exact: a cloud far larger than radius stays small
            self.origin = points.min(0) - pad * self.cell
            # pad cells on every side: the border stays empty, so places off the grid can be clipped onto it
            self.shape = np.floor((points.max(0) - self.origin) / self.cell).astype(np.int64) + pad + 1
            if np.prod(self.shape.astype(float)) <= max_cells:
                break
            self.cell *= 2
        occupied = np.zeros(self.shape, bool)
        c = np.floor((points - self.origin) / self.cell).astype(np.intp)
        occupied[c[:, 0], c[:, 1], c[:, 2]] = True
        self.full = ndimage.binary_dilation(occupied, np.ones((3, 3, 3), bool)).ravel()

    def maybe_moved(self, P: np.ndarray, H: np.ndarray) -> np.ndarray:
        """(n, h) bool: whether each of the (n, 3) points P, moved by each of the (h, 4, 4) motions H, may
        have a cloud point within radius. Cell coordinates in float32 (off by far less than the 0.1 %
        margin of the cell width, as the points are taken about their centre), all motions in one matrix
        product."""
        h, s = len(H), self.shape
        o = P.mean(0)
        A = np.swapaxes(H[:, :3, :3], 1, 2) / self.cell  # (h, 3, 3): row vectors times A
        A_all = A.transpose(1, 0, 2).reshape(3, 3 * h).astype(np.float32)
        G = ((P - o).astype(np.float32) @ A_all).reshape(len(P), h, 3)
        G += ((H[:, :3, :3] @ o + H[:, :3, 3] - self.origin) / self.cell).astype(np.float32)
        np.clip(G, 0, (s - 1).astype(np.float32), out=G)  # off the grid -> its empty border
        c = G.astype(np.int32)  # truncation is floor from 0 up; int32 holds max_cells
        s32 = s.astype(np.int32)
        flat = c[..., 0] * (s32[1] * s32[2])
        flat += c[..., 1] * s32[2]
        flat += c[..., 2]
        return self.full[flat]
