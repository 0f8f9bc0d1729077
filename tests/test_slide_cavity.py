"""The unseen cavity a drawer runs in: lined in a cabinet's compartment, only under the top of a table,
nowhere for a box sliding in plain sight."""

from __future__ import annotations

import numpy as np

from iaao_twin.cameras import backproject
from iaao_twin.gaussians import StateImages
from iaao_twin.slide_cavity import closed_offset, slide_cavity
from test_export_fixtures import box_between
from test_masks import render, ring_poses

VOXEL = 0.005  # 1 cm of depth tolerance: the cavity's walls lie 2 cm behind the body's outer faces
PX = 384
K = np.array([[360.0, 0, PX / 2], [0, 360.0, PX / 2], [0, 0, 1]])  # 5 mm pixels, one per cell
UP = np.array([0.0, 0.0, 1.0])
SLIDE = np.array([1.0, 0.0, 0.0])
DRAWER = ((-0.2, -0.175, 0.215), (0.27, 0.175, 0.37))  # its box, front panel included; closed


def _box(lo, hi):
    return box_between(lo, hi), (150, 120, 90)


def _observe(body, drawer, n_views=16):
    """Ring views from above (about 27 degrees of elevation) of the body and the drawer boxes:
    (body points (n, 3), drawer vertices (k, 3), [(images, I)])."""
    meshes = body + drawer
    views = [render(meshes, T, K_cv=K, w=PX, h=PX) for T in ring_poses(n_views)]
    pts = np.concatenate([backproject(v.depth_m, K, v.T_world_cam_gl, (v.ids >= 0) & (v.ids < len(body)))[0]
                          for v in views])
    obs = StateImages(depth_m=np.stack([v.depth_m for v in views]), mask=np.stack([v.ids >= 0 for v in views]),
                      rgb=np.stack([v.rgb for v in views]), K_cv=K,
                      T_world_cam_gl=np.stack([v.T_world_cam_gl for v in views]))
    return pts, np.concatenate([m.vertices for m, _ in drawer]), [(obs, np.eye(4))]


def _faces_at(mesh, axis: int, level: float, tol: float = 0.015) -> float:
    """Area of the cavity's faces lying at `level` on `axis` and facing along it."""
    c = mesh.triangles_center
    sel = (np.abs(c[:, axis] - level) < tol) & (np.abs(mesh.face_normals[:, axis]) > 0.99)
    return float(mesh.area_faces[sel].sum())


def _drawer():
    (x0, y0, z0), (x1, y1, z1) = DRAWER
    return [_box((x0, y0 + 0.005, z0), (0.25, y1 - 0.005, z1 - 0.005)), _box((0.25, y0, z0), (x1, y1, z1))]


def test_a_cabinet_compartment_is_lined_on_its_shelf_walls_and_ceiling():
    t = 0.02
    body = [_box((-0.25, -0.2, 0.0), (0.25, -0.2 + t, 0.4)), _box((-0.25, 0.2 - t, 0.0), (0.25, 0.2, 0.4)),
            _box((-0.25, -0.2, 0.4 - t), (0.25, 0.2, 0.4)), _box((-0.25, -0.2, 0.0), (0.25, 0.2, t)),
            _box((-0.25, -0.2, 0.0), (-0.25 + t, 0.2, 0.4)),
            _box((-0.25, -0.2, 0.19), (0.25, 0.2, 0.21)),  # the shelf under the drawer: seen only at its edge
            _box((0.25, -0.19, t), (0.27, 0.19, 0.185))]  # a door closing the compartment below
    pts, verts, views = _observe(body, _drawer())
    shelf_top = (np.abs(pts[:, 2] - 0.21) < 0.004) & (np.abs(pts[:, 0]) < 0.2) & (np.abs(pts[:, 1]) < 0.17)
    assert not shelf_top.any()  # no camera sees the shelf the drawer stands on
    cav = slide_cavity(verts, SLIDE, 0.0, 1.0, pts, None, views, VOXEL, up=UP)
    assert cav is not None
    footprint = (DRAWER[1][0] - DRAWER[0][0]) * (DRAWER[1][1] - DRAWER[0][1])
    floor = _faces_at(cav, 2, DRAWER[0][2] - VOXEL)
    assert floor > 0.7 * footprint  # the shelf, but the strip at the front that the door's top edge shows
    assert _faces_at(cav, 2, DRAWER[1][2] + VOXEL) > 0.7 * footprint  # the ceiling
    for y in (DRAWER[0][1] - VOXEL, DRAWER[1][1] + VOXEL):  # both walls
        assert _faces_at(cav, 1, y) > 0.5 * (DRAWER[1][0] - DRAWER[0][0]) * (DRAWER[1][2] - DRAWER[0][2])
    # nothing outside the body but under the front panel's 1 cm overhang: in front of it, cameras see through
    assert np.all(cav.vertices[:, 0] <= 0.25 + 2 * VOXEL + 1e-9)
    # without gravity the box's axes come from the part's own extent across the slide: the same faces
    free = slide_cavity(verts, SLIDE, 0.0, 1.0, pts, None, views, VOXEL, up=None)
    assert free is not None and abs(free.area - cav.area) < 0.02 * cav.area


def test_a_table_drawer_gets_only_the_top_and_a_drawer_in_plain_sight_nothing():
    legs = [_box((x - 0.02, y - 0.02, 0), (x + 0.02, y + 0.02, 0.38)) for x in (-0.23, 0.23) for y in (-0.22, 0.22)]
    table = legs + [_box((-0.25, -0.24, 0.38), (0.25, 0.24, 0.4))]
    pts, verts, views = _observe(table, [_box(*DRAWER)])
    cav = slide_cavity(verts, SLIDE, 0.0, 1.0, pts, None, views, VOXEL, up=UP)
    assert cav is not None
    footprint = (DRAWER[1][0] - DRAWER[0][0]) * (DRAWER[1][1] - DRAWER[0][1])
    assert _faces_at(cav, 2, DRAWER[1][2] + VOXEL) > 0.7 * footprint  # the table top's underside
    assert _faces_at(cav, 2, DRAWER[0][2] - VOXEL) < 0.05 * footprint  # no floor under it: air
    # a box on a table top, sliding along it in plain sight: its sides are seen, its bottom is the top
    top = [_box((-0.4, -0.3, 0.18), (0.4, 0.3, 0.2))]
    pts, verts, views = _observe(top, [_box((-0.1, -0.1, 0.2), (0.1, 0.1, 0.3))])
    cav = slide_cavity(verts, SLIDE, 0.0, 1.0, pts, None, views, VOXEL, up=UP)
    assert cav is None or cav.area < 0.05 * 0.2 * 0.1


def test_the_closed_position_is_the_one_nearer_the_body():
    body = np.random.default_rng(0).uniform((-0.25, -0.2, 0), (0.25, 0.2, 0.4), (500, 3))
    drawer_out = np.random.default_rng(1).uniform((0.05, -0.18, 0.22), (0.5, 0.18, 0.37), (300, 3))
    assert closed_offset(drawer_out, body, SLIDE, (0.0, -0.25)) == -0.25  # observed open, closed in the end
    assert closed_offset(drawer_out - (0.25, 0, 0), body, SLIDE, (0.0, 0.25)) == 0.0
