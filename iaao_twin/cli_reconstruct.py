"""`iaao-twin reconstruct CAPTURE -o TWIN`: parts, joints and meshes from a two-state capture."""

from __future__ import annotations

import json
import sys

from .config_cli import add_dataclass_arguments, dataclass_from_args

HELP = "reconstruct parts, joints and part meshes from a two-state RGB-D capture into a twin folder"


def add_arguments(parser) -> None:
    from .reconstruct import ReconstructConfig

    add_dataclass_arguments(parser, ReconstructConfig)


def _print_summary(res) -> None:
    tw = res.twin
    print(f"twin written to {res.out}")
    print(f"parts: {', '.join(p.id + (' (base)' if p.is_base else '') for p in tw.parts)}")
    if not tw.joints:
        print("no articulated part found: the object is one rigid body in both states")
    for j in tw.joints:
        import numpy as np

        val = f"{np.degrees(j.value_end - j.value_start):.2f} deg" if j.type == "revolute" else \
            f"{j.value_end - j.value_start:.4f} units"
        flag = "  LOW CONFIDENCE" if j.extra.get("low_confidence") else ""
        print(f"  {j.name}: {j.type} {j.label} {j.parent} -> {j.child}, axis dir "
              f"{np.round(j.direction, 4).tolist()} through {np.round(j.origin, 4).tolist()}, motion {val}, "
              f"residual {j.residual:.2e}, confidence {j.confidence:.2f}{flag}")
    for n in tw.notes:
        print(f"note: {n}")
    print("timings (s): " + ", ".join(f"{k} {v:.2f}" for k, v in res.timings.items()))


def run(args) -> int:
    from .reconstruct import ReconstructConfig, reconstruct

    cfg = dataclass_from_args(ReconstructConfig, args)
    res = reconstruct(cfg)
    if cfg.json:
        json.dump(res.summary(), sys.stdout, indent=2)
        print()
    else:
        _print_summary(res)
    return 0
