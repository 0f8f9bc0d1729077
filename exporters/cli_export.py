"""`iaao-twin export`: twin -> URDF + MJCF with convex collision hulls, or a PartNet-Mobility folder -> MJCF."""

from __future__ import annotations

import argparse
from pathlib import Path

from iaao_twin.config_cli import add_dataclass_arguments, dataclass_from_args
from iaao_twin.errors import UserError

from .export import ExportConfig

HELP = "export a twin as URDF + MJCF (CoACD collision hulls, actuators, keyframes); or convert a URDF asset"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("twin", nargs="?", type=Path, default=None,
                        help="twin folder (with twin.json); writes TWIN/urdf/ and TWIN/mjcf/")
    add_dataclass_arguments(parser, ExportConfig)


def run(args: argparse.Namespace) -> int:
    from .export import export_asset, export_twin

    cfg = dataclass_from_args(ExportConfig, args)
    cfg.twin = args.twin
    if (cfg.twin is None) == (cfg.from_urdf is None):
        raise UserError("give either a twin folder (`iaao-twin export TWIN`) or `--from-urdf ASSET -o OUT`")
    if cfg.twin is not None and cfg.output is not None:
        raise UserError("-o/--output is only for --from-urdf; a twin's export always goes into TWIN/urdf and TWIN/mjcf")
    result = export_twin(cfg) if cfg.twin is not None else export_asset(cfg)
    t = result.timings
    where = f"{result.urdf} and {result.mjcf}" if result.urdf else f"{result.mjcf}"
    print(f"Exported {result.n_links} links, {result.n_joints} joints, {result.n_hulls} convex hulls "
          f"({result.n_cached} parts from the cache) to {where} in {sum(t.values()):.1f} s "
          f"(convex decomposition {t.get('convex', 0):.1f} s).")
    for note in result.notes:
        print(f"note: {note}")
    return 0
