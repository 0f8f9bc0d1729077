"""Capture speed: views per second at 256 and 512 px for a built-in scene and a real asset, and the wall time
of a full 2 x 64-view capture at 512 px after start-up (target < 15 s).

    .venv/bin/python scripts/bench_capture.py [--asset ../shared/assets/partnet-mobility/45940] [--views 64]

"render" = SAPIEN picture (Color + Position + Segmentation) and conversion only; "capture" = the whole
`capture()` call per view, PNG writing and ground truth included. The first picture of the process (shader
compilation) is done before any timing and reported apart. "CPU s" is the process's CPU time (all threads):
on an otherwise idle 2-core machine the wall time approaches CPU s / 2.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sim_capture.asset import load_asset  # noqa: E402
from sim_capture.camera_rig import make_rig  # noqa: E402
from sim_capture.capture import CaptureConfig, capture, resolve_source  # noqa: E402
from sim_capture.renderer import shared_renderer  # noqa: E402


def render_rate(source: str, resolution: int, n: int) -> float:
    """Views per second of bare rendering (no file writing)."""
    r = shared_renderer()
    asset = load_asset(resolve_source(source).asset_dir)
    art = r.load(asset.urdf_path)
    r.set_state(np.zeros(art.dof), np.eye(4))
    rig = make_rig(np.array([-0.5] * 3), np.array([0.5] * 3), n, resolution, 45.0, np.random.default_rng(0))
    cam = r.camera(resolution, resolution, np.deg2rad(45.0), rig.near, rig.far)
    r.render(cam, rig.poses[0])  # warm this camera size
    t = time.perf_counter()
    for T in rig.poses:
        r.render(cam, T)
    return n / (time.perf_counter() - t)


def capture_time(source: str, resolution: int, views: int, tmp: Path) -> tuple[float, float]:
    """(wall seconds, CPU seconds of all this process's threads, lavapipe's included) of one capture."""
    out = tmp / f"{Path(source).name}-{resolution}-{views}"
    t, c = time.perf_counter(), time.process_time()
    capture(CaptureConfig(source, out, views=views, resolution=resolution, progress=False, overwrite=True))
    return time.perf_counter() - t, time.process_time() - c


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="cabinet")
    ap.add_argument("--asset", default=str(REPO.parent / "shared/assets/partnet-mobility/45940"))
    ap.add_argument("--views", type=int, default=64)
    args = ap.parse_args()
    sources = [args.scene] + ([args.asset] if Path(args.asset).is_dir() else [])
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        t = time.perf_counter()
        capture(CaptureConfig(args.scene, tmp / "warm", views=1, resolution=64, progress=False, contact_sheet=False))
        startup = time.perf_counter() - t
        print(f"start-up (first picture, shader compilation): {startup:.1f} s  "
              f"[{shared_renderer().device_name}]")
        print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (other jobs slow every number)")
        print(f"| source | px | render views/s | capture views/s | 2 x {args.views} views wall s | CPU s |")
        print("|---|---|---|---|---|---|")
        for src in sources:
            for px in (256, 512):
                rate = render_rate(src, px, 32)
                wall, cpu = capture_time(src, px, args.views, tmp)
                print(f"| {Path(src).name} | {px} | {rate:.1f} | {2 * args.views / wall:.1f} | {wall:.1f} "
                      f"| {cpu:.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
