"""`iaao-twin bench SUITE -o OUT`: capture, reconstruct, export, verify and evaluate every object of a suite."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "Benchmark a suite of objects end to end: tables (results.md/json) and plots of metrics, time, memory."


def _ints(s: str) -> list[int]:
    try:
        out = [int(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{s!r} is not a comma-separated list of integers, e.g. 0,1,2")
    if any(x < 0 for x in out):
        raise argparse.ArgumentTypeError(f"{s!r}: seeds are 0 or more, e.g. 0,1,2")
    return out


def _names(s: str) -> list[str]:
    return [x.strip() for x in s.split(",") if x.strip()]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("suite", metavar="SUITE",
                   help="builtin (all built-in scenes), a folder of PartNet-Mobility assets "
                        "(e.g. ../shared/assets/partnet-mobility), one asset folder, or one scene name")
    p.add_argument("-o", "--out", type=Path, required=True, metavar="OUT",
                   help="output folder: results.md, results.json, metrics.png, times.png, runs/, captures/")
    p.add_argument("--jobs", type=int, default=1, help="objects run in parallel processes (default: 1)")
    p.add_argument("--variants", type=_names, default=["clean"],
                   help="comma-separated capture variants: clean, misalign (capture --misalign), noise "
                        "(capture --depth-noise) (default: clean)")
    p.add_argument("--seeds", type=_ints, default=[0], help="comma-separated capture seeds (default: 0)")
    p.add_argument("--views", type=int, help="views per state (default: capture's default)")
    p.add_argument("--resolution", type=int, metavar="PX", help="image size in pixels (default: capture's)")
    p.add_argument("--objects", type=_names,
                   help="comma-separated object names or PartNet-Mobility ids of the suite to keep")
    p.add_argument("--noise-mm", type=float, default=1.5,
                   help="depth noise of the noise variant, std in mm at 1 m "
                        "(default: 1.5, like a consumer RGB-D camera)")
    p.add_argument("--misalign-deg", type=float,
                   help="rotation of the misalign variant, degrees (default: capture's default)")
    p.add_argument("--stage-timeout", type=float, default=3600.0, metavar="S",
                   help="seconds after which one stage of one object is stopped and reported (default: 3600)")
    p.add_argument("--overwrite", action="store_true",
                   help="write into a non-empty OUT (its runs are replaced; cached captures are reused)")


def run(args: argparse.Namespace) -> int:
    from .bench import BenchConfig, run_bench

    cfg = BenchConfig(suite=args.suite, out=args.out, jobs=args.jobs, variants=args.variants, seeds=args.seeds,
                      views=args.views, resolution=args.resolution, objects=args.objects,
                      noise_mm=args.noise_mm, misalign_deg=args.misalign_deg,
                      stage_timeout_s=args.stage_timeout, overwrite=args.overwrite)
    results = run_bench(cfg)
    runs = results["runs"]
    n_ok = sum(r["status"] == "ok" for r in runs)
    print(f"{n_ok}/{len(runs)} runs complete in {results['wall_seconds']:.0f} s; "
          f"wrote {args.out / 'results.md'}, results.json, metrics.png, times.png")
    return 0 if n_ok == len(runs) else 1
