"""Rendered checks of `sim_capture.capture` (real SAPIEN rendering at small sizes).

One capture per source is shared across the tests of this module (module-scoped fixtures), so the suite
pays SAPIEN's shader compilation once and a few dozen small views.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from iaao_twin.cameras import backproject
from iaao_twin.capture_format import load_capture
from iaao_twin.fsutil import read_json
from iaao_twin.joints import Joint, transform_points
from sim_capture.capture import CaptureConfig, capture

REAL_ASSET = "45940"  # storage unit: two revolute doors and a drawer
# An asset made of URDF primitives only (box, cylinder, sphere), two of them on one link behind a revolute
# joint whose origin is rotated, plus a helper-free continuous wheel.
PRIMITIVES_URDF = """<?xml version="1.0"?>
<robot name="prims">
  <link name="base"><visual><origin xyz="0 0 0.25"/><geometry><box size="0.6 0.4 0.5"/></geometry></visual></link>
  <link name="arm">
    <visual><geometry><cylinder radius="0.1" length="0.3"/></geometry></visual>
    <visual><origin xyz="0.25 0 0"/><geometry><sphere radius="0.08"/></geometry></visual>
  </link>
  <link name="wheel"><visual><geometry><cylinder radius="0.12" length="0.05"/></geometry></visual></link>
  <joint name="hinge" type="revolute"><parent link="base"/><child link="arm"/>
    <origin xyz="0 0 0.62" rpy="1.5708 0 0"/><axis xyz="0 0 1"/><limit lower="0" upper="1.5"/></joint>
  <joint name="spin" type="continuous"><parent link="base"/><child link="wheel"/>
    <origin xyz="0.33 0 0.25" rpy="0 1.5708 0"/><axis xyz="0 0 1"/></joint>
</robot>
"""


def _capture(out: Path, source: str, **kw) -> Path:
    cfg = CaptureConfig(source=source, output=out, views=kw.pop("views", 6), resolution=kw.pop("resolution", 96),
                        progress=False, **kw)
    return capture(cfg)


@pytest.fixture(scope="module")
def cabinet(tmp_path_factory) -> Path:
    return _capture(tmp_path_factory.mktemp("cap") / "cabinet", "cabinet")


@pytest.fixture(scope="module")
def real(tmp_path_factory, shared_assets) -> Path:
    return _capture(tmp_path_factory.mktemp("cap") / "real", str(shared_assets / REAL_ASSET))


@pytest.fixture(scope="module")
def misaligned(tmp_path_factory) -> Path:
    return _capture(tmp_path_factory.mktemp("cap") / "mis", "cabinet", views=4, resolution=64, misalign_deg=30.0,
                    seed=3)


@pytest.fixture(scope="module")
def primitives(tmp_path_factory) -> Path:
    asset = tmp_path_factory.mktemp("asset") / "prims"
    asset.mkdir()
    (asset / "mobility.urdf").write_text(PRIMITIVES_URDF)
    return _capture(tmp_path_factory.mktemp("cap") / "prims", str(asset))


@pytest.fixture(params=["cabinet", "real", "primitives"])
def any_capture(request) -> Path:
    return request.getfixturevalue(request.param)


def _load_mesh(path: Path) -> trimesh.Trimesh:
    return trimesh.load(path, process=False, force="mesh")


def _state_mesh(cap: Path, gt: dict, state: str) -> trimesh.Trimesh:
    parts = [_load_mesh(cap / "gt" / "meshes" / f"{state}_static.ply")]
    parts += [_load_mesh(cap / "gt" / j[f"mesh_{state}"]) for j in gt["joints"] if j[f"mesh_{state}"]]
    return trimesh.util.concatenate(parts)


def test_load_capture_reads_what_capture_writes(any_capture):
    cap = load_capture(any_capture)
    meta = read_json(any_capture / "capture.json")
    for st in (cap.start, cap.end):
        assert len(st.frames) == meta["views_per_state"]
        assert (st.w, st.h) == (meta["resolution"], meta["resolution"])
        assert st.load_rgb(0).shape == (st.h, st.w, 3)
        assert st.load_mask(0).any()
    # every CLI option is recorded
    for key in ("views", "resolution", "fov_deg", "seed", "joints", "states", "misalign_deg", "depth_noise_mm",
                "object_size_m", "overwrite"):
        assert key in meta["options"]
    assert (any_capture / "contact_sheet.png").is_file()


def test_cameras_on_upper_hemisphere_looking_at_the_object(cabinet):
    cap = load_capture(cabinet)
    gt = read_json(cabinet / "gt" / "gt.json")
    for name, st in cap.states.items():
        v = _state_mesh(cabinet, gt, name).vertices
        centre = (v.min(axis=0) + v.max(axis=0)) / 2
        for f in st.frames:
            eye, fwd = f.T_world_cam_gl[:3, 3], -f.T_world_cam_gl[:3, 2]
            assert eye[2] > centre[2]
            to_c = (centre - eye) / np.linalg.norm(centre - eye)
            assert np.dot(fwd, to_c) > 0.9999
    a = np.array([f.T_world_cam_gl[:3, 3] for f in cap.start.frames])
    b = np.array([f.T_world_cam_gl[:3, 3] for f in cap.end.frames])
    assert np.min(np.linalg.norm(a[:, None] - b[None], axis=-1)) > 1e-3  # each state its own set


def test_depth_backprojects_onto_gt_meshes(any_capture):
    cap = load_capture(any_capture)
    gt = read_json(any_capture / "gt" / "gt.json")
    for name, st in cap.states.items():
        mesh = _state_mesh(any_capture, gt, name)
        pts = np.concatenate([backproject(st.load_depth_m(i), st.K_cv, f.T_world_cam_gl)[0]
                              for i, f in enumerate(st.frames)])
        pts = pts[np.random.default_rng(0).permutation(len(pts))[:6000]]
        _, dist, _ = trimesh.proximity.closest_point(mesh, pts)
        dist_mm = dist * 1000.0  # object units x 1000
        assert np.median(dist_mm) < 0.5, (name, np.median(dist_mm))
        assert np.percentile(dist_mm, 99) < 2.0, (name, np.percentile(dist_mm, 99))


def test_masks_agree_with_depth_and_segmentation(any_capture):
    cap = load_capture(any_capture)
    legend = read_json(any_capture / "gt" / "seg" / "legend.json")["ids"]
    for name, st in cap.states.items():
        for i in range(len(st.frames)):
            mask = st.load_mask(i)
            depth = st.load_depth_m(i)
            seg = np.array(Image.open(any_capture / "gt" / "seg" / name / f"{i:04d}.png"))
            assert seg.dtype == np.uint16
            assert np.array_equal(mask, depth > 0)
            assert np.array_equal(seg > 0, mask)
            assert set(np.unique(seg).tolist()) <= {int(k) for k in legend}


def test_segmentation_ids_name_the_right_parts(cabinet):
    """Pixels labelled with a moving link back-project onto that joint's GT mesh."""
    cap = load_capture(cabinet)
    gt = read_json(cabinet / "gt" / "gt.json")
    st = cap.start
    for j in gt["joints"]:
        ids = [v["id"] for v in gt["links"].values() if v["moving_joint"] == j["name"]]
        mesh = _load_mesh(cabinet / "gt" / j["mesh_start"])
        pts = []
        for i, f in enumerate(st.frames):
            seg = np.array(Image.open(cabinet / "gt" / "seg" / "start" / f"{i:04d}.png"))
            pts.append(backproject(st.load_depth_m(i), st.K_cv, f.T_world_cam_gl, np.isin(seg, ids))[0])
        pts = np.concatenate(pts)
        assert len(pts) > 100
        _, dist, _ = trimesh.proximity.closest_point(mesh, pts[:3000])
        assert np.median(dist) < 1e-3


def _yourdfpy_poses(urdf_path: Path, values: dict[str, float]) -> dict[str, np.ndarray]:
    import yourdfpy

    u = yourdfpy.URDF.load(str(urdf_path), load_meshes=False, build_collision_scene_graph=False,
                           load_collision_meshes=False)
    u.update_cfg({k: v for k, v in values.items() if k in u.actuated_joint_names})
    return {name: u.get_transform(frame_to=name) for name in u.link_map}


def _chain_motion(gt: dict, joint: dict) -> np.ndarray:
    """World motion start -> end of a joint's child: the motions of its moving ancestors, root first."""
    by_child = {j["child"]: j for j in gt["joints"]}
    chain, link = [], joint["parent"]
    while link in by_child:
        if by_child[link]["moving"]:
            chain.append(by_child[link])
        link = by_child[link]["parent"]
    M = np.eye(4)
    for j in reversed(chain):
        M = M @ Joint.from_dict(j).motion()
    return M @ Joint.from_dict(joint).motion()


def test_gt_joints_agree_with_yourdfpy_fk(any_capture):
    meta = read_json(any_capture / "capture.json")
    gt = read_json(any_capture / "gt" / "gt.json")
    urdf = Path(meta["asset"]) / "mobility.urdf"
    start = _yourdfpy_poses(urdf, {n: s["start"] for n, s in meta["states"].items()})
    end = _yourdfpy_poses(urdf, {n: s["end"] for n, s in meta["states"].items()})
    import yourdfpy

    u = yourdfpy.URDF.load(str(urdf), load_meshes=False, build_scene_graph=False)
    ujoints = {j.name: j for j in u.robot.joints}
    assert {j["name"] for j in gt["joints"]} == {n for n, j in ujoints.items() if j.type != "fixed"}
    for j in gt["joints"]:
        uj = ujoints[j["name"]]
        T_axis = start[uj.parent] @ uj.origin
        d = T_axis[:3, :3] @ (uj.axis / np.linalg.norm(uj.axis))
        assert np.allclose(j["axis"]["direction"], d, atol=1e-6)
        assert np.linalg.norm(np.cross(np.array(j["axis"]["origin"]) - T_axis[:3, 3], d)) < 1e-6
        if not j["moving"]:
            assert j["value_start"] == j["value_end"] and j["mesh_start"] is None
            continue
        M = _chain_motion(gt, j)
        for link, info in gt["links"].items():
            if info["moving_joint"] == j["name"]:
                assert np.allclose(end[link], M @ start[link], atol=1e-6), link
        if j["mesh_start"]:
            a = _load_mesh(any_capture / "gt" / j["mesh_start"]).vertices
            b = _load_mesh(any_capture / "gt" / j["mesh_end"]).vertices
            assert np.abs(transform_points(M, a) - b).max() < 1e-5
    a = _load_mesh(any_capture / "gt" / "meshes" / "start_static.ply").vertices
    b = _load_mesh(any_capture / "gt" / "meshes" / "end_static.ply").vertices
    assert np.abs(a - b).max() < 1e-5
    assert np.allclose(gt["global_motion"], np.eye(4))


def test_trans_json_matches_gt(any_capture):
    gt = read_json(any_capture / "gt" / "gt.json")
    trans = read_json(any_capture / "gt" / "trans.json")
    infos = trans["trans_info"] if isinstance(trans["trans_info"], list) else [trans["trans_info"]]
    moving = [j for j in gt["joints"] if j["moving"]]
    assert [t["name"] for t in infos] == [j["name"] for j in moving]
    for t, j in zip(infos, moving):
        kind = "rotate" if j["type"] == "revolute" else "translate"
        assert t["type"] == kind
        scale = np.rad2deg(1.0) if kind == "rotate" else 1.0
        assert np.isclose(t[kind]["r"] - t[kind]["l"], (j["value_end"] - j["value_start"]) * scale)
        assert np.allclose(t["axis"]["d"], j["axis"]["direction"])


def test_misalign_moves_every_end_part_by_the_global_motion(misaligned):
    gt = read_json(misaligned / "gt" / "gt.json")
    meta = read_json(misaligned / "capture.json")
    G = np.array(gt["global_motion"])  # end-state world -> start-state world
    assert not np.allclose(G, np.eye(4), atol=1e-3)
    assert np.allclose(G @ np.array(meta["misalign"]["T_world_root_end"]), np.eye(4), atol=1e-9)
    angle = np.rad2deg(np.arccos(np.clip((np.trace(G[:3, :3]) - 1) / 2, -1, 1)))
    assert angle <= 30.0 + 1e-6
    assert np.allclose(G[2, :3], [0, 0, 1])  # rotation about z only
    a = _load_mesh(misaligned / "gt" / "meshes" / "start_static.ply").vertices
    b = _load_mesh(misaligned / "gt" / "meshes" / "end_static.ply").vertices
    assert np.abs(transform_points(G, b) - a).max() < 1e-5
    for j in gt["joints"]:
        if j["moving"]:
            a = _load_mesh(misaligned / "gt" / j["mesh_start"]).vertices
            b = _load_mesh(misaligned / "gt" / j["mesh_end"]).vertices
            assert np.abs(transform_points(G, b) - transform_points(Joint.from_dict(j).motion(), a)).max() < 1e-5
    # the end cameras see the moved object: its depth lands on the end-state meshes
    cap = load_capture(misaligned)
    mesh = _state_mesh(misaligned, gt, "end")
    pts = np.concatenate([backproject(cap.end.load_depth_m(i), cap.end.K_cv, f.T_world_cam_gl)[0]
                          for i, f in enumerate(cap.end.frames)])
    _, dist, _ = trimesh.proximity.closest_point(mesh, pts[::7])
    assert np.median(dist) * 1000 < 0.5


def test_seed_makes_the_capture_repeat(tmp_path, cabinet):
    again = _capture(tmp_path / "again", "cabinet")
    a, b = load_capture(cabinet), load_capture(again)
    for s in ("start", "end"):
        assert all(np.array_equal(x.T_world_cam_gl, y.T_world_cam_gl)
                   for x, y in zip(a.states[s].frames, b.states[s].frames))
        assert np.array_equal(a.states[s].load_depth_m(2), b.states[s].load_depth_m(2))
    assert read_json(cabinet / "gt" / "gt.json")["joints"] == read_json(again / "gt" / "gt.json")["joints"]


def test_depth_noise_is_realistic(tmp_path, cabinet):
    noisy = _capture(tmp_path / "noisy", "cabinet", depth_noise_mm=3.0, object_size_m=0.5)
    meta = read_json(noisy / "capture.json")
    assert meta["depth_noise"]["sigma_mm_at_1m"] == 3.0 and meta["object_size_m"] == 0.5
    assert np.isclose(meta["metres_per_unit"], 0.5 / meta["object_size_units"])
    a, b = load_capture(cabinet), load_capture(noisy)
    d0, d1 = a.start.load_depth_m(1), b.start.load_depth_m(1)
    both = (d0 > 0) & (d1 > 0)
    assert np.array_equal(a.start.load_mask(1), b.start.load_mask(1))  # the mask stays exact
    assert (d1 > 0).sum() < (d0 > 0).sum()  # dropouts
    err_mm_phys = np.abs(d1 - d0)[both] * meta["metres_per_unit"] * 1000
    z_m = d0[both] * meta["metres_per_unit"]
    assert 0.3 < np.median(err_mm_phys / (3.0 * z_m**2)) < 2.0  # sigma grows with z^2


def test_cli_records_every_option(tmp_path, capsys):
    from iaao_twin import cli

    out = tmp_path / "c"
    code = cli.main(["capture", "cabinet", "-o", str(out), "--views", "3", "--resolution", "48", "--fov", "50",
                     "--seed", "5", "--joints", "joint_1", "--state", "joint_1=0.02:0.2", "--misalign",
                     "--depth-noise", "1.5", "--object-size", "0.6"])
    assert code == 0
    text = capsys.readouterr().out
    assert "Captured" in text and "joint_1" in text and len(text.strip().splitlines()) == 1
    meta = read_json(out / "capture.json")
    o = meta["options"]
    assert (o["views"], o["resolution"], o["fov_deg"], o["seed"]) == (3, 48, 50.0, 5)
    assert o["joints"] == ["joint_1"] and o["states"] == {"joint_1": [0.02, 0.2]}
    assert o["misalign_deg"] == 30.0 and o["depth_noise_mm"] == 1.5 and o["object_size_m"] == 0.6
    assert meta["states"]["joint_1"] == {"start": 0.02, "end": 0.2, "moving": True}
    assert meta["states"]["joint_0"]["moving"] is False
    gt = read_json(out / "gt" / "gt.json")
    assert [j["moving"] for j in gt["joints"]] == [False, True]
    assert gt["joints"][1]["mesh_start"] == "meshes/start_dynamic_0.ply"
    # --overwrite replaces the folder
    assert cli.main(["capture", "cabinet", "-o", str(out), "--views", "2", "--resolution", "32", "--overwrite"]) == 0
    assert read_json(out / "capture.json")["options"]["views"] == 2
