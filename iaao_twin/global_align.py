"""Stage 5: global alignment of the end state onto the start state, locked on the base.

The whole object may have moved between the states (`capture --misalign`), and a moving part may be as
large as the body (a laptop lid), so "the transform that aligns most points" can pick the wrong rigid
group. The base is chosen on a principle instead: with gravity (world z up, the object standing on the
ground) the base is the rigid group that carries the support, i.e. the lowest slab of the object. Motion
hypotheses come from a yaw grid (support-slab centroids give the translation) and from FPFH + RANSAC (with
gravity without their tilt); each is refined with point-to-plane ICP (turning about z only, the slab height
kept while slab meets slab) and scored first by how well it lands the end's support slab on the start's:
the hypotheses within `support_gate` of the best one then compete on the fraction of all points they
explain (all of them do when the two states' ground heights disagree: the lowest slab is then not the
base's in both). Without the gravity prior the score is the fraction of points explained (the largest
rigid group is the base).
Both states stand on the same ground: a fit that lifts the object off it (vertical walls leave the
height free, and a lid pulls it up) is refitted at the ground's height. A symmetric body explains
several turns about as well, and a body symmetric by a turn (a five-legged chair base) carries its moving
part along with that turn; those turns are returned as alternatives, for the moving parts to decide, and
so is the least motion turned like each (a part as long as the body and down on its floor, slid along
it, can land more of the support than the body: 12085's wire racks).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from . import neighbours
from .joints import rotation_angle_deg, transform_points


@dataclass
class AlignResult:
    """T_start_from_end (4, 4): end-state world -> start-state world. Fractions are of points within
    2 voxels after alignment; support_fraction is that of the support slab (nan without gravity).
    alternatives: (4, 4) T_start_from_end of other, clearly different rotations that explain almost as
    many points (within `ambiguity` of the best, at most `max_alternatives`, fitted like the chosen one),
    and the least turn that lands at least `least_turn_support` of the best support when it explains at
    least `least_turn_share` of the best's points: a symmetric body leaves them open, and only the moving parts they imply can tell them apart
    (reconstruct tries them)."""

    T_start_from_end: np.ndarray
    inlier_fraction: float
    support_fraction: float
    rmse: float
    n_hypotheses: int
    alternatives: list[np.ndarray] = field(default_factory=list)


def to_o3d(points: np.ndarray, normals: np.ndarray | None = None):
    """open3d PointCloud from (n, 3) points and optional (n, 3) normals."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    return pc


def correspondences(p, n_src, tree, dst_pts, dst_nrm, max_dist: float, min_cos: float, k: int):
    """Matches of the moved (n, 3) points p (normals n_src) for point-to-plane ICP: each takes the
    nearest of its k nearest dst neighbours within max_dist whose normal agrees (cos > min_cos).
    Returns (sel (s,) indices into p, matched dst points (s, 3), their normals (s, 3), signed plane
    residuals (s,), Tukey weights (s,)), or None with fewer than 6 matches."""
    d, j = neighbours.query(tree, p, k=k, distance_upper_bound=max_dist)
    d, j = d.reshape(len(p), k), j.reshape(len(p), k)
    ok = np.isfinite(d)
    jj = np.where(ok, j, 0)
    cos = np.einsum("nkc,nc->nk", dst_nrm[jj], n_src)
    ok &= cos > min_cos
    first = np.argmax(ok, axis=1)
    has = ok[np.arange(len(p)), first]
    if has.sum() < 6:
        return None
    sel = np.flatnonzero(has)
    q, nq = dst_pts[jj[sel, first[sel]]], dst_nrm[jj[sel, first[sel]]]
    r = np.einsum("nc,nc->n", p[sel] - q, nq)
    w = np.clip(1 - (r / max_dist) ** 2, 0, None) ** 2  # Tukey biweight
    return sel, q, nq, r, w


def icp(src_pts, src_nrm, dst_pts, dst_nrm, init: np.ndarray, max_dist: float, iters: int = 30,
        min_cos: float = 0.3, tree: cKDTree | None = None, k: int = 4, yaw_only: bool = False,
        fix_z: bool = False) -> np.ndarray:
    """Point-to-plane ICP of (n, 3) src onto (m, 3) dst from `init`; returns (4, 4) src -> dst.

    Correspondences must agree in normal direction (cos > min_cos): the front face of a thin door must
    not match its back face, which open3d's ICP cannot rule out. Each point takes the nearest of its k
    nearest neighbours within max_dist with a compatible normal; residuals are weighted with a Tukey
    kernel of width max_dist. Normals: (n, 3) / (m, 3) unit, facing the cameras. yaw_only: the update
    turns about world z only (an object moved on the ground; thin slabs of vertical walls leave tilts free);
    fix_z also keeps the height (support slab onto support slab: both stand on the same ground).
    """
    T = np.asarray(init, dtype=float).copy()
    tree = tree if tree is not None else cKDTree(dst_pts)
    src_pts, src_nrm = np.asarray(src_pts, float), np.asarray(src_nrm, float)
    k = min(k, len(dst_pts))
    for _ in range(iters):
        p = src_pts @ T[:3, :3].T + T[:3, 3]
        m = correspondences(p, src_nrm @ T[:3, :3].T, tree, dst_pts, dst_nrm, max_dist, min_cos, k)
        if m is None:
            break
        sel, q, nq, r, w = m
        A = np.concatenate([np.cross(p[sel], nq), nq], axis=1)
        cols = ([2, 3, 4] if fix_z else [2, 3, 4, 5]) if yaw_only else list(range(6))
        A = A[:, cols]
        H = (A * w[:, None]).T @ A + 1e-9 * np.eye(len(cols))
        x = np.zeros(6)
        x[cols] = np.linalg.solve(H, -(A * w[:, None]).T @ r)
        dT = np.eye(4)
        dT[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix()
        dT[:3, 3] = x[3:]
        T = dT @ T
        if np.linalg.norm(x) < 1e-6:
            break
    return T


def icp_params(src_pts, src_nrm, dst_pts, dst_nrm, motion, x0: np.ndarray, max_dist: float, iters: int = 30,
               min_cos: float = 0.3, tree: cKDTree | None = None, k: int = 4, step: float = 1e-6) -> np.ndarray:
    """Point-to-plane ICP over a family of motions: `motion(x)` maps a parameter vector (d,) to a (4, 4)
    src -> dst transform (a turn about a vertical axis, a horizontal slide). Gauss-Newton from x0 with a
    forward-difference Jacobian; correspondences and weights as in `icp`. Returns the parameters (d,)."""
    x = np.asarray(x0, dtype=float).copy()
    tree = tree if tree is not None else cKDTree(dst_pts)
    src_pts, src_nrm = np.asarray(src_pts, float), np.asarray(src_nrm, float)
    k = min(k, len(dst_pts))
    for _ in range(iters):
        T = motion(x)
        p = src_pts @ T[:3, :3].T + T[:3, 3]
        m = correspondences(p, src_nrm @ T[:3, :3].T, tree, dst_pts, dst_nrm, max_dist, min_cos, k)
        if m is None:
            break
        sel, q, nq, r, w = m
        A = np.empty((len(sel), len(x)))
        for i in range(len(x)):
            e = np.zeros_like(x)
            e[i] = step
            Ti = motion(x + e)
            A[:, i] = np.einsum("nc,nc->n", (src_pts[sel] @ Ti[:3, :3].T + Ti[:3, 3] - p[sel]) / step, nq)
        H = (A * w[:, None]).T @ A + 1e-9 * np.eye(len(x))
        dx = np.linalg.solve(H, -(A * w[:, None]).T @ r)
        x += dx
        if np.linalg.norm(dx) < 1e-6:
            break
    return x


def fpfh_features(points: np.ndarray, normals: np.ndarray, voxel: float) -> np.ndarray:
    """(n, 33) FPFH descriptors of (n, 3) points with normals, radius 5 voxels."""
    import open3d as o3d

    f = o3d.pipelines.registration.compute_fpfh_feature(
        to_o3d(points, normals), o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
    return np.asarray(f.data).T


def fpfh_ransac(src_pts, src_nrm, dst_pts, dst_nrm, voxel: float, seed: int = 0,
                src_feat=None, dst_feat=None) -> np.ndarray:
    """Coarse (4, 4) src -> dst from FPFH matches and RANSAC (open3d), deterministic for a seed."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)
    fs, fd = reg.Feature(), reg.Feature()
    fs.data = (fpfh_features(src_pts, src_nrm, voxel) if src_feat is None else src_feat).T
    fd.data = (fpfh_features(dst_pts, dst_nrm, voxel) if dst_feat is None else dst_feat).T
    d = 2.0 * voxel
    r = reg.registration_ransac_based_on_feature_matching(
        to_o3d(src_pts, src_nrm), to_o3d(dst_pts, dst_nrm), fs, fd, True, d,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(d)],
        reg.RANSACConvergenceCriteria(20000, 0.999))
    return np.asarray(r.transformation)


def rot_z(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def support_mask(points: np.ndarray, rel: float = 0.025) -> np.ndarray:
    """(n,) bool: the lowest slab of the object (z below min + rel * height), where it meets the ground."""
    z = points[:, 2]
    lo, hi = np.percentile(z, [0.5, 99.5])
    return z < lo + rel * max(hi - lo, 1e-9)


def ground_height(points: np.ndarray) -> float:
    """Height of the ground under (n, 3) points standing on it: a low percentile of z (measured within
    1.3 voxels between the states of every shared asset and built-in scene but the stapler)."""
    return float(np.percentile(points[:, 2], 0.5))


def inlier_fraction(src: np.ndarray, T: np.ndarray, tree: cKDTree, tau: float) -> float:
    """Fraction of (n, 3) src points that land within tau of the tree's points after T."""
    if len(src) == 0:
        return 0.0
    d, _ = neighbours.query(tree, src @ T[:3, :3].T + T[:3, 3], distance_upper_bound=tau)
    return float(np.mean(np.isfinite(d)))


def yaw_hypotheses(sup_s: np.ndarray, sup_e: np.ndarray, step_deg: float = 15.0) -> list[np.ndarray]:
    """End -> start guesses: rotations about z on a grid, translated so the support slabs' centroids meet."""
    cs, ce = sup_s.mean(0), sup_e.mean(0)
    out = []
    for deg in np.arange(0.0, 360.0, step_deg):
        T = rot_z(np.deg2rad(deg))
        T[:3, 3] = cs - T[:3, :3] @ ce
        out.append(T)
    return out


def untilted(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(4, 4) T with its rotation replaced by the nearest turn about world z (Frobenius), translated so
    that the centroid of the (n, 3) points lands where T put it: an object standing on the ground in both
    states has turned about z only."""
    R = T[:3, :3]
    U = rot_z(float(np.arctan2(R[1, 0] - R[0, 1], R[0, 0] + R[1, 1])))
    c = points.mean(0)
    U[:3, 3] = R @ c + T[:3, 3] - U[:3, :3] @ c
    return U


def align_states(pts_s: np.ndarray, nrm_s: np.ndarray, pts_e: np.ndarray, nrm_e: np.ndarray,
                 voxel: float, gravity: bool = True, seed: int = 0, max_points: int = 3000,
                 max_tilt_deg: float = 10.0, tie: float = 0.01,
                 support_gate: float = 0.1, ground_tol: float = 1.75, ground_gate: float = 0.1,
                 ambiguity: float = 0.05, distinct_deg: float = 10.0, max_alternatives: int = 3,
                 least_turn_share: float = 0.5, least_turn_support: float = 0.5,
                 distinct_shift: float = 0.05) -> AlignResult:
    """Find T_start_from_end locked on the base (see the module docstring).

    pts_s, nrm_s : (n, 3) start-state points and normals; pts_e, nrm_e : (m, 3) end-state ones.
    voxel : the fusion voxel size (metres); tolerances are multiples of it.
    ground_tol : voxels a fit may lift the object off the ground (the ground estimate is within 1.3);
    ground_gate : ground heights differing by more than this fraction of the height are not trusted.
    ambiguity, distinct_deg, max_alternatives : which other turns are returned as alternatives;
    least_turn_share, least_turn_support : the least turn that lands at least least_turn_support of the best
    support is one too when it explains least_turn_share of the best's points, and so is the least motion
    (the least travel of the points) among those turned within distinct_deg of each of them when it carries
    the points more than distinct_shift of the object's size apart from every other.
    """
    rng = np.random.default_rng(seed)

    def sub(p, n):
        idx = rng.choice(len(p), size=min(max_points, len(p)), replace=False)
        return p[idx], n[idx]

    cs, cns = sub(pts_s, nrm_s)
    ce, cne = sub(pts_e, nrm_e)
    size = float(np.linalg.norm(np.ptp(pts_s, axis=0)))
    coarse = max(voxel * 2.0, size / 100)
    tau = 2.0 * voxel
    tree_s_coarse = cKDTree(cs)
    sup_s, sup_e = support_mask(cs), support_mask(ce)
    dz_ground = ground_height(pts_s) - ground_height(pts_e)
    # the lowest points may not be the base's in both states (103100's stapler stands on its arm in one):
    # then the ground heights differ by much more than the estimate's error and tell nothing
    use_ground = gravity and abs(dz_ground) <= ground_gate * np.ptp(pts_s[:, 2])

    def grounded(T0: np.ndarray, T: np.ndarray, refit) -> np.ndarray:
        """T, fitted from T0; if T lifted the object off the ground it stands on (more than ground_tol
        voxels: vertical walls leave the height free, and 100015's pot body slid up with its lid),
        refit(T0 at the ground's height) instead, which keeps that height."""
        if not use_ground or abs(T[2, 3] - dz_ground) <= ground_tol * voxel:
            return T
        U = T0.copy()
        U[2, 3] = dz_ground
        return refit(U)

    hyps = [np.eye(4)]
    if gravity:
        hyps += yaw_hypotheses(cs[sup_s], ce[sup_e])
    n_yaw = len(hyps) - 1
    feat_e, feat_s = fpfh_features(ce, cne, coarse), fpfh_features(cs, cns, coarse)
    for k in range(2):
        T = fpfh_ransac(ce, cne, cs, cns, coarse, seed=seed + k, src_feat=feat_e, dst_feat=feat_s)
        # the ICP below turns about z only: a match's tilt would stay (100015 at capture seed 2: its lid,
        # risen 0.018, matched with the pot tilted 1.4 degrees and explained more points than the upright pot)
        hyps.append(untilted(T, ce) if gravity else T)

    tree = cKDTree(pts_s)
    tree_sup = cKDTree(cs[sup_s])

    def score(T):
        """(support, all): fractions of the end's support slab landing on the start's, and of all end points
        explained (fine tolerance: a coarse one cannot tell a flipped base from the right one)."""
        allf = inlier_fraction(ce, T, tree, tau)
        if not gravity:
            return 0.0, allf
        if T[2, 2] < np.cos(np.deg2rad(max_tilt_deg)):
            return -1.0, -1.0  # z stays up: the object stands on the ground in both states
        return inlier_fraction(ce[sup_e], T, tree_sup, 2 * coarse), allf

    scored = []
    for k, T0 in enumerate(hyps):
        starts = []
        if gravity and k <= n_yaw:
            # support slab onto support slab first: a large moving part cannot pull it away
            T = T0
            for dist in (6 * coarse, 2 * coarse):
                T = icp(ce[sup_e], cne[sup_e], cs[sup_s], cns[sup_s], T, max_dist=dist, iters=15,
                        tree=tree_sup, yaw_only=True, fix_z=True)
            starts.append(T)
        # all points too: a moved part near the ground (a bottom-hinged door lying open) is in the end's
        # support slab and drags the slab fit off the base (the oven turned 180 degrees without this path)
        T = T0
        for dist in (6 * coarse, 2 * coarse):
            T = icp(ce, cne, cs, cns, T, max_dist=dist, iters=15, tree=tree_s_coarse, yaw_only=gravity)
        starts.append(T)
        for T in starts:
            T = grounded(T, icp(ce, cne, cs, cns, T, max_dist=3 * voxel, iters=10, tree=tree_s_coarse,
                                yaw_only=gravity),
                         lambda U: icp(ce, cne, cs, cns, U, max_dist=3 * voxel, iters=10, tree=tree_s_coarse,
                                       yaw_only=True, fix_z=True))
            scored.append((score(T), T))
    # near ties (within `tie` of the points explained: a box-shaped body turned by 180 degrees matches its
    # front to its back, and under depth noise the details that tell them apart are lost; measured on the
    # noisy cabinet: 0.509 vs 0.508) go to the smallest rotation: an object is rarely turned round between
    # two captures, and when it was, a symmetric body cannot tell anyway
    # the support decides which rigid group is the base (a lid larger than the body cannot win), then the
    # points explained decide among the hypotheses that land the support (a near-square body turned by 90
    # degrees lands its support slab about as well as the right alignment)
    # (when the two ground heights disagree, the lowest slabs are not the base's in both states: 103100's
    # stapler lies on its arm in one; no turn lands one slab on the other, and the support tells nothing)
    best_sup = max(sc[0] for sc, _ in scored)
    gate = best_sup - support_gate if use_ground else 0.0
    gated = [(sc[1], T) for sc, T in scored if sc[0] >= gate]
    top = max(a for a, _ in gated)
    near = [T for a, T in gated if a >= top - tie]
    best = min(near, key=rotation_angle_deg)
    alternatives: list[np.ndarray] = []

    def distinct(T):
        return all(rotation_angle_deg(T[:3, :3] @ U[:3, :3].T) > distinct_deg for U in [best] + alternatives)

    def travel(T):  # how far T carries the end's points: the least motion between the captures
        return float(np.mean(np.linalg.norm(transform_points(T, ce) - ce, axis=1)))

    def apart(T):  # T puts the end's points more than distinct_shift of the size away from every other's
        X = transform_points(T, ce)
        return all(np.mean(np.linalg.norm(X - transform_points(U, ce), axis=1)) > distinct_shift * size
                   for U in [best] + alternatives)

    for a, T in sorted(gated, key=lambda x: -x[0]):
        if len(alternatives) < max_alternatives and a >= top - ambiguity and distinct(T):
            alternatives.append(T)
    # the least turn that lands the support is offered even when it explains clearly fewer points: a body
    # with rotational symmetry (179's five-legged chair base, 72 degrees) turned by one period explains its
    # large moving part (the seat) as well, and depth noise can cost the true turn more than `ambiguity`
    # (100015's pot: 0.71 vs 0.78 for 180 degrees); the moving parts under each turn decide
    # (among the turns landing at least half as much support as the best: under depth noise 100129's
    # unturned box landed its support slab on 0.42 against 0.55 for a 90-degree turn, outside support_gate)
    loose = [(sc[1], T) for sc, T in scored if sc[0] >= least_turn_support * best_sup] if use_ground else gated
    a_least, T_least = min(loose, key=lambda x: rotation_angle_deg(x[1]))
    if a_least >= least_turn_share * top and distinct(T_least):
        alternatives.append(T_least)
    # and among the alignments turned like each of these, the least motion (the least travel of the points):
    # a part as long as the body and down on its floor, slid along it, can land more of the support slab
    # than the body, and turn for turn the two differ only by that slide (12085's wire racks, 0.86 units
    # long, slid 0.32: aligning them landed 0.47 of the slab, the body 0.35, under a 5-degree misalignment).
    # Not the least motion over all turns: a cabinet turned 70 degrees and shifted 0.36 was then taken
    # unturned, with 7 extra parts
    for U in [best] + alternatives:
        same_turn = [(a, T) for a, T in loose if rotation_angle_deg(T[:3, :3] @ U[:3, :3].T) <= distinct_deg]
        a_least, T_least = min(same_turn, key=lambda x: travel(x[1]), default=(-1.0, None))
        if a_least >= least_turn_share * top and apart(T_least):
            alternatives.append(T_least)
    # fine: many points, tightening tolerance (the robust kernel leaves moved parts out)
    step = max(1, len(pts_e) // (4 * max_points))

    def fine(T, **kw):
        for k in (3.0, 1.5):
            T = icp(pts_e[::step], nrm_e[::step], pts_s, nrm_s, T, max_dist=k * voxel, iters=30, tree=tree, **kw)
        return T

    T, *alternatives = [grounded(U, fine(U, yaw_only=gravity), lambda V: fine(V, yaw_only=True, fix_z=True))
                        for U in [best] + alternatives]
    d, _ = neighbours.query(tree, pts_e @ T[:3, :3].T + T[:3, 3], distance_upper_bound=tau)
    ok = np.isfinite(d)
    sup_full = support_mask(pts_e)
    supf = float(np.mean(ok[sup_full])) if gravity and sup_full.any() else float("nan")
    return AlignResult(T, float(ok.mean()), supf, float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else np.nan,
                       len(hyps), alternatives)
