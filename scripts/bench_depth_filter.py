"""How much the depth denoising (iaao_twin/depth_filter.py) helps, against the ground-truth meshes.

Usage: .venv/bin/python scripts/bench_depth_filter.py CAPTURE [CAPTURE ...]
For the start state of each simulated capture (it needs gt/meshes/start_*.ply), back-projects every view raw
and filtered, fuses the Gaussians, and prints the distance of 4,000 sampled pixel points and Gaussians to the
ground-truth surface (median / 90th percentile, mm for 1 unit = 1 m) and the angle of the Gaussians'
normals to the nearest triangle's (degrees).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import trimesh

from iaao_twin import gaussians as gs
from iaao_twin.capture_format import load_capture
from iaao_twin.depth_filter import DepthFilterConfig


def main(paths: list[str]) -> None:
    print(f"{'capture':40s} {'depth':8s} {'Gaussians':>9s} {'pixel err mm':>14s} {'Gaussian err mm':>16s} "
          f"{'normal err deg':>15s}")
    for p in paths:
        root = Path(p)
        cap = load_capture(root)
        gt = trimesh.util.concatenate([trimesh.load(m) for m in sorted((root / "gt/meshes").glob("start_*.ply"))])
        query = trimesh.proximity.ProximityQuery(gt)
        for name, cfg in (("raw", None), ("filtered", DepthFilterConfig())):
            samples, _ = gs.backproject_state(cap.states["start"], depth_filter=cfg)
            g, _ = gs.fuse(samples, gs.auto_voxel(samples))
            rng = np.random.default_rng(0)
            sg = rng.choice(g.n, min(4000, g.n), replace=False)
            sp = rng.choice(len(samples.points), min(4000, len(samples.points)), replace=False)
            _, d_pix, _ = query.on_surface(samples.points[sp].astype(float))
            _, d_g, tri = query.on_surface(g.points[sg])
            cos = np.abs(np.sum(gt.face_normals[tri] * g.normals[sg], 1))
            ang = np.degrees(np.arccos(np.clip(cos, 0, 1)))

            def fmt(x, scale=1.0):
                return f"{np.median(x) * scale:.2f} / {np.percentile(x, 90) * scale:.2f}"

            print(f"{root.name[:40]:40s} {name:8s} {g.n:9d} {fmt(d_pix, 1e3):>14s} {fmt(d_g, 1e3):>16s} "
                  f"{fmt(ang):>15s}")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(sys.argv[1:])
