"""Close the base mesh's bottom where the object stands on the ground and no camera saw under it.

Capture cameras look down on the object (12-72 degrees of elevation), so the underside of whatever stands
on the ground is never seen, and a TSDF mesh ends at the lower rims of the walls: a pot's or a box's bottom
is missing, and the Chamfer distance of its whole floor is the distance to those rims (100015: CD-s 25.6,
99 % of it from the lowest tenth of the object's height).

With gravity (world z up, the object on the ground: reconstruct's default), a grid of cells at the base's
lowest height is tested against every view of both states: a cell that some view saw through (its pixel is
background, or the surface there lies behind the cell) is outside the object. The others are covered by
the object in every view. They are capped, except where the base was seen above the cell in the lower
part of its height: there the floor is a panel raised over a plinth (a cabinet's bottom, seen through its
opened door), and a cap at the ground would be surface that is not there (40147: CD-s 1.96 -> 3.82
without this rule). The cap is a flat grid of squares one voxel wide, facing down.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from .gaussians import StateImages
from .joints import transform_points
from .moving_parts import visibility_votes


@dataclass
class GroundCapConfig:
    margin_voxels: float = 2.0  # depth tolerance of the see-through test
    ground_quantile: float = 0.001  # the ground height: this quantile of the base points' heights
    raised_floor: float = 0.5  # base seen above a cell below this fraction of its height: no cap there
    min_cells: int = 9  # smaller capped regions are dropped (corners around a leg)


def ground_cap(points: np.ndarray, colors: np.ndarray | None, views: list[tuple[StateImages, np.ndarray]],
               voxel: float, config: GroundCapConfig | None = None):
    """A trimesh.Trimesh closing the unseen bottom of the base, or None when every cell was seen through.

    points : (n, 3) the base's points (both states), start-state world frame, z up.
    colors : (n, 3) uint8 their colours, or None; the cap takes the colour of the nearest low point.
    views : [(state images, T_obs_from_start (4, 4))] every state's images and the map from the start
        world into that state's world (for the end state: the base's motion, inverted).
    voxel : cell size (metres).
    """
    cfg = config or GroundCapConfig()
    P = np.asarray(points, dtype=np.float64)
    if len(P) < 3:
        return None
    z_g = float(np.quantile(P[:, 2], cfg.ground_quantile))
    lo, hi = P[:, :2].min(0) - voxel, P[:, :2].max(0) + voxel
    nx, ny = (np.ceil((hi - lo) / voxel).astype(int) + 1).tolist()
    gx, gy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    cells = np.stack([lo[0] + gx.ravel() * voxel, lo[1] + gy.ravel() * voxel,
                      np.full(gx.size, z_g + 0.5 * voxel)], axis=1)
    free = np.zeros(len(cells), dtype=np.int64)
    for obs, T_obs_from_start in views:
        free += visibility_votes(transform_points(T_obs_from_start, cells), obs, cfg.margin_voxels * voxel,
                                 dropouts="unknown")[0]
    cap = free == 0
    height = float(P[:, 2].max() - z_g)
    floor = P[(P[:, 2] > z_g + 3 * voxel) & (P[:, 2] < z_g + cfg.raised_floor * height)]
    if cap.any() and len(floor):
        cand = np.flatnonzero(cap)
        d, _ = cKDTree(floor[:, :2]).query(cells[cand, :2], distance_upper_bound=voxel)
        cap[cand[np.isfinite(d)]] = False
    cap = cap.reshape(nx, ny)
    regions, n = ndimage.label(cap)
    if n == 0:
        return None
    sizes = ndimage.sum(cap, regions, np.arange(1, n + 1))
    cap = np.isin(regions, 1 + np.flatnonzero(sizes >= cfg.min_cells))
    ii, jj = np.nonzero(cap)
    if len(ii) == 0:
        return None
    return _grid_mesh(ii, jj, nx, ny, lo, z_g, voxel, P, colors)


def _grid_mesh(ii, jj, nx, ny, lo, z, voxel, points, colors):
    """Squares of side voxel centred on cells (ii, jj) of the grid at lo, height z; normals -z."""
    import trimesh

    corner = lambda i, j: i * (ny + 1) + j  # noqa: E731 - corner (i, j) is cell (i, j)'s lower-left
    faces = np.concatenate([np.stack([corner(ii, jj), corner(ii, jj + 1), corner(ii + 1, jj + 1)], 1),
                            np.stack([corner(ii, jj), corner(ii + 1, jj + 1), corner(ii + 1, jj)], 1)])
    cx, cy = np.meshgrid(np.arange(nx + 1), np.arange(ny + 1), indexing="ij")
    verts = np.stack([lo[0] + (cx.ravel() - 0.5) * voxel, lo[1] + (cy.ravel() - 0.5) * voxel,
                      np.full(cx.size, z)], axis=1)
    mesh = trimesh.Trimesh(verts, faces, process=False)
    mesh.remove_unreferenced_vertices()
    if colors is not None:
        src = np.flatnonzero(points[:, 2] < z + 3 * voxel)  # never empty: z is a low quantile of them
        _, i = cKDTree(points[src, :2]).query(mesh.vertices[:, :2])
        rgb = np.asarray(colors)[src[i]][:, :3].astype(np.uint8)
        mesh.visual.vertex_colors = np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], 1)
    return mesh
