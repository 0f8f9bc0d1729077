"""A drawer's walls, hidden inside the body in both states, continued along its slide (slide_walls); a lid
lifted off a pot, whose rim ends in plain sight, gets nothing, and with gravity nor does one whose skirt
hangs inside the pot's rim."""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from iaao_twin.gaussians import StateImages
from iaao_twin.slide_walls import SlideWallsConfig, StateView, slide_walls
from test_export_fixtures import box_between
from test_masks import render, ring_poses, write_capture

VOXEL = 0.01
W = H = 160
K = np.array([[150.0, 0, W / 2], [0, 150.0, H / 2], [0, 0, 1]])



def _moved(meshes, t):
    return [m.copy().apply_translation(t) for m in meshes]


def _views(parts: list[list[trimesh.Trimesh]], moves, n_views=16):
    """One state: parts[k] is part k's panels, moved by moves[k] (3,) there. Returns (StateImages, pixel
    labels [(H, W)], rendered views)."""
    scene, owner = [], []
    for k, (panels, t) in enumerate(zip(parts, moves)):
        scene += [(m, (120 + 40 * k, 100, 80)) for m in _moved(panels, t)]
        owner += [k] * len(panels)
    owner = np.array(owner + [-1])
    views = [render(scene, T, K, W, H) for T in ring_poses(n_views, radius=1.5, height=0.9, target=(0, 0, 0.2))]
    obs = StateImages(depth_m=np.stack([v.depth_m for v in views]), mask=np.stack([v.ids >= 0 for v in views]),
                      rgb=np.stack([v.rgb for v in views]), K_cv=K,
                      T_world_cam_gl=np.stack([v.T_world_cam_gl for v in views]))
    labels = [owner[v.ids] for v in views]
    return obs, labels, views


def _seen_mesh(tmp_path, start, end, T_start_from_end):
    """Part 1's TSDF mesh over both states, as reconstruct makes it (part_mesh on a written capture)."""
    from iaao_twin.capture_format import load_capture
    from iaao_twin.part_mesh import fuse_part_meshes

    cap = load_capture(write_capture(tmp_path / "cap", start[2], end[2], K, W, H))
    meshes = fuse_part_meshes(cap, {"start": start[1], "end": end[1]}, {0: np.eye(4), 1: T_start_from_end},
                              VOXEL)
    return meshes[1]


def _samples(meshes, n=20000):
    m = trimesh.util.concatenate(meshes)
    return m.sample(n, return_index=True)


def _cabinet():
    """(body panels, drawer panels at its start place)."""
    body = [box_between((-0.2, -0.2, 0), (0.2, -0.19, 0.3)), box_between((-0.2, 0.19, 0), (0.2, 0.2, 0.3)),
            box_between((-0.2, -0.2, 0), (-0.19, 0.2, 0.3)), box_between((-0.2, -0.2, 0), (0.2, 0.2, 0.02)),
            box_between((-0.2, -0.2, 0.27), (0.2, 0.2, 0.28))]
    drawer = [box_between((0.2, -0.2, 0.01), (0.22, 0.2, 0.28)), box_between((-0.1, -0.18, 0.04), (0.2, -0.17, 0.26)),
              box_between((-0.1, 0.17, 0.04), (0.2, 0.18, 0.26)), box_between((-0.1, -0.18, 0.04), (0.2, 0.18, 0.05)),
              box_between((-0.1, -0.18, 0.04), (-0.09, 0.18, 0.26))]
    return body, drawer


def _covered_drawer():
    """A covered drawer as deep as _cabinet()'s body, closed: front, sides, bottom, back (x = -0.18), lid."""
    panels = [((0.2, -0.2, 0.01), (0.22, 0.2, 0.28)), ((-0.18, -0.18, 0.04), (0.2, -0.17, 0.26)),
              ((-0.18, 0.17, 0.04), (0.2, 0.18, 0.26)), ((-0.18, -0.18, 0.04), (0.2, 0.18, 0.05)),
              ((-0.18, -0.18, 0.04), (-0.17, 0.18, 0.26)), ((-0.18, -0.18, 0.25), (0.2, 0.18, 0.26))]
    return [box_between(lo, hi) for lo, hi in panels]


def _drawer_open_8cm(tmp_path, body, drawer, at_start=0.0):
    """The drawer open `at_start` along +x at the start (part_mesh's start world has it there) and 8 cm
    further at the end: (its TSDF mesh over both states, body samples (n, 3) and their normals (n, 3), the
    two StateViews)."""
    start = _views([body, drawer], [(0, 0, 0), (at_start, 0, 0)])
    end = _views([body, drawer], [(0, 0, 0), (at_start + 0.08, 0, 0)])
    seen = _seen_mesh(tmp_path, start, end, _translation(-0.08))
    bp, bf = _samples(body)
    bn = trimesh.util.concatenate(body).face_normals[bf]
    views = [StateView(*start[:2], np.eye(4), 0.0), StateView(*end[:2], _translation(0.08), 0.08)]
    return seen, bp, bn, views


def test_a_drawers_hidden_walls_are_continued_to_its_back(tmp_path):
    # a cabinet open at the front (x = 0.2), 0.4 deep, with a drawer 0.3 long (its back at x = -0.1),
    # closed at the start and open 8 cm at the end: its outer sides and bottom stay inside the body
    body, drawer = _cabinet()
    seen, bp, bn, views = _drawer_open_8cm(tmp_path, body, drawer)
    sw = slide_walls(seen, 1, np.array([1.0, 0, 0]), bp, bn, views, VOXEL)
    assert sw is not None
    assert sw.length > 0.08
    both = trimesh.util.concatenate([seen, sw.mesh])
    gt, _ = _samples(drawer)
    d = cKDTree(both.sample(40000)).query(gt)[0]
    d0 = cKDTree(seen.sample(40000)).query(gt)[0]
    # of the drawer's surface within 2.5 voxels of the mesh: 0.64 seen, 0.84 with the walls (measured)
    assert np.mean(d0 < 2.5 * VOXEL) < 0.7
    assert np.mean(d < 2.5 * VOXEL) > np.mean(d0 < 2.5 * VOXEL) + 0.15
    assert sw.mesh.vertices[:, 0].min() > -0.1 - 2 * VOXEL  # ends at the drawer's own back, seen from above
    # the continuation stays inside the drawer's cross-section (its front is 0.4 wide, 0.27 high)
    assert np.all(np.abs(sw.mesh.vertices[:, 1]) < 0.2 + 1.5 * VOXEL)
    assert np.all((sw.mesh.vertices[:, 2] > 0.01 - 1.5 * VOXEL) & (sw.mesh.vertices[:, 2] < 0.28 + 1.5 * VOXEL))


def test_a_base_panel_seen_in_one_state_only_does_not_stop_the_walls(tmp_path):
    # the drawer's back labelled base in the end state (it is open 8 cm there: the back at x = -0.02): as a
    # static panel it would stop the walls at -0.02 with the drawer closed; seen in that state only, it
    # stops nothing, and the walls run to the drawer's own back (-0.1), seen from above
    body, drawer = _cabinet()
    seen, bp, bn, views = _drawer_open_8cm(tmp_path, body, drawer)
    panel = box_between((-0.03, -0.185, 0.03), (-0.02, 0.185, 0.265))  # across the drawer's section
    back, bf = _samples([panel], 4000)
    B, Bn = np.concatenate([bp, bp, back]), np.concatenate([bn, bn, panel.face_normals[bf]])
    state = np.repeat([0, 1, 1], [len(bp), len(bp), len(back)])  # the body seen in both states
    # the fixture's gaps are 1 cm: a panel 1 cm from the body's floor is not the body's at half a voxel
    cfg = SlideWallsConfig(static_radius_voxels=0.5)
    as_static = slide_walls(seen, 1, np.array([1.0, 0, 0]), B, Bn, views, VOXEL, config=cfg)
    assert as_static is not None and as_static.mesh.vertices[:, 0].min() > -0.05
    sw = slide_walls(seen, 1, np.array([1.0, 0, 0]), B, Bn, views, VOXEL, config=cfg, base_state=state)
    assert sw is not None
    assert -0.1 - 2 * VOXEL < sw.mesh.vertices[:, 0].min() < -0.08


def test_a_covered_drawer_gets_a_floor_under_its_walls_with_gravity(tmp_path):
    # the same drawer with a lid: from above no camera sees its bottom, inside or out, so its walls are
    # continued but nothing says the bottom is there, unless gravity says which way is down
    body, drawer = _cabinet()
    bottom = drawer[3]
    drawer = drawer + [box_between((-0.1, -0.18, 0.25), (0.2, 0.18, 0.26))]
    seen, bp, bn, views = _drawer_open_8cm(tmp_path, body, drawer)
    gt = bottom.sample(5000)
    covered = {}
    for up in (None, np.array([0, 0, 1.0])):
        sw = slide_walls(seen, 1, np.array([1.0, 0, 0]), bp, bn, views, VOXEL, up=up)
        assert sw is not None and sw.length > 0.08
        assert (sw.n_floor > 0) == (up is not None)
        both = trimesh.util.concatenate([seen, sw.mesh])
        covered[up is None] = np.mean(cKDTree(both.sample(40000)).query(gt)[0] < 2.5 * VOXEL)
        assert np.all(np.abs(sw.mesh.vertices[:, 1]) < 0.2 + 1.5 * VOXEL)
        assert np.all(sw.mesh.vertices[:, 2] > 0.01 - 1.5 * VOXEL)
    # of the bottom within 2.5 voxels of the mesh: 0.21 without the floor, 1.00 with it (measured)
    assert covered[True] < 0.5 and covered[False] > 0.8, covered


def _pot():
    """A pot's walls (0.3 wide, 0.2 high) and bottom."""
    return [box_between((-0.15, -0.15, 0), (0.15, -0.14, 0.2)), box_between((-0.15, 0.14, 0), (0.15, 0.15, 0.2)),
            box_between((-0.15, -0.15, 0), (-0.14, 0.15, 0.2)), box_between((0.14, -0.15, 0), (0.15, 0.15, 0.2)),
            box_between((-0.15, -0.15, 0), (0.15, 0.15, 0.01))]


def _lid_lifted(tmp_path, pot, lid, lift):
    """The lid on the pot at the start and lifted by `lift` at the end: (its TSDF mesh over both states,
    pot samples (n, 3) and their normals (n, 3), the two StateViews)."""
    start = _views([pot, lid], [(0, 0, 0), (0, 0, 0)])
    end = _views([pot, lid], [(0, 0, 0), (0, 0, lift)])
    seen = _seen_mesh(tmp_path, start, end, _translation(-lift, axis=2))
    bp, bf = _samples(pot)
    bn = trimesh.util.concatenate(pot).face_normals[bf]
    views = [StateView(*start[:2], np.eye(4), 0.0), StateView(*end[:2], _translation(lift, axis=2), lift)]
    return seen, bp, bn, views


def test_a_lid_lifted_off_a_pot_gets_no_walls(tmp_path):
    lid = [box_between((-0.16, -0.16, 0.2), (0.16, 0.16, 0.215)), box_between((-0.16, -0.16, 0.17), (-0.15, 0.16, 0.2)),
           box_between((0.15, -0.16, 0.17), (0.16, 0.16, 0.2)), box_between((-0.16, -0.16, 0.17), (0.16, -0.15, 0.2)),
           box_between((-0.16, 0.15, 0.17), (0.16, 0.16, 0.2))]  # a plate with a rim over the pot's walls
    seen, bp, bn, views = _lid_lifted(tmp_path, _pot(), lid, 0.08)
    sw = slide_walls(seen, 1, np.array([0, 0, 1.0]), bp, bn, views, VOXEL)
    assert sw is None or sw.length < 3 * VOXEL


def test_a_lid_inside_its_pots_rim_gets_no_walls_with_gravity(tmp_path):
    # a plate resting on the pot's walls with a skirt hanging inside them, lifted 6 cm at the end: the
    # skirt's seen ends (its lower 2 cm stay behind the pot's walls) vanish like a drawer's, and nothing
    # seen stops its columns before the pot's bottom; gravity says the lid rests on the pot (100015 with
    # depth noise)
    # (the skirt 3 cm inside the pot's walls: at 1 cm the claimed test, _claimed_ends, takes its ends, and no
    # walls start with or without gravity)
    lid = [box_between((-0.16, -0.16, 0.2), (0.16, 0.16, 0.215)),
           box_between((-0.115, -0.115, 0.12), (-0.105, 0.115, 0.2)),
           box_between((0.105, -0.115, 0.12), (0.115, 0.115, 0.2)),
           box_between((-0.115, -0.115, 0.12), (0.115, -0.105, 0.2)),
           box_between((-0.115, 0.105, 0.12), (0.115, 0.115, 0.2))]
    seen, bp, bn, views = _lid_lifted(tmp_path, _pot(), lid, 0.06)
    free = slide_walls(seen, 1, np.array([0, 0, 1.0]), bp, bn, views, VOXEL)
    # without gravity the walls run down to the pot's bottom (0.11 below the skirt's seen end; its own end
    # is 0.015 below it)
    assert free is not None and free.length > 0.05
    assert slide_walls(seen, 1, np.array([0, 0, 1.0]), bp, bn, views, VOXEL, up=np.array([0, 0, 1.0])) is None


def _translation(t, axis=0):
    """(4, 4) start world -> the world of a state where the part moved by t along `axis`."""
    T = np.eye(4)
    T[axis, 3] = t
    return T


def test_the_closing_travel_runs_from_the_fronts_rear_face_to_the_bodys_rim():
    from iaao_twin.joints import perpendicular_basis
    from iaao_twin.slide_walls import _closing_travel

    body, drawer = _cabinet()  # closed, the drawer's front (x 0.2 to 0.22) rests on the body's rim (x = 0.2)
    out = np.array([1.0, 0, 0])
    e1, e2 = perpendicular_basis(out)
    B, bf = _samples(body)
    Bn = trimesh.util.concatenate(body).face_normals[bf]
    one_state = np.zeros(len(B), int)

    def travel(panels, opened, B=B, Bn=Bn, state=one_state):
        X, xf = _samples(_moved(panels, (opened, 0, 0)))
        along = trimesh.util.concatenate(panels).face_normals[xf] @ out
        return _closing_travel(X @ out, along, np.stack([X @ e1, X @ e2], 1), B, Bn, state, out, VOXEL, 0.7, 20)

    for opened in (0.0, 0.05, 0.12):
        assert abs(travel(drawer, opened) - opened) < 0.5 * VOXEL, opened
    # as seen before its hidden walls are continued: the front, the first 6 cm of its sides and bottom, and
    # a bar handle 3 cm in front of the front; the handle's rear face is not the panel's (0.10 before)
    seen = [box_between((0.2, -0.2, 0.01), (0.22, 0.2, 0.28)), box_between((0.14, -0.18, 0.04), (0.2, -0.17, 0.26)),
            box_between((0.14, 0.17, 0.04), (0.2, 0.18, 0.26)), box_between((0.14, -0.18, 0.04), (0.2, 0.18, 0.05)),
            box_between((0.25, -0.08, 0.14), (0.26, 0.08, 0.16)), box_between((0.22, -0.08, 0.14), (0.25, -0.07, 0.16)),
            box_between((0.22, 0.07, 0.14), (0.25, 0.08, 0.16))]
    assert abs(travel(seen, 0.05) - 0.05) < 0.5 * VOXEL
    # base points seen in one state only, 1.5 cm in front of the rim at the outline's sides (a neighbour's
    # edges labelled base): the rim is where both states saw it (0.035 with them)
    strip, sf = _samples([box_between((0.2, -0.2, 0.0), (0.215, -0.19, 0.3))], 2000)
    B2, Bn2 = np.r_[B, B, strip], np.r_[Bn, Bn, np.tile(out, (len(strip), 1))]
    state = np.r_[np.zeros(len(B), int), np.ones(len(B) + len(strip), int)]
    assert abs(travel(drawer, 0.05, B2, Bn2, state) - 0.05) < 0.5 * VOXEL
    # a part with no rear-facing front (a plate) has no measure
    plate = [box_between((0.25, -0.2, 0.01), (0.27, 0.2, 0.28))]
    X, xf = _samples(plate)
    along = np.zeros(len(X))
    assert _closing_travel(X @ out, along, np.stack([X @ e1, X @ e2], 1), B, Bn, one_state, out, VOXEL, 0.7,
                           20) == 0.0


def test_a_slides_joint_range_reaches_where_the_body_holds_it_closed(tmp_path):
    # reconstruct's step after the part meshes: the same covered drawer seen 5 and 13 cm open; its joint
    # (value 0 at the start, 0.08 at the end) gets a range from about -0.05, where it is fully closed
    from types import SimpleNamespace

    from iaao_twin.joints import Joint
    from iaao_twin.reconstruct import _continue_slides

    body, _ = _cabinet()
    drawer = _covered_drawer()
    seen, bp, bn, views = _drawer_open_8cm(tmp_path, body, drawer, at_start=0.05)
    data = {"start": SimpleNamespace(images=views[0].images), "end": SimpleNamespace(images=views[1].images)}
    labels = {"start": views[0].labels, "end": views[1].labels}
    joint = Joint("joint_0", "prismatic", "base", "part_1", np.zeros(3), np.array([1.0, 0, 0]), 0.0, 0.08,
                  limit=(0.0, 0.08))
    meshes, notes = {1: seen}, []
    _continue_slides(meshes, data, labels, bp, bn, np.zeros(len(bp), int), {1: _translation(-0.08)}, VOXEL,
                     ["base", "part_1"], [joint], notes)
    assert abs(joint.limit[0] - (-0.05)) < 1.5 * VOXEL and joint.limit[1] == 0.08
    assert len(meshes[1].faces) > len(seen.faces)  # its walls were continued
    assert "range now ends" in notes[0]


def test_a_drawers_own_back_is_a_panel_not_stray_pieces():
    from iaao_twin.slide_walls import _own_back

    rng = np.random.default_rng(0)
    front = 0.30 + 0.001 * rng.standard_normal(1000)
    back = -0.20 + 0.001 * rng.standard_normal(400)
    stray = rng.uniform(-0.10, 0.10, 60)  # pieces of the body labelled with the drawer, spread out
    assert abs(_own_back(np.r_[front, back, stray], 0.1, 0.008, 0.1) - (-0.20)) < 0.005
    assert _own_back(np.r_[front, stray], 0.2, 0.008, 0.1) is None


def test_a_drawer_never_seen_closed_stops_where_the_body_holds_it_closed(tmp_path):
    # a covered drawer as deep as the cabinet (its back at x = -0.18 closed, the body's back panel's inside
    # at -0.19), seen 5 and 13 cm open: nothing seen ends it, and its walls run to the body's back with the
    # drawer where it was seen most closed, 5 cm too far; its front rests on the body's rim at x = 0.2
    # closed, so its columns stop with the drawer closed those 5 cm further, at its back
    body, _ = _cabinet()
    drawer = _covered_drawer()
    seen, bp, bn, views = _drawer_open_8cm(tmp_path, body, drawer, at_start=0.05)
    sw = slide_walls(seen, 1, np.array([1.0, 0, 0]), bp, bn, views, VOXEL)
    assert sw is not None
    assert abs(sw.travel - 0.05) < 1.5 * VOXEL  # 0.049 measured
    assert abs(sw.closed_offset - (-0.05)) < 1.5 * VOXEL  # fully closed: 5 cm back along +x from the start
    # the same slide given the other way round: the closed place is then +5 cm along the direction
    flipped = [StateView(v.images, v.labels, v.T_obs_from_start, -v.offset) for v in views]
    sw_flipped = slide_walls(seen, 1, np.array([-1.0, 0, 0]), bp, bn, flipped, VOXEL)
    assert sw_flipped is not None and abs(sw_flipped.closed_offset - 0.05) < 1.5 * VOXEL
    # the drawer's back at the start is at x -0.13: its walls end there (-0.128 measured)
    assert abs(sw.mesh.vertices[:, 0].min() - (-0.13)) < 2 * VOXEL
    # and are closed there, though fully closed the back rests 1 cm (a voxel) from the body's back panel:
    # all of the back's samples within 2 voxels of the walls (0.69 when the body's panels were looked for
    # half a voxel behind where the columns ended)
    back, _ = _samples([box_between((-0.13, -0.18, 0.04), (-0.12, 0.18, 0.26))], 5000)
    assert np.mean(cKDTree(sw.mesh.sample(40000)).query(back)[0] < 2 * VOXEL) > 0.9
    # without the rim's measure they run on to the body's back panel
    as_seen = slide_walls(seen, 1, np.array([1.0, 0, 0]), bp, bn, views, VOXEL,
                          config=SlideWallsConfig(min_rim_points=10**9))
    assert as_seen is not None and as_seen.travel == 0.0 and as_seen.closed_offset == 0.0
    assert as_seen.mesh.vertices[:, 0].min() < -0.17


def test_walls_are_not_continued_from_body_surface_that_the_parts_mesh_holds(tmp_path):
    # the front stretch of the body's side panels (x > 0.1) labelled with the drawer at the start, the base
    # at the end: the drawer's TSDF mesh holds it, its ends vanish behind the body's pixels, and walls continued
    # from them would run along the body's sides; the end state's views see them as the base's where the
    # drawer's motion took them, so they are the body's and start nothing
    body, drawer = _cabinet()
    rest = body[2:]
    sides = [box_between((-0.2, -0.2, 0), (0.1, -0.19, 0.3)), box_between((-0.2, 0.19, 0), (0.1, 0.2, 0.3))]
    fronts = [box_between((0.1, -0.2, 0), (0.2, -0.19, 0.3)), box_between((0.1, 0.19, 0), (0.2, 0.2, 0.3))]
    start = _views([rest + sides, drawer + fronts], [(0, 0, 0), (0, 0, 0)])
    end = _views([body, drawer], [(0, 0, 0), (0.08, 0, 0)])
    seen = _seen_mesh(tmp_path, start, end, _translation(-0.08))
    assert seen.vertices[:, 1].max() > 0.19  # the mesh holds the body's sides
    bp, bf = _samples(body)
    bn = trimesh.util.concatenate(body).face_normals[bf]
    views = [StateView(*start[:2], np.eye(4), 0.0), StateView(*end[:2], _translation(0.08), 0.08)]
    sw = slide_walls(seen, 1, np.array([1.0, 0, 0]), bp, bn, views, VOXEL)
    # the drawer's own walls are still continued to its back (x = -0.1) ...
    assert sw is not None and sw.mesh.vertices[:, 0].min() < -0.08
    # ... and none from the outside of the body's sides (y = +-0.2: the voxel walls continued from there
    # reached |y| = 0.205 when every vanished end was continued)
    assert np.abs(sw.mesh.vertices[:, 1]).max() < 0.2
