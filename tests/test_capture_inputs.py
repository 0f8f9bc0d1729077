"""Bad input to `iaao-twin capture`, joint-state choice, camera rig, depth noise model and driver selection.

None of these render: every bad input is refused before SAPIEN starts.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from iaao_twin import cli
from iaao_twin.errors import UserError
from sim_capture import renderer as rnd
from sim_capture.asset import load_asset
from sim_capture.camera_rig import make_rig
from sim_capture.depth_noise import apply_depth_noise, edge_pixels
from sim_capture.states import MIN_MOTION_FRACTION, choose_states, parse_state_arg

URDF = """<?xml version="1.0"?>
<robot name="t">
  <link name="base"><visual><geometry><mesh filename="textured_objs/body.obj"/></geometry></visual></link>
  <link name="door"><visual><geometry><box size="0.1 0.5 0.5"/></geometry></visual></link>
  <link name="wheel"><visual><geometry><sphere radius="0.1"/></geometry></visual></link>
  <joint name="hinge" type="revolute"><parent link="base"/><child link="door"/>
    <origin xyz="0.3 0 0"/><axis xyz="0 0 1"/><limit lower="0" upper="1.5"/></joint>
  <joint name="spin" type="continuous"><parent link="base"/><child link="wheel"/>
    <origin xyz="0 0 0.5"/><axis xyz="0 1 0"/></joint>
</robot>
"""
OBJ = "v 0 0 0\nv 0.5 0 0\nv 0 0.5 0\nv 0 0 0.5\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"


@pytest.fixture
def asset_dir(tmp_path) -> Path:
    d = tmp_path / "asset"
    (d / "textured_objs").mkdir(parents=True)
    (d / "mobility.urdf").write_text(URDF)
    (d / "textured_objs" / "body.obj").write_text(OBJ)
    (d / "semantics.txt").write_text("door hinge door\nwheel hinge wheel\nbase heavy body\n")
    return d


def _run_fails(capsys, argv: list[str], out: Path, expect: str) -> None:
    """The CLI exits 2 with one `error:` line containing `expect` and leaves nothing at `out`."""
    existed = out.exists()
    before = sorted(p.name for p in out.parent.iterdir()) if out.parent.exists() else []
    code = cli.main(["capture", *argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("error: ") and expect in err[0], err
    after = sorted(p.name for p in out.parent.iterdir()) if out.parent.exists() else []
    assert after == before  # no temp folder, no half-written output
    assert out.exists() == existed


def test_missing_urdf(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    _run_fails(capsys, [str(tmp_path / "empty"), "-o", str(tmp_path / "o")], tmp_path / "o", "mobility.urdf is missing")


def test_missing_folder(tmp_path, capsys):
    _run_fails(capsys, [str(tmp_path / "nope"), "-o", str(tmp_path / "o")], tmp_path / "o", "not found")


def test_unknown_scene_name(tmp_path, capsys):
    _run_fails(capsys, ["no_such_scene", "-o", str(tmp_path / "o")], tmp_path / "o", "neither a built-in scene")


def test_invalid_urdf(asset_dir, tmp_path, capsys):
    (asset_dir / "mobility.urdf").write_text("<robot name='x'><link name='a'>")
    _run_fails(capsys, [str(asset_dir), "-o", str(tmp_path / "o")], tmp_path / "o", "not a valid URDF")


def test_urdf_joint_naming_unknown_link(asset_dir, tmp_path, capsys):
    (asset_dir / "mobility.urdf").write_text(URDF.replace('<child link="door"/>', '<child link="dor"/>'))
    _run_fails(capsys, [str(asset_dir), "-o", str(tmp_path / "o")], tmp_path / "o", "'dor'")


def test_missing_mesh_file(asset_dir, tmp_path, capsys):
    (asset_dir / "textured_objs" / "body.obj").unlink()
    _run_fails(capsys, [str(asset_dir), "-o", str(tmp_path / "o")], tmp_path / "o", "body.obj (link base) is missing")


def test_no_movable_joint(asset_dir, tmp_path, capsys):
    text = URDF.replace('type="revolute"', 'type="fixed"').replace('type="continuous"', 'type="fixed"')
    (asset_dir / "mobility.urdf").write_text(text)
    _run_fails(capsys, [str(asset_dir), "-o", str(tmp_path / "o")], tmp_path / "o", "no movable joint")


def test_unknown_joint_name(asset_dir, tmp_path, capsys):
    _run_fails(capsys, [str(asset_dir), "-o", str(tmp_path / "o"), "--joints", "hinge,flap"], tmp_path / "o",
               "'flap' does not exist")


def test_value_outside_limits(asset_dir, tmp_path, capsys):
    _run_fails(capsys, [str(asset_dir), "-o", str(tmp_path / "o"), "--state", "hinge=0:2.5"], tmp_path / "o",
               "outside the joint's limits [0, 1.5]")


def test_bad_state_syntax(asset_dir, tmp_path, capsys):
    _run_fails(capsys, [str(asset_dir), "-o", str(tmp_path / "o"), "--state", "hinge=0"], tmp_path / "o",
               "NAME=START:END")


def test_zero_views(asset_dir, tmp_path, capsys):
    _run_fails(capsys, [str(asset_dir), "-o", str(tmp_path / "o"), "--views", "0"], tmp_path / "o", "at least 1 view")


def test_negative_seed(asset_dir, tmp_path, capsys):  # numpy's ValueError before
    _run_fails(capsys, [str(asset_dir), "-o", str(tmp_path / "o"), "--seed", "-1"], tmp_path / "o", "--seed -1")


def test_nothing_moves(asset_dir, tmp_path, capsys):
    _run_fails(capsys, [str(asset_dir), "-o", str(tmp_path / "o"), "--joints", "hinge", "--state", "hinge=0.5:0.5"],
               tmp_path / "o", "no joint")


def test_non_empty_output_without_overwrite(asset_dir, tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    _run_fails(capsys, [str(asset_dir), "-o", str(out)], out, "--overwrite")
    assert (out / "keep.txt").read_text() == "mine"


def test_missing_output_option(asset_dir, capsys):
    assert cli.main(["capture", str(asset_dir)]) == 2
    assert "-o CAPTURE" in capsys.readouterr().err


def test_semantics_and_primitives_are_read(asset_dir):
    a = load_asset(asset_dir)
    assert [v.kind for v in a.links["door"].visuals] == ["box"]
    assert a.links["door"].label == "door"
    assert a.joints["spin"].limit is None and a.joints["hinge"].limit == (0.0, 1.5)


def test_default_states_are_seeded_inside_limits_and_move_enough(asset_dir):
    a = load_asset(asset_dir)
    s0 = choose_states(a, seed=0)
    assert s0 == choose_states(a, seed=0)
    assert s0 != choose_states(a, seed=1)
    h = s0["hinge"]
    assert 0 <= min(h.start, h.end) and max(h.start, h.end) <= 1.5
    assert abs(h.end - h.start) >= MIN_MOTION_FRACTION * 1.5 - 1e-12
    w = s0["spin"]  # continuous: finite sampled range
    assert np.isfinite([w.start, w.end]).all() and w.moving
    assert w.sample_range[1] - w.sample_range[0] < 2 * np.pi + 1e-9


def test_joints_option_keeps_others_at_start(asset_dir):
    a = load_asset(asset_dir)
    s = choose_states(a, seed=0, joints=["spin"])
    assert s["spin"].moving and not s["hinge"].moving
    assert s["spin"] == choose_states(a, seed=0)["spin"]  # picking joints does not reshuffle them


def test_explicit_state_and_scene_defaults(asset_dir):
    a = load_asset(asset_dir)
    s = choose_states(a, seed=0, default_state={"hinge": (0.0, 1.0)}, explicit={"spin": (0.0, 3.0)})
    assert (s["hinge"].start, s["hinge"].end) == (0.0, 1.0)
    assert (s["spin"].start, s["spin"].end) == (0.0, 3.0)
    s = choose_states(a, seed=0, default_state={"hinge": (0.0, 1.0)})
    assert not s["spin"].moving  # a scene joint without defaults stays put
    assert parse_state_arg("a_b=-0.5:1e-1") == ("a_b", -0.5, 0.1)


def test_rig_fits_the_bounding_sphere_in_view():
    lo, hi = np.array([-0.5, -0.3, 0.0]), np.array([0.5, 0.3, 1.2])
    rig = make_rig(lo, hi, 40, 128, 45.0, np.random.default_rng(0))
    centre, radius = (lo + hi) / 2, np.linalg.norm(hi - lo) / 2
    from iaao_twin.cameras import project

    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    for T in rig.poses:
        assert T[2, 3] > centre[2]
        uv, z = project(corners, rig.K_cv, T)
        assert np.all(z > rig.near) and np.all(z < rig.far)
        assert np.all((uv > 0) & (uv < 128))
        assert np.isclose(np.linalg.norm(T[:3, 3] - centre), rig.distance)
    assert rig.distance < 1.2 * radius / np.sin(np.deg2rad(22.5))  # not farther than needed


def test_depth_noise_grows_with_depth_squared():
    rng = np.random.default_rng(0)
    H = W = 200
    out = {}
    for z in (1.0, 2.0):
        depth = np.full((H, W), z)
        pts = np.stack([np.zeros((H, W)), np.zeros((H, W)), -depth], axis=-1)
        pts[..., 0] = np.linspace(-0.01, 0.01, W)[None, :]  # a fronto-parallel plane
        pts[..., 1] = np.linspace(-0.01, 0.01, H)[:, None]
        noisy = apply_depth_noise(depth, pts, 1.5, rng)
        inner = noisy[5:-5, 5:-5]
        assert (inner > 0).mean() > 0.99  # no dropouts inside a frontal plane
        out[z] = np.std(inner[inner > 0] - z)
    assert 1.0e-3 < out[1.0] < 2.5e-3
    assert 3.0 < out[2.0] / out[1.0] < 5.0
    assert np.array_equal(apply_depth_noise(depth, pts, 0.0, rng), depth.astype(np.float32))


def test_depth_noise_drops_grazing_and_edge_pixels():
    rng = np.random.default_rng(0)
    H = W = 100
    # a plane seen at ~85 degrees: depth rises steeply across the image
    x = np.linspace(-0.05, 0.05, W)[None, :].repeat(H, 0)
    y = np.linspace(-0.05, 0.05, H)[:, None].repeat(W, 1)
    z = 1.0 + 11.4 * x  # tan(85 deg) ~ 11.4
    pts = np.stack([x * z, y * z, -z], axis=-1)
    noisy = apply_depth_noise(z, pts, 1.5, rng)
    assert (noisy[2:-2, 2:-2] > 0).mean() < 0.3
    d = np.zeros((20, 20))
    d[5:15, 5:15] = 1.0
    assert edge_pixels(d).sum() == 36  # the square's border ring


def test_vulkan_choice(monkeypatch, tmp_path):
    monkeypatch.delenv("VK_ICD_FILENAMES", raising=False)
    monkeypatch.setattr(rnd, "nvidia_present", lambda: False)
    lvp = tmp_path / "lvp_icd.json"
    lvp.write_text("{}")
    monkeypatch.setattr(rnd, "LVP_CANDIDATES", (lvp,))
    assert rnd.choose_vulkan().icd == str(lvp)
    monkeypatch.setattr(rnd, "nvidia_present", lambda: True)
    assert rnd.choose_vulkan().icd is None  # the GPU driver is used as installed
    monkeypatch.setattr(rnd, "nvidia_present", lambda: False)
    monkeypatch.setattr(rnd, "LVP_CANDIDATES", (tmp_path / "none.json",))
    with pytest.raises(UserError, match="scripts/setup.sh"):
        rnd.choose_vulkan()
    monkeypatch.setattr(rnd.ctypes.util, "find_library", lambda name: None)
    with pytest.raises(UserError, match="libvulkan"):
        rnd.choose_vulkan()


def test_help_lists_every_option(capsys):
    with pytest.raises(SystemExit):
        cli.main(["capture", "--help"])
    text = capsys.readouterr().out
    for opt in ("--views", "--resolution", "--fov", "--seed", "--joints", "--state", "--misalign", "--depth-noise",
                "--object-size", "--overwrite", "--list-scenes", "-o"):
        assert opt in text


def test_list_scenes(capsys):
    assert cli.main(["capture", "--list-scenes"]) == 0
    text = capsys.readouterr().out
    assert "cabinet" in text and "(default)" in text


def test_broken_vulkan_driver_gives_one_line_and_the_fix(asset_dir, tmp_path):
    """A process whose Vulkan driver cannot render (here: a missing ICD file) stops with the set-up hint."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, VK_ICD_FILENAMES=str(tmp_path / "missing_icd.json"))
    out = tmp_path / "o"
    r = subprocess.run([sys.executable, "-m", "iaao_twin.cli", "capture", str(asset_dir), "-o", str(out),
                        "--views", "1", "--resolution", "32"], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "no usable Vulkan device" in lines[0] and "scripts/setup.sh" in lines[0]
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["asset"]


def test_scene_default_outside_limits_is_refused(asset_dir):
    a = load_asset(asset_dir)
    with pytest.raises(UserError, match="default state hinge=0:9"):
        choose_states(a, seed=0, default_state={"hinge": (0.0, 9.0)})
    with pytest.raises(UserError, match="does not have as a movable joint"):
        choose_states(a, seed=0, default_state={"nope": (0.0, 1.0)})
