"""End-to-end reconstruction on small synthetic captures (open3d ray casting), and bad inputs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from iaao_twin.cli import main
from iaao_twin.errors import UserError
from iaao_twin.joints import Joint
from iaao_twin.reconstruct import ReconstructConfig, reconstruct
from iaao_twin.twin_format import load_twin

from test_recon_synthetic import make_capture


@pytest.fixture(scope="module")
def cabinet(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cap") / "cabinet"
    make_capture(out, "cabinet", views=24, res=192, misalign_deg=70, misalign_t=(0.3, -0.2, 0.0))
    return out


def _axis_err_deg(a, b):
    return float(np.degrees(np.arccos(min(1.0, abs(float(np.dot(a, b)))))))


def test_cabinet_door_and_drawer_recovered(cabinet, tmp_path):
    res = reconstruct(ReconstructConfig(capture=cabinet, out=tmp_path / "twin", progress=False))
    gt = [Joint.from_dict(j) for j in json.loads((cabinet / "gt" / "gt.json").read_text())["joints"]]
    twin = load_twin(tmp_path / "twin")
    assert sorted(j.type for j in twin.joints) == ["prismatic", "revolute"]
    for g in gt:
        j = next(j for j in twin.joints if j.type == g.type)
        assert _axis_err_deg(j.direction, g.direction) < 1.0
        if g.type == "revolute":
            assert np.linalg.norm(np.cross(j.origin - g.origin, g.direction)) < 0.01
            assert abs(abs(j.value_end - j.value_start) - abs(g.value_end - g.value_start)) < np.deg2rad(1)
        else:
            assert abs(abs(j.value_end - j.value_start) - abs(g.value_end - g.value_start)) < 0.01
        assert j.residual is not None and 0 <= j.confidence <= 1
    for f in ("gaussians_start.ply", "gaussians_end.ply", "labels_start.npy", "summary.png", "twin.json"):
        assert (tmp_path / "twin" / f).is_file()
    assert len(np.load(tmp_path / "twin" / "labels_start.npy")) == res.labels_start.shape[0]
    gm = np.array(json.loads((cabinet / "gt" / "gt.json").read_text())["global_motion"])
    assert np.abs(twin.global_motion - gm).max() < 5e-3
    assert set(twin.timings) >= {"gaussians", "global_align", "moving_parts", "joint_fit", "part_mesh"}
    assert twin.extra["capture"] == str(cabinet.resolve())  # for evaluate's default ground truth


def test_no_motion_is_one_rigid_body(tmp_path):
    cap = tmp_path / "still"
    make_capture(cap, "laptop", views=8, res=96, values=(0.0,))
    res = reconstruct(ReconstructConfig(capture=cap, out=tmp_path / "twin", progress=False))
    assert res.twin.joints == []
    assert any("no articulated part" in n for n in res.twin.notes)
    assert not any("changed between the states" in n for n in res.twin.notes)  # nothing did
    assert [p.id for p in res.twin.parts] == ["base"]


def _copy(cabinet: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "cap"
    shutil.copytree(cabinet, dst)
    return dst


def _edit_transforms(cap: Path, state: str, fn) -> None:
    p = cap / state / "transforms.json"
    tf = json.loads(p.read_text())
    fn(tf)
    p.write_text(json.dumps(tf))


def _turn_world_to_y_up(cap: Path) -> None:
    """Every camera of both states turned a quarter about world x: the capture as a y-up world holds it."""
    R = np.eye(4)
    R[1:3, 1:3] = [[0.0, -1.0], [1.0, 0.0]]
    for state in ("start", "end"):
        _edit_transforms(cap, state, lambda tf: [f.update(transform_matrix=(R @ np.array(f["transform_matrix"]))
                                                          .tolist()) for f in tf["frames"]])


@pytest.mark.parametrize("case, message", [
    ("missing_state", "state folder"),
    ("few_views", "at least 3"),
    ("zero_depth", "zero or invalid"),
    ("non_rigid", "not a rigid"),
    ("size_mismatch", "transforms.json says"),
    ("unreadable", "cannot be read"),
    ("depth_8bit", "is 8-bit"),
    ("frames_not_a_list", "frames must be a list"),
    ("depth_factor_not_a_number", "depth_unit_scale_factor must be positive"),
    ("one_pose", "distinct transform_matrix"),
    ("depth_in_two_views", "only 2 of its 24 views"),
    ("zero_focal", "positive focal lengths"),
    ("negative_focal", "positive focal lengths"),
    ("principal_point_off", "must lie in the"),
    # the usual convention mistakes load and back-project fine; the views' disagreement names them
    ("opencv_poses", "read as OpenCV camera-to-world matrices"),
    ("world_to_camera", "read as OpenGL world-to-camera matrices"),
    ("depth_in_metres", "divide depth_unit_scale_factor by 1000"),
    ("y_up", "world -y looks up"),
])
def test_bad_inputs_give_one_error_line_and_write_nothing(cabinet, tmp_path, capsys, case, message):
    cap = _copy(cabinet, tmp_path)
    if case == "missing_state":
        shutil.rmtree(cap / "end")
    elif case == "few_views":
        _edit_transforms(cap, "end", lambda tf: tf.update(frames=tf["frames"][:2]))
    elif case == "zero_depth":
        for f in (cap / "start" / "depth").iterdir():
            Image.fromarray(np.zeros((192, 192), np.uint16)).save(f)
    elif case == "non_rigid":
        _edit_transforms(cap, "start", lambda tf: tf["frames"][1]["transform_matrix"][0].__setitem__(0, 2.0))
    elif case == "size_mismatch":
        Image.fromarray(np.zeros((50, 60, 3), np.uint8)).save(cap / "end" / "rgb" / "0003.png")
    elif case == "unreadable":
        (cap / "start" / "depth" / "0002.png").write_bytes(b"not a png")
    elif case == "frames_not_a_list":
        _edit_transforms(cap, "start", lambda tf: tf.update(frames=5))
    elif case == "depth_factor_not_a_number":
        _edit_transforms(cap, "end", lambda tf: tf.update(depth_unit_scale_factor="mm"))
    elif case == "one_pose":
        _edit_transforms(cap, "end", lambda tf: [f.update(transform_matrix=tf["frames"][0]["transform_matrix"])
                                                 for f in tf["frames"]])
    elif case == "depth_in_two_views":
        for f in sorted((cap / "start" / "depth").iterdir())[2:]:
            Image.fromarray(np.zeros((192, 192), np.uint16)).save(f)
    elif case in ("zero_focal", "negative_focal"):
        _edit_transforms(cap, "start", lambda tf: tf.update(fl_x=0.0 if case == "zero_focal" else -tf["fl_x"]))
    elif case == "principal_point_off":
        _edit_transforms(cap, "end", lambda tf: tf.update(cy=float("nan")))
    elif case == "depth_8bit":
        f = cap / "end" / "depth" / "0005.png"
        Image.fromarray((np.array(Image.open(f)) // 20).clip(0, 255).astype(np.uint8)).save(f)
    elif case == "opencv_poses":
        flip = np.diag([1.0, -1.0, -1.0, 1.0])
        _edit_transforms(cap, "end", lambda tf: [f.update(transform_matrix=(np.array(f["transform_matrix"]) @ flip)
                                                          .tolist()) for f in tf["frames"]])
    elif case == "world_to_camera":
        _edit_transforms(cap, "start", lambda tf: [f.update(transform_matrix=np.linalg.inv(f["transform_matrix"])
                                                            .tolist()) for f in tf["frames"]])
    elif case == "y_up":
        _turn_world_to_y_up(cap)
    elif case == "depth_in_metres":
        _edit_transforms(cap, "start", lambda tf: tf.update(depth_unit_scale_factor=1.0))
    out = tmp_path / "twin"
    rc = main(["reconstruct", str(cap), "-o", str(out), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("error: ") and message in err[-1]
    assert not out.exists() and not list(tmp_path.glob(".twin.tmp-*"))


def test_a_y_up_capture_reconstructs_with_no_gravity(cabinet, tmp_path):
    # the refusal's other fix: without gravity the cabinet turned to a y-up world, its body misaligned 70
    # degrees between the states, gives its door and drawer with their axes turned along (every offered turn
    # of the body worked out: a body turned 90 degrees off, taken apart into 5 parts, has less travel)
    cap = _copy(cabinet, tmp_path)
    _turn_world_to_y_up(cap)
    res = reconstruct(ReconstructConfig(capture=cap, out=tmp_path / "twin", gravity=False, progress=False))
    assert sorted(j.type for j in res.twin.joints) == ["prismatic", "revolute"]
    R = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    for g in (Joint.from_dict(j) for j in json.loads((cabinet / "gt" / "gt.json").read_text())["joints"]):
        j = next(j for j in res.twin.joints if j.type == g.type)
        assert _axis_err_deg(j.direction, R @ g.direction) < 1.0


@pytest.mark.parametrize("option", [["--voxel", "-1"], ["--points-per-state", "0"], ["--min-part-fraction", "2"],
                                    ["--min-confidence", "5"], ["--changed-share", "-1"], ["--seed", "-1"]])
def test_options_out_of_range_are_refused_before_working(cabinet, tmp_path, capsys, option):
    # --points-per-state 0 raised a ValueError and --seed -1 numpy's; the others ran and gave odd twins
    rc = main(["reconstruct", str(cabinet), "-o", str(tmp_path / "twin"), "--no-progress", *option])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith(f"error: {option[0]} ") and not (tmp_path / "twin").exists()


def test_refuses_non_empty_output_before_working(cabinet, tmp_path):
    out = tmp_path / "twin"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    with pytest.raises(UserError, match="--overwrite"):
        reconstruct(ReconstructConfig(capture=cabinet, out=out, progress=False))
    assert (out / "keep.txt").read_text() == "x"
