"""Per-stage tests of the reconstruction core on synthetic inputs with known answers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from iaao_twin import gaussians as gs
from iaao_twin import global_align, joint_fit, kinematic_tree, moving_parts, part_motion
from iaao_twin.joints import joint_transform, transform_points


def _box_surface(lo, hi, step, rng):
    """(n, 3) points and outward (n, 3) normals sampled on the faces of an axis-aligned box."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    pts, nrm = [], []
    for ax in range(3):
        for side, val in ((-1, lo[ax]), (1, hi[ax])):
            o = [a for a in range(3) if a != ax]
            n = max(4, int(np.prod((hi - lo)[o]) / step ** 2))
            p = np.empty((n, 3))
            p[:, o] = lo[o] + rng.random((n, 2)) * (hi - lo)[o]
            p[:, ax] = val
            nn = np.zeros((n, 3))
            nn[:, ax] = side
            pts.append(p)
            nrm.append(nn)
    return np.concatenate(pts), np.concatenate(nrm)


def _rigid(rotvec, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def test_fuse_plane_and_ply_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    n = 20000
    pts = np.c_[rng.random((n, 2)), np.zeros(n)]
    samples = gs.PixelSamples(points=pts, colors=np.full((n, 3), 0.25), normals=np.tile([0, 0, 1.0], (n, 1)),
                              footprint=np.full(n, 0.004), view=np.zeros(n, int), pixel=np.arange(n))
    g, _ = gs.fuse(samples, 0.02)
    assert 2000 < g.n <= 2601  # about (1 / 0.02)^2 voxels
    assert np.allclose(g.points[:, 2], 0) and np.allclose(g.normals, [0, 0, 1])
    assert np.allclose(g.scales[:, 0], 0.01) and np.allclose(g.scales[:, 2], 0.001)  # max(fp, voxel/2)
    gs.save_ply(tmp_path / "g.ply", g)
    back = gs.load_ply(tmp_path / "g.ply")
    header = (tmp_path / "g.ply").read_bytes()[:700].decode("ascii", "ignore")
    for name in ("f_dc_0", "opacity", "scale_2", "rot_3", "nx"):
        assert f"property float {name}" in header
    assert np.allclose(back.points, g.points, atol=1e-6) and np.allclose(back.colors, 0.25, atol=1e-5)
    assert np.allclose(back.opacity, g.opacity, atol=1e-5)


def test_fuse_keeps_two_faces_of_a_thin_plate_apart():
    # a 4 mm plate in 1 cm voxels: averaging both faces' normals would cancel them
    rng = np.random.default_rng(1)
    n = 4000
    xy = rng.random((n, 2)) * 0.2
    top = np.c_[xy, np.full(n, 0.004)]
    bot = np.c_[xy, np.zeros(n)]
    nrm = np.r_[np.tile([0, 0, 1.0], (n, 1)), np.tile([0, 0, -1.0], (n, 1))]
    s = gs.PixelSamples(np.r_[top, bot], np.full((2 * n, 3), 0.5), nrm, np.full(2 * n, 0.002),
                        np.zeros(2 * n, int), np.arange(2 * n))
    g, _ = gs.fuse(s, 0.01)
    assert np.all(np.abs(g.normals[:, 2]) > 0.99)
    assert np.sum(g.normals[:, 2] > 0) == np.sum(g.normals[:, 2] < 0)


def test_icp_recovers_a_known_rigid_motion():
    rng = np.random.default_rng(2)
    P, N = _box_surface([0, 0, 0], [0.5, 0.3, 0.8], 0.01, rng)
    P2, N2 = _box_surface([0.1, -0.2, 0], [0.2, 0.0, 0.1], 0.01, rng)  # asymmetric foot
    P, N = np.r_[P, P2], np.r_[N, N2]
    T_true = _rigid([0, 0, np.deg2rad(4)], [0.02, -0.01, 0.0])
    Q, QN = transform_points(T_true, P), N @ T_true[:3, :3].T
    T = global_align.icp(P, N, Q, QN, np.eye(4), max_dist=0.05, iters=60)
    T = global_align.icp(P, N, Q, QN, T, max_dist=0.01, iters=30)
    D = np.linalg.inv(T_true) @ T
    assert part_motion.rotation_angle_deg(D) < 0.01 and np.linalg.norm(D[:3, 3]) < 1e-4


def test_global_alignment_locks_on_the_support_not_the_larger_part():
    # a thin base on the ground and a lid larger than it: the lid rotates 70 deg, the whole object
    # rotates 100 deg about z and shifts; the base (support) must win although the lid has more points
    rng = np.random.default_rng(3)
    B, BN = _box_surface([-0.3, -0.2, 0], [0.3, 0.2, 0.03], 0.008, rng)
    B2, B2N = _box_surface([-0.1, -0.15, 0.03], [0.25, 0.05, 0.04], 0.008, rng)
    L, LN = _box_surface([-0.35, 0.2, 0.03], [0.35, 0.22, 0.6], 0.006, rng)
    B, BN = np.r_[B, B2], np.r_[BN, B2N]
    lid = joint_transform("revolute", [0, 0.2, 0.03], [1, 0, 0], np.deg2rad(-70))
    M = _rigid([0, 0, np.deg2rad(100)], [0.2, -0.1, 0])
    start_p, start_n = np.r_[B, L], np.r_[BN, LN]
    end_p = transform_points(M, np.r_[B, transform_points(lid, L)])
    end_n = np.r_[BN, LN @ lid[:3, :3].T] @ M[:3, :3].T
    r = global_align.align_states(start_p, start_n, end_p, end_n, voxel=0.008)
    D = M @ r.T_start_from_end  # identity when T_start_from_end = M^-1
    assert part_motion.rotation_angle_deg(D) < 0.2 and np.linalg.norm(D[:3, 3]) < 3e-3


def test_best_motion_reaches_a_large_edge_hinge_rotation():
    rng = np.random.default_rng(4)
    D, DN = _box_surface([0.25, -0.3, 0.0], [0.27, 0.3, 0.8], 0.01, rng)  # a door
    H, HN = _box_surface([0.27, 0.2, 0.3], [0.31, 0.24, 0.5], 0.005, rng)  # its handle breaks the symmetry
    D, DN = np.r_[D, H], np.r_[DN, HN]
    T_true = joint_transform("revolute", [0.26, -0.3, 0], [0, 0, -1], np.deg2rad(120))
    E, EN = transform_points(T_true, D), DN @ T_true[:3, :3].T
    fit = part_motion.best_motion(D, DN, E, EN, E, EN, voxel=0.01)
    T = part_motion.refine_motion(D, DN, E, EN, fit.T, 0.01)
    err = np.linalg.inv(T_true) @ T
    assert part_motion.rotation_angle_deg(err) < 0.1


@pytest.mark.parametrize("deg", [3.0, 45.0, 178.0])
def test_joint_fit_known_axis_from_known_rotation(deg):
    rng = np.random.default_rng(5)
    pts = rng.random((500, 3)) * [0.02, 0.5, 0.8] + [0.3, -0.25, 0]
    o, d = np.array([0.31, -0.25, 0.0]), np.array([0.0, 0.0, 1.0])
    T = joint_transform("revolute", o, d, np.deg2rad(deg))
    m = joint_fit.fit_joint(T, pts)
    assert m.type == "revolute"
    assert np.degrees(np.arccos(abs(m.direction @ d))) < 1e-6
    assert np.linalg.norm(np.cross(m.origin - o, d)) < 1e-6  # the fitted point lies on the true axis
    assert abs(np.degrees(m.value) - deg) < 1e-6
    assert m.residual < 1e-9


def test_joint_fit_prismatic_and_no_motion():
    pts = np.random.default_rng(6).random((300, 3))
    d = np.array([1.0, 2.0, 0.0]) / np.sqrt(5)
    m = joint_fit.fit_joint(joint_transform("prismatic", [0, 0, 0], d, 0.07), pts)
    assert m.type == "prismatic" and abs(m.value - 0.07) < 1e-9 and np.allclose(m.direction, d)
    # a tiny spurious rotation on top of a slide is still a slide
    T = _rigid([0, 0, np.deg2rad(0.2)], d * 0.07)
    assert joint_fit.fit_joint(T, pts).type == "prismatic"
    assert joint_fit.fit_joint(np.eye(4), pts) is None


def test_a_slide_that_also_turns_the_part_fits_no_joint():
    # a 0.3 m box: a clean slide fits; a 0.2 deg wobble on it still fits; a 12 deg swing about an axis
    # 3 m away (too far for a hinge: 1.5 part sizes) is fitted as a slide, but its turn leaves about
    # 2.5 cm RMS, over 4 voxels of 5 mm, and fits no joint (103100's lid piece)
    pts = np.random.default_rng(6).random((300, 3)) * 0.3
    voxel = 0.005
    slide = joint_fit.fit_joint(joint_transform("prismatic", [0, 0, 0], [1, 0, 0], 0.2), pts)
    wobble = joint_fit.fit_joint(_rigid([0, 0, np.deg2rad(0.2)], [0.2, 0, 0]), pts)
    swing = joint_fit.fit_joint(joint_transform("revolute", [0.15, 3.15, 0.15], [0, 0, 1], np.deg2rad(12)), pts)
    assert slide.type == wobble.type == swing.type == "prismatic"
    assert joint_fit.fits_a_joint(slide, voxel) and joint_fit.fits_a_joint(wobble, voxel)
    assert swing.residual_prismatic > 4 * voxel and not joint_fit.fits_a_joint(swing, voxel)
    hinge = joint_fit.fit_joint(joint_transform("revolute", [0, 0, 0], [0, 0, 1], np.deg2rad(60)), pts)
    assert hinge.type == "revolute" and joint_fit.fits_a_joint(hinge, voxel)


def test_visibility_votes_free_and_occupied():
    # one camera looking down -z at a floor 1 m away: a point half-way is in free space, one on the floor
    # is occupied, one below the floor is hidden
    K = np.array([[50.0, 0, 32], [0, 50.0, 32], [0, 0, 1]])
    T = np.eye(4)
    T[2, 3] = 1.0  # camera at z=1 looking along -z (OpenGL)
    pts = np.array([[0, 0, 0.5], [0, 0, 0.0], [0, 0, -0.5]])

    def votes(depth, mask, dropouts="far"):
        obs = gs.StateImages(depth_m=depth[None].astype(np.float32), mask=None if mask is None else mask[None],
                             rgb=np.zeros((1, 64, 64, 3), np.uint8), K_cv=K, T_world_cam_gl=T[None])
        free, occ = moving_parts.visibility_votes(pts, obs, 0.01, dropouts)
        return free.tolist(), occ.tolist()

    ones, inside = np.ones((64, 64)), np.ones((64, 64), bool)
    assert votes(ones, inside) == ([1, 0, 0], [0, 1, 0])
    # a dropout (an object pixel without depth) takes its neighbours' depth; a large hole says nothing
    hole = ones.copy()
    hole[30:35, 30:35] = 0
    assert votes(hole, inside) == ([1, 0, 0], [0, 1, 0])
    assert votes(np.zeros((64, 64)), inside) == ([0, 0, 0], [0, 0, 0])
    # at an edge the far side: a step from 0.8 m (columns < 32) to 1 m, with the edge's pixels lost
    step = np.where(np.arange(64)[None, :] < 32, 0.8, 1.0) * ones
    step[:, 31:33] = 0
    assert votes(step, inside) == ([1, 0, 0], [0, 1, 0])
    # ... or, asked to, says nothing
    assert votes(hole, inside, "unknown") == ([0, 0, 0], [0, 0, 0])
    assert votes(step, inside, "unknown") == ([0, 0, 0], [0, 0, 0])
    # outside the mask is background, and so is no depth without masks
    assert votes(ones, ~inside) == ([1, 1, 1], [0, 0, 0])
    assert votes(np.zeros((64, 64)), None) == ([1, 1, 1], [0, 0, 0])


def test_split_moving_separates_touching_door_and_drawer():
    rng = np.random.default_rng(7)
    door, door_n = _box_surface([0.25, -0.3, 0.36], [0.27, 0.3, 0.8], 0.008, rng)
    drw, drw_n = _box_surface([0.25, -0.3, 0.0], [0.27, 0.3, 0.355], 0.008, rng)  # touches the door
    h1, h1n = _box_surface([0.27, 0.2, 0.5], [0.3, 0.24, 0.7], 0.005, rng)  # handles
    h2, h2n = _box_surface([0.27, -0.1, 0.15], [0.3, 0.1, 0.19], 0.005, rng)
    door, door_n, drw, drw_n = np.r_[door, h1], np.r_[door_n, h1n], np.r_[drw, h2], np.r_[drw_n, h2n]
    T_door = joint_transform("revolute", [0.26, -0.3, 0], [0, 0, -1], np.deg2rad(60))
    T_drw = joint_transform("prismatic", [0, 0, 0], [1, 0, 0], 0.2)
    ps, ns = np.r_[door, drw], np.r_[door_n, drw_n]
    qe = np.r_[transform_points(T_door, door), transform_points(T_drw, drw)]
    ne = np.r_[door_n @ T_door[:3, :3].T, drw_n]
    truth = np.r_[np.zeros(len(door), int), np.ones(len(drw), int)]
    parts = moving_parts.split_moving(ps, ns, np.ones(len(ps), bool), qe, ne, np.ones(len(qe), bool),
                                      voxel=0.008, min_points=50)
    assert len(parts) == 2
    for p in parts:
        owner = np.bincount(truth[p.idx_start], minlength=2)
        assert owner.max() / owner.sum() > 0.97
        T_true = T_door if owner.argmax() == 0 else T_drw
        assert part_motion.rotation_angle_deg(np.linalg.inv(T_true) @ p.T) < 0.5


def test_kinematic_tree_finds_a_nested_joint():
    rng = np.random.default_rng(8)
    arm1, _ = _box_surface([0, 0, 0.1], [0.4, 0.05, 0.12], 0.01, rng)
    arm2, _ = _box_surface([0.4, 0, 0.1], [0.6, 0.05, 0.12], 0.01, rng)  # hangs on arm1's tip
    base, _ = _box_surface([0, 0, 0], [0.6, 0.05, 0.05], 0.01, rng)
    hinge, _ = _box_surface([0, 0, 0.05], [0.03, 0.05, 0.1], 0.01, rng)  # arm1 rests on it, arm2 does not
    base = np.r_[base, hinge]
    M1 = joint_transform("revolute", [0, 0, 0.11], [0, 1, 0], np.deg2rad(-30))
    J2 = joint_transform("revolute", [0.4, 0, 0.11], [0, 1, 0], np.deg2rad(-40))
    pts = np.r_[base, arm1, arm2]
    labels = np.r_[np.zeros(len(base), int), np.ones(len(arm1), int), np.full(len(arm2), 2)]
    parents = kinematic_tree.build_tree(pts, labels, [np.eye(4), M1, M1 @ J2], voxel=0.01)
    assert parents == [-1, 0, 1]


def test_kinematic_tree_hangs_a_part_on_the_hinge_it_turns_about_not_on_the_base_it_touches():
    # 103100's stapler: the body rests on the base plate but turns about its pin on the arm; the two
    # hinges are parallel, so both motions are clean hinges, and only the hinge's place tells them apart
    rng = np.random.default_rng(11)
    base, _ = _box_surface([0, 0, 0], [0.6, 0.05, 0.05], 0.01, rng)
    hinge, _ = _box_surface([0, 0, 0.05], [0.03, 0.05, 0.1], 0.01, rng)
    arm1, _ = _box_surface([0, 0, 0.1], [0.4, 0.05, 0.12], 0.01, rng)
    arm2, _ = _box_surface([0.38, 0, 0.05], [0.6, 0.05, 0.1], 0.01, rng)  # under arm1's tip, on the base
    base = np.r_[base, hinge]
    M1 = joint_transform("revolute", [0, 0, 0.11], [0, 1, 0], np.deg2rad(-30))
    J2 = joint_transform("revolute", [0.39, 0, 0.1], [0, 1, 0], np.deg2rad(-50))
    pts = np.r_[base, arm1, arm2]
    labels = np.r_[np.zeros(len(base), int), np.ones(len(arm1), int), np.full(len(arm2), 2)]
    motions = [np.eye(4), M1, M1 @ J2]
    assert kinematic_tree.hinge_gap(motions[2], arm2, cKDTree(base), 0.03) > 0.1
    assert kinematic_tree.hinge_gap(J2, arm2, cKDTree(arm1), 0.03) < 0.03
    assert kinematic_tree.build_tree(pts, labels, motions, voxel=0.01) == [-1, 0, 1]


def test_kinematic_tree_keeps_a_drawer_that_touches_a_door_on_the_base():
    # 45940 with depth noise: a drawer slides out beside a door; relative to the door its slide is the door's
    # turn undone, a clean hinge, and here it passes through where they touch; a slide has no hinge relative
    # to the base that could miss the base, so the drawer stays on the base
    rng = np.random.default_rng(12)
    base, _ = _box_surface([0, 0, 0], [0.5, 0.6, 0.5], 0.01, rng)
    door, _ = _box_surface([-0.02, 0, 0.25], [0, 0.3, 0.5], 0.01, rng)
    drawer, _ = _box_surface([0, 0.31, 0.25], [0.4, 0.6, 0.5], 0.01, rng)
    pivot, contact = np.array([-0.01, 0.0, 0.0]), np.array([-0.01, 0.3, 0.0])
    M_door = joint_transform("revolute", pivot, [0, 0, 1], np.deg2rad(60))
    M_drawer = np.eye(4)
    M_drawer[:3, 3] = (M_door[:3, :3] - np.eye(3)) @ (contact - pivot)  # the door's turn undone about the contact
    pts = np.r_[base, door, drawer]
    labels = np.r_[np.zeros(len(base), int), np.ones(len(door), int), np.full(len(drawer), 2)]
    rel = np.linalg.inv(M_door) @ M_drawer
    assert kinematic_tree.hinge_gap(rel, drawer, cKDTree(door), 0.03) < 0.03
    assert kinematic_tree.build_tree(pts, labels, [np.eye(4), M_door, M_drawer], voxel=0.01) == [-1, 0, 0]


def test_global_alignment_of_a_bottom_hinged_door_lying_open(tmp_path):
    # the oven's open door lies near the ground and sits in the end state's support slab: fitting that
    # slab alone dragged the base 3-4 cm off, and the front/back-symmetric body then aligned turned by
    # 180 degrees (measured on this capture before the all-points path: 180.0 deg)
    import os

    from iaao_twin.capture_format import load_capture
    from iaao_twin.cli import main
    from iaao_twin.reconstruct import ReconstructConfig, _stage_gaussians

    os.environ.setdefault("VK_ICD_FILENAMES", "/usr/share/vulkan/icd.d/lvp_icd.json")
    cap = tmp_path / "oven"
    assert main(["capture", "oven", "-o", str(cap), "--views", "16", "--resolution", "128"]) == 0
    cfg = ReconstructConfig(capture=cap, out=tmp_path / "twin", progress=False)
    data, voxel = _stage_gaussians(load_capture(cap), cfg, [])
    S, E = data["start"].g, data["end"].g
    r = global_align.align_states(S.points, S.normals, E.points, E.normals, voxel)
    assert part_motion.rotation_angle_deg(r.T_start_from_end) < 0.5
    assert np.linalg.norm(r.T_start_from_end[:3, 3]) < 2 * voxel


def test_tukey_weight_prefers_a_tight_fit_to_a_loose_one_with_as_many_inliers():
    # a loose motion can put as many points within tau as the true one (a compromise between two similar
    # drawers under depth noise); the Tukey-weighted fit tells them apart, a count does not
    rng = np.random.default_rng(3)
    S, SN = _box_surface([0, 0, 0], [0.4, 0.3, 0.2], 0.01, rng)
    T_true = _rigid([0, 0, 0.3], [0.1, 0.0, 0.0])
    E, EN = transform_points(T_true, S), SN @ T_true[:3, :3].T
    tau = 0.02
    T_loose = _rigid([0, 0, 0.3], [0.1, 0.012, 0.0])  # 12 mm off in y: still within tau on most faces
    n_true = sum(map(len, part_motion.inliers(S, SN, E, EN, T_true, tau)))
    n_loose = sum(map(len, part_motion.inliers(S, SN, E, EN, T_loose, tau)))
    w_true, w_loose = (sum(part_motion.tukey_weight(d, tau)
                           for d in part_motion.match_distances(S, SN, E, EN, T, tau)) for T in (T_true, T_loose))
    assert n_loose > 0.9 * n_true
    assert w_true == pytest.approx(n_true, rel=1e-6)  # exact fit: every weight is 1
    assert w_loose < 0.75 * w_true


@pytest.mark.parametrize("seen_share", [0.6, 0.3])
def test_split_moving_does_not_swap_two_identical_drawers(seen_share):
    # two identical drawers side by side slide out by different amounts; "drawer A onto drawer B's end
    # place" explains as many start points as A's own slide, and more end points when more of B is seen
    # (41083: one drawer open wide at the start): of two hypotheses that explain the same end points from
    # different start points, the smaller motion is taken; and when the drawers' own slides explain only
    # 0.65 of what the swap does (0.3 of the less open drawer seen; 41083 with depth noise 0.69), the swap
    # still loses because both drawers' own motions are there, each moving less
    rng = np.random.default_rng(5)
    a, a_n = _box_surface([0.0, 0.0, 0.0], [0.06, 0.25, 0.12], 0.006, rng)  # shorter than the slides
    b, b_n = a + [0, 0.5, 0], a_n.copy()
    T_a = joint_transform("prismatic", [0, 0, 0], [1, 0, 0], 0.12)
    T_b = joint_transform("prismatic", [0, 0, 0], [1, 0, 0], 0.2)
    seen = rng.random(len(a)) < seen_share  # A seen more than B at the start, less at the end
    ps, ns = np.r_[a, b[seen]], np.r_[a_n, b_n[seen]]
    qe, ne = np.r_[transform_points(T_a, a[seen]), transform_points(T_b, b)], np.r_[a_n[seen], b_n]
    swap = np.eye(4)
    swap[:3, 3] = [0.2, 0.5, 0]  # A's start onto B's end
    truth = np.r_[np.zeros(len(a), int), np.ones(seen.sum(), int)]
    parts = moving_parts.split_moving(ps, ns, np.ones(len(ps), bool), qe, ne, np.ones(len(qe), bool),
                                      voxel=0.008, min_points=50, hypotheses=[swap, T_a, T_b])
    assert len(parts) == 2
    for p in parts:
        owner = np.bincount(truth[p.idx_start], minlength=2)
        assert owner.max() / owner.sum() > 0.97
        T_true = T_a if owner.argmax() == 0 else T_b
        assert np.linalg.norm(p.T[:3, 3] - T_true[:3, 3]) < 0.005


def test_leftovers_are_owned_by_the_parts_whose_motions_explain_them_in_each_state():
    # 41083: of two identical drawers, the start leftovers of one and the end leftovers of the other pair
    # up as a candidate (a swap); neither drawer's motion explains it on average over the two states, but
    # each state's points are explained by one of them; a door is explained by neither
    rng = np.random.default_rng(6)
    a, a_n = _box_surface([0.0, 0.0, 0.0], [0.3, 0.25, 0.12], 0.006, rng)
    b, b_n, c, c_n = a + [0, 0.5, 0], a_n, a + [0, 0, 0.3], a_n
    T_a, T_b = (joint_transform("prismatic", [0, 0, 0], [1, 0, 0], d) for d in (0.12, 0.2))
    T_c = joint_transform("revolute", [0, 0, 0], [0, 0, 1], np.deg2rad(-60))  # a door
    ps, ns = np.r_[a, b, c], np.r_[a_n, b_n, c_n]
    qe = np.r_[transform_points(T_a, a), transform_points(T_b, b), transform_points(T_c, c)]
    ne = ns.copy()
    trees = (cKDTree(ps), cKDTree(ps)), (cKDTree(qe), cKDTree(qe))
    n = len(a)
    parts = [moving_parts.MovingPart(T_a, np.arange(n), np.arange(n), 2 * n),
             moving_parts.MovingPart(T_b, n + np.arange(n), n + np.arange(n), 2 * n)]
    rim, tau = np.flatnonzero(a[:, 0] > 0.28), 0.016

    def owners(S, E):
        return moving_parts._explained_by(parts, (ps[S], ns[S]), (qe[E], ne[E]), trees, (ns, ne), tau)

    assert owners(rim, rim) == (0, 0)  # one drawer's rim, seen in both states
    assert owners(rim, n + rim) == (0, 1)  # the swap
    assert owners(2 * n + np.arange(n), 2 * n + np.arange(n)) is None  # the door


def _cylinder_wall(radius, z0, z1, step, rng):
    """(n, 3) points and outward (n, 3) normals on the side wall of a vertical cylinder (no bottom)."""
    n = int(2 * np.pi * radius * (z1 - z0) / step ** 2)
    phi, z = rng.random(n) * 2 * np.pi, z0 + rng.random(n) * (z1 - z0)
    nrm = np.c_[np.cos(phi), np.sin(phi), np.zeros(n)]
    return np.c_[radius * nrm[:, :2], z], nrm


def _disk(radius, z, step, rng):
    n = int(np.pi * radius ** 2 / step ** 2)
    r, phi = radius * np.sqrt(rng.random(n)), rng.random(n) * 2 * np.pi
    return np.c_[r * np.cos(phi), r * np.sin(phi), np.full(n, z)], np.tile([0.0, 0.0, 1.0], (n, 1))


@pytest.mark.parametrize("lift", [0.016, 0.022])  # 2 voxels (100015 at capture seed 2: 2.4) and 2.75
def test_global_alignment_keeps_a_pot_on_the_ground_when_its_lid_lifts(lift):
    # a pot's vertical wall leaves the height free and its lid is its largest flat face: fitting all points
    # lifts the body with the lid (100015); both states stand on the same ground, so the height is kept
    # (the ground heights agree within 1.3 voxels, a lift beyond 1.75 is refitted), and no turn is tilted
    rng = np.random.default_rng(7)
    W, WN = _cylinder_wall(0.3, 0.0, 0.4, 0.008, rng)
    H, HN = _box_surface([0.3, -0.08, 0.2], [0.45, 0.08, 0.32], 0.008, rng)  # a handle: the pot has one yaw
    L, LN = _disk(0.31, 0.405, 0.006, rng)
    K, KN = _box_surface([-0.04, -0.04, 0.405], [0.04, 0.04, 0.45], 0.006, rng)
    lid_p, lid_n = np.r_[L, K], np.r_[LN, KN]
    start_p, start_n = np.r_[W, H, lid_p], np.r_[WN, HN, lid_n]
    end_p, end_n = np.r_[W, H, lid_p + [0.0, 0.0, lift]], start_n.copy()
    r = global_align.align_states(start_p, start_n, end_p, end_n, voxel=0.008)
    assert part_motion.rotation_angle_deg(r.T_start_from_end) < 0.5
    assert abs(r.T_start_from_end[2, 3]) < 0.008
    assert all(T[2, 2] > 1 - 1e-9 for T in [r.T_start_from_end] + r.alternatives)


def test_a_tilted_match_keeps_its_heading_and_where_it_puts_the_points():
    points = np.random.default_rng(3).random((50, 3))
    T = _rigid([0.03, -0.02, 0.7], [0.1, -0.2, 0.05])
    U = global_align.untilted(T, points)
    assert np.allclose(U[:3, 2], [0, 0, 1]) and np.allclose(U[2, :3], [0, 0, 1])
    assert abs(np.arctan2(U[1, 0], U[0, 0]) - 0.7) < 0.03
    assert np.allclose(transform_points(U, points).mean(0), transform_points(T, points).mean(0))


def test_global_alignment_ignores_the_support_when_the_states_stand_on_different_parts():
    # 103100's stapler: at the end its arm hangs below the base plate, so the lowest slab is the arm's
    # there and the base's at the start; landing one on the other is no evidence, the points explained are
    rng = np.random.default_rng(12)
    B, BN = _box_surface([-0.3, -0.12, 0.0], [0.3, 0.12, 0.04], 0.008, rng)
    A, AN = _box_surface([-0.3, -0.05, 0.06], [0.3, 0.05, 0.1], 0.008, rng)
    drop = joint_transform("revolute", [0.3, 0, 0.08], [0, 1, 0], np.deg2rad(-60))
    start_p, start_n = np.r_[B, A], np.r_[BN, AN]
    end_p, end_n = np.r_[B, transform_points(drop, A)], np.r_[BN, AN @ drop[:3, :3].T]
    r = global_align.align_states(start_p, start_n, end_p, end_n, voxel=0.008)
    assert part_motion.rotation_angle_deg(r.T_start_from_end) < 0.5
    assert np.linalg.norm(r.T_start_from_end[:3, 3]) < 0.008


def test_global_alignment_offers_the_turns_of_a_symmetric_body():
    # a box body looks the same turned by 180 degrees: both turns are offered, the smaller one first
    rng = np.random.default_rng(8)
    B, BN = _box_surface([-0.3, -0.2, 0.0], [0.3, 0.2, 0.3], 0.008, rng)
    F, FN = _box_surface([-0.28, 0.2, 0.3], [0.28, 0.21, 0.5], 0.008, rng)  # a flap on one edge, opened
    flap = joint_transform("revolute", [0, 0.2, 0.3], [1, 0, 0], np.deg2rad(60))
    start_p, start_n = np.r_[B, F], np.r_[BN, FN]
    end_p, end_n = np.r_[B, transform_points(flap, F)], np.r_[BN, FN @ flap[:3, :3].T]
    r = global_align.align_states(start_p, start_n, end_p, end_n, voxel=0.008)
    assert part_motion.rotation_angle_deg(r.T_start_from_end) < 0.5
    turns = sorted(part_motion.rotation_angle_deg(T) for T in r.alternatives)
    assert turns and abs(turns[-1] - 180) < 1.0


def test_global_alignment_offers_the_least_turn_of_a_five_legged_base():
    # a chair: five legs look the same turned by 72 degrees, and the seat turned by 85 and rose (179); the
    # 72-degree turn explains legs and much of the seat, the unturned base the legs only, yet it is the truth
    rng = np.random.default_rng(10)
    legs = [_box_surface([0.0, -0.02, 0.0], [0.35, 0.02, 0.04], 0.008, rng) for _ in range(5)]
    L = np.concatenate([transform_points(_rigid([0, 0, 2 * np.pi * k / 5], [0, 0, 0]), p)
                        for k, (p, _) in enumerate(legs)])
    LN = np.concatenate([n @ _rigid([0, 0, 2 * np.pi * k / 5], [0, 0, 0])[:3, :3].T
                         for k, (_, n) in enumerate(legs)])
    S, SN = _box_surface([-0.25, -0.3, 0.3], [0.3, 0.25, 0.36], 0.008, rng)  # the seat, off-centre
    B, BN = _box_surface([-0.25, 0.2, 0.36], [0.3, 0.25, 0.8], 0.008, rng)  # its back
    seat_p, seat_n = np.r_[S, B], np.r_[SN, BN]
    turn = _rigid([0, 0, np.deg2rad(85)], [0, 0, 0.03])
    start_p, start_n = np.r_[L, seat_p], np.r_[LN, seat_n]
    end_p, end_n = np.r_[L, transform_points(turn, seat_p)], np.r_[LN, seat_n @ turn[:3, :3].T]
    r = global_align.align_states(start_p, start_n, end_p, end_n, voxel=0.008)
    assert abs(part_motion.rotation_angle_deg(r.T_start_from_end) - 72) < 2.0
    assert min(part_motion.rotation_angle_deg(T) for T in r.alternatives) < 1.0


def test_global_alignment_offers_the_least_motion_when_a_long_tray_slid_along_the_floor():
    # 12085: a wire rack as long as the body, down on its floor, slid 0.32 while the whole object turned 5
    # degrees; aligning the rack lands more of the support slab than the body does, and turn for turn the
    # two differ only by the slide. Here a sleeve open at both ends and a tray 0.85 long on its floor,
    # pushed 0.3 through it: the true alignment must be among those offered (the least turn alone
    # offered the slid one)
    rng = np.random.default_rng(11)
    plates = lambda boxes: [_box_surface(lo, hi, 0.01, rng) for lo, hi in boxes]  # noqa: E731
    body = plates([([0, -0.3, 0], [0.6, 0.3, 0.02]), ([0, -0.3, 0.58], [0.6, 0.3, 0.6]),
                   ([0, -0.3, 0], [0.6, -0.28, 0.6]), ([0, 0.28, 0], [0.6, 0.3, 0.6])])
    tray = plates([([-0.3, -0.27, 0.0], [0.55, 0.27, 0.02]), ([-0.3, -0.27, 0], [0.55, -0.26, 0.25]),
                   ([-0.3, 0.26, 0], [0.55, 0.27, 0.25]), ([-0.32, -0.3, 0], [-0.3, 0.3, 0.6])])
    B, BN = (np.concatenate(x) for x in zip(*body))
    P, PN = (np.concatenate(x) for x in zip(*tray))
    push = np.eye(4)
    push[0, 3] = 0.3
    M = _rigid([0, 0, np.deg2rad(5)], [0.05, 0.04, 0])
    end_p = transform_points(M, np.r_[B, transform_points(push, P)])
    end_n = np.r_[BN, PN] @ M[:3, :3].T
    r = global_align.align_states(np.r_[B, P], np.r_[BN, PN], end_p, end_n, voxel=0.01)
    errors = [(part_motion.rotation_angle_deg(M @ G), np.linalg.norm((M @ G)[:3, 3]))
              for G in [r.T_start_from_end] + r.alternatives]
    assert any(a < 0.5 and t < 0.005 for a, t in errors), errors


def test_simplest_explanation_prefers_the_unturned_body():
    # two explanations of the same data: the body still with its flap opening, or the body turned round
    # with the flap's motion making up for it; both explain every moved point, the first moves less
    from iaao_twin.reconstruct import Explanation, explanation_cost, simplest

    rng = np.random.default_rng(9)
    P, _ = _box_surface([-0.3, -0.2, 0.0], [0.3, 0.2, 0.3], 0.01, rng)
    flap = np.arange(len(P) // 4)
    moved = np.zeros(len(P), bool)
    moved[flap] = True
    T_open = joint_transform("revolute", [0, 0.2, 0.3], [1, 0, 0], np.deg2rad(60))
    turn = _rigid([0, 0, np.pi], [0, 0, 0])

    def explain(G, parts):
        return Explanation(G, parts, None, None, *explanation_cost(G, parts, P, moved, moved))

    still = explain(np.eye(4), [moving_parts.MovingPart(T_open, flap, flap, 100)])
    turned = explain(turn, [moving_parts.MovingPart(turn @ T_open, flap, flap, 100)])
    assert still.unexplained == turned.unexplained == 0 and still.travel < turned.travel
    assert simplest([turned, still]) == 1
    # unless the unturned body leaves the moved points unexplained
    lost = explain(np.eye(4), [])
    assert lost.unexplained == pytest.approx(0.25, abs=0.01) and lost.travel == 0
    assert simplest([turned, lost]) == 0


def test_a_lid_explained_in_two_slid_pieces_loses_to_the_lid_as_one():
    # a long lid turned 69 degrees: one explanation moves it as one body but leaves 2 % of the moved points
    # unexplained, the other cuts it in two touching pieces that turn alike and slide apart along its
    # length and explains every moved point (103100's stapler under a base alignment slid along the base)
    from iaao_twin.reconstruct import Explanation, explanation_cost, simplest

    rng = np.random.default_rng(4)
    voxel = 0.01
    P, _ = _box_surface([0.0, -0.1, 0.0], [1.2, 0.1, 0.03], voxel, rng)
    lid = np.flatnonzero(P[:, 2] > 0.0)
    moved = np.zeros(len(P), bool)
    moved[lid] = True
    turn = joint_transform("revolute", [1.2, 0.0, 0.0], [0, 1, 0], np.deg2rad(69))
    slid = _rigid([0, 0, 0], turn[:3, :3] @ [0.1, 0.0, 0.0]) @ turn
    front, back = lid[P[lid, 0] < 0.6], lid[P[lid, 0] >= 0.6]

    def explain(parts):
        return Explanation(np.eye(4), parts, None, None, *explanation_cost(np.eye(4), parts, P, moved, moved,
                                                                          voxel))

    whole = explain([moving_parts.MovingPart(turn, lid[len(lid) // 50:], lid[len(lid) // 50:], 100)])
    pieces = explain([moving_parts.MovingPart(turn, back, back, 100), moving_parts.MovingPart(slid, front, front, 50)])
    assert whole.unexplained == pytest.approx(0.02 * len(lid) / len(P), rel=0.1)
    assert pieces.unexplained > 0.3 * len(lid) / len(P)  # the smaller piece does not count
    assert simplest([pieces, whole]) == 1
    # without the rule (no voxel) the pieces explained more and won
    assert explanation_cost(np.eye(4), pieces.parts, P, moved, moved)[0] == 0.0
    # two touching parts turning differently (a lid and a flap on it) both count
    flap = explain([moving_parts.MovingPart(turn, back, back, 100),
                    moving_parts.MovingPart(_rigid([0, 0.5, 0], [0, 0, 0]) @ turn, front, front, 50)])
    assert flap.unexplained == 0.0


def test_a_symmetric_base_turned_otherwise_with_the_same_parts_loses_to_the_least_travel():
    # 179's chair at capture seed 1: every turn of its five-legged base explains its seat by the same turn in
    # the world, and the 72-degree one left fewer moved points unexplained (each turn finds other points
    # moved): the same account of the parts, so the travel decides
    from iaao_twin.reconstruct import Explanation, simplest

    rng = np.random.default_rng(5)
    voxel = 0.01
    P, _ = _box_surface([-0.3, -0.3, 0.0], [0.3, 0.3, 0.3], voxel, rng)  # square: four turns fit
    seat = np.flatnonzero(P[:, 2] > 0.25)
    T_seat = joint_transform("revolute", [0, 0, 0], [0, 0, 1], np.deg2rad(105))
    turn = _rigid([0, 0, np.pi / 2], [0, 0, 0])
    part = lambda T: [moving_parts.MovingPart(T, seat, seat, 100)]  # noqa: E731
    still = Explanation(np.eye(4), part(T_seat), None, None, 0.12, 0.40)
    turned = Explanation(turn, part(turn @ T_seat), None, None, 0.10, 0.60)  # the seat's world motion again
    assert simplest([still, turned]) == 1  # by the unexplained share alone
    assert simplest([still, turned], points=P, voxel=voxel) == 0
    # a turned base whose seat moves otherwise in the world is another account: the data term decides
    other = Explanation(turn, part(T_seat), None, None, 0.10, 0.60)
    assert simplest([still, other], points=P, voxel=voxel) == 1
    # under the same alignment, fewer points on the parts is not a reason to win
    fewer = Explanation(np.eye(4), [moving_parts.MovingPart(T_seat, seat[:10], seat[:10], 10)], None, None,
                        0.12, 0.30)
    best = Explanation(np.eye(4), part(T_seat), None, None, 0.10, 0.40)
    assert simplest([fewer, best], points=P, voxel=voxel) == 1
    # the turned account with a splinter of the seat and the wall below it, turned 4 degrees off the seat
    # about another centre, is still the same account (seed 1's chair: its 72-degree base won with one)
    splinter = np.flatnonzero((P[:, 0] > 0.2) & (P[:, 2] > 0.15))
    T_off = joint_transform("revolute", [0.25, 0, 0], [0, 0, 1], np.deg2rad(109))
    with_splinter = Explanation(turn, part(turn @ T_seat) + [moving_parts.MovingPart(turn @ T_off, splinter, splinter,
                                                                                      10)], None, None, 0.09, 0.60)
    assert simplest([still, with_splinter], points=P, voxel=voxel) == 0
    # a second part that turns otherwise is more than a splinter: the data term decides
    T_flap = joint_transform("revolute", [0.25, 0, 0], [0, 0, 1], np.deg2rad(60))
    flap = moving_parts.MovingPart(turn @ T_flap, splinter, splinter, 10)
    with_part = Explanation(turn, part(turn @ T_seat) + [flap], None, None, 0.09, 0.60)
    assert simplest([still, with_part], points=P, voxel=voxel) == 1


def test_pieces_of_one_body_turned_alike_join_under_the_motion_that_lands_them():
    # 103100 at capture seed 1: the stapler's body came out as pieces that turn alike, one of them with its
    # pivot 0.36 units off (slid along the body); they become one part under the true motion, and a door
    # touching them that turns otherwise stays a part of its own
    from types import SimpleNamespace

    from iaao_twin.reconstruct import _join_turned_alike

    rng = np.random.default_rng(21)
    voxel = 0.01
    body, body_n = _box_surface([0.0, -0.1, 0.0], [1.2, 0.1, 0.05], voxel, rng)
    door, door_n = _box_surface([-0.3, -0.1, 0.0], [0.0, 0.1, 0.05], voxel, rng)
    P, N = np.r_[body, door], np.r_[body_n, door_n]
    nb = len(body)
    T_true = joint_transform("revolute", [1.2, 0.0, 0.0], [0, 1, 0], np.deg2rad(60))
    T_door = joint_transform("revolute", [0.0, 0.0, 0.0], [0, 1, 0], np.deg2rad(30))
    Q = np.r_[transform_points(T_true, body), transform_points(T_door, door)]
    Qn = np.r_[body_n @ T_true[:3, :3].T, door_n @ T_door[:3, :3].T]
    T_slid = _rigid([0, 0, 0], T_true[:3, :3] @ [0.3, 0.0, 0.0]) @ T_true
    near_end = np.flatnonzero(P[:nb, 0] > 0.8)  # by the hinge: the smaller piece, under the true motion
    far_end = np.flatnonzero(P[:nb, 0] <= 0.8)
    door_idx = nb + np.arange(len(door))
    found = [moving_parts.MovingPart(T_slid, far_end, far_end, 50),
             moving_parts.MovingPart(T_true, near_end, near_end, 100),
             moving_parts.MovingPart(T_door, door_idx, door_idx, 80)]
    motions = [np.eye(4), T_slid, T_true, T_door]
    rescanned, notes = [2, 3], []
    labels = np.zeros(len(P) + 5, dtype=int)  # after the labels stage (five more points: the base's)
    labels[far_end], labels[near_end], labels[door_idx] = 1, 2, 3
    _join_turned_alike(found, motions, rescanned, SimpleNamespace(points=P, normals=N), cKDTree(Q), Qn, voxel, notes,
                       labels=(labels,))
    assert len(found) == 2 and len(motions) == 3 and len(notes) == 1
    assert np.allclose(motions[1], T_true) and np.allclose(motions[2], T_door)
    assert np.array_equal(found[0].idx_start, np.arange(nb))
    assert np.array_equal(found[1].idx_start, door_idx)
    assert rescanned == [1, 2]
    assert (labels[:nb] == 1).all() and (labels[door_idx] == 2).all() and (labels[len(P):] == 0).all()


def test_a_piece_split_off_a_rescanned_lid_joins_it_and_a_door_stays():
    # 103100 misaligned: the lid's tip was found as a part of its own (a long "slide") while the lid's pivot
    # was off; once hinge_valley corrected the lid's turn, the tip's points land under it better than under
    # their own motion and join the lid; a door turning elsewhere is left alone
    from types import SimpleNamespace

    from iaao_twin.reconstruct import _rejoin_pieces

    rng = np.random.default_rng(13)
    voxel = 0.01
    lid, lid_n = _box_surface([0.0, -0.1, 0.0], [1.2, 0.1, 0.03], voxel, rng)
    door, door_n = _box_surface([1.5, -0.2, 0.0], [1.52, 0.2, 0.4], voxel, rng)
    T_lid = joint_transform("revolute", [1.2, 0.0, 0.0], [0, 1, 0], np.deg2rad(69))
    T_door = joint_transform("revolute", [1.5, -0.2, 0.0], [0, 0, 1], np.deg2rad(50))
    tip = lid[:, 0] < 0.2
    T_tip = _rigid([0, 0, 0], transform_points(T_lid, lid[tip]).mean(0) - lid[tip].mean(0))  # a slide
    P, Pn = np.r_[lid, door], np.r_[lid_n, door_n]
    Q = np.r_[transform_points(T_lid, lid), transform_points(T_door, door)]
    Qn = np.r_[lid_n @ T_lid[:3, :3].T, door_n @ T_door[:3, :3].T]
    lab = np.r_[np.where(tip, 3, 1), np.full(len(door), 2)]
    idx = [np.flatnonzero(lab == k) for k in (1, 2, 3)]
    found = [moving_parts.MovingPart(T, i, i, len(i)) for T, i in zip((T_lid, T_door, T_tip), idx)]
    motions, lab_s, lab_e, notes = [np.eye(4), T_lid, T_door, T_tip], lab.copy(), lab.copy(), []
    tree_q = cKDTree(Q)
    S = SimpleNamespace(points=P, normals=Pn)
    _rejoin_pieces([1], motions, found, lab_s, lab_e, S, tree_q, Q, Qn, voxel, notes)
    assert len(motions) == 3 and len(found) == 2 and "part_3" in notes[0] and "joined part_1" in notes[0]
    assert "corrected turn" in notes[0]
    assert np.all(lab_s[: len(lid)] == 1) and np.all(lab_s[len(lid):] == 2) and np.array_equal(lab_s, lab_e)
    assert np.array_equal(found[0].idx_start, np.flatnonzero(lab_s == 1))
    # a piece joins whatever part's motion lands it, rescanned or not (101085 at capture seed 1: a stretch of
    # its blade, which slides along itself, found moving twice as far)
    found = [moving_parts.MovingPart(T, i, i, len(i)) for T, i in zip((T_lid, T_door, T_tip), idx)]
    motions, lab_s, lab_e, notes = [np.eye(4), T_lid, T_door, T_tip], lab.copy(), lab.copy(), []
    _rejoin_pieces([], motions, found, lab_s, lab_e, S, tree_q, Q, Qn, voxel, notes)
    assert len(motions) == 3 and "joined part_1: part_1's motion" in notes[0] and np.all(lab_s[len(lid):] == 2)
    # the piece's end points must land too: end points that only their own motion carries home keep it apart
    Q2 = np.r_[Q, transform_points(T_tip, lid[tip]) + [0, 0, 0.2]]
    Qn2 = np.r_[Qn, lid_n[tip]]
    lab_e2 = np.r_[lab, np.full(int(tip.sum()), 3)]
    lab_e2[: len(lid)][tip] = 1
    motions, lab_s = [np.eye(4), T_lid, T_door, _rigid([0, 0, 0], [0, 0, 0.2]) @ T_tip], lab.copy()
    found = [moving_parts.MovingPart(T, i, i, len(i)) for T, i in zip(motions[1:], idx)]
    _rejoin_pieces([], motions, found, lab_s, lab_e2, S, cKDTree(Q2), Q2, Qn2, voxel, [])
    assert len(motions) == 4


def test_a_closed_lid_is_hidden_not_moved_and_still_found():
    # a lid 10 cm above the floor at the start lies on it at the end, seen by one camera from above: the
    # open lid's place is empty at the end (moved), the closed lid lies where no start camera could look
    # (hidden, not moved); with the hidden points standing in for the end side, the lid's motion is found
    K = np.array([[50.0, 0, 32], [0, 50.0, 32], [0, 0, 1]])
    T = np.eye(4)
    T[2, 3] = 1.0  # two views from above (a point needs two free views to count as moved)
    images = {z: gs.StateImages(depth_m=np.full((2, 64, 64), 0.98 - z, np.float32),
                                mask=np.ones((2, 64, 64), bool), rgb=np.zeros((2, 64, 64, 3), np.uint8), K_cv=K,
                                T_world_cam_gl=np.stack([T, T]))
              for z in (0.1, 0.0)}
    rng = np.random.default_rng(4)
    lid, lid_n = _box_surface([-0.2, -0.2, 0.0], [0.2, 0.2, 0.02], 0.008, rng)
    top = lid_n[:, 2] > 0.5  # what the camera sees
    ps, ns = lid[top] + [0, 0, 0.1], lid_n[top]
    qe, ne = lid[top], lid_n[top]
    moved_s, hidden_s = moving_parts.change_masks(ps, qe, images[0.0], np.eye(4), 0.016, 0.024)
    moved_e, hidden_e = moving_parts.change_masks(qe, ps, images[0.1], np.eye(4), 0.016, 0.024)
    assert moved_s.all() and not hidden_s.any()
    assert not moved_e.any() and hidden_e.all()
    parts = moving_parts.split_moving(ps, ns, moved_s, qe, ne, moved_e | hidden_e, voxel=0.008, min_points=50)
    assert len(parts) == 1
    assert np.allclose(parts[0].T[:3, 3], [0, 0, -0.1], atol=0.002)


def _looking_down(tilt_deg: float, azimuth_deg: float, dist: float = 1.0) -> np.ndarray:
    """(4, 4) OpenGL camera pose dist from the origin, tilt_deg from straight above, looking at it."""
    a, b = np.deg2rad(tilt_deg), np.deg2rad(azimuth_deg)
    C = dist * np.array([np.sin(a) * np.cos(b), np.sin(a) * np.sin(b), np.cos(a)])
    z = C / np.linalg.norm(C)
    x = np.cross([-np.sin(b), np.cos(b), 0.0], z)
    T = np.eye(4)
    T[:3, :3] = np.c_[x / np.linalg.norm(x), np.cross(z, x / np.linalg.norm(x)), z]
    T[:3, 3] = C
    return T


def _plane_depth(h: float, cams: np.ndarray, K: np.ndarray, size: int) -> np.ndarray:
    """(V, size, size) depth of the horizontal plane z = h seen from cams (V, 4, 4) (OpenGL)."""
    u, r = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5)
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], -(r - K[1, 2]) / K[1, 1], -np.ones_like(u)], -1)
    return np.stack([(h - T[2, 3]) / (d_cam @ T[:3, :3].T)[..., 2] for T in cams]).astype(np.float32)


def _lid_from_above():
    """Intrinsics (3, 3), four cameras (4, 4, 4) (one above, three 50 deg slantwise) and a flat 0.2 x 0.2 lid's
    top (n, 3) at height 0.12."""
    K = np.array([[50.0, 0, 32], [0, 50.0, 32], [0, 0, 1]])
    cams = np.stack([_looking_down(0, 0)] + [_looking_down(50, az) for az in (0, 120, 240)])
    g = np.arange(-0.1, 0.1 + 1e-9, 0.004)
    X, Y = np.meshgrid(g, g)
    return K, cams, np.c_[X.ravel(), Y.ravel(), np.full(X.size, 0.12)]


def test_a_lid_risen_less_than_the_margin_pairs_its_start_points_with_the_moved_end_ones():
    # a lid risen 2.4 voxels (100015 at capture seed 2): seen slantwise, its end points lie in the start's
    # free space (moved); its start points lie behind the end's surface, within the change test's margin
    # from above (neither moved nor hidden): the start points with no end point near stand in for them
    from iaao_twin.reconstruct import StateData, _change

    voxel, rise = 0.008, 0.019
    K, cams, lid = _lid_from_above()
    data = {}
    for name, z in (("start", 0.0), ("end", rise)):
        n = len(lid)
        G = gs.Gaussians(lid + [0, 0, z], np.full((n, 3), 0.5), np.tile([0.0, 0, 1], (n, 1)), np.full((n, 3), 0.004),
                         np.ones(n), np.tile([1.0, 0, 0, 0], (n, 1)), np.ones(n, np.int32))
        images = gs.StateImages(depth_m=_plane_depth(0.12 + z, cams, K, 64), mask=np.ones((4, 64, 64), bool),
                                rgb=np.zeros((4, 64, 64, 3), np.uint8), K_cv=K, T_world_cam_gl=cams)
        data[name] = StateData(None, images, G, None)
    Q, Qn, moved_s, moved_e, pools = _change(data, np.eye(4), voxel)
    assert moved_e.mean() > 0.5 and not moved_s.any()
    (pool_s, pool_e, hidden), = pools
    assert pool_s.all() and not hidden
    S = data["start"].g
    parts = moving_parts.split_moving(S.points, S.normals, pool_s, Q, Qn, pool_e, voxel, min_points=50)
    assert len(parts) == 1  # a flat lid slides freely in its plane: its rise is what the data pin down
    assert abs(parts[0].T[2, 3] - rise) < 0.002 and part_motion.rotation_angle_deg(parts[0].T) < 1.0


@pytest.mark.parametrize("rise, joint", [(0.019, True), (0.011, False)])  # 2.4 and 1.4 voxels
def test_a_part_moved_under_two_voxels_gets_no_joint_and_goes_to_its_parent(rise, joint):
    # the cabinet at 32 x 256 px, its door turned 1 deg and its drawer slid 2 mm, came out as one part
    # slid 1.4 voxels (a "drawer" 11 deg off); 100015's lid risen 2.4 voxels is a real, found joint
    from iaao_twin.reconstruct import ReconstructConfig, _fit_joints

    voxel = 0.008
    K, cams, lid = _lid_from_above()
    base = lid + [0.3, 0, -0.12]
    P, Pn = np.r_[base, lid], np.tile([0.0, 0, 1], (2 * len(lid), 1))
    lab = np.r_[np.zeros(len(lid), int), np.ones(len(lid), int)]
    T = np.eye(4)
    T[2, 3] = rise
    Q = np.r_[base, lid + [0, 0, rise]]
    images = gs.StateImages(depth_m=_plane_depth(0.12 + rise, cams, K, 64), mask=np.ones((4, 64, 64), bool),
                            rgb=np.zeros((4, 64, 64, 3), np.uint8), K_cv=K, T_world_cam_gl=cams)
    notes: list[str] = []
    joints, names, dropped, still = _fit_joints(P, Pn, lab.copy(), Pn, cKDTree(Q), lab.copy(), [np.eye(4), T], [-1, 0],
                                                voxel, (images, np.eye(4), 3 * voxel), ReconstructConfig(), notes)
    assert dropped == []
    if joint:
        assert [j.type for j in joints] == ["prismatic"] and still == []
        assert abs(joints[0].value_end - rise) < 1e-6
    else:
        assert joints == [] and still == [1] and "too little to tell its joint" in notes[0]


def _plate_state(theta_deg: float, step: float, cams: np.ndarray, K: np.ndarray, size: int):
    """A 0.6 x 0.6 plate facing +x, tilted theta about the world y axis through its centre, in front of a
    wall at x = -0.1: the plate's front face points (n, 3), normals (n, 3), and ray-cast depth images
    (V, size, size) seen from the cameras cams (V, 4, 4) (OpenGL convention)."""
    R = Rotation.from_rotvec([0, np.deg2rad(theta_deg), 0]).as_matrix()
    g = np.arange(-0.3, 0.3 + 1e-9, step)
    Y, Z = np.meshgrid(g, g)
    local = np.stack([np.full(Y.size, 0.02), Y.ravel(), Z.ravel()], 1)
    n_world = R @ [1.0, 0, 0]
    u, r = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5)
    depth = []
    for T in cams:
        d_cam = np.stack([(u - K[0, 2]) / K[0, 0], -(r - K[1, 2]) / K[1, 1], -np.ones_like(u)], -1)
        d = d_cam @ T[:3, :3].T  # world ray per pixel, travelling 1 along the camera's -z per unit depth
        C = T[:3, 3]
        t_wall = (-0.1 - C[0]) / d[..., 0]
        t_plate = (n_world @ (R @ [0.02, 0, 0]) - n_world @ C) / (d @ n_world)
        hit = C + t_plate[..., None] * d
        loc = hit @ R  # into the plate's own frame
        on = (np.abs(loc[..., 1]) <= 0.3) & (np.abs(loc[..., 2]) <= 0.3) & (t_plate > 0)
        depth.append(np.where(on, np.minimum(t_plate, t_wall), t_wall).astype(np.float32))
    return local @ R.T, np.tile(n_world, (len(local), 1)), np.stack(depth)


def test_a_rocker_tilting_within_its_own_footprint_is_found_among_hidden_points():
    # a rocker plate tilting 8 deg about its middle: in each state the end that stands out has moved (its
    # place is empty in the other state), the other end is hidden behind the other state's surface; the
    # moved points alone are explained as well by sliding the top end onto the bottom one (100952 came
    # out 80.9 deg off that way), the hidden points of both states pin down the true tilt
    from iaao_twin.reconstruct import ReconstructConfig, StateData, _change, _explain_states

    K = np.array([[150.0, 0, 64], [0, 150.0, 64], [0, 0, 1]])
    cams = []
    for dy in (-0.2, 0.2):  # two views in front of the plate, looking down -x (camera -z)
        T = np.eye(4)
        T[:3, :3] = np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]], float)
        T[:3, 3] = [2.0, dy, 0.0]
        cams.append(T)
    cams = np.stack(cams)
    data = {}
    for name, theta in (("start", 6.0), ("end", -2.0)):
        P, N, depth = _plate_state(theta, 0.005, cams, K, 128)
        n = len(P)
        g = gs.Gaussians(P, np.full((n, 3), 0.5), N, np.full((n, 3), 0.004), np.ones(n),
                         np.tile([1.0, 0, 0, 0], (n, 1)), np.ones(n, np.int32))
        images = gs.StateImages(depth_m=depth, mask=None, rgb=np.zeros(depth.shape + (3,), np.uint8), K_cv=K,
                                T_world_cam_gl=cams)
        data[name] = StateData(None, images, g, None)
    voxel = 0.008
    Q, Qn, moved_s, moved_e, pools = _change(data, np.eye(4), voxel)
    top = data["start"].g.points[:, 2] > 0.22
    assert moved_s[top].mean() > 0.9 and not moved_s[~top & (data["start"].g.points[:, 2] < 0)].any()
    assert pools[-1][2]  # hidden points on both sides: the hidden pool is offered
    al = global_align.AlignResult(np.eye(4), 1.0, 1.0, 0.0, 1)
    cfg = ReconstructConfig(features=False)
    ex, _ = _explain_states(data, al, voxel, 50, cfg)
    T_true = joint_transform("revolute", [0, 0, 0], [0, 1, 0], np.deg2rad(-8.0))
    assert len(ex.parts) == 1 and ex.hidden
    P = data["start"].g.points
    err = np.linalg.norm(transform_points(ex.parts[0].T, P) - transform_points(T_true, P), axis=1)
    assert err.max() < 0.004


def _matched_fraction(P, N, T, Q, Qn, tau):
    X, Xn = transform_points(T, P), N @ T[:3, :3].T
    return float(np.mean(part_motion.matched(X, Xn, cKDTree(Q), Qn, tau, min_cos=0.5)))


def test_a_screw_is_split_into_a_slide_and_a_turn_only_when_the_slide_is_seen():
    # a seat (a box with a flat top) turning 80 deg about z and lifting 5 cm: the turn alone puts its top
    # 5 cm off and loses most matches, so the slide is real; a door plate turning 60 deg whose fit slid
    # 2 cm along its hinge (seen only on its thin top and bottom edges) keeps its matches: one hinge
    rng = np.random.default_rng(11)
    voxel = 0.008
    T_lift = np.eye(4)
    T_lift[2, 3] = 0.05
    for lo, hi, T_motion, screw in (
            ([-0.25, -0.25, 0.4], [0.25, 0.25, 0.5], T_lift @ _rigid([0, 0, np.deg2rad(80)], [0, 0, 0]), True),
            ([0.0, -0.01, 0.0], [0.5, 0.01, 1.2], _rigid([0, 0, 0], [0, 0, 0.02])
             @ joint_transform("revolute", [0, 0, 0], [0, 0, 1], np.deg2rad(60)), False)):
        P, N = _box_surface(lo, hi, 0.006, rng)
        if not screw:  # the end state: the door where it truly is (the fit's slide is its error)
            Q = transform_points(joint_transform("revolute", [0, 0, 0], [0, 0, 1], np.deg2rad(60)), P)
        else:
            Q = transform_points(T_motion, P)
        Qn = N @ T_motion[:3, :3].T
        model = joint_fit.fit_joint(T_motion, P)
        assert model.type == "revolute"
        full = _matched_fraction(P, N, T_motion, Q, Qn, 2 * voxel)
        turn = _matched_fraction(P, N, model.transform(), Q, Qn, 2 * voxel)
        assert joint_fit.slide_observed(full, turn, model.residual_revolute, voxel) == screw
        if screw:
            slide, turn_model = joint_fit.split_screw(T_motion, P)
            assert slide.type == "prismatic" and slide.value == pytest.approx(0.05, abs=1e-9)
            assert turn_model.type == "revolute" and np.degrees(turn_model.value) == pytest.approx(80, abs=1e-6)
            np.testing.assert_allclose(slide.transform() @ turn_model.transform(), T_motion, atol=1e-9)
            np.testing.assert_allclose(turn_model.transform() @ slide.transform(), T_motion, atol=1e-9)


def test_discovery_stops_after_two_rounds_that_find_nothing_big_enough(monkeypatch):
    # a drawer, a small block whose end state is seen sparsely (a quarter of its start points) and a box
    # seen at the end only: the block's slide explains its start points but too few end points to be a
    # part, round after round, and the end-only box keeps enough moved end points for more rounds
    rng = np.random.default_rng(3)
    drw, drw_n = _box_surface([0.0, -0.3, 0.0], [0.4, 0.3, 0.3], 0.008, rng)
    blk, blk_n = _box_surface([0.0, 0.6, 0.0], [0.15, 0.66, 0.03], 0.006, rng)
    T_drw = joint_transform("prismatic", [0, 0, 0], [1, 0, 0], 0.2)
    T_blk = joint_transform("prismatic", [0, 0, 0], [0, 1, 0], 0.1)
    sparse = rng.random(len(blk)) < 0.25
    ps, ns = np.r_[drw, blk], np.r_[drw_n, blk_n]
    inside, inside_n = _box_surface([0.0, -1.0, 0.0], [0.1, -0.9, 0.1], 0.006, rng)  # seen at the end only
    qe = np.r_[transform_points(T_drw, drw), transform_points(T_blk, blk[sparse]), inside]
    ne = np.r_[drw_n, blk_n[sparse], inside_n]
    min_points = int(0.8 * len(blk))
    assert sparse.sum() < min_points
    calls = []
    swept = moving_parts._swept

    def counting_swept(*args, **kwargs):
        calls.append(1)
        return swept(*args, **kwargs)

    monkeypatch.setattr(moving_parts, "_swept", counting_swept)
    parts = moving_parts.split_moving(ps, ns, np.ones(len(ps), bool), qe, ne, np.ones(len(qe), bool),
                                      voxel=0.008, min_points=min_points)
    assert len(parts) == 1
    assert np.linalg.norm(parts[0].T[:3, 3] - T_drw[:3, 3]) < 0.005
    # one round finds the drawer, two find the block too small; without the stop it ran all 16 rounds
    assert len(calls) == 3


def test_an_end_state_not_standing_as_the_start_does_is_aligned_without_gravity():
    # 103100 at capture seed 2: its body turned through the ground in the end state, and the alignment on
    # the ground put 0.008 of the end points on the start's surface; without gravity the states align
    from types import SimpleNamespace

    from iaao_twin.reconstruct import ReconstructConfig, _align

    rng = np.random.default_rng(21)
    # a pole with a flag and a sign: lying on its side, no turn about z puts a tenth of it on its old place
    boxes = [([0, 0, 0], [0.06, 0.06, 1.0]), ([0, 0, 1.0], [0.2, 0.1, 1.1]), ([0.06, 0, 0.3], [0.16, 0.03, 0.4])]
    parts = [_box_surface(lo, hi, 0.01, rng) for lo, hi in boxes]
    P, N = np.concatenate([p for p, _ in parts]), np.concatenate([n for _, n in parts])
    start = SimpleNamespace(points=P, normals=N)
    cfg = ReconstructConfig(capture="c", out="o")
    # the end lies on its side (a turn of 90 degrees about x)
    T = _rigid([np.pi / 2, 0, 0], [0.1, 0.4, 0.05])
    side = SimpleNamespace(points=transform_points(T, P), normals=N @ T[:3, :3].T)
    notes = []
    al, used = _align(start, side, 0.01, cfg, notes)
    assert not used.gravity and cfg.gravity and "without gravity" in notes[0]
    err = al.T_start_from_end @ T
    assert part_motion.rotation_angle_deg(err) < 1.0 and np.linalg.norm(err[:3, 3]) < 0.02
    # standing as at the start, turned about z: gravity stays
    T = _rigid([0, 0, 0.7], [0.1, 0.4, 0.0])
    turned = SimpleNamespace(points=transform_points(T, P), normals=N @ T[:3, :3].T)
    notes = []
    al, used = _align(start, turned, 0.01, cfg, notes)
    assert used.gravity and not notes and part_motion.rotation_angle_deg(al.T_start_from_end @ T) < 1.0
