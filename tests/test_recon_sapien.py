"""Reconstruction of real SAPIEN captures (rendered once per module through the capture CLI).

The cabinet's door and drawer fronts are flush and carry the same texture: one spatial cluster of moved
points in the start state. The tolerances are what this pipeline achieves on these small captures with a
margin (measured: axes 0.01-0.05 degrees, door pivot < 1 mm, motions within 0.05 degrees / 1 mm).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from iaao_twin.cli import main
from iaao_twin.joints import Joint
from iaao_twin.reconstruct import ReconstructConfig, reconstruct

os.environ.setdefault("VK_ICD_FILENAMES", "/usr/share/vulkan/icd.d/lvp_icd.json")


@pytest.fixture(scope="module")
def cabinet(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sapien") / "cabinet"
    rc = main(["capture", "cabinet", "-o", str(out), "--views", "20", "--resolution", "160"])
    assert rc == 0
    return out


def _axis_err_deg(a, b) -> float:
    return float(np.degrees(np.arccos(min(1.0, abs(float(np.dot(a, b)))))))


def test_sapien_cabinet_door_and_drawer(cabinet, tmp_path):
    res = reconstruct(ReconstructConfig(capture=cabinet, out=tmp_path / "twin", progress=False))
    gt = [Joint.from_dict(j) for j in json.loads((cabinet / "gt" / "gt.json").read_text())["joints"]]
    joints = res.twin.joints
    assert sorted(j.type for j in joints) == ["prismatic", "revolute"], [j.to_dict() for j in joints]
    for g in gt:
        j = next(j for j in joints if j.type == g.type)
        assert _axis_err_deg(j.direction, g.direction) < 0.5
        moved = abs(j.value_end - j.value_start)
        if g.type == "revolute":
            assert np.linalg.norm(np.cross(j.origin - g.origin, g.direction)) < 0.01
            assert abs(moved - abs(g.value_end - g.value_start)) < np.deg2rad(0.5)
        else:
            assert abs(moved - abs(g.value_end - g.value_start)) < 0.005
    assert not any(j.extra.get("low_confidence") for j in joints)
    # the twin names its capture, and evaluate finds the ground truth there without --gt
    assert main(["evaluate", str(tmp_path / "twin")]) == 0
    metrics = json.loads((tmp_path / "twin" / "metrics.json").read_text())
    assert metrics["summary"]["n_matched"] == 2


def test_sapien_laptop_without_gravity_keeps_its_base(tmp_path):
    # a two-plate body is explained as fully with its lid as the base: with all turns worked out and the
    # tie of 0.01 the lid was taken, turned 120 degrees (0.0001 of the moved points unexplained, against
    # 0.023 for the right turn); within 0.03 the least travel decides
    from iaao_twin.joints import rotation_angle_deg

    cap = tmp_path / "laptop"
    assert main(["capture", "laptop", "-o", str(cap), "--views", "32", "--resolution", "256"]) == 0
    res = reconstruct(ReconstructConfig(capture=cap, out=tmp_path / "twin", gravity=False, progress=False))
    gt = json.loads((cap / "gt" / "gt.json").read_text())
    G = np.array(gt["global_motion"])
    assert rotation_angle_deg(res.twin.global_motion[:3, :3] @ G[:3, :3].T) < 0.5
    g = Joint.from_dict(gt["joints"][0])
    (j,) = res.twin.joints
    assert _axis_err_deg(j.direction, g.direction) < 0.5
    assert abs(abs(j.value_end - j.value_start) - abs(g.value_end - g.value_start)) < np.deg2rad(0.5)
