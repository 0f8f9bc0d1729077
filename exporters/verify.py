"""The verify stage: load checks, kinematics, joint sweeps, closed-loop depth/mask agreement with the
capture, and (when the capture has gt/) part motions against the ground truth. Writes TWIN/verify.json
and TWIN/verify_depth_residual.png.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from iaao_twin import __version__
from iaao_twin.errors import UserError
from iaao_twin.evaluate import load_mesh, match_joints
from iaao_twin.fsutil import read_json, write_json
from iaao_twin.joints import Joint
from iaao_twin.metrics import allowed_missing
from iaao_twin.twin_format import load_twin

from .settings import VerifyConfig

KINEMATICS_TOL_REL = 1e-5  # FK pose error (translation) below 1e-5 x object diagonal passes
KINEMATICS_TOL_DEG = 1e-3
GT_ROTATION_TOL_DEG = 1.0  # part motion vs ground truth: rotation error below 1 degree ...
GT_TRANSLATION_TOL_REL = 0.01  # ... and part-centroid error below 1% of the object diagonal




def _rot_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(R).as_rotvec())))


def _pose_error(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    return float(np.linalg.norm(A[:3, 3] - B[:3, 3])), _rot_deg(A[:3, :3] @ B[:3, :3].T)


def expected_link_poses(twin, meta: dict, state: str) -> dict[str, np.ndarray]:
    """World pose of every link in `state` from the twin itself (start poses moved by joint motions)."""
    start = {k: np.asarray(v) for k, v in meta["T_world_link_start"].items()}
    if state == "start":
        return start
    joint_of_child = {j.child: j for j in twin.joints}
    return {link: chain_motion(joint_of_child, part_id) @ start[link] for part_id, link in meta["parts"].items()}


def chain_motion(joint_of_child: dict[str, Joint], part: str) -> np.ndarray:
    """(4, 4) start -> end world motion of `part` through every joint above it (joint_of_child: child
    part -> its joint); root-most motion last: X_end = M_root ... M_own X_start."""
    M, cur = np.eye(4), part
    while cur in joint_of_child:
        M = joint_of_child[cur].motion() @ M
        cur = joint_of_child[cur].parent
    return M


def mujoco_state(m, state: str):
    import mujoco

    d = mujoco.MjData(m)
    names = [m.key(k).name for k in range(m.nkey)]
    if state in names:
        mujoco.mj_resetDataKeyframe(m, d, names.index(state))
    mujoco.mj_forward(m, d)
    return d


def body_pose(m, d, name: str) -> np.ndarray:
    b = m.body(name).id
    T = np.eye(4)
    T[:3, :3] = d.xmat[b].reshape(3, 3)
    T[:3, 3] = d.xpos[b]
    return T


def check_load_and_kinematics(twin_dir: Path, twin, meta: dict) -> tuple[dict, dict, object]:
    """yourdfpy loads the URDF, MuJoCo compiles model.xml and scene.xml and steps without warnings;
    yourdfpy and MuJoCo forward kinematics at the start and end values match the twin's part poses."""
    import mujoco
    import yourdfpy

    load: dict = {}
    try:
        u = yourdfpy.URDF.load(str(twin_dir / "urdf" / "model.urdf"), build_scene_graph=True, load_meshes=True)
        load["urdf_yourdfpy"] = True
    except Exception as e:  # report, do not crash: this is the finding
        u, load["urdf_yourdfpy"], load["urdf_error"] = None, False, str(e)
    try:
        m = mujoco.MjModel.from_xml_path(str(twin_dir / "mjcf" / "model.xml"))
        scene = mujoco.MjModel.from_xml_path(str(twin_dir / "mjcf" / "scene.xml"))
    except ValueError as e:  # MuJoCo's compile errors
        raise UserError(f"{twin_dir / 'mjcf'} does not load in MuJoCo ({str(e).splitlines()[0]}); "
                        f"re-run `iaao-twin export {twin_dir} --overwrite`") from e
    d = mujoco.MjData(scene)
    if scene.nkey:
        mujoco.mj_resetDataKeyframe(scene, d, 0)
    for _ in range(200):
        mujoco.mj_step(scene, d)
    load["mjcf"], load["scene"] = True, True
    load["scene_step_warnings"] = int(sum(w.number for w in d.warning))
    load["pass"] = bool(load["urdf_yourdfpy"] and load["scene_step_warnings"] == 0)
    extent = _extent(m)
    kin: dict = {"states": {}}
    for state in ("start", "end"):
        exp = expected_link_poses(twin, meta, state)
        d_s = mujoco_state(m, state)
        errs = {"mujoco": [], "yourdfpy": []}
        if u is not None:
            values = {meta["joints"][j.name]: (j.value_start if state == "start" else j.value_end)
                      for j in twin.joints}
            u.update_cfg(values)
        for link, T in exp.items():
            errs["mujoco"].append(_pose_error(body_pose(m, d_s, link), T))
            if u is not None:
                errs["yourdfpy"].append(_pose_error(u.get_transform(link, u.base_link), T))
        kin["states"][state] = {k: {"max_translation": max((e[0] for e in v), default=0.0),
                                    "max_rotation_deg": max((e[1] for e in v), default=0.0)}
                                for k, v in errs.items() if v}
    kin["translation_tolerance"] = KINEMATICS_TOL_REL * extent
    kin["rotation_tolerance_deg"] = KINEMATICS_TOL_DEG
    kin["pass"] = all(f["max_translation"] <= kin["translation_tolerance"]
                      and f["max_rotation_deg"] <= KINEMATICS_TOL_DEG
                      for s in kin["states"].values() for f in s.values()) and u is not None
    return load, kin, m


def _extent(m) -> float:
    from .sweep import model_extent

    return model_extent(m, mujoco_state(m, "start"))


def _axis_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = abs(float(np.dot(a, b)) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def urdf_motions(capture_dir: Path, gt_joints: list[Joint]) -> dict[str, np.ndarray]:
    """Start -> end world motion of each GT joint's child link from the asset URDF (yourdfpy FK at the
    captured joint values of capture.json); empty when the asset is not available."""
    import yourdfpy

    meta_path = capture_dir / "capture.json"
    if not meta_path.is_file():
        return {}
    meta = read_json(meta_path, "capture file")
    urdf = Path(str(meta.get("asset", ""))) / "mobility.urdf"
    states = meta.get("states", {})
    if not urdf.is_file() or not states:
        return {}
    u = yourdfpy.URDF.load(str(urdf), build_scene_graph=True, load_meshes=False)
    out = {}
    poses = {}
    for which in ("start", "end"):
        u.update_cfg({k: float(v[which]) for k, v in states.items() if k in u.joint_map})
        poses[which] = {g.name: u.get_transform(g.child, u.base_link) for g in gt_joints if g.child in u.link_map}
    for name in poses["start"]:
        out[name] = poses["end"][name] @ np.linalg.inv(poses["start"][name])
    return out


def compare_ground_truth(twin_dir: Path, twin, meta: dict, m, gt_path: Path, extent: float) -> dict:
    """Match twin joints to moving GT joints (same type, least summed axis, pivot and motion errors, as
    `iaao-twin evaluate` does) and compare each child part's
    start -> end motion in the exported model with the GT motion, at the part's centroid. The GT motion
    comes from the asset URDF articulated to the captured values when the asset is at hand (its frame is
    the capture's start-state world), else from gt.json."""
    import trimesh

    gt = read_json(gt_path, "ground-truth file")
    gt_records = [jd for jd in gt.get("joints", []) if jd.get("moving", True)]
    gt_joints = [Joint.from_dict(jd) for jd in gt_records]
    from_urdf = urdf_motions(gt_path.parent.parent, gt_joints)
    # a GT joint's child moves with its parent link's joints too (a screw: a turn on a slide's helper link)
    by_child = {g.child: g for g in gt_joints}
    gt_world = {g.name: chain_motion(by_child, g.child) for g in gt_joints}
    # the asset's frame is the capture's world only without re-placement or scaling: check, else gt.json
    urdf_vs_json = {g.name: float(np.abs(from_urdf[g.name] - gt_world[g.name]).max()) for g in gt_joints
                    if g.name in from_urdf}
    from_urdf = {k: v for k, v in from_urdf.items() if urdf_vs_json[k] < 1e-6}
    d0, d1 = mujoco_state(m, "start"), mujoco_state(m, "end")
    # the pairing `iaao-twin evaluate` uses (axis, pivot and motion together): by axis alone, 45940's two
    # doors with parallel hinges were paired with each other's GT joint and failed by their 17-degree
    # difference
    pairs, missing, extra = match_joints(twin.joints, gt_joints)
    rows = []
    for p, q in pairs:
        j, g = twin.joints[p], gt_joints[q]
        tj, gj = j.name, g.name
        link = meta["parts"][j.child]
        M_model = body_pose(m, d1, link) @ np.linalg.inv(body_pose(m, d0, link))
        M_gt = from_urdf.get(g.name, gt_world[g.name])
        mesh = twin_dir / twin.geometry_part(j.child).mesh  # a screw's helper link: the part it carries
        centroid = np.asarray(trimesh.load(mesh, force="mesh").vertices).mean(axis=0)
        c_model = M_model[:3, :3] @ centroid + M_model[:3, 3]
        c_gt = M_gt[:3, :3] @ centroid + M_gt[:3, 3]
        rot = _rot_deg(M_model[:3, :3] @ M_gt[:3, :3].T)
        trans = float(np.linalg.norm(c_model - c_gt))
        rows.append({"joint": tj, "gt_joint": gj, "gt_source": "asset URDF" if g.name in from_urdf else "gt.json",
                     "gt_json_vs_urdf_max_abs": urdf_vs_json.get(g.name),
                     "axis_angle_deg": _axis_angle_deg(j.direction, g.direction),
                     "rotation_error_deg": rot, "centroid_error": trans,
                     "pass": bool(rot <= GT_ROTATION_TOL_DEG and trans <= GT_TRANSLATION_TOL_REL * extent)})
    # a part that moves at most 5 degrees or 2 % of the object (a button), or whose motion maps it onto
    # itself (a wheel spinning), may go undetected: it is listed, and only another missing part fails
    def part_mesh(q: int):
        path = gt_path.parent / gt_records[q].get("mesh_start", "")
        return load_mesh(path) if gt_records[q].get("mesh_start") and path.is_file() else None

    allowed = {q: allowed_missing(gt_joints[q], lambda q=q: part_mesh(q), extent) for q in missing}
    missing = [q for q in missing if allowed[q] is None]
    return {"rotation_tolerance_deg": GT_ROTATION_TOL_DEG,
            "centroid_tolerance": GT_TRANSLATION_TOL_REL * extent, "joints": rows,
            "missing_gt_joints": [gt_joints[q].name for q in missing],
            "allowed_missing_gt_joints": {gt_joints[q].name: why for q, why in allowed.items() if why},
            "extra_twin_joints": [twin.joints[p].name for p in extra],
            "pass": all(r["pass"] for r in rows) and not missing and not extra}


def _write_json_atomic(path: Path, data: dict) -> None:
    fd, tmp = tempfile.mkstemp(prefix=".verify-", suffix=".json", dir=path.parent)
    os.close(fd)
    write_json(Path(tmp), data)
    os.replace(tmp, path)


def verify(cfg: VerifyConfig) -> dict:
    """Run every check, write TWIN/verify.json (+ the residual PNG with --capture); returns the dict."""
    from .render_mujoco import ensure_gl_backend

    ensure_gl_backend()
    from iaao_twin.capture_format import load_capture

    from .closed_loop import closed_loop, residual_png
    from .sweep import sweep_model

    twin_dir = Path(cfg.twin)
    twin = load_twin(twin_dir)
    meta_path = twin_dir / "mjcf" / "export.json"
    if not meta_path.is_file() or not (twin_dir / "urdf" / "model.urdf").is_file():
        raise UserError(f"{twin_dir} has no export; run `iaao-twin export {twin_dir}` first")
    meta = read_json(meta_path, "export record")
    capture = load_capture(Path(cfg.capture)) if cfg.capture is not None else None
    if cfg.views < 0:
        raise UserError(f"--views must be 0 (all) or positive, got {cfg.views}")
    load, kin, m = check_load_and_kinematics(twin_dir, twin, meta)
    extent = _extent(m)
    report: dict = {"version": __version__, "twin": str(twin_dir.absolute()), "object_extent": extent,
                    "load": load, "kinematics": kin, "sweep": sweep_model(twin_dir / "mjcf" / "model.xml")}
    if capture is not None:
        qpos = {s: mujoco_state(m, s).qpos.copy() for s in ("start", "end")}
        body_to_part = {link: part for part, link in meta["parts"].items()}
        cl, comps = closed_loop(twin_dir / "mjcf" / "model.xml", capture, qpos, twin.global_motion, body_to_part,
                                extent, cfg.views)
        cl["capture"] = str(Path(cfg.capture).absolute())
        png = twin_dir / "verify_depth_residual.png"
        residual_png(png, comps, cl["depth_mae_tolerance"])
        cl["residual_png"] = png.name
        report["closed_loop"] = cl
        gt_path = Path(cfg.capture) / "gt" / "gt.json"
        if gt_path.is_file():
            report["ground_truth"] = compare_ground_truth(twin_dir, twin, meta, m, gt_path, extent)
    checks = [k for k in ("load", "kinematics", "sweep", "closed_loop", "ground_truth") if k in report]
    report["checks"] = {k: bool(report[k]["pass"]) for k in checks}
    report["pass"] = all(report["checks"].values())
    _write_json_atomic(twin_dir / "verify.json", report)
    return report
