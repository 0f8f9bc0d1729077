"""`iaao-twin verify`: articulate the exported twin in MuJoCo and compare it with the capture."""

from __future__ import annotations

import argparse

from iaao_twin.config_cli import add_dataclass_arguments, dataclass_from_args

from .settings import VerifyConfig

HELP = "verify an exported twin in MuJoCo: loads, kinematics, joint sweeps, depth/mask agreement with a capture"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(parser, VerifyConfig)


def _fmt(x) -> str:
    return "n/a" if x is None else f"{x:.4g}"


def run(args: argparse.Namespace) -> int:
    from .verify import verify

    cfg = dataclass_from_args(VerifyConfig, args)
    r = verify(cfg)
    lines = [f"{name}: {'pass' if ok else 'FAIL'}" for name, ok in r["checks"].items()]
    for j in r["sweep"]["joints"]:
        lines.append(f"  sweep {j['joint']}: swept {100 * j['swept_fraction']:.0f}% of its range, "
                     f"max penetration {_fmt(j['max_penetration'])}, {'pass' if j['pass'] else 'FAIL'}")
    for state, s in r.get("closed_loop", {}).get("states", {}).items():
        lines.append(f"  {state}: depth error mean {_fmt(s['depth_mae'])} median {_fmt(s['depth_median'])}, "
                     f"mask IoU {s['mask_iou']:.3f}, agreement {s['agreement']:.3f} over {s['views']} views")
    print("\n".join(lines))
    print(f"{'PASS' if r['pass'] else 'FAIL'}: wrote {cfg.twin}/verify.json")
    return 0 if r["pass"] else 1
