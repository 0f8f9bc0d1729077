"""Build argparse options from a stage's config dataclass, so each field's help is its --help text.

Field metadata keys: "help" (required text), "positional" (bool), "flag" (override option name),
"short" (e.g. "-o"). bool fields become --x / --no-x switches; list fields take comma-separated values.
"""

from __future__ import annotations

import argparse
import dataclasses
import typing
from pathlib import Path
from typing import Any, get_args, get_origin


def _base_type(tp: Any) -> Any:
    if get_origin(tp) in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        args = [a for a in get_args(tp) if a is not type(None)]
        return _base_type(args[0])
    return tp


def add_dataclass_arguments(parser: argparse.ArgumentParser, cls: type) -> None:
    """Add one option per field of the dataclass `cls` to `parser`."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        meta = f.metadata
        if meta.get("cli") is False:
            continue
        tp = _base_type(hints[f.name])
        default = None
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            default = f.default_factory()  # type: ignore[misc]
        help_ = meta.get("help", "")
        if meta.get("positional"):
            parser.add_argument(f.name, type=_converter(tp), help=help_)
            continue
        flag = meta.get("flag", "--" + f.name.replace("_", "-"))
        names = [flag] + ([meta["short"]] if "short" in meta else [])
        if tp is bool:
            parser.add_argument(*names, dest=f.name, action=argparse.BooleanOptionalAction, default=default,
                                help=help_)
        elif get_origin(tp) is typing.Literal:
            choices = list(get_args(tp))
            parser.add_argument(*names, dest=f.name, choices=choices, default=default,
                                help=f"{help_} (default: {default})")
        else:
            shown = ",".join(map(str, default)) if isinstance(default, (list, tuple)) else default
            parser.add_argument(*names, dest=f.name, type=_converter(tp), default=default,
                                required=default is None and f.default is dataclasses.MISSING
                                and f.default_factory is dataclasses.MISSING,  # type: ignore[misc]
                                help=f"{help_} (default: {shown})")


def _converter(tp: Any):
    if get_origin(tp) in (list, tuple):
        (inner,) = get_args(tp)[:1]
        conv = _converter(inner)
        return lambda s: [conv(x) for x in s.split(",") if x != ""]
    if tp is Path:
        return Path
    if tp in (int, float, str):
        return tp
    return str


def dataclass_from_args(cls: type, args: argparse.Namespace) -> Any:
    """Instantiate `cls` from the parsed options."""
    kw = {f.name: getattr(args, f.name) for f in dataclasses.fields(cls) if hasattr(args, f.name)}
    return cls(**kw)
