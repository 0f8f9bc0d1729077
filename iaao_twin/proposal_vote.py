"""Stages 2-4 in the part labels: view-consistent proposals decide the points that several motions explain.

A point that the base's motion and a part's motion both put on the other state's surface says nothing of
its part by itself: a blade or a wire rack sliding along itself lies, over most of its length, where it
also lay before, and the part labels (part_labels) give such points the label of the nearest explained
point along the surface, often the body's. Nor do the points one motion explains settle it: on 101085's
blade at capture seed 1, the blade's proposal in the retracted state held 2,052 points that only the
base's motion explains against 1,272 that only the slide does (where the slid point leaves the other
state's blade, staying put still lands on it).

The 2D masks (stage 2, `masks`) clustered into 3D proposals (stage 3, `mask_clustering`) see the blade as
one piece in each state, and association (stage 4, `association`, by colour, size and shape) pairs the
proposals across the states. A pair is one rigid piece: the motion it took is the one that carries the
whole proposal onto its partner. So for each pair and each part motion, the share of the start proposal's
points that the motion puts on the end proposal's surface (normals agreeing) and the share of the end
one's that its inverse puts on the start one's are averaged; the best motion, when it reaches `min_share`
and beats every other by `margin`, is the pair's label (the blade's slide carries all of it, staying put
only its overlap). The points of the pair that the base's motion and others explain take that label where it
is one of theirs (when a share of a base pair's points only parts' motions explain, the pair straddles a
part's edge and the body, and its points near those moved ones are left alone); a point one motion explains
keeps its label, and so does one that only parts' motions explain (a closed door's proposal may hold the edge
of the drawer beside it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .association import associate
from .capture_format import CaptureState
from .joints import transform_points
from .mask_clustering import ClusteringConfig, Proposals, build_proposals
from .masks import get_mask_generator
from .part_motion import matched


@dataclass
class ProposalVoteConfig:
    # the geometric mask generator's grid (masks.GeometricMaskGenerator: about work_size cells along the image's
    # longer side) is made fine enough to give the object about object_cells cells, within these bounds: on
    # 128 cells across 512 px, 101085's handle (30 px wide, three colour stripes) had no mask at all and 0.49 of
    # its points no proposal; at 256, 0.005
    object_cells: int = 4096
    work_size: tuple[int, int] = (128, 256)
    max_views: int = 32  # views segmented per state (evenly spaced)
    max_points: int = 12000  # points in the mask graph (mask_clustering.ClusteringConfig)
    min_points: int = 30  # a proposal with fewer points decides nothing
    min_share: float = 0.6  # a pair's motion must carry at least this mean share of it onto its partner ...
    margin: float = 0.15  # ... and this much more than any other motion does
    fit_points: int = 4000  # points per proposal used for the shares (a seeded subsample)
    # a pair that the base's motion takes straddles a part's edge and the body when more than this share of
    # either proposal's points only parts' motions explain (asym_desk with depth noise at 32 x 256: 0.19 and
    # 0.18 in its straddling pair; 0.000-0.031 in the other base pairs of ten captures probed, where the
    # decisions near such points were right (45940 with noise: 27,137 within 2 tau, all right) but on three
    # pairs whose errors lay at every distance from them; above it 101085's 0.085 with noise, 0.19 / 0.14 and
    # 0.02 / 0.16 clean) ...
    max_moved: float = 0.05
    # ... and it decides no point nearer than this many fit distances (tau) to such a moved point of its
    # proposal: in asym_desk's pair 0.19 of the decisions within 1 tau were right, 0.69 within 1-2, 0.99 at
    # 2-4; in 101085's clean pairs 0.72-0.99, 0.89-1.00, 0.97-1.00
    keep_off: float = 2.0


def gaussian_proposals(state: CaptureState, samples, pixel_to_gauss: np.ndarray, points: np.ndarray,
                       colors: np.ndarray, images, cfg: ProposalVoteConfig, seed: int = 0) -> Proposals:
    """Proposals over the n Gaussians of one state (their .labels (n,): proposal id, -1 = none).

    samples : the state's pixel samples (gaussians.PixelSamples); pixel_to_gauss (n_samples,) the Gaussian
    of each (-1 = none); points (n, 3) world and colors (n, 3) in [0, 1] of the Gaussians; images: the
    state's gaussians.StateImages.
    A Gaussian is seen through one of its pixels in a segmented view, so that view's mask decides it; one
    with no such pixel takes the vote of the mask graph (mask_clustering).
    """
    n = len(points)
    V = len(state.frames)
    used = np.unique(np.linspace(0, V - 1, min(V, cfg.max_views)).round().astype(int))
    ok = (pixel_to_gauss >= 0) & np.isin(samples.view, used)
    view, pixel = np.full(n, -1, np.int64), np.zeros(n, np.int64)
    view[pixel_to_gauss[ok]] = samples.view[ok]
    pixel[pixel_to_gauss[ok]] = samples.pixel[ok]
    config = ClusteringConfig(max_views=len(used), max_points=cfg.max_points)
    return build_proposals(state, points, view, pixel, colors,
                           get_mask_generator("geometric", work_size=work_size(images, used, cfg)), seed=seed,
                           config=config, images=images)


def work_size(images, views: np.ndarray, cfg: ProposalVoteConfig) -> int:
    """The mask grid's cells along the longer image side that give the object about cfg.object_cells cells:
    images.mask (V, H, W) bool (else valid depth) over the used views (k,) sets the object's share."""
    obj = images.mask[views] if images.mask is not None else images.depth_m[views] > 0
    share = max(float(obj.mean()), 1e-6)
    H, W = obj.shape[1:]
    cells = np.sqrt(cfg.object_cells / share) * max(H, W) / np.sqrt(H * W)
    return int(np.clip(round(cells), *cfg.work_size))


def pair_labels(prop_s: np.ndarray, prop_e: np.ndarray, pairs: list[tuple[int, int, float]], ps: np.ndarray,
                ns: np.ndarray, qe: np.ndarray, ne: np.ndarray, motions: list[np.ndarray], tau: float,
                cfg: ProposalVoteConfig, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The label of each proposal of both states (k_s,), (k_e,) (-1 = none), from its pair (module docstring).

    prop_s (n,), prop_e (m,) proposal ids of the start points ps (n, 3), normals ns, and of the end points
    qe (m, 3), normals ne, in the start world; motions: (4, 4) start -> end motions in the start world,
    index 0 = the base; tau: the fit distance of part_labels.
    """
    rng = np.random.default_rng(seed)
    out_s = np.full(int(prop_s.max(initial=-1)) + 1, -1, np.int64)
    out_e = np.full(int(prop_e.max(initial=-1)) + 1, -1, np.int64)
    for i, j, _ in pairs:
        a, b = np.flatnonzero(prop_s == i), np.flatnonzero(prop_e == j)
        if min(len(a), len(b)) < cfg.min_points:
            continue
        a = rng.choice(a, min(len(a), cfg.fit_points), replace=False)
        b = rng.choice(b, min(len(b), cfg.fit_points), replace=False)
        tree_a, tree_b = cKDTree(ps[a]), cKDTree(qe[b])
        share = []
        for T in motions:
            Ti = np.linalg.inv(T)
            there = matched(transform_points(T, ps[a]), ns[a] @ T[:3, :3].T, tree_b, ne[b], tau, 0.5).mean()
            back = matched(transform_points(Ti, qe[b]), ne[b] @ Ti[:3, :3].T, tree_a, ns[a], tau, 0.5).mean()
            share.append(0.5 * (there + back))
        order = np.argsort(share)[::-1]
        best = order[0]
        second = share[order[1]] if len(order) > 1 else 0.0
        if share[best] >= cfg.min_share and share[best] - second >= cfg.margin:
            out_s[i] = out_e[j] = best
    return out_s, out_e


def only_parts(fits: np.ndarray) -> np.ndarray:
    """(n,) bool: the points that only parts' motions explain (fits (n, L) bool, column 0 the base's)."""
    return fits[:, 1:].any(1) & ~fits[:, 0]


def moved_share(prop: np.ndarray, moved: np.ndarray, k: int) -> np.ndarray:
    """(k,) the share of each proposal's points that are moved (n,) bool (only_parts); prop (n,) ids, -1 =
    none."""
    ok = prop >= 0
    size = np.bincount(prop[ok], minlength=k)[:k]
    return np.bincount(prop[ok], weights=moved[ok], minlength=k)[:k] / np.maximum(size, 1)


def straddling(lab_s: np.ndarray, lab_e: np.ndarray, pairs: list[tuple[int, int, float]], moved_s: np.ndarray,
               moved_e: np.ndarray, max_moved: float) -> tuple[np.ndarray, np.ndarray]:
    """Bool (k_s,), (k_e,): the proposals of the pairs labelled with the base's motion (0) whose start or end
    proposal has more than max_moved of its points moved (moved_share): a piece that stayed put holds no
    point that only a part's motion explains, so such a pair holds a part's edge too."""
    out_s, out_e = np.zeros(len(lab_s), bool), np.zeros(len(lab_e), bool)
    for i, j, _ in pairs:
        if lab_s[i] == 0 and (moved_s[i] > max_moved or moved_e[j] > max_moved):
            out_s[i] = out_e[j] = True
    return out_s, out_e


def near_moved(prop: np.ndarray, points: np.ndarray, moved: np.ndarray, which: np.ndarray,
               radius: float) -> np.ndarray:
    """(n,) bool: the points of the proposals marked in which (k,) bool that lie within radius of a moved
    point (moved (n,) bool, only_parts) of the same proposal. prop (n,) ids (-1 = none), points (n, 3)."""
    out = np.zeros(len(prop), bool)
    for pid in np.flatnonzero(which):
        member = prop == pid
        src = member & moved
        if src.any():
            idx = np.flatnonzero(member)
            out[idx] = cKDTree(points[src]).query(points[idx], distance_upper_bound=radius)[0] <= radius
    return out


def decide(prop: np.ndarray, label: np.ndarray, fits: np.ndarray) -> np.ndarray:
    """(n,) the label each point that the base's motion and another explain takes from its proposal (-1 =
    none): the proposal's label (label (k,)) where the point fits it. prop (n,) ids (-1 = none); fits (n, L)
    bool. Points that parts' motions explain but not the base's are left to part_labels: 40147's closed door
    shares a proposal with the edge of the drawer beside it, and with those points decided too the door's
    CD-m went 0.08 -> 0.58."""
    out = np.full(len(prop), -1, np.int64)
    several = np.flatnonzero((fits.sum(1) > 1) & fits[:, 0] & (prop >= 0))
    if len(several) == 0 or len(label) == 0:
        return out
    m = label[prop[several]]
    ok = m >= 0
    ok[ok] = fits[several[ok], m[ok]]
    out[several[ok]] = m[ok]
    return out


@dataclass
class StateProposals:
    """The proposal id of every point of both states (start (n,), end (m,), -1 = none), the pairs of
    association.associate between them and the rule's options; n_decided: what `decided` last did."""

    start: np.ndarray
    end: np.ndarray
    pairs: list[tuple[int, int, float]]
    config: ProposalVoteConfig
    seed: int = 0
    n_decided: tuple[int, int] = (0, 0)

    def decided(self, ps, ns, qe, ne, fits_s, fits_e, motions, tau) -> tuple[np.ndarray, np.ndarray]:
        """(n,), (m,): the label the proposals give each point that several motions explain (-1 = none);
        the arguments are part_labels.assign_labels' points, normals, motions and tau, and its fits (n, L)
        and (m, L)."""
        lab_s, lab_e = pair_labels(self.start, self.end, self.pairs, ps, ns, qe, ne, motions, tau, self.config,
                                   self.seed)
        moved_s, moved_e = only_parts(fits_s), only_parts(fits_e)
        str_s, str_e = straddling(lab_s, lab_e, self.pairs, moved_share(self.start, moved_s, len(lab_s)),
                                  moved_share(self.end, moved_e, len(lab_e)), self.config.max_moved)
        r = self.config.keep_off * tau
        out = decide(self.start, lab_s, fits_s), decide(self.end, lab_e, fits_e)
        out[0][near_moved(self.start, ps, moved_s, str_s, r)] = -1
        out[1][near_moved(self.end, qe, moved_e, str_e, r)] = -1
        self.n_decided = tuple(int((d >= 0).sum()) for d in out)
        return out


def state_proposals(states, data, cfg: ProposalVoteConfig, seed: int = 0) -> StateProposals:
    """StateProposals of both states: states (start, end) CaptureStates, data (start, end) reconstruct
    StateData (pixel samples, images, Gaussians)."""
    props = [gaussian_proposals(state, d.samples, d.pixel_to_gauss, d.g.points, d.g.colors, d.images, cfg, seed)
             for state, d in zip(states, data)]
    pairs = associate(props[0], data[0].g.points, props[1], data[1].g.points, seed=seed)
    return StateProposals(props[0].labels, props[1].labels, pairs, cfg, seed)
