"""Closed-loop verification on a real SAPIEN capture of the built-in cabinet: the exported ground-truth
twin reproduces its own capture (depth error near zero), a twin with a wrong door axis clearly does not,
the drawer sweeps its full range in MuJoCo, and verify.json / the residual PNG are written."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from exporters.export import ExportConfig, export_twin
from exporters.sweep import sweep_model
from exporters.verify import VerifyConfig, verify
from iaao_twin.cli import main
from iaao_twin.gt_twin import write_gt_twin
from iaao_twin.twin_format import load_twin
from test_export_fixtures import write_box_twin

CHEAP = dict(coacd_threshold=0.2, max_hulls=8, progress=False)


@pytest.fixture(scope="module")
def cabinet_capture(tmp_path_factory) -> Path:
    import os

    os.environ.setdefault("VK_ICD_FILENAMES", "/usr/share/vulkan/icd.d/lvp_icd.json")
    from sim_capture.capture import CaptureConfig, capture

    out = tmp_path_factory.mktemp("cab") / "capture"
    capture(CaptureConfig(source="cabinet", output=out, views=5, resolution=96, contact_sheet=False,
                          progress=False))
    return out


@pytest.fixture(scope="module")
def gt_twin(cabinet_capture) -> Path:
    twin = cabinet_capture.parent / "gt_twin"
    write_gt_twin(cabinet_capture, twin)
    export_twin(ExportConfig(twin=twin, **CHEAP))
    return twin


def test_gt_twin_matches_gt(cabinet_capture, gt_twin):
    twin = load_twin(gt_twin)
    gt = json.loads((cabinet_capture / "gt" / "gt.json").read_text())
    moving = [j for j in gt["joints"] if j.get("moving", True)]
    assert [j.name for j in twin.joints] == [j["name"] for j in moving]
    assert twin.base.id == "base" and len(twin.parts) == len(moving) + 1


def test_gt_twin_round_trips(gt_twin):
    """yourdfpy and SAPIEN load the exported ground-truth URDF; joint types, axes, limits read back."""
    import os

    import yourdfpy

    twin = load_twin(gt_twin)
    u = yourdfpy.URDF.load(str(gt_twin / "urdf" / "model.urdf"), build_scene_graph=True, load_meshes=True)
    for j in twin.joints:
        uj = u.joint_map[j.name]
        assert uj.type == j.type
        np.testing.assert_allclose(uj.axis, j.direction, atol=1e-9)
        assert (uj.limit.lower, uj.limit.upper) == pytest.approx(j.limit)
    os.environ.setdefault("VK_ICD_FILENAMES", "/usr/share/vulkan/icd.d/lvp_icd.json")
    import sapien

    loader = sapien.Scene().create_urdf_loader()
    loader.fix_root_link = True
    robot = loader.load(str(gt_twin / "urdf" / "model.urdf"))
    assert sorted(j.name for j in robot.get_active_joints()) == sorted(j.name for j in twin.joints)


def test_closed_loop_of_gt_twin_is_near_zero(cabinet_capture, gt_twin):
    r = verify(VerifyConfig(twin=gt_twin, capture=cabinet_capture, progress=False))
    assert r["pass"], r["checks"]
    saved = json.loads((gt_twin / "verify.json").read_text())
    assert saved["checks"] == r["checks"]
    assert (gt_twin / "verify_depth_residual.png").is_file()
    for state in ("start", "end"):
        s = r["closed_loop"]["states"][state]
        assert s["depth_mae"] < 2e-3  # depth PNGs are whole millimetres: ~0.25 mm is quantisation
        assert s["mask_iou"] > 0.98 and s["agreement"] > 0.98
    assert all(j["rotation_error_deg"] < 1e-3 for j in r["ground_truth"]["joints"])
    assert r["kinematics"]["pass"]


def test_closed_loop_detects_a_wrong_axis(cabinet_capture, gt_twin, tmp_path):
    bad = tmp_path / "bad_twin"
    shutil.copytree(gt_twin / "parts", bad / "parts")
    data = json.loads((gt_twin / "twin.json").read_text())
    door = next(j for j in data["joints"] if j["type"] == "revolute")
    d = np.asarray(door["axis"]["direction"], dtype=float)
    tilt = np.cross(d, [1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.cross(d, [0.0, 1.0, 0.0])
    door["axis"]["direction"] = (d + 0.7 * tilt / np.linalg.norm(tilt)).tolist()  # ~35 degrees off
    (bad / "twin.json").write_text(json.dumps(data))
    export_twin(ExportConfig(twin=bad, **CHEAP))
    good = json.loads((gt_twin / "verify.json").read_text()) if (gt_twin / "verify.json").is_file() else \
        verify(VerifyConfig(twin=gt_twin, capture=cabinet_capture, progress=False))
    r = verify(VerifyConfig(twin=bad, capture=cabinet_capture, progress=False))
    end_bad, end_good = r["closed_loop"]["states"]["end"], good["closed_loop"]["states"]["end"]
    assert end_bad["depth_mae"] > 5 * end_good["depth_mae"]
    assert end_bad["agreement"] < end_good["agreement"] - 0.05
    assert not r["closed_loop"]["pass"] or not r["ground_truth"]["pass"]
    assert not r["pass"]
    # the start state does not depend on the axis: it still agrees
    assert r["closed_loop"]["states"]["start"]["depth_mae"] < 2e-3


def test_cabinet_drawer_sweeps_its_full_range(gt_twin):
    r = sweep_model(gt_twin / "mjcf" / "model.xml")
    twin = load_twin(gt_twin)
    drawer = next(j for j in twin.joints if j.type == "prismatic")
    row = next(j for j in r["joints"] if j["joint"] == drawer.name)
    assert row["pass"], row
    assert row["swept_fraction"] > 0.97
    assert row["reached_upper"] == pytest.approx(drawer.limit[1], abs=row["reach_tolerance"])
    assert all(j["pass_stable"] and j["pass_penetration"] for j in r["joints"])


def test_verify_cli_without_capture(tmp_path, capsys):
    twin = write_box_twin(tmp_path / "twin")
    assert main(["export", str(twin), "--coacd-threshold", "0.2", "--max-hulls", "6"]) == 0
    assert main(["verify", str(twin)]) == 0
    out = capsys.readouterr().out
    assert "PASS" in out
    r = json.loads((twin / "verify.json").read_text())
    assert set(r["checks"]) == {"load", "kinematics", "sweep"}


def test_ground_truth_pairs_parallel_hinges_by_their_motion(tmp_path):
    # the fridge's two doors hinge about parallel axes (40 and 70 degrees): paired by axis alone, a twin
    # whose joints are listed in the other order had each door checked against the other's motion (45940
    # failed verify by its doors' 17-degree difference while `evaluate` measured them at 0.01 degrees)
    import os

    os.environ.setdefault("VK_ICD_FILENAMES", "/usr/share/vulkan/icd.d/lvp_icd.json")
    from sim_capture.capture import CaptureConfig, capture

    cap = tmp_path / "fridge"
    capture(CaptureConfig(source="fridge", output=cap, views=4, resolution=64, contact_sheet=False,
                          progress=False))
    twin = tmp_path / "twin"
    write_gt_twin(cap, twin)
    data = json.loads((twin / "twin.json").read_text())
    assert [j["type"] for j in data["joints"]] == ["revolute", "revolute"]
    a, b = data["joints"]
    for key in ("id", "name"):
        if key in a:
            a[key], b[key] = b[key], a[key]
    (twin / "twin.json").write_text(json.dumps(data))
    export_twin(ExportConfig(twin=twin, **CHEAP))
    r = verify(VerifyConfig(twin=twin, capture=cap, progress=False))
    rows = r["ground_truth"]["joints"]
    assert sorted((row["joint"], row["gt_joint"]) for row in rows) == [("joint_0", "joint_1"),
                                                                       ("joint_1", "joint_0")]
    assert all(row["rotation_error_deg"] < 1e-3 for row in rows) and r["ground_truth"]["pass"]


def test_ground_truth_of_a_screw_composes_the_slide_and_the_turn(shared_assets, tmp_path):
    # 3763's cap turns on a helper link that slides (PartNet-Mobility's screw): the GT twin gets a part
    # without geometry for the helper, and verify compares the cap's world motion with the GT turn composed
    # with the GT slide under it (checked against the GT turn alone, the cap was 0.056 units off)
    import os

    os.environ.setdefault("VK_ICD_FILENAMES", "/usr/share/vulkan/icd.d/lvp_icd.json")
    from sim_capture.capture import CaptureConfig, capture

    cap = tmp_path / "bottle"
    capture(CaptureConfig(source=str(shared_assets / "3763"), output=cap, views=4, resolution=64,
                          contact_sheet=False, progress=False))
    twin = tmp_path / "twin"
    write_gt_twin(cap, twin)
    loaded = load_twin(twin)
    helpers = [p for p in loaded.parts if not p.mesh]
    assert len(helpers) == 1 and loaded.geometry_part(helpers[0].id).mesh
    export_twin(ExportConfig(twin=twin, **CHEAP))
    r = verify(VerifyConfig(twin=twin, capture=cap, progress=False))
    rows = r["ground_truth"]["joints"]
    assert len(rows) == 2 and all(row["pass"] and row["centroid_error"] < 1e-6 for row in rows)


def test_ground_truth_lets_only_a_small_part_go_undetected(cabinet_capture, gt_twin, tmp_path, capsys):
    # the accuracy target lets a part that moves at most 5 degrees or 2 % of the object (a button) go
    # undetected: give the capture's GT a button the twin lacks, pushed 0.005 units, then 0.3
    cap = tmp_path / "capture"
    shutil.copytree(cabinet_capture, cap)
    gt_file = cap / "gt" / "gt.json"
    gt = json.loads(gt_file.read_text())
    drawer = next(j for j in gt["joints"] if j["type"] == "prismatic")
    button = {k: v for k, v in drawer.items() if not k.startswith("mesh")}
    button.update(name="button", child="button", label="button")
    gt["joints"].append(button)
    for push, small in ((0.005, True), (0.3, False)):
        button["value_end"] = button["value_start"] + push
        gt_file.write_text(json.dumps(gt))
        g = verify(VerifyConfig(twin=gt_twin, capture=cap, progress=False))["ground_truth"]
        assert g["pass"] is small
        assert (g["allowed_missing_gt_joints"], g["missing_gt_joints"]) == \
            (({"button": "small"}, []) if small else ({}, ["button"]))
        assert all(row["pass"] for row in g["joints"]) and len(g["joints"]) == 2
    # the command says which GT joint is missing
    assert main(["verify", str(gt_twin), "--capture", str(cap)]) == 1
    assert "ground truth missing: button" in capsys.readouterr().out
