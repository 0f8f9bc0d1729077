"""The twin folder format (DESIGN.md): twin.json + parts/<id>.obj (+ Gaussians, labels, summary.png).

One loader and one saver. Part meshes are in the START-state world frame. global_motion maps end-state
world coordinates to start-state ones (a similarity transform; identity when the base did not move).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__
from .errors import UserError
from .fsutil import read_json, write_json
from .joints import Joint


@dataclass
class Part:
    id: str
    label: str
    mesh: str  # path relative to the twin folder, e.g. "parts/base.obj"; "" = a helper link, no geometry
    is_base: bool
    n_points: int = 0


@dataclass
class Twin:
    parts: list[Part]
    joints: list[Joint]
    global_motion: np.ndarray = field(default_factory=lambda: np.eye(4))  # (4, 4) end -> start
    timings: dict[str, float] = field(default_factory=dict)
    static_parts: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)

    def part(self, part_id: str) -> Part:
        for p in self.parts:
            if p.id == part_id:
                return p
        raise KeyError(part_id)

    @property
    def base(self) -> Part:
        return next(p for p in self.parts if p.is_base)

    def geometry_part(self, part_id: str) -> Part:
        """The part itself, or for a helper link without geometry (between the slide and the turn of a
        screw motion) the part that hangs from it."""
        part = self.part(part_id)
        while not part.mesh:
            part = self.part(next(j.child for j in self.joints if j.parent == part.id))
        return part


def save_twin(twin: Twin, root: Path) -> None:
    """Write root/twin.json (meshes are written by the caller under root/parts/)."""
    data = {
        "version": __version__,
        "parts": [vars(p) for p in twin.parts],
        "joints": [{"id": j.name, **j.to_dict()} for j in twin.joints],
        "global_motion": np.asarray(twin.global_motion).tolist(),
        "static_parts": twin.static_parts,
        "timings": twin.timings,
        "notes": twin.notes,
        **twin.extra,
    }
    write_json(Path(root) / "twin.json", data)


def load_twin(root: Path, check_meshes: bool = True) -> Twin:
    """Read and validate root/twin.json; raises UserError on the first problem."""
    root = Path(root)
    data = read_json(root / "twin.json", "twin file")
    if not isinstance(data, dict) or not isinstance(data.get("parts"), list):
        raise UserError(f"{root / 'twin.json'}: must be a JSON object with a list of parts (and joints); "
                        "re-run reconstruct")
    try:
        parts = [Part(id=str(p["id"]), label=str(p.get("label", p["id"])), mesh=str(p["mesh"]),
                      is_base=bool(p.get("is_base", False)), n_points=int(p.get("n_points", 0)))
                 for p in data["parts"]]
    except (KeyError, TypeError) as e:
        raise UserError(f"{root / 'twin.json'}: a part lacks {e}; each part needs id and mesh") from e
    ids = {p.id for p in parts}
    if sum(p.is_base for p in parts) != 1:
        raise UserError(f"{root / 'twin.json'}: exactly one part must have is_base true")
    joints = []
    for jd in data.get("joints", []):
        try:
            j = Joint.from_dict(jd)
        except (KeyError, TypeError) as e:
            raise UserError(f"{root / 'twin.json'}: joint {jd.get('id', '?')} lacks {e}") from e
        except ValueError as e:
            raise UserError(f"{root / 'twin.json'}: {e}; fix the joint record") from e
        for end_name, end in (("parent", j.parent), ("child", j.child)):
            if end not in ids:
                raise UserError(f"{root / 'twin.json'}: joint {j.name} has unknown {end_name} part {end!r}")
        joints.append(j)
    parents = {j.parent for j in joints}
    for p in parts:
        if not p.mesh and (p.is_base or p.id not in parents):
            raise UserError(f"{root / 'twin.json'}: part {p.id} has no mesh; only a helper link that another "
                            "part hangs from may have none")
    if check_meshes:
        for p in parts:
            if p.mesh and not (root / p.mesh).is_file():
                raise UserError(f"part {p.id}: mesh {root / p.mesh} is missing; re-run reconstruct")
    gm = np.asarray(data.get("global_motion", np.eye(4)), dtype=float)
    known = {"version", "parts", "joints", "global_motion", "static_parts", "timings", "notes"}
    return Twin(parts=parts, joints=joints, global_motion=gm, timings=data.get("timings", {}),
                static_parts=list(data.get("static_parts", [])), notes=list(data.get("notes", [])),
                extra={k: v for k, v in data.items() if k not in known})
