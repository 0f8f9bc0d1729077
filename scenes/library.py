"""The built-in scenes: one function per asset, returning its AssetSpec (mesh frame: x right, y up, z front).

Sizes are in PartNet-Mobility's normalised units (objects about 1-2 units across, centred near the origin).
Joints are named joint_i and move link_i; the body is the last link, as in PartNet-Mobility.
"""

from __future__ import annotations

import math

from . import textures as tx
from .furniture import GAP, Opening, carcass, door, drawer
from .geometry import Material
from .spec import AssetSpec, JointSpec, LinkSpec, PartSpec


def _wood(name: str, file: str) -> Material:
    return Material(name, (1.0, 1.0, 1.0), texture=file, uv="world", uv_scale=0.5)


def _fit(name: str, file: str) -> Material:
    return Material(name, (1.0, 1.0, 1.0), texture=file, uv="fit")


def cabinet() -> AssetSpec:
    """Cabinet: a drawer on top, a door below hinged on its left edge."""
    W, H, D, t = 0.9, 1.0, 0.5, 0.02
    x, y, z = (-W / 2, W / 2), (-H / 2, H / 2), (-D / 2, D / 2)
    shelf_y = 0.18
    body_mat = _wood("oak", "oak.png")
    textures = {
        "oak.png": tx.wood(1, (0.82, 0.64, 0.43), (0.62, 0.43, 0.25)),
        "walnut.png": tx.wood(2, (0.52, 0.32, 0.19), (0.33, 0.19, 0.1)),
        "drawer_label.png": tx.label((0.45, 0.6, 0.5), (0.93, 0.9, 0.8)),
    }
    body = LinkSpec("link_2", "cabinet_body", "cabinet_frame", tuple(carcass(x, y, z, t, body_mat, shelves=(shelf_y,))))
    op = Opening(x[0] + t, x[1] - t, shelf_y + t / 2, y[1] - t, z[1], z[0] + t)
    parts, depth = drawer(op, _fit("drawer_label", "drawer_label.png"), Material("drawer_inside", (0.86, 0.8, 0.68)),
                          overlay=t / 2)
    drawer_link = LinkSpec("link_1", "drawer", "drawer", tuple(parts))
    drawer_joint = JointSpec("joint_1", "prismatic", "link_2", "link_1", (0.0, 0.0, 0.0), (0.0, 0.0, 1.0),
                             (0.0, round(0.85 * depth, 3)))
    dx = (x[0] + GAP / 2, x[1] - GAP / 2)
    dy = (y[0] + GAP / 2, shelf_y - GAP / 2)
    parts, door_joint = door(dx, dy, z[1] + GAP, "left", _wood("walnut", "walnut.png"), "joint_0", "link_2",
                             "link_0")
    door_link = LinkSpec("link_0", "door", "cabinet_door", tuple(parts))
    return AssetSpec("cabinet", "cabinet with a drawer on top and a door below hinged on its left edge",
                     "StorageFurniture", [door_link, drawer_link, body], [door_joint, drawer_joint], "link_2",
                     textures, {"joint_0": (0.0, math.radians(60)), "joint_1": (0.0, 0.25)})


# Fixed order: the default first.
BUILDERS = {
    "cabinet": cabinet,
}
