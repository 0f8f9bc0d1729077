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
A moving part keeps only pieces of at least `keep_fraction` of its largest: its small pieces were mostly
static surface labelled with it (patches of a cabinet's bottom panel that a door's turn about a vertical
axis maps onto itself). Measured on the 17 PartNet-Mobility captures: keeping the base's pieces took the
mean CD-s 4.00 -> 3.52, CD-w 3.72 -> 3.14, CD-m unchanged; keeping the moving parts' pieces too made CD-m
5.9 (40147's door 0.11 -> 39). Fusing all 64 views instead of 32 helped CD-m (2.94) but moved a drawer's
collision hull 2 mm into 45940's body (verify's sweep failed): not done.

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
    max_faces: int | None = 50000  # quadric-simplify larger meshes to this many faces (CoACD runs on them)


def fuse_part_meshes(capture: Capture, pixel_labels: dict[str, list[np.ndarray]],
                     T_start_from_end: dict[int, np.ndarray], voxel_size: float,
                     config: PartMeshConfig | None = None, progress: bool = False,
                     timings: dict[str, float] | None = None, images: dict | None = None) -> dict:
    """TSDF-fuse each labelled part over both states.

    pixel_labels : {"start": [(H, W) int per start frame], "end": [... per end frame]}, part index per
        pixel, -1 = none; a None entry skips that view; "end" may be absent.
    T_start_from_end : {part: (4, 4)} maps part k's end-state world coordinates into the start-state world
        (rigid, or a similarity whose scale multiplies depth); parts missing here use start views only.
    voxel_size : metres.
    images : optional {"start": ..., "end": ...} views already in memory (see masks.ViewReader).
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
        m = _clean(volumes[k].extract_triangle_mesh(), cfg, voxel_size, keep)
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


def _clean(mesh, cfg: PartMeshConfig, voxel_size: float, keep_fraction: float):
    """open3d TriangleMesh (from a TSDF of voxel_size metres) -> cleaned trimesh.Trimesh (vertex colours
    uint8; connected pieces under keep_fraction of the largest's triangles dropped), or None when empty."""
    import trimesh

    o3d = import_open3d()

    mesh.remove_degenerate_triangles()
    mesh.remove_duplicated_triangles()
    mesh.remove_duplicated_vertices()
    mesh.remove_unreferenced_vertices()
    if len(mesh.triangles) == 0:
        return None
    cluster, n_tri, _ = mesh.cluster_connected_triangles()
    cluster, n_tri = np.asarray(cluster), np.asarray(n_tri)
    keep = (n_tri >= keep_fraction * n_tri.max()) & (n_tri >= cfg.min_triangles)
    if not keep.any():
        return None
    mesh.remove_triangles_by_mask(~keep[cluster])
    mesh.remove_unreferenced_vertices()
    if cfg.max_faces is not None and len(mesh.triangles) > cfg.max_faces:
        if len(mesh.triangles) > 3 * cfg.max_faces:
            # merge vertices on a grid of 1.5 voxels first: quadric decimation of a 330k-triangle base
            # mesh (64 views at 512 px) alone took 3 s
            mesh = mesh.simplify_vertex_clustering(
                voxel_size=1.5 * voxel_size, contraction=o3d.geometry.SimplificationContraction.Quadric)
        mesh = mesh.simplify_quadric_decimation(target_number_of_triangles=int(cfg.max_faces))
        mesh.remove_degenerate_triangles()
        mesh.remove_unreferenced_vertices()
    colors = (np.clip(np.asarray(mesh.vertex_colors), 0, 1) * 255).round().astype(np.uint8)
    tm = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles),
                         vertex_colors=colors if len(colors) else None, process=True)
    tm.update_faces(tm.nondegenerate_faces())
    tm.remove_unreferenced_vertices()
    return tm if len(tm.faces) else None
