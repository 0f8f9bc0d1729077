"""Plain-data description of a built-in asset (links, parts, joints), apart from writing it to files.

Everything is in PartNet-Mobility's mesh frame (x right, y up, z front; see geometry.py). As in
PartNet-Mobility, a joint's origin and axis are given in that common frame, the child link's frame sits at
the joint origin, and the body link hangs under the root `base` by a fixed joint that turns y-up into z-up.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .geometry import Box

# PartNet-Mobility's fixed base joint: mesh frame (y up, front +z) -> world (z up, front -x).
BASE_RPY = (1.570796326794897, 0.0, -1.570796326794897)

SEMANTIC_KIND = {"revolute": "hinge", "prismatic": "slider"}


@dataclass(frozen=True)
class PartSpec:
    """One mesh file of a link: a named semantic part (as mobility_v2.json's parts) made of boxes."""

    name: str
    boxes: tuple[Box, ...]


@dataclass(frozen=True)
class LinkSpec:
    """A link: `label` is its semantics.txt label, `v2_name` its mobility_v2.json name."""

    name: str
    label: str
    v2_name: str
    parts: tuple[PartSpec, ...]

    def boxes(self) -> list[Box]:
        return [b for p in self.parts for b in p.boxes]


@dataclass(frozen=True)
class JointSpec:
    """A movable joint: origin (3,) and unit axis (3,) in the mesh frame, limit (lower, upper) rad or units."""

    name: str
    type: str
    parent: str
    child: str
    origin: tuple[float, float, float]
    axis: tuple[float, float, float]
    limit: tuple[float, float]

    def __post_init__(self) -> None:
        if self.type not in SEMANTIC_KIND:
            raise ValueError(f"joint {self.name}: type must be revolute or prismatic, got {self.type}")
        if abs(float(np.linalg.norm(self.axis)) - 1.0) > 1e-9:
            raise ValueError(f"joint {self.name}: axis must be a unit vector, got {self.axis}")
        if not self.limit[0] < self.limit[1]:
            raise ValueError(f"joint {self.name}: limit must be lower < upper, got {self.limit}")


@dataclass
class AssetSpec:
    """A whole asset. `body` names the static link (fixed under `base`); `links` lists movable links first,
    in joint order, then the body, so link_i is moved by joint_i as in PartNet-Mobility.

    textures: image file name -> (h, w, 3) uint8, written to images/.
    default_state: joint name -> (start, end) values inside the limits.
    """

    name: str
    description: str
    model_cat: str
    links: list[LinkSpec]
    joints: list[JointSpec]
    body: str
    textures: dict[str, np.ndarray] = field(default_factory=dict)
    default_state: dict[str, tuple[float, float]] = field(default_factory=dict)

    def link(self, name: str) -> LinkSpec:
        for link in self.links:
            if link.name == name:
                return link
        raise KeyError(name)

    def joint_of(self, child: str) -> JointSpec | None:
        for j in self.joints:
            if j.child == child:
                return j
        return None

    def validate(self) -> None:
        """Raise ValueError on an inconsistent spec (names, parents, states outside limits, textures)."""
        names = [link.name for link in self.links]
        if len(set(names)) != len(names) or self.body not in names:
            raise ValueError(f"{self.name}: link names must be unique and include the body {self.body}")
        for j in self.joints:
            if j.parent not in names or j.child not in names or j.child == self.body:
                raise ValueError(f"{self.name}: joint {j.name} has a bad parent/child")
        for jname, (start, end) in self.default_state.items():
            j = next((j for j in self.joints if j.name == jname), None)
            if j is None:
                raise ValueError(f"{self.name}: default state names unknown joint {jname}")
            lo, hi = j.limit
            if not (lo <= start <= hi and lo <= end <= hi) or abs(end - start) < 0.2 * (hi - lo):
                raise ValueError(f"{self.name}: default state of {jname} must lie in {j.limit} and move "
                                 f">= 20% of the range")
        for link in self.links:
            part_names = [p.name for p in link.parts]
            if len(set(part_names)) != len(part_names):
                raise ValueError(f"{self.name}: part names of {link.name} must be unique")
            for b in link.boxes():
                if b.material.texture and b.material.texture not in self.textures:
                    raise ValueError(f"{self.name}: texture {b.material.texture} is not generated")
