"""Two-state multi-view RGB-D capture of an articulated asset in SAPIEN, with ground truth.

`capture(cfg) -> Path` writes the capture folder of DESIGN.md: capture.json, start/ and end/ (rgb, depth,
mask, transforms.json), gt/ (gt.json, trans.json, meshes/, seg/), contact_sheet.png.
"""

from __future__ import annotations

import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from iaao_twin import __version__
from iaao_twin.capture_format import save_depth_png, save_transforms
from iaao_twin.errors import UserError
from iaao_twin.fsutil import atomic_output_dir, check_output_dir, write_json

from . import depth_noise, ground_truth as gt
from .asset import Asset, forward_kinematics, load_asset
from .camera_rig import Rig, make_rig
from .contact_sheet import write_contact_sheet
from .defaults import FOV_DEG, MISALIGN_TRANSLATION_FRACTION, RESOLUTION, VIEWS
from .states import JointState, choose_states

STATES = ("start", "end")
CONTACT_SHEET_VIEWS = 4
MAX_DEPTH_UNITS = 65.535  # uint16 depth PNG at depth_unit_scale_factor 0.001
POSE_AGREEMENT_TOL = 1e-4  # SAPIEN (float32) vs float64 URDF kinematics, world units
MAX_PENDING_WRITES = 8  # rendered views waiting for the PNG writer threads
PNG_COMPRESSION = 1  # zlib level for RGB / mask / seg PNGs: half the time of level 3, ~6% larger files


@dataclass
class CaptureConfig:
    """Options of `iaao-twin capture` (each recorded in capture.json)."""

    source: str  # built-in scene name or PartNet-Mobility folder
    output: Path
    views: int = VIEWS  # per state
    resolution: int = RESOLUTION  # square images, pixels
    fov_deg: float = FOV_DEG  # vertical = horizontal field of view
    seed: int = 0
    joints: list[str] | None = None  # joints that move (others keep their start value); None = default
    states: dict[str, tuple[float, float]] = field(default_factory=dict)  # explicit NAME -> (start, end)
    misalign_deg: float | None = None  # max rotation about z of the whole object between states; None = off
    misalign_translation: float = MISALIGN_TRANSLATION_FRACTION  # max translation, fraction of object size
    depth_noise_mm: float = 0.0  # noise std in mm at 1 m; 0 = exact depth
    object_size_m: float | None = None  # the object's largest extent in metres; None = 1 unit = 1 m
    overwrite: bool = False
    contact_sheet: bool = True
    progress: bool = True


@dataclass
class Source:
    asset_dir: Path
    scene: str | None
    default_state: dict[str, tuple[float, float]] | None


def _scene_names() -> list[str]:
    try:
        from scenes import scene_names
    except ImportError:  # the scenes package is optional for plain asset folders
        return []
    return list(scene_names())


def resolve_source(source: str) -> Source:
    """A built-in scene name or a path to a PartNet-Mobility folder."""
    names = _scene_names()
    if source in names and not Path(source).is_dir():
        from scenes import get_scene

        info = get_scene(source)
        return Source(Path(info.asset_dir), info.name, dict(info.default_state))
    p = Path(source)
    if p.is_dir() or "/" in source or source.startswith("."):
        return Source(p, None, None)
    raise UserError(f"SOURCE {source!r} is neither a built-in scene ({', '.join(names) or 'none installed'}) "
                    "nor an asset folder; see `iaao-twin capture --list-scenes`")


def validate_config(cfg: CaptureConfig) -> None:
    if cfg.views < 1:
        raise UserError(f"--views {cfg.views}: a capture needs at least 1 view per state (64 is the default)")
    if cfg.seed < 0:
        raise UserError(f"--seed {cfg.seed}: choose 0 or more")
    if not 16 <= cfg.resolution <= 4096:
        raise UserError(f"--resolution {cfg.resolution}: choose 16 to 4096 pixels")
    if not 5.0 <= cfg.fov_deg <= 150.0:
        raise UserError(f"--fov {cfg.fov_deg}: choose a field of view between 5 and 150 degrees")
    if not (cfg.depth_noise_mm >= 0 and np.isfinite(cfg.depth_noise_mm)):
        raise UserError(f"--depth-noise {cfg.depth_noise_mm}: give a standard deviation >= 0 mm at 1 m "
                        "(1.5 is typical of consumer RGB-D cameras, 0 = off)")
    if cfg.object_size_m is not None and not (cfg.object_size_m > 0 and np.isfinite(cfg.object_size_m)):
        raise UserError(f"--object-size {cfg.object_size_m}: give the object's size in metres (> 0)")
    if cfg.misalign_deg is not None and not 0 <= cfg.misalign_deg <= 180:
        raise UserError(f"--misalign {cfg.misalign_deg}: give a maximum angle between 0 and 180 degrees")
    if not 0 <= cfg.misalign_translation <= 10:
        raise UserError("misalign_translation must be a fraction of the object size between 0 and 10")


def misalignment(cfg: CaptureConfig, centre: np.ndarray, size: float) -> np.ndarray:
    """(4, 4) root pose of the end state in the start world: rotation about the vertical line through the
    object's centre, then a horizontal translation (identity when --misalign is off)."""
    if cfg.misalign_deg is None:
        return np.eye(4)
    rng = np.random.default_rng([cfg.seed, 1001])
    a = np.deg2rad(rng.uniform(-cfg.misalign_deg, cfg.misalign_deg))
    phi = rng.uniform(0, 2 * np.pi)
    t = rng.uniform(0, cfg.misalign_translation * size) * np.array([np.cos(phi), np.sin(phi), 0.0])
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    P = np.eye(4)
    P[:3, :3] = R
    P[:3, 3] = centre - R @ centre + t
    return P


@dataclass
class StateScene:
    """Everything about one state that the writer needs."""

    name: str
    qpos: np.ndarray
    T_world_root: np.ndarray
    poses: dict[str, np.ndarray]
    meshes: gt.GroupMeshes
    rig: Rig | None = None


def _qpos(renderer, states: dict[str, JointState], which: str) -> np.ndarray:
    names = [j.name for j in renderer.articulation.get_active_joints()]
    missing = [n for n in names if n not in states]
    if missing or len(names) != len(states):
        raise UserError(f"SAPIEN's active joints {names[:6]} do not match the URDF's movable joints "
                        f"{list(states)[:6]}; check the URDF for duplicate or odd joints")
    return np.array([getattr(states[n], which) for n in names])


def _pose_state(renderer, asset: Asset, name: str, states: dict[str, JointState], T_root, link_meshes, groups,
                moving) -> StateScene:
    """Pose the articulation in one state; GT link poses come from float64 forward kinematics of the URDF,
    checked against the poses SAPIEN renders."""
    values = {n: getattr(s, name) for n, s in states.items()}
    qpos = _qpos(renderer, states, name)
    renderer.set_state(qpos, T_root)
    poses = forward_kinematics(asset, values, T_root)
    sapien_poses = renderer.link_poses()
    if set(sapien_poses) != set(asset.links):
        raise UserError(f"SAPIEN loaded links {sorted(sapien_poses)[:6]} but the URDF has {list(asset.links)[:6]}; "
                        "check the URDF for duplicate link names")
    worst = max(np.abs(sapien_poses[k] - poses[k]).max() for k in poses)
    if worst > POSE_AGREEMENT_TOL:
        raise RuntimeError(f"SAPIEN's link poses differ from the URDF's kinematics by {worst:.2e}; "
                           "this is a bug in sim_capture, please report it with the asset")
    return StateScene(name, qpos, T_root, poses, gt.group_meshes(link_meshes, poses, groups, moving))


def _pose_both_states(cfg: CaptureConfig, renderer, asset: Asset, states, groups, moving):
    """GT meshes, misalignment and camera rigs of both states: (start, end, object size, T_world_root_end)."""
    link_meshes = gt.link_meshes(asset)
    start = _pose_state(renderer, asset, "start", states, np.eye(4), link_meshes, groups, moving)
    lo, hi = gt.whole_bounds(start.meshes)
    size = float(np.max(hi - lo))
    P = misalignment(cfg, (lo + hi) / 2, size)
    end = _pose_state(renderer, asset, "end", states, P, link_meshes, groups, moving)
    for k, st in enumerate((start, end)):
        b_lo, b_hi = gt.whole_bounds(st.meshes)
        rng = np.random.default_rng([cfg.seed, 2000 + k])
        st.rig = make_rig(b_lo, b_hi, cfg.views, cfg.resolution, cfg.fov_deg, rng)
        if st.rig.far / 2.0 > MAX_DEPTH_UNITS:
            raise UserError(f"the object is {size:.3g} units large: its depth would overflow the 16-bit depth "
                            f"PNG (max {MAX_DEPTH_UNITS:g} units at 0.001 units per step); rescale the asset "
                            "to about 1 unit")
    return start, end, size, P


def capture(cfg: CaptureConfig, renderer=None) -> Path:
    """Render the two states and write the capture folder; returns its path."""
    t0 = time.perf_counter()
    validate_config(cfg)
    check_output_dir(cfg.output, cfg.overwrite)
    src = resolve_source(cfg.source)
    asset = load_asset(src.asset_dir)
    states = choose_states(asset, cfg.seed, src.default_state, cfg.joints, cfg.states or None)
    moving = [n for n, s in states.items() if s.moving]
    if renderer is None:
        from .renderer import shared_renderer

        renderer = shared_renderer()
    renderer.load(asset.urdf_path)
    t_load = time.perf_counter()

    groups = gt.link_groups(asset, moving)
    start, end, size, P = _pose_both_states(cfg, renderer, asset, states, groups, moving)
    metres_per_unit = 1.0 if cfg.object_size_m is None else cfg.object_size_m / size
    t_gt = time.perf_counter()

    with atomic_output_dir(cfg.output, cfg.overwrite) as tmp:
        render_t, sheet_rows = _render_states(cfg, renderer, asset, (start, end), tmp, metres_per_unit)
        t_render = time.perf_counter()
        joints = gt.joints_world(asset, states, start.poses)
        global_motion = np.linalg.inv(P)
        mesh_paths = {st.name: gt.write_meshes(tmp / "gt" / "meshes", st.name, st.meshes) for st in (start, end)}
        gt.write_gt_json(tmp / "gt", gt.gt_record(asset, joints, states, moving, groups, mesh_paths, global_motion),
                         gt.trans_record(joints, moving, global_motion, cfg.source), gt.link_ids(asset))
        if cfg.contact_sheet:
            write_contact_sheet(tmp / "contact_sheet.png", sheet_rows)
        timings = {"load_s": t_load - t0, "ground_truth_s": t_gt - t_load, **render_t,
                   "gt_files_s": time.perf_counter() - t_render, "total_s": time.perf_counter() - t0}
        write_json(tmp / "capture.json", _capture_meta(cfg, src, asset, states, moving, size, metres_per_unit,
                                                       P, start.rig, renderer, timings))
    return Path(cfg.output)


def _render_states(cfg: CaptureConfig, renderer, asset: Asset, scenes, out: Path, metres_per_unit: float):
    """Render and write every view of both states; returns (seconds, contact-sheet rows)."""
    from tqdm import tqdm

    ids = gt.link_ids(asset)
    lut = gt.entity_lookup(renderer.link_entity_ids(), ids)
    sheet_idx = set(np.linspace(0, cfg.views - 1, min(CONTACT_SHEET_VIEWS, cfg.views)).round().astype(int).tolist())
    rows: dict[str, list] = {}
    t = time.perf_counter()
    t_first = None  # the first picture of a process includes shader compilation: timed apart
    bar = tqdm(total=2 * cfg.views, desc="capture", unit="view", disable=not cfg.progress, leave=False)
    # PNG encoding runs in threads (zlib releases the GIL) while the next view renders.
    with ThreadPoolExecutor(max_workers=2) as pool:
        pending: deque = deque()
        for k, st in enumerate(scenes):
            d = out / st.name
            for sub in ("rgb", "depth", "mask"):
                (d / sub).mkdir(parents=True, exist_ok=True)
            (out / "gt" / "seg" / st.name).mkdir(parents=True, exist_ok=True)
            renderer.set_state(st.qpos, st.T_world_root)
            cam = renderer.camera(cfg.resolution, cfg.resolution, np.deg2rad(cfg.fov_deg), st.rig.near, st.rig.far)
            noise_rng = np.random.default_rng([cfg.seed, 3000 + k])
            rows[st.name] = []
            for i, T in enumerate(st.rig.poses):
                v = renderer.render(cam, T)
                if t_first is None:
                    t_first = time.perf_counter()
                depth = v.depth
                if cfg.depth_noise_mm > 0:
                    depth = depth_noise.apply_depth_noise(depth * metres_per_unit, v.points_cam_gl * metres_per_unit,
                                                          cfg.depth_noise_mm, noise_rng) / metres_per_unit
                link_id = gt.link_id_image(v.entity_id, lut)
                pending.append(pool.submit(_write_view, out, st.name, i, v.rgb, depth, v.mask, link_id))
                while len(pending) > MAX_PENDING_WRITES:  # bound memory when writing lags behind
                    pending.popleft().result()
                if i in sheet_idx:
                    rows[st.name].append((i, v.rgb, depth, v.mask))
                bar.update(1)
            save_transforms(d, cfg.resolution, cfg.resolution, st.rig.K_cv, st.rig.poses, with_masks=True)
        for f in pending:
            f.result()  # re-raise any write error
    bar.close()
    t_end = time.perf_counter()
    return {"render_and_write_s": t_end - t, "first_view_s": t_first - t,
            "views_per_second": (2 * cfg.views - 1) / (t_end - t_first) if cfg.views > 1 else None}, rows


def _write_view(out: Path, state: str, i: int, rgb: np.ndarray, depth: np.ndarray, mask: np.ndarray,
                link_id: np.ndarray) -> None:
    """rgb (H, W, 3) uint8, depth (H, W) world units, mask (H, W) bool, link_id (H, W) uint16."""
    import cv2

    d = out / state
    name = f"{i:04d}.png"
    fast = [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION]
    cv2.imwrite(str(d / "rgb" / name), rgb[..., ::-1], fast)
    save_depth_png(d / "depth" / name, depth)
    cv2.imwrite(str(d / "mask" / name), mask.astype(np.uint8) * 255, fast)
    cv2.imwrite(str(out / "gt" / "seg" / state / name), link_id.astype(np.uint16), fast)


def _capture_meta(cfg, src: Source, asset: Asset, states, moving, size, metres_per_unit, P, rig, renderer,
                  timings) -> dict:
    opts = asdict(cfg)
    opts["output"] = str(cfg.output)
    return {
        "tool": "iaao-twin capture", "version": __version__,
        "asset": str(Path(src.asset_dir).resolve()), "asset_name": asset.name, "scene": src.scene,
        "seed": cfg.seed,
        "states": {name: {"start": s.start, "end": s.end, "moving": s.moving} for name, s in states.items()},
        "moving_joints": moving,
        "options": opts,
        "views_per_state": cfg.views, "resolution": cfg.resolution, "fov_deg": cfg.fov_deg,
        "object_size_units": size, "object_size_m": cfg.object_size_m if cfg.object_size_m else size,
        "metres_per_unit": metres_per_unit,
        "camera_distance_units": rig.distance,
        "misalign": {"enabled": cfg.misalign_deg is not None, "max_deg": cfg.misalign_deg,
                     "max_translation_fraction": cfg.misalign_translation,
                     "T_world_root_end": np.asarray(P).tolist()},
        "depth_noise": depth_noise.describe(cfg.depth_noise_mm),
        "depth_units": "depth PNG = world (object) units x 1000; metres = units x metres_per_unit",
        "renderer": {"engine": "sapien", "vulkan": renderer.device_name},
        "timings": timings,
        "views_per_second": timings["views_per_second"],
    }


def summary(capture_dir: Path) -> str:
    """A one-paragraph description of a capture folder (printed by the CLI)."""
    from iaao_twin.fsutil import read_json

    m = read_json(Path(capture_dir) / "capture.json", "capture file")
    g = read_json(Path(capture_dir) / "gt" / "gt.json", "ground-truth file")
    moving = [j for j in g["joints"] if j["moving"]]
    jtxt = "; ".join(
        f"{j['name']} ({j['type']}{', ' + j['label'] if j.get('label') else ''}) "
        f"{j['value_start']:.3f} -> {j['value_end']:.3f} {'rad' if j['type'] == 'revolute' else 'units'}"
        for j in moving[:6]) + (f"; and {len(moving) - 6} more" if len(moving) > 6 else "")
    mis = (f" The object moved between the states (misalign up to {m['misalign']['max_deg']:g} deg)."
           if m["misalign"]["enabled"] else "")
    noise = (f" Depth noise {m['depth_noise']['sigma_mm_at_1m']:g} mm at 1 m" if m["depth_noise"]["enabled"]
             else " Exact depth")
    return (f"Captured {m['asset_name']} ({m['scene'] or m['asset']}) in 2 states x {m['views_per_state']} views at "
            f"{m['resolution']}x{m['resolution']} px into {Path(capture_dir)}: {len(moving)} of {len(g['joints'])} "
            f"movable joints move: {jtxt}.{mis}{noise}; object size {m['object_size_m']:.3g} m "
            f"({m['metres_per_unit']:.3g} m per unit), camera distance {m['camera_distance_units']:.3g} units. "
            f"Rendered with {m['renderer']['vulkan']}{_speed(m)}, {m['timings']['total_s']:.1f} s in all. "
            "Ground truth in gt/, overview in contact_sheet.png.")


def _speed(m: dict) -> str:
    vps = m.get("views_per_second")
    return f" at {vps:.1f} views/s after a first view of {m['timings']['first_view_s']:.1f} s" if vps else ""
