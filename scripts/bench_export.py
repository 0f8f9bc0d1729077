"""Benchmark `iaao-twin export`: wall time of a multi-part twin export, first run (empty hull cache) and
cached run, for exact ground-truth meshes and for reconstruction-like meshes (single noisy blobs that
force the CoACD path). Prints a table.

    .venv/bin/python scripts/bench_export.py [--scene storage] [--capture CAPTURE] [--reconstruct]

Target (issue 4): a ~5-part twin exports in under 30 s on a 2-core CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def reconstruction_like(twin: Path, out: Path, seed: int = 0) -> Path:
    """Copy of a twin whose part meshes are voxel remeshes (one blob each) with 1 mm vertex noise."""
    from exporters.convex import watertight_remesh

    shutil.copytree(twin, out)
    rng = np.random.default_rng(seed)
    data = json.loads((twin / "twin.json").read_text())
    for p in data["parts"]:
        if not p["mesh"]:  # a screw's helper link has no geometry
            continue
        m = trimesh.load(twin / p["mesh"], force="mesh")
        blob = watertight_remesh(m, 64, seed)
        blob.vertices += rng.normal(scale=1e-3, size=blob.vertices.shape)
        blob.export(out / p["mesh"])
    return out


def timed_export(twin: Path, cache: Path, jobs: int) -> tuple[float, dict]:
    from exporters.export import ExportConfig, export_twin

    os.environ["IAAO_TWIN_CACHE"] = str(cache)
    t0, c0 = time.perf_counter(), _cpu_s()
    r = export_twin(ExportConfig(twin=twin, overwrite=True, jobs=jobs, progress=False))
    return time.perf_counter() - t0, {"hulls": r.n_hulls, "cached": r.n_cached, "convex": r.timings["convex"],
                                      "cpu": _cpu_s() - c0}


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children (independent of other load on the machine)."""
    import resource

    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="storage", help="built-in scene to capture (default: storage)")
    ap.add_argument("--capture", type=Path, default=None, help="use this capture instead of making one")
    ap.add_argument("--reconstruct", action="store_true", help="also bench a twin from `iaao-twin reconstruct`")
    ap.add_argument("--jobs", type=int, default=0, help="CoACD processes (0: one per core)")
    args = ap.parse_args()
    os.environ.setdefault("VK_ICD_FILENAMES", "/usr/share/vulkan/icd.d/lvp_icd.json")
    from iaao_twin.gt_twin import write_gt_twin

    work = Path(tempfile.mkdtemp(prefix="bench_export-"))
    capture = args.capture
    if capture is None:
        from sim_capture.capture import CaptureConfig, capture as run_capture

        capture = work / "capture"
        run_capture(CaptureConfig(source=args.scene, output=capture, views=4, resolution=64, contact_sheet=False,
                                  progress=False))
    twins = {"ground-truth meshes": write_gt_twin(capture, work / "gt") and work / "gt"}
    twins["reconstruction-like blobs"] = reconstruction_like(work / "gt", work / "blobs")
    if args.reconstruct:
        subprocess.run([str(REPO / ".venv" / "bin" / "iaao-twin"), "reconstruct", str(capture), "--out",
                        str(work / "recon"), "--no-progress"], check=True)
        twins["iaao-twin reconstruct"] = work / "recon"
    rows = []
    for name, twin in twins.items():
        cache = work / f"cache-{len(rows)}"
        n_parts = len(json.loads((twin / "twin.json").read_text())["parts"])
        first, info1 = timed_export(twin, cache, args.jobs)
        second, info2 = timed_export(twin, cache, args.jobs)
        rows.append((name, n_parts, info1["hulls"], first, info1["convex"], info1["cpu"], second))
    load = os.getloadavg()[0]
    print(f"\nexport benchmark ({os.cpu_count()} CPU cores, load average {load:.1f} during the run, "
          f"source {args.scene}, capture {capture})")
    print(f"{'twin':<28} {'parts':>5} {'hulls':>5} {'first run s':>12} {'(CoACD s)':>10} {'CPU s':>7} "
          f"{'cached run s':>13}")
    for name, n, hulls, first, convex, cpu, second in rows:
        print(f"{name:<28} {n:>5} {hulls:>5} {first:>12.1f} {convex:>10.1f} {cpu:>7.1f} {second:>13.2f}")
    shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
