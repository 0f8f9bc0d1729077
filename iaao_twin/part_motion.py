"""Stage 7 (3D): the rigid motion of one moving part from its points in the two states.

ICP alone only finds motions close to its start, and a door that swings 60-180 degrees about an edge hinge
is not reached from starts rotated about the part's own centre. So the starting poses are the motions that
articulated objects actually make, built from the two clusters' shapes: rotations about each edge of the
start cluster's oriented bounding box (a hinge is on an edge) by the angle that carries its centroid towards
the end cluster's, translations along the box axes (a drawer slides along one), principal-axes alignments
and an FPFH + RANSAC estimate (no shape prior). Each start is refined with point-to-plane ICP against all
moved end points and scored by how many points of both states it explains; near ties go to the smaller
rotation (a drawer's back must not match its front after a 180 degree flip).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from . import neighbours
from .global_align import fpfh_ransac, icp
from .joints import rotation_angle_deg, transform_points


@dataclass
class MotionFit:
    """T (4, 4) start -> end in the start world; score = explained points (start + end); angle_deg."""

    T: np.ndarray
    score: int
    angle_deg: float


def obb_frame(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Principal axes of (n, 3) points: (centre (3,), axes (3, 3) columns, half-extents (3,))."""
    c = points.mean(0)
    _, _, vt = np.linalg.svd(points - c, full_matrices=False)
    axes = vt.T
    loc = (points - c) @ axes
    lo, hi = loc.min(0), loc.max(0)
    centre = c + axes @ ((lo + hi) / 2)
    return centre, axes, (hi - lo) / 2


def rotation_about(axis: np.ndarray, pivot: np.ndarray, angle: float) -> np.ndarray:
    """(4, 4) rotation by `angle` rad about the line through `pivot` along unit `axis`."""
    return rotations_about(axis, pivot, np.array([angle]))[0]


def rotations_about(axis: np.ndarray, pivot: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """(k, 4, 4) rotations by each of `angles` (k,) rad about the line through `pivot` along unit `axis`
    (one batched call: one call per angle cost 135 s of 179's sweeps)."""
    R = Rotation.from_rotvec(np.asarray(angles, float)[:, None] * axis[None]).as_matrix()
    T = np.tile(np.eye(4), (len(R), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = pivot - R @ pivot
    return T


def candidate_inits(S: np.ndarray, E: np.ndarray) -> list[np.ndarray]:
    """Starting motions (4, 4) carrying the (n, 3) start cluster S towards the (m, 3) end cluster E."""
    cS, cE = S.mean(0), E.mean(0)
    centre, axes, half = obb_frame(S)
    out = [np.eye(4)]
    T = np.eye(4)
    T[:3, 3] = cE - cS
    out.append(T)
    for a in axes.T:  # slides along a box axis
        T = np.eye(4)
        T[:3, 3] = a * np.dot(cE - cS, a)
        out.append(T)
    for i in range(3):  # hinges on the box edges parallel to axis i
        a = axes[:, i]
        j, k = [x for x in range(3) if x != i]
        for sj in (-1, 1):
            for sk in (-1, 1):
                pivot = centre + axes[:, j] * sj * half[j] + axes[:, k] * sk * half[k]
                u, w = cS - pivot, cE - pivot
                u, w = u - a * (u @ a), w - a * (w @ a)
                if np.linalg.norm(u) < 1e-9 or np.linalg.norm(w) < 1e-9:
                    continue
                ang = np.arctan2(np.dot(np.cross(u, w), a), np.dot(u, w))
                out.append(rotation_about(a, pivot, ang))
    _, axes_e, _ = obb_frame(E)
    for s1, s2 in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        A = axes_e * np.array([s1, s2, 1.0])
        A[:, 2] = np.cross(A[:, 0], A[:, 1])
        B = axes.copy()
        B[:, 2] = np.cross(B[:, 0], B[:, 1])
        T = np.eye(4)
        T[:3, :3] = A @ B.T
        T[:3, 3] = cE - T[:3, :3] @ cS
        out.append(T)
    return out


def matched_distance(P: np.ndarray, Pn: np.ndarray, tree: cKDTree, Qn: np.ndarray, tau: float, min_cos: float,
                     k: int = 4) -> np.ndarray:
    """(n,) distance from each (n, 3) point to its nearest tree point within tau whose normal agrees
    (cos > min_cos), inf when there is none (of the k nearest)."""
    k = min(k, tree.n)
    d, j = neighbours.query(tree, P, k=k, distance_upper_bound=tau)
    d, j = d.reshape(len(P), k), j.reshape(len(P), k)
    ok = np.isfinite(d)
    cos = np.einsum("nkc,nc->nk", Qn[np.where(ok, j, 0)], Pn)
    return np.where(ok & (cos > min_cos), d, np.inf).min(1)


def matched(P: np.ndarray, Pn: np.ndarray, tree: cKDTree, Qn: np.ndarray, tau: float, min_cos: float,
            k: int = 4) -> np.ndarray:
    """(n,) bool: points with a neighbour in the tree within tau whose normal agrees (cos > min_cos)."""
    return np.isfinite(matched_distance(P, Pn, tree, Qn, tau, min_cos, k))


def match_distances(S: np.ndarray, S_n: np.ndarray, target: np.ndarray, target_n: np.ndarray, T: np.ndarray,
                    tau: float, tree: cKDTree | None = None, min_cos: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Both ways, the matched distances (matched_distance: within tau, normals agreeing, inf = none) of
    (n, 3) S moved by T to (m, 3) target (tree over target, if given), and of target to T S.
    Returns ((n,), (m,))."""
    TS, TSn = transform_points(T, S), S_n @ T[:3, :3].T
    return (matched_distance(TS, TSn, tree or cKDTree(target), target_n, tau, min_cos),
            matched_distance(target, target_n, cKDTree(TS), TSn, tau, min_cos))


def inliers(S: np.ndarray, S_n: np.ndarray, target: np.ndarray, target_n: np.ndarray, T: np.ndarray, tau: float,
            tree: cKDTree | None = None, min_cos: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Indices of (n, 3) S that land within tau of (m, 3) target after T with agreeing normals, and of
    target within tau of T S. Normals decide between the two faces of a plate and reject flipped fits."""
    d_s, d_t = match_distances(S, S_n, target, target_n, T, tau, tree, min_cos)
    return np.flatnonzero(np.isfinite(d_s)), np.flatnonzero(np.isfinite(d_t))


def tukey_weight(d: np.ndarray, tau: float) -> float:
    """Sum of the Tukey weights (1 - (d/tau)^2)^2 of the finite distances in d (inf = unmatched): how
    well a motion fits, from match_distances. A count of inliers cannot tell a tight fit from a loose one:
    under depth noise a motion halfway between two similar drawers' put more points within tau than either
    drawer's own motion (storage: 29,800 vs 23,300 inliers), but its residuals spread over the whole
    tolerance (Tukey sums 8,300 vs 10,700 on the start side)."""
    d = d[np.isfinite(d)]
    return float(np.sum((1 - (d / tau) ** 2) ** 2))


def surface_share(T: np.ndarray, P: np.ndarray, Pn: np.ndarray, tree: cKDTree, Qn: np.ndarray, tau: float) -> float:
    """Tukey-weighted share (1 = all, exactly) of the (n, 3) points P, normals Pn, that the (4, 4) motion T
    lands on the other state's surface (its KD-tree, normals Qn (m, 3)) within tau, normals agreeing."""
    dist = matched_distance(transform_points(T, P), Pn @ T[:3, :3].T, tree, Qn, tau, 0.5)
    return tukey_weight(dist, tau) / len(dist)


def best_motion(S: np.ndarray, S_n: np.ndarray, E: np.ndarray, E_n: np.ndarray, target: np.ndarray,
                target_n: np.ndarray, voxel: float, seed: int = 0, max_points: int = 800,
                tie: float = 0.01) -> MotionFit:
    """Best rigid motion of start cluster S (n, 3) onto the moved end points `target` (k, 3), using the
    end cluster E (m, 3) for starting poses. Normals (same shapes) are needed for point-to-plane ICP."""
    rng = np.random.default_rng(seed)
    si = rng.choice(len(S), min(max_points, len(S)), replace=False)
    ti = rng.choice(len(target), min(4 * max_points, len(target)), replace=False)
    Ss, Sn, Tt, Tn = S[si], S_n[si], target[ti], target_n[ti]
    size = float(np.linalg.norm(np.ptp(S, axis=0)))
    coarse = max(2 * voxel, size / 40)
    inits = candidate_inits(S, E)
    ei = rng.choice(len(E), min(max_points, len(E)), replace=False)
    inits.append(fpfh_ransac(Ss, Sn, E[ei], E_n[ei], max(voxel * 2, size / 50), seed=seed))
    tau = 2 * voxel
    tree_t, tree_full = cKDTree(Tt), cKDTree(target)
    fits = []
    for T0 in inits:
        T = icp(Ss, Sn, Tt, Tn, T0, max_dist=4 * coarse, iters=10, tree=tree_t)
        T = icp(Ss, Sn, Tt, Tn, T, max_dist=coarse, iters=8, tree=tree_t)
        T = icp(Ss, Sn, Tt, Tn, T, max_dist=2 * voxel, iters=6, tree=tree_t)
        a, b = inliers(S, S_n, target, target_n, T, tau, tree_full)
        fits.append(MotionFit(T, int(len(a) + len(b)), rotation_angle_deg(T)))
    top = max(f.score for f in fits)
    near = [f for f in fits if f.score >= (1 - tie) * top]
    return min(near, key=lambda f: f.angle_deg)


def refine_motion(P: np.ndarray, P_n: np.ndarray, Q: np.ndarray, Q_n: np.ndarray, T: np.ndarray,
                  voxel: float, max_coarse_points: int = 10_000) -> np.ndarray:
    """Refine T with ICP of a part's start points P (n, 3) against the whole end cloud Q (m, 3) (start world),
    tightening the tolerance. Returns (4, 4)."""
    tree = cKDTree(Q)
    sub = np.random.default_rng(0).choice(len(P), min(len(P), max_coarse_points), replace=False)
    for k in (3.0, 2.0):  # the coarse levels converge as well on a sample; the last one uses every point
        T = icp(P[sub], P_n[sub], Q, Q_n, T, max_dist=k * voxel, iters=30, tree=tree)
    return icp(P, P_n, Q, Q_n, T, max_dist=voxel, iters=30, tree=tree)


# --- correspondence-based starting motions -------------------------------------------------------------
# A flat door front and a flush drawer front are one coplanar cluster in the start state; ICP of such a
# plate slides freely in its plane and any motion that keeps the plane scores well. Image features lifted
# with depth tie points across the states, and a rigid motion that many of them agree on is a part's
# motion (sequential RANSAC: each consensus set is one rigidly moving group).


def lift_keypoints(images, moved_pix: np.ndarray, T_out_from_world: np.ndarray, max_features: int = 0,
                   contrast: float = 0.015, work_size: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """SIFT keypoints on the moved pixels of every view, lifted to 3D with the depth.

    images : gaussians.StateImages; moved_pix : (V, H, W) bool; T_out_from_world (4, 4) maps the state's
    world into the frame the points are returned in. Images larger than work_size are detected on an
    area-downsampled copy (integer factor): SIFT's pyramid on 64 views at 512 px cost 3.5 s, and the
    lifted points are refined with ICP anyway. Returns (points (k, 3), descriptors (k, 128) float32).
    """
    import cv2

    sift = cv2.SIFT_create(nfeatures=max_features, contrastThreshold=contrast)
    V, H, W = images.depth_m.shape
    K = images.K_cv
    f = max(1, int(np.ceil(max(H, W) / work_size)))
    pts, des_all = [], []
    kernel = np.ones((5, 5), np.uint8)
    for i in range(V):
        if not moved_pix[i].any():
            continue
        m = cv2.dilate(moved_pix[i].astype(np.uint8) * 255, kernel)  # keypoints at a part's border too
        # detect in the moved pixels' box only (plus SIFT's descriptor support): the pyramid of a whole
        # 512 px image cost most of this stage
        rows, cols = np.flatnonzero(m.any(1)), np.flatnonzero(m.any(0))
        r0, r1 = max(rows[0] - 24, 0), min(rows[-1] + 25, H)
        c0, c1 = max(cols[0] - 24, 0), min(cols[-1] + 25, W)
        gray = cv2.cvtColor(np.ascontiguousarray(images.rgb[i, r0:r1, c0:c1]), cv2.COLOR_RGB2GRAY)
        mask = np.ascontiguousarray(m[r0:r1, c0:c1])
        if f > 1:
            size = ((c1 - c0) // f, (r1 - r0) // f)
            gray = cv2.resize(gray[:size[1] * f, :size[0] * f], size, interpolation=cv2.INTER_AREA)
            mask = cv2.resize(mask[:size[1] * f, :size[0] * f], size, interpolation=cv2.INTER_NEAREST)
        kps, des = sift.detectAndCompute(gray, mask)
        if des is None or len(kps) == 0:
            continue
        # a small pixel j covers full pixels f j .. f j + f - 1 (centres at integers): centre f j + (f - 1) / 2
        c = np.array([k.pt for k in kps]) * f + (f - 1) / 2 + [c0, r0]
        c = np.clip(np.round(c).astype(int), 0, [W - 1, H - 1])
        z = images.depth_m[i, c[:, 1], c[:, 0]]
        ok = (z > 0) & moved_pix[i, c[:, 1], c[:, 0]]
        if images.mask is not None:
            ok &= images.mask[i, c[:, 1], c[:, 0]]
        # OpenCV keypoints have pixel centres at integers, K_cv at +0.5
        x = (c[:, 0] + 0.5 - K[0, 2]) / K[0, 0] * z
        y = (c[:, 1] + 0.5 - K[1, 2]) / K[1, 1] * z
        T = T_out_from_world @ images.T_world_cam_gl[i]
        gl = np.stack([x, -y, -z], 1)[ok]
        pts.append(gl @ T[:3, :3].T + T[:3, 3])
        des_all.append(des[ok].astype(np.float32))
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 128), np.float32)
    return np.concatenate(pts), np.concatenate(des_all)


def match_keypoints(Ps: np.ndarray, Ds: np.ndarray, Pe: np.ndarray, De: np.ndarray, min_sep: float,
                    ratio: float = 0.8, k: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (a (j,), b (j,)) of start keypoints a matched to end keypoints b.

    Lowe's ratio test, but against the best descriptor of a DIFFERENT 3D place (>= min_sep away): the same
    surface point seen in several views gives several near-equal descriptors, which is no ambiguity.
    """
    import cv2

    if len(Ps) < 3 or len(Pe) < 3:
        return np.zeros(0, int), np.zeros(0, int)
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(Ds, De, k=min(k, len(Pe)))
    a, b = [], []
    for i, ms in enumerate(knn):
        j1 = ms[0].trainIdx
        for m in ms[1:]:
            if np.linalg.norm(Pe[m.trainIdx] - Pe[j1]) > min_sep:
                if ms[0].distance < ratio * m.distance:
                    a.append(i)
                    b.append(j1)
                break
    return np.array(a, dtype=int), np.array(b, dtype=int)


def kabsch(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(4, 4) least-squares rigid motion taking (n, 3) p onto (n, 3) q."""
    return kabsch_batch(p[None], q[None])[0]


def kabsch_batch(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(b, 4, 4) least-squares rigid motions taking each (b, n, 3) p onto (b, n, 3) q (kabsch, batched)."""
    cp, cq = p.mean(1, keepdims=True), q.mean(1, keepdims=True)
    U, _, Vt = np.linalg.svd(np.swapaxes(p - cp, 1, 2) @ (q - cq))
    V, Ut = np.swapaxes(Vt, 1, 2), np.swapaxes(U, 1, 2)
    D = np.ones((len(p), 3))
    D[:, 2] = np.sign(np.linalg.det(V @ Ut))
    R = (V * D[:, None, :]) @ Ut
    T = np.tile(np.eye(4), (len(p), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = cq[:, 0] - np.einsum("bij,bj->bi", R, cp[:, 0])
    return T


def ransac_motions(p: np.ndarray, q: np.ndarray, thr: float, min_inliers: int = 12, max_motions: int = 8,
                   iters: int = 2000, seed: int = 0) -> list[tuple[np.ndarray, int]]:
    """Sequential RANSAC of rigid motions on correspondences (n, 3) p -> (n, 3) q.

    Returns [(T (4, 4), n_inliers)], strongest first; each consensus set leaves the pool before the next.
    """
    rng = np.random.default_rng(seed)
    rem = np.arange(len(p))
    out = []
    while len(out) < max_motions and len(rem) >= max(3, min_inliers):
        best_n, best_in = 0, None
        s = rem[rng.integers(0, len(rem), size=(iters, 3))]  # (iters, 3) triples of distinct indices
        s = s[(s[:, 0] != s[:, 1]) & (s[:, 0] != s[:, 2]) & (s[:, 1] != s[:, 2])]
        area = np.linalg.norm(np.cross(p[s[:, 1]] - p[s[:, 0]], p[s[:, 2]] - p[s[:, 0]]), axis=1)
        s = s[area >= thr * thr]  # nearly collinear triples leave the rotation about their line free
        step = max(16, min(256, 1_000_000 // len(rem)))  # ~24 MB at a time
        for start in range(0, len(s), step):
            # the usual adaptive stop: enough triples drawn to hit an all-inlier one with 99.9% certainty
            w = best_n / len(rem)
            if start >= 256 and start >= np.log(1e-3) / np.log(max(1 - w ** 3, 1e-12)):
                break
            chunk = s[start:start + step]
            T = kabsch_batch(p[chunk], q[chunk])  # (c, 4, 4)
            moved = p[rem] @ np.swapaxes(T[:, :3, :3], 1, 2) + T[:, None, :3, 3]
            n_in = (np.linalg.norm(moved - q[rem], axis=2) < thr).sum(1)
            c = int(np.argmax(n_in))  # the first best, as a sequential loop would keep it
            if n_in[c] > best_n:
                best_n = int(n_in[c])
                best_in = rem[np.linalg.norm(moved[c] - q[rem], axis=1) < thr]
        if best_in is None or best_n < min_inliers:
            break
        T = kabsch(p[best_in], q[best_in])
        inl = rem[np.linalg.norm(transform_points(T, p[rem]) - q[rem], axis=1) < thr]
        if len(inl) >= 3:
            T = kabsch(p[inl], q[inl])
        out.append((T, int(len(inl))))
        rem = np.setdiff1d(rem, inl)
    return out


def feature_motions(images_s, moved_s_pix: np.ndarray, images_e, moved_e_pix: np.ndarray,
                    T_start_from_end: np.ndarray, voxel: float, seed: int = 0) -> list[tuple[np.ndarray, int]]:
    """Candidate part motions (start -> end, start world) from SIFT correspondences between the moved
    pixels of the two states (see above). Returns [(T, n_inliers)]."""
    Ps, Ds = lift_keypoints(images_s, moved_s_pix, np.eye(4))
    Pe, De = lift_keypoints(images_e, moved_e_pix, T_start_from_end)
    a, b = match_keypoints(Ps, Ds, Pe, De, min_sep=4 * voxel)
    if len(a) < 3:
        return []
    return ransac_motions(Ps[a], Pe[b], thr=3 * voxel, seed=seed)


# --- articulation sweeps (objects without texture) ------------------------------------------------------
# Without features, the motions that articulated parts make are enumerated instead: rotations about every
# edge of the moved cluster's box (a hinge lies on an edge of the part) over a grid of angles, and slides
# along the box axes over a grid of distances. Each is scored cheaply by how many sampled moved start points
# land on moved end points with agreeing normals; the best few go on to ICP. The score counts explained
# points, not a whole cluster's fit, so two flush doors in one cluster are found one after the other.


def sweep_hypotheses(S: np.ndarray, size: float, angle_step_deg: float = 3.0, slide_step: float = 0.01
                     ) -> list[np.ndarray]:
    """(4, 4) start -> end candidates for a moved start cluster S (n, 3); size = the object's diagonal;
    slide_step = inf: rotations only."""
    centre, axes, half = obb_frame(S)
    out = []
    angles = np.deg2rad(np.arange(angle_step_deg, 180.0 + 1e-9, angle_step_deg))
    angles = np.concatenate([angles, -angles])
    for i in range(3):
        a = axes[:, i]
        j, k = [x for x in range(3) if x != i]
        for sj in (-1, 1):
            for sk in (-1, 1):
                pivot = centre + axes[:, j] * sj * half[j] + axes[:, k] * sk * half[k]
                out += list(rotations_about(a, pivot, angles))
    dists = np.arange(slide_step, 0.8 * size, slide_step) if np.isfinite(slide_step) else []
    for a in axes.T:
        for s in (-1, 1):
            for dist in dists:
                T = np.eye(4)
                T[:3, 3] = s * dist * a
                out.append(T)
    return out


def coarse_scores(hyps: list[np.ndarray], P: np.ndarray, Pn: np.ndarray, tree: cKDTree, Qn: np.ndarray,
                  tau: float) -> np.ndarray:
    """(h,) number of (n, 3) points P that each motion puts within tau of the tree's points with agreeing
    normals (Qn (m, 3) the tree points' normals).

    Only the moved points that NearGrid cannot rule out go to the KD-tree: most hypotheses put most points
    in empty space (41083: 6-9 % of 2.6 million moved points may have a neighbour), and asking the tree
    about all of them cost 2-3 s per call, a third of its discovery stage. The counts equal the plain ones
    (all six calls checked on 41083, and both benches' results)."""
    H = np.stack(hyps)  # (h, 4, 4)
    pi, hi = np.nonzero(neighbours.NearGrid(tree.data, tau).maybe_moved(P, H))
    R = H[hi, :3, :3]
    X = np.einsum("kij,kj->ki", R, P[pi]) + H[hi, :3, 3]
    d, j = neighbours.query(tree, X, k=1, distance_upper_bound=tau)
    ok = np.isfinite(d)
    cos = np.einsum("kc,kc->k", Qn[np.where(ok, j, 0)], np.einsum("kij,kj->ki", R, Pn[pi]))
    return np.bincount(hi[ok & (cos > 0.5)], minlength=len(hyps))
