"""Part meshes by TSDF fusion per part, over both states (pipeline stage 9).

Each part gets its own open3d ScalableTSDFVolume (open3d 0.19: 0.20's legacy volume returns empty meshes).
A view contributes to part k only its pixels labelled k (the rest of its depth is blanked). Start-state
views integrate with their own camera poses; end-state views of part k integrate with the pose
T_start_from_end[k] @ T_world_cam, which carries the end-state observation of the part back into the
start-state world: the paper's state fusion, so what one state hides (an open drawer's inside) fills the
start-state mesh. Meshes come out in the start-state world frame, with vertex colours, cleaned (degenerate
and duplicate elements removed, small disconnected pieces of moving parts dropped, simplified to at most
`max_faces` faces), ready for convex decomposition.

Small pieces: part 0 (the base, by reconstruct's convention) keeps every piece of `min_triangles` or more,
because much of a body is seen only in pieces (the panels inside a cabinet, seen through an opened drawer).
A moving part keeps pieces of at least `keep_fraction` of its largest, and smaller ones only where the start
state saw them, the end state saw their place empty (the part left it) and did not see through the place
the part's motion took them to (`_vacated`): most of its small pieces were static surface labelled with it
(patches of a cabinet's bottom panel that a door's turn about a vertical axis maps onto itself, panels
inside a body seen past an open door), which the end state sees where it was or not at all, or surface
only end views carried back on a wrong end label, but some were the part's own (an oven door's window,
recessed from its frame). A small piece is kept too when both states' views saw it labelled with the part,
where the part's motion has it in each (`_seen_own`): the mechanism under 179's seat, seen from low cameras
in both states, whose place the end state could not see into. Of those, one that no chain of the part's
kept pieces, each within `isolated_voxels` of the next, joins to its largest is dropped all the same
(`_isolated`). A piece of
`keep_fraction` or more other than the part's largest is dropped when the views of either state saw its
place as the base's (`_claimed`). Measured on the 17 PartNet-Mobility captures: keeping the base's pieces
took the mean CD-s 4.00 -> 3.52, CD-w 3.72 -> 3.14, CD-m unchanged; keeping every piece of the moving parts
too made CD-m 5.9 (40147's door 0.11 -> 39); keeping the vacated ones took CD-m 3.48 -> 2.35 (101773's door
3.14 -> 0.35, 12085's drawer 35.2 -> 22.4); those seen with their part in both states, 1.37 -> 0.84 (179's
seat 5.84 -> 2.15, 12085's drawer 8.90 -> 5.29). Fusing all 64 views instead of 32 helped CD-m (2.94) but
moved 45940's door 3 mm up, and its hulls jammed on the open drawer above it (verify's sweep failed): not
done.

Speed: views are integrated on a strided grid of about `work_size` pixels and at most `max_views` views
per state (evenly spaced) are used.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np

from .cameras import GL_TO_CV
from .capture_format import Capture, CaptureState
from .masks import ViewReader


def import_open3d():
    """Import open3d, asking its OpenMP threads to sleep rather than spin when idle.

    On a busy 2-core machine spinning OpenMP workers made one TSDF integration 50-1000 ms instead of
    3-7 ms (measured). The setting only takes effect when libgomp is not loaded yet; the CLI should set
    OMP_WAIT_POLICY=PASSIVE at start-up for the same reason.
    """
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import open3d as o3d

    return o3d


@dataclass
class PartMeshConfig:
    sdf_trunc_voxels: float = 2.0  # TSDF truncation, in voxels (4 merged thin panels seen from both sides)
    max_views: int | None = 32  # per state, evenly spaced; None = all
    work_size: int | None = 256  # integrate on a strided grid of about this many pixels; None = full
    depth_max_m: float = 20.0  # ignore depth beyond this
    min_part_pixels: int = 10  # a view contributes to a part only with this many of its pixels
    keep_fraction: float = 0.1  # a moving part keeps pieces with >= this fraction of its largest's triangles
    base_keep_fraction: float = 0.0  # ... and part 0, the base (see the module docstring)
    min_triangles: int = 20  # ... and at least this many triangles
    vacated_fraction: float = 0.5  # with state_images: a moving part's smaller piece is kept when this
    # fraction of its triangles' corners were vacated (see fuse_part_meshes, _vacated)
    vacated_margin_voxels: float = 2.0  # depth tolerance of that test and of the claimed test below
    isolated_voxels: float = 50.0  # a moving part's smaller piece is dropped when no chain of its pieces, each
    # this near the next, joins it to the largest (see _isolated)
    claimed_fraction: float = 0.5  # with state_images: a moving part's piece of keep_fraction or more, other
    # than its largest, is dropped when this fraction of its vertices were seen as the base's (see _claimed)
    own_fraction: float = 0.5  # with state_images: a moving part's smaller piece is kept when this fraction of
    # its vertices were seen as the part's own in both states (see _seen_own)
    max_faces: int | None = 50000  # quadric-simplify larger meshes to this many faces (CoACD runs on them)
    max_off_voxels: float = 3.0  # ... gently where the default left surface this far off (see simplify)


def fuse_part_meshes(capture: Capture, pixel_labels: dict[str, list[np.ndarray]],
                     T_start_from_end: dict[int, np.ndarray], voxel_size: float,
                     config: PartMeshConfig | None = None, progress: bool = False,
                     timings: dict[str, float] | None = None, images: dict | None = None,
                     state_images: dict | None = None) -> dict:
    """TSDF-fuse each labelled part over both states.

    pixel_labels : {"start": [(H, W) int per start frame], "end": [... per end frame]}, part index per
        pixel, -1 = none; a None entry skips that view; "end" may be absent.
    T_start_from_end : {part: (4, 4)} maps part k's end-state world coordinates into the start-state world
        (rigid, or a similarity whose scale multiplies depth); parts missing here use start views only.
    voxel_size : metres.
    images : optional {"start": ..., "end": ...} views already in memory (see masks.ViewReader).
    state_images : optional {"start": ..., "end": ...} gaussians.StateImages. With them (and the base's
        T_start_from_end[0]), a moving part also keeps those of its pieces under keep_fraction of its
        largest that the start state saw where they are, whose places the end state saw empty, and whose
        places moved with the part it did not: the part left them, so they were the part's (101773's
        oven door window, recessed from its frame, is such pieces). Static surface labelled with a part
        is seen where it was, or not at all (inside a body behind a closed door); pieces that only end
        views carried back rest on the end state's labels alone (the demo cabinet's open door, labelled
        drawer in a few end views, became a piece inside the body). Without state_images such pieces are
        dropped. With them, a larger piece other than the part's largest is dropped when either state's
        views saw its place, where the part had it in that state, as the base's more than as the part's
        (`_claimed`: a body's panel along a drawer's slide, labelled with the drawer in one state).
    Returns {part: trimesh.Trimesh} in the start-state world frame, vertex colours set; parts that produce
    no surface are left out.
    """
    o3d = import_open3d()
    cfg = config or PartMeshConfig()
    if not (voxel_size > 0 and np.isfinite(voxel_size)):
        raise ValueError("voxel_size must be a positive number of metres")
    t0 = time.perf_counter()
    volumes: dict[int, o3d.pipelines.integration.ScalableTSDFVolume] = {}
    for name in ("start", "end"):
        labels = pixel_labels.get(name)
        if labels is None:
            continue
        state = capture.states[name]
        if len(labels) != len(state.frames):
            raise ValueError(f"pixel_labels[{name!r}] has {len(labels)} images for "
                             f"{len(state.frames)} frames")
        poses = None if name == "start" else {k: np.asarray(T, float) for k, T in T_start_from_end.items()}
        reader = ViewReader(state, None if images is None else images.get(name))
        _integrate_state(state, reader, labels, poses, volumes, voxel_size, cfg, progress)
    t1 = time.perf_counter()
    meshes = {}
    for k in sorted(volumes):
        keep = cfg.base_keep_fraction if k == 0 else cfg.keep_fraction
        vacated = votes = None
        if state_images is not None and k != 0 and 0 in T_start_from_end and k in T_start_from_end:
            T_base, T_part = (np.linalg.inv(np.asarray(T_start_from_end[i], float)) for i in (0, k))
            margin = cfg.vacated_margin_voxels * voxel_size
            vacated = lambda x: _vacated(x, state_images, T_base, T_part, margin)  # noqa: E731
            votes = lambda x: _label_votes(x, state_images, pixel_labels, k, T_part, margin)  # noqa: E731
        m = _clean(volumes[k].extract_triangle_mesh(), cfg, voxel_size, keep, vacated, votes)
        if m is not None:
            meshes[k] = m
    if timings is not None:
        timings.update({"tsdf_integrate_s": t1 - t0, "tsdf_extract_s": time.perf_counter() - t1})
    return meshes


def _integrate_state(state: CaptureState, reader: ViewReader, labels, poses, volumes, voxel_size, cfg,
                     progress):
    """Integrate one state's views into the per-part volumes. poses None = start state (own poses)."""
    from tqdm import tqdm

    o3d = import_open3d()

    F = len(state.frames)
    index = range(F)
    if cfg.max_views is not None and F > cfg.max_views:
        index = sorted({int(round(x)) for x in np.linspace(0, F - 1, cfg.max_views)})
    s = 1 if cfg.work_size is None else max(1, int(np.ceil(max(state.w, state.h) / cfg.work_size)))
    rows, cols = np.arange(s // 2, state.h, s), np.arange(s // 2, state.w, s)
    intr = _o3d_intrinsics(state.K_cv, s, len(cols), len(rows))
    for i in tqdm(index, desc=f"tsdf {state.name}", disable=not progress, leave=False):
        if labels[i] is None:
            continue
        lab = np.asarray(labels[i])[np.ix_(rows, cols)]
        parts = [k for k in np.unique(lab) if k >= 0 and (poses is None or k in poses)]
        parts = [k for k in parts if np.count_nonzero(lab == k) >= cfg.min_part_pixels]
        if not parts:
            continue
        depth = reader.depth_m(i)[np.ix_(rows, cols)]
        color = o3d.geometry.Image(np.ascontiguousarray(reader.rgb(i)[np.ix_(rows, cols)]))
        T_world_cam_gl = state.frames[i].T_world_cam_gl
        for k in parts:
            if poses is None:
                T, scale = T_world_cam_gl, 1.0
            else:
                T, scale = _moved_camera(poses[int(k)], T_world_cam_gl)
            d = np.where(lab == k, depth * scale, 0).astype(np.float32)
            rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
                color, o3d.geometry.Image(d), depth_scale=1.0, depth_trunc=cfg.depth_max_m,
                convert_rgb_to_intensity=False)
            vol = volumes.get(int(k))
            if vol is None:
                vol = volumes[int(k)] = o3d.pipelines.integration.ScalableTSDFVolume(
                    voxel_length=voxel_size, sdf_trunc=cfg.sdf_trunc_voxels * voxel_size,
                    color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8)
            vol.integrate(rgbd, intr, np.linalg.inv(T @ GL_TO_CV))


def _o3d_intrinsics(K_cv, s, w, h):
    """open3d intrinsics of the grid that samples every s-th pixel starting at s // 2.

    Grid pixel j has its centre at full-resolution coordinate s * j + s // 2 + 0.5, so in grid
    coordinates (centres at +0.5) fx' = fx / s and cx' = (cx - s // 2 - 0.5) / s + 0.5; open3d puts pixel
    centres at integers, hence the final - 0.5 (ENVIRONMENT.md).
    """
    o3d = import_open3d()
    fx, fy = K_cv[0, 0] / s, K_cv[1, 1] / s
    cx = (K_cv[0, 2] - s // 2 - 0.5) / s + 0.5
    cy = (K_cv[1, 2] - s // 2 - 0.5) / s + 0.5
    return o3d.camera.PinholeCameraIntrinsic(int(w), int(h), fx, fy, cx - 0.5, cy - 0.5)


def _moved_camera(T_start_from_end: np.ndarray, T_world_cam_gl: np.ndarray) -> tuple[np.ndarray, float]:
    """Camera pose in the start world for an end-state view, and the depth scale of a similarity.

    For T = [sR | t], a camera point p maps to sR(R_c p + t_c) + t = (R R_c)(s p) + (s R t_c + t): a rigid
    pose [R R_c | s R t_c + t] seeing depth scaled by s.
    """
    A = T_start_from_end[:3, :3]
    scale = float(np.cbrt(np.linalg.det(A)))
    R = A / scale
    T = np.eye(4)
    T[:3, :3] = R @ T_world_cam_gl[:3, :3]
    T[:3, 3] = scale * (R @ T_world_cam_gl[:3, 3]) + T_start_from_end[:3, 3]
    return T, scale


def _vacated(points: np.ndarray, images: dict, T_base: np.ndarray, T_part: np.ndarray,
             margin: float) -> np.ndarray:
    """(n,) bool: start-world points of a part that some start view saw as surface, that the end state
    saw through where they were (carried by the base's motion T_base (4, 4), end from start), and that it
    did not see through where the part took them (T_part (4, 4)). "Saw through": more of its views saw
    through the place than saw surface there. points : (n, 3) start world; images : {"start": ...,
    "end": ...} gaussians.StateImages."""
    from .joints import transform_points
    from .moving_parts import visibility_votes

    seen = visibility_votes(points, images["start"], margin, "unknown")[1] > 0
    free, occ = visibility_votes(transform_points(T_base, points), images["end"], margin, "unknown")
    free_moved, occ_moved = visibility_votes(transform_points(T_part, points), images["end"], margin,
                                             "unknown")
    return seen & (free > occ) & ~(free_moved > occ_moved)


def _clean(mesh, cfg: PartMeshConfig, voxel_size: float, keep_fraction: float, vacated=None, votes=None):
    """open3d TriangleMesh (from a TSDF of voxel_size metres) -> cleaned trimesh.Trimesh (vertex colours
    uint8), or None when empty. Connected pieces under keep_fraction of the largest's triangles are
    dropped, except with vacated ((n, 3) points -> (n,) bool, see _vacated) those of which
    vacated_fraction or more of the triangles' corners are vacated, and with votes ((n, 3) points ->
    _label_votes) those of which own_fraction or more of the vertices (at most 200, evenly picked) were
    seen as the part's own in both states (_seen_own). With votes, a piece of keep_fraction or more other
    than the largest is dropped when claimed_fraction or more of its vertices are claimed (_claimed).
    Small pieces do not have the claimed test: thin surface (12085's wire racks) is often labelled with
    the base, and half of 12085's vacated pieces would be claimed."""
    import trimesh

    mesh.remove_degenerate_triangles()
    mesh.remove_duplicated_triangles()
    mesh.remove_duplicated_vertices()
    mesh.remove_unreferenced_vertices()
    if len(mesh.triangles) == 0:
        return None
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    cluster, n_tri = connected_pieces(F)
    main = n_tri >= keep_fraction * n_tri.max()
    keep = n_tri >= cfg.min_triangles
    small = keep & ~main
    if vacated is not None and small.any():
        tri = F[small[cluster]]
        used, inv = np.unique(tri, return_inverse=True)
        flags = vacated(V[used])[inv.reshape(tri.shape)].mean(1)
        frac = np.bincount(cluster[small[cluster]], flags, minlength=len(n_tri)) / np.maximum(n_tri, 1)
        ours = frac >= cfg.vacated_fraction
        if votes is not None:
            for p, idx in _piece_vertices(len(V), F, cluster, np.flatnonzero(small & ~ours)).items():
                ours[p] = _seen_own(votes(V[idx])).mean() >= cfg.own_fraction
        keep &= main | ours
        keep &= ~_isolated(V, F, cluster, keep, keep & ~main, cfg.isolated_voxels * voxel_size)
    else:
        keep &= main
    if votes is not None:
        others = np.flatnonzero(keep & main & (np.arange(len(n_tri)) != np.argmax(n_tri)))
        for p, idx in _piece_vertices(len(V), F, cluster, others).items():
            keep[p] = _claimed(votes(V[idx])).mean() < cfg.claimed_fraction
    if not keep.any():
        return None
    mesh.remove_triangles_by_mask(~keep[cluster])
    mesh.remove_unreferenced_vertices()
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    colors = (np.clip(np.asarray(mesh.vertex_colors), 0, 1) * 255).round().astype(np.uint8)
    if cfg.max_faces is not None and len(F) > cfg.max_faces:
        V, F, colors = simplify(V, F, colors, cfg.max_faces, cfg.max_off_voxels * voxel_size)
    tm = trimesh.Trimesh(V, F, vertex_colors=colors if len(colors) else None, process=True)
    tm.update_faces(tm.nondegenerate_faces())
    tm.remove_unreferenced_vertices()
    return tm if len(tm.faces) else None


def _label_votes(points: np.ndarray, images: dict, labels: dict, part: int, T_part: np.ndarray,
                 margin: float) -> dict:
    """{state: (own (n,), base (n,))}: how many views of each state saw the start-world points (n, 3) of a
    part as surface labelled with the part, and as surface labelled base (0), in the start state where they
    are and in the end state where the part took them (T_part (4, 4), end from start). Depth within margin
    of the view's counts as seen. images : {"start", "end"}: gaussians.StateImages; labels : {"start",
    "end"}: per view (H, W) int part per pixel, -1 none; a state without labels is left out."""
    from .joints import transform_points

    out = {}
    for name, P in (("start", points), ("end", transform_points(T_part, points))):
        if labels.get(name) is not None:
            out[name] = seen_labelled(P, images[name], labels[name], part, margin)
    return out


def seen_labelled(points: np.ndarray, obs, labels: list, part: int, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """(own (n,), base (n,)): how many views of one state saw the points (n, 3) (that state's world) as
    surface labelled with the part, and as surface labelled base (0); depth within margin counts as seen.
    obs : gaussians.StateImages; labels : per view (H, W) int part per pixel, -1 none (None skips a view)."""
    from .moving_parts import pixels

    own, base = np.zeros(len(points), int), np.zeros(len(points), int)
    for v, lab in enumerate(labels):
        if lab is None:
            continue
        r, c, z, ok = pixels(points, obs, v)
        d = obs.depth_m[v, r, c]
        seen = ok & (d > 0) & (np.abs(d - z) <= margin)
        own += seen & (lab[r, c] == part)
        base += seen & (lab[r, c] == 0)
    return own, base


def _claimed(votes: dict) -> np.ndarray:
    """(n,) bool, from _label_votes: points that more views of a state saw as base surface than as the
    part's own. A plane along a slide maps onto itself, so a body's side panel beyond a drawer's back,
    labelled with the drawer in one state (by noise), became a large piece of its mesh, while the other
    state's views saw the panel there as the base's (40147's and 41083's noisy drawers: 5,221 and 4,788
    triangles, 0.17 units from the drawer; 14 base views to 0.1 own). A piece of the part's own is seen as
    its own, or not at all."""
    return np.logical_or.reduce([base > own for own, base in votes.values()])


def _seen_own(votes: dict) -> np.ndarray:
    """(n,) bool, from _label_votes: points that more views saw as the part's own than as the base's in
    both states: where they are at the start and where the part's motion took them at the end. Static
    surface labelled with a part is not where the part's motion takes it, and a piece only one state's
    labels put on the part rests on those labels alone; the part's own surface is seen with it in both
    (179's seat: the mechanism under it, 5,642 triangles below a tenth of the seat's largest piece, seen
    from low cameras in both states but hidden from the end state's view of its place, so not vacated)."""
    if len(votes) < 2:  # one state's labels only
        return np.zeros(len(votes["start"][0]), bool)
    return np.logical_and.reduce([own > base for own, base in votes.values()])


def _piece_vertices(n_vertices: int, F: np.ndarray, piece: np.ndarray, pieces, per_piece: int = 200) -> dict:
    """{p: indices of at most per_piece of piece p's vertices, evenly picked} for p in pieces; F (m, 3)
    triangles, piece (m,) piece per triangle (a vertex two pieces share goes to the later one)."""
    vpiece = np.full(n_vertices, -1)
    vpiece[F.ravel()] = np.repeat(piece, 3)
    out = {}
    for p in pieces:
        idx = np.flatnonzero(vpiece == p)
        out[p] = idx[np.linspace(0, len(idx) - 1, min(len(idx), per_piece)).astype(int)]
    return out


def _isolated(V: np.ndarray, F: np.ndarray, piece: np.ndarray, kept: np.ndarray, small: np.ndarray,
              radius: float, per_piece: int = 200) -> np.ndarray:
    """(k,) bool: the pieces flagged in `small` (k,) that no chain of kept pieces (kept (k,) bool), each
    within radius of the next, joins to the largest kept piece. V (n, 3) vertices, F (m, 3) triangles,
    piece (m,) piece per triangle.

    A rigid part's surface is one body: a small piece far from all the rest was not seen with it (41083's
    noisy drawer kept a piece of 27 triangles 1.1 units from the drawer, 96 % of its CD-m; 12428's slider
    one 0.45 units off), while a surface seen in fragments (a wire rack, a door seen in pieces) has its
    pieces near each other. Two stray pieces side by side do not hold each other: they must reach the
    part (40147's noisy drawer, pieces of 98 and 23 triangles 0.75 units below it, 4 voxels apart). Each
    piece is taken as at most per_piece of its vertices (evenly picked)."""
    from scipy.spatial import cKDTree

    ids = np.flatnonzero(kept)
    out = np.zeros(len(kept), bool)
    if len(ids) < 2:
        return out
    pts = _piece_vertices(len(V), F, piece, ids, per_piece)
    frontier = {int(ids[np.argmax(np.bincount(piece)[ids])])}
    reached = set(frontier)
    while frontier:  # the pieces within radius of those reached last round, until none is
        tree = cKDTree(np.concatenate([V[pts[p]] for p in frontier]))
        frontier = {int(p) for p in ids if p not in reached
                    and np.isfinite(tree.query(V[pts[p]], distance_upper_bound=radius)[0]).any()}
        reached |= frontier
    out[small] = [p not in reached for p in np.flatnonzero(small)]
    return out


def connected_pieces(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pieces of a mesh whose triangles share edges: ((m,) piece index per triangle of (m, 3) vertex
    indices, (k,) triangles per piece). The partition of open3d's cluster_connected_triangles (a 330,000-
    triangle base: 1.15 s there, about 0.1 s here)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    m = len(triangles)
    if m == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    edges = np.sort(triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1).astype(np.int64)
    key = edges[:, 0] * (int(triangles.max()) + 1) + edges[:, 1]
    order = np.argsort(key, kind="stable")
    tri, k = order // 3, key[order]
    same = k[1:] == k[:-1]  # consecutive sorted edges that are one edge: join their triangles
    graph = coo_matrix((np.ones(int(same.sum()), dtype=np.int8), (tri[:-1][same], tri[1:][same])), shape=(m, m))
    _, piece = connected_components(graph, directed=False)
    return piece, np.bincount(piece)


def simplify(vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray, max_faces: int,
             max_off: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quadric edge-collapse decimation to about max_faces triangles (fast-simplification).

    vertices (n, 3), triangles (m, 3), colors (n, 3) uint8 (or (0, 3)) -> the same for the simplified mesh;
    each new vertex takes the colour of the nearest old one. Border edges stay where the budget allows:
    slide walls continue a drawer from its border (12085's CD-m 9.7 without, 8.6 with; README, Stage 9).
    open3d's simplify_quadric_decimation took 5.3 s on a cabinet's three parts (after vertex clustering the
    330,000-triangle base), this 1.0 s, as close to the unsimplified meshes or closer.

    max_off (metres): the library's default aggressiveness (7) is tried first, then 5 and 3, until at most
    1 % of the result's area (by triangle centroids) lies farther than max_off from every old vertex. On
    the noisy oven's base at 512 px (393,053 triangles, full of holes) 7 bridged its cavity with triangles
    0.33 units long: 25 % of the area 3 voxels off, its Chamfer distance to the true surface 2.27
    unsimplified and 4.51 simplified; at 5, 0 % off and 2.27. The built-in cabinet's meshes have none off
    at 7.
    """
    import fast_simplification
    from scipy.spatial import cKDTree

    V0, F0 = np.asarray(vertices, np.float64), np.asarray(triangles, np.int64)
    tree = None if max_off is None else cKDTree(V0)
    for agg in (7, 5, 3):
        V, F = fast_simplification.simplify(V0, F0, target_count=int(max_faces), preserve_border=True, agg=agg)
        if len(F) > max_faces:  # mostly border (thin strips): the border must give way too
            V, F = fast_simplification.simplify(V, F, target_count=int(max_faces), agg=agg)
        if tree is None or _off_area(V, F, tree, max_off) <= 0.01:
            break
    if len(colors):
        colors = colors[(cKDTree(V0) if tree is None else tree).query(V)[1]]
    return V, F.astype(np.int64), colors


def _off_area(V: np.ndarray, F: np.ndarray, tree, max_off: float) -> float:
    """Share of the area of the mesh V (n, 3), F (m, 3) whose triangles' centroids lie farther than
    max_off from every point of the cKDTree `tree`."""
    T = V[F]
    area = np.linalg.norm(np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0]), axis=1)
    off = tree.query(T.mean(1), distance_upper_bound=max_off)[0] > max_off
    return float(area[off].sum() / max(area.sum(), 1e-30))
