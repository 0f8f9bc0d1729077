"""Robot model -> URDF (model.urdf + meshes/visual/*.obj, meshes/collision/*.obj)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from lxml import etree
from scipy.spatial.transform import Rotation

from .robot_model import BoxGeom, CylinderGeom, MeshGeom, Robot, Shape, SphereGeom


def fmt(values) -> str:
    """Space-separated numbers with enough digits to round-trip poses to ~1e-12."""
    return " ".join(f"{float(v):.12g}" for v in np.atleast_1d(values))


def origin_element(parent: etree._Element, T: np.ndarray) -> None:
    """<origin xyz rpy> of a (4, 4) pose (URDF rpy = extrinsic x-y-z = scipy 'xyz')."""
    rpy = Rotation.from_matrix(T[:3, :3]).as_euler("xyz")
    etree.SubElement(parent, "origin", xyz=fmt(T[:3, 3]), rpy=fmt(rpy))


def write_mesh(mesh, path: Path, with_color: bool) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    data = mesh.export(file_type="obj", include_color=with_color, include_normals=False, include_texture=False)
    path.write_text(data if isinstance(data, str) else data.decode())


def _geometry(parent: etree._Element, shape: Shape, mesh_dir: str, out: Path, with_color: bool) -> None:
    g = etree.SubElement(parent, "geometry")
    geo = shape.geometry
    if isinstance(geo, MeshGeom):
        rel = f"{mesh_dir}/{geo.name}.obj"
        write_mesh(geo.mesh, out / rel, with_color)
        etree.SubElement(g, "mesh", filename=rel)
    elif isinstance(geo, BoxGeom):
        etree.SubElement(g, "box", size=fmt(geo.size))
    elif isinstance(geo, CylinderGeom):
        etree.SubElement(g, "cylinder", radius=fmt(geo.radius), length=fmt(geo.length))
    elif isinstance(geo, SphereGeom):
        etree.SubElement(g, "sphere", radius=fmt(geo.radius))


def robot_to_urdf_tree(robot: Robot, out: Path) -> etree._Element:
    """Build the <robot> element, writing mesh files under `out`/meshes/."""
    root = etree.Element("robot", name=robot.name)
    for link in robot.links:
        el = etree.SubElement(root, "link", name=link.name)
        if link.inertial is not None:
            inert = etree.SubElement(el, "inertial")
            T = np.eye(4)
            T[:3, 3] = link.inertial.com
            origin_element(inert, T)
            etree.SubElement(inert, "mass", value=fmt(link.inertial.mass))
            I = link.inertial.inertia
            etree.SubElement(inert, "inertia", ixx=fmt(I[0, 0]), ixy=fmt(I[0, 1]), ixz=fmt(I[0, 2]),
                             iyy=fmt(I[1, 1]), iyz=fmt(I[1, 2]), izz=fmt(I[2, 2]))
        for i, shape in enumerate(link.visuals):
            vis = etree.SubElement(el, "visual", name=f"{link.name}_visual_{i}")
            origin_element(vis, shape.origin)
            _geometry(vis, shape, "meshes/visual", out, with_color=True)
            mat = etree.SubElement(vis, "material", name=f"{link.name}_material_{i}")
            etree.SubElement(mat, "color", rgba=fmt(shape.rgba))
        for shape in link.collisions:
            name = shape.geometry.name if isinstance(shape.geometry, MeshGeom) else None
            col = etree.SubElement(el, "collision", **({"name": name} if name else {}))
            origin_element(col, shape.origin)
            _geometry(col, shape, "meshes/collision", out, with_color=False)
    for j in robot.ordered_joints():
        el = etree.SubElement(root, "joint", name=j.name, type=j.type)
        origin_element(el, j.origin)
        etree.SubElement(el, "parent", link=j.parent)
        etree.SubElement(el, "child", link=j.child)
        if j.type == "fixed":
            continue
        etree.SubElement(el, "axis", xyz=fmt(j.axis))
        if j.limit is not None:
            etree.SubElement(el, "limit", lower=fmt(j.limit[0]), upper=fmt(j.limit[1]), effort="1000",
                             velocity="10")
        if j.damping or j.friction:
            etree.SubElement(el, "dynamics", damping=fmt(j.damping), friction=fmt(j.friction))
    return root


def write_urdf(robot: Robot, out: Path) -> Path:
    """Write out/model.urdf and its meshes; returns the URDF path."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tree = robot_to_urdf_tree(robot, out)
    path = out / "model.urdf"
    path.write_bytes(etree.tostring(tree, pretty_print=True, xml_declaration=True, encoding="utf-8"))
    return path
