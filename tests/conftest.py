"""Shared test settings: offline model hubs, headless MuJoCo, paths to ../shared assets."""

import os
from pathlib import Path

import pytest

os.environ["HF_HUB_OFFLINE"] = "1"
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # see iaao_twin/cli.py

REPO = Path(__file__).resolve().parents[1]
SHARED_ASSETS = REPO.parent / "shared" / "assets" / "partnet-mobility"


@pytest.fixture(scope="session")
def shared_assets() -> Path:
    """The folder of real PartNet-Mobility objects; skips the test when ../shared is absent."""
    if not SHARED_ASSETS.is_dir():
        pytest.skip("../shared/assets/partnet-mobility is absent")
    return SHARED_ASSETS
