"""`iaao-twin demo [-o OUT]`: the whole chain on a built-in scene, with a short report.

capture -> reconstruct -> export -> verify -> evaluate, each through the same command a user would type
(`iaao_twin.cli.main`, in this process), timed. Writes OUT/capture/ and OUT/twin/ (URDF, MJCF, verify.json,
metrics.json, pictures); on failure OUT is removed again, so nothing half-written is left.
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path
from typing import Any

from .errors import UserError

HELP = "Run the whole chain on a built-in scene (capture, reconstruct, export, verify, evaluate) and report."

# Small enough for the < 2 minute target on a 2-core CPU, large enough for sub-degree axes.
DEMO_VIEWS = 24
DEMO_RESOLUTION = 256
FRAME_FOLDERS = {"rgb", "depth", "mask", "seg"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("-o", "--out", type=Path, default=Path("iaao-demo"), metavar="OUT",
                   help="output folder (default: ./iaao-demo); refused when not empty unless --overwrite")
    p.add_argument("--scene", default="cabinet", help="built-in scene to capture (default: cabinet)")
    p.add_argument("--views", type=int, default=DEMO_VIEWS, help=f"views per state (default: {DEMO_VIEWS})")
    p.add_argument("--resolution", type=int, default=DEMO_RESOLUTION, metavar="PX",
                   help=f"image size in pixels (default: {DEMO_RESOLUTION})")
    p.add_argument("--seed", type=int, default=0, help="capture seed (default: 0)")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty OUT")


def _stage(name: str, argv: list[str], times: dict[str, float]) -> int:
    from .cli import main

    print(f"\n== {name}: iaao-twin {' '.join(argv)}", flush=True)
    t0 = time.perf_counter()
    rc = main(argv)
    times[name] = time.perf_counter() - t0
    return rc


def _run_chain(args: argparse.Namespace, cap: Path, twin: Path, times: dict[str, float]) -> dict[str, Any]:
    from .evaluate import evaluate

    steps = [("capture", ["capture", args.scene, "-o", str(cap), "--views", str(args.views),
                          "--resolution", str(args.resolution), "--seed", str(args.seed)]),
             ("reconstruct", ["reconstruct", str(cap), "-o", str(twin)]),
             ("export", ["export", str(twin)]),
             ("verify", ["verify", str(twin), "--capture", str(cap)])]
    for name, argv in steps:
        rc = _stage(name, argv, times)
        # verify reports failed checks in verify.json; only a missing file means it could not run
        if rc != 0 and not (name == "verify" and (twin / "verify.json").is_file()):
            raise UserError(f"the demo stopped at `{name}` (exit code {rc}, message above); "
                            "fix that stage or run it alone to see more")
    print("\n== evaluate", flush=True)
    t0 = time.perf_counter()
    result = evaluate(twin, cap / "gt")
    times["evaluate"] = time.perf_counter() - t0
    return result


def report(out: Path, result: dict[str, Any], times: dict[str, float]) -> str:
    """The short table the demo prints."""
    from .bench import verify_summary
    from .evaluate import LABELS, missing_label, text_table
    from .fsutil import read_json

    twin = out / "twin"
    rows = [[j["gt"], j["type"], j["pred"], j["axis_ang"], j["axis_pos"], j["part_motion"],
             "deg" if j["type"] == "revolute" else "units", j["cd_m"]] for j in result["joints"]]
    rows += [[m["gt"], m["type"], missing_label(m), None, None, None, None, None] for m in result["missing"]]
    rows += [["(none: extra)", x["type"], x["pred"], None, None, None, None, None] for x in result["extra"]]
    s = result["summary"]
    v = verify_summary(read_json(twin / "verify.json")) if (twin / "verify.json").is_file() else None
    lines = [text_table(["GT joint", "type", "predicted", "axis err deg", "axis pos x0.1", "motion err", "", "CD-m"],
                        rows), "",
             "  ".join(f"{LABELS[k]} {s[k]:.3f}" for k in ("cd_s", "cd_m", "cd_w") if s[k] is not None)]
    if v:
        for st in ("start", "end"):
            if st in v["depth_mae_mm"]:
                lines.append(f"closed loop (MuJoCo vs capture), {st:5s}: depth error "
                             f"{v['depth_mae_mm'][st]:.2f} mm, mask IoU {_num(v['mask_iou'].get(st))}")
        failed = [k for k, ok in v["checks"].items() if not ok]
        lines.append(f"verify: {'pass' if v['passed'] else 'FAIL'}" + (f" ({', '.join(failed)} failed)" if failed else ""))
    lines += ["", text_table(["stage", "seconds"], [[k, f"{t:.1f}"] for k, t in times.items()]
                             + [["total", f"{sum(times.values()):.1f}"]]), ""]
    for what, p in (("URDF", twin / "urdf" / "model.urdf"), ("MJCF", twin / "mjcf" / "model.xml"),
                    ("metrics", twin / "metrics.json"), ("verify", twin / "verify.json")):
        lines.append(f"{what:8s} {p}" + ("" if p.exists() else "  (not written)"))
    pics = sorted(p for p in out.rglob("*.png") if not FRAME_FOLDERS & set(p.relative_to(out).parts))
    lines += [f"picture  {p}" for p in pics]
    return "\n".join(lines)


def _num(x: Any) -> str:
    return f"{x:.3f}" if isinstance(x, (int, float)) else "–"


def run(args: argparse.Namespace) -> int:
    from .fsutil import check_output_dir

    out = args.out.absolute()
    check_output_dir(out, args.overwrite)
    if out.exists():
        shutil.rmtree(out)
    times: dict[str, float] = {}
    try:
        result = _run_chain(args, out / "capture", out / "twin", times)
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)
        raise
    print("\n" + report(out, result, times))
    return 0
