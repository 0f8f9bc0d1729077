"""PartNet-Mobility folder (mobility.urdf) -> Robot model, keeping the URDF's own frames and names.

Visuals may be meshes (OBJ with materials), boxes, cylinders or spheres; joints revolute, continuous,
prismatic or fixed; links without geometry (helper links) are kept. Each link's visuals, merged in the
link frame, are what gets decomposed into its collision hulls.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from iaao_twin.errors import UserError

from .from_twin import mean_rgba
from .robot_model import (BoxGeom, CylinderGeom, Link, MeshGeom, Robot, RobotJoint, Shape, SphereGeom,
                          safe_name)


def _resolve(root: Path, filename: str) -> Path:
    name = filename.replace("package://", "").replace("file://", "")
    p = Path(name)
    return p if p.is_absolute() else root / p


def _load_visual_mesh(root: Path, geom, link_name: str) -> trimesh.Trimesh:
    path = _resolve(root, geom.filename)
    if not path.is_file():
        raise UserError(f"link {link_name}: mesh {path} is missing; restore the asset folder")
    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as e:  # trimesh raises many types for broken files
        raise UserError(f"link {link_name}: mesh {path} cannot be read ({e}); restore the asset folder") from e
    if geom.scale is not None:
        mesh.apply_scale(np.broadcast_to(np.asarray(geom.scale, dtype=float), (3,)))
    return mesh


def _shape_and_mesh(root: Path, visual, link_name: str, mesh_name: str) -> tuple[Shape, trimesh.Trimesh]:
    """The Shape for one URDF visual and its geometry as a mesh in the link frame."""
    T = np.eye(4) if visual.origin is None else np.asarray(visual.origin, dtype=float)
    g = visual.geometry
    if g.mesh is not None:
        mesh = _load_visual_mesh(root, g.mesh, link_name)
        shape = Shape(MeshGeom(mesh_name, mesh), T, mean_rgba(mesh))
        as_mesh = mesh
    elif g.box is not None:
        shape = Shape(BoxGeom(np.asarray(g.box.size, dtype=float)), T)
        as_mesh = trimesh.creation.box(extents=g.box.size)
    elif g.cylinder is not None:
        shape = Shape(CylinderGeom(float(g.cylinder.radius), float(g.cylinder.length)), T)
        as_mesh = trimesh.creation.cylinder(radius=g.cylinder.radius, height=g.cylinder.length)
    elif g.sphere is not None:
        shape = Shape(SphereGeom(float(g.sphere.radius)), T)
        as_mesh = trimesh.creation.icosphere(radius=g.sphere.radius)
    else:
        raise UserError(f"link {link_name}: a visual has no geometry; fix the URDF")
    if visual.material is not None and visual.material.color is not None:
        shape.rgba = tuple(float(c) for c in visual.material.color.rgba)
    world = as_mesh.copy()
    world.apply_transform(T)
    return shape, trimesh.Trimesh(world.vertices, world.faces, process=False)


def robot_from_urdf(asset: Path) -> tuple[Robot, dict[str, trimesh.Trimesh | None], list[str]]:
    """Read ASSET/mobility.urdf (or ASSET itself when it is a .urdf file).

    Returns (robot, merged link-frame mesh per link name (None without geometry), notes).
    """
    import yourdfpy

    asset = Path(asset)
    urdf_path = asset if asset.suffix == ".urdf" else asset / "mobility.urdf"
    if not urdf_path.is_file():
        raise UserError(f"{urdf_path} not found; pass a PartNet-Mobility folder with mobility.urdf")
    try:
        u = yourdfpy.URDF.load(str(urdf_path), build_scene_graph=False, load_meshes=False)
    except Exception as e:  # lxml / yourdfpy parse errors
        raise UserError(f"{urdf_path} is not a valid URDF ({e}); fix or re-download the asset") from e
    root = urdf_path.parent
    taken: set[str] = set()
    links, link_meshes, notes = [], {}, []
    for lk in u.robot.links:
        link = Link(name=lk.name)
        pieces = []
        stem = safe_name(lk.name, taken)
        for i, vis in enumerate(lk.visuals):
            shape, mesh = _shape_and_mesh(root, vis, lk.name, f"{stem}_v{i}")
            link.visuals.append(shape)
            pieces.append(mesh)
        links.append(link)
        link_meshes[lk.name] = trimesh.util.concatenate(pieces) if pieces else None
    joints = []
    for j in u.robot.joints:
        if j.type not in ("revolute", "continuous", "prismatic", "fixed"):
            raise UserError(f"joint {j.name} has type {j.type}; only revolute, continuous, prismatic and "
                            "fixed joints can be exported")
        axis = np.asarray(j.axis if j.axis is not None else [1.0, 0.0, 0.0], dtype=float)
        if j.type != "fixed" and np.linalg.norm(axis) < 1e-9:
            raise UserError(f"joint {j.name} has a zero axis; fix the URDF")
        limit = None
        if j.type in ("revolute", "prismatic"):
            if j.limit is None or j.limit.lower is None or j.limit.upper is None:
                raise UserError(f"joint {j.name} ({j.type}) has no limits; add <limit lower upper> to the URDF")
            limit = (float(j.limit.lower), float(j.limit.upper))
        joints.append(RobotJoint(
            name=j.name, type=j.type, parent=j.parent, child=j.child,
            origin=np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=float),
            axis=axis / max(np.linalg.norm(axis), 1e-12), limit=limit,
            damping=float(j.dynamics.damping or 0.0) if j.dynamics is not None else 0.0,
            friction=float(j.dynamics.friction or 0.0) if j.dynamics is not None else 0.0))
    rest = {j.name: float(np.clip(0.0, *j.limit)) if j.limit else 0.0 for j in joints if j.type != "fixed"}
    robot = Robot(name=safe_name(u.robot.name or asset.name, set()), links=links, joints=joints,
                  keyframes={"rest": rest})
    errors = robot.validate()
    if errors:
        raise UserError(f"{urdf_path}: {errors[0]}; fix the URDF")
    if not robot.movable_joints:
        notes.append("the asset has no movable joint")
    return robot, link_meshes, notes
