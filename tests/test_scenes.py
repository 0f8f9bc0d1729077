"""Built-in scenes: folder layout, URDF loading (yourdfpy, SAPIEN), kinematics, meshes, determinism, cache."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yourdfpy

import scenes
from iaao_twin.errors import UserError
from scenes.cache import ensure_built

EXPECTED = {  # scene -> {joint: type}
    "cabinet": {"joint_0": "revolute", "joint_1": "prismatic"},
    "fridge": {"joint_0": "revolute", "joint_1": "revolute"},
    "laptop": {"joint_0": "revolute"},
    "storage": {"joint_0": "prismatic", "joint_1": "prismatic", "joint_2": "prismatic"},
    "oven": {"joint_0": "revolute"},
    "asym_desk": {"joint_0": "revolute", "joint_1": "prismatic"},
}
# PartNet-Mobility's base joint rpy (pi/2, 0, -pi/2): mesh frame (y up, front +z) -> world (z up, front -x).
R_WORLD_MESH = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("scene_cache")


@pytest.fixture(scope="module")
def infos(cache) -> dict[str, scenes.SceneInfo]:
    return {info.name: info for info in scenes.list_scenes(cache)}


def _read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertex positions (n, 3) and triangle position indices (m, 3), 0-based, straight from the OBJ text."""
    verts, faces = [], []
    for line in path.read_text().splitlines():
        if line.startswith("v "):
            verts.append([float(v) for v in line.split()[1:4]])
        elif line.startswith("f "):
            faces.append([int(tok.split("/")[0]) - 1 for tok in line.split()[1:4]])
    return np.array(verts), np.array(faces)


def _link_vertices(urdf: yourdfpy.URDF, link: str, frame: str = "base") -> np.ndarray:
    """All visual mesh vertices of `link` in `frame` at the URDF's current configuration: (n, 3)."""
    T = urdf.get_transform(link, frame)
    pts = []
    for visual in urdf.link_map[link].visuals:
        v, _ = _read_obj(Path(urdf._filename_handler(visual.geometry.mesh.filename)))
        origin = visual.origin if visual.origin is not None else np.eye(4)
        pts.append(trimesh.transform_points(v, T @ origin))
    return np.concatenate(pts)


def _load(info: scenes.SceneInfo) -> yourdfpy.URDF:
    return yourdfpy.URDF.load(str(info.asset_dir / "mobility.urdf"))


def test_list_and_default(infos):
    names = [s.name for s in scenes.list_scenes(next(iter(infos.values())).asset_dir.parents[1])]
    assert names[0] == scenes.DEFAULT_SCENE == "cabinet"
    assert names == list(EXPECTED)
    for info in infos.values():
        assert info.description and "\n" not in info.description
        assert info.asset_dir.name.startswith(info.name + "-")


def test_unknown_scene_lists_valid_ones(cache):
    with pytest.raises(UserError, match="unknown scene 'sofa'.*cabinet, fridge, laptop"):
        scenes.get_scene("sofa", cache)


@pytest.mark.parametrize("name", list(EXPECTED))
def test_folder_layout(infos, name):
    root = infos[name].asset_dir
    for f in ("mobility.urdf", "semantics.txt", "mobility_v2.json", "meta.json"):
        assert (root / f).is_file(), f
    assert json.loads((root / "meta.json").read_text())["model_cat"]
    objs = sorted((root / "textured_objs").glob("*.obj"))
    assert objs and all(o.with_suffix(".mtl").is_file() for o in objs)
    textures = set()
    for mtl in (root / "textured_objs").glob("*.mtl"):
        for line in mtl.read_text().splitlines():
            if line.startswith("map_Kd"):
                textures.add(line.split()[1])
                assert (mtl.parent / line.split()[1]).is_file()
    assert textures, "every scene has at least one texture image"


@pytest.mark.parametrize("name", list(EXPECTED))
def test_urdf_joints_semantics_and_v2(infos, name):
    info = infos[name]
    urdf = _load(info)
    for link in urdf.link_map.values():
        for visual in link.visuals:
            assert Path(urdf._filename_handler(visual.geometry.mesh.filename)).is_file()
    assert len(urdf.scene.geometry) == sum(len(lk.visuals) for lk in urdf.link_map.values())
    movable = {j.name: j for j in urdf.joint_map.values() if j.type != "fixed"}
    assert {n: j.type for n, j in movable.items()} == EXPECTED[name]
    (fixed,) = [j for j in urdf.joint_map.values() if j.type == "fixed"]
    assert fixed.parent == "base"
    semantics = dict(line.split(" ", 1) for line in (info.asset_dir / "semantics.txt").read_text().splitlines())
    v2 = {f"link_{r['id']}": r for r in json.loads((info.asset_dir / "mobility_v2.json").read_text())}
    assert semantics[fixed.child].startswith("heavy ") and v2[fixed.child]["parent"] == -1
    for jname, joint in movable.items():
        lo, hi = joint.limit.lower, joint.limit.upper
        start, end = info.default_state[jname]
        assert lo <= start <= hi and lo <= end <= hi and abs(end - start) >= 0.2 * (hi - lo)
        kind = {"revolute": "hinge", "prismatic": "slider"}[joint.type]
        assert semantics[joint.child].split()[0] == kind
        rec = v2[joint.child]
        assert rec["joint"] == kind and rec["parent"] == int(joint.parent.split("_")[1])
        scale = np.pi / 180 if joint.type == "revolute" else 1.0
        np.testing.assert_allclose([rec["jointData"]["limit"]["a"] * scale, rec["jointData"]["limit"]["b"] * scale],
                                   [lo, hi], atol=1e-6)
        # v2 axes are in the mesh frame; in the world they are the URDF axis seen through the parent's pose.
        axis_world = urdf.get_transform(joint.parent, "base")[:3, :3] @ joint.axis
        np.testing.assert_allclose(R_WORLD_MESH @ rec["jointData"]["axis"]["direction"], axis_world, atol=1e-8)
    assert set(info.default_state) == set(movable)


@pytest.mark.parametrize("name", list(EXPECTED))
def test_forward_kinematics_at_default_end(infos, name):
    info = infos[name]
    urdf = _load(info)
    start = {j: s for j, (s, _) in info.default_state.items()}
    end = {j: e for j, (_, e) in info.default_state.items()}
    for jname, (v0, v1) in info.default_state.items():
        joint = urdf.joint_map[jname]
        urdf.update_cfg(start)
        p0 = _link_vertices(urdf, joint.child)
        T_parent = urdf.get_transform(joint.parent, "base")
        urdf.update_cfg(end)
        p1 = _link_vertices(urdf, joint.child)
        axis = T_parent[:3, :3] @ joint.axis
        if joint.type == "prismatic":
            # Drawers slide out of the front, which faces world -x (as in PartNet-Mobility).
            np.testing.assert_allclose(axis, [-1, 0, 0], atol=1e-9)
            np.testing.assert_allclose(p1 - p0, np.tile((v1 - v0) * axis, (len(p0), 1)), atol=1e-9)
        else:
            o = trimesh.transform_points(joint.origin[:3, 3][None], T_parent)[0]
            rel = p0 - o
            dist = np.linalg.norm(rel - np.outer(rel @ axis, axis), axis=1)
            on_axis = dist < 1e-6
            assert on_axis.sum() >= 2, "the hinge edge lies on the axis"
            np.testing.assert_allclose(p1[on_axis], p0[on_axis], atol=1e-9)
            moved = np.linalg.norm(p1 - p0, axis=1)
            chord = 2 * dist * np.sin(abs(v1 - v0) / 2)  # a point at distance r moves by this chord
            np.testing.assert_allclose(moved, chord, atol=1e-9)
            assert moved.max() > 0.1


def _boxes_in_body_frame(urdf: yourdfpy.URDF, link: str, body: str) -> list[np.ndarray]:
    """Each visual box of `link` as its 8 corners (8, 3) in the body link's frame."""
    T = urdf.get_transform(link, body)
    out = []
    for visual in urdf.link_map[link].visuals:
        v, _ = _read_obj(Path(urdf._filename_handler(visual.geometry.mesh.filename)))
        v = trimesh.transform_points(v, T @ visual.origin)
        out += [v[k:k + 8] for k in range(0, len(v), 8)]
    return out


def _fill_box(corners: np.ndarray, n: int = 7) -> np.ndarray:
    """A lattice of n^3 points filling the (rigidly moved) box with these corners (8, 3): (n^3, 3)."""
    t = np.linspace(0.0, 1.0, n)
    u, v, w = (a.reshape(-1, 1) for a in np.meshgrid(t, t, t, indexing="ij"))
    c0 = corners[0]
    return c0 + u * (corners[4] - c0) + v * (corners[2] - c0) + w * (corners[1] - c0)


@pytest.mark.parametrize("name", list(EXPECTED))
def test_no_penetration_closed_and_open(infos, name):
    """Closed (lower limits): no moving box overlaps a body box. Opened (default end and upper limit): no
    point of a door/lid enters a body part's bounding box, so hinges swing outwards."""
    urdf = _load(infos[name])
    (fixed,) = [j for j in urdf.joint_map.values() if j.type == "fixed"]
    body = fixed.child
    movable = [j for j in urdf.joint_map.values() if j.type != "fixed"]
    body_boxes = [(b.min(0), b.max(0)) for b in _boxes_in_body_frame(urdf, body, body)]
    urdf.update_cfg({j.name: j.limit.lower for j in movable})
    for j in movable:
        for corners in _boxes_in_body_frame(urdf, j.child, body):
            lo, hi = corners.min(0), corners.max(0)
            for blo, bhi in body_boxes:
                overlap = np.minimum(hi, bhi) - np.maximum(lo, blo)
                assert overlap.min() <= 1e-9, f"{j.child} overlaps the body when closed"
    part_boxes = []
    for visual in urdf.link_map[body].visuals:
        v, _ = _read_obj(Path(urdf._filename_handler(visual.geometry.mesh.filename)))
        part_boxes.append((v.min(0) + 1e-3, v.max(0) - 1e-3))
    for cfg in ({j.name: infos[name].default_state[j.name][1] for j in movable},
                {j.name: j.limit.upper for j in movable}):
        urdf.update_cfg(cfg)
        for j in movable:
            if j.type != "revolute":
                continue
            pts = np.concatenate([_fill_box(c) for c in _boxes_in_body_frame(urdf, j.child, body)])
            for lo, hi in part_boxes:
                inside = np.all((pts > lo) & (pts < hi), axis=1)
                assert not inside.any(), f"{j.child} swings into the body"


@pytest.mark.parametrize("name", list(EXPECTED))
def test_meshes_watertight_small_and_coloured(infos, name):
    root = infos[name].asset_dir
    n_tris = 0
    for obj in sorted((root / "textured_objs").glob("*.obj")):
        v, f = _read_obj(obj)
        assert len(v) % 8 == 0 and len(f) == 12 * (len(v) // 8)
        for k in range(len(v) // 8):
            box = trimesh.Trimesh(v[8 * k:8 * k + 8], f[12 * k:12 * k + 12] - 8 * k, process=False)
            assert box.is_watertight and box.is_winding_consistent and box.volume > 0, obj.name
        n_tris += len(f)
    assert 100 <= n_tris <= 5000
    # The first part of each link is coloured apart from every other link's first part.
    urdf = _load(infos[name])
    firsts = []
    for link in urdf.link_map.values():
        if link.visuals:
            mtl = Path(urdf._filename_handler(link.visuals[0].geometry.mesh.filename)).with_suffix(".mtl")
            firsts.append([ln for ln in mtl.read_text().splitlines() if ln.startswith(("Kd", "map_Kd"))])
    assert len({tuple(x) for x in firsts}) == len(firsts)


def test_world_frame_is_z_up_front_minus_x(infos):
    """The cabinet (0.9 wide, 1.0 tall, 0.5 deep in the mesh frame) stands z up, its front towards -x."""
    urdf = _load(infos["cabinet"])
    urdf.update_cfg({"joint_0": 0.0, "joint_1": 0.0})
    lo, hi = urdf.scene.bounds
    size = hi - lo
    assert size[2] == pytest.approx(1.0, abs=1e-6) and size[1] == pytest.approx(0.9, abs=1e-6)
    assert 0.5 < size[0] < 0.6  # depth plus the fronts and handles, which stick out at -x
    door = _link_vertices(urdf, "link_0")
    assert door[:, 0].max() < lo[0] + 0.06


def test_build_is_deterministic(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for root in (a, b):
        for name in EXPECTED:
            scenes.get_scene(name, root)
    files_a = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert files_a == files_b and len(files_a) > 6 * 5
    for rel in files_a:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel


def test_cache_is_atomic(tmp_path):
    def failing(tmp: Path) -> None:
        (tmp / "mobility.urdf").write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        ensure_built("cabinet", failing, tmp_path)
    assert list((tmp_path / "scenes").iterdir()) == []  # nothing half-written, no temporary left over
    info = scenes.get_scene("cabinet", tmp_path)
    stamp = (info.asset_dir / "mobility.urdf").stat().st_mtime_ns
    assert scenes.get_scene("cabinet", tmp_path).asset_dir == info.asset_dir
    assert (info.asset_dir / "mobility.urdf").stat().st_mtime_ns == stamp  # reused, not rewritten
    assert len(list((tmp_path / "scenes").iterdir())) == 1


def test_cache_env_variable(tmp_path, monkeypatch):
    monkeypatch.setenv("IAAO_TWIN_CACHE", str(tmp_path))
    info = scenes.get_scene("oven")
    assert info.asset_dir.parent == tmp_path / "scenes" and (info.asset_dir / "mobility.urdf").is_file()


def test_sapien_loads_every_scene(infos):
    icd = Path("/usr/share/vulkan/icd.d/lvp_icd.json")
    if "VK_ICD_FILENAMES" not in os.environ and icd.is_file():
        os.environ["VK_ICD_FILENAMES"] = str(icd)  # CPU rendering (Mesa lavapipe) before importing sapien
    sapien = pytest.importorskip("sapien")
    scene = sapien.Scene()
    for name, info in infos.items():
        loader = scene.create_urdf_loader()
        loader.fix_root_link = True
        art = loader.load(str(info.asset_dir / "mobility.urdf"))
        assert art is not None, name
        joints = art.get_active_joints()
        assert {j.name: j.type.removesuffix("_unwrapped") for j in joints} == EXPECTED[name], name
        limits = np.concatenate([j.get_limits() for j in joints])
        urdf = _load(info)
        np.testing.assert_allclose(limits, [[urdf.joint_map[j.name].limit.lower, urdf.joint_map[j.name].limit.upper]
                                            for j in joints], atol=1e-6)
        art.set_qpos(np.array([info.default_state[j.name][1] for j in joints]))
        # SAPIEN's link poses agree with yourdfpy's forward kinematics.
        urdf.update_cfg({j.name: info.default_state[j.name][1] for j in joints})
        for link in art.get_links():
            np.testing.assert_allclose(link.entity_pose.to_transformation_matrix(),
                                       urdf.get_transform(link.name, "base"), atol=1e-5)


def test_concurrent_builds_share_one_folder(tmp_path):
    """Several processes building the same scene at once all get the same complete folder."""
    import subprocess
    import sys

    code = "import sys, scenes; print(scenes.get_scene('storage', sys.argv[1]).asset_dir)"
    procs = [subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE, text=True,
                              cwd=Path(__file__).resolve().parents[1]) for _ in range(4)]
    outs = {p.communicate(timeout=60)[0].strip() for p in procs}
    assert all(p.returncode == 0 for p in procs)
    assert len(outs) == 1 and (Path(outs.pop()) / "mobility.urdf").is_file()
    assert len(list((tmp_path / "scenes").iterdir())) == 1  # no temporary folders left behind


def test_build_scene_into_a_folder(tmp_path, infos):
    out = scenes.build_scene("fridge", tmp_path / "fridge")
    assert (out / "mobility.urdf").read_bytes() == (infos["fridge"].asset_dir / "mobility.urdf").read_bytes()
    with pytest.raises(UserError, match="not empty"):
        scenes.build_scene("fridge", out)
    scenes.build_scene("oven", out, overwrite=True)
    assert "Oven" in (out / "meta.json").read_text()
