"""Built-in PartNet-Mobility-style scenes: procedural, deterministic assets in PartNet-Mobility's folder layout.

    from scenes import get_scene, list_scenes, DEFAULT_SCENE
    info = get_scene("cabinet")        # builds $IAAO_TWIN_CACHE/scenes/cabinet-<hash>/ on first use
    info.asset_dir / "mobility.urdf"   # load like any PartNet-Mobility asset (z up in the world)
    info.default_state                 # {"joint_0": (0.0, 1.047...), "joint_1": (0.0, 0.25)}
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from iaao_twin.errors import UserError
from iaao_twin.fsutil import atomic_output_dir

from .cache import asset_dir as _asset_dir
from .cache import ensure_built
from .library import BUILDERS
from .writer import write_asset

DEFAULT_SCENE = "cabinet"


@dataclass(frozen=True)
class SceneInfo:
    """A built-in scene: where its asset folder is and which joint values it moves between by default."""

    name: str
    description: str            # one line
    asset_dir: Path             # folder with mobility.urdf etc.
    default_state: dict[str, tuple[float, float]]  # joint name -> (start, end) default values inside limits


def scene_names() -> list[str]:
    """Names of the built-in scenes, in their fixed order (the default first)."""
    return list(BUILDERS)


def _check_name(name: str) -> None:
    if name not in BUILDERS:
        raise UserError(f"unknown scene '{name}'; choose one of: {', '.join(BUILDERS)}")


def build_scene(name: str, out: Path | str, overwrite: bool = False) -> Path:
    """Write scene `name` into the folder `out` (created; atomic; no caching) and return it.

    Raises UserError for an unknown name, or for a non-empty `out` unless overwrite.
    """
    _check_name(name)
    with atomic_output_dir(Path(out), overwrite) as tmp:
        write_asset(BUILDERS[name](), tmp)
    return Path(out).absolute()


def get_scene(name: str, cache_dir: Path | str | None = None) -> SceneInfo:
    """The built-in scene `name`, its asset folder built in the cache if needed.

    cache_dir: cache root instead of $IAAO_TWIN_CACHE (default ~/.cache/iaao-twin).
    Raises UserError for an unknown name, listing the valid ones.
    """
    _check_name(name)
    spec = BUILDERS[name]()
    folder = ensure_built(name, lambda tmp: write_asset(spec, tmp), cache_dir)
    return SceneInfo(name, spec.description, folder, dict(spec.default_state))


def list_scenes(cache_dir: Path | str | None = None) -> list[SceneInfo]:
    """All built-in scenes in a fixed order (the default first), each asset folder built if needed."""
    return [get_scene(name, cache_dir) for name in BUILDERS]


def scene_asset_dir(name: str, cache_dir: Path | str | None = None) -> Path:
    """Where scene `name` is cached (it may not be built yet; get_scene builds it)."""
    _check_name(name)
    return _asset_dir(name, cache_dir)
