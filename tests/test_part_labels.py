"""Tests of the per-point part labels (part_labels)."""

from __future__ import annotations

import numpy as np

from scipy.spatial import cKDTree

from iaao_twin import gaussians as gs
from iaao_twin import part_labels


def _floor_scene():
    """Two cameras 1 m above a floor at z=0 (depth 1 everywhere), floor points (100, 3) at x, y in
    [0.2, 0.5], and a lift by 0.5 along z as part 1's motion."""
    K = np.array([[50.0, 0, 32], [0, 50.0, 32], [0, 0, 1]])
    cams = np.stack([np.eye(4), np.eye(4)])
    cams[:, 2, 3] = 1.0
    cams[1, 0, 3] = 0.02
    obs = gs.StateImages(depth_m=np.ones((2, 64, 64), np.float32), mask=np.ones((2, 64, 64), bool),
                         rgb=np.zeros((2, 64, 64, 3), np.uint8), K_cv=K, T_world_cam_gl=cams)
    g = np.linspace(0.2, 0.5, 10)
    floor = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    floor = np.c_[floor, np.zeros(len(floor))]
    lift = np.eye(4)
    lift[2, 3] = 0.5
    return obs, floor, lift


def test_points_seen_in_one_state_only_take_a_label_the_other_state_allows():
    # two cameras look down at a floor (the base, at z=0, seen in both states). The end state also shows
    # a point at z=0.5 that no motion explains; its neighbours are base points, but the base motion
    # (identity) would put it where the start cameras saw through to the floor, while part 1's motion
    # (a lift by 0.5) carries it back onto the floor: it must take label 1. A point that every label
    # would put in free space is left out (-1).
    obs, floor, lift = _floor_scene()
    up = np.tile([0.0, 0.0, 1.0], (len(floor) + 2, 1))
    ps = floor
    qe = np.vstack([floor, [[0.0, 0.0, 0.5], [0.05, 0.0, 0.75]]])
    motions = [np.eye(4), lift]
    _, lab_e = part_labels.assign_labels(ps, up[:-2], qe, up, motions, tau=0.02,
                                          visibility=(obs, obs, np.eye(4), 0.01))
    assert lab_e[:-2].tolist() == [0] * len(floor)
    assert lab_e[-2:].tolist() == [1, -1]
    _, lab_plain = part_labels.assign_labels(ps, up[:-2], qe, up, motions, tau=0.02)
    assert lab_plain[-2] == 0  # the neighbour vote alone gets it wrong


def test_fits_need_agreeing_normals():
    # a floor point whose normal points sideways does not fit the floor under the identity: it is not
    # the same surface, only near it
    obs, floor, lift = _floor_scene()
    up = np.tile([0.0, 0.0, 1.0], (len(floor), 1))
    side = up.copy()
    side[0] = [1.0, 0.0, 0.0]
    fits = part_labels._fits(floor, side, cKDTree(floor), up, [np.eye(4), lift], tau=0.02)
    assert fits[1:, 0].all() and not fits[0, 0] and not fits[:, 1].any()


def _two_plates():
    """Pixel samples of one 40 x 40 px view of two coplanar plates (z=0) with a one-pixel gap of no depth
    between them at column 20: left plate columns 0-19, right plate columns 21-39; one Gaussian per
    pixel. Returns (samples, pixel_to_gauss, points (n, 3), image shape (1, 40, 40))."""
    H = W = 40
    rr, cc = np.mgrid[0:H, 0:W]
    keep = (cc != 20).ravel()
    pix = np.flatnonzero(keep)
    pts = np.c_[cc.ravel()[pix] * 0.01, rr.ravel()[pix] * 0.01, np.zeros(len(pix))]
    n = len(pix)
    samples = gs.PixelSamples(points=pts.astype(np.float32), colors=np.zeros((n, 3), np.float32),
                              normals=np.tile([0, 0, 1.0], (n, 1)).astype(np.float32),
                              footprint=np.full(n, 0.01, np.float32), view=np.zeros(n, np.int32), pixel=pix)
    return samples, np.arange(n), pts, (1, H, W)


def test_labels_spread_along_the_surface_not_across_a_gap():
    # the left plate's core is explained by label 0 and the right plate's by label 1 (first columns only);
    # the rest fits nothing and may take either. Along the surface graph the right plate is reached from
    # its own explained columns only, though many of its points are nearer (in 3D, across the gap) to
    # the left plate's explained points than to the right plate's
    samples, p2g, pts, shape = _two_plates()
    g = part_labels.surface_graph(samples, p2g, pts, shape, max_edge=0.015)
    col = np.round(pts[:, 0] / 0.01).astype(int)
    assert part_labels.connected_components(g, directed=False)[0] == 2
    lab = np.full(len(pts), -1)
    lab[col <= 18] = 0
    lab[col >= 36] = 1
    allowed = np.ones((len(pts), 2), bool)
    within = [part_labels._restrict(g, allowed[:, label]) for label in range(2)]
    out = part_labels._propagate(within, part_labels._erode(g, lab, rings=1), allowed)
    assert (out[col <= 19] == 0).all() and (out[col >= 21] == 1).all()


def test_erosion_drops_a_thin_coincidence_but_keeps_a_thin_part():
    samples, p2g, pts, shape = _two_plates()
    g = part_labels.surface_graph(samples, p2g, pts, shape, max_edge=0.015)
    col = np.round(pts[:, 0] / 0.01).astype(int)
    lab = np.zeros(len(pts), int)
    lab[col >= 13] = 1  # label 1's region, columns 13-19 of the left plate
    lab[col == 5] = 1  # and a one-column stripe of label 1 inside label 0's region: a rim coincidence
    lab[col >= 21] = 2
    lab[(col >= 21) & (col <= 23)] = 3  # a three-column part: eroding it away would lose it
    out = part_labels._erode(g, lab, rings=5, keep=0.25)
    assert not (out[col == 5] == 1).any() and (out[col == 18] == 1).any()
    assert (out == 3).any() and (out[col == 30] == 2).all()


def test_a_smooth_patch_no_motion_explains_takes_one_moving_label_and_the_base_keeps_its_points():
    # a plane of points no motion explains (an open door's inside, unseen at the start) that labels 1 and
    # 2 reached from two sides, plus a few base points in it; a crease (normals 90 deg apart) ends the patch
    from scipy.sparse import coo_matrix

    g = np.arange(20)
    ii, jj = np.meshgrid(g, g, indexing="ij")
    n = 400
    idx = (ii * 20 + jj).ravel()
    right, down = idx[(jj < 19).ravel()], idx[(ii < 19).ravel()]
    rows, cols = np.r_[right, down], np.r_[right + 1, down + 20]
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n)).tocsr()
    graph = graph + graph.T
    normals = np.tile([0.0, 0.0, 1.0], (n, 1))
    crease = (jj >= 16).ravel()  # the last four columns face along x: another patch
    normals[crease] = [1.0, 0.0, 0.0]
    lab = np.where((jj < 10).ravel(), 1, 2)  # label 2 holds columns 10-19: the minority of the plane
    lab[:40] = np.where((jj < 10).ravel()[:40], 1, 0)  # rows 0-1: label 1 and the base
    free = np.ones(n, bool)
    allowed = np.ones((n, 3), bool)
    out = part_labels._patch_vote(graph, normals, lab, free, allowed)
    plane = ~crease
    assert np.all(out[plane & (lab >= 1)] == 1)
    assert np.all(out[lab == 0] == 0)
    assert np.all(out[crease] == lab[crease])  # its own patch, all label 2 (or the base) already
    # a label not allowed for a point is not given to it
    allowed[5 * 20 + 12, 1] = False
    assert part_labels._patch_vote(graph, normals, lab, free, allowed)[5 * 20 + 12] == 2


def test_a_part_sliding_along_itself_stops_at_its_colour_edge():
    # a grey blade (columns 0-14) that slid 6 columns out of a red handle (columns 15-59), both one plate
    # at z=0: the end state lacks the blade's first 6 columns, so those fit the slide only, the handle's
    # last 6 fit staying put only, and every column between fits both. Along the graph alone the two
    # labels meet half-way (column ~30); the colour edge stops them at column 15
    H, W, step = 10, 60, 0.01
    rr, cc = np.mgrid[0:H, 0:W]
    ps = np.c_[cc.ravel() * step, rr.ravel() * step, np.zeros(H * W)]
    n = len(ps)
    samples = gs.PixelSamples(points=ps.astype(np.float32), colors=np.zeros((n, 3), np.float32),
                              normals=np.tile([0, 0, 1.0], (n, 1)).astype(np.float32),
                              footprint=np.full(n, step, np.float32), view=np.zeros(n, np.int32),
                              pixel=np.arange(n))
    g = part_labels.surface_graph(samples, np.arange(n), ps, (1, H, W), max_edge=1.5 * step)
    col = cc.ravel()
    kept = col >= 6
    qe, up = ps[kept], np.tile([0.0, 0.0, 1.0], (n, 1))
    slide = np.eye(4)
    slide[0, 3] = 6 * step
    colors = np.where((col < 15)[:, None], [0.5, 0.5, 0.5], [0.8, 0.1, 0.1])
    args = (ps, up, qe, up[kept], [np.eye(4), slide], 0.4 * step)
    graphs = (g, g[kept][:, kept])
    plain, _ = part_labels.assign_labels(*args, graphs=graphs)
    assert (plain[col < 25] == 1).all() and (plain[col > 35] == 0).all()
    cut, _ = part_labels.assign_labels(*args, graphs=graphs, colors=(colors, colors[kept]))
    assert (cut[col < 15] == 1).all() and (cut[col >= 15] == 0).all()


def _near_pairs_graph(points: np.ndarray, joined: np.ndarray, radius: float):
    """(n, n) graph joining the points (n, 3) flagged in `joined` (n,) that lie within radius of each other;
    the others have no edge (as most Gaussians have at 512 px with depth noise)."""
    from scipy.sparse import coo_matrix

    idx = np.flatnonzero(joined)
    pairs = cKDTree(points[idx]).query_pairs(radius, output_type="ndarray")
    a, b = idx[pairs[:, 0]], idx[pairs[:, 1]]
    w = np.linalg.norm(points[a] - points[b], axis=1)
    n = len(points)
    return coo_matrix((np.r_[w, w], (np.r_[a, b], np.r_[b, a])), shape=(n, n)).tocsr()


def test_points_the_graph_does_not_reach_do_not_take_the_label_of_scattered_coincidences():
    # a floor at z=0 seen by both states (the base, x < 0) continues into a floor seen only at the end (an
    # appliance's inside past its open door, x >= 0) that no motion explains, except one point in 20 that
    # part 1's motion (a lift by 0.5) happens to carry onto a start point. The unseen floor has no graph
    # edge. Its points must take the base's label from the base floor beside it, not the coincidences'
    # label from among them; the coincidences keep their own
    step = 0.01
    xs, ys = np.arange(-30, 100) * step, np.arange(30) * step
    floor = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    floor = np.c_[floor, np.zeros(len(floor))]
    seen = floor[:, 0] < 0
    i, j = np.round(floor[:, 0] / step).astype(int), np.round(floor[:, 1] / step).astype(int)
    lucky = ~seen & (i % 4 == 0) & (j % 5 == 0)
    plate = np.c_[np.stack(np.meshgrid(np.arange(30) * step - 2.0, ys, indexing="ij"), -1).reshape(-1, 2),
                  np.full(900, 1.5)]  # part 1 at the start, lifted to z=2 at the end
    lift = np.eye(4)
    lift[2, 3] = 0.5
    ps = np.vstack([floor[seen], floor[lucky] - lift[:3, 3], plate])
    qe = np.vstack([floor, plate + lift[:3, 3]])
    up_s, up_e = np.tile([0.0, 0.0, 1.0], (len(ps), 1)), np.tile([0.0, 0.0, 1.0], (len(qe), 1))
    n_floor = len(floor)
    joined_e = np.r_[seen, np.ones(len(plate), bool)]
    graphs = (_near_pairs_graph(ps, np.ones(len(ps), bool), 1.5 * step),
              _near_pairs_graph(qe, joined_e, 1.5 * step))
    _, lab_e = part_labels.assign_labels(ps, up_s, qe, up_e, [np.eye(4), lift], 0.5 * step, graphs=graphs)
    unseen = np.r_[~seen & ~lucky, np.zeros(len(plate), bool)]
    assert (lab_e[unseen] == 0).mean() > 0.95
    assert (lab_e[:n_floor][lucky] == 1).all() and (lab_e[:n_floor][seen] == 0).all()
    assert (lab_e[n_floor:] == 1).all()


def test_with_no_vote_among_the_nearest_a_point_the_base_cannot_hold_takes_the_nearest_allowed_label():
    # a drawer's side wall seen only when open (x in [0.30, 0.36)): the other state's visibility rules the
    # base out, and its k nearest decided points are the body's (base) beside it. Of the two drawers it may
    # belong to, its own (label 2, its front at x 0.5) is near and the other (label 1) a metre away: the
    # nearest allowed label wins, not the lowest; along the graph where it joins them
    x = np.r_[np.arange(0.20, 0.30, 0.01), np.arange(0.30, 0.36, 0.01), np.arange(0.50, 0.60, 0.01),
              np.arange(1.50, 1.60, 0.01)]
    points = np.c_[x, np.zeros((len(x), 2))]
    lab = np.r_[np.zeros(10, int), np.full(6, -1), np.full(10, 2), np.full(10, 1)]
    allowed = np.ones((len(x), 3), bool)
    allowed[10:16, 0] = False
    out = part_labels._vote(points, lab, allowed, k=8, fill_base=False)
    assert (out[10:16] == 2).all()
    # a graph that joins the wall to label 1's points only (a chain through them), not to label 2's
    from scipy.sparse import coo_matrix

    chain = np.r_[np.arange(10, 16), np.arange(26, 36)]
    a, b = chain[:-1], chain[1:]
    w = np.abs(x[a] - x[b])
    graph = coo_matrix((np.r_[w, w], (np.r_[a, b], np.r_[b, a])), shape=(len(x),) * 2).tocsr()
    out = part_labels._vote(points, lab, allowed, k=8, fill_base=False, graph=graph)
    assert (out[10:16] == 1).all()


def test_a_fit_whose_landing_point_another_motion_alone_explains_is_a_coincidence():
    # end points of a drawer's side wall (label 1's) that label 2's slide happens to carry onto a start
    # point of the body (explained by the base alone) lose that fit; those it carries onto a start point
    # of label 2's own, or onto one several motions explain, keep it
    step = 0.01
    wall = np.c_[np.arange(9) * step, np.zeros((9, 2))]
    slide = np.eye(4)
    slide[0, 3] = -0.13  # start -> end of label 2; its inverse carries end points +0.13 along x
    start = wall + [0.13, 0.0, 0.0]
    fits_start = np.zeros((9, 3), bool)
    fits_start[:3, 0] = True  # the body's face, the base alone
    fits_start[3:6, 2] = True  # label 2's own surface
    fits_start[6:, [0, 2]] = True  # explained by both
    fits_end = np.zeros((9, 3), bool)
    fits_end[:, 2] = True
    out = part_labels._mutual(wall, fits_end, cKDTree(start), fits_start, [np.eye(4), np.eye(4),
                                                                         np.linalg.inv(slide)])
    assert not out[:3, 2].any() and out[3:, 2].all()


def _slide_scene(behind_end: float):
    """A drawer's side wall (z=0, normal up, y in [0, 0.1]) slid 0.2 along x between the states, seen by
    two cameras 1 m above it. At the start (open) the wall spans x in [0, 0.5]; at the end the cameras
    see it only over x in [0.2, 0.4]. Beyond x = 0.4 the end views show depth `behind_end` (0.5: a body
    panel above the wall hides it; 2.0: they saw through the place). A static body plate at x in
    [-0.6, -0.3] is seen in both states. Returns (end images, start points, end points, slide (4, 4))."""
    K = np.array([[50.0, 0, 32], [0, 50.0, 32], [0, 0, 1]])
    cams = np.stack([np.eye(4), np.eye(4)])
    cams[:, 2, 3] = 1.0
    cams[1, 1, 3] = 0.02
    x = (np.arange(64) + 0.5 - 32) / 50.0  # each pixel column's x on the plane z=0
    depth = np.zeros((2, 64, 64), np.float32)
    seen = ((x >= 0.2) & (x <= 0.4)) | ((x >= -0.6) & (x <= -0.3))
    depth[:, :, seen] = 1.0
    depth[:, :, (x > 0.4) & (x <= 0.7)] = behind_end
    obs = gs.StateImages(depth_m=depth, mask=depth > 0, rgb=np.zeros((2, 64, 64, 3), np.uint8), K_cv=K,
                         T_world_cam_gl=cams)

    def plate(x0, x1):
        g = np.stack(np.meshgrid(np.arange(x0, x1 + 1e-9, 0.01), np.arange(0, 0.1 + 1e-9, 0.01)), -1)
        return np.c_[g.reshape(-1, 2), np.zeros(g.size // 2)]

    slide = np.eye(4)
    slide[0, 3] = 0.2
    ps = np.vstack([plate(-0.6, -0.3), plate(0.0, 0.5)])
    qe = np.vstack([plate(-0.6, -0.3), plate(0.2, 0.4)])
    return obs, ps, qe, slide


def test_a_wall_sliding_along_itself_is_not_taken_for_the_base_where_its_continuation_is_hidden():
    # the open wall's points at x in [0.2, 0.4] land on the closed wall under the base's motion (the
    # identity), and where the slide puts them the end views saw nothing: a body panel hid it. Both
    # motions explain them, so they follow the wall's front (x < 0.2, the slide alone explains it) and
    # the whole wall is part 1, as is its rear (x > 0.4), which no motion explains. Where the end views
    # saw through the slid place, the slide is ruled out there and the points stay the base's
    for behind, wall_label in ((0.5, 1), (2.0, 0)):
        obs, ps, qe, slide = _slide_scene(behind)
        up_s, up_e = np.tile([0.0, 0.0, 1.0], (len(ps), 1)), np.tile([0.0, 0.0, 1.0], (len(qe), 1))
        lab_s, lab_e = part_labels.assign_labels(ps, up_s, qe, up_e, [np.eye(4), slide], tau=0.004,
                                                 visibility=(obs, obs, np.eye(4), 0.01))
        body, wall = ps[:, 0] < -0.25, ps[:, 0] >= 0
        middle = wall & (ps[:, 0] > 0.21) & (ps[:, 0] < 0.4)
        assert (lab_s[body] == 0).all()
        assert (lab_s[wall & (ps[:, 0] < 0.19)] == 1).all()
        assert (lab_s[middle] == wall_label).all(), (behind, np.unique(lab_s[middle], return_counts=True))
        assert (lab_e[qe[:, 0] < -0.25] == 0).all()


def test_only_a_slide_along_the_points_own_surface_can_explain_them_as_the_base_does():
    # floor points (z=0, normal up) that the base alone explains and whose landing point the part's motion
    # explains too, with every place the motions put them unseen by the other state (on or under the
    # floor). A slide along the floor maps it onto itself: both motions explain them. A slide down into
    # the floor does not (the floor does not run along it), and a quarter turn about the y axis through the
    # origin maps the floor onto a wall (x=0) that may lie there by chance (a body's front and side panels
    # at a door's hinge): neither changes anything
    obs, floor, _ = _floor_scene()
    up = np.tile([0.0, 0.0, 1.0], (len(floor), 1))
    along, down, turn = np.eye(4), np.eye(4), np.eye(4)
    along[0, 3] = 0.2
    down[2, 3] = -0.2
    turn[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]  # (x, y, 0) -> (0, y, -x)
    fits = np.zeros((len(floor), 2), bool)
    fits[:, 0] = True
    other = np.ones((len(floor), 2), bool)
    for motion, expect in ((along, True), (down, False), (turn, False)):
        out = part_labels._slid_along(floor, up, fits, cKDTree(floor), other, [np.eye(4), motion], np.eye(4), obs,
                                      margin=0.01)
        assert out[:, 0].all() and (out[:, 1] == expect).all()


def test_points_a_slide_maps_onto_themselves_are_decided_first_then_hold_the_rest():
    # points along a line, one unit apart, with labels 0 (base), 1 (a door) and 2 (a slide), each point
    # voting the nearest decided one (k=1, no graph). Left: the door's explained points (x 0-4), points no
    # motion explains (5-14), points the base and the slide both explain because the slide maps their
    # surface onto itself (15-24), the base's (25-29): the ambiguous ones take the base, and then hold the
    # unexplained ones nearer them (10-14) for it, which the door took before (a body by a door's hinge).
    # Right: the slide's explained points (40-44), unexplained ones (45-54), ambiguous ones (55-64), the
    # base's (65-69): the unexplained ones took the slide first and keep it (a drawer's back)
    x = np.arange(70.0)
    P = np.c_[x, np.zeros((70, 2))]
    fits = np.zeros((70, 3), bool)
    fits[x <= 4, 1] = True
    fits[(x >= 15) & (x <= 29), 0] = True
    fits[(x >= 40) & (x <= 44), 2] = True
    fits[(x >= 55), 0] = True
    slid = fits.copy()
    slid[((x >= 15) & (x <= 24)) | ((x >= 55) & (x <= 64)), 2] = True
    lab = part_labels._spread_slid(P, np.tile([0.0, 0.0, 1.0], (70, 1)), fits, slid, None, None, None, None, k=1,
                                   delta_e=20.0)
    expect = np.select([x <= 9, x <= 29, x < 40, x <= 54], [1, 0, -1, 2], 0)
    assert lab[x < 30].tolist() == expect[x < 30].tolist()
    assert lab[x >= 40].tolist() == expect[x >= 40].tolist()
    once = part_labels._spread(P, None, slid, None, None, None, None, 1, 20.0)
    assert (once[(x >= 10) & (x <= 14)] == 1).all()  # one spread alone gives them to the door
