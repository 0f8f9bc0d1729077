"""Twins built directly from trimesh boxes, shared by the export and verify tests (no capture needed), and
the box and surface-sample helpers that the reconstruction-stage tests build their scenes from."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from iaao_twin.joints import Joint
from iaao_twin.twin_format import Part, Twin, save_twin

W, D, H, T = 0.8, 0.5, 1.0, 0.03  # cabinet width, depth, height, wall thickness
DOOR_HINGE = np.array([-W / 2, -D / 2 - 0.015, 0.75])


def box(centre, extents) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=extents)
    m.apply_translation(centre)
    return m


def box_between(lo, hi) -> trimesh.Trimesh:
    """The axis-aligned box with opposite corners lo (3,) and hi (3,)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return box((lo + hi) / 2, hi - lo)


def surface_samples(meshes, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n area-weighted points on the union of meshes and their faces' normals: ((n, 3), (n, 3)).

    rng is the caller's stream: one per scene keeps a test's points the same whichever tests ran before it,
    while the scene's several calls still draw different points."""
    m = trimesh.util.concatenate(meshes)
    p, f = trimesh.sample.sample_surface(m, n, seed=rng)
    return p, m.face_normals[f]


def box_cabinet_meshes() -> dict[str, trimesh.Trimesh]:
    """A hollow carcass with a shelf, a door in front of the upper half and a drawer in the lower half."""
    body = trimesh.util.concatenate([
        box([0, 0, T / 2], [W, D, T]), box([0, 0, H - T / 2], [W, D, T]),
        box([-W / 2 + T / 2, 0, H / 2], [T, D, H]), box([W / 2 - T / 2, 0, H / 2], [T, D, H]),
        box([0, D / 2 - T / 2, H / 2], [W, T, H]), box([0, 0, 0.5], [W - 2 * T, D - 2 * T, T])])
    door = box([DOOR_HINGE[0] + 0.2, DOOR_HINGE[1], 0.75], [W / 2 - 0.01, 0.02, 0.45])
    drawer = trimesh.util.concatenate([
        box([0, -0.02, 0.1], [W - 2 * T - 0.01, D - 2 * T - 0.02, 0.02]),
        box([0, -D / 2 + 0.01, 0.25], [W - 2 * T - 0.01, 0.02, 0.4])])
    return {"base": body, "door": door, "drawer": drawer}


def box_cabinet_joints() -> list[Joint]:
    return [Joint("door_hinge", "revolute", "base", "door", DOOR_HINGE, [0, 0, 1], 0.0, 0.9, (0.0, 1.6),
                  label="door"),
            Joint("drawer_slide", "prismatic", "base", "drawer", [0, 0, 0.25], [0, -1, 0], 0.05, 0.25, (0.0, 0.35),
                  label="drawer")]


def write_box_twin(root: Path, joints: list[Joint] | None = None,
                   meshes: dict[str, trimesh.Trimesh] | None = None) -> Path:
    """Write a twin folder of the box cabinet (parts: base, door, drawer) and return it."""
    root = Path(root)
    (root / "parts").mkdir(parents=True, exist_ok=True)
    meshes = meshes or box_cabinet_meshes()
    rng = np.random.default_rng(0)
    colours = {"base": [200, 160, 110, 255], "door": [90, 120, 200, 255], "drawer": [80, 170, 90, 255]}
    for name, m in meshes.items():
        m = m.copy()
        m.visual.vertex_colors = np.tile(colours.get(name, rng.integers(0, 255, 4)), (len(m.vertices), 1))
        m.export(root / "parts" / f"{name}.obj")
    parts = [Part("base", "body", "parts/base.obj", True)] + \
        [Part(n, n, f"parts/{n}.obj", False) for n in meshes if n != "base"]
    save_twin(Twin(parts, joints if joints is not None else box_cabinet_joints()), root)
    return root
