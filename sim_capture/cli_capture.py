"""`iaao-twin capture SOURCE -o CAPTURE`: render an articulated asset in two joint states with SAPIEN."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from .defaults import FOV_DEG, MISALIGN_DEFAULT_DEG, MISALIGN_TRANSLATION_FRACTION, RESOLUTION, VIEWS

HELP = "render a built-in scene or PartNet-Mobility folder in two joint states (RGB-D, masks, ground truth)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("source", nargs="?", metavar="SOURCE",
                   help="built-in scene name (see --list-scenes) or a PartNet-Mobility folder with mobility.urdf")
    p.add_argument("-o", "--output", type=Path, metavar="CAPTURE", help="output capture folder (required)")
    p.add_argument("--views", type=int, default=VIEWS, help=f"views per state (default: {VIEWS})")
    p.add_argument("--resolution", type=int, default=RESOLUTION, metavar="PX",
                   help=f"square image size in pixels (default: {RESOLUTION})")
    p.add_argument("--fov", type=float, default=FOV_DEG, metavar="DEG",
                   help=f"camera field of view in degrees (default: {FOV_DEG:g})")
    p.add_argument("--seed", type=int, default=0, help="seed of every random choice: joint values, cameras, "
                   "misalignment, noise (default: 0)")
    p.add_argument("--joints", metavar="NAME[,NAME]", help="only these joints move; the others keep their start "
                   "value (default: a built-in scene's moving joints, or every movable joint of an asset)")
    p.add_argument("--state", action="append", default=[], metavar="NAME=START:END",
                   help="explicit start and end value of a joint (radians or object units, inside its limits); "
                   "repeat for several joints")
    p.add_argument("--misalign", nargs="?", type=float, const=MISALIGN_DEFAULT_DEG, default=None, metavar="DEG",
                   help="also move the whole object between the states: rotation about z up to DEG degrees "
                   f"(default when given without a value: {MISALIGN_DEFAULT_DEG:g}) plus a horizontal translation "
                   f"up to {MISALIGN_TRANSLATION_FRACTION:g} x the object size (default: off)")
    p.add_argument("--depth-noise", type=float, default=0.0, metavar="MM_AT_1M",
                   help="depth sensor noise: standard deviation in mm at 1 m, growing with depth squared, plus "
                   "disparity quantisation and dropouts at edges and grazing angles; 1.5 is like a consumer "
                   "RGB-D camera (default: 0 = exact depth)")
    p.add_argument("--object-size", type=float, default=None, metavar="M",
                   help="the object's largest extent in metres; sets the physical scale for the noise model "
                   "(default: 1 object unit = 1 m)")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty output folder")
    p.add_argument("--list-scenes", action="store_true", help="list the built-in scenes and exit")


def list_scenes_text() -> str:
    from scenes import DEFAULT_SCENE, list_scenes

    lines = []
    for info in list_scenes():
        mark = " (default)" if info.name == DEFAULT_SCENE else ""
        joints = ", ".join(f"{j} {a:g}->{b:g}" for j, (a, b) in info.default_state.items())
        lines.append(f"{info.name:10s} {info.description}{mark}; default state: {joints}")
    return "\n".join(lines)


def config_from_args(args):
    from iaao_twin.errors import UserError

    from .capture import CaptureConfig
    from .states import parse_state_arg

    if not args.source:
        raise UserError("SOURCE is missing; give a built-in scene name (--list-scenes) or an asset folder")
    if args.output is None:
        raise UserError("the output folder is missing; add -o CAPTURE")
    explicit = {}
    for text in args.state:
        name, a, b = parse_state_arg(text)
        explicit[name] = (a, b)
    joints = None
    if args.joints is not None:
        joints = [n.strip() for n in args.joints.split(",") if n.strip()]
        if not joints:
            raise UserError("--joints is empty; give joint names separated by commas")
    return CaptureConfig(source=args.source, output=args.output, views=args.views, resolution=args.resolution,
                         fov_deg=args.fov, seed=args.seed, joints=joints, states=explicit,
                         misalign_deg=args.misalign, depth_noise_mm=args.depth_noise,
                         object_size_m=args.object_size, overwrite=args.overwrite)


def run(args) -> int:
    if args.list_scenes:
        print(list_scenes_text())
        return 0
    from .capture import capture, summary
    from .renderer import RendererUnavailable

    try:
        out = capture(config_from_args(args))
    except RendererUnavailable as e:
        # SAPIEN segfaults at interpreter shutdown after a failed device initialisation (seen with
        # sapien 3.0.3), which would turn exit code 2 into -11: print the error and leave at once.
        print(f"error: {e}", file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(2)
    print(summary(out))
    return 0
