"""`iaao-twin evaluate TWIN --gt CAPTURE/gt`: the paper's metrics of a twin against simulation ground truth."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .errors import UserError

HELP = "Score a twin against a simulated capture's ground truth (Axis Ang/Pos, Part Motion, CD-s/m/w)."


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("twin", type=Path, metavar="TWIN", help="twin folder written by `iaao-twin reconstruct`")
    p.add_argument("--gt", type=Path, metavar="GT",
                   help="ground-truth folder CAPTURE/gt (or the capture folder); default: the capture "
                        "that twin.json names, if it has gt/")
    p.add_argument("--samples", type=int, default=10_000,
                   help="points sampled per mesh for the Chamfer distances (default: 10000, as the paper)")
    p.add_argument("--seed", type=int, default=0, help="seed of the surface sampling (default: 0)")
    p.add_argument("--json", action="store_true", help="print metrics.json to stdout instead of the table")


def _default_gt(twin: Path) -> Path:
    from .fsutil import read_json

    data = read_json(twin / "twin.json", "twin file")
    cap = data.get("capture") or data.get("capture_dir")
    if isinstance(cap, str) and (Path(cap) / "gt" / "gt.json").is_file():
        return Path(cap) / "gt"
    raise UserError("no ground truth given; pass --gt CAPTURE/gt (the gt/ folder of the simulated capture)")


def run(args: argparse.Namespace) -> int:
    from .evaluate import evaluate, format_result

    if args.samples < 100:
        raise UserError(f"--samples {args.samples} is too few for a Chamfer distance; use at least 100 "
                        "(the paper uses 10000)")
    if not (args.twin / "twin.json").is_file():
        raise UserError(f"{args.twin} is not a twin folder (no twin.json); run `iaao-twin reconstruct` first")
    gt = args.gt if args.gt is not None else _default_gt(args.twin)
    result = evaluate(args.twin, gt, n_samples=args.samples, seed=args.seed)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(format_result(result))
        print(f"wrote {args.twin / 'metrics.json'}")
    return 0
