"""Every real PartNet-Mobility asset in ../shared loads and captures at a tiny size.

Covers continuous joints (3763, 101773, 179), helper links between a slider and a screw joint (3763, 179)
and the 115-key keyboard 7619. One view per state at 32 px keeps this to about a minute.
"""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from iaao_twin.fsutil import read_json
from sim_capture.asset import load_asset
from sim_capture.capture import CaptureConfig, capture

ASSET_IDS = ["100015", "100129", "100952", "101085", "101773", "102442", "103100", "12085", "12428", "179",
             "20411", "3763", "40147", "41083", "45940", "7138", "7619"]


@pytest.mark.slow
@pytest.mark.shared
def test_every_shared_asset_captures(shared_assets, tmp_path):
    found = sorted(p.name for p in shared_assets.iterdir() if (p / "mobility.urdf").is_file())
    assert set(ASSET_IDS) <= set(found)
    for aid in found:
        asset = load_asset(shared_assets / aid)
        out = capture(CaptureConfig(str(shared_assets / aid), tmp_path / aid, views=1, resolution=32,
                                    contact_sheet=False, progress=False))
        gt = read_json(out / "gt" / "gt.json")
        assert [j["name"] for j in gt["joints"]] == [j.name for j in asset.movable_joints], aid
        for j in gt["joints"]:
            assert j["type"] in ("revolute", "prismatic")
            if asset.joints[j["name"]].type == "continuous":
                assert j["limit"] is None and np.isfinite([j["value_start"], j["value_end"]]).all()
            assert j["moving"]  # by default every movable joint moves
            if j["mesh_start"] is not None:
                assert (out / "gt" / j["mesh_start"]).is_file() and (out / "gt" / j["mesh_end"]).is_file()
            else:  # only a link with no geometry of its own (a helper) may lack a mesh
                assert all(gt["links"][n]["n_visuals"] == 0 for n, v in gt["links"].items()
                           if v["moving_joint"] == j["name"]), (aid, j["name"])
        for state in ("start", "end"):
            depth = np.array(Image.open(out / state / "depth" / "0000.png"))
            assert depth.dtype == np.uint16 and (depth > 0).any(), (aid, state)
