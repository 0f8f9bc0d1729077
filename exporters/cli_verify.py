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
    g = r.get("ground_truth")
    if g:
        fails = [row for row in g["joints"] if not row["pass"]]
        lines += [f"  ground truth {row['joint']} (GT {row['gt_joint']}): rotation error "
                  f"{row['rotation_error_deg']:.3g} deg, centroid error {row['centroid_error']:.3g}, FAIL"
                  for row in fails]
        for what, key in (("missing", "missing_gt_joints"), ("extra", "extra_twin_joints")):
            if g[key]:
                lines.append(f"  ground truth {what}: {', '.join(g[key])}")
        for why, what in (("small", "moving at most 5 deg or 2 % of the object"),
                          ("symmetric", "the motion maps the part onto itself")):
            names = [k for k, v in g["allowed_missing_gt_joints"].items() if v == why]
            if names:
                more = f" and {len(names) - 6} more" if len(names) > 6 else ""
                lines.append(f"  ground truth missing but allowed, {len(names)} {why} ({what}): "
                             f"{', '.join(names[:6])}{more}")
    print("\n".join(lines))
    print(f"{'PASS' if r['pass'] else 'FAIL'}: wrote {cfg.twin}/verify.json")
    return 0 if r["pass"] else 1
