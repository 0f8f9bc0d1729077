"""Stage 9 part meshes: TSDF accuracy on boxes, per-part separation, and state fusion."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from iaao_twin.capture_format import load_capture
from iaao_twin.part_mesh import PartMeshConfig, _moved_camera, fuse_part_meshes
from test_masks import render, ring_poses, two_boxes, write_capture

VOXEL = 0.01


def _dist_to(box: trimesh.Trimesh, pts: np.ndarray) -> np.ndarray:
    """(n,) distance of points to the surface of an axis-aligned box mesh (analytic)."""
    lo, hi = box.bounds
    out = np.linalg.norm(np.maximum(np.maximum(lo - pts, pts - hi), 0), axis=1)
    inside = np.min(np.minimum(pts - lo, hi - pts), axis=1)
    return np.where(out > 0, out, np.abs(inside))


def _covered(mesh: trimesh.Trimesh, pts: np.ndarray, tol: float) -> float:
    """Fraction of pts within tol of the mesh surface (dense surface samples, nearest neighbour)."""
    from scipy.spatial import cKDTree

    surf, _ = trimesh.sample.sample_surface(mesh, 40000, seed=0)
    return float(np.mean(cKDTree(surf).query(pts)[0] < tol))


def _box():
    m = trimesh.creation.box((0.4, 0.4, 0.4))
    m.apply_translation((0, 0, 0.2))
    return m


def _face_samples(mesh, normal, n=400, seed=0):
    """Points sampled on the box face whose outward normal is `normal`, kept away from its edges."""
    pts, fi = trimesh.sample.sample_surface(mesh, 4 * n, seed=seed)
    on = mesh.face_normals[fi] @ np.asarray(normal, float) > 0.99
    pts = pts[on]
    c = pts.mean(0)
    inner = np.all(np.abs(pts - c) < 0.17, axis=1)
    return pts[inner][:n]


def test_two_boxes_fuse_into_accurate_separate_parts(tmp_path):
    boxes = two_boxes()
    views = [render(boxes, T) for T in ring_poses(8)]
    cap = load_capture(write_capture(tmp_path, views, views))
    labels = {"start": [v.ids for v in views]}
    meshes = fuse_part_meshes(cap, labels, {}, VOXEL)
    assert sorted(meshes) == [0, 1]
    for k, (box, color) in enumerate(boxes):
        m = meshes[k]
        d = _dist_to(box, m.vertices)
        assert np.mean(d) < VOXEL and np.percentile(d, 95) < 1.5 * VOXEL
        # the visible surface is covered: side faces' samples lie on the mesh
        side = _face_samples(box, (0, -1, 0)) if k == 0 else _face_samples(box, (0, 1, 0))
        assert _covered(m, side, 1.5 * VOXEL) > 0.9
        assert np.allclose(np.median(m.visual.vertex_colors[:, :3], axis=0), color, atol=3)
        assert len(m.split(only_watertight=False)) <= 2


def test_state_fusion_fills_a_face_only_the_end_state_sees(tmp_path):
    box = _box()
    # the end state turned the box by 180 degrees about its vertical axis and shifted it
    M = np.eye(4)
    M[:3, :3] = Rotation.from_euler("z", 180, degrees=True).as_matrix()
    M[:3, 3] = (0.05, 0.02, 0.0)
    moved = box.copy()
    moved.apply_transform(M)
    poses = ring_poses(6, start_deg=-50, span_deg=100)  # all cameras on the +x side
    start = [render([(box, (180, 120, 60))], T) for T in poses]
    end = [render([(moved, (180, 120, 60))], T) for T in poses]
    cap = load_capture(write_capture(tmp_path, start, end))
    labels = {"start": [v.ids for v in start], "end": [v.ids for v in end]}
    hidden = _face_samples(box, (-1, 0, 0))  # the -x face: never seen at the start
    only_start = fuse_part_meshes(cap, labels, {}, VOXEL)[0]
    fused = fuse_part_meshes(cap, labels, {0: np.linalg.inv(M)}, VOXEL)[0]
    assert _covered(only_start, hidden, 1.5 * VOXEL) < 0.1
    assert _covered(fused, hidden, 1.5 * VOXEL) > 0.9
    d = _dist_to(box, fused.vertices)
    assert np.mean(d) < VOXEL and np.percentile(d, 95) < 1.5 * VOXEL


def test_similarity_motion_maps_cameras_and_scales_depth():
    T = np.eye(4)
    T[:3, :3] = 2.0 * Rotation.from_euler("x", 30, degrees=True).as_matrix()
    T[:3, 3] = (1, 2, 3)
    cam = np.eye(4)
    cam[:3, 3] = (0.5, 0, 1)
    pose, s = _moved_camera(T, cam)
    assert s == pytest.approx(2.0)
    p_cam = np.array([0.1, -0.2, -1.0])
    expect = T[:3, :3] @ (cam[:3, :3] @ p_cam + cam[:3, 3]) + T[:3, 3]
    np.testing.assert_allclose(pose[:3, :3] @ (s * p_cam) + pose[:3, 3], expect)


def test_bad_arguments(tmp_path):
    views = [render(two_boxes(), T) for T in ring_poses(4)]
    cap = load_capture(write_capture(tmp_path, views, views))
    with pytest.raises(ValueError, match="voxel_size"):
        fuse_part_meshes(cap, {"start": [v.ids for v in views]}, {}, 0.0)
    with pytest.raises(ValueError, match="4 frames"):
        fuse_part_meshes(cap, {"start": [v.ids for v in views[:2]]}, {}, VOXEL)
    # a view set to None is skipped; all None gives no mesh, not an error
    assert fuse_part_meshes(cap, {"start": [None] * 4}, {}, VOXEL, PartMeshConfig()) == {}


def test_meshes_above_max_faces_are_simplified_and_stay_accurate(tmp_path):
    boxes = two_boxes()
    views = [render(boxes, T) for T in ring_poses(8)]
    cap = load_capture(write_capture(tmp_path, views, views))
    labels = {"start": [v.ids for v in views]}
    full = fuse_part_meshes(cap, labels, {}, VOXEL, PartMeshConfig(max_faces=None))
    small = fuse_part_meshes(cap, labels, {}, VOXEL, PartMeshConfig(max_faces=500))
    for k, (box, _) in enumerate(boxes):
        assert len(full[k].faces) > 500 >= len(small[k].faces)
        assert np.mean(_dist_to(box, small[k].vertices)) < VOXEL


def test_base_keeps_its_small_pieces_and_a_moving_part_drops_them(tmp_path):
    """The base is often seen in pieces (panels inside a cabinet); a moving part's small pieces were mostly
    static surface labelled with it, so only the base keeps pieces under keep_fraction of its largest."""
    boxes = two_boxes()
    chips = []
    for centre in ((-0.25, -0.35, 0.02), (0.25, 0.45, 0.02)):  # a 4 cm cube beside each box, apart from it
        c = trimesh.creation.box((0.04, 0.04, 0.04))
        c.apply_translation(centre)
        chips.append((c, (90, 90, 90)))
    views = [render(boxes + chips, T) for T in ring_poses(8)]
    cap = load_capture(write_capture(tmp_path, views, views))
    part_of = np.array([0, 1, 0, 1, -1])  # scene mesh index -> part (-1: background, index -1)
    labels = {"start": [part_of[v.ids] for v in views]}
    meshes = fuse_part_meshes(cap, labels, {}, VOXEL)
    on_chip = [_dist_to(c, meshes[k].vertices) < 1.5 * VOXEL for k, (c, _) in enumerate(chips)]
    assert on_chip[0].sum() > 20  # the base kept its chip
    assert not on_chip[1].any()  # the moving part dropped its
    assert _covered(meshes[1], _face_samples(boxes[1][0], (0, 1, 0)), 1.5 * VOXEL) > 0.9
    strict = fuse_part_meshes(cap, labels, {}, VOXEL, PartMeshConfig(base_keep_fraction=0.1))
    assert not (_dist_to(chips[0][0], strict[0].vertices) < 1.5 * VOXEL).any()


def _two_states(tmp_path, scene, motion):
    """Render scene(None) and scene(motion) from 8 ring views: (capture, start views, end views,
    {"start", "end"}: gaussians.StateImages)."""
    from iaao_twin.gaussians import StateImages

    poses = ring_poses(8)
    start = [render(scene(None), T) for T in poses]
    end = [render(scene(motion), T) for T in poses]
    cap = load_capture(write_capture(tmp_path, start, end))
    images = {name: StateImages(depth_m=np.stack([v.depth_m for v in views]),
                                mask=np.stack([v.ids >= 0 for v in views]), rgb=np.stack([v.rgb for v in views]),
                                K_cv=cap.end.K_cv, T_world_cam_gl=np.stack([v.T_world_cam_gl for v in views]))
              for name, views in (("start", start), ("end", end))}
    return cap, start, end, images


def test_a_moving_part_keeps_the_small_pieces_it_vacated(tmp_path):
    """A moving part's small piece is kept when the start state saw it, the end state saw its place empty
    and not its place moved with the part (a door's window, recessed from its frame); static surface
    labelled with the part (seen where it was in the end state) and a piece only end views carried back
    (a label error at the end) are dropped."""
    M = np.eye(4)
    M[:3, 3] = (0.0, 0.35, 0.0)  # the blue box and its chip slide 35 cm along y in the end state

    def scene(motion):
        boxes = two_boxes(motion)
        rider = trimesh.creation.box((0.05, 0.05, 0.05))  # rides with the blue box, 3 cm off its +x side
        rider.apply_translation((0.43, 0.05, 0.3))
        if motion is not None:
            rider.apply_transform(motion)
        still = trimesh.creation.box((0.05, 0.05, 0.05))  # static, but labelled with the blue box
        still.apply_translation((-0.25, -0.35, 0.025))
        out = boxes + [(rider, (40, 60, 200)), (still, (90, 90, 90))]
        if motion is not None:  # seen at the end only, labelled with the blue box (a label error there)
            ghost = trimesh.creation.box((0.05, 0.05, 0.05))
            ghost.apply_translation((0.25, -0.35, 0.025))
            out.append((ghost, (90, 90, 90)))
        return out

    cap, start, end, images = _two_states(tmp_path, scene, M)
    part_of = np.array([0, 1, 1, 1, 1, -1])  # scene mesh index -> part (-1: background, index -1)
    labels = {"start": [part_of[v.ids] for v in start], "end": [part_of[v.ids] for v in end]}
    T_se = {0: np.eye(4), 1: np.linalg.inv(M)}
    ghost = scene(M)[4][0].copy()
    ghost.apply_transform(T_se[1])  # where the end views of part 1 carry it back
    rider, still = scene(None)[2][0], scene(None)[3][0]
    with_test = fuse_part_meshes(cap, labels, T_se, VOXEL, state_images=images)[1]
    without = fuse_part_meshes(cap, labels, T_se, VOXEL)[1]
    assert (_dist_to(rider, with_test.vertices) < 1.5 * VOXEL).sum() > 20
    assert not (_dist_to(still, with_test.vertices) < 1.5 * VOXEL).any()
    assert not (_dist_to(ghost, with_test.vertices) < 1.5 * VOXEL).any()  # the start never saw it
    assert not (_dist_to(rider, without.vertices) < 1.5 * VOXEL).any()
    assert _covered(with_test, _face_samples(two_boxes()[1][0], (0, -1, 0)), 1.5 * VOXEL) > 0.9


def test_a_vacated_piece_far_from_the_rest_of_its_part_is_dropped(tmp_path):
    """Of the small pieces that ride with the blue box and pass the vacated test, the one 3 cm off its side
    is kept and the two 37 cm away (over isolated_voxels, 30 here, from the part), 8 cm from each other, are
    dropped: a rigid part is one body, and such stray pieces are static surface or noise labelled with it;
    side by side they do not hold each other."""
    M = np.eye(4)
    M[:3, 3] = (0.0, 0.35, 0.0)

    def scene(motion):
        out = two_boxes(motion)
        for centre in ((0.43, 0.05, 0.3), (0.25, -0.55, 0.025), (0.38, -0.55, 0.025)):
            rider = trimesh.creation.box((0.05, 0.05, 0.05))
            rider.apply_translation(centre)
            if motion is not None:
                rider.apply_transform(motion)
            out.append((rider, (40, 60, 200)))
        return out

    cap, start, end, images = _two_states(tmp_path, scene, M)
    part_of = np.array([0, 1, 1, 1, 1, -1])
    labels = {"start": [part_of[v.ids] for v in start], "end": [part_of[v.ids] for v in end]}
    T_se = {0: np.eye(4), 1: np.linalg.inv(M)}
    near, far, far2 = (scene(None)[i][0] for i in (2, 3, 4))
    on = lambda box, m: (_dist_to(box, m.vertices) < 1.5 * VOXEL).sum()  # noqa: E731
    kept = fuse_part_meshes(cap, labels, T_se, VOXEL, PartMeshConfig(isolated_voxels=30), state_images=images)[1]
    assert on(near, kept) > 20
    assert on(far, kept) == 0 and on(far2, kept) == 0
    every = fuse_part_meshes(cap, labels, T_se, VOXEL, PartMeshConfig(isolated_voxels=np.inf), state_images=images)[1]
    assert on(far, every) > 20 and on(far2, every) > 20  # the vacated test alone keeps them
    default = fuse_part_meshes(cap, labels, T_se, VOXEL, state_images=images)[1]  # 50 voxels: 37 is near enough
    assert on(far, default) > 20 and on(far2, default) > 20


def test_a_small_piece_seen_with_its_part_in_both_states_is_kept(tmp_path):
    """A chip riding 3 cm off the blue box's side, which slides 10 cm toward it: the box fills the chip's
    old place at the end, so the vacated test cannot keep it, but both states saw it labelled with the box
    where the box's motion has it (179's seat: the mechanism under it). A static chip labelled with the box
    in both states is not where the box's motion takes it at the end: dropped. Off with own_fraction inf."""
    M = np.eye(4)
    M[:3, 3] = (0.1, 0.0, 0.0)

    def scene(motion):
        rider = trimesh.creation.box((0.05, 0.05, 0.05))
        rider.apply_translation((0.43, 0.05, 0.3))
        if motion is not None:
            rider.apply_transform(motion)
        still = trimesh.creation.box((0.05, 0.05, 0.05))
        still.apply_translation((-0.25, -0.35, 0.025))
        return two_boxes(motion) + [(rider, (40, 60, 200)), (still, (90, 90, 90))]

    cap, start, end, images = _two_states(tmp_path, scene, M)
    part_of = np.array([0, 1, 1, 1, -1])  # the still chip labelled with the box in both states
    labels = {"start": [part_of[v.ids] for v in start], "end": [part_of[v.ids] for v in end]}
    T_se = {0: np.eye(4), 1: np.linalg.inv(M)}
    rider, still = scene(None)[2][0], scene(None)[3][0]
    near = lambda box, m: (_dist_to(box, m.vertices) < 1.5 * VOXEL).sum()  # noqa: E731
    kept = fuse_part_meshes(cap, labels, T_se, VOXEL, state_images=images)[1]
    assert near(rider, kept) > 20
    assert near(still, kept) == 0
    off = fuse_part_meshes(cap, labels, T_se, VOXEL, PartMeshConfig(own_fraction=np.inf), state_images=images)[1]
    assert near(rider, off) == 0  # not vacated: the box's end place covers it


@pytest.mark.parametrize("wrong_state", ["end", "start"])
def test_a_large_piece_the_other_state_saw_as_the_base_is_dropped(tmp_path, wrong_state):
    """A static panel along the blue box's slide, labelled with the box in one state, maps onto itself
    under the slide: a large piece of the box's mesh that the vacated test does not judge. The other
    state's views saw its place as the base's (where the box had it there): dropped. Kept without
    state_images, or with the rule off."""
    M = np.eye(4)
    M[:3, 3] = (0.0, 0.35, 0.0)
    panel = trimesh.creation.box((0.02, 1.2, 0.3))  # static, 24 cm beyond the red box's far side
    panel.apply_translation((-0.55, 0.0, 0.15))

    def scene(motion):
        return two_boxes(motion) + [(panel, (90, 90, 90))]

    cap, start, end, images = _two_states(tmp_path, scene, M)
    good, wrong = np.array([0, 1, 0, -1]), np.array([0, 1, 1, -1])  # scene mesh index -> part
    views = {"start": start, "end": end}
    labels = {name: [(wrong if name == wrong_state else good)[v.ids] for v in vs] for name, vs in views.items()}
    T_se = {0: np.eye(4), 1: np.linalg.inv(M)}
    placed = panel.copy()
    if wrong_state == "end":
        placed.apply_transform(T_se[1])  # where the end views of part 1 carry it back
    near = lambda m: (_dist_to(placed, m.vertices) < 1.5 * VOXEL).sum()  # noqa: E731
    blue = two_boxes()[1][0]
    kept = fuse_part_meshes(cap, labels, T_se, VOXEL, state_images=images)[1]
    assert near(kept) == 0
    assert _covered(kept, _face_samples(blue, (0, -1, 0)), 1.5 * VOXEL) > 0.9
    assert near(fuse_part_meshes(cap, labels, T_se, VOXEL)[1]) > 200
    off = PartMeshConfig(claimed_fraction=np.inf)
    assert near(fuse_part_meshes(cap, labels, T_se, VOXEL, off, state_images=images)[1]) > 200


def test_connected_pieces_are_open3ds_edge_connected_pieces():
    import open3d as o3d

    from iaao_twin.part_mesh import connected_pieces

    # two spheres, a box and a lone triangle; the box shares only a vertex with the lone triangle, which
    # does not join them (pieces share edges), and the spheres touch nothing
    parts = [trimesh.creation.icosphere(2), trimesh.creation.icosphere(1).apply_translation((3, 0, 0)),
             trimesh.creation.box((1, 1, 1)).apply_translation((0, 3, 0))]
    mesh = trimesh.util.concatenate(parts)
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    corner = F[-1, 0]
    V = np.vstack([V, V[corner] + (0, 0, 1), V[corner] + (0, 1, 1)])
    F = np.vstack([F, [corner, len(V) - 2, len(V) - 1]])
    F = F[np.random.default_rng(0).permutation(len(F))]
    piece, n_tri = connected_pieces(F)
    assert sorted(n_tri.tolist()) == sorted([1, 12, 80, 320])
    assert np.array_equal(np.bincount(piece), n_tri)
    m3 = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(F))
    ref, ref_n, _ = m3.cluster_connected_triangles()
    pairs = np.unique(np.stack([np.asarray(ref), piece], 1), axis=0)
    assert len(pairs) == len(np.asarray(ref_n)) == len(n_tri)  # one piece here for each piece there
    empty_piece, empty_n = connected_pieces(np.zeros((0, 3), dtype=np.int64))
    assert len(empty_piece) == 0 and len(empty_n) == 0


def test_simplify_keeps_the_surface_and_its_colours():
    from scipy.spatial import cKDTree

    from iaao_twin.part_mesh import simplify

    sphere = trimesh.creation.icosphere(5)  # 20,480 triangles
    V = np.asarray(sphere.vertices)
    colors = np.where(V[:, :1] > 0, [[255, 0, 0]], [[0, 0, 255]]).astype(np.uint8)  # red east, blue west
    V2, F2, c2 = simplify(V, np.asarray(sphere.faces), colors, 2000)
    assert 1900 <= len(F2) <= 2000 and len(c2) == len(V2) and c2.dtype == np.uint8
    assert np.abs(np.linalg.norm(V2, axis=1) - 1).max() < 0.01  # still on the unit sphere
    far = np.abs(V2[:, 0]) > 0.05
    assert np.all(c2[far, 0] == np.where(V2[far, 0] > 0, 255, 0))
    assert cKDTree(V2).query(V)[0].max() < 0.2  # no region lost (vertices about 0.11 apart)
    V3, F3, c3 = simplify(V, np.asarray(sphere.faces), np.zeros((0, 3), np.uint8), 2000)
    assert len(c3) == 0 and len(F3) <= 2000


def _border_vertices(V, F):
    e = np.sort(np.r_[F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]], axis=1)
    edges, count = np.unique(e, axis=0, return_counts=True)
    return V[np.unique(edges[count == 1])]


def test_simplify_keeps_an_open_sheets_border():
    from scipy.spatial import cKDTree

    from iaao_twin.part_mesh import simplify

    # a wavy open sheet (a drawer wall's last seen rim is such a border): 28,322 triangles -> 1,000
    n = 120
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    z = 0.02 * np.sin(6 * x) * np.cos(5 * y) + np.random.default_rng(0).normal(0, 0.0005, x.shape)
    V = np.c_[x.ravel(), y.ravel(), z.ravel()]
    i = np.arange(n * n).reshape(n, n)
    F = np.r_[np.c_[i[:-1, :-1].ravel(), i[1:, :-1].ravel(), i[:-1, 1:].ravel()],
              np.c_[i[1:, :-1].ravel(), i[1:, 1:].ravel(), i[:-1, 1:].ravel()]]
    V2, F2, _ = simplify(V, F, np.zeros((0, 3), np.uint8), 1000)
    assert len(F2) <= 1000
    B0, B = _border_vertices(V, F), _border_vertices(V2, F2)
    assert len(B) == len(B0) == 4 * (n - 1)  # every border vertex kept, none moved
    assert cKDTree(B0).query(B)[0].max() == 0


def test_the_depth_as_smoothed_fuses_closer_to_the_surface_than_the_raw_noisy_depth(tmp_path):
    # reconstruct fuses the depth as the Gaussians stage smoothed it (images=); the files hold the raw depth
    from iaao_twin.gaussians import backproject_state
    from sim_capture.depth_noise import apply_depth_noise

    K = np.array([[300.0, 0, 64], [0, 300.0, 64], [0, 0, 1]])
    box = _box()
    rng = np.random.default_rng(0)
    views = []
    for T in ring_poses(8):
        v = render([(box, (180, 120, 60))], T, K_cv=K, w=128, h=128)
        u = (np.arange(128) + 0.5 - 64) / 300.0
        pts = np.stack(np.broadcast_arrays(u[None, :] * v.depth_m, u[:, None] * v.depth_m, v.depth_m), -1)
        v.depth_m = apply_depth_noise(v.depth_m, pts, 5.0, rng)  # the capture's sensor model, 18 mm at 1.9 m
        views.append(v)
    cap = load_capture(write_capture(tmp_path, views, views, K_cv=K, w=128, h=128))
    smoothed = {"start": backproject_state(cap.states["start"])[1]}
    labels = {"start": [v.ids for v in views]}
    raw = fuse_part_meshes(cap, labels, {}, VOXEL)[0]
    fused = fuse_part_meshes(cap, labels, {}, VOXEL, images=smoothed, state_images=smoothed)[0]
    d_raw, d = _dist_to(box, raw.vertices), _dist_to(box, fused.vertices)
    assert np.mean(d) < 0.7 * np.mean(d_raw) and np.mean(d) < VOXEL / 2
    assert _covered(fused, _face_samples(box, (0, -1, 0)), 1.5 * VOXEL) > 0.9


def test_simplify_off_the_surface_tries_gentler_collapses():
    import fast_simplification
    from scipy.spatial import cKDTree

    from iaao_twin.part_mesh import _off_area, simplify

    sphere = trimesh.creation.icosphere(5)
    V, F = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    above = np.array([[0, 0, 5], [1, 0, 5], [0, 1, 5.0]])  # a triangle 4 units above the unit sphere
    assert _off_area(above, np.array([[0, 1, 2]]), cKDTree(V), 0.5) == 1.0
    assert _off_area(V, F, cKDTree(V), 0.05) == 0.0
    # the default collapses (7) stay on the sphere and are kept; a tolerance that nothing meets ends at
    # the gentlest (3), whose triangles differ
    by_agg = {agg: fast_simplification.simplify(V, F, target_count=2000, preserve_border=True, agg=agg)[1]
              for agg in (7, 3)}
    assert not np.array_equal(by_agg[7], by_agg[3])
    none = np.zeros((0, 3), np.uint8)
    assert np.array_equal(simplify(V, F, none, 2000, max_off=0.05)[1], by_agg[7])
    assert np.array_equal(simplify(V, F, none, 2000, max_off=1e-12)[1], by_agg[3])
