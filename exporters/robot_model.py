"""A plain-data model of an articulated robot, apart from any XML: what the URDF and MJCF writers share.

Frames follow URDF: a joint's `origin` is the pose of the joint frame in the parent link frame at joint
value 0; the child link frame is the joint frame moved by the joint value (rotation about / translation
along `axis`, a unit vector in the joint frame). Geometry lives in the link frame. Meshes are held as
trimesh objects with a unique `name`; each writer writes its own mesh files.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import trimesh

from iaao_twin.joints import joint_transform

RobotJointType = Literal["revolute", "continuous", "prismatic", "fixed"]


@dataclass
class MeshGeom:
    name: str  # unique in the robot; becomes the file stem and the MJCF asset name
    mesh: trimesh.Trimesh  # vertices in the geometry frame


@dataclass
class BoxGeom:
    size: np.ndarray  # (3,) full edge lengths


@dataclass
class CylinderGeom:
    radius: float
    length: float  # along the local z axis


@dataclass
class SphereGeom:
    radius: float


Geometry = MeshGeom | BoxGeom | CylinderGeom | SphereGeom


@dataclass
class Shape:
    geometry: Geometry
    origin: np.ndarray = field(default_factory=lambda: np.eye(4))  # (4, 4) geometry frame in the link frame
    rgba: tuple[float, float, float, float] = (0.7, 0.7, 0.7, 1.0)


@dataclass
class Inertial:
    mass: float  # kg
    com: np.ndarray  # (3,) centre of mass in the link frame
    inertia: np.ndarray  # (3, 3) about the centre of mass, axes of the link frame


@dataclass
class Link:
    name: str
    visuals: list[Shape] = field(default_factory=list)
    collisions: list[Shape] = field(default_factory=list)
    inertial: Inertial | None = None


@dataclass
class RobotJoint:
    name: str
    type: RobotJointType
    parent: str
    child: str
    origin: np.ndarray  # (4, 4) joint frame in the parent link frame at value 0
    axis: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))  # (3,) unit, joint frame
    limit: tuple[float, float] | None = None  # rad or m; None for continuous and fixed
    damping: float = 0.0
    friction: float = 0.0


@dataclass
class Robot:
    name: str
    links: list[Link]
    joints: list[RobotJoint]
    keyframes: dict[str, dict[str, float]] = field(default_factory=dict)  # key name -> joint -> value

    def link(self, name: str) -> Link:
        return next(lk for lk in self.links if lk.name == name)

    @property
    def root(self) -> str:
        children = {j.child for j in self.joints}
        return next(lk.name for lk in self.links if lk.name not in children)

    @property
    def movable_joints(self) -> list[RobotJoint]:
        return [j for j in self.joints if j.type != "fixed"]

    def children(self, link: str) -> list[RobotJoint]:
        return [j for j in self.joints if j.parent == link]

    def validate(self) -> list[str]:
        """Every structural problem found (empty list = valid tree)."""
        errors = []
        names = [lk.name for lk in self.links]
        if len(set(names)) != len(names):
            errors.append("link names are not unique")
        if len({j.name for j in self.joints}) != len(self.joints):
            errors.append("joint names are not unique")
        known = set(names)
        seen_child = set()
        for j in self.joints:
            for end in (j.parent, j.child):
                if end not in known:
                    errors.append(f"joint {j.name} refers to unknown link {end!r}")
            if j.child in seen_child:
                errors.append(f"link {j.child} has two parent joints")
            seen_child.add(j.child)
            if j.type != "fixed" and not np.isclose(np.linalg.norm(j.axis), 1.0, atol=1e-6):
                errors.append(f"joint {j.name} axis is not a unit vector")
            if j.type in ("revolute", "prismatic") and j.limit is None:
                errors.append(f"joint {j.name} ({j.type}) needs a limit")
            if j.limit is not None and not j.limit[0] <= j.limit[1]:
                errors.append(f"joint {j.name} lower limit exceeds upper limit")
        if len(known - seen_child) != 1:
            errors.append(f"the links must form one tree with one root, roots: {sorted(known - seen_child)}")
        mesh_names = [s.geometry.name for lk in self.links for s in lk.visuals + lk.collisions
                      if isinstance(s.geometry, MeshGeom)]
        if len(set(mesh_names)) != len(mesh_names):
            errors.append("mesh names are not unique")
        return errors

    def ordered_joints(self) -> list[RobotJoint]:
        """Joints parent-before-child (depth-first from the root)."""
        out, stack = [], [self.root]
        while stack:
            link = stack.pop()
            kids = self.children(link)
            out.extend(kids)
            stack.extend(j.child for j in reversed(kids))
        return out


def joint_motion(j: RobotJoint, q: float) -> np.ndarray:
    """(4, 4) child link frame in the joint frame at value q."""
    if j.type == "fixed":
        return np.eye(4)
    return joint_transform("prismatic" if j.type == "prismatic" else "revolute", np.zeros(3), j.axis, q)


def forward_kinematics(robot: Robot, q: dict[str, float] | None = None) -> dict[str, np.ndarray]:
    """World pose (4, 4) of every link, root at the identity; joints missing from q are at 0."""
    q = q or {}
    poses = {robot.root: np.eye(4)}
    for j in robot.ordered_joints():
        poses[j.child] = poses[j.parent] @ j.origin @ joint_motion(j, float(q.get(j.name, 0.0)))
    return poses


def subtree_links(robot: Robot, link: str) -> list[str]:
    """`link` and every link below it."""
    out, stack = [], [link]
    while stack:
        lk = stack.pop()
        out.append(lk)
        stack.extend(j.child for j in robot.children(lk))
    return out


def effective_inertia(robot: Robot, joint: RobotJoint, q: dict[str, float] | None = None) -> float:
    """Inertia (kg m^2, revolute) or mass (kg, prismatic) that the joint moves, at configuration q.

    Sums the subtree's link inertials with the parallel-axis theorem about the joint's axis line.
    """
    poses = forward_kinematics(robot, q)
    T_joint = poses[joint.parent] @ joint.origin
    axis_w = T_joint[:3, :3] @ joint.axis
    point_w = T_joint[:3, 3]
    total = 0.0
    for name in subtree_links(robot, joint.child):
        inert = robot.link(name).inertial
        if inert is None:
            continue
        if joint.type == "prismatic":
            total += inert.mass
            continue
        R = poses[name][:3, :3]
        com_w = poses[name][:3, :3] @ inert.com + poses[name][:3, 3]
        r = com_w - point_w
        r_perp = r - axis_w * np.dot(r, axis_w)
        total += float(axis_w @ (R @ inert.inertia @ R.T) @ axis_w) + inert.mass * float(r_perp @ r_perp)
    return total


def safe_name(text: str, taken: set[str]) -> str:
    """A name usable in URDF/MJCF and as a file stem ([A-Za-z0-9_]), made unique against `taken`."""
    base = re.sub(r"[^A-Za-z0-9_]+", "_", str(text)).strip("_") or "part"
    if base[0].isdigit():
        base = "p" + base
    name, k = base, 1
    while name in taken:
        name = f"{base}_{k}"
        k += 1
    taken.add(name)
    return name
