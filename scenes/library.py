"""The built-in scenes: one function per asset, returning its AssetSpec (mesh frame: x right, y up, z front).

Sizes are in PartNet-Mobility's normalised units (objects about 1-2 units across, centred near the origin).
Joints are named joint_i and move link_i; the body is the last link, as in PartNet-Mobility.
"""

from __future__ import annotations

import math

from . import textures as tx
from .furniture import GAP, Opening, carcass, door, drawer
from .geometry import Material, box_from_bounds as bb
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


def fridge() -> AssetSpec:
    """Two-door fridge: a freezer door on top and the main door below, both hinged on the right edge."""
    W, H, D, t = 0.7, 1.6, 0.65, 0.03
    x, y, z = (-W / 2, W / 2), (-H / 2, H / 2), (-D / 2, D / 2)
    split_y = 0.3
    textures = {"fridge_label.png": tx.label((0.93, 0.93, 0.9), (0.55, 0.62, 0.7), stripes=4)}
    body = LinkSpec("link_2", "fridge_body", "fridge_frame",
                    tuple(carcass(x, y, z, t, Material("enamel", (0.9, 0.91, 0.92)), shelves=(split_y, -0.25))))
    dx = (x[0] + GAP / 2, x[1] - GAP / 2)
    limit = (0.0, math.radians(120))
    freezer_parts, freezer_joint = door(dx, (split_y + GAP / 2, y[1] - GAP / 2), z[1] + GAP, "right",
                                        Material("freezer_blue", (0.62, 0.75, 0.88)), "joint_0", "link_2",
                                        "link_0", limit=limit, t=0.04, handle_length=0.2)
    main_parts, main_joint = door(dx, (y[0] + GAP / 2, split_y - GAP / 2), z[1] + GAP, "right",
                                  _fit("fridge_label", "fridge_label.png"), "joint_1", "link_2", "link_1",
                                  limit=limit, t=0.04, handle_length=0.4)
    links = [LinkSpec("link_0", "door", "freezer_door", tuple(freezer_parts)),
             LinkSpec("link_1", "door", "refrigerator_door", tuple(main_parts)), body]
    return AssetSpec("fridge", "two-door fridge: freezer door on top, main door below, both hinged on the right",
                     "Refrigerator", links, [freezer_joint, main_joint], "link_2", textures,
                     {"joint_0": (0.0, math.radians(40)), "joint_1": (0.0, math.radians(70))})


def _laptop_feet_and_ports(W: float, D: float, y0: float, y_top: float) -> PartSpec:
    """Rubber feet under the base and three ports on its left side."""
    rubber = Material("rubber", (0.08, 0.08, 0.08))
    feet = [bb((sx * (W / 2 - 0.06) - 0.03, y0 - 0.008, sz * (D / 2 - 0.05) - 0.02),
               (sx * (W / 2 - 0.06) + 0.03, y0, sz * (D / 2 - 0.05) + 0.02), rubber)
            for sx in (-1, 1) for sz in (-1, 1)]
    ports = [bb((-W / 2 - 0.002, y0 + 0.012, z0), (-W / 2, y_top - 0.012, z0 + w), rubber)
             for z0, w in ((-0.2, 0.05), (-0.1, 0.03), (0.0, 0.03))]
    return PartSpec("feet_and_ports", tuple(feet + ports))


def laptop() -> AssetSpec:
    """Laptop: a base and a lid of the same footprint, hinged at the base's back top edge."""
    W, D, base_t, lid_t, gap = 1.0, 0.68, 0.045, 0.025, 0.01
    y0 = -0.25
    y_top = y0 + base_t
    textures = {"keyboard.png": tx.keyboard(), "screen.png": tx.screen(3),
                "logo.png": tx.label((0.25, 0.27, 0.32), (0.85, 0.85, 0.9), stripes=2)}
    deck = Material("aluminium_dark", (0.3, 0.31, 0.34))
    base_parts = (PartSpec("base_frame", (bb((-W / 2, y0, -D / 2), (W / 2, y_top, D / 2), deck),)),
                  PartSpec("keyboard", (bb((-W / 2 + 0.06, y_top, -D / 2 + 0.05), (W / 2 - 0.06, y_top + 0.003,
                                            D / 2 - 0.04), _fit("keyboard", "keyboard.png")),)),
                  _laptop_feet_and_ports(W, D, y0, y_top))
    ly0 = y_top + gap
    shell = Material("lid_silver", (0.72, 0.74, 0.8))
    lid_parts = (PartSpec("screen_frame", (bb((-W / 2, ly0, -D / 2), (W / 2, ly0 + lid_t, D / 2), shell),)),
                 PartSpec("screen", (bb((-W / 2 + 0.05, ly0 - 0.003, -D / 2 + 0.04),
                                        (W / 2 - 0.05, ly0, D / 2 - 0.04), _fit("screen", "screen.png")),)),
                 PartSpec("logo", (bb((-0.08, ly0 + lid_t, -0.08), (0.08, ly0 + lid_t + 0.002, 0.08),
                                      _fit("logo", "logo.png")),)),
                 PartSpec("webcam", (bb((-0.008, ly0 - 0.002, D / 2 - 0.028), (0.008, ly0, D / 2 - 0.012),
                                        Material("camera_black", (0.05, 0.05, 0.06))),)))
    # Axis -x along the lid's back bottom edge: positive angles lift the lid's front edge.
    joint = JointSpec("joint_0", "revolute", "link_1", "link_0", (0.0, round(ly0, 6), -D / 2), (-1.0, 0.0, 0.0),
                      (0.0, math.radians(135)))
    links = [LinkSpec("link_0", "screen", "screen", lid_parts), LinkSpec("link_1", "base_body", "base", base_parts)]
    return AssetSpec("laptop", "laptop: base and a lid of the same size hinged at the back edge", "Laptop",
                     links, [joint], "link_1", textures, {"joint_0": (math.radians(110), math.radians(50))})


def storage() -> AssetSpec:
    """Storage unit with three stacked drawers."""
    W, H, D, t = 0.8, 1.0, 0.55, 0.02
    x, y, z = (-W / 2, W / 2), (-H / 2, H / 2), (-D / 2, D / 2)
    shelves = (-H / 6, H / 6)
    textures = {"birch.png": tx.wood(4, (0.9, 0.82, 0.68), (0.75, 0.64, 0.48)),
                "front_top.png": tx.label((0.75, 0.35, 0.25), (0.95, 0.85, 0.7)),
                "front_mid.png": tx.checker((0.85, 0.75, 0.3), (0.7, 0.58, 0.18), n=6),
                "front_bottom.png": tx.wood(5, (0.4, 0.45, 0.6), (0.25, 0.3, 0.45))}
    body = LinkSpec("link_3", "furniture_body", "storage_frame",
                    tuple(carcass(x, y, z, t, _wood("birch", "birch.png"), shelves=shelves)))
    bounds = [(y[0] + t, shelves[0] - t / 2), (shelves[0] + t / 2, shelves[1] - t / 2), (shelves[1] + t / 2, y[1] - t)]
    fronts = [_wood("front_bottom", "front_bottom.png"), _fit("front_mid", "front_mid.png"),
              _fit("front_top", "front_top.png")]
    links, joints = [], []
    inside = Material("drawer_inside", (0.86, 0.8, 0.68))
    for k in range(3):  # link_0 = top drawer, link_2 = bottom drawer
        yb = bounds[2 - k]
        op = Opening(x[0] + t, x[1] - t, yb[0], yb[1], z[1], z[0] + t)
        parts, depth = drawer(op, fronts[2 - k], inside, overlay=t / 2)
        links.append(LinkSpec(f"link_{k}", "drawer", "drawer", tuple(parts)))
        joints.append(JointSpec(f"joint_{k}", "prismatic", "link_3", f"link_{k}", (0.0, 0.0, 0.0),
                                (0.0, 0.0, 1.0), (0.0, round(0.85 * depth, 3))))
    return AssetSpec("storage", "storage unit with three stacked drawers", "StorageFurniture", links + [body],
                     joints, "link_3", textures,
                     {"joint_0": (0.0, 0.3), "joint_1": (0.05, 0.18), "joint_2": (0.0, 0.22)})


def oven() -> AssetSpec:
    """Oven: a door hinged at its bottom edge (horizontal axis) under a control panel with dials."""
    W, H, D, t = 0.8, 0.8, 0.65, 0.03
    x, y, z = (-W / 2, W / 2), (-H / 2, H / 2), (-D / 2, D / 2)
    panel_y = 0.22
    textures = {"dials.png": tx.dials((0.78, 0.79, 0.8), (0.1, 0.1, 0.1))}
    frame = carcass(x, y, z, t, Material("steel", (0.66, 0.67, 0.7)), shelves=(panel_y, -0.1))
    panel = PartSpec("control_panel", (bb((x[0] + t, panel_y + t / 2, z[1] - t), (x[1] - t, y[1] - t, z[1]),
                                          _fit("dials", "dials.png")),))
    body = LinkSpec("link_1", "oven_body", "frame", tuple(frame) + (panel,))
    dx, dy = (x[0] + GAP / 2, x[1] - GAP / 2), (y[0] + GAP / 2, panel_y - GAP / 2)
    parts, joint = door(dx, dy, z[1] + GAP, "bottom", Material("enamel_black", (0.2, 0.2, 0.22)), "joint_0",
                        "link_1", "link_0", t=0.03, handle_length=0.5)
    glass_mat = Material("glass", (0.2, 0.3, 0.38))
    glass = PartSpec("glass", (bb((dx[0] + 0.1, dy[0] + 0.1, z[1] + GAP + 0.03),
                                  (dx[1] - 0.1, dy[1] - 0.12, z[1] + GAP + 0.033), glass_mat),))
    links = [LinkSpec("link_0", "door", "door", (parts[0], glass, parts[1])), body]
    return AssetSpec("oven", "oven with a door hinged at its bottom edge under a control panel", "Oven", links,
                     [joint], "link_1", textures, {"joint_0": (0.0, math.radians(70))})


def asym_desk() -> AssetSpec:
    """L-shaped desk: a return wing on the left, a pedestal on the right with a drawer over a door."""
    t = 0.02
    top_y, leg = 0.36, 0.05
    textures = {"desk_wood.png": tx.wood(6, (0.55, 0.38, 0.25), (0.38, 0.24, 0.14)),
                "desk_label.png": tx.label((0.9, 0.55, 0.2), (0.3, 0.2, 0.15))}
    wood = _wood("desk_wood", "desk_wood.png")
    grey = Material("pedestal_grey", (0.78, 0.79, 0.77))
    black = Material("leg_black", (0.15, 0.15, 0.16))
    px, py, pz = (0.15, 0.6), (-0.4, top_y), (-0.35, 0.35)
    desktop = PartSpec("desktop", (bb((-0.8, top_y, -0.35), (0.6, top_y + 0.04, 0.35), wood),
                                   bb((-0.8, top_y, 0.35), (-0.3, top_y + 0.04, 0.9), wood)))
    legs = PartSpec("leg", tuple(bb((lx, -0.4, lz), (lx + leg, top_y, lz + leg), black)
                                 for lx, lz in ((-0.78, -0.33), (-0.78, 0.83), (-0.37, 0.83))))
    modesty = PartSpec("back_panel", (bb((-0.73, 0.0, -0.33), (px[0], top_y, -0.31), black),))
    shelf_y = 0.1
    pedestal = carcass(px, py, pz, t, grey, shelves=(shelf_y,), name="pedestal")
    body = LinkSpec("link_2", "desk_body", "desk_frame", (desktop, legs, modesty, pedestal[0]))
    op = Opening(px[0] + t, px[1] - t, shelf_y + t / 2, top_y - t, pz[1], pz[0] + t)
    dparts, depth = drawer(op, _fit("desk_label", "desk_label.png"), Material("drawer_inside", (0.86, 0.8, 0.68)),
                           overlay=t / 2, handle_length=0.15)
    drawer_joint = JointSpec("joint_1", "prismatic", "link_2", "link_1", (0.0, 0.0, 0.0), (0.0, 0.0, 1.0),
                             (0.0, round(0.85 * depth, 3)))
    door_parts, door_joint = door((px[0] + GAP / 2, px[1] - GAP / 2), (py[0] + GAP / 2, shelf_y - GAP / 2),
                                  pz[1] + GAP, "right", Material("door_blue", (0.3, 0.45, 0.65)), "joint_0",
                                  "link_2", "link_0", handle_length=0.18)
    links = [LinkSpec("link_0", "door", "cabinet_door", tuple(door_parts)),
             LinkSpec("link_1", "drawer", "drawer", tuple(dparts)), body]
    return AssetSpec("asym_desk", "L-shaped desk (not symmetric): pedestal with a drawer over a door", "Table",
                     links, [door_joint, drawer_joint], "link_2", textures,
                     {"joint_0": (0.0, math.radians(50)), "joint_1": (0.0, 0.22)})


# Fixed order: the default first.
BUILDERS = {
    "cabinet": cabinet,
    "fridge": fridge,
    "laptop": laptop,
    "storage": storage,
    "oven": oven,
    "asym_desk": asym_desk,
}
