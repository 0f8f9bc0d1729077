"""Load and validate a PartNet-Mobility-style asset folder (mobility.urdf, textured_objs/, semantics.txt).

Everything the capture needs from the URDF is collected here, in plain data: the link tree, every visual of
every link (mesh files as well as box / cylinder / sphere primitives, since real PartNet-Mobility URDFs mix
them), the joints with their limits, and the semantic labels. Problems are reported as one UserError line
before anything is rendered.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from iaao_twin.errors import UserError

from .drawn_surface import load_drawn

URDF_NAME = "mobility.urdf"
MOVABLE_TYPES = ("revolute", "prismatic", "continuous")
# Primitive tessellation for GT meshes: fine enough that the facet error (sagitta) stays < 0.05% of the
# radius, far below the 0.5 mm depth accuracy the tests ask for on unit-sized objects.
CYLINDER_SECTIONS = 128
SPHERE_SUBDIVISIONS = 5


@dataclass
class Visual:
    """One <visual> of a link. kind: mesh | box | cylinder | sphere."""

    kind: str
    T_link_visual: np.ndarray  # (4, 4)
    filename: Path | None = None  # absolute, for kind == mesh
    scale: np.ndarray = field(default_factory=lambda: np.ones(3))  # (3,), for kind == mesh
    size: np.ndarray | None = None  # (3,) box extents
    radius: float = 0.0  # cylinder / sphere
    length: float = 0.0  # cylinder, along the visual's z axis (URDF convention)


@dataclass
class Link:
    name: str
    visuals: list[Visual]
    label: str = ""  # semantic label of the part (semantics.txt), e.g. "door"


@dataclass
class UrdfJoint:
    name: str
    type: str  # revolute | prismatic | continuous | fixed | ...
    parent: str
    child: str
    T_parent_joint: np.ndarray  # (4, 4) joint origin in the parent link frame
    axis: np.ndarray  # (3,) unit axis in the joint frame
    limit: tuple[float, float] | None  # None for continuous (and fixed)

    @property
    def movable(self) -> bool:
        return self.type in MOVABLE_TYPES


@dataclass
class Asset:
    root: Path
    urdf_path: Path
    name: str
    links: dict[str, Link]  # in URDF order
    joints: dict[str, UrdfJoint]  # in URDF order
    root_link: str

    @property
    def movable_joints(self) -> list[UrdfJoint]:
        return [j for j in self.joints.values() if j.movable]

    def parent_joint(self, link: str) -> UrdfJoint | None:
        """The joint whose child is `link` (None for the root link)."""
        for j in self.joints.values():
            if j.child == link:
                return j
        return None


def load_asset(root: Path) -> Asset:
    """Parse and validate ROOT/mobility.urdf; raises UserError on the first problem."""
    root = Path(root)
    urdf_path = root / URDF_NAME
    if not root.is_dir():
        raise UserError(f"asset folder {root} not found; give a built-in scene name (--list-scenes) "
                        "or a PartNet-Mobility folder")
    if not urdf_path.is_file():
        raise UserError(f"{urdf_path} is missing; an asset folder needs a {URDF_NAME} (PartNet-Mobility layout)")
    robot = _parse_urdf(urdf_path)
    labels = read_semantics(root / "semantics.txt")
    links = {ln.name: Link(ln.name, [_visual(v, root, urdf_path, ln.name) for v in ln.visuals],
                           labels.get(ln.name, "")) for ln in robot.links}
    joints = {j.name: _joint(j, urdf_path) for j in robot.joints}
    root_link = _check_tree(links, joints, urdf_path)
    asset = Asset(root, urdf_path, getattr(robot, "name", "") or root.name, links, joints, root_link)
    if not asset.movable_joints:
        raise UserError(f"{urdf_path} has no movable joint (revolute, prismatic or continuous); "
                        "capture needs an articulated object")
    if not any(ln.visuals for ln in links.values()):
        raise UserError(f"{urdf_path} has no <visual> geometry; add visuals to its links")
    return asset


def _parse_urdf(urdf_path: Path):
    import yourdfpy  # parses URDF into plain dataclasses; no meshes loaded here
    from lxml import etree

    # yourdfpy silently recovers from broken XML; a truncated file must be refused instead.
    try:
        root = etree.parse(str(urdf_path)).getroot()
    except etree.XMLSyntaxError as e:
        raise UserError(f"{urdf_path} is not a valid URDF (XML error: {e}); fix or regenerate the file") from e
    if root.tag != "robot":
        raise UserError(f"{urdf_path} is not a valid URDF (root element <{root.tag}>, expected <robot>); fix the file")
    try:
        urdf = yourdfpy.URDF.load(str(urdf_path), build_scene_graph=False, load_meshes=False,
                                  build_collision_scene_graph=False, load_collision_meshes=False)
    except Exception as e:  # lxml / yourdfpy raise many types for broken files
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise UserError(f"{urdf_path} is not a valid URDF ({msg}); fix or regenerate the file") from e
    return urdf.robot


def _origin(T) -> np.ndarray:
    return np.eye(4) if T is None else np.asarray(T, dtype=float)


def _visual(v, root: Path, urdf_path: Path, link: str) -> Visual:
    g = v.geometry
    T = _origin(v.origin)
    if g is None:
        raise UserError(f"{urdf_path}: a visual of link {link} has no geometry; give it a mesh or primitive")
    if g.mesh is not None:
        fn = str(g.mesh.filename)
        for prefix in ("package://", "file://"):
            fn = fn.removeprefix(prefix)
        path = (root / fn) if not Path(fn).is_absolute() else Path(fn)
        if not path.is_file():
            raise UserError(f"mesh file {path} (link {link}) is missing; restore it or fix {urdf_path.name}")
        scale = np.ones(3) if g.mesh.scale is None else np.broadcast_to(
            np.asarray(g.mesh.scale, dtype=float), (3,)).copy()
        return Visual("mesh", T, filename=path.resolve(), scale=scale)
    if g.box is not None:
        return Visual("box", T, size=np.asarray(g.box.size, dtype=float).reshape(3))
    if g.cylinder is not None:
        return Visual("cylinder", T, radius=float(g.cylinder.radius), length=float(g.cylinder.length))
    if g.sphere is not None:
        return Visual("sphere", T, radius=float(g.sphere.radius))
    raise UserError(f"{urdf_path}: a visual of link {link} has an unsupported geometry; "
                    "use mesh, box, cylinder or sphere")


def _joint(j, urdf_path: Path) -> UrdfJoint:
    axis = np.array([1.0, 0.0, 0.0]) if j.axis is None else np.asarray(j.axis, dtype=float)
    limit = None
    if j.type in ("revolute", "prismatic"):
        if j.limit is None or j.limit.lower is None or j.limit.upper is None:
            raise UserError(f"{urdf_path}: joint {j.name} ({j.type}) has no <limit lower upper>; add one")
        limit = (float(j.limit.lower), float(j.limit.upper))
        if not (np.all(np.isfinite(limit)) and limit[0] <= limit[1]):
            raise UserError(f"{urdf_path}: joint {j.name} has invalid limits {limit}; need lower <= upper")
    if j.type in MOVABLE_TYPES:
        n = np.linalg.norm(axis)
        if not np.isfinite(n) or n < 1e-9:
            raise UserError(f"{urdf_path}: joint {j.name} has a zero <axis>; give a non-zero direction")
        axis = axis / n
    return UrdfJoint(j.name, j.type, j.parent, j.child, _origin(j.origin), axis, limit)


def _check_tree(links: dict[str, Link], joints: dict[str, UrdfJoint], urdf_path: Path) -> str:
    """Every joint connects known links, every link has at most one parent, exactly one root."""
    children: set[str] = set()
    for j in joints.values():
        for end in (j.parent, j.child):
            if end not in links:
                raise UserError(f"{urdf_path}: joint {j.name} names link {end!r}, which is not defined; fix the URDF")
        if j.child in children:
            raise UserError(f"{urdf_path}: link {j.child} has two parent joints; a URDF must be a tree")
        children.add(j.child)
    roots = [n for n in links if n not in children]
    if len(roots) != 1:
        raise UserError(f"{urdf_path}: the link tree has {len(roots)} roots ({', '.join(roots[:5])}); "
                        "a URDF needs exactly one root link")
    return roots[0]


def read_semantics(path: Path) -> dict[str, str]:
    """semantics.txt lines `link_0 hinge door` -> {"link_0": "door"}; {} when the file is absent."""
    if not path.is_file():
        return {}
    out = {}
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) >= 3:
            out[parts[0]] = parts[2]
    return out


@functools.lru_cache(maxsize=4096)
def _load_mesh_file(path: str) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (n, 3) float64, faces (m, 3) int64) of a mesh file, all its objects merged."""
    try:
        m = trimesh.load(path, force="mesh", process=False, skip_materials=True)
    except Exception as e:
        raise UserError(f"mesh file {path} cannot be read ({type(e).__name__}: {e}); replace it") from e
    if not isinstance(m, trimesh.Trimesh):
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def visual_mesh(v: Visual) -> trimesh.Trimesh:
    """The visual's triangle mesh in its LINK frame."""
    if v.kind == "mesh":
        # a cut-out texture: only its drawn texels (drawn_surface); else the file's geometry, whose loader
        # also reports an unreadable file
        drawn = load_drawn(str(v.filename))
        verts, faces = drawn if drawn is not None else _load_mesh_file(str(v.filename))
        m = trimesh.Trimesh(verts * v.scale, faces, process=False)
    elif v.kind == "box":
        m = trimesh.creation.box(extents=v.size)
    elif v.kind == "cylinder":
        m = trimesh.creation.cylinder(radius=v.radius, height=v.length, sections=CYLINDER_SECTIONS)
    elif v.kind == "sphere":
        m = trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS, radius=v.radius)
    else:
        raise ValueError(f"unknown visual kind {v.kind}")
    m.apply_transform(v.T_link_visual)
    return m


def link_mesh(link: Link) -> trimesh.Trimesh | None:
    """All visuals of a link merged, in the link frame; None when the link has no geometry."""
    parts = [visual_mesh(v) for v in link.visuals]
    parts = [p for p in parts if len(p.faces)]
    if not parts:
        return None
    return trimesh.util.concatenate(parts) if len(parts) > 1 else parts[0]


def forward_kinematics(asset: Asset, values: dict[str, float], T_world_root: np.ndarray) -> dict[str, np.ndarray]:
    """World pose (4, 4) float64 of every link for joint values by name (missing movable joints = 0)."""
    from iaao_twin.joints import joint_transform

    poses = {asset.root_link: np.asarray(T_world_root, dtype=float)}
    children: dict[str, list[UrdfJoint]] = {}
    for j in asset.joints.values():
        children.setdefault(j.parent, []).append(j)
    stack = [asset.root_link]
    while stack:
        parent = stack.pop()
        for j in children.get(parent, []):
            T = poses[parent] @ j.T_parent_joint
            if j.movable:
                kind = "prismatic" if j.type == "prismatic" else "revolute"
                T = T @ joint_transform(kind, np.zeros(3), j.axis, float(values.get(j.name, 0.0)))
            poses[j.child] = T
            stack.append(j.child)
    return poses
