"""A real PartNet-Mobility asset from ../shared converts to MJCF with convex collision hulls and sweeps
cleanly in MuJoCo (skips when ../shared is absent)."""

from __future__ import annotations

import json

import pytest

from exporters.export import ExportConfig, export_asset
from exporters.sweep import sweep_model

# 3763 (bottle): a continuous screw joint under a prismatic helper link, plus a fixed base joint
ASSET = "3763"


@pytest.mark.shared
def test_real_asset_converts_and_sweeps(shared_assets, tmp_path):
    import mujoco

    out = tmp_path / "bottle"
    r = export_asset(ExportConfig(from_urdf=shared_assets / ASSET, output=out, coacd_threshold=0.2, max_hulls=6,
                                  progress=False))
    assert r.n_hulls >= 2 and (out / "model.xml").is_file() and (out / "scene.xml").is_file()
    m = mujoco.MjModel.from_xml_path(str(out / "model.xml"))
    names = {m.joint(j).name: j for j in range(m.njnt)}
    assert set(names) == {"joint_0", "joint_2"}  # the fixed joint welds link_1 to base
    assert not m.jnt_limited[names["joint_0"]]  # continuous stays unlimited
    assert m.nu == 2
    assert json.loads((out / "export.json").read_text())["source"] == "urdf"
    sweep = sweep_model(out / "model.xml")
    assert sweep["pass"], sweep["joints"]
    assert {j["joint"] for j in sweep["joints"]} == {"joint_0", "joint_2"}
    scene = mujoco.MjModel.from_xml_path(str(out / "scene.xml"))
    d = mujoco.MjData(scene)
    mujoco.mj_resetDataKeyframe(scene, d, 0)
    for _ in range(300):
        mujoco.mj_step(scene, d)
    assert sum(w.number for w in d.warning) == 0
