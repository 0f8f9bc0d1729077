"""The `iaao-twin` command: one sub-command per stage.

Each sub-command lives in a module with `HELP` (one line), `add_arguments(parser)` and `run(args) -> int`.
Modules import their heavy dependencies inside `run`, so `--help` stays fast. A UserError prints one line
`error: ...` and exits 2.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import types

from . import __version__
from .errors import UserError

COMMANDS = {
    "capture": "sim_capture.cli_capture",
    "reconstruct": "iaao_twin.cli_reconstruct",
    "export": "exporters.cli_export",
    "verify": "exporters.cli_verify",
    "evaluate": "iaao_twin.cli_evaluate",
    "bench": "iaao_twin.cli_bench",
    "demo": "iaao_twin.cli_demo",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="iaao-twin",
        description="Digital twins of articulated objects from two-state multi-view RGB-D: capture in SAPIEN, "
                    "reconstruct parts and joints, export URDF/MJCF, verify in MuJoCo, evaluate.",
    )
    parser.add_argument("--version", action="version", version=f"iaao-twin {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, modname in COMMANDS.items():
        try:
            mod = importlib.import_module(modname)
        except ModuleNotFoundError as e:
            if e.name != modname:
                raise
            continue
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP,
                           formatter_class=argparse.ArgumentDefaultsHelpFormatter
                           if getattr(mod, "DEFAULTS_IN_HELP", False) else argparse.HelpFormatter)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def skip_open3d_ml() -> None:
    """Keep `import open3d` from loading its bundled Open3D-ML, which no command uses: its datasets import
    scikit-learn, pandas and scipy.stats, 2.7 of open3d's 4.3 s import (measured). open3d's __init__ runs
    `import open3d.ml`, which then finds this empty module. Only for the command's own process, and only
    before open3d is imported: a program that imports iaao_twin as a library keeps its open3d.ml."""
    if "open3d" not in sys.modules:
        sys.modules.setdefault("open3d.ml", types.ModuleType("open3d.ml"))


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    # open3d's and torch's idle OpenMP threads spin; on a busy 2-core machine that slowed TSDF integration
    # ~100x. Must be set before libgomp loads, i.e. before any stage imports open3d.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    # MuJoCo's offscreen rendering (verify) needs a headless GL back end; EGL works on CPU (Mesa) and GPU.
    os.environ.setdefault("MUJOCO_GL", "egl")
    skip_open3d_ml()
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
