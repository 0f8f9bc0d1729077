"""Stage 6: moving-part discovery.

After global alignment, a start point whose place is empty in the end state has moved. "Empty" is judged
with the end state's own cameras (free-space carving): the point has no end-state point near it AND some
end view looked through its place (saw background, or a surface behind it). A point with no neighbour that
no end view could see (hidden behind another part) is not evidence of motion; neither is one that the
end views saw occupied. The same is done from the end state towards the start.

The moved points are then split into rigidly moving groups by sequential fitting: spatial clusters of
both states are paired, a rigid motion is fitted per pair from several starting poses (part_motion), the
pair whose motion explains most points wins, its inliers form a part and leave the pool, and the rest is
clustered again. A door and a drawer that touch in one state are one cluster there but move differently:
the first fit takes one of them, the other is left over and found next round.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from . import neighbours, part_motion
from .cameras import project
from .gaussians import StateImages
from .joints import transform_points


def pixels(points: np.ndarray, obs: StateImages, v: int):
    """Pixel rows, columns and depths (n,) of world points (n, 3) in view v of `obs` (cameras.project),
    and (n,) bool: in front of the camera and inside the image (rows and columns are 0 elsewhere)."""
    H, W = obs.depth_m.shape[1:]
    uv, z = project(points, obs.K_cv, obs.T_world_cam_gl[v])
    u, r = np.floor(uv[:, 0]), np.floor(uv[:, 1])
    ok = (z > 1e-6) & (u >= 0) & (u < W) & (r >= 0) & (r < H)
    return np.where(ok, r, 0).astype(np.int64), np.where(ok, u, 0).astype(np.int64), z, ok


def free_space_depth(obs: StateImages, v: int, radius_px: int = 2, rounds: int = 3) -> np.ndarray:
    """(H, W) float32: view v's depth with the object pixels the sensor lost filled in, 0 = unknown.

    A depth sensor loses pixels at depth edges and grazing angles (6-7 % of the object pixels with
    `capture --depth-noise 1.5`): the ray hit the object, at a depth it did not measure. Such an object
    pixel (in the mask) takes the farthest object depth within radius_px pixels, grown `rounds` times: at
    an edge, the far side. Larger holes stay unknown. Cached in obs.free_depth.
    """
    d = obs.free_depth.get(v)
    if d is not None:
        return d
    d = obs.depth_m[v]
    if obs.mask is not None:
        hole = obs.mask[v] & ~(d > 0)
        if hole.any():
            import cv2

            kernel = np.ones((2 * radius_px + 1,) * 2, np.uint8)
            d = np.where(obs.mask[v] & (d > 0), d, 0).astype(np.float32)
            for _ in range(rounds):
                d = np.where(hole & ~(d > 0), cv2.dilate(d, kernel), d)
            d = np.where(obs.mask[v], d, obs.depth_m[v]).astype(np.float32)
    obs.free_depth[v] = d
    return d


def visibility_votes(points: np.ndarray, obs: StateImages, margin: float,
                     dropouts: str = "far") -> tuple[np.ndarray, np.ndarray]:
    """Count, per point, the views that saw through its place and the views that saw a surface there.

    A view saw through a place when its pixel there is background (outside the object's mask, or without
    depth when there are no masks), or its depth lies beyond the place. An object pixel without depth (a
    sensor dropout) counts with
    - dropouts="far": the farthest depth around it (free_space_depth). To find what moved: at a drawer
      front's edge the far side is as often the truth (counted as unknown, the storage's moved start
      points with depth noise went 18,300 -> 14,000 and two of its drawers were lost);
    - dropouts="unknown": neither way. To add surface no camera saw (slide walls, the ground cap, part
      mesh pieces): counted as seen through, the dropouts along a body's walls stopped a drawer's hidden
      walls (0.25 -> 0.08 long) and most of a cabinet's ground cap; filled, its edges did.
    points : (n, 3) in the world frame of `obs`. margin : depth tolerance (metres).
    Returns (free (n,) int, occupied (n,) int).
    """
    if dropouts not in ("far", "unknown"):
        raise ValueError(f"dropouts must be 'far' or 'unknown', got {dropouts!r}")
    free = np.zeros(len(points), dtype=np.int32)
    occ = np.zeros(len(points), dtype=np.int32)
    P = points.astype(np.float64)
    W = obs.depth_m.shape[2]
    for v in range(obs.depth_m.shape[0]):
        r, u, z, ok = pixels(P, obs, v)
        idx = np.flatnonzero(ok)
        lin = r[idx] * W + u[idx]
        depth = free_space_depth(obs, v) if dropouts == "far" else obs.depth_m[v]
        d = depth.reshape(-1)[lin]
        if obs.mask is None:
            background = d <= 0
        else:
            background = ~obs.mask[v].reshape(-1)[lin]
        measured = ~background & (d > 0)
        zi = z[idx]
        free[idx] += (background | (measured & (d > zi + margin))).astype(np.int32)
        occ[idx] += (measured & (np.abs(d - zi) <= margin)).astype(np.int32)
    return free, occ


def near_mask(points: np.ndarray, other_points: np.ndarray, tau: float) -> np.ndarray:
    """(n,) bool: the (n, 3) points with one of the (m, 3) other points within tau."""
    return np.isfinite(neighbours.query(cKDTree(other_points), points, distance_upper_bound=tau)[0])


def change_masks(points: np.ndarray, other_points: np.ndarray, other_obs: StateImages,
                 T_other_from_this: np.ndarray, tau: float, margin: float, min_free: int = 2,
                 near: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(moved (n,), hidden (n,)) bool: points of one state whose place is empty in the other state, and
    points with no point of the other state near them whose place no view of the other state saw (a lid
    that closed lies under where it was open).

    points : (n, 3) in this state's world. other_points : (m, 3) the other state's points in THIS world
    frame. T_other_from_this : (4, 4) maps this world into the other state's world (for its cameras).
    near : (n,) bool, the points with a point of the other state within tau, when the caller has them.
    """
    if near is None:
        near = near_mask(points, other_points, tau)
    cand = np.flatnonzero(~near)
    moved = np.zeros(len(points), dtype=bool)
    hidden = np.zeros(len(points), dtype=bool)
    if len(cand) == 0:
        return moved, hidden
    free, occ = visibility_votes(transform_points(T_other_from_this, points[cand]), other_obs, margin)
    moved[cand] = (free >= min_free) & (free > occ)
    hidden[cand] = (free + occ) == 0
    return moved, hidden


def dbscan(points: np.ndarray, eps: float, min_points: int = 4) -> np.ndarray:
    """(n,) cluster label per (n, 3) point, -1 = noise (open3d DBSCAN)."""
    from .global_align import to_o3d

    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    return np.asarray(to_o3d(points).cluster_dbscan(eps=eps, min_points=min_points))


def clusters(points: np.ndarray, idx: np.ndarray, eps: float, min_size: int) -> list[np.ndarray]:
    """Index arrays (into the full cloud) of the spatial clusters of points[idx] with >= min_size members,
    largest first."""
    lab = dbscan(points[idx], eps)
    out = [idx[lab == c] for c in range(lab.max() + 1 if len(lab) else 0)]
    return sorted([c for c in out if len(c) >= min_size], key=len, reverse=True)


@dataclass
class MovingPart:
    """One rigidly moving group: T (4, 4) its motion start -> end in the start world frame;
    idx_start / idx_end the moved points (start cloud / end cloud) that it explains; score = their count."""

    T: np.ndarray
    idx_start: np.ndarray
    idx_end: np.ndarray
    score: int


def split_moving(ps: np.ndarray, ns: np.ndarray, moved_s: np.ndarray, qe: np.ndarray, ne: np.ndarray,
                 moved_e: np.ndarray, voxel: float, min_points: int, max_parts: int = 12,
                 seed: int = 0, hypotheses: list[np.ndarray] | None = None) -> list[MovingPart]:
    """Sequentially fit rigid motions to the moved points (see the module docstring).

    ps, ns : (n, 3) start points/normals; qe, ne : (m, 3) end points/normals mapped into the start world.
    moved_s (n,) / moved_e (m,) bool from change_masks. hypotheses : (4, 4) start -> end motions from
    cross-state correspondences (part_motion.feature_motions); when any of them explains enough points,
    parts come from them only (refined with ICP), which separates flush parts that one spatial cluster
    holds; the shape-prior search over cluster pairs is the fallback for objects without texture.
    """
    rem_s, rem_e = np.flatnonzero(moved_s), np.flatnonzero(moved_e)
    eps, tau = 2.5 * voxel, 2.0 * voxel
    parts: list[MovingPart] = []
    parts, rem_s, rem_e = _parts_from_hypotheses(hypotheses or [], ps, ns, rem_s, qe, ne, rem_e, voxel,
                                                 min_points, max_parts)
    if parts:
        return reassign(parts, ps, ns, moved_s, qe, ne, moved_e, voxel, min_points)
    while len(parts) < max_parts and len(rem_s) >= min_points and len(rem_e) >= min_points:
        cs = clusters(ps, rem_s, eps, min_points)
        ce = clusters(qe, rem_e, eps, min_points)
        best = None
        for S in cs[:6]:
            for E in ce[:6]:
                fit = part_motion.best_motion(ps[S], ns[S], qe[E], ne[E], qe[rem_e], ne[rem_e], voxel,
                                              seed=seed)
                if best is None or fit.score > best[0].score:
                    best = (fit, S)
        if best is None or best[0].score < min_points:
            break
        fit, S = best
        in_s, in_e = part_motion.inliers(ps[S], ns[S], qe[rem_e], ne[rem_e], fit.T, tau)
        if len(in_s) < min_points // 2 or len(in_e) < min_points // 2:
            break
        same = _same_motion(parts, fit.T, ps[S[in_s]], tau)
        if same is not None:  # leftovers of a part found before (e.g. next to its hinge): merge them
            p = parts[same]
            p.idx_start = np.union1d(p.idx_start, S[in_s])
            p.idx_end = np.union1d(p.idx_end, rem_e[in_e])
            p.score += int(len(in_s) + len(in_e))
        elif len(in_s) >= min_points and len(in_e) >= min_points:
            parts.append(MovingPart(fit.T, S[in_s], rem_e[in_e], int(len(in_s) + len(in_e))))
        rem_s = np.setdiff1d(rem_s, S[in_s])
        rem_e = np.setdiff1d(rem_e, rem_e[in_e])
    return reassign(parts, ps, ns, moved_s, qe, ne, moved_e, voxel, min_points)


def _parts_from_hypotheses(hyps, ps, ns, rem_s, qe, ne, rem_e, voxel, min_points, max_parts,
                           max_icp_points: int = 2000, max_rank_points: int = 20000, max_idle: int = 2):
    """Greedy: refine every hypothesis on the moved points it explains, keep the one explaining most,
    remove its points, repeat. Returns (parts, remaining start indices, remaining end indices).

    It stops after `max_idle` rounds in a row whose best motion explains too few points to be a part: a
    round that removes nothing leaves the next one the same points to explain, and only its random
    subsamples differ. On 179 (an office chair: casters and wheels too small to be parts) 12 of the 32
    rounds were such repeats, 7 s each; one round in a row was not enough, as the round after one such
    round found a piece there."""
    from .global_align import icp

    tau = 2.0 * voxel
    feats = list(hyps)
    parts: list[MovingPart] = []
    size = float(np.linalg.norm(np.ptp(np.concatenate([ps, qe]), axis=0)))
    rng = np.random.default_rng(0)
    # both states' surfaces and moved points, for telling a found part's leftovers from a new part
    trees = (cKDTree(ps), cKDTree(ps[rem_s])), (cKDTree(qe), cKDTree(qe[rem_e]))
    rounds = idle = 0
    while (len(parts) < max_parts and rounds < max_parts + 4 and idle < max_idle and len(rem_s) >= min_points
           and len(rem_e) >= min_points):
        rounds += 1  # merged leftovers count too: rims and hinge fringes must not take a round each
        tree = cKDTree(qe[rem_e])
        hyps = feats + _swept(ps, ns, rem_s, qe, ne, rem_e, tree, voxel, size, min_points, rng)
        # hypotheses are ranked on subsamples of the moved points; only the winner's inliers are counted
        # in full (at 64 x 512 px every hypothesis counted in full cost most of the reconstruction)
        sub_s = _subsample(rem_s, max_rank_points, rng)
        sub_e = _subsample(rem_e, max_rank_points, rng)
        tree_sub = cKDTree(qe[sub_e])
        f_s, f_e = len(sub_s) / len(rem_s), len(sub_e) / len(rem_e)

        def explained(T0):  # the sampled start points T0 explains (only the start side decides here)
            return np.flatnonzero(part_motion.matched(transform_points(T0, ps[sub_s]), ns[sub_s] @ T0[:3, :3].T,
                                                      tree, ne[rem_e], 1.5 * tau, min_cos=0.5))

        def refined(job):
            h, S = job
            T = hyps[h]
            for dist in (1.5 * tau, tau):
                T = icp(ps[S], ns[S], qe[rem_e], ne[rem_e], T, max_dist=dist, iters=15, tree=tree)
            d_s, d_e = part_motion.match_distances(ps[sub_s], ns[sub_s], qe[sub_e], ne[sub_e], T, tau, tree_sub)
            score = part_motion.tukey_weight(d_s, tau) / f_s + part_motion.tukey_weight(d_e, tau) / f_e
            return score, h, T, np.isfinite(d_s), np.isfinite(d_e)

        # the hypotheses are refined on both cores (KD-tree queries and most numpy loops release the GIL);
        # the random ICP samples are drawn first, in the order a single loop drew them
        with ThreadPoolExecutor(max_workers=2) as pool:
            jobs = [(h, _subsample(sub_s[a], max_icp_points, rng))
                    for h, a in enumerate(pool.map(explained, hyps)) if len(a) >= min_points * f_s]
            cands = list(pool.map(refined, jobs))
        if not cands:
            break
        _, h, T, _, _ = _least_swap(cands, ps[sub_s])
        in_s, in_e = part_motion.inliers(ps[rem_s], ns[rem_s], qe[rem_e], ne[rem_e], T, tau, tree)
        score, S, E = len(in_s) + len(in_e), rem_s[in_s], rem_e[in_e]
        if h < len(feats):
            feats.pop(h)
        if len(S) < min_points or len(E) < min_points:
            idle += 1
            continue
        idle = 0
        same = _same_motion(parts, T, ps[S], tau)
        owners = (same, same) if same is not None else _explained_by(
            parts, (ps[S], ns[S]), (qe[E], ne[E]), trees, (ns, ne), tau)
        if owners is not None:  # leftovers of parts found before (a rim, a hinge's fringe): merge them
            ks, ke = owners
            parts[ks].idx_start = np.union1d(parts[ks].idx_start, S)
            parts[ke].idx_end = np.union1d(parts[ke].idx_end, E)
            parts[ks].score += len(S)
            parts[ke].score += len(E)
        else:
            parts.append(MovingPart(T, S, E, int(score)))
        rem_s, rem_e = np.setdiff1d(rem_s, S), np.setdiff1d(rem_e, E)
    return parts, rem_s, rem_e


def _least_swap(cands, S: np.ndarray, tie: float = 0.3, overlap: float = 0.5, swap_share: float = 0.5):
    """The best-scoring (score, h, T, in_s, in_e) of cands, unless it is a swap. Two identical drawers can
    swap places in the data (41083: start drawer 3 onto end drawer 2, 0.75 units, scored 15,100 against
    11,100 for drawer 2's own 0.15 slide onto the same end points): a hypothesis scoring within `tie` of
    the best that explains the same end points from other start points and moves them less wins. And when
    both swapped parts' own motions are among the candidates (one from the best's start points onto other
    end points, one onto its end points from other start points), each scoring `swap_share` of the best
    and moving less, the higher scoring of them wins: the two most open states of two drawers show the
    most surface and pair best (41083 with depth noise: the swap 27,200, the drawers' own slides 18,800
    and 18,700, 0.69 of it). Alternatives that explain the same start and end points are estimates of one
    part's motion, and the score decides between them.
    S (n, 3): the sampled moved start points; in_s (n,) / in_e (m,) bool: the sampled start / end points
    each hypothesis explains."""
    best = max(cands, key=lambda c: c[0])

    def displacement(c) -> float:
        P = S[c[3]]
        return float(np.mean(np.linalg.norm(transform_points(c[2], P) - P, axis=1))) if len(P) else np.inf

    def frac(x: np.ndarray, y: np.ndarray) -> float:
        return np.count_nonzero(x & y) / max(1, min(np.count_nonzero(x), np.count_nonzero(y)))

    others = [c for c in cands if c is not best and c[0] >= swap_share * best[0]]
    if others:
        d_best = displacement(best)
        own_start = [c for c in others if frac(c[3], best[3]) > overlap and frac(c[4], best[4]) < overlap
                     and displacement(c) < d_best]
        own_end = [c for c in others if frac(c[4], best[4]) > overlap and frac(c[3], best[3]) < overlap
                   and displacement(c) < d_best]
        if own_start and own_end:
            return max(own_start + own_end, key=lambda c: c[0])
    pick, pick_d = best, None
    for c in cands:
        if c is best or c[0] < (1 - tie) * best[0]:
            continue
        if frac(c[4], best[4]) > overlap and frac(c[3], best[3]) < overlap:
            pick_d = displacement(pick) if pick_d is None else pick_d
            d = displacement(c)
            if d < pick_d:
                pick, pick_d = c, d
    return pick


def _subsample(idx: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """At most n of the indices idx (k,), sorted; all of them when k <= n."""
    return idx if len(idx) <= n else np.sort(rng.choice(idx, n, replace=False))


def _explained_by(parts: list[MovingPart], start: tuple, end: tuple, trees: tuple, normals: tuple,
                  tau: float, frac: float = 0.5) -> tuple[int, int] | None:
    """The found parts (owner of the start points, owner of the end points) whose motions already explain
    a candidate's points, else None: such points are no evidence of another part.

    start / end : the candidate's (points (n, 3), normals (n, 3)) in each state; trees : per state (all
    points, moved points) cKDTrees; normals : per state the normals of all points. A start point is
    explained when the part's motion puts it within 2 tau of a moved end point (a laptop lid's rim lands
    63% of its points there, none within tau), or on the end surface, moved or not, within tau with normals
    agreeing (a drawer's side wall slides onto itself, and leftovers of 12085's and 40147's drawers had
    become extra parts moving twice as far); an end point likewise under the inverse motion.

    One part owns both when it explains more than `frac` on average over the two states. Not the start
    alone: under depth noise asym_desk's door puts 0.51 of its drawer's start points within 2 tau of moved
    end points, but only 0.22 of the drawer's end points come back near moved start points (a leftover of
    the door: 0.73 and 0.48). Two parts own them when each state's points are explained by a different
    part, each more than `frac`: 41083's two identical drawers pair the leftovers of one in the start
    state with those of the other in the end state (0.98 and 0.97 explained, 0.49 on average by either)."""
    if not parts:
        return None
    f = np.zeros((len(parts), 2))
    for k, p in enumerate(parts):
        for j, ((X, Xn), (tree_all, tree_moved), qn, T) in enumerate((
                (start, trees[1], normals[1], p.T), (end, trees[0], normals[0], np.linalg.inv(p.T)))):
            Y, Yn = transform_points(T, X), Xn @ T[:3, :3].T
            d, _ = neighbours.query(tree_moved, Y, distance_upper_bound=2 * tau)
            f[k, j] = max(float(np.mean(np.isfinite(d))),
                          float(np.mean(part_motion.matched(Y, Yn, tree_all, qn, tau, min_cos=0.5))))
    k = int(np.argmax(f.mean(1)))
    if f[k].mean() > frac:
        return k, k
    ks, ke = int(np.argmax(f[:, 0])), int(np.argmax(f[:, 1]))
    return (ks, ke) if f[ks, 0] > frac and f[ke, 1] > frac else None


def _swept(ps, ns, rem_s, qe, ne, rem_e, tree, voxel, size, min_points, rng, top: int = 6):
    """The best few articulation-sweep hypotheses (part_motion.sweep_hypotheses) for the largest moved
    start clusters, by coarse score on a sample of the remaining moved start points."""
    out = []
    ce = clusters(qe, rem_e, 2.5 * voxel, min_points)[:3]
    for C in clusters(ps, rem_s, 2.5 * voxel, min_points)[:3]:
        # the hinge is an edge of the part's box in both states: sweep about the end clusters' edges too
        # (asym_desk's door: 20 deg off without; this once broke the oven, but that was its 180-degree
        # global misalignment, fixed in global_align)
        hyps = part_motion.sweep_hypotheses(ps[C], size, slide_step=max(2 * voxel, 0.005))
        for E in ce:
            hyps += part_motion.sweep_hypotheses(qe[E], size, slide_step=np.inf)
        sub = rng.choice(len(C), min(400, len(C)), replace=False)
        sc = part_motion.coarse_scores(hyps, ps[C[sub]], ns[C[sub]], tree, ne[rem_e], 3.0 * voxel)
        out += [hyps[i] for i in np.argsort(-sc, kind="stable")[:top] if sc[i] > 0]
    return out


def reassign(parts: list[MovingPart], ps, ns, moved_s, qe, ne, moved_e, voxel: float, min_points: int,
             rounds: int = 3) -> list[MovingPart]:
    """Undo the greedy order's mistakes: give every moved point to the motion that explains it best,
    refit each motion on its own points, merge motions that became equal, drop parts left too small."""
    from .global_align import icp

    S_idx, E_idx = np.flatnonzero(moved_s), np.flatnonzero(moved_e)
    if not parts or len(S_idx) == 0 or len(E_idx) == 0:
        return parts
    tree_e, tree_s = cKDTree(qe[E_idx]), cKDTree(ps[S_idx])
    tau = 2.0 * voxel
    for _ in range(rounds):
        ds = np.stack([neighbours.query(tree_e, transform_points(p.T, ps[S_idx]),
                                             distance_upper_bound=tau)[0] for p in parts], 1)
        de = np.stack([neighbours.query(tree_s, transform_points(np.linalg.inv(p.T), qe[E_idx]),
                                             distance_upper_bound=tau)[0] for p in parts], 1)
        ls = np.where(np.isfinite(ds).any(1), np.argmin(ds, 1), -1)
        le = np.where(np.isfinite(de).any(1), np.argmin(de, 1), -1)
        new: list[MovingPart] = []
        for k, p in enumerate(parts):
            a, b = S_idx[ls == k], E_idx[le == k]
            if len(a) < min_points or len(b) < min_points:
                continue
            T = icp(ps[a], ns[a], qe[E_idx], ne[E_idx], p.T, max_dist=tau, iters=20, tree=tree_e)
            same = _same_motion(new, T, ps[a], tau)
            if same is not None:
                q = new[same]
                q.idx_start, q.idx_end = np.union1d(q.idx_start, a), np.union1d(q.idx_end, b)
                q.score += len(a) + len(b)
            else:
                new.append(MovingPart(T, a, b, int(len(a) + len(b))))
        parts = new
        if not parts:
            break
    return parts


def same_motion(T: np.ndarray, M: np.ndarray, pts: np.ndarray, tol: float) -> bool:
    """Whether the (4, 4) motions T and M move the (n, 3) pts to within tol (RMS) of each other."""
    diff = transform_points(T, pts) - transform_points(M, pts)
    return bool(np.sqrt(np.mean(np.sum(diff ** 2, 1))) < tol)


def _same_motion(parts: list[MovingPart], T: np.ndarray, pts: np.ndarray, tol: float) -> int | None:
    """Index of a found part whose motion moves (n, 3) pts to within tol (RMS) of where T does, else None."""
    for k, p in enumerate(parts):
        if same_motion(T, p.T, pts, tol):
            return k
    return None
