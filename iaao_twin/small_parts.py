"""Small moving parts: a chair's casters, which turn by tens of degrees but move their points by a voxel or two.

Discovery (moving_parts) needs a part's points to leave their place by more than 2 voxels, and a part's
worth of them (min_part_fraction of the points): a knob turned 100 degrees about its own axis moves its
grip ridge 5-10 mm against a 9 mm voxel (101773: 0-4 of a knob's ~500 points 2 voxels from the end
surface), a chair's caster swivelling 40-80 degrees moves its fork 1-2 cm (179: none of ~400). Their
change shows at a finer tolerance with the normals: within one voxel and with normals agreeing (cos > 0.8),
60 % of 179's caster and wheel points and a third of 101773's knob points have no end point, and almost no
other base point does (clean captures). The knobs are still not found: staying put explains 0.77 of their
neighbourhood, their ridge being thin against the voxel.

So, after the labels, the base points of each state that the other state's cameras saw (visibility_votes)
but whose surface is not there at this tolerance are clustered, and each small cluster's neighbourhood gets
a local rigid motion: turns about the vertical and the neighbourhood's principal axes through its centre,
refined by ICP against the other state's base points around it, and the best one's half-turn partner (a
twin-wheel caster nearly matches itself turned half round about its wheels). It is a part when that motion
puts clearly more of the neighbourhood on the other state's surface than staying put does, both ways, and it turns by
more than `min_turn_deg`; slides are not taken (a keyboard's keys slid by one key pitch fit better than
staying put: 7619, a 0.046-unit slide across its keys' travel, 90 degrees off). Flagged points where nothing moved
(depth noise, the seam of a one-state surface) have no such motion: staying put already explains their
neighbourhood as well as any motion does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from . import part_motion
from .gaussians import StateImages
from .global_align import icp, icp_params
from .joints import rotation_angle_deg, transform_points
from .moving_parts import MovingPart, dbscan, same_motion, visibility_votes


@dataclass
class SmallPartsConfig:
    tau_voxels: float = 1.0  # surface tolerance of the change test and of the scores
    min_cos: float = 0.8  # normals that agree, at that tolerance
    min_views: int = 2  # views of the other state that saw the place (seen through or seen occupied)
    min_cluster: int = 15  # flagged points a cluster needs
    max_extent: float = 0.12  # largest cluster, as a fraction of the object's size: a small part
    grow_voxels: float = 2.0  # the neighbourhood: points within this of the cluster
    angle_step_deg: float = 10.0  # starting turns of the local search
    max_still: float = 0.7  # staying put explains more of the neighbourhood: too little left to gain
    tie: float = 0.03  # local motions explaining within this share of the best: the smallest turn wins
    min_gain: float = 0.2  # share of the neighbourhood on the other surface, motion minus staying put
    min_share: float = 0.6  # share the motion must reach, each way
    min_turn_deg: float = 5.0
    balance: float = 0.5  # the part's points in the smaller state, at least this share of the larger
    max_parts: int = 12
    max_clusters: int = 12  # the largest clusters tried (depth noise flags hundreds of small ones)
    max_region: int = 3000  # neighbourhood points the ICP uses
    vertical_deg: float = 10.0  # with gravity, a turn this close to vertical is refitted about the vertical
    vertical_loss: float = 0.05  # ... and kept when it loses at most this share (see _about_vertical)


@dataclass
class SmallPart:
    """A small part found: T (4, 4) start -> end in the start world; idx_start / idx_end its points in
    each state; share / share_still the share of its neighbourhood on the other state's surface under T
    and staying put (start side)."""

    T: np.ndarray
    idx_start: np.ndarray
    idx_end: np.ndarray
    share: float
    share_still: float

    def as_moving_part(self) -> MovingPart:
        return MovingPart(self.T, self.idx_start, self.idx_end, int(len(self.idx_start) + len(self.idx_end)))


def changed_points(X: np.ndarray, Xn: np.ndarray, cand: np.ndarray, Y: np.ndarray, Yn: np.ndarray,
                   tree_y: cKDTree, other_obs: StateImages, T_other_from_this: np.ndarray, voxel: float,
                   cfg: SmallPartsConfig) -> np.ndarray:
    """Indices of the candidate points X[cand] (X (n, 3), normals Xn) with no point of the other state
    (Y (m, 3), normals Yn, in this world; tree_y over Y) within tau and normals agreeing, whose place at
    least min_views views of the other state saw (T_other_from_this maps this world into theirs)."""
    tau = cfg.tau_voxels * voxel
    off = cand[~part_motion.matched(X[cand], Xn[cand], tree_y, Yn, tau, cfg.min_cos)]
    if len(off) == 0:
        return off
    free, occ = visibility_votes(transform_points(T_other_from_this, X[off]), other_obs, 2.0 * voxel)
    return off[free + occ >= cfg.min_views]


def _share(T: np.ndarray, P: np.ndarray, Pn: np.ndarray, tree: cKDTree, Qn: np.ndarray, tau: float,
           min_cos: float) -> float:
    """Share of (n, 3) P (normals Pn) that T puts within tau of the tree's points, normals agreeing."""
    return float(np.mean(part_motion.matched(transform_points(T, P), Pn @ T[:3, :3].T, tree, Qn, tau, min_cos)))


def _turns(P: np.ndarray, c_s: np.ndarray, c_e: np.ndarray, angles: np.ndarray, gravity: bool) -> list[np.ndarray]:
    """Starting turns of the (n, 3) neighbourhood P by each of `angles` (k,) rad, about world z (with
    gravity) and its principal axes: per axis, (k, 4, 4) turns about the line through its centre, and
    (k, 4, 4) ones carrying the centre of its changed start points c_s (3,) onto that of the changed end
    points around it, c_e (a caster's fork turns about its stem, off the centre)."""
    c = P.mean(0)
    _, _, vt = np.linalg.svd(P - c, full_matrices=False)
    axes = list(vt) + ([np.array([0.0, 0.0, 1.0])] if gravity else [])
    out = []
    for a in axes:
        T = part_motion.rotations_about(a / np.linalg.norm(a), c, angles)
        M = T.copy()
        M[:, :3, 3] = c_e - np.einsum("kij,j->ki", T[:, :3, :3], c_s)
        out += [T, M]
    return out


def local_motion(P, Pn, Q, Qn, tree_q: cKDTree, Qr, Qrn, tree_r: cKDTree, c_s, c_e, voxel: float,
                 cfg: SmallPartsConfig, gravity: bool = True, apart_deg: float = 60.0, top: int = 3) -> np.ndarray:
    """The rigid motion (4, 4) that puts most of the neighbourhood P (n, 3), normals Pn, on the other
    state's surface (Q (m, 3), normals Qn, tree_q over Q). Starts: staying put, and per
    family of turns (_turns; c_s, c_e (3,) the centres of the changed points in each state) its best by a
    coarse count and its best `apart_deg` or more from that (a twin-wheel caster turned half round nearly
    matches itself); each refined by ICP onto the other state's points around it (Qr (k, 3), normals Qrn,
    tree_r over Qr); with gravity, also the best fit's half-turn partner (_half_turn)."""
    tau = cfg.tau_voxels * voxel
    angles = np.deg2rad(np.arange(cfg.angle_step_deg, 360.0, cfg.angle_step_deg))
    starts = [np.eye(4)]
    for fam in _turns(P, c_s, c_e, angles, gravity):
        sc = part_motion.coarse_scores(list(fam), P, Pn, tree_r, Qrn, 2.0 * tau)
        i = int(np.argmax(sc))
        gap = np.abs(np.angle(np.exp(1j * (angles - angles[i]))))
        j = int(np.argmax(np.where(gap >= np.deg2rad(apart_deg), sc, -1)))
        starts += [fam[i], fam[j]]
    # every start refined coarsely on a sample, the best few in full (every start in full: 13 s on 179)
    sub = np.random.default_rng(0).choice(len(P), min(len(P), 300), replace=False)
    coarse = [icp(P[sub], Pn[sub], Qr, Qrn, T, max_dist=3.0 * tau, iters=10, tree=tree_r) for T in starts]
    rank = np.argsort([-_share(T, P[sub], Pn[sub], tree_q, Qn, tau, cfg.min_cos) for T in coarse], kind="stable")
    fits = []
    for i in rank[:top]:
        T = coarse[i]
        for dist in (3.0 * tau, 1.5 * tau):
            T = icp(P, Pn, Qr, Qrn, T, max_dist=dist, iters=20, tree=tree_r)
        fits.append((_share(T, P, Pn, tree_q, Qn, tau, cfg.min_cos), T))
    x = np.zeros(3)  # a slide without a turn
    for dist in (3.0 * tau, 1.5 * tau):
        x = icp_params(P, Pn, Qr, Qrn, _slide, x, max_dist=dist, iters=20, tree=tree_r)
    fits.append((_share(_slide(x), P, Pn, tree_q, Qn, tau, cfg.min_cos), _slide(x)))
    if gravity:
        H = _half_turn(max(fits, key=lambda f: f[0])[1], P, Pn, Qr, Qrn, tree_r, voxel, cfg)
        fits.append((_share(H, P, Pn, tree_q, Qn, tau, cfg.min_cos), H))
    # near ties go to the smallest turn: a round button pressed in by a voxel is as well explained turned
    # about its own axis and tilted (102442: 35 degrees, 0.64 of its neighbourhood; 7 degrees from staying
    # put, 0.66), and that would be a wrong joint
    best = max(s for s, _ in fits)
    return min((f for f in fits if f[0] >= best - cfg.tie), key=lambda f: rotation_angle_deg(f[1]))[1]


def _half_turn(T: np.ndarray, P, Pn, Qr, Qrn, tree_r: cKDTree, voxel: float, cfg: SmallPartsConfig,
               shifts: int = 3) -> np.ndarray:
    """T's half-turn partner (4, 4): the turn about the vertical by T's heading plus 180 degrees that moves
    the centre of the neighbourhood P (n, 3), normals Pn, as T does, shifted horizontally by the best of
    (2 shifts + 1)^2 offsets a voxel apart (a coarse count on Qr (k, 3), normals Qrn, tree_r over Qr), then
    refined by ICP. A twin-wheel caster nearly matches itself turned half round about its wheels' centre,
    not about its stem, and the local search can settle 180 degrees from the true turn (179 clean: two of
    its five casters, 0.63 and 0.53 of their neighbourhoods on the end surface, their partners 0.69 and
    0.66, within 2 and 5 degrees of the true turns)."""
    grid = np.stack([_heading_turn(T, P.mean(0), np.pi)] * (2 * shifts + 1) ** 2)
    d = np.arange(-shifts, shifts + 1) * voxel
    grid[:, 0, 3] += np.repeat(d, len(d))
    grid[:, 1, 3] += np.tile(d, len(d))
    tau = cfg.tau_voxels * voxel
    H = grid[int(np.argmax(part_motion.coarse_scores(list(grid), P, Pn, tree_r, Qrn, 2.0 * tau)))]
    for dist in (3.0 * tau, 1.5 * tau):
        H = icp(P, Pn, Qr, Qrn, H, max_dist=dist, iters=20, tree=tree_r)
    return H


def _heading_turn(T: np.ndarray, c: np.ndarray, extra: float = 0.0) -> np.ndarray:
    """(4, 4) the turn about the vertical through c (3,) by the heading of T (4, 4) plus `extra` rad,
    moved so that it carries c where T does."""
    R = T[:3, :3]
    heading = np.arctan2(R[1, 0] - R[0, 1], R[0, 0] + R[1, 1])
    V = part_motion.rotation_about(np.array([0.0, 0.0, 1.0]), c, heading + extra)
    V[:3, 3] += transform_points(T, c[None])[0] - c
    return V


def _slide(x: np.ndarray) -> np.ndarray:
    """(4, 4) translation by x (3,)."""
    T = np.eye(4)
    T[:3, 3] = x
    return T


def find_small_parts(P: np.ndarray, Pn: np.ndarray, base_s: np.ndarray, Q: np.ndarray, Qn: np.ndarray,
                     base_e: np.ndarray, start_obs: StateImages, end_obs: StateImages, G: np.ndarray,
                     voxel: float, motions: list[np.ndarray], cfg: SmallPartsConfig = SmallPartsConfig(),
                     gravity: bool = True, tree_q: cKDTree | None = None) -> list[SmallPart]:
    """Small parts among the base points (see the module docstring).

    P, Pn (n, 3): start points and normals; Q, Qn (m, 3): the end's, mapped into the start world by G
    (T_start_from_end (4, 4)); base_s (n,) / base_e (m,) bool: the points the labels left on the base.
    motions: the (4, 4) motions found already (the base's identity first): a neighbourhood moving as one
    of them is a piece of that part, not a new one. tree_q: a KD-tree over Q, if the caller has one.
    """
    tau = cfg.tau_voxels * voxel
    tree_q, tree_p = cKDTree(Q) if tree_q is None else tree_q, cKDTree(P)
    size = float(np.linalg.norm(np.ptp(P, axis=0)))
    idx_s = changed_points(P, Pn, np.flatnonzero(base_s), Q, Qn, tree_q, end_obs, np.linalg.inv(G), voxel, cfg)
    idx_e = changed_points(Q, Qn, np.flatnonzero(base_e), P, Pn, tree_p, start_obs, np.eye(4), voxel, cfg)
    if len(idx_s) < cfg.min_cluster or len(idx_e) < cfg.min_cluster:
        return []
    lab = dbscan(P[idx_s], 2.0 * voxel)
    rng = np.random.default_rng(0)
    found: list[SmallPart] = []
    taken_s, taken_e = np.zeros(len(P), bool), np.zeros(len(Q), bool)
    tree_base_e = cKDTree(Q[base_e])
    base_e_idx = np.flatnonzero(base_e)
    tree_base_s = cKDTree(P[base_s])
    base_s_idx = np.flatnonzero(base_s)
    clusters = sorted((idx_s[lab == c] for c in range(lab.max() + 1)), key=len, reverse=True)
    for C in clusters[:cfg.max_clusters]:
        if len(found) >= cfg.max_parts or len(C) < cfg.min_cluster:
            break
        c = P[C].mean(0)
        if np.linalg.norm(np.ptp(P[C], axis=0)) > cfg.max_extent * size or taken_s[C].any():
            continue
        radius = float(np.max(np.linalg.norm(P[C] - c, axis=1))) + cfg.grow_voxels * voxel
        R_s = base_s_idx[tree_base_s.query_ball_point(c, radius)]
        R_e = base_e_idx[tree_base_e.query_ball_point(c, radius + 2.0 * voxel)]
        R_s, R_e = R_s[~taken_s[R_s]], R_e[~taken_e[R_e]]
        if len(R_s) < cfg.min_cluster or len(R_e) < cfg.min_cluster:
            continue
        still = _share(np.eye(4), P[R_s], Pn[R_s], tree_q, Qn, tau, cfg.min_cos)
        back_still = _share(np.eye(4), Q[R_e], Qn[R_e], tree_p, Pn, tau, cfg.min_cos)
        if max(still, back_still) > cfg.max_still:
            continue
        C_e = idx_e[np.linalg.norm(Q[idx_e] - c, axis=1) <= radius]
        c_e = Q[C_e].mean(0) if len(C_e) else c
        fit = R_s if len(R_s) <= cfg.max_region else np.sort(rng.choice(R_s, cfg.max_region, replace=False))
        tree_r = cKDTree(Q[R_e])
        T = local_motion(P[fit], Pn[fit], Q, Qn, tree_q, Q[R_e], Qn[R_e], tree_r, c, c_e, voxel, cfg, gravity)
        if gravity:
            T = _about_vertical(T, P[fit], Pn[fit], Q[R_e], Qn[R_e], tree_r, tree_q, Qn, c, voxel, cfg)
        Ti = np.linalg.inv(T)
        share = _share(T, P[R_s], Pn[R_s], tree_q, Qn, tau, cfg.min_cos)
        back = _share(Ti, Q[R_e], Qn[R_e], tree_p, Pn, tau, cfg.min_cos)
        if min(share, back) < cfg.min_share or min(share - still, back - back_still) < cfg.min_gain:
            continue
        if rotation_angle_deg(T) < cfg.min_turn_deg:
            continue
        if any(same_motion(T, M, P[R_s], tau) for M in motions):
            continue
        own_s = R_s[part_motion.matched(transform_points(T, P[R_s]), Pn[R_s] @ T[:3, :3].T, tree_q, Qn,
                                        1.5 * tau, 0.5)]
        own_e = R_e[part_motion.matched(transform_points(Ti, Q[R_e]), Qn[R_e] @ Ti[:3, :3].T, tree_p, Pn,
                                        1.5 * tau, 0.5)]
        # both states show the part: a motion that puts a few start points on many end points fits noise
        if min(len(own_s), len(own_e)) < max(len(C), cfg.balance * max(len(own_s), len(own_e))):
            continue
        taken_s[R_s] = True
        taken_e[R_e] = True
        found.append(SmallPart(T, own_s, own_e, share, still))
    return found


def _about_vertical(T: np.ndarray, P, Pn, Qr, Qrn, tree_r: cKDTree, tree_q: cKDTree, Qn, c: np.ndarray,
                    voxel: float, cfg: SmallPartsConfig) -> np.ndarray:
    """T (4, 4), or the turn about a vertical axis nearest it when T turns within vertical_deg of vertical
    and that turn, refined by ICP turning about z only onto Qr (k, 3), normals Qrn (tree_r), loses at most
    vertical_loss of the share of P (n, 3) on the other surface (tree_q over it, normals Qn). A caster's
    wheels spin as it swivels: the free fit tilts 1-3 degrees to take them along (179's caster: the true turn
    puts 0.71 of its neighbourhood on the end surface, the free fit 0.78 tilted 2.6 deg, the vertical 0.76)."""
    R = T[:3, :3]
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if np.linalg.norm(axis) < 1e-9 or np.degrees(np.arccos(min(1.0, abs(axis[2]) / np.linalg.norm(axis)))) \
            > cfg.vertical_deg:
        return T
    V = _heading_turn(T, c)
    tau = cfg.tau_voxels * voxel
    for dist in (3.0 * tau, 1.5 * tau):
        V = icp(P, Pn, Qr, Qrn, V, max_dist=dist, iters=20, tree=tree_r, yaw_only=True)
    keep = _share(V, P, Pn, tree_q, Qn, tau, cfg.min_cos) >= _share(T, P, Pn, tree_q, Qn, tau, cfg.min_cos) - \
        cfg.vertical_loss
    return V if keep else T
