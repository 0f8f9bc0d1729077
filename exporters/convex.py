"""Convex decomposition of part meshes with CoACD: preprocessing, a hull cache, parallel over parts.

CoACD is slow and unstable on open, overlapping or noisy meshes (ENVIRONMENT.md: 38-50 s for one
non-watertight cabinet body). So each mesh is first made watertight by a voxel remesh (surface samples
marked in a grid, holes filled, marching cubes) and simplified by quadric decimation; CoACD then runs
with its own preprocessing off. Results are cached by a hash of the input mesh and the settings under
$IAAO_TWIN_CACHE/coacd (default ~/.cache/iaao-twin/coacd), so a second export is fast.
"""

from __future__ import annotations

import hashlib
import multiprocessing
import os
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import trimesh

from .settings import ConvexSettings

CACHE_VERSION = "6"
MAX_PIECES = 64  # more connected pieces than this: treated as a surface soup (voxel remesh)




def cache_dir() -> Path:
    return Path(os.environ.get("IAAO_TWIN_CACHE", Path.home() / ".cache" / "iaao-twin")) / "coacd"


def mesh_key(mesh: trimesh.Trimesh, settings: ConvexSettings) -> str:
    """Hash of the mesh geometry (float64 vertices, int64 faces) and the settings."""
    h = hashlib.sha256()
    h.update(CACHE_VERSION.encode())
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    h.update(repr(sorted(asdict(settings).items())).encode())
    return h.hexdigest()[:32]


def watertight_remesh(mesh: trimesh.Trimesh, resolution: int, seed: int = 0) -> trimesh.Trimesh:
    """A closed surface around `mesh` (vertices (n, 3) in the mesh frame), at most ~1 voxel larger.

    Surface samples are marked in a voxel grid with `resolution` cells along the longest side; enclosed
    cavities are filled; marching cubes extracts the boundary. Thin walls stay at least one voxel thick.
    """
    from scipy import ndimage
    from skimage import measure

    lo, hi = mesh.bounds
    pitch = float((hi - lo).max()) / resolution
    n_samples = int(np.clip(mesh.area / pitch**2 * 8, 20000, 400000))
    pts, _ = trimesh.sample.sample_surface(mesh, n_samples, seed=seed)
    pts = np.vstack([pts, mesh.vertices])
    pad = 2
    idx = np.floor((pts - lo) / pitch).astype(np.int64) + pad
    grid = np.zeros(idx.max(axis=0) + pad + 1, dtype=bool)
    grid[tuple(idx.T)] = True
    grid = ndimage.binary_fill_holes(grid)
    verts, faces, _, _ = measure.marching_cubes(grid.astype(np.float32), 0.5)
    verts = (verts - pad + 0.5) * pitch + lo
    return trimesh.Trimesh(verts, faces[:, ::-1], process=True)


def simplify(mesh: trimesh.Trimesh, target_faces: int) -> trimesh.Trimesh:
    """Quadric decimation to about `target_faces` faces (open3d); unchanged when already small."""
    if len(mesh.faces) <= target_faces:
        return mesh
    import open3d as o3d

    om = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices),
                                   o3d.utility.Vector3iVector(mesh.faces))
    om = om.simplify_quadric_decimation(int(target_faces))
    return trimesh.Trimesh(np.asarray(om.vertices), np.asarray(om.triangles), process=True)


def closed_pieces(mesh: trimesh.Trimesh) -> list[trimesh.Trimesh] | None:
    """The connected pieces when each one bounds a volume, else None.

    Tries pieces after merging coincident vertices (files that store each face's own vertices), then
    pieces on the file's own vertex indices (merging can glue touching boxes into a non-manifold piece).
    """
    merged = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)
    for source in (merged, trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)):
        labels = trimesh.graph.connected_component_labels(source.face_adjacency, node_count=len(source.faces))
        if labels.max(initial=0) + 1 > MAX_PIECES:  # a triangle soup, not an assembly: skip the slow split
            continue
        pieces = [trimesh.Trimesh(p.vertices, p.faces, process=True) for p in source.split(only_watertight=False)]
        if pieces and all(p.is_watertight and p.is_volume for p in pieces):
            return pieces
    return None


def union_of_volumes(mesh: trimesh.Trimesh) -> trimesh.Trimesh | None:
    """Exact boolean union (manifold3d) when every connected piece bounds a volume, else None.

    Overlapping closed pieces (an assembly of boxes) are not a valid CoACD input: it can crash on them.
    """
    pieces = closed_pieces(mesh)
    if pieces is None or len(pieces) < 2:
        return None
    try:
        out = trimesh.boolean.union(pieces, engine="manifold")
    except Exception:  # manifold refuses odd input: the voxel remesh handles it
        return None
    return out if out.is_watertight and out.is_volume else None


def main_pieces(mesh: trimesh.Trimesh, fraction: float) -> trimesh.Trimesh:
    """`mesh` without its connected pieces of fewer than `fraction` of the largest piece's faces."""
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))
    counts = np.bincount(labels)
    keep = counts[labels] >= fraction * counts.max()
    if keep.all():
        return mesh
    out = mesh.copy()
    out.update_faces(keep)
    out.remove_unreferenced_vertices()
    return out


def preprocess(mesh: trimesh.Trimesh, settings: ConvexSettings) -> trimesh.Trimesh:
    """One closed, small surface: kept as is when it already is one; an exact union of closed pieces;
    otherwise a voxel remesh of its main pieces (min_piece_fraction). Then simplified."""
    merged = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)
    if merged.is_watertight and merged.is_volume and merged.body_count == 1:
        mesh = merged
    else:
        mesh = union_of_volumes(mesh) or watertight_remesh(main_pieces(merged, settings.min_piece_fraction),
                                                           settings.voxel_resolution, settings.seed)
    return simplify(mesh, settings.target_faces)


def _decompose_uncached(vertices: np.ndarray, faces: np.ndarray, settings: ConvexSettings
                        ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Run preprocessing and CoACD on one mesh; returns [(hull vertices (k, 3), hull faces (m, 3))]."""
    import coacd

    coacd.set_log_level("error")
    raw = trimesh.Trimesh(vertices, faces, process=False)
    hulls = convex_pieces(raw, settings.max_hulls)
    if hulls is None:
        mesh = preprocess(raw, settings)
        # CoACD's own merge step (max_convex_hull) took ~9 s for one body here; merge_hulls does it in <1 s
        parts = coacd.run_coacd(
            coacd.Mesh(mesh.vertices, mesh.faces), threshold=settings.threshold, max_convex_hull=-1,
            preprocess_mode="off", resolution=settings.sample_resolution, mcts_nodes=settings.mcts_nodes,
            mcts_iterations=settings.mcts_iterations, mcts_max_depth=settings.mcts_max_depth, merge=False,
            max_ch_vertex=settings.max_hull_vertices, seed=settings.seed)
        hulls = [np.asarray(v) for v, _ in parts if len(v) >= 4]
        if not hulls:  # CoACD returned nothing: the convex hull is the honest fallback
            hulls = [np.asarray(mesh.vertices)]
        hulls = merge_hulls(hulls, settings.max_hulls)
    out = []
    for pts in hulls:
        hull = trimesh.convex.convex_hull(pts)  # consistent outward faces
        out.append((np.asarray(hull.vertices), np.asarray(hull.faces)))
    return out


def convex_pieces(mesh: trimesh.Trimesh, max_hulls: int) -> list[np.ndarray] | None:
    """The pieces' vertices when the mesh is already a few closed convex pieces (an assembly of boxes),
    else None. Each returned piece is its own exact hull, so CoACD is not needed."""
    pieces = closed_pieces(mesh)
    if pieces is None or (max_hulls != -1 and len(pieces) > max_hulls):
        return None
    if any(p.volume < 0.999 * p.convex_hull.volume for p in pieces):
        return None
    return [np.asarray(p.vertices) for p in pieces]


def _hull_volume(points: np.ndarray) -> float:
    from scipy.spatial import ConvexHull, QhullError

    try:
        return float(ConvexHull(points).volume)
    except (QhullError, ValueError):
        return 0.0


def merge_hulls(hulls: list[np.ndarray], max_hulls: int) -> list[np.ndarray]:
    """Greedily merge the pair of hulls whose joint hull adds the least volume until at most max_hulls.

    hulls : list of (k_i, 3) vertex arrays of convex pieces. Returns the merged vertex arrays.
    """
    hulls = [np.asarray(h, dtype=float) for h in hulls]
    if max_hulls == -1 or len(hulls) <= max_hulls:
        return hulls
    vol = [_hull_volume(h) for h in hulls]
    cost: dict[tuple[int, int], float] = {}
    alive = set(range(len(hulls)))

    def pair_cost(i: int, j: int) -> float:
        return _hull_volume(np.vstack([hulls[i], hulls[j]])) - vol[i] - vol[j]

    for i in alive:
        for j in alive:
            if i < j:
                cost[(i, j)] = pair_cost(i, j)
    while len(alive) > max_hulls:
        i, j = min(cost, key=cost.get)
        merged = trimesh.convex.convex_hull(np.vstack([hulls[i], hulls[j]])).vertices
        hulls.append(np.asarray(merged))
        vol.append(_hull_volume(hulls[-1]))
        alive -= {i, j}
        cost = {k: v for k, v in cost.items() if i not in k and j not in k}
        new = len(hulls) - 1
        for k in alive:
            cost[(k, new)] = pair_cost(k, new)
        alive.add(new)
    return [hulls[k] for k in sorted(alive)]


def _load_cached(path: Path) -> list[trimesh.Trimesh] | None:
    if not path.is_file():
        return None
    try:
        with np.load(path) as z:
            n = int(z["n"])
            return [trimesh.Trimesh(z[f"v{i}"], z[f"f{i}"], process=False) for i in range(n)]
    except Exception:  # a corrupt cache entry is recomputed, never trusted
        return None


def _store_cached(path: Path, hulls: list[tuple[np.ndarray, np.ndarray]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {"n": np.array(len(hulls))}
    for i, (v, f) in enumerate(hulls):
        arrays[f"v{i}"], arrays[f"f{i}"] = v, f
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".npz", dir=path.parent)
    os.close(fd)
    np.savez(tmp, **arrays)
    os.replace(tmp, path)  # atomic: parallel exports never read a half-written entry


@dataclass
class DecompositionStats:
    n_meshes: int = 0
    n_cached: int = 0
    n_hulls: int = 0
    n_fallback: int = 0  # meshes whose CoACD worker crashed twice: convex hull instead (warned)


def _decompose_in_pool(meshes: list[trimesh.Trimesh], todo: list[int], settings: ConvexSettings, jobs: int,
                       bar) -> dict[int, list[tuple[np.ndarray, np.ndarray]]]:
    """Decompose meshes[i] for i in todo in forked workers; the ones whose worker died are left out."""
    ctx = multiprocessing.get_context("fork")
    computed = {}
    with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
        futures = {i: pool.submit(_decompose_uncached, np.asarray(meshes[i].vertices),
                                  np.asarray(meshes[i].faces), settings) for i in todo}
        for i, fut in futures.items():
            try:
                computed[i] = fut.result()
            except BrokenProcessPool:
                continue
            bar.update(1)
    return computed


def decompose_meshes(meshes: list[trimesh.Trimesh], settings: ConvexSettings, jobs: int | None = None,
                     progress: bool = True) -> tuple[list[list[trimesh.Trimesh]], DecompositionStats]:
    """Convex hulls of each mesh (same frame as the mesh), from the cache or CoACD in parallel processes.

    jobs: worker processes (None or 0: one per core); 1 runs in this process.
    Returns (hulls per mesh, statistics).
    """
    from tqdm import tqdm

    keys = [mesh_key(m, settings) for m in meshes]
    results: list[list[trimesh.Trimesh] | None] = [_load_cached(cache_dir() / f"{k}.npz") for k in keys]
    todo = [i for i, r in enumerate(results) if r is None]
    stats = DecompositionStats(n_meshes=len(meshes), n_cached=len(meshes) - len(todo))
    if todo:
        in_process = jobs == 1  # only on request: CoACD/open3d would start OpenMP threads in this process,
        # and a later fork of a process with live OpenMP threads can hang
        jobs = max(1, min(jobs or os.cpu_count() or 1, len(todo)))
        bar = tqdm(total=len(todo), desc="convex decomposition", unit="part", disable=not progress)
        if in_process:
            computed = {}
            for i in todo:
                computed[i] = _decompose_uncached(meshes[i].vertices, meshes[i].faces, settings)
                bar.update(1)
        else:
            # fork after importing the heavy modules once here: spawned workers spent 7-10 s each
            # re-importing open3d and scipy on this 2-core machine
            import coacd  # noqa: F401
            import open3d  # noqa: F401
            import scipy.ndimage  # noqa: F401
            import skimage.measure  # noqa: F401

            computed = _decompose_in_pool(meshes, todo, settings, jobs, bar)
            # a worker that died (CoACD crashes on some inputs, or memory ran out while other jobs ran)
            # breaks the whole pool: retry the rest one mesh per fresh worker, so one bad mesh is isolated
            for i in [i for i in todo if i not in computed]:
                computed.update(_decompose_in_pool(meshes, [i], settings, 1, bar))
                if i not in computed:
                    print(f"warning: CoACD crashed on mesh {i} twice; its collision shape is its convex hull",
                          file=sys.stderr)
                    hull = trimesh.convex.convex_hull(np.asarray(meshes[i].vertices))
                    computed[i] = [(np.asarray(hull.vertices), np.asarray(hull.faces))]
                    stats.n_fallback += 1
                    bar.update(1)
        bar.close()
        for i, hulls in computed.items():
            _store_cached(cache_dir() / f"{keys[i]}.npz", hulls)
            results[i] = [trimesh.Trimesh(v, f, process=False) for v, f in hulls]
    out = [r for r in results if r is not None]
    stats.n_hulls = sum(len(r) for r in out)
    return out, stats
