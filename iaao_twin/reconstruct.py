"""The reconstruction pipeline: a capture folder in, a twin folder out (issue 3, DESIGN.md).

Stages run here: 1 Gaussians per state, 5 global alignment (base locked on the support), 6 moving-part
discovery (free-space change detection + sequential rigid fitting; once per alignment when a symmetric
body leaves several, keeping the simplest explanation), 7 per-part motion (3D), 8 joint
models, part labels of every point of both states (part_labels), 9 part meshes (part_mesh's TSDF over both
states), 10 kinematic tree. Not yet wired in: stages 2-4
(mask proposals, association); the 2D-3D refinement of stage 7 is optional (--refine-2d3d). Part motions
come from SIFT correspondences (sequential RANSAC) and articulation sweeps, refined with ICP. Never reads
CAPTURE/gt/.
"""

from __future__ import annotations

import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from . import gaussians as gs
from . import (axis_snap, global_align, ground_cap, hinge_flip, hinge_search, hinge_valley, joint_fit,
               kinematic_tree, moving_parts, neighbours, part_labels, part_mesh, part_motion, proposal_vote,
               slide_cavity, slide_walls, small_parts, summary_plot, view_check)
from .capture_format import Capture, load_capture
from .errors import UserError
from .fsutil import atomic_output_dir, check_output_dir
from .joints import Joint, rotation_angle_deg, transform_points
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
                "support (a capture whose cameras stand below the object is refused, naming the turn that "
                "makes its up z; --no-gravity for an object not on the ground)"})
    min_part_fraction: float = field(default=0.004, metadata={
        "help": "smallest moving part, as a fraction of the object's points"})
    max_parts: int = field(default=12, metadata={"help": "most moving parts to look for"})
    small_parts: bool = field(default=True, metadata={
        "help": "with gravity, after the labels, look among the base's points for small parts that turn and move "
                "their points by about a voxel (a chair's casters; see small_parts.py)"})
    changed_share: float = field(default=0.02, metadata={
        "help": "when no part is found, a note says so if this share of the points changed all the same"})
    min_confidence: float = field(default=0.5, metadata={
        "help": "joints below this confidence are flagged in twin.json notes and the summary"})
    features: bool = field(default=True, metadata={
        "help": "part motions from SIFT correspondences across the states (use --no-features for "
                "untextured objects to go straight to the shape-prior search)"})
    proposals: bool = field(default=True, metadata={
        "help": "view-consistent mask proposals (stages 2-4) decide the points that the base's motion and a "
                "part's both explain (a part sliding along itself); see proposal_vote.py"})
    refine_2d3d: bool = field(default=False, metadata={
        "help": "refine each part's motion against the other state's depth/mask/colour images (torch); "
                "off by default: measured to loosen ICP's fit on clean SAPIEN captures"})
    axis_snap: bool = field(default=True, metadata={
        "help": "with gravity, joint axes within 10 deg of vertical or horizontal are refitted along it "
                "when that keeps 0.99 of the points the free fit matches (--no-axis-snap keeps the free fits)"})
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


# every timed stage, in order, for the progress bar (it had 12 of the 15 and ran past its end)
STAGES = ("load", "gaussians", "global_align", "moving_parts", "part_motion", "proposals", "part_labels",
          "refine_motion", "small_parts", "hinge_flip", "kinematic_tree", "axis_snap", "hinge_search", "joint_fit",
          "part_mesh", "write")


class _Timer:
    """Per-stage wall times, and one progress bar over the stages."""

    def __init__(self, progress: bool) -> None:
        self.timings: dict[str, float] = {}
        self.bar = None
        if progress:
            from tqdm import tqdm

            self.bar = tqdm(total=len(STAGES), desc="reconstruct", unit="stage", file=sys.stderr)

    def __call__(self, name: str):
        timer = self

        class _T:
            def __enter__(self):
                if timer.bar is not None:
                    timer.bar.set_postfix_str(name)
                self.t = time.perf_counter()

            def __exit__(self, *exc):
                timer.timings[name] = round(timer.timings.get(name, 0.0) + time.perf_counter() - self.t, 3)
                if timer.bar is not None and exc[0] is None:
                    timer.bar.update(1)

        return _T()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _progress(cfg: ReconstructConfig, desc: str):
    if not cfg.progress:
        return None
    from tqdm import tqdm

    return lambda it: tqdm(it, desc=desc, leave=False)


@dataclass
class StateData:
    samples: gs.PixelSamples
    images: gs.StateImages
    g: gs.Gaussians
    pixel_to_gauss: np.ndarray  # (n_samples,) Gaussian index of each pixel sample


def _stage_gaussians(cap: Capture, cfg: ReconstructConfig, notes: list[str]) -> tuple[dict[str, StateData], float]:
    raw = {}
    for name, st in cap.states.items():
        raw[name] = gs.backproject_state(st, progress=_progress(cfg, f"{name} views"))
        im = raw[name][1]
        # before anything builds on them: cameras or depth in the wrong convention stop here, named
        note = view_check.check_views(im.depth_m, im.mask, im.K_cv, im.T_world_cam_gl, name)[1]
        notes += [note] if note else []
    voxel = cfg.voxel if cfg.voxel > 0 else gs.auto_voxel(raw["start"][0], cfg.points_per_state)
    # the two states fuse in two threads: sorting and bincount release the GIL (7138's two: 9.0 -> 4.6 s)
    with ThreadPoolExecutor(max_workers=2) as pool:
        fused = dict(zip(raw, pool.map(lambda r: gs.fuse(r[0], voxel), raw.values())))
    return {name: StateData(samples, images, *fused[name]) for name, (samples, images) in raw.items()}, voxel


def _check_options(cfg: ReconstructConfig) -> None:
    """UserError for an option out of its range (before any work)."""
    checks = [
        ("--voxel", cfg.voxel, np.isfinite(cfg.voxel) and cfg.voxel >= 0, "0 (automatic) or a positive size"),
        ("--points-per-state", cfg.points_per_state, cfg.points_per_state >= 1000, "at least 1000"),
        ("--min-part-fraction", cfg.min_part_fraction, 0 < cfg.min_part_fraction < 0.5, "between 0 and 0.5"),
        ("--max-parts", cfg.max_parts, cfg.max_parts >= 0, "0 or more"),
        ("--min-confidence", cfg.min_confidence, 0 <= cfg.min_confidence <= 1, "between 0 and 1"),
        ("--changed-share", cfg.changed_share, 0 <= cfg.changed_share <= 1, "between 0 and 1"),
        ("--seed", cfg.seed, cfg.seed >= 0, "0 or more"),
    ]
    for name, value, ok, wanted in checks:
        if not ok:
            raise UserError(f"{name} {value}: choose {wanted}; see iaao-twin reconstruct --help")


def reconstruct(cfg: ReconstructConfig) -> ReconstructResult:
    """Run every stage on cfg.capture and write the twin folder cfg.out atomically."""
    if cfg.capture is None or cfg.out is None:
        raise UserError("reconstruct needs a capture folder and -o TWIN; see iaao-twin reconstruct --help")
    _check_options(cfg)
    check_output_dir(Path(cfg.out), cfg.overwrite)  # fail before the work, not after
    _quiet_open3d()
    timer = _Timer(cfg.progress)
    try:
        return _run(cfg, timer)
    finally:
        timer.close()


def _align(S, E, voxel: float, cfg: ReconstructConfig, notes: list[str],
           min_inliers: float = 0.1) -> tuple[global_align.AlignResult, ReconstructConfig]:
    """The global alignment of the end state's Gaussians E onto the start's S, and the config to go on
    with. With gravity, an alignment that puts fewer than min_inliers of the end points on the start
    surface means the ground prior does not hold (over the 103 twins of the thirty-second session's benches
    the least was 0.316): the states are aligned again without it, and when that explains more the whole
    reconstruction goes on without gravity, with a note (103100 at capture seed 2: its stapler body turned
    through the ground in the end state, 0.008 explained, 8 extra joints)."""
    al = global_align.align_states(S.points, S.normals, E.points, E.normals, voxel, gravity=cfg.gravity,
                                   seed=cfg.seed)
    if not cfg.gravity or al.inlier_fraction >= min_inliers:
        return al, cfg
    free = global_align.align_states(S.points, S.normals, E.points, E.normals, voxel, gravity=False,
                                     seed=cfg.seed)
    if free.inlier_fraction <= al.inlier_fraction:
        return al, cfg
    notes.append(f"gravity: the states stand on the ground differently (aligned on it, {al.inlier_fraction:.3f} of "
                 f"the end points land on the start's surface; without it {free.inlier_fraction:.3f}): reconstructed "
                 "without gravity (as --no-gravity; the base's bottom is left open and axes are not snapped)")
    return free, replace(cfg, gravity=False)


def _quiet_open3d() -> None:
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)


def _run(cfg: ReconstructConfig, timer: _Timer) -> ReconstructResult:
    notes: list[str] = []
    with timer("load"):
        # the images are read and checked once, by the gaussians stage (validate_images read them all too)
        cap = load_capture(Path(cfg.capture), check_images=False)
    with timer("gaussians"):
        data, voxel = _stage_gaussians(cap, cfg, notes)
    for name, d in data.items():
        noise = d.images.noise_px
        smoothed = noise >= gs.DepthFilterConfig().min_noise_footprints
        if smoothed.any():
            notes.append(f"{name}: depth noise {np.nanmedian(noise):.2f} pixel footprints (median over views); "
                         f"{int(smoothed.sum())} of {len(noise)} views smoothed before fusion")
    S, E = data["start"].g, data["end"].g
    if cfg.gravity:
        for name, d in data.items():
            view_check.check_up(d.g.points, d.images.T_world_cam_gl, name)
    with timer("global_align"):
        al, cfg = _align(S, E, voxel, cfg, notes)
    tau, margin = 2.0 * voxel, 3.0 * voxel
    min_points = max(20, int(cfg.min_part_fraction * min(S.n, E.n)))
    with timer("moving_parts"):
        ex, n_tried = _explain_states(data, al, voxel, min_points, cfg)
        G, found, Q, Qn = ex.G, ex.parts, ex.Q, ex.Qn
        if al.alternatives:
            notes.append(f"global alignment: {1 + len(al.alternatives)} turns explain the base about as well "
                         f"(a symmetric body), {n_tried} worked out; kept the one whose moving parts explain "
                         f"the data with the least motion, {rotation_angle_deg(G):.1f} deg")
        if ex.hidden:
            notes.append("moving parts sought among the points hidden in the other state too (a part moving "
                         "within its own footprint, e.g. a rocker or a pressed button)")
    with timer("part_motion"):
        tree_found = cKDTree(Q) if found else None
        first_notes: list[str] = []
        motions, rescanned = _found_motions(found, S, Q, Qn, tree_found, voxel, first_notes)
        (moved_s, moved_e, pool_s, pool_e), hyps = ex.search
        regained = _regained(found, motions, rescanned, S.points, S.normals, pool_s, Q, Qn, pool_e, tau,
                             min_points)
        again = None
        if regained:
            # the parts sought again with the scanned turns offered first: under a pivot slid along the weak
            # line a part's far end was left over and found as pieces of other motions (103100 with depth
            # noise: the lid's pivot 0.36 units off, its and the arm's ends 5 extra parts). Kept when fewer
            # parts explain as much (within 1 % of the moved points): searching again where no piece had
            # been split off gave asym_desk's noisy door some of its drawer's points (CD-m 0.44 -> 1.40)
            again = _explain(data, G, Q, Qn, moved_s, moved_e, pool_s, pool_e, ex.hidden, voxel, min_points,
                             cfg, hyps=[motions[k] for k in regained] + list(hyps))
            if len(again.parts) >= len(found) or again.unexplained > ex.unexplained + 0.01:
                first_notes.append(f"moving parts sought again with the turns of {len(regained)} part(s) whose "
                                   f"pivot this scan moved offered first: {len(again.parts)} part(s), not fewer "
                                   f"than {len(found)} or explaining less; the first search kept")
                again = None
        if again is None:
            notes += first_notes
        else:
            notes.append(f"moving parts sought again with the turns of {len(regained)} part(s) whose pivot a scan "
                         f"moved offered first ({'; '.join(first_notes)}): {len(again.parts)} part(s) explain "
                         f"what {len(found)} did")
            ex, found = again, again.parts
            motions, rescanned = _found_motions(found, S, Q, Qn, tree_found, voxel, notes)
        _join_turned_alike(found, motions, rescanned, S, tree_found, Qn, voxel, notes)
    props = None
    with timer("proposals"):
        if cfg.proposals and found:  # with no moving part, no point is explained by several motions
            props = proposal_vote.state_proposals((cap.start, cap.end), (data["start"], data["end"]),
                                                  proposal_vote.ProposalVoteConfig(), seed=cfg.seed)
    with timer("part_labels"):
        # 2 voxels: 3 let the labels cross the 1.4 cm gap between the cabinet's door and drawer (measured:
        # cabinet CD-m 8.0 -> 3.0, 1.5 voxels cut surfaces apart and gave 10)
        graphs = tuple(part_labels.surface_graph(d.samples, d.pixel_to_gauss, d.g.points, d.images.depth_m.shape,
                                                 2.0 * voxel) for d in (data["start"], data["end"]))
        lab_s, lab_e = part_labels.assign_labels(
            S.points, S.normals, Q, Qn, motions, tau, graphs=graphs,
            visibility=(data["start"].images, data["end"].images, np.linalg.inv(G), margin),
            colors=(S.colors, E.colors), proposals=props)
        if props is not None:
            notes.append(f"proposals: {props.n_decided[0]} start and {props.n_decided[1]} end points that several "
                         "motions explain took their proposal's label (see proposal_vote)")
        for k, p in enumerate(found, start=1):
            # a part is known by the inliers it was found with: if the labels gave it no point of a state
            # (its points explained by other motions too, seen on 179's small part), those inliers stand in
            if not (lab_s == k).any():
                lab_s[p.idx_start] = k
            if not (lab_e == k).any():
                lab_e[p.idx_end] = k
    with timer("refine_motion"):
        # the base's alignment again, on the base alone (the first pass saw the moving parts too)
        base_s, base_e = lab_s == 0, lab_e == 0
        if min(base_s.sum(), base_e.sum()) >= min_points:
            G = global_align.icp(E.points[base_e], E.normals[base_e], S.points[base_s], S.normals[base_s], G,
                                 max_dist=1.5 * voxel, iters=30)
        else:  # 103100 at capture seed 2: every start point went to a part (the whole body among them)
            notes.append(f"base: {int(base_s.sum())} start and {int(base_e.sum())} end points after the "
                         "labels, fewer than a part's: its alignment is not refined and may be wrong")
        Q = transform_points(G, E.points)
        Qn = E.normals @ G[:3, :3].T
        tree_q = cKDTree(Q)  # the end surface in the start world, for this stage and those after it
        for k in range(1, len(motions)):
            # the part's labelled points and the inliers it was found with: the labels alone left hinge-side
            # points of a door on the base at 160 px and the door axis went 0.27 -> 0.59 degrees off
            sel = lab_s == k
            sel[found[k - 1].idx_start] = True
            motions[k] = part_motion.refine_motion(S.points[sel], S.normals[sel], Q, Qn, motions[k], voxel)
            if _scan_pivot(motions, k, S.points[sel], S.normals[sel], Q, Qn, tree_q, voxel, notes,
                           hinge_valley.HingeValleyConfig(), "its pivot") and k not in rescanned:
                rescanned.append(k)
            if cfg.refine_2d3d and sel.any() and (lab_e == k).any():
                from . import refine_2d3d

                r = refine_2d3d.refine_motion_2d3d(motions[k], S.points[sel], S.colors[sel], Q[lab_e == k],
                                                   E.colors[lab_e == k], data["start"].images,
                                                   data["end"].images, G, voxel, seed=cfg.seed)
                motions[k] = r.T
                notes.append(f"part_{k}: 2D-3D refinement loss {r.loss_before:.4f} -> {r.loss_after:.4f} "
                             f"({'kept' if r.accepted else 'rejected'})")
        _rejoin_pieces(rescanned, motions, found, lab_s, lab_e, S, tree_q, Q, Qn, voxel, notes)
    with timer("small_parts"):
        # only with gravity: the stage's tests were set on captures standing on the ground, and without it
        # it took 667 base points of 103100 at capture seed 2 (its base's rim, by a 179.5-degree turn)
        if cfg.small_parts and cfg.gravity:
            small = small_parts.find_small_parts(S.points, S.normals, lab_s == 0, Q, Qn, lab_e == 0,
                                                 data["start"].images, data["end"].images, G, voxel, motions,
                                                 gravity=cfg.gravity, tree_q=tree_q)
            for sp in small:
                found.append(sp.as_moving_part())
                motions.append(sp.T)
                lab_s[sp.idx_start] = len(motions) - 1
                lab_e[sp.idx_end] = len(motions) - 1
                notes.append(f"part_{len(motions) - 1}: a small part ({len(sp.idx_start)} start points) found "
                             f"among the base's points, turning {rotation_angle_deg(sp.T):.1f} deg; it puts "
                             f"{sp.share:.2f} of its neighbourhood on the other state's surface, staying put "
                             f"{sp.share_still:.2f} (see small_parts)")
    with timer("hinge_flip"):
        flipped = False
        for k in range(1, len(motions)):
            sel = lab_s == k
            sel[found[k - 1].idx_start] = True
            # the rest of the object as both states saw it: a closed door hides the body's edge at its hinge
            rest = np.concatenate([S.points[~sel], Q[lab_e == 0]])
            flip = hinge_flip.hinge_flip(motions[k], S.points[sel], S.normals[sel], Q, Qn, Q[lab_e == k], rest,
                                         data["start"].images, data["end"].images, np.linalg.inv(G), voxel)
            if flip is not None:
                motions[k] = flip.T
                flipped = True
                notes.append(f"part_{k}: its turn's axis ran {flip.axis_rest:.3g} units from the rest of the "
                             f"object; the same plate turned the other way about an axis {flip.twin_axis_rest:.2g} "
                             "units from it explains the data too and was kept (see hinge_flip)")
        if flipped:  # a door found in two pieces, one of them as its twin (the oven at 64 x 512 px), is one again
            _join_turned_alike(found, motions, [], S, tree_q, Qn, voxel, notes, labels=(lab_s, lab_e))
    with timer("kinematic_tree"):
        tree_parents = kinematic_tree.build_tree(S.points, lab_s, motions, voxel)
    end_view = (data["end"].images, np.linalg.inv(G), margin)
    with timer("axis_snap"):
        gravity_refits = {}
        if cfg.gravity and cfg.axis_snap:
            gravity_refits = _snap_axes(S.points, S.normals, lab_s, Q, Qn, tree_q, motions, tree_parents, voxel,
                                        notes)
    with timer("hinge_search"):
        _search_hinges(S.points, S.normals, lab_s, Q, Qn, tree_q, motions, tree_parents, voxel, end_view, notes,
                       gravity_refits)
    with timer("joint_fit"):
        joints, part_names, dropped, still = _fit_joints(S.points, S.normals, lab_s, Qn, tree_q, lab_e, motions,
                                                         tree_parents, voxel, end_view, cfg, notes)
        if not joints and ex.unexplained >= cfg.changed_share:
            # points that moved and that no found motion explains, or explained only by motions too small to
            # fit (100015 at capture seed 2 before one-sided pools took the points under its risen lid)
            notes.append(f"{ex.unexplained:.0%} of the points changed between the states but no rigid motion "
                         f"explains them: a part may have moved too little to be found (about 3 voxels, "
                         f"{3 * voxel:.3g} units) or the change is not rigid")
        for k in dropped:  # no joint explains their motion: their points are left out (-1), no mesh
            lab_s[lab_s == k] = -1
            lab_e[lab_e == k] = -1
        for k in still:  # moved too little to tell a joint: their points are their parent's
            lab_s[lab_s == k] = tree_parents[k]
            lab_e[lab_e == k] = tree_parents[k]
    twin = Twin(parts=[], joints=joints, global_motion=G, timings=timer.timings, notes=notes)
    with atomic_output_dir(Path(cfg.out), cfg.overwrite) as tmp:
        with timer("part_mesh"):
            parts = _write_meshes(tmp, cap, data, lab_s, lab_e, motions, G, voxel, part_names, joints, notes,
                                  close_bottom=cfg.gravity)
        twin.parts = parts
        with timer("write"):
            gs.save_ply(tmp / "gaussians_start.ply", S)
            gs.save_ply(tmp / "gaussians_end.ply", E)
            np.save(tmp / "labels_start.npy", lab_s.astype(np.int32))
            np.save(tmp / "labels_end.npy", lab_e.astype(np.int32))
            summary_plot.write_summary(tmp / "summary.png", S.points, lab_s, Q, lab_e, joints, G, part_names)
        twin.timings = dict(timer.timings)
        # the capture it came from: `evaluate TWIN` finds the ground truth there by default
        twin.extra = {"capture": str(Path(cfg.capture).resolve()), "voxel": voxel,
                      "alignment": {"inlier_fraction": al.inlier_fraction, "support_fraction": al.support_fraction,
                                    "turns_offered": 1 + len(al.alternatives), "turns_worked_out": n_tried},
                      "tree": tree_parents}
        save_twin(twin, tmp)
    return ReconstructResult(twin, Path(cfg.out), lab_s, lab_e, timer.timings, notes)


@dataclass
class Explanation:
    """Stage 6's account of the two states under one global alignment G (T_start_from_end (4, 4)): the
    moving parts, the end points Q (m, 3) and normals Qn (m, 3) mapped into the start world, the fraction
    of all points moved but explained by no part, and the mean distance the start points travel in the
    world between the captures (the base's own turn included)."""

    G: np.ndarray
    parts: list[moving_parts.MovingPart]
    Q: np.ndarray
    Qn: np.ndarray
    unexplained: float
    travel: float
    hidden: bool = False  # the parts were sought among the hidden points of both states too
    # what the search was given, for the part_motion stage to run it again: (moved_s, moved_e, pool_s,
    # pool_e) and the feature hypotheses
    search: tuple = ()


def _explain_states(data: dict[str, StateData], al: global_align.AlignResult, voxel: float,
                    min_points: int, cfg: ReconstructConfig, tie: float = 0.01,
                    tie_free: float = 0.03) -> tuple[Explanation, int]:
    """The simplest explanation over the global alignment and its alternatives (a symmetric body's other
    turns), and how many were worked out: the fewest unexplained moved points (within `tie` of the best),
    then the least travel (a box turned round with its flaps swapped explains the data as well as its
    flaps opening, 100129). Turns are worked out from the least travel of the points no part can take
    (outside the change pools; bounded from below, before change detection, by the points that have an
    end point near them) up, and with gravity one is not worked out when that travel already exceeds the
    simplest explanation's so far: the Occam prior decides there without a search (the cabinet's
    180-degree turn at 64 x 512 px cost 77 s; its right explanation leaves 12 % of the points unexplained,
    interior seen in one state only, so the data term alone could not rule the turn out)."""
    S, E = data["start"].g, data["end"].g
    if not cfg.gravity:
        # turns about any axis: a two-plate body (the laptop) is explained as fully with its lid as the base,
        # turned 120 degrees (0.0001 of the moved points unexplained against 0.023, 0.45 travel against 0.24)
        tie = tie_free
    turns = []
    for G in [al.T_start_from_end] + al.alternatives:
        # a lower bound of the floor, before the change detection: the points with an end point within tau
        # lie outside every pool (the cabinet's 180-degree turn at 64 x 512 px is then skipped without
        # carving: moving_parts 14.7 -> 13.0 s)
        near = moving_parts.near_mask(S.points, transform_points(G, E.points), 2.0 * voxel)
        turns.append((_travel(G, S.points[near], S.n), G, near))
    done: list[Explanation] = []
    lead = np.inf  # the travel of the simplest explanation so far
    n_turns = 0
    # the least-moving turns first: their explanations rule the others out soonest (179's chair: the
    # unturned base, then its 72-degree turn would have cost 100 s)
    for floor_lb, G, near in sorted(turns, key=lambda x: x[0]):
        # without gravity every turn is worked out: turns about any axis, and a smaller one may be a tilted
        # body taken apart into parts (the test cabinet misaligned 70 degrees: its body turned 90 degrees
        # off, 5 parts, 0.125 of the moved points unexplained and 0.38 travel, ruled out the right turn
        # unseen, which leaves 0.081 with its 2 parts at 0.49)
        if cfg.gravity and lead <= floor_lb:
            continue
        Q, Qn, moved_s, moved_e, pools = _change(data, G, voxel, near_s=near)
        worked = False
        floors = [(_travel(G, S.points[~a], S.n), a, b, h) for a, b, h in pools]
        for floor, pool_s, pool_e, hidden in sorted(floors, key=lambda x: x[0]):
            if cfg.gravity and lead <= floor:
                continue
            done.append(_explain(data, G, Q, Qn, moved_s, moved_e, pool_s, pool_e, hidden, voxel, min_points, cfg))
            lead = done[simplest(done, tie, S.points, voxel)].travel
            worked = True
        n_turns += worked
    return done[simplest(done, tie, S.points, voxel)], n_turns


def _found_motions(found: list[moving_parts.MovingPart], S, Q, Qn, tree_q: cKDTree | None, voxel: float,
                   notes: list[str]) -> tuple[list[np.ndarray], list[int]]:
    """The motions (4, 4) of the base (identity) and of each found part, refined on the inliers it was found
    with, each turn scanned along its weakest pivot direction, and the parts the scan moved. Before the
    labels: labels made under a wrong turn favour it (41083 with depth noise: a door's pivot 0.127 units
    off, 0.805 -> 0.834 on its inliers, but 0.772 against 0.743 for the true turn on those labels)."""
    # out to 18 voxels 103100's noisy lid (46 voxels off) stayed put; starts 3 voxels apart keep one within
    # ICP's reach of the valley's floor
    scan = hinge_valley.HingeValleyConfig(steps=tuple(3.0 * i for i in range(1, 21)))
    motions, rescanned = [np.eye(4)], []
    for k, p in enumerate(found, start=1):
        P_k, N_k = S.points[p.idx_start], S.normals[p.idx_start]
        motions.append(part_motion.refine_motion(P_k, N_k, Q, Qn, p.T, voxel))
        if _scan_pivot(motions, k, P_k, N_k, Q, Qn, tree_q, voxel, notes, scan,
                       "the pivot of the turn it was found with"):
            rescanned.append(k)
    return motions, rescanned


def _regained(found: list[moving_parts.MovingPart], motions, rescanned: list[int], P: np.ndarray, Pn: np.ndarray,
              pool_s: np.ndarray, Q: np.ndarray, Qn: np.ndarray, pool_e: np.ndarray, tau: float,
              min_points: int) -> list[int]:
    """The parts among `rescanned` (indices into motions, found[k - 1] their search results) whose scanned
    motion explains at least a part's worth (min_points) of the moved start points in the pool that they
    were not found with: left over, or taken by other parts, while their pivot was wrong. P, Pn (n, 3) the
    start points and normals, pool_s (n,) bool; Q, Qn (m, 3) the end's in the start world, pool_e (m,)."""
    idx_s, idx_e = np.flatnonzero(pool_s), np.flatnonzero(pool_e)
    if not rescanned or not len(idx_s) or not len(idx_e):
        return []
    tree = cKDTree(Q[idx_e])
    out = []
    for k in rescanned:
        in_s, _ = part_motion.inliers(P[idx_s], Pn[idx_s], Q[idx_e], Qn[idx_e], motions[k], tau, tree)
        if len(np.setdiff1d(idx_s[in_s], found[k - 1].idx_start)) >= min_points:
            out.append(k)
    return out


def _scan_pivot(motions, k: int, P, Pn, Q, Qn, tree_q: cKDTree, voxel: float, notes: list[str],
                cfg: hinge_valley.HingeValleyConfig, what: str) -> bool:
    """In place: part k's turn (motions[k]) with its pivot scanned by hinge_valley on its (n, 3) points P,
    normals Pn, against the end surface Q, Qn (its KD-tree tree_q); a note names `what` slid. Returns whether
    the motion changed."""
    found = hinge_valley.scan_hinge(motions[k], P, Pn, Q, Qn, voxel, cfg, tree=tree_q)
    if found is None:
        return False
    motions[k] = found.T
    notes.append(f"part_{k}: {what} slid {found.pivot_shift:.3g} units along the line the surfaces pin down least "
                 f"(share on the other state's surface {found.score_before:.3f} -> {found.score_after:.3f}; see "
                 "hinge_valley)")
    return True


def _rejoin_pieces(rescanned: list[int], motions, found, lab_s, lab_e, S, tree_q: cKDTree, Q, Qn, voxel: float,
                   notes: list[str]) -> None:
    """In place: a part whose labelled points another part's motion lands on the other state's surface at
    least as well as their own, in both states, is a piece of that part, split off with a motion of its
    own, and joins it; the largest parts take pieces first. 103100 misaligned: 998 points of the lid's tip,
    found as a 1.26-unit "slide" while the lid's pivot was 0.064 units off, 0.749 under their own motion,
    0.932 under the lid's once hinge_valley had corrected it (`rescanned`, named in the note); 101085 at
    capture seed 1: 319 points of its blade, which slides 0.50 along itself, found moving 1.1 units, 0.800
    / 0.607 (start / end) under their own motion, 0.970 / 0.796 under the blade's, an extra joint. Parts
    are renumbered; the piece's inliers in `found` go to the part it joins. tree_q: the KD-tree of the end
    surface Q (start world), normals Qn."""
    tree_p = None
    todo = sorted(range(1, len(motions)), key=lambda k: -int(np.count_nonzero(lab_s == k)))
    while todo:
        k = todo.pop(0)
        for j in range(len(motions) - 1, 0, -1):
            sel, sel_e = lab_s == j, lab_e == j
            if j == k or not sel.any() or not sel_e.any():
                continue
            own, theirs = (part_motion.surface_share(T, S.points[sel], S.normals[sel], tree_q, Qn, 2.0 * voxel)
                           for T in (motions[j], motions[k]))
            if theirs < own:
                continue
            tree_p = cKDTree(S.points) if tree_p is None else tree_p
            own_e, theirs_e = (part_motion.surface_share(np.linalg.inv(T), Q[sel_e], Qn[sel_e], tree_p, S.normals,
                                                         2.0 * voxel) for T in (motions[j], motions[k]))
            if theirs_e < own_e:
                continue
            why = "corrected turn" if k in rescanned else "motion"
            notes.append(f"part_{j} ({int(sel.sum())} points) joined part_{k}: part_{k}'s {why} lands them on the "
                         f"other state's surface as well as their own motion ({theirs:.3f} vs {own:.3f} at the "
                         f"start, {theirs_e:.3f} vs {own_e:.3f} at the end)")
            for lab in (lab_s, lab_e):
                lab[lab == j] = k
                lab[lab > j] -= 1
            found[k - 1].idx_start = np.union1d(found[k - 1].idx_start, found[j - 1].idx_start)
            found[k - 1].idx_end = np.union1d(found[k - 1].idx_end, found[j - 1].idx_end)
            del motions[j], found[j - 1]
            rescanned[:] = [t - (t > j) for t in rescanned if t != j]
            k -= j < k
            todo = [t - (t > j) for t in todo if t != j]


def _travel(G: np.ndarray, points: np.ndarray, n: int) -> float:
    """Sum over (k, 3) start points of the distance the base's turn G (4, 4) carries them, over n."""
    return float(np.sum(np.linalg.norm(transform_points(np.linalg.inv(G), points) - points, axis=1)) / n)


def _explain(data, G, Q, Qn, moved_s, moved_e, pool_s, pool_e, hidden, voxel, min_points, cfg,
             hyps: list[np.ndarray] | None = None) -> Explanation:
    """Moving parts sought among the pools under the global alignment G (see _explain_states); hyps: the
    start -> end motions to seek them from, by default those from feature correspondences."""
    S = data["start"].g
    if hyps is None:
        hyps = []
        if cfg.features and pool_s.any() and pool_e.any():
            fm = part_motion.feature_motions(data["start"].images, _moved_pixels(data["start"], pool_s),
                                             data["end"].images, _moved_pixels(data["end"], pool_e), G, voxel,
                                             seed=cfg.seed)
            hyps = [T for T, _ in fm]
    parts = moving_parts.split_moving(S.points, S.normals, pool_s, Q, Qn, pool_e, voxel, min_points,
                                      cfg.max_parts, cfg.seed, hypotheses=hyps)
    if hidden:
        # hidden points are no evidence of motion by themselves: a part must move points seen to move in
        # both states (the oven's interior, seen open only, paired with its closed door at 90 deg)
        parts = [p for p in parts if np.count_nonzero(moved_s[p.idx_start]) >= min_points
                 and np.count_nonzero(moved_e[p.idx_end]) >= min_points]
        _claim_moved(parts, S.points, S.normals, Q, Qn, moved_s, moved_e, voxel)
    _shortest_slides(parts, S.points, S.normals, Q, Qn, moved_s, moved_e, voxel, seed=cfg.seed)
    return Explanation(G, parts, Q, Qn, *explanation_cost(G, parts, S.points, moved_s, moved_e, voxel),
                       hidden=hidden, search=((moved_s, moved_e, pool_s, pool_e), hyps))


def _claim_moved(parts, P, Pn, Q, Qn, moved_s, moved_e, voxel: float, near: float = 3.0) -> None:
    """Give each part the moved points no part holds that lie within `near` voxels of its points and that
    its motion lands on the other state's surface (normals agreeing). With the hidden points pooled, a
    part's moved points may land on points that are neither moved nor hidden (seen in both states), which
    the pools leave out: 100952's misaligned rocker left 2,455 of its 13,003 moved start points so, median
    0.5 voxel from the end surface under its motion, and lost to two slid ends that explain less."""
    tau = 2.0 * voxel
    for attr, X, Xn, Y, Yn, moved, inverse in (("idx_start", P, Pn, Q, Qn, moved_s, False),
                                               ("idx_end", Q, Qn, P, Pn, moved_e, True)):
        held = np.zeros(len(X), bool)
        for p in parts:
            held[getattr(p, attr)] = True
        tree_y = cKDTree(Y)
        for p in parts:
            own, free = getattr(p, attr), np.flatnonzero(moved & ~held)
            if len(free) == 0 or len(own) == 0:
                continue
            d, _ = neighbours.query(cKDTree(X[own]), X[free], distance_upper_bound=near * voxel)
            cand = free[np.isfinite(d)]
            T = np.linalg.inv(p.T) if inverse else p.T
            ok = part_motion.matched(transform_points(T, X[cand]), Xn[cand] @ T[:3, :3].T, tree_y, Yn, tau,
                                     min_cos=0.5)
            held[cand[ok]] = True
            setattr(p, attr, np.union1d(own, cand[ok]))


def _shortest_slides(parts, P, Pn, Q, Qn, moved_s, moved_e, voxel: float, gain: float = 1.2,
                     uniform: float = 0.9, max_points: int = 2000, seed: int = 0) -> None:
    """Try every shorter slide along the same way for each part whose moved start points all travel about
    the same way (|mean displacement| >= `uniform` x mean |displacement|), scored by how many moved points
    clustered with the part's own land on the other state's surface, anywhere (moved or not, normals
    agreeing). A cap that rises shows moved bands at the bottom of its side at the start and at the top at
    the end, and the bands pair at the cap's height plus its rise (3763: 0.281 for a 0.056 rise); that
    explains the bands but not the cap's top, which the true rise explains as well as the bands (they land
    on side wall seen in both states). The best shorter slide replaces the part's motion when it explains
    `gain` times as many points; a drawer's best is its own slide (12085, 20411: within a voxel, scoring
    within 0.4 %)."""
    tau = 2.0 * voxel
    idx_s, idx_e = np.flatnonzero(moved_s), np.flatnonzero(moved_e)
    lab_s = lab_e = trees = None
    rng = np.random.default_rng(seed)

    def grow(own, idx, lab):
        """own's indices and those of the moved points (idx, cluster labels lab) in own's clusters."""
        mine = np.isin(idx, own) & (lab >= 0)
        return np.union1d(own, idx[np.isin(lab, np.unique(lab[mine])) & (lab >= 0)])

    for p in parts:
        X = P[p.idx_start]
        D = transform_points(p.T, X) - X
        m = D.mean(0)
        L = float(np.linalg.norm(m))
        if L < 4 * voxel or L < uniform * float(np.linalg.norm(D, axis=1).mean()):
            continue
        if lab_s is None:
            lab_s, lab_e = moving_parts.dbscan(P[idx_s], 2.5 * voxel), moving_parts.dbscan(Q[idx_e], 2.5 * voxel)
            trees = cKDTree(P), cKDTree(Q)
        A, B = grow(p.idx_start, idx_s, lab_s), grow(p.idx_end, idx_e, lab_e)
        a = m / L

        def moved_by(s: float, on_s: np.ndarray, on_e: np.ndarray):
            """The part's motion slid to s along a, and which of the start points on_s / end points on_e it
            lands on the other state's surface."""
            T = np.eye(4)
            T[:3, 3] = (s - L) * a
            T = T @ p.T
            Ti = np.linalg.inv(T)
            return T, (part_motion.matched(transform_points(T, P[on_s]), Pn[on_s] @ T[:3, :3].T, trees[1], Qn,
                                           tau, 0.5),
                       part_motion.matched(transform_points(Ti, Q[on_e]), Qn[on_e] @ Ti[:3, :3].T, trees[0], Pn,
                                           tau, 0.5))

        a_sub, b_sub = moving_parts._subsample(A, max_points, rng), moving_parts._subsample(B, max_points, rng)

        def score(s: float) -> int:
            ms, me = moved_by(s, a_sub, b_sub)[1]
            return int(ms.sum() + me.sum())

        slides = np.arange(2 * voxel, L - 2 * voxel, voxel)
        if len(slides) == 0:
            continue
        scores = [score(s) for s in slides]
        now = score(L)
        if max(scores) > gain * now:
            # the middle of the best plateau: every slide within tau of the true one matches about as well
            k = lo = hi = int(np.argmax(scores))
            while lo > 0 and scores[lo - 1] >= 0.98 * scores[k]:
                lo -= 1
            while hi < len(scores) - 1 and scores[hi + 1] >= 0.98 * scores[k]:
                hi += 1
            T, (ms, me) = moved_by(float(slides[lo:hi + 1].mean()), A, B)
            p.T, p.idx_start, p.idx_end = T, A[ms], B[me]
            p.score = int(ms.sum() + me.sum())


def explanation_cost(G: np.ndarray, parts: list[moving_parts.MovingPart], P: np.ndarray, moved_s: np.ndarray,
                     moved_e: np.ndarray, voxel: float | None = None) -> tuple[float, float]:
    """(unexplained, travel) of moving parts found under the global alignment G (4, 4): the fraction of
    all points that moved (moved_s (n,), moved_e (m,)) but no part explains, and the mean distance the
    start points P (n, 3) travel in the world between the captures. With the voxel, the points of the
    smaller of two touching parts that turn alike count as unexplained (_pieces_turned_alike)."""
    got_s, got_e = np.zeros(len(moved_s), bool), np.zeros(len(moved_e), bool)
    T_world = np.repeat(np.linalg.inv(G)[None], len(P), axis=0)  # start world -> end world, per point
    pieces = set() if voxel is None else _pieces_turned_alike(parts, P, voxel)
    for k, p in enumerate(parts):
        T_world[p.idx_start] = np.linalg.inv(G) @ p.T
        if k in pieces:
            continue
        got_s[p.idx_start] = True
        got_e[p.idx_end] = True
    unexplained = (np.count_nonzero(moved_s & ~got_s) + np.count_nonzero(moved_e & ~got_e)) / (
        len(moved_s) + len(moved_e))
    X = np.einsum("nij,nj->ni", T_world[:, :3, :3], P) + T_world[:, :3, 3]
    return unexplained, float(np.mean(np.linalg.norm(X - P, axis=1)))


def _pieces_turned_alike(parts: list[moving_parts.MovingPart], P: np.ndarray, voxel: float,
                         alike_deg: float = 0.5) -> set[int]:
    """Indices of the smaller part of every pair that _turned_alike_pairs finds."""
    return {i if len(parts[i].idx_start) < len(parts[j].idx_start) else j
            for i, j in _turned_alike_pairs(parts, P, voxel, alike_deg=alike_deg)}


def _turned_alike_pairs(parts: list[moving_parts.MovingPart], P: np.ndarray, voxel: float,
                        alike_deg: float = 0.5, turned_deg: float = 5.0, touch: float = 2.0) -> list[tuple[int, int]]:
    """Pairs (i, j), i < j, of parts that touch (start points P (n, 3) within `touch` voxels) and turn alike
    (their rotations within alike_deg, each turned more than turned_deg) yet move apart (not one motion):
    one rigid body cut in pieces slid along itself. A long lid under a base alignment slid along the base's
    length is explained in two such pieces (103100's stapler misaligned: 68.84 deg both, 0.23 apart), and
    they explained more moved points than the lid as one body under the true alignment; two parts of one
    object turning alike and sliding on each other are rare."""
    out = []
    turned = [rotation_angle_deg(p.T) > turned_deg for p in parts]
    for i, a in enumerate(parts):
        tree_a = None
        for j in range(i + 1, len(parts)):
            b = parts[j]
            if not (turned[i] and turned[j]) or rotation_angle_deg(a.T[:3, :3].T @ b.T[:3, :3]) > alike_deg:
                continue
            tree_a = tree_a if tree_a is not None else cKDTree(P[a.idx_start])
            d, _ = neighbours.query(tree_a, P[b.idx_start], distance_upper_bound=touch * voxel)
            if np.isfinite(d).any():
                out.append((i, j))
    return out


def _join_turned_alike(found: list[moving_parts.MovingPart], motions: list[np.ndarray], rescanned: list[int], S,
                       tree_q: cKDTree, Qn, voxel: float, notes: list[str],
                       labels: tuple[np.ndarray, ...] = ()) -> None:
    """In place: two found parts that are one rigid body cut in pieces (_turned_alike_pairs, on their refined
    motions) become one part, with the motion of the two that lands more of their joined start points on the
    other state's surface (tree_q: the end surface's KD-tree, start world, normals Qn); `rescanned` (indices
    into motions) and the per-point `labels` arrays (after the labels stage) are renumbered. 103100 at capture
    seed 1: its stapler body, turned 107.6 deg, came out as three parts, one of them with its pivot 0.36 units
    off (Axis Pos 0.361 on the body, Part Motion 41 deg, two extra joints)."""
    while True:
        now = [moving_parts.MovingPart(motions[k], p.idx_start, p.idx_end, p.score)
               for k, p in enumerate(found, start=1)]
        pairs = _turned_alike_pairs(now, S.points, voxel)
        if not pairs:
            return
        i, j = pairs[0]
        idx = np.union1d(found[i].idx_start, found[j].idx_start)
        shares = [part_motion.surface_share(motions[k + 1], S.points[idx], S.normals[idx], tree_q, Qn, 2.0 * voxel)
                  for k in (i, j)]
        keep, gone = (i, j) if shares[0] >= shares[1] else (j, i)
        notes.append(f"two parts found turning {rotation_angle_deg(motions[keep + 1]):.1f} deg alike and touching "
                     f"({len(found[keep].idx_start)} and {len(found[gone].idx_start)} start points) are one body "
                     f"cut in pieces and became one: the motion kept lands {max(shares):.3f} of their points on "
                     f"the other state's surface, the other {min(shares):.3f}")
        found[keep].idx_start = idx
        found[keep].idx_end = np.union1d(found[i].idx_end, found[j].idx_end)
        del found[gone], motions[gone + 1]
        rescanned[:] = [k - (k > gone + 1) for k in rescanned if k != gone + 1]
        for lab in labels:
            lab[lab == gone + 1] = keep + 1
            lab[lab > gone + 1] -= 1


def simplest(explanations: list[Explanation], tie: float = 0.01, points: np.ndarray | None = None,
             voxel: float | None = None) -> int:
    """Index of the explanation with the least travel among those within `tie` of the fewest unexplained.

    With the start points (n, 3) and the voxel, an explanation under another global alignment whose parts
    make the same motions in the world as a candidate's (`_same_parts`) is a candidate too: the same
    account of the parts with a symmetric base turned otherwise, and only the travel can tell the turns
    apart. Its unexplained share differs by bookkeeping alone, as each turn finds other points moved (179's
    chair, capture seed 1: its seat turns 104.8 deg under all five turns of its five-legged base; the
    unturned one left 0.120 of the moved points unexplained, the 72-degree one 0.100, and that one won
    with half as much travel again, the seat 72 deg off)."""
    best = min(e.unexplained for e in explanations)
    cand = [k for k, e in enumerate(explanations) if e.unexplained <= best + tie]
    if points is not None and voxel is not None:
        cand += [k for k, e in enumerate(explanations) if k not in cand
                 and any(_same_parts(e, explanations[c], points, voxel) for c in cand)]
    return min(cand, key=lambda k: explanations[k].travel)


def _same_parts(a: Explanation, b: Explanation, points: np.ndarray, voxel: float, tol: float = 2.0,
                per_part: int = 500) -> bool:
    """Whether explanations a and b, under global alignments turned apart, have as many parts, splinters
    aside (_without_splinters), and each part of a moves in the world as one of b's does (its start points
    (of the (n, 3) `points`) carried within `tol` voxels of each other on average)."""
    if rotation_angle_deg(a.G[:3, :3].T @ b.G[:3, :3]) < 1.0 and np.linalg.norm(a.G[:3, 3] - b.G[:3, 3]) < tol * voxel:
        return False
    parts_a, parts_b = (_without_splinters(e.parts, points, voxel) for e in (a, b))
    if len(parts_a) != len(parts_b):
        return False
    left = [np.linalg.inv(b.G) @ p.T for p in parts_b]
    for p in parts_a:
        X = points[p.idx_start[:: max(1, len(p.idx_start) // per_part)]]
        W = np.linalg.inv(a.G) @ p.T
        off = [np.mean(np.linalg.norm(transform_points(W, X) - transform_points(V, X), axis=1)) for V in left]
        if not off or min(off) >= tol * voxel:
            return False
        del left[int(np.argmin(off))]
    return True


def _without_splinters(parts: list[moving_parts.MovingPart], points: np.ndarray, voxel: float,
                       alike_deg: float = 5.0) -> list[moving_parts.MovingPart]:
    """The parts less the smaller of every two that touch and turn within alike_deg of each other
    (_turned_alike_pairs): a splinter of the larger, split off with a motion of its own. Under a wrong
    turn of a symmetric base, points of a part and of the base around it can be paired anew by a second
    motion close to the part's (179's chair at capture seed 1: under its base turned 72 degrees, 2,467
    start points, 0.67 of them on the seat by the unturned account, turned 3.9 degrees off the seat
    around another centre, and explained 0.029 of the points more than the unturned base with the seat
    alone: the seat came out 72 degrees off)."""
    drop = _pieces_turned_alike(parts, points, voxel, alike_deg)
    return [p for k, p in enumerate(parts) if k not in drop]


def _change(data: dict[str, StateData], G: np.ndarray, voxel: float, one_sided: float = 0.1,
            two_sided: float = 0.5, near_s: np.ndarray | None = None):
    """Change detection under the global alignment G: (Q, Qn, moved_s (n,), moved_e (m,), pools), each pool
    (pool_s (n,), pool_e (m,), hidden) a choice of the points the moving parts are sought among; hidden:
    the hidden points of both states are in it. near_s : (n,) bool, start points with an end point within
    2 voxels, when already known."""
    S, E = data["start"].g, data["end"].g
    Q = transform_points(G, E.points)
    Qn = E.normals @ G[:3, :3].T
    tau, margin = 2.0 * voxel, 3.0 * voxel
    if near_s is None:
        near_s = moving_parts.near_mask(S.points, Q, tau)
    near_e = moving_parts.near_mask(Q, S.points, tau)
    moved_s, hidden_s = moving_parts.change_masks(S.points, Q, data["end"].images, np.linalg.inv(G), tau,
                                                  margin, near=near_s)
    moved_e, hidden_e = moving_parts.change_masks(Q, S.points, data["start"].images, np.eye(4), tau, margin,
                                                  near=near_e)
    n_s, n_e = np.count_nonzero(moved_s), np.count_nonzero(moved_e)
    # one-sided evidence: a lid that closed leaves its open place empty (moved at the start) but lies where
    # no start camera could look (hidden at the end, 100015: 19,800 moved start points, 500 end ones); the
    # points with no counterpart within tau then stand in as the other side of the motion: the hidden ones,
    # and those just behind the other state's surface, within the margin (100015 at capture seed 2: its lid
    # risen 2.4 voxels, 19,188 moved end points, 179 moved and 2 hidden start ones). Only then: every other
    # shared asset and built-in scene has ratios of 0.2 or more, and at 0.2 (storage) the hidden points gave
    # an extra part
    pool_s, pool_e = moved_s, moved_e
    if n_e < one_sided * n_s:
        pool_e = moved_e | ~near_e
    elif n_s < one_sided * n_e:
        pool_s = moved_s | ~near_s
    pools = [(pool_s, pool_e, False)]
    # a part that moves within its own footprint (100952's rocker tilting 8 deg) shows each state's moved
    # points where the other state's are hidden behind them: both states then have many hidden points
    # (0.83 / 0.88 of the moved ones there; at most 0.23 on one side for every other shared asset and
    # built-in scene, whose hidden points are insides seen in one state), and the parts are also sought
    # with the hidden points of both states in the pools; the simplest explanation decides
    if min(np.count_nonzero(hidden_s) / max(n_s, 1), np.count_nonzero(hidden_e) / max(n_e, 1)) >= two_sided:
        pools.append((moved_s | hidden_s, moved_e | hidden_e, True))
    return Q, Qn, moved_s, moved_e, pools


def part_label(model: joint_fit.JointModel, points: np.ndarray) -> str:
    """A plain-words guess of what a part is from its joint (the category is unknown)."""
    vertical = abs(model.direction[2]) > 0.9
    if model.type == "prismatic":
        return "drawer" if abs(model.direction[2]) < 0.5 else "slider"
    if vertical:
        return "door"
    zmid = np.median(points[:, 2])
    return "lid" if model.origin[2] <= zmid else "door"


def _snap_axes(P, Pn, lab_s, Q, Qn, tree_q: cKDTree, motions, parents, voxel: float,
               notes: list[str]) -> dict[int, np.ndarray]:
    """Refit each part's motion in place with its joint axis along world z or in the horizontal plane
    where the data agree as well (axis_snap); parents before their children, whose axes are fitted
    relative to them. Returns the refits not kept {part: (4, 4) motion}, for the hinge search."""
    def depth(k: int) -> int:
        return 0 if parents[k] <= 0 else 1 + depth(parents[k])

    not_kept: dict[int, np.ndarray] = {}
    for k in sorted(range(1, len(motions)), key=depth):
        sel = lab_s == k
        if not sel.any():
            continue
        snap = axis_snap.refit_axis(motions[k], motions[parents[k]], P[sel], Pn[sel], Q, Qn, voxel,
                                    np.array([0.0, 0.0, 1.0]), tree=tree_q)
        if snap is None:
            continue
        if not snap.kept:
            not_kept[k] = snap.T
            continue
        motions[k] = snap.T
        if snap.tilt_deg >= 1.0:
            notes.append(f"part_{k}: its axis refitted {snap.kind}, {snap.tilt_deg:.1f} deg from the free fit's "
                         f"(points on the other state's surface {snap.matched_free:.3f} -> "
                         f"{snap.matched_snap:.3f}; --no-axis-snap keeps the free fit)")
    return not_kept


def _seen_fit(moved: np.ndarray, tree_q: cKDTree, end_view, voxel: float) -> tuple[float, float]:
    """(RMSE of the moved (n, 3) points within 2 voxels of the end surface, the fraction of them there
    among those some end camera can see). end_view : (end-state images, T_end_from_start (4, 4), margin).
    A door's front that ends up facing the floor is unseen, not unexplained (it made a right oven door look
    doubtful)."""
    d, _ = neighbours.query(tree_q, moved, distance_upper_bound=2 * voxel)
    ok = np.isfinite(d)
    rmse = float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else float("inf")
    obs_e, T_es, margin = end_view
    free, occ = moving_parts.visibility_votes(transform_points(T_es, moved), obs_e, margin)
    seen = ok | (free + occ > 0)
    return rmse, float(ok.sum() / max(seen.sum(), 1))


def _search_hinges(P, Pn, lab_s, Q, Qn, tree_q: cKDTree, motions, parents, voxel: float, end_view,
                   notes: list[str], gravity_refits: dict[int, np.ndarray]) -> None:
    """Search again, in place, the pivot and angle of each revolute part whose seen points the end
    surface confirms least (hinge_search), from its gravity-aligned refit too where axis_snap did not keep
    one (`gravity_refits`, from _snap_axes)."""
    cfg = hinge_search.HingeSearchConfig()
    for k in range(1, len(motions)):
        sel = lab_s == k
        if not sel.any():
            continue
        _, fraction = _seen_fit(transform_points(motions[k], P[sel]), tree_q, end_view, voxel)
        if fraction >= cfg.max_inlier_fraction:
            continue
        found = hinge_search.search_hinge_or_refit(motions[k], gravity_refits.get(k), motions[parents[k]], P[sel],
                                                   Pn[sel], Q, Qn, voxel, cfg, tree=tree_q,
                                                   keep=axis_snap.AxisSnapConfig().keep)
        if found is None:
            continue
        motions[k] = found.T
        if found.from_refit:
            notes.append(f"part_{k}: {fraction:.2f} of its seen points confirmed its turn; its axis refitted along "
                         f"gravity and searched fits the other state's surface as well as the free axis searched "
                         f"(Tukey-weighted share {found.score_before:.4f} -> {found.score_after:.4f}) and was kept "
                         "(see hinge_search)")
        else:
            notes.append(f"part_{k}: {fraction:.2f} of its seen points confirmed its turn; a pivot "
                         f"{found.pivot_shift:.3g} units away fits the other state's surface better (Tukey-weighted "
                         f"share {found.score_before:.3f} -> {found.score_after:.3f}; see hinge_search)")


def _fit_joints(P, Pn, lab_s, Qn, tree_q, lab_e, motions, parents, voxel, end_view, cfg, notes):
    """Joint per moving part, relative to its parent; parts that did not move are folded into notes.

    end_view : (end-state images, T_end_from_start (4, 4), margin). The inlier fraction behind the
    confidence counts only the part's points that some end camera can see after the motion: a door's
    front that ends up facing the floor is unseen, not unexplained (it made a right oven door look doubtful).
    A screw motion whose slide the data show gives two joints through a helper link `<part>_slider`.
    A part without children whose motion fits no joint (joint_fit.fits_a_joint) gets none and is returned
    in `dropped`; one whose joint carries 95 % of its points less than JointFitConfig.min_seen_motion_voxels
    gets none either and is returned in `still`: the data cannot tell its joint (the cabinet at 32 x 256 px
    with its door turned 1 degree and its drawer slid 2 mm: the two fronts found as one part slid 1.4
    voxels, a "drawer" 11 degrees off). Returns (joints, part names, dropped, still part indices).
    """
    names = ["base"] + [f"part_{k}" for k in range(1, len(motions))]
    joints: list[Joint] = []
    dropped: list[int] = []
    still: list[int] = []
    fit_cfg = joint_fit.JointFitConfig()
    for k in range(1, len(motions)):
        pts, nrm = P[lab_s == k], Pn[lab_s == k]
        rel = np.linalg.inv(motions[parents[k]]) @ motions[k]
        model = joint_fit.fit_joint(rel, pts, fit_cfg)
        if model is None:
            notes.append(f"{names[k]} did not move measurably; kept as a rigid piece of its parent")
            continue
        moved = transform_points(model.transform(), pts) - pts  # what the joint would claim
        reach = float(np.percentile(np.linalg.norm(moved, axis=1), 95)) if len(pts) else 0.0
        if reach < fit_cfg.min_seen_motion_voxels * voxel and k not in parents:
            notes.append(f"{names[k]} ({len(pts)} points) moved {reach:.3g} units (95th percentile), under "
                         f"{fit_cfg.min_seen_motion_voxels:g} voxels: too little to tell its joint; its points "
                         f"are {names[parents[k]]}'s")
            still.append(k)
            continue
        if not joint_fit.fits_a_joint(model, voxel) and k not in parents:
            notes.append(f"{names[k]} ({len(pts)} points) left out: its motion fits no hinge and no slide (a "
                         f"{model.value:.3g}-unit slide leaves {model.residual_prismatic:.3g} units of turn, "
                         f"{model.residual_prismatic / voxel:.0f} voxels)")
            dropped.append(k)
            continue
        rmse, inlier_fraction = _seen_fit(transform_points(motions[k], pts), tree_q, end_view, voxel)
        models = [(model, names[parents[k]], names[k], f"joint_{k}")]
        if model.type == "revolute":
            turn = motions[parents[k]] @ model.transform()
            fractions = [float(np.mean(part_motion.matched(transform_points(T, pts), nrm @ T[:3, :3].T, tree_q,
                                                           Qn, 2 * voxel, min_cos=0.5)))
                         for T in (motions[k], turn)]
            if joint_fit.slide_observed(*fractions, model.residual_revolute, voxel):
                slide, turn_model = joint_fit.split_screw(rel, pts)
                helper = f"{names[k]}_slider"
                models = [(slide, names[parents[k]], helper, f"joint_{k}_slide"),
                          (turn_model, helper, names[k], f"joint_{k}")]
                notes.append(f"{names[k]} turns {np.degrees(turn_model.value):.1f} deg and slides "
                             f"{slide.value:.4f} along the same axis (a screw): two joints through {helper}; "
                             f"the turn alone keeps {fractions[1]:.2f} of the {fractions[0]:.2f} matched points")
        for m, parent, child, jname in models:
            conf = joint_fit.confidence(m, rmse, inlier_fraction, voxel)
            j = joint_fit.to_joint(m, jname, parent, child, label=part_label(m, pts), residual=m.residual,
                                   confidence=conf, extra={"fit_rmse": rmse, "inlier_fraction": inlier_fraction,
                                                           "n_points": int(len(pts))})
            if conf < cfg.min_confidence:
                j.extra["low_confidence"] = True
                notes.append(f"low confidence ({conf:.2f}) for {j.name} ({j.type}, {names[k]}): check it")
            joints.append(j)
    if not joints:
        notes.append("no articulated part found: the object is one rigid body in both states")
    return joints, names, dropped, still


def _per_pixel(sd: StateData, per_gauss: np.ndarray, fill) -> np.ndarray:
    """(V, H, W): every pixel of every view of a state takes the value (per_gauss (n_gauss,)) of the Gaussian
    its sample fused into; pixels without a sample take fill."""
    V, H, W = sd.images.depth_m.shape
    out = np.full(V * H * W, fill, dtype=per_gauss.dtype)
    out[sd.samples.view.astype(np.int64) * H * W + sd.samples.pixel] = per_gauss[sd.pixel_to_gauss]
    return out.reshape(V, H, W)


def _moved_pixels(sd: StateData, moved: np.ndarray) -> np.ndarray:
    """(V, H, W) bool: pixels whose sample fused into a moved Gaussian."""
    return _per_pixel(sd, moved, False)


def _pixel_labels(sd: StateData, labels: np.ndarray) -> list[np.ndarray]:
    """(H, W) part index per pixel for every view of a state (-1 = none), from the Gaussians' labels."""
    return list(_per_pixel(sd, labels.astype(np.int32), -1))


def _write_meshes(tmp: Path, cap: Capture, data: dict[str, StateData], lab_s, lab_e, motions, G, voxel,
                  names, joints, notes, close_bottom: bool) -> list[Part]:
    """parts/<id>.obj for every part (TSDF over both states via part_mesh; points -> Poisson otherwise);
    with close_bottom (gravity), the base's unseen bottom is capped (ground_cap)."""
    (tmp / "parts").mkdir()
    T_se = {k: np.linalg.inv(motions[k]) @ G for k in range(len(motions))}
    pixel_labels = {"start": _pixel_labels(data["start"], lab_s), "end": _pixel_labels(data["end"], lab_e)}
    images = {name: d.images for name, d in data.items()}  # the depth as smoothed for the Gaussians
    meshes = part_mesh.fuse_part_meshes(cap, pixel_labels, T_se, voxel, images=images, state_images=images)
    up = np.array([0.0, 0.0, 1.0]) if close_bottom else None
    # the base's points of both states and the views of its places, for the slide walls, cavities and cap
    base_pts, base_nrm, base_col, base_state = _part_points(data, lab_s, lab_e, 0, T_se[0])
    base_rgb = (255 * base_col).round().astype(np.uint8)
    base_views = [(data["start"].images, np.eye(4)), (data["end"].images, np.linalg.inv(T_se[0]))]
    _continue_slides(meshes, data, pixel_labels, base_pts, base_nrm, base_state, T_se, voxel, names, joints, notes,
                     up=up)
    _line_cavities(meshes, data, lab_s, lab_e, T_se, base_pts, base_rgb, base_views, voxel, names, joints, notes,
                   up=up)
    if close_bottom and 0 in meshes:
        bottom = ground_cap.ground_cap(base_pts, base_rgb, base_views, voxel)
        if bottom is not None:
            import trimesh

            meshes[0] = trimesh.util.concatenate([meshes[0], bottom])
            notes.append(f"base: its unseen bottom closed at the ground ({bottom.area:.3g} square units "
                         "that no camera saw; --no-gravity leaves it open)")
    parts = []
    for k, name in enumerate(names):
        n_pts = int(np.sum(lab_s == k))
        if k > 0 and n_pts == 0:
            continue
        m = meshes.get(k)
        if m is None:
            m = _poisson_mesh(data, lab_s, lab_e, k, T_se[k], voxel)
            notes.append(f"{name}: TSDF gave no surface, Poisson surface of its points instead")
        m.export(tmp / "parts" / f"{name}.obj")
        label = "base" if k == 0 else next((j.label for j in joints if j.child == name), "rigid piece")
        parts.append(Part(id=name, label=label, mesh=f"parts/{name}.obj", is_base=k == 0, n_points=n_pts))
    for j in joints:  # the helper links of screw motions: no geometry of their own
        if j.child not in names:
            parts.append(Part(id=j.child, label="slider", mesh="", is_base=False))
    return parts


def _slides(joints, names, meshes):
    """(joint, part index) of every prismatic joint between the base and a part that has a mesh."""
    for j in joints:
        if j.type == "prismatic" and j.parent == names[0] and j.child in names:
            k = names.index(j.child)
            if k in meshes:
                yield j, k


def _continue_slides(meshes, data, pixel_labels, base_pts, base_nrm, base_state, T_se, voxel, names, joints, notes,
                     up=None) -> None:
    """Add to each sliding part's mesh the walls it hid inside the body (slide_walls), in place, and widen its
    joint's limit to the place where the body holds it fully closed when that is further than seen; base_pts /
    base_nrm (n, 3): the base's points and normals of both states, start world; base_state (n,): 0 start,
    1 end; up: the world's up with gravity (a horizontal slide's floor), else None."""
    for j, k in _slides(joints, names, meshes):
        views = [slide_walls.StateView(data["start"].images, pixel_labels["start"], np.eye(4), 0.0),
                 slide_walls.StateView(data["end"].images, pixel_labels["end"], np.linalg.inv(T_se[k]),
                                       j.value_end - j.value_start)]
        sw = slide_walls.slide_walls(meshes[k], k, j.direction, base_pts, base_nrm, views, voxel, up=up,
                                     base_state=base_state)
        if sw is None:
            continue
        import trimesh

        meshes[k] = trimesh.util.concatenate([meshes[k], sw.mesh])
        floor = f", a floor of {sw.n_floor} cells under them" if sw.n_floor else ""
        closing = ""
        if sw.travel:  # the body holds it closed further than seen: its joint's range reaches that place
            closed = j.value_start + sw.closed_offset
            j.limit = (min(*j.limit, closed), max(*j.limit, closed))
            closing = (f", stopped with it closed {sw.travel:.3g} units further than seen, where its joint's "
                       f"range now ends")
        notes.append(f"{j.child}: its walls continued {sw.length:.3g} units into the body along its slide "
                     f"({sw.n_columns} columns no camera saw{floor}{closing}; see slide_walls)")


def _line_cavities(meshes, data, lab_s, lab_e, T_se, base_pts, base_rgb, base_views, voxel, names, joints,
                   notes, up=None) -> None:
    """Add to the base's mesh the unseen cavity each sliding part runs in (slide_cavity), in place;
    base_pts (n, 3) / base_rgb (n, 3) uint8: the base's points of both states, start world; base_views:
    [(state images, T_obs_from_start)] for the base's places."""
    if 0 not in meshes:
        return
    import trimesh

    for j, k in _slides(joints, names, meshes):
        part_pts = _part_points(data, lab_s, lab_e, k, T_se[k])[0]
        moved = j.value_end - j.value_start
        offset = slide_cavity.closed_offset(part_pts, base_pts, j.direction, (0.0, moved))
        opened = moved if offset == 0.0 else 0.0  # the other observed position
        cav = slide_cavity.slide_cavity(meshes[k].vertices, j.direction, offset, float(np.sign(opened - offset)),
                                        base_pts, base_rgb, base_views, voxel, up=up)
        if cav is None:
            continue
        meshes[0] = trimesh.util.concatenate([meshes[0], cav])
        notes.append(f"base: the cavity {j.child} slides in lined where no camera saw it ({cav.area:.3g} "
                     f"square units, {'start' if offset == 0.0 else 'end'} position; see slide_cavity)")


def _part_points(data, lab_s, lab_e, k, T_se):
    """Part k's Gaussians of both states in the start world (end ones carried back by T_se (4, 4)):
    points (n, 3), normals (n, 3), colours (n, 3) in [0, 1], and the state each came from (n,): 0 start, 1 end."""
    S, E = data["start"].g, data["end"].g
    pts = np.concatenate([S.points[lab_s == k], transform_points(T_se, E.points[lab_e == k])])
    nrm = np.concatenate([S.normals[lab_s == k], E.normals[lab_e == k] @ T_se[:3, :3].T])
    col = np.concatenate([S.colors[lab_s == k], E.colors[lab_e == k]])
    state = np.repeat([0, 1], [int(np.sum(lab_s == k)), int(np.sum(lab_e == k))])
    return pts, nrm, col, state


def _poisson_mesh(data, lab_s, lab_e, k, T_se, voxel):
    """A surface through part k's Gaussians of both states (end ones carried back), open3d Poisson."""
    import open3d as o3d
    import trimesh

    pts, nrm, col, _ = _part_points(data, lab_s, lab_e, k, T_se)
    pc = global_align.to_o3d(pts, nrm)
    pc.colors = o3d.utility.Vector3dVector(col)
    mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pc, depth=8)
    dens = np.asarray(dens)
    mesh.remove_vertices_by_mask(dens < np.quantile(dens, 0.05))
    return trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles),
                           vertex_colors=(np.clip(np.asarray(mesh.vertex_colors), 0, 1) * 255).astype(np.uint8),
                           process=False)
