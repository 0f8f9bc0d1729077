"""The reconstruction pipeline: a capture folder in, a twin folder out (issue 3, DESIGN.md).

Stages: 1 Gaussians per state, 2-3 masks and view-consistent proposals, 4 cross-state association,
5 global alignment (base locked on the support), 6 moving-part discovery, 7 per-part motion (3D, then
the 2D-3D refinement), 8 joint models, 9 part meshes, 10 kinematic tree. Never reads CAPTURE/gt/.
"""

from __future__ import annotations

import importlib
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from . import gaussians as gs
from . import global_align, joint_fit, kinematic_tree, moving_parts, part_motion
from .capture_format import Capture, load_capture
from .errors import UserError
from .fsutil import atomic_output_dir
from .joints import Joint, transform_points
from .twin_format import Part, Twin, save_twin


@dataclass
class ReconstructConfig:
    capture: Path = field(default=None, metadata={"help": "capture folder (start/, end/)",
                                                  "positional": True})
    out: Path = field(default=None, metadata={"help": "twin folder to write", "short": "-o"})
    overwrite: bool = field(default=False, metadata={"help": "replace a non-empty output folder"})
    voxel: float = field(default=0.0, metadata={
        "help": "fusion voxel size in object units; 0 = automatic (pixel footprint / point budget)"})
    points_per_state: int = field(default=150_000, metadata={
        "help": "target number of Gaussians per state when --voxel is automatic"})
    gravity: bool = field(default=True, metadata={
        "help": "world z is up and the object stands on the ground: the base is the part carrying the "
                "support (use --no-gravity for captures in an arbitrary frame)"})
    refine: bool = field(default=True, metadata={
        "help": "2D-3D refinement of each part's motion against the other state's depth, mask and colour"})
    refine_iters: int = field(default=60, metadata={"help": "iterations of the 2D-3D refinement"})
    masks: str = field(default="geometric", metadata={"help": "2D mask generator for the proposals"})
    min_part_fraction: float = field(default=0.004, metadata={
        "help": "smallest moving part, as a fraction of the object's points"})
    max_parts: int = field(default=12, metadata={"help": "most moving parts to look for"})
    min_confidence: float = field(default=0.5, metadata={
        "help": "joints below this confidence are flagged in twin.json notes and the summary"})
    seed: int = field(default=0, metadata={"help": "random seed (subsampling, RANSAC)"})
    json: bool = field(default=False, metadata={"help": "print a machine-readable summary (JSON)"})
    progress: bool = field(default=True, metadata={"help": "show progress bars"})


@dataclass
class ReconstructResult:
    twin: Twin
    out: Path
    labels_start: np.ndarray
    labels_end: np.ndarray
    timings: dict[str, float]
    notes: list[str]

    def summary(self) -> dict[str, Any]:
        return {"out": str(self.out), "parts": [vars(p) for p in self.twin.parts],
                "joints": [j.to_dict() for j in self.twin.joints], "notes": self.notes,
                "global_motion": np.asarray(self.twin.global_motion).tolist(), "timings": self.timings}


class _Timer:
    def __init__(self) -> None:
        self.timings: dict[str, float] = {}

    def __call__(self, name: str):
        timer = self

        class _T:
            def __enter__(self):
                self.t = time.perf_counter()

            def __exit__(self, *exc):
                timer.timings[name] = round(timer.timings.get(name, 0.0) + time.perf_counter() - self.t, 3)

        return _T()


def _progress(cfg: ReconstructConfig, desc: str):
    if not cfg.progress:
        return None
    from tqdm import tqdm

    return lambda it: tqdm(it, desc=desc, leave=False)


def _optional(module: str):
    """A segmentation-side module if it is installed in this checkout, else None (reported in notes)."""
    try:
        return importlib.import_module(f"iaao_twin.{module}")
    except ModuleNotFoundError as e:
        if e.name != f"iaao_twin.{module}":
            raise
        return None


@dataclass
class StateData:
    samples: gs.PixelSamples
    images: gs.StateImages
    g: gs.Gaussians
    pixel_to_gauss: np.ndarray  # (n_samples,) Gaussian index of each pixel sample


def _stage_gaussians(cap: Capture, cfg: ReconstructConfig) -> tuple[dict[str, StateData], float]:
    raw = {}
    for name, st in cap.states.items():
        raw[name] = gs.backproject_state(st, progress=_progress(cfg, f"{name} views"))
    voxel = cfg.voxel if cfg.voxel > 0 else gs.auto_voxel(raw["start"][0], cfg.points_per_state)
    out = {}
    for name, (samples, images) in raw.items():
        g = gs.fuse(samples, voxel)
        inv, _ = gs.voxel_keys(samples.points.astype(np.float64), voxel)
        out[name] = StateData(samples, images, g, inv)
    return out, voxel


def reconstruct(cfg: ReconstructConfig) -> ReconstructResult:
    """Run every stage on cfg.capture and write the twin folder cfg.out atomically."""
    if cfg.capture is None or cfg.out is None:
        raise UserError("reconstruct needs a capture folder and -o TWIN; see iaao-twin reconstruct --help")
    timer = _Timer()
    notes: list[str] = []
    with timer("load"):
        cap = load_capture(Path(cfg.capture))
    with timer("gaussians"):
        data, voxel = _stage_gaussians(cap, cfg)
    S, E = data["start"].g, data["end"].g
    with timer("global_align"):
        al = global_align.align_states(S.points, S.normals, E.points, E.normals, voxel, gravity=cfg.gravity,
                                       seed=cfg.seed)
    G = al.T_start_from_end
    Q = transform_points(G, E.points)
    Qn = E.normals @ G[:3, :3].T
    tau, margin = 2.0 * voxel, 3.0 * voxel
    min_points = max(20, int(cfg.min_part_fraction * min(S.n, E.n)))
    with timer("moving_parts"):
        moved_s = moving_parts.moved_mask(S.points, Q, data["end"].images, np.linalg.inv(G), tau, margin)
        moved_e = moving_parts.moved_mask(Q, S.points, data["start"].images, np.eye(4), tau, margin)
        found = moving_parts.split_moving(S.points, S.normals, moved_s, Q, Qn, moved_e, voxel, min_points,
                                          cfg.max_parts, cfg.seed)
    with timer("part_motion"):
        motions = [np.eye(4)]
        for p in found:
            motions.append(part_motion.refine_motion(S.points[p.idx_start], S.normals[p.idx_start], Q, Qn,
                                                     p.T, voxel))
        seeds_s = {k + 1: p.idx_start for k, p in enumerate(found)}
        seeds_e = {k + 1: p.idx_end for k, p in enumerate(found)}
        lab_s, lab_e = moving_parts.assign_labels(S.points, Q, motions, seeds_s, seeds_e, tau)
        # the base's alignment again, on the base alone (the first pass saw the moving parts too)
        base_e = lab_e == 0
        G = global_align.icp(E.points[base_e], E.normals[base_e], S.points[lab_s == 0], S.normals[lab_s == 0],
                             G, max_dist=1.5 * voxel, iters=30)
        Q = transform_points(G, E.points)
        Qn = E.normals @ G[:3, :3].T
        for k in range(1, len(motions)):
            sel = lab_s == k
            motions[k] = part_motion.refine_motion(S.points[sel], S.normals[sel], Q, Qn, motions[k], voxel)
    with timer("kinematic_tree"):
        tree_parents = kinematic_tree.build_tree(S.points, lab_s, motions, voxel)
    with timer("joint_fit"):
        joints, part_names = _fit_joints(S.points, S.normals, lab_s, Q, lab_e, motions, tree_parents, voxel,
                                         cfg, notes)
    twin = Twin(parts=[], joints=joints, global_motion=G, timings=timer.timings, notes=notes)
    with atomic_output_dir(Path(cfg.out), cfg.overwrite) as tmp:
        with timer("part_mesh"):
            parts = _write_meshes(tmp, cap, data, lab_s, lab_e, motions, G, voxel, part_names, notes)
        twin.parts = parts
        with timer("write"):
            gs.save_ply(tmp / "gaussians_start.ply", S)
            gs.save_ply(tmp / "gaussians_end.ply", E)
            np.save(tmp / "labels_start.npy", lab_s.astype(np.int32))
            np.save(tmp / "labels_end.npy", lab_e.astype(np.int32))
            _write_summary_png(tmp / "summary.png", S.points, lab_s, Q, lab_e, joints, G, part_names, notes)
        twin.timings = dict(timer.timings)
        twin.extra = {"voxel": voxel, "alignment": {"inlier_fraction": al.inlier_fraction,
                                                    "support_fraction": al.support_fraction},
                      "tree": tree_parents}
        save_twin(twin, tmp)
    return ReconstructResult(twin, Path(cfg.out), lab_s, lab_e, timer.timings, notes)


def part_label(model: joint_fit.JointModel, points: np.ndarray) -> str:
    """A plain-words guess of what a part is from its joint (the category is unknown)."""
    vertical = abs(model.direction[2]) > 0.9
    if model.type == "prismatic":
        return "drawer" if abs(model.direction[2]) < 0.5 else "slider"
    if vertical:
        return "door"
    zmid = np.median(points[:, 2])
    return "lid" if model.origin[2] <= zmid else "door"


def _fit_joints(P, Pn, lab_s, Q, lab_e, motions, parents, voxel, cfg, notes):
    """Joint per moving part, relative to its parent; parts that did not move are folded into notes."""
    names = ["base"] + [f"part_{k}" for k in range(1, len(motions))]
    tree_q = cKDTree(Q)
    joints: list[Joint] = []
    for k in range(1, len(motions)):
        pts = P[lab_s == k]
        rel = np.linalg.inv(motions[parents[k]]) @ motions[k]
        model = joint_fit.fit_joint(rel, pts)
        if model is None:
            notes.append(f"{names[k]} did not move measurably; kept as a rigid piece of its parent")
            continue
        d, _ = tree_q.query(transform_points(motions[k], pts), distance_upper_bound=2 * voxel)
        ok = np.isfinite(d)
        rmse = float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else float("inf")
        conf = joint_fit.confidence(model, rmse, float(ok.mean()), voxel)
        label = part_label(model, pts)
        j = joint_fit.to_joint(model, f"joint_{k}", names[parents[k]], names[k], label=label,
                               residual=model.residual, confidence=conf,
                               extra={"fit_rmse": rmse, "inlier_fraction": float(ok.mean()),
                                      "n_points": int(len(pts))})
        if conf < cfg.min_confidence:
            j.extra["low_confidence"] = True
            notes.append(f"low confidence ({conf:.2f}) for {j.name} ({j.type}, {names[k]}): check it")
        joints.append(j)
    if not joints:
        notes.append("no articulated part found: the object is one rigid body in both states")
    return joints, names
