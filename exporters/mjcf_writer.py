"""Robot model -> native MJCF, Menagerie style: model.xml (compiler, options, defaults, assets, body tree,
contact exclusions, actuators, keyframes) and scene.xml (includes model.xml, adds floor and light).

Visual geoms: class "visual" (group 2, no contact). Collision hulls: class "collision" (group 3), named
<link>_c0, _c1, ... . Every parent/child body pair is excluded from contact, plus every other pair whose
hulls already overlap in the first keyframe (they would jam the joints from the first step on), and every
pair whose hulls only graze, under the model's resolution, as one joint moves (grazing_pairs).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from lxml import etree
from scipy.spatial.transform import Rotation

from .robot_model import BoxGeom, CylinderGeom, MeshGeom, Robot, RobotJoint, Shape, SphereGeom, effective_inertia
from .sweep import PENETRATION_TOL_REL, model_bounds, model_extent
from .urdf_writer import fmt, write_mesh

ACTUATOR_OMEGA = 20.0  # rad/s: natural frequency of each position servo; kp = I * omega^2
ACTUATOR_DAMPING_RATIO = 1.0  # critically damped: kv = 2 * zeta * I * omega
OVERLAP_TOLERANCE = 1e-4  # m: hulls closer than this at rest count as overlapping
# of the extent: hulls touching no deeper as a joint moves graze (grazing_pairs); half of what verify's sweep
# calls a deep contact
GRAZE_TOLERANCE_REL = PENETRATION_TOL_REL / 2


@dataclass
class MjcfOptions:
    actuators: bool = True
    offscreen_size: int = 1024  # offscreen framebuffer (pixels); verify may raise it


def quat_wxyz(T: np.ndarray) -> str:
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    return fmt([w, x, y, z])


def _pose_attrs(T: np.ndarray) -> dict[str, str]:
    attrs = {}
    if np.linalg.norm(T[:3, 3]) > 0:
        attrs["pos"] = fmt(T[:3, 3])
    if not np.allclose(T[:3, :3], np.eye(3), atol=1e-15):
        attrs["quat"] = quat_wxyz(T)
    return attrs


def _geom(body: etree._Element, shape: Shape, cls: str, name: str, material: str | None) -> None:
    geo = shape.geometry
    attrs = {"name": name, "class": cls, **_pose_attrs(shape.origin)}
    if isinstance(geo, MeshGeom):
        attrs["mesh"] = geo.name
    elif isinstance(geo, BoxGeom):
        attrs.update(type="box", size=fmt(np.asarray(geo.size) / 2))
    elif isinstance(geo, CylinderGeom):
        attrs.update(type="cylinder", size=fmt([geo.radius, geo.length / 2]))
    elif isinstance(geo, SphereGeom):
        attrs.update(type="sphere", size=fmt(geo.radius))
    if material:
        attrs["material"] = material
    etree.SubElement(body, "geom", **attrs)


def _joint(body: etree._Element, j: RobotJoint) -> None:
    attrs = {"name": j.name, "type": "slide" if j.type == "prismatic" else "hinge", "axis": fmt(j.axis)}
    if j.limit is not None:
        attrs["range"] = fmt(j.limit)
    else:
        attrs["limited"] = "false"
    if j.damping:
        attrs["damping"] = fmt(j.damping)
    if j.friction:
        attrs["frictionloss"] = fmt(j.friction)
    etree.SubElement(body, "joint", **attrs)


def _body(parent: etree._Element, robot: Robot, link_name: str, T: np.ndarray, joint: RobotJoint | None,
          qpos_joints: list[RobotJoint], root_class: str | None) -> None:
    link = robot.link(link_name)
    attrs = {"name": link.name, **_pose_attrs(T)}
    if root_class:
        attrs["childclass"] = root_class
    body = etree.SubElement(parent, "body", **attrs)
    if link.inertial is not None:
        I = link.inertial.inertia
        etree.SubElement(body, "inertial", pos=fmt(link.inertial.com), mass=fmt(link.inertial.mass),
                         fullinertia=fmt([I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]))
    if joint is not None and joint.type != "fixed":
        _joint(body, joint)
        qpos_joints.append(joint)
    for i, shape in enumerate(link.visuals):
        _geom(body, shape, "visual", f"{link.name}_visual_{i}", f"{link.name}_visual_{i}_mat")
    for i, shape in enumerate(link.collisions):
        _geom(body, shape, "collision", f"{link.name}_c{i}", None)
    for j in robot.children(link_name):
        _body(body, robot, j.child, j.origin, j, qpos_joints, None)


def _assets(root: etree._Element, robot: Robot, out: Path) -> None:
    asset = etree.SubElement(root, "asset")
    for link in robot.links:
        for i, shape in enumerate(link.visuals):
            etree.SubElement(asset, "material", name=f"{link.name}_visual_{i}_mat", rgba=fmt(shape.rgba))
        for kind, shapes in (("visual", link.visuals), ("collision", link.collisions)):
            for shape in shapes:
                if isinstance(shape.geometry, MeshGeom):
                    write_mesh(shape.geometry.mesh, out / "meshes" / f"{shape.geometry.name}.obj", False)
                    attrs = {"name": shape.geometry.name, "file": f"{shape.geometry.name}.obj"}
                    if kind == "visual":  # open visual surfaces have no volume: use surface inertia
                        attrs["inertia"] = "shell"
                    etree.SubElement(asset, "mesh", **attrs)


def _defaults(root: etree._Element, cls: str) -> None:
    d = etree.SubElement(etree.SubElement(root, "default"), "default", **{"class": cls})
    etree.SubElement(d, "joint", armature="0.001")
    vis = etree.SubElement(d, "default", **{"class": "visual"})
    etree.SubElement(vis, "geom", type="mesh", contype="0", conaffinity="0", group="2", density="0")
    col = etree.SubElement(d, "default", **{"class": "collision"})
    etree.SubElement(col, "geom", type="mesh", group="3", rgba="0.9 0.4 0.2 0.5")


def build_mjcf(robot: Robot, out: Path, options: MjcfOptions) -> tuple[etree._Element, list[RobotJoint]]:
    """The <mujoco> element (meshes are written to out/meshes/) and the joints in qpos order."""
    root = etree.Element("mujoco", model=robot.name)
    etree.SubElement(root, "compiler", angle="radian", meshdir="meshes", autolimits="true",
                     inertiafromgeom="false")
    etree.SubElement(root, "option", integrator="implicitfast")
    vis = etree.SubElement(root, "visual")
    etree.SubElement(vis, "global", offwidth=str(options.offscreen_size), offheight=str(options.offscreen_size))
    cls = robot.name
    _defaults(root, cls)
    _assets(root, robot, out)
    world = etree.SubElement(root, "worldbody")
    qpos_joints: list[RobotJoint] = []
    _body(world, robot, robot.root, np.eye(4), None, qpos_joints, cls)
    etree.SubElement(root, "contact")
    _exclude(root, [(j.parent, j.child) for j in robot.ordered_joints()])
    if options.actuators and qpos_joints:
        act = etree.SubElement(root, "actuator")
        start = next(iter(robot.keyframes.values()), {})
        for j in qpos_joints:
            inertia = max(effective_inertia(robot, j, start), 1e-6)
            attrs = {"name": f"{j.name}_servo", "joint": j.name, "kp": fmt(inertia * ACTUATOR_OMEGA**2),
                     "kv": fmt(2 * ACTUATOR_DAMPING_RATIO * inertia * ACTUATOR_OMEGA)}
            if j.limit is not None:
                attrs["ctrlrange"] = fmt(j.limit)
            etree.SubElement(act, "position", **attrs)
    if robot.keyframes and qpos_joints:
        keys = etree.SubElement(root, "keyframe")
        for name, values in robot.keyframes.items():
            q = [float(values.get(j.name, 0.0)) for j in qpos_joints]
            attrs = {"name": name, "qpos": fmt(q)}
            if options.actuators:
                attrs["ctrl"] = fmt(q)
            etree.SubElement(keys, "key", **attrs)
    return root, qpos_joints


def _exclude(root: etree._Element, pairs: list[tuple[str, str]]) -> None:
    """Add <exclude> elements to the model's <contact> for the body pairs not excluded yet."""
    contact = root.find("contact")
    have = {frozenset((e.get("body1"), e.get("body2"))) for e in contact}
    for a, b in pairs:
        if frozenset((a, b)) not in have:
            have.add(frozenset((a, b)))
            etree.SubElement(contact, "exclude", name=f"{a}__{b}", body1=a, body2=b)


def _penetrations(m, d) -> dict[tuple[str, str], float]:
    """{(body, body) sorted by name: deepest penetration (positive model units)} over the contacts of
    MjData d between two different bodies, the world left out; touching (dist < 0) counts."""
    out: dict[tuple[str, str], float] = {}
    for c in d.contact[: d.ncon]:
        b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
        if c.dist < 0 and b1 != b2 and b1 != 0 and b2 != 0:
            pair = tuple(sorted((m.body(b1).name, m.body(b2).name)))
            out[pair] = max(out.get(pair, 0.0), -float(c.dist))
    return out


def _model_at_key(xml_path: Path, key: int):
    """(MjModel, MjData) of xml_path at keyframe `key` (qpos0 without keys), forward computed."""
    import mujoco

    m = mujoco.MjModel.from_xml_path(str(xml_path))
    d = mujoco.MjData(m)
    if m.nkey:
        mujoco.mj_resetDataKeyframe(m, d, key)
    mujoco.mj_forward(m, d)
    return m, d


def overlapping_pairs(m, d) -> list[tuple[str, str]]:
    """Body pairs whose collision geoms overlap (penetrate) at the pose of MjData d (a keyframe)."""
    return sorted(p for p, depth in _penetrations(m, d).items() if depth > OVERLAP_TOLERANCE)


def grazing_pairs(m, d, skip=(), steps: int = 24) -> dict[tuple[str, str], float]:
    """Body pairs (not in `skip`) whose collision geoms touch, never deeper than GRAZE_TOLERANCE_REL of the
    model's extent, while one joint alone moves through its range from the pose of MjData d (a keyframe;
    the others held there). d is back at that pose on return.

    Hulls are up to about one remesh voxel larger than the surface (convex.py), and a reconstruction
    merges gaps under its own voxel: the built-in storage's drawer fronts, 4 mm apart, came out touching
    at 5 mm voxels, and its top drawer caught on the middle one's front (3-5 mm deep) and stopped halfway.
    Touching counts (7619's keyboard: key joint_22 jammed at 61 % of its travel on link_23, 2e-5 deep).
    Such contacts are artefacts of the resolution; deeper ones are kept (a wrong part, a piece of one part
    on another), and verify's sweep reports them. Returns {(body, body): deepest penetration (model units)}."""
    import mujoco

    q0 = d.qpos.copy()
    tol = GRAZE_TOLERANCE_REL * model_extent(m, d)
    deepest: dict[tuple[str, str], float] = {}
    for j in range(m.njnt):
        if int(m.jnt_type[j]) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
            continue
        a = m.jnt_qposadr[j]
        lo, hi = m.jnt_range[j] if m.jnt_limited[j] else (q0[a] - np.pi, q0[a] + np.pi)
        for q in np.linspace(lo, hi, steps):
            d.qpos[:] = q0
            d.qpos[a] = q
            mujoco.mj_forward(m, d)
            for pair, depth in _penetrations(m, d).items():
                deepest[pair] = max(deepest.get(pair, 0.0), depth)
    d.qpos[:] = q0
    mujoco.mj_forward(m, d)
    return {p: depth for p, depth in sorted(deepest.items()) if depth <= tol and p not in skip}


def write_scene(out: Path, robot_bounds: np.ndarray) -> Path:
    """scene.xml: the model plus a floor just below it and lights. robot_bounds: (2, 3) min/max corner."""
    lo, hi = np.asarray(robot_bounds)
    size = float(np.linalg.norm(hi - lo))
    floor_z = float(lo[2]) - 0.01 * size
    root = etree.Element("mujoco", model="scene")
    etree.SubElement(root, "include", file="model.xml")
    vis = etree.SubElement(root, "visual")
    etree.SubElement(vis, "headlight", diffuse="0.6 0.6 0.6", ambient="0.3 0.3 0.3", specular="0 0 0")
    asset = etree.SubElement(root, "asset")
    etree.SubElement(asset, "texture", type="2d", name="groundplane", builtin="checker", mark="edge",
                     rgb1="0.2 0.3 0.4", rgb2="0.1 0.2 0.3", markrgb="0.8 0.8 0.8", width="300", height="300")
    etree.SubElement(asset, "material", name="groundplane", texture="groundplane", texuniform="true",
                     texrepeat="5 5", reflectance="0.2")
    world = etree.SubElement(root, "worldbody")
    centre = (lo + hi) / 2
    etree.SubElement(world, "light", pos=fmt([centre[0], centre[1], hi[2] + 2 * size]), dir="0 0 -1",
                     directional="true")
    etree.SubElement(world, "geom", name="floor", type="plane", size=fmt([2 * size, 2 * size, 0.05]),
                     pos=fmt([centre[0], centre[1], floor_z]), material="groundplane")
    path = out / "scene.xml"
    path.write_bytes(etree.tostring(root, pretty_print=True, encoding="utf-8"))
    return path


def write_mjcf(robot: Robot, out: Path, options: MjcfOptions | None = None) -> tuple[Path, list[str]]:
    """Write out/model.xml, out/scene.xml and out/meshes/; returns (model path, one note per body pair
    excluded from contact besides parent/child: overlapping_pairs, then grazing_pairs)."""
    options = options or MjcfOptions()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "model.xml"
    root, _ = build_mjcf(robot, out, options)
    path.write_bytes(etree.tostring(root, pretty_print=True, encoding="utf-8"))
    # one compile serves the bounds and both tests: an exclusion moves no geom, and the overlapping pairs
    # it would drop from the grazing test are skipped by name
    m, d = _model_at_key(path, 0)
    bounds = model_bounds(m, d)
    overlap = overlapping_pairs(m, d)
    graze = grazing_pairs(m, d, skip=set(overlap))
    notes = [f"contact excluded between {a} and {b}: their hulls overlap in the first keyframe" for a, b in overlap]
    notes += [f"contact excluded between {a} and {b}: their hulls graze ({depth:.2g} deep at most, under "
              f"{GRAZE_TOLERANCE_REL:.2%} of the model's size) as a joint moves" for (a, b), depth in graze.items()]
    if overlap or graze:
        _exclude(root, overlap + list(graze))
        path.write_bytes(etree.tostring(root, pretty_print=True, encoding="utf-8"))
    write_scene(out, bounds)
    return path, notes
