"""Twin folder -> Robot model (one link per part), with checks that reject bad twins up front.

Convention (documented in docs/readme/export.md): joint values are the twin's own values, so the model
at joint values `value_start` is the captured start state and at `value_end` the end state. Each child
link's frame is world-aligned and sits at its joint's axis origin in the start state; the base link frame
is the start-state world frame. The joint origin therefore undoes the start value:
T_parent_joint = T_world_parent(start)^-1 @ Trans(o) @ Motion(value_start)^-1, and the axis in the joint
frame equals the world direction.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from iaao_twin.errors import UserError
from iaao_twin.twin_format import Twin, load_twin

from .robot_model import Link, MeshGeom, Robot, RobotJoint, Shape, joint_motion, safe_name

MIN_FACES = 4
MIN_RELATIVE_VOLUME = 1e-6  # convex-hull volume / bbox-diagonal^3 below this = flat or degenerate


@dataclass
class TwinLinks:
    """The twin's parts as links: names, start-state world poses and meshes in the link frame."""

    robot: Robot
    part_to_link: dict[str, str]
    joint_to_robot: dict[str, str]
    T_world_link_start: dict[str, np.ndarray]  # link name -> (4, 4)
    link_meshes: dict[str, trimesh.Trimesh | None]  # link name -> visual mesh in the link frame (None: helper)
    notes: list[str] = field(default_factory=list)


def load_part_mesh(path: Path, part_id: str) -> trimesh.Trimesh:
    """Read a part mesh and reject one that cannot give a collision volume (UserError)."""
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for broken files
        raise UserError(f"part {part_id}: mesh {path} cannot be read ({e}); re-run reconstruct") from e
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) < MIN_FACES:
        n = 0 if not isinstance(mesh, trimesh.Trimesh) else len(mesh.faces)
        raise UserError(f"part {part_id}: mesh {path} has {n} triangles (at least {MIN_FACES} needed); "
                        "re-run reconstruct or remove the part from twin.json")
    if not np.all(np.isfinite(mesh.vertices)):
        raise UserError(f"part {part_id}: mesh {path} has non-finite vertices; re-run reconstruct")
    diag = float(np.linalg.norm(mesh.extents))
    try:
        with np.errstate(all="ignore"):
            hull_volume = float(mesh.convex_hull.volume)
    except Exception:  # qhull fails on flat input
        hull_volume = 0.0
    if diag <= 0 or hull_volume < MIN_RELATIVE_VOLUME * diag**3:
        raise UserError(f"part {part_id}: mesh {path} has zero volume (flat or degenerate); "
                        "re-run reconstruct or remove the part from twin.json")
    return mesh


def _check_tree(twin: Twin) -> None:
    base = twin.base.id
    child_of: dict[str, str] = {}
    for j in twin.joints:
        if j.child == j.parent:
            raise UserError(f"joint {j.name}: parent and child are both {j.child!r}; fix twin.json")
        if j.child == base:
            raise UserError(f"joint {j.name}: the base part {base!r} cannot be a joint's child; fix twin.json")
        if j.child in child_of:
            raise UserError(f"part {j.child} is the child of two joints ({child_of[j.child]}, {j.name}); "
                            "keep one in twin.json")
        child_of[j.child] = j.name
    parent_of = {j.child: j.parent for j in twin.joints}
    for p in parent_of:
        seen, cur = set(), p
        while cur in parent_of:
            if cur in seen:
                raise UserError(f"joints form a loop through part {p}; fix twin.json")
            seen.add(cur)
            cur = parent_of[cur]


def _robot_joint(j, name, parent_link, child_link, T_world_parent, damping, friction, notes) -> RobotJoint:
    if j.limit is None and j.type == "revolute":
        jtype, limit = "continuous", None
    else:
        lo, hi = j.limit if j.limit is not None else (min(j.value_start, j.value_end),
                                                     max(j.value_start, j.value_end))
        lo2, hi2 = min(lo, j.value_start, j.value_end), max(hi, j.value_start, j.value_end)
        if (lo2, hi2) != (lo, hi) or j.limit is None:
            notes.append(f"joint {j.name}: limit widened to [{lo2:.4g}, {hi2:.4g}] to hold the captured values")
        jtype, limit = j.type, (float(lo2), float(hi2))
    rj = RobotJoint(name=name, type=jtype, parent=parent_link, child=child_link, origin=np.eye(4),
                    axis=np.asarray(j.direction, dtype=float), limit=limit, damping=damping, friction=friction)
    T_o = np.eye(4)
    T_o[:3, 3] = j.origin
    rj.origin = np.linalg.inv(T_world_parent) @ T_o @ np.linalg.inv(joint_motion(rj, j.value_start))
    return rj


def twin_to_links(twin_dir: Path, damping: float = 0.0, friction: float = 0.0) -> TwinLinks:
    """Build the robot tree (geometry: visual meshes only; collisions are added by the exporter)."""
    twin_dir = Path(twin_dir)
    twin = load_twin(twin_dir)
    _check_tree(twin)
    taken: set[str] = set()
    part_to_link = {p.id: safe_name(p.label if p.is_base is False and p.label else p.id, taken)
                    for p in sorted(twin.parts, key=lambda p: not p.is_base)}
    meshes = {p.id: load_part_mesh(twin_dir / p.mesh, p.id) for p in twin.parts if p.mesh}
    joint_of_child = {j.child: j for j in twin.joints}
    T_start: dict[str, np.ndarray] = {}
    for p in twin.parts:
        T = np.eye(4)
        if p.id in joint_of_child:
            T[:3, 3] = joint_of_child[p.id].origin
        T_start[p.id] = T
    notes: list[str] = []
    jtaken: set[str] = set()
    joints, joint_to_robot = [], {}
    for j in twin.joints:
        name = safe_name(j.name, jtaken)
        joint_to_robot[j.name] = name
        joints.append(_robot_joint(j, name, part_to_link[j.parent], part_to_link[j.child], T_start[j.parent],
                                   damping, friction, notes))
    base = twin.base.id
    for p in twin.parts:  # parts without a joint are rigidly attached to the base
        if p.id != base and p.id not in joint_of_child:
            name = safe_name(f"{p.id}_fixed", jtaken)
            joints.append(RobotJoint(name=name, type="fixed", parent=part_to_link[base],
                                     child=part_to_link[p.id], origin=T_start[p.id].copy()))
            notes.append(f"part {p.id} has no joint: fixed to the base")
    links, link_meshes = [], {}
    for p in twin.parts:
        lname = part_to_link[p.id]
        if p.id not in meshes:  # a helper link (screw motion): no geometry, the exporter gives it a tiny mass
            link_meshes[lname] = None
            links.append(Link(name=lname))
            continue
        mesh = meshes[p.id].copy()
        mesh.apply_transform(np.linalg.inv(T_start[p.id]))
        link_meshes[lname] = mesh
        links.append(Link(name=lname, visuals=[Shape(MeshGeom(f"{lname}_visual", mesh), rgba=mean_rgba(mesh))]))
    robot = Robot(name=safe_name(twin_dir.absolute().name, set()), links=links, joints=joints,
                  keyframes={"start": {joint_to_robot[j.name]: j.value_start for j in twin.joints},
                             "end": {joint_to_robot[j.name]: j.value_end for j in twin.joints}})
    errors = robot.validate()
    if errors:
        raise UserError(f"{twin_dir / 'twin.json'}: {errors[0]}; fix twin.json")
    return TwinLinks(robot, part_to_link, joint_to_robot, {part_to_link[k]: v for k, v in T_start.items()},
                     link_meshes, notes)


def mean_rgba(mesh: trimesh.Trimesh) -> tuple[float, float, float, float]:
    """Average vertex or face colour of a mesh (0..1), grey when it has none."""
    try:
        colors = None
        if mesh.visual.kind == "vertex":
            colors = mesh.visual.vertex_colors
        elif mesh.visual.kind == "face":
            colors = mesh.visual.face_colors
        elif mesh.visual.kind == "texture":
            colors = mesh.visual.to_color().vertex_colors
        if colors is not None and len(colors):
            c = np.asarray(colors, dtype=float).mean(axis=0) / 255.0
            return (float(c[0]), float(c[1]), float(c[2]), 1.0)
    except Exception:  # odd visuals: colour is cosmetic, fall back to grey
        pass
    return (0.7, 0.7, 0.7, 1.0)
