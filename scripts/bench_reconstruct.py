"""Benchmark `reconstruct` on capture folders: wall time per stage and peak memory, as a table.

Usage: .venv/bin/python scripts/bench_reconstruct.py CAPTURE [CAPTURE ...]
Each capture runs in this process one after the other; peak memory is the process's max RSS so far.
If a capture has gt/gt.json, the joint axis error against it is printed too (for the report only).
"""

from __future__ import annotations

import json
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from iaao_twin.joints import Joint
from iaao_twin.reconstruct import ReconstructConfig, reconstruct


def _axis_errors(cap: Path, joints: list[Joint]) -> str:
    gt_path = cap / "gt" / "gt.json"
    if not gt_path.is_file():
        return "-"
    gt = [Joint.from_dict(j) for j in json.loads(gt_path.read_text())["joints"]]
    errs = []
    for g in gt:
        same = [j for j in joints if j.type == g.type]
        if not same:
            errs.append("missing")
            continue
        e = min(np.degrees(np.arccos(min(1.0, abs(float(j.direction @ g.direction))))) for j in same)
        errs.append(f"{e:.3f}")
    return ",".join(errs) + f" ({len(joints)} found / {len(gt)} gt)"


def main(argv: list[str]) -> int:
    rows = []
    for cap in map(Path, argv):
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            res = reconstruct(ReconstructConfig(capture=cap, out=Path(tmp) / "twin", progress=False))
            wall = time.perf_counter() - t
        peak_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
        rows.append((cap.name, wall, peak_gb, res.timings, _axis_errors(cap, res.twin.joints)))
    stages = list(rows[0][3]) if rows else []
    print("| capture | wall s | peak GB | " + " | ".join(stages) + " | axis err deg |")
    print("|---" * (len(stages) + 4) + "|")
    for name, wall, peak, tim, err in rows:
        print(f"| {name} | {wall:.1f} | {peak:.2f} | " + " | ".join(f"{tim.get(s, 0):.2f}" for s in stages)
              + f" | {err} |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
