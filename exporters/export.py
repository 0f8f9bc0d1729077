"""The export stage: twin folder -> TWIN/urdf/ + TWIN/mjcf/, or a PartNet-Mobility folder -> MJCF.

`export_twin(cfg)` and `export_asset(cfg)` are the Python API; cli_export.py is the command line.
"""

from __future__ import annotations

import re
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from iaao_twin import __version__
from iaao_twin.errors import UserError
from iaao_twin.fsutil import atomic_output_dir, atomic_subdirs, write_json

from .settings import DEFAULT_DENSITY, ConvexSettings


@dataclass
class ExportConfig:
    twin: Path | None = field(default=None, metadata={
        "help": "twin folder (with twin.json); the export goes to TWIN/urdf/ and TWIN/mjcf/", "cli": False})
    from_urdf: Path | None = field(default=None, metadata={
        "help": "instead of a twin: a PartNet-Mobility folder (mobility.urdf) to convert to MJCF (needs -o)"})
    output: Path | None = field(default=None, metadata={
        "help": "output folder for --from-urdf", "short": "-o", "flag": "--output"})
    actuators: bool = field(default=True, metadata={
        "help": "add a position actuator per joint to the MJCF (--no-actuators leaves them out)"})
    density: float = field(default=DEFAULT_DENSITY, metadata={
        "help": "density in kg/m^3 for link masses from the collision volume"})
    coacd_threshold: float = field(default=ConvexSettings.threshold, metadata={
        "help": "CoACD concavity threshold (smaller: more, tighter hulls; slower)"})
    max_hulls: int = field(default=ConvexSettings.max_hulls, metadata={
        "help": "maximum convex hulls per part (-1: no limit)"})
    damping: float = field(default=0.0, metadata={"help": "joint damping (N m s/rad or N s/m)"})
    friction: float = field(default=0.0, metadata={"help": "joint friction (N m or N)"})
    jobs: int = field(default=0, metadata={"help": "parallel CoACD processes (0: one per CPU core)"})
    overwrite: bool = field(default=False, metadata={
        "help": "replace an existing export (TWIN/urdf, TWIN/mjcf) or a non-empty --output folder"})
    progress: bool = field(default=True, metadata={"help": "show progress bars", "cli": False})

    def convex_settings(self) -> ConvexSettings:
        if not self.coacd_threshold > 0:
            raise UserError(f"--coacd-threshold must be positive, got {self.coacd_threshold}; try 0.05-0.2")
        if self.max_hulls == 0 or self.max_hulls < -1:
            raise UserError(f"--max-hulls must be -1 or at least 1, got {self.max_hulls}")
        return ConvexSettings(threshold=float(self.coacd_threshold), max_hulls=int(self.max_hulls))

    def check(self) -> None:
        if not (self.density > 0 and np.isfinite(self.density)):
            raise UserError(f"--density must be a positive number of kg/m^3, got {self.density}")
        if not all(np.isfinite(v) and v >= 0 for v in (self.damping, self.friction)):  # NaN went into the MJCF
            raise UserError(f"--damping and --friction must be numbers 0 or more, got {self.damping}, {self.friction}")
        if self.jobs < 0:
            raise UserError(f"--jobs must be 0 (one per CPU core) or more, got {self.jobs}")


@dataclass
class ExportResult:
    urdf: Path | None  # model.urdf (None for --from-urdf)
    mjcf: Path  # model.xml
    scene: Path  # scene.xml
    n_links: int
    n_joints: int
    n_hulls: int
    n_cached: int  # parts whose hulls came from the cache
    timings: dict[str, float]
    notes: list[str]


def add_collisions(robot, link_meshes: dict, cfg: ExportConfig) -> tuple[int, int]:
    """Decompose each link's mesh, attach the hulls as collision shapes and the inertial; (hulls, cached)."""
    from .convex import decompose_meshes
    from .mass import inertial_from_hulls
    from .robot_model import MeshGeom, Shape

    names = [n for n in link_meshes if link_meshes[n] is not None]
    hulls_per_link, stats = decompose_meshes([link_meshes[n] for n in names], cfg.convex_settings(),
                                             jobs=cfg.jobs or None, progress=cfg.progress)
    hulls = dict(zip(names, hulls_per_link))
    for link in robot.links:
        hs = hulls.get(link.name, [])
        stem = re.sub(r"[^A-Za-z0-9_]+", "_", link.name)
        link.collisions = [Shape(MeshGeom(f"{stem}_c{i}", h)) for i, h in enumerate(hs)]
        link.inertial = inertial_from_hulls(hs, cfg.density)
    return stats.n_hulls, stats.n_cached


def export_twin(cfg: ExportConfig) -> ExportResult:
    """Write TWIN/urdf/ and TWIN/mjcf/ all-or-nothing; UserError on bad input (nothing written)."""
    import yourdfpy

    from .from_twin import twin_to_links
    from .mjcf_writer import MjcfOptions, write_mjcf
    from .urdf_writer import write_urdf

    cfg.check()
    if cfg.twin is None:
        raise UserError("no twin folder given; run `iaao-twin export TWIN` or `--from-urdf ASSET -o OUT`")
    twin_dir = Path(cfg.twin)
    if not (twin_dir / "twin.json").is_file():
        raise UserError(f"{twin_dir} has no twin.json; pass a folder written by `iaao-twin reconstruct`")
    for sub in ("urdf", "mjcf"):
        if (twin_dir / sub).exists() and not cfg.overwrite:
            raise UserError(f"{twin_dir / sub} exists; pass --overwrite to replace the export")
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    tl = twin_to_links(twin_dir, cfg.damping, cfg.friction)
    timings["load"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    n_hulls, n_cached = add_collisions(tl.robot, tl.link_meshes, cfg)
    timings["convex"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    with atomic_subdirs(twin_dir, ["urdf", "mjcf"]) as tmp:
        write_urdf(tl.robot, tmp / "urdf")
        try:
            yourdfpy.URDF.load(str(tmp / "urdf" / "model.urdf"), build_scene_graph=True, load_meshes=False)
        except Exception as e:  # our own output must load: a failure here is a bug, reported plainly
            raise RuntimeError(f"the written URDF does not load in yourdfpy: {e}") from e
        _, contact_notes = write_mjcf(tl.robot, tmp / "mjcf", MjcfOptions(actuators=cfg.actuators))
        notes = tl.notes + contact_notes
        timings["write"] = time.perf_counter() - t0
        meta = {"version": __version__, "source": "twin", "twin": str(twin_dir.absolute()),
                "joint_convention": "joint values are the twin's values: value_start = start state, "
                                    "value_end = end state; keyframes 'start' and 'end'",
                "parts": tl.part_to_link, "joints": tl.joint_to_robot,
                "T_world_link_start": {k: v.tolist() for k, v in tl.T_world_link_start.items()},
                "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()},
                "n_hulls": n_hulls, "n_cached": n_cached, "timings": timings, "notes": notes}
        write_json(tmp / "urdf" / "export.json", meta)
        write_json(tmp / "mjcf" / "export.json", meta)
    for stale in ("verify.json", "verify_depth_residual.png"):  # they described the previous export
        (twin_dir / stale).unlink(missing_ok=True)
    return ExportResult(urdf=twin_dir / "urdf" / "model.urdf", mjcf=twin_dir / "mjcf" / "model.xml",
                        scene=twin_dir / "mjcf" / "scene.xml", n_links=len(tl.robot.links),
                        n_joints=len(tl.robot.joints), n_hulls=n_hulls, n_cached=n_cached, timings=timings,
                        notes=notes)


def export_asset(cfg: ExportConfig) -> ExportResult:
    """Convert a PartNet-Mobility folder to OUT/model.xml + scene.xml + meshes/ (atomically)."""
    from .from_urdf import robot_from_urdf
    from .mjcf_writer import MjcfOptions, write_mjcf

    cfg.check()
    if cfg.output is None:
        raise UserError("--from-urdf needs an output folder: add -o OUT")
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    robot, link_meshes, notes = robot_from_urdf(Path(cfg.from_urdf))
    timings["load"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    n_hulls, n_cached = add_collisions(robot, link_meshes, cfg)
    timings["convex"] = time.perf_counter() - t0
    out = Path(cfg.output)
    t0 = time.perf_counter()
    with atomic_output_dir(out, cfg.overwrite) as tmp:
        _, contact_notes = write_mjcf(robot, tmp, MjcfOptions(actuators=cfg.actuators))
        notes = notes + contact_notes
        timings["write"] = time.perf_counter() - t0
        write_json(tmp / "export.json", {
            "version": __version__, "source": "urdf", "asset": str(Path(cfg.from_urdf).absolute()),
            "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()},
            "n_hulls": n_hulls, "n_cached": n_cached, "timings": timings, "notes": notes})
    return ExportResult(urdf=None, mjcf=out / "model.xml", scene=out / "scene.xml", n_links=len(robot.links),
                        n_joints=len(robot.joints), n_hulls=n_hulls, n_cached=n_cached, timings=timings,
                        notes=notes)
