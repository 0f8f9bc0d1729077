"""Reusable furniture pieces made of boxes: hollow carcasses, drawers, doors, handles.

Mesh frame (geometry.py): x right, y up, z front. Fronts (doors, drawer fronts) are overlay slabs in front
of the carcass's front plane, so they open without touching it; drawers and doors keep a few millimetres
of clearance to every carcass panel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .geometry import Material, box_from_bounds
from .spec import JointSpec, PartSpec

GAP = 0.004        # gap between neighbouring fronts, and between a front and the carcass front plane
CLEARANCE = 0.006  # between a drawer box and the carcass panels around it
METAL = Material("metal", (0.72, 0.73, 0.76))


@dataclass(frozen=True)
class Opening:
    """The inner rectangle of a carcass compartment: x0..x1, y0..y1; the front plane at z_front."""

    x0: float
    x1: float
    y0: float
    y1: float
    z_front: float
    z_back: float


def carcass(x: tuple[float, float], y: tuple[float, float], z: tuple[float, float], t: float,
            mat: Material, shelves: tuple[float, ...] = (), uprights: tuple[float, ...] = (),
            name: str = "frame") -> list[PartSpec]:
    """A hollow box open at the front (+z): sides, top, bottom, back panel, horizontal shelves at the
    given y (panel centres) and vertical uprights at the given x. Walls `t` thick."""
    (x0, x1), (y0, y1), (z0, z1) = x, y, z
    panels = [
        ("side_panel_left", (x0, y0, z0), (x0 + t, y1, z1)),
        ("side_panel_right", (x1 - t, y0, z0), (x1, y1, z1)),
        ("top_panel", (x0 + t, y1 - t, z0), (x1 - t, y1, z1)),
        ("bottom_panel", (x0 + t, y0, z0), (x1 - t, y0 + t, z1)),
        ("back_panel", (x0 + t, y0 + t, z0), (x1 - t, y1 - t, z0 + t)),
    ]
    for k, ys in enumerate(shelves):
        panels.append((f"shelf_{k}", (x0 + t, ys - t / 2, z0 + t), (x1 - t, ys + t / 2, z1)))
    for k, xs in enumerate(uprights):
        panels.append((f"upright_{k}", (xs - t / 2, y0 + t, z0 + t), (xs + t / 2, y1 - t, z1)))
    boxes = tuple(box_from_bounds(lo, hi, mat) for _, lo, hi in panels)
    return [PartSpec(name, boxes)]


def handle_bar(center: tuple[float, float, float], length: float, vertical: bool, mat: Material = METAL,
               thickness: float = 0.02, reach: float = 0.035) -> PartSpec:
    """A bar handle: two posts from the front face at z = center[2] and a bar `reach` in front of it."""
    cx, cy, z = center
    half = length / 2
    posts_at = [(cx, cy - half + thickness / 2), (cx, cy + half - thickness / 2)] if vertical else \
        [(cx - half + thickness / 2, cy), (cx + half - thickness / 2, cy)]
    h = thickness / 2
    boxes = [box_from_bounds((px - h, py - h, z), (px + h, py + h, z + reach - thickness), mat)
             for px, py in posts_at]
    if vertical:
        boxes.append(box_from_bounds((cx - h, cy - half, z + reach - thickness), (cx + h, cy + half, z + reach),
                                     mat))
    else:
        boxes.append(box_from_bounds((cx - half, cy - h, z + reach - thickness), (cx + half, cy + h, z + reach),
                                     mat))
    return PartSpec("handle", tuple(boxes))


def drawer(op: Opening, front_mat: Material, box_mat: Material, t: float = 0.012, front_t: float = 0.02,
           overlay: float = 0.0, handle_length: float = 0.2) -> tuple[list[PartSpec], float]:
    """An open-topped drawer sliding out of `op` along +z, with an overlay front and a bar handle.

    overlay: how far the front reaches beyond the opening on every side (covering panel edges).
    Returns the parts and the drawer's inner depth (so a limit can keep it inside the carcass).
    """
    c = CLEARANCE
    x0, x1, y0, y1 = op.x0 + c, op.x1 - c, op.y0 + c, op.y1 - c
    zf = op.z_front + GAP                       # back face of the front panel
    zb = op.z_back + c                          # back of the drawer box
    body = (
        box_from_bounds((x0, y0, zb), (x0 + t, y1 - 0.02, zf), box_mat),          # left side
        box_from_bounds((x1 - t, y0, zb), (x1, y1 - 0.02, zf), box_mat),          # right side
        box_from_bounds((x0 + t, y0, zb), (x1 - t, y1 - 0.02, zb + t), box_mat),  # back
        box_from_bounds((x0 + t, y0, zb + t), (x1 - t, y0 + t, zf), box_mat),     # bottom
    )
    front = box_from_bounds((op.x0 - overlay + GAP / 2, op.y0 - overlay + GAP / 2, zf),
                            (op.x1 + overlay - GAP / 2, op.y1 + overlay - GAP / 2, zf + front_t), front_mat)
    cy = 0.5 * (op.y0 + op.y1)
    handle = handle_bar((0.5 * (op.x0 + op.x1), cy, zf + front_t), handle_length, vertical=False)
    parts = [PartSpec("drawer_front", (front,)), PartSpec("drawer_box", body), handle]
    return parts, zf - zb


def door(x: tuple[float, float], y: tuple[float, float], z_back: float, hinge: str, mat: Material,
         joint_name: str, parent: str, child: str, limit: tuple[float, float] = (0.0, math.pi / 2),
         t: float = 0.02, handle_length: float = 0.25) -> tuple[list[PartSpec], JointSpec]:
    """A door slab x0..x1, y0..y1 with its back face at z_back, hinged on one edge so that positive joint
    values swing it outwards (+z). hinge: "left" or "right" (vertical axis) or "bottom" (horizontal axis,
    an oven door) or "top".
    """
    (x0, x1), (y0, y1) = x, y
    slab = box_from_bounds((x0, y0, z_back), (x1, y1, z_back + t), mat)
    zf = z_back + t
    inset = 0.06
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    # Hinge line on the slab's back edge; axis sign chosen so that +angle moves the free edge to +z.
    if hinge == "left":
        origin, axis = (x0, cy, z_back), (0.0, -1.0, 0.0)
        handle = handle_bar((x1 - inset, cy, zf), handle_length, vertical=True)
    elif hinge == "right":
        origin, axis = (x1, cy, z_back), (0.0, 1.0, 0.0)
        handle = handle_bar((x0 + inset, cy, zf), handle_length, vertical=True)
    elif hinge == "bottom":
        origin, axis = (cx, y0, z_back), (1.0, 0.0, 0.0)
        handle = handle_bar((cx, y1 - inset, zf), handle_length, vertical=False)
    elif hinge == "top":
        origin, axis = (cx, y1, z_back), (-1.0, 0.0, 0.0)
        handle = handle_bar((cx, y0 + inset, zf), handle_length, vertical=False)
    else:
        raise ValueError(f"hinge must be left, right, bottom or top, got {hinge}")
    origin = tuple(round(v, 6) for v in origin)
    joint = JointSpec(joint_name, "revolute", parent, child, origin, axis, limit)
    return [PartSpec("door_surface", (slab,)), handle], joint
