"""Export of a box-built twin: URDF/MJCF structure, round trip through yourdfpy, MuJoCo and SAPIEN,
forward kinematics at the captured values, hull cache, mass properties."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
from lxml import etree

from exporters.convex import ConvexSettings, merge_hulls, watertight_remesh
from exporters.export import ExportConfig, export_twin
from exporters.mass import inertial_from_hulls
from iaao_twin.twin_format import load_twin
from test_export_fixtures import write_box_twin

CHEAP = dict(coacd_threshold=0.2, max_hulls=6, progress=False)


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Path:
    twin = write_box_twin(tmp_path_factory.mktemp("box") / "twin")
    export_twin(ExportConfig(twin=twin, **CHEAP))
    return twin


def _world_vertices_at(u, link: str, mesh_file: Path) -> np.ndarray:
    T = u.get_transform(link, u.base_link)
    v = trimesh.load(mesh_file, force="mesh", process=False).vertices
    return v @ T[:3, :3].T + T[:3, 3]


def test_urdf_round_trip_and_fk(exported, caplog):
    import logging

    import yourdfpy

    twin = load_twin(exported)
    with caplog.at_level(logging.WARNING):
        u = yourdfpy.URDF.load(str(exported / "urdf" / "model.urdf"), build_scene_graph=True, load_meshes=True)
        assert u.validate()
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert set(u.link_map) == {"base", "door", "drawer"}
    for j in twin.joints:
        uj = u.joint_map[j.name]
        assert uj.type == j.type
        # link frames are world-aligned, so the axis in the joint frame is the world direction
        np.testing.assert_allclose(uj.axis, j.direction, atol=1e-9)
        assert (uj.limit.lower, uj.limit.upper) == pytest.approx(j.limit)
    for state in ("start", "end"):
        u.update_cfg({j.name: getattr(j, f"value_{state}") for j in twin.joints})
        for j in twin.joints:
            got = _world_vertices_at(u, j.child, exported / "urdf" / "meshes" / "visual" / f"{j.child}_visual.obj")
            start = trimesh.load(exported / twin.part(j.child).mesh, force="mesh", process=False).vertices
            M = np.eye(4) if state == "start" else j.motion()
            np.testing.assert_allclose(got, start @ M[:3, :3].T + M[:3, 3], atol=1e-9)


def test_mjcf_structure(exported):
    root = etree.parse(str(exported / "mjcf" / "model.xml")).getroot()
    assert root[0].tag == "compiler"  # compiler, options, defaults, assets first (Menagerie order)
    tags = [el.tag for el in root]
    assert tags.index("default") < tags.index("asset") < tags.index("worldbody")
    excludes = {(e.get("body1"), e.get("body2")) for e in root.iter("exclude")}
    assert {("base", "door"), ("base", "drawer")} <= excludes
    hulls = [g.get("name") for g in root.iter("geom") if g.get("class") == "collision"]
    assert "door_c0" in hulls and all(h.split("_c")[0] in {"base", "door", "drawer"} for h in hulls)
    assert len(list(root.iter("position"))) == 2
    keys = {k.get("name"): [float(x) for x in k.get("qpos").split()] for k in root.iter("key")}
    assert keys == {"start": [0.0, 0.05], "end": [0.9, 0.25]}
    scene = etree.parse(str(exported / "mjcf" / "scene.xml")).getroot()
    assert scene.find("include").get("file") == "model.xml"


def test_mujoco_loads_and_matches_twin(exported):
    import mujoco

    twin = load_twin(exported)
    m = mujoco.MjModel.from_xml_path(str(exported / "mjcf" / "model.xml"))
    mujoco.MjModel.from_xml_path(str(exported / "mjcf" / "scene.xml"))
    vis = [g for g in range(m.ngeom) if m.geom_group[g] == 2]
    col = [g for g in range(m.ngeom) if m.geom_group[g] == 3]
    assert vis and col
    assert all(m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0 for g in vis)
    assert m.nu == 2 and all(m.actuator_gainprm[a, 0] > 0 for a in range(m.nu))
    door = twin.joints[0]
    j = m.joint("door_hinge")
    np.testing.assert_allclose(m.jnt_range[j.id], door.limit)
    # geometry, not body poses: MuJoCo moves each mesh's origin to its centre of mass
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 1)  # "end"
    mujoco.mj_forward(m, d)
    g = m.geom("door_visual_0").id
    mesh_id = m.geom_dataid[g]
    adr, n = m.mesh_vertadr[mesh_id], m.mesh_vertnum[mesh_id]
    local = m.mesh_vert[adr:adr + n]
    world = local @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g]
    start = trimesh.load(exported / "parts" / "door.obj", force="mesh").vertices
    M = door.motion()
    expected = start @ M[:3, :3].T + M[:3, 3]
    assert np.allclose(np.sort(world, axis=0), np.sort(expected, axis=0), atol=1e-6)


def test_sapien_loads_urdf(exported):
    os.environ.setdefault("VK_ICD_FILENAMES", "/usr/share/vulkan/icd.d/lvp_icd.json")
    sapien = pytest.importorskip("sapien")
    scene = sapien.Scene()
    loader = scene.create_urdf_loader()
    loader.fix_root_link = True
    robot = loader.load(str(exported / "urdf" / "model.urdf"))
    assert robot is not None
    active = robot.get_active_joints()
    assert sorted(j.name for j in active) == ["door_hinge", "drawer_slide"]
    types = {j.name: j.type for j in active}
    assert types["door_hinge"].startswith("revolute") and types["drawer_slide"] == "prismatic"
    limits = {j.name: np.asarray(j.limits).ravel() for j in active}
    np.testing.assert_allclose(limits["drawer_slide"], [0.0, 0.35], atol=1e-6)
    # SAPIEN's kinematics at the end values reproduce the twin's end pose of each part
    twin = load_twin(exported)
    values = {j.name: j.value_end for j in twin.joints}
    robot.set_qpos(np.array([values[j.name] for j in active]))
    links = {lk.name: lk for lk in robot.get_links()}
    for j in twin.joints:
        T = links[j.child].entity_pose.to_transformation_matrix()
        start = np.eye(4)
        start[:3, 3] = j.origin
        np.testing.assert_allclose(T, j.motion() @ start, atol=1e-5)


def test_no_actuators_and_cache(tmp_path):
    import mujoco

    twin = write_box_twin(tmp_path / "twin")
    export_twin(ExportConfig(twin=twin, **CHEAP))  # warms the cache (or hits it from the module fixture)
    t0 = time.perf_counter()
    r = export_twin(ExportConfig(twin=twin, actuators=False, overwrite=True, damping=0.1, friction=0.2, **CHEAP))
    cached_s = time.perf_counter() - t0
    assert r.n_cached == 3 and cached_s < 10
    m = mujoco.MjModel.from_xml_path(str(twin / "mjcf" / "model.xml"))
    assert m.nu == 0
    np.testing.assert_allclose(m.dof_damping, 0.1)
    np.testing.assert_allclose(m.dof_frictionloss, 0.2)
    dyn = etree.parse(str(twin / "urdf" / "model.urdf")).getroot().findall("joint/dynamics")
    assert len(dyn) == 2 and all(float(d.get("damping")) == 0.1 and float(d.get("friction")) == 0.2 for d in dyn)


def test_merge_hulls_reduces_and_covers():
    rng = np.random.default_rng(0)
    hulls = [rng.normal(size=(20, 3)) * 0.1 + rng.uniform(-1, 1, 3) for _ in range(9)]
    merged = merge_hulls(hulls, 4)
    assert len(merged) == 4
    allpts = np.vstack(hulls)
    inside = np.zeros(len(allpts), bool)
    for h in merged:
        inside |= trimesh.convex.convex_hull(h).contains(allpts) | np.isin(allpts, h).all(axis=1)
    assert inside.mean() > 0.95  # every input point ends up in (or on) a merged hull


def test_watertight_remesh_of_open_mesh():
    open_box = trimesh.creation.box(extents=[0.4, 0.3, 0.2])
    open_box.update_faces(np.arange(len(open_box.faces)) != 0)  # drop a triangle: no longer closed
    assert not open_box.is_watertight
    closed = watertight_remesh(open_box, ConvexSettings().voxel_resolution)
    assert closed.is_watertight
    pitch = 0.4 / ConvexSettings().voxel_resolution
    assert np.all(np.abs(closed.bounds - open_box.bounds) < 1.5 * pitch)


def test_mass_of_a_box():
    b = trimesh.creation.box(extents=[0.2, 0.4, 0.6])
    b.apply_translation([1.0, 0.0, 0.0])
    inert = inertial_from_hulls([b], density=500.0)
    m = 500.0 * 0.2 * 0.4 * 0.6
    assert inert.mass == pytest.approx(m)
    np.testing.assert_allclose(inert.com, [1.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(np.diag(inert.inertia), m / 12 * np.array([0.16 + 0.36, 0.04 + 0.36, 0.04 + 0.16]),
                               rtol=1e-6)


def test_nested_joint_chain_fk(tmp_path):
    """A knob hinged on the door: the joint origin undoes the parent's start pose and the start value."""
    import yourdfpy

    from iaao_twin.joints import Joint
    from test_export_fixtures import DOOR_HINGE, box, box_cabinet_joints, box_cabinet_meshes

    meshes = box_cabinet_meshes()
    knob_axis_point = DOOR_HINGE + np.array([0.3, -0.03, 0.0])
    meshes["knob"] = box(knob_axis_point + [0, -0.01, 0], [0.03, 0.02, 0.03])
    joints = box_cabinet_joints() + [
        Joint("knob_turn", "revolute", "door", "knob", knob_axis_point, [0, 1, 0], 0.3, 1.2, (-1.0, 2.0))]
    twin = write_box_twin(tmp_path / "twin", joints=joints, meshes=meshes)
    export_twin(ExportConfig(twin=twin, **CHEAP))
    u = yourdfpy.URDF.load(str(twin / "urdf" / "model.urdf"), build_scene_graph=True, load_meshes=False)
    door, knob = joints[0], joints[2]
    knob_vertices = trimesh.load(twin / "parts" / "knob.obj", force="mesh", process=False).vertices
    for state, M in (("start", np.eye(4)), ("end", door.motion() @ knob.motion())):
        u.update_cfg({j.name: getattr(j, f"value_{state}") for j in joints})
        got = _world_vertices_at(u, "knob", twin / "urdf" / "meshes" / "visual" / "knob_visual.obj")
        np.testing.assert_allclose(got, knob_vertices @ M[:3, :3].T + M[:3, 3], atol=1e-9)
    from exporters.verify import VerifyConfig, verify

    r = verify(VerifyConfig(twin=twin, progress=False))
    assert r["kinematics"]["pass"] and r["load"]["pass"]


def test_contact_exclusion_frees_an_overlapping_drawer(tmp_path):
    """Voxel-remeshed (slightly inflated, like reconstructed) parts overlap the carcass: without the
    parent/child exclusions MuJoCo jams the drawer, with them it sweeps its whole range."""
    import re

    from exporters.sweep import sweep_model
    from test_export_fixtures import box_cabinet_meshes

    meshes = {k: watertight_remesh(m, 40) for k, m in box_cabinet_meshes().items()}
    twin = write_box_twin(tmp_path / "twin", meshes=meshes)
    export_twin(ExportConfig(twin=twin, coacd_threshold=0.2, max_hulls=8, progress=False))
    xml = (twin / "mjcf" / "model.xml").read_text()
    (twin / "mjcf" / "no_exclude.xml").write_text(re.sub(r"\s*<exclude [^>]*/>", "", xml))
    ok = {j["joint"]: j for j in sweep_model(twin / "mjcf" / "model.xml")["joints"]}
    jammed = {j["joint"]: j for j in sweep_model(twin / "mjcf" / "no_exclude.xml")["joints"]}
    assert ok["drawer_slide"]["pass"] and ok["drawer_slide"]["swept_fraction"] > 0.97
    assert jammed["drawer_slide"]["swept_fraction"] < 0.5 and not jammed["drawer_slide"]["pass"]


def test_screw_motion_through_a_helper_link(tmp_path):
    """A cap that turns and rises: a slide to a helper link without geometry, then a turn; the URDF and
    MuJoCo models carry the cap along the screw motion and the helper gets a tiny mass, no geometry."""
    import json

    import yourdfpy

    from iaao_twin.joints import Joint
    from test_export_fixtures import box

    meshes = {"base": box([0, 0, 0.2], [0.3, 0.3, 0.4]), "cap": box([0.02, 0, 0.45], [0.12, 0.08, 0.1])}
    axis_point = np.array([0.0, 0.0, 0.4])
    joints = [Joint("cap_lift", "prismatic", "base", "cap_slider", axis_point, [0, 0, 1], 0.0, 0.05, (0.0, 0.05)),
              Joint("cap_turn", "revolute", "cap_slider", "cap", axis_point, [0, 0, 1], 0.0, 1.4, (0.0, 1.4))]
    twin = write_box_twin(tmp_path / "twin", joints=joints, meshes=meshes)
    rec = json.loads((twin / "twin.json").read_text())
    rec["parts"].append({"id": "cap_slider", "label": "slider", "mesh": "", "is_base": False, "n_points": 0})
    (twin / "twin.json").write_text(json.dumps(rec))
    loaded = load_twin(twin)
    assert loaded.geometry_part("cap_slider").id == "cap"
    export_twin(ExportConfig(twin=twin, **CHEAP))
    u = yourdfpy.URDF.load(str(twin / "urdf" / "model.urdf"), build_scene_graph=True, load_meshes=False)
    cap_vertices = trimesh.load(twin / "parts" / "cap.obj", force="mesh", process=False).vertices
    screw = joints[0].motion() @ joints[1].motion()
    assert np.allclose(screw[:3, 3] @ [0, 0, 1], 0.05) and np.isclose(np.trace(screw[:3, :3]), 1 + 2 * np.cos(1.4))
    for state, M in (("start", np.eye(4)), ("end", screw)):
        u.update_cfg({j.name: getattr(j, f"value_{state}") for j in joints})
        got = _world_vertices_at(u, "cap", twin / "urdf" / "meshes" / "visual" / "cap_visual.obj")
        np.testing.assert_allclose(got, cap_vertices @ M[:3, :3].T + M[:3, 3], atol=1e-9)
    import mujoco

    m = mujoco.MjModel.from_xml_path(str(twin / "mjcf" / "model.xml"))
    helper = m.body("slider")
    assert helper.geomnum[0] == 0 and 0 < m.body_mass[helper.id] < 0.01
    from exporters.verify import VerifyConfig, verify

    r = verify(VerifyConfig(twin=twin, progress=False))
    assert r["kinematics"]["pass"] and r["load"]["pass"]
    # a part without a mesh that nothing hangs from is refused with one clear line
    rec["parts"].append({"id": "ghost", "label": "ghost", "mesh": "", "is_base": False})
    (twin / "twin.json").write_text(json.dumps(rec))
    from iaao_twin.errors import UserError

    with pytest.raises(UserError, match="ghost has no mesh"):
        load_twin(twin)


@pytest.mark.parametrize("overlap, grazes", [(0.003, True), (0.03, False)])
def test_drawers_that_graze_their_neighbour_are_excluded_from_contact(tmp_path, overlap, grazes):
    """Two drawer fronts stacked, the lower one 5 cm out at the start, the upper one's bottom `overlap`
    below the lower one's top (a reconstruction merges gaps under its voxel): the upper one catches on the
    lower one as it slides out. A shallow overlap is excluded from contact and the drawer sweeps its whole
    range; a deep one (a wrong piece) is kept and the sweep reports it."""
    import json

    from exporters.sweep import sweep_model
    from iaao_twin.joints import Joint
    from test_export_fixtures import box

    meshes = {"base": box([0, 0.2, 0.4], [0.6, 0.02, 0.8]), "upper": box([0, -0.3, 0.6], [0.6, 0.02, 0.4]),
              "lower": box([0, -0.35, 0.2 + overlap / 2], [0.6, 0.02, 0.4 + overlap])}
    joints = [Joint(f"{n}_slide", "prismatic", "base", n, [0, 0, 0], [0, -1, 0], 0.0, 0.2, (0.0, 0.2), label=n)
              for n in ("upper", "lower")]
    twin = write_box_twin(tmp_path / "twin", joints=joints, meshes=meshes)
    export_twin(ExportConfig(twin=twin, **CHEAP))
    xml = (twin / "mjcf" / "model.xml").read_text()
    notes = json.loads((twin / "mjcf" / "export.json").read_text())["notes"]
    sweep = {j["joint"]: j for j in sweep_model(twin / "mjcf" / "model.xml")["joints"]}
    assert ('body1="lower" body2="upper"' in xml) == grazes
    assert any("lower and upper: their hulls graze" in n for n in notes) == grazes
    assert sweep["upper_slide"]["pass"] == grazes
    assert sweep["lower_slide"]["pass"]
