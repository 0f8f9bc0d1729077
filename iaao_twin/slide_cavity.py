"""Line the base with the cavity a sliding part runs in, where no camera saw it (pipeline stage 9).

A closed drawer fills its compartment: the compartment's floor (the shelf it runs on), walls, back and
ceiling lie against the drawer's box and no camera sees them, in either state (the opened drawer still
covers its floor, and the body's panels hide the rest). A TSDF mesh of the base has none of that surface,
and the Chamfer distance of the static part counts it as missing at its full distance from the nearest
seen panel: the built-in cabinet's shelf under its drawer, seen from neither side, was 97 % of its CD-s
(4.48; 0.86 with the drawer's own closed mesh added to the base, in a probe).

The part's box is placed where the part is most inside the body: of its two observed positions, the one
whose centre lies nearer the base's centre along the slide. Its axes are the slide, the world's up and
their cross product; along the slide it spans the whole part, across it only the part's body (its rear
`1 - front_fraction`): a drawer's front panel overlaps the body's edges (the built-in cabinet's by 1 cm),
and a box that wide would lie inside the body's panels. Only the four faces along the slide are lined
(floor, walls, ceiling: the faces across it are the part's front, in plain sight, and its back, where a
body's back panel lies a panel's thickness behind the seen outside anyway), and a face only where the
body shows that it is enclosed there: base surface seen within a few voxels of the face's plane, over
`min_enclosed` of its width (a shelf's front edge under a drawer, the frame around it: the built-in
cabinet's shelf at 32 x 256 px 0.34; 20411's table drawer hangs under the top, and its floor's plane shows
0.1).
On such a face a grid of cells `gap_voxels` outside the box is tested against every view of both states
(`moving_parts.visibility_votes`): a cell that some view saw through, or saw a surface at, is known; the
others were never observed, and they are the cavity. A lid lifted off its pot gets nothing: its faces along
its lift are its rim, in plain sight. Regions of fewer than `min_cells` cells are dropped. The cavity is a
grid of squares one voxel wide, added to the base's mesh, coloured like the nearest base point; the twin's
notes say how much was added.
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
class SlideCavityConfig:
    gap_voxels: float = 1.0  # the cavity's faces lie this far outside the part's box (clearance)
    margin_voxels: float = 2.0  # depth tolerance of the seen-through / seen-surface tests
    min_cells: int = 9  # smaller unseen regions of a face are dropped
    box_quantile: float = 0.002  # the part's box: these quantiles of its vertices on each axis
    min_enclosed: float = 0.3  # a face is lined when the base was seen in its plane over this much of its width
    enclosure_voxels: float = 4.0  # ... or this far outside its plane
    front_fraction: float = 0.2  # the part's front, left out of its cross-section: this much of its length


def box_axes(direction: np.ndarray, points: np.ndarray, up: np.ndarray | None) -> np.ndarray:
    """(3, 3) rows: the slide direction, then up (or, without gravity, the points' widest direction
    across the slide), then their cross product. points (n, 3)."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    if up is not None:
        u = np.asarray(up, float) - np.dot(up, d) * d
    if up is None or np.linalg.norm(u) < 1e-6:  # a vertical slide: any direction across it
        X = points - points.mean(0)
        X = X - np.outer(X @ d, d)
        u = np.linalg.svd(X, full_matrices=False)[2][0]
    u = u / np.linalg.norm(u)
    return np.stack([d, u, np.cross(d, u)])


def closed_offset(part_points: np.ndarray, base_points: np.ndarray, direction: np.ndarray,
                  offsets: tuple[float, float]) -> float:
    """Of the part's displacements along the slide in its two states (relative to where part_points
    (n, 3) are), the one that puts its centre nearest the base's centre along the slide."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    c = float((part_points.mean(0) - base_points.mean(0)) @ d)
    return min(offsets, key=lambda o: abs(c + o))


def slide_cavity(part_vertices: np.ndarray, direction: np.ndarray, offset: float, opens: float,
                 base_points: np.ndarray,
                 base_colors: np.ndarray | None, views: list[tuple[StateImages, np.ndarray]], voxel: float,
                 up: np.ndarray | None = None, config: SlideCavityConfig | None = None):
    """A trimesh.Trimesh lining the part's box where no view observed it, or None.

    part_vertices : (n, 3) the part's mesh vertices, start world; offset : the displacement along
    `direction` (unit, start world) that puts them at the most-closed position (closed_offset); opens: +1
    when the part opens along `direction`, -1 when against it.
    base_points (m, 3) / base_colors (m, 3) uint8 or None: the base's points of both states, start world.
    views : [(state images, T_obs_from_start (4, 4))]: every state's images and the map from the start
    world into that state's world for the BASE's places (the end state: the base's motion, inverted).
    voxel : cell size (metres). up : the world's up with gravity, else None.
    """
    cfg = config or SlideCavityConfig()
    V = np.asarray(part_vertices, float)
    if len(V) < 4:
        return None
    A = box_axes(direction, V, up)
    local = (V + offset * A[0]) @ A.T
    lo = np.quantile(local, cfg.box_quantile, axis=0)
    hi = np.quantile(local, 1 - cfg.box_quantile, axis=0)
    # across the slide the cavity is as wide as the part's body, not its front: a drawer's front panel
    # overlaps the body's edges (the built-in cabinet's by 1 cm), and a box that wide lies in the panels
    s = opens * local[:, 0]
    body = local[s <= s.max() - cfg.front_fraction * (hi[0] - lo[0])]
    if len(body) >= 4:
        lo[1:] = np.quantile(body[:, 1:], cfg.box_quantile, axis=0)
        hi[1:] = np.quantile(body[:, 1:], 1 - cfg.box_quantile, axis=0)
    gap, margin = cfg.gap_voxels * voxel, cfg.margin_voxels * voxel
    base_local = np.asarray(base_points, float) @ A.T
    along = (base_local[:, 0] >= lo[0]) & (base_local[:, 0] <= hi[0])
    pieces = []
    for axis in (1, 2):  # the walls of the run: the faces along the slide
        a, b = [i for i in range(3) if i != axis]  # a = 0, the slide; b, the face's width
        na, nb = (np.maximum(1, np.ceil((hi[[a, b]] - lo[[a, b]]) / voxel)).astype(int)).tolist()
        for side in (-1, 1):
            level = (lo[axis] - gap) if side < 0 else (hi[axis] + gap)
            # the body's surface seen in the face's plane or just outside it (the front edge of a shelf under
            # a drawer, `enclosure_voxels` deep: the panel's thickness)
            out = side * (base_local[:, axis] - level)
            w = base_local[along & (out >= -gap - margin) & (out <= cfg.enclosure_voxels * voxel), b]
            bins = np.unique(np.floor((w - lo[b]) / voxel).astype(int))
            if np.count_nonzero((bins >= 0) & (bins < nb)) < cfg.min_enclosed * nb:
                continue  # the body shows no panel in this face's plane: nothing says it is enclosed
            ia, ib = np.meshgrid(np.arange(na), np.arange(nb), indexing="ij")
            c = np.zeros((ia.size, 3))
            c[:, a] = lo[a] + (ia.ravel() + 0.5) * voxel
            c[:, b] = lo[b] + (ib.ravel() + 0.5) * voxel
            c[:, axis] = level
            world = c @ A
            seen = np.zeros(len(world), dtype=np.int64)
            for obs, T_obs_from_start in views:
                free, occ = visibility_votes(transform_points(T_obs_from_start, world), obs, margin,
                                             dropouts="unknown")
                seen += free + occ
            unseen = (seen == 0).reshape(na, nb)
            regions, n = ndimage.label(unseen)
            if n == 0:
                continue
            sizes = ndimage.sum(unseen, regions, np.arange(1, n + 1))
            keep = np.isin(regions, 1 + np.flatnonzero(sizes >= cfg.min_cells))
            if keep.any():
                pieces.append(_face_mesh(np.argwhere(keep), axis, a, b, side, level, lo, voxel, A))
    if not pieces:
        return None
    import trimesh

    mesh = trimesh.util.concatenate(pieces)
    if base_colors is not None and len(base_points):
        _, i = cKDTree(base_points).query(mesh.vertices)
        rgb = np.asarray(base_colors)[i][:, :3].astype(np.uint8)
        mesh.visual.vertex_colors = np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], 1)
    return mesh


def _face_mesh(cells: np.ndarray, axis: int, a: int, b: int, side: int, level: float, lo: np.ndarray,
               voxel: float, A: np.ndarray):
    """Squares of side voxel on the cells (k, 2) of one box face, in the start world; normals outward."""
    import trimesh

    na, nb = cells.max(0) + 2
    corner = lambda i, j: i * nb + j  # noqa: E731 - corner (i, j) is cell (i, j)'s lower-left
    i, j = cells[:, 0], cells[:, 1]
    t1 = np.stack([corner(i, j), corner(i + 1, j), corner(i + 1, j + 1)], 1)
    t2 = np.stack([corner(i, j), corner(i + 1, j + 1), corner(i, j + 1)], 1)
    faces = np.concatenate([t1, t2])
    # (a, b, axis) is right-handed when axis follows b cyclically; flip so the normal points to `side`
    if ((a + 1) % 3 == b) != (side > 0):
        faces = faces[:, ::-1]
    ca, cb = np.meshgrid(np.arange(na), np.arange(nb), indexing="ij")
    local = np.zeros((ca.size, 3))
    local[:, a] = lo[a] + ca.ravel() * voxel
    local[:, b] = lo[b] + cb.ravel() * voxel
    local[:, axis] = level
    mesh = trimesh.Trimesh(local @ A, faces, process=False)
    mesh.remove_unreferenced_vertices()
    return mesh
