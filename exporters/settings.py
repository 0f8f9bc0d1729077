"""Option dataclasses and defaults of the export and verify stages, apart from the code that uses them
so that the command line (`--help`) loads without trimesh, MuJoCo or CoACD."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

DEFAULT_DENSITY = 600.0  # kg/m^3: between soft wood (~500) and plastic (~900)


@dataclass(frozen=True)
class ConvexSettings:
    threshold: float = 0.08  # CoACD concavity threshold (smaller = more, tighter hulls)
    max_hulls: int = 12  # upper bound on hulls per part (-1 = no bound)
    voxel_resolution: int = 40  # voxels along the longest side for the watertight remesh
    target_faces: int = 1000  # faces after simplification, before CoACD
    # an open surface's connected pieces under this fraction of its largest's faces are left out of the
    # collision shape: a reconstructed base keeps small pieces (inner panels) that only add hulls;
    # a 755-piece base (12085) took CoACD 324 s instead of 13
    min_piece_fraction: float = 0.1
    max_hull_vertices: int = 64  # vertices per hull (MuJoCo collides faster with small hulls)
    # CoACD search effort, well below its defaults (resolution 2000, nodes 20, iterations 150, depth 3):
    # on a 2-core CPU the defaults took 18-70 s for one cabinet body, these 1.6-8.5 s
    sample_resolution: int = 500
    mcts_nodes: int = 10
    mcts_iterations: int = 20
    mcts_max_depth: int = 2
    seed: int = 0


@dataclass
class VerifyConfig:
    twin: Path = field(metadata={"help": "twin folder exported with `iaao-twin export`", "positional": True})
    capture: Path | None = field(default=None, metadata={
        "help": "capture folder to compare rendered depth and masks with (and gt/ when present)"})
    views: int = field(default=0, metadata={"help": "views per state used in the comparison (0: all)"})
    progress: bool = field(default=True, metadata={"help": "show progress", "cli": False})
