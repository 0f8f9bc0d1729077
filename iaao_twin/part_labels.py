"""Part labels per point of both states, from the part motions found by moving_parts.

A point that exactly one motion explains (it lands on the other state's surface, normals agreeing, under
that motion) takes that label. A moving part's fit must be mutual: where the point it lands on is
explained by one other motion alone, it is a coincidence and does not count (a drawer's side wall, seen
only when open, landed on the body's slot face under another drawer's slide: a stripe of that drawer's
label across the wall cut its mesh in two, and the rear piece was dropped). Where the base alone seems to
explain a point on a surface along a part's slide (which the slide maps onto itself), but the point lands
on one the slide explains too and the slide puts it where the other state saw no free space, the slide
explains it as well (`_slid_along`): a drawer's side wall slides along itself, and the body hides where its
slid place would be seen. The spread below decides those points first; then they count as explained by the
motion they took, and the rest are spread again (`_spread_slid`). The others (explained by several
motions, e.g. a wall a drawer slides along, or by none, e.g. a drawer's inside seen only when it is open)
take the label of the nearest explained point along the observed surface, among the labels
still allowed for them:

- the surface graph joins Gaussians whose pixels are neighbours in some view with no depth jump between
  them, so a label spreads over one rigid body's connected surface and not across the gap to another
  part (a k-nearest-neighbour vote put an open drawer's inside on the cabinet above it);
- only the core of each explained region spreads: explained points at the rim of a region are often
  coincidences (a drawer's side wall near the cabinet's frame fits the base's motion), so the sources are
  eroded a few rings, and explained points cut off from their label's main region are dropped;
- the points the graph does not reach take the vote of their nearest sources and of the points those
  reached, not of the explained points that the erosion or pruning dropped: those keep their own label
  but do not lend it. At 512 px with depth noise most Gaussians have no graph edge, and a fridge's floor,
  seen only past its open doors, took its doors' labels from the scattered coincidences on it (a turn
  about a vertical axis maps a floor onto itself): 10,263 of its points in the upper door's mesh, CD-m
  152.7; 2,827 and 0.09 with these voters. A point none of whose k nearest votes for a label it may take
  stays with the base where it may, else takes the allowed label of the nearest voter (along the graph
  where it joins them): the storage's lower drawer's side wall, seen only open (the base ruled out), and
  the body's points beside it voting the base, took the lowest allowed label, its top drawer's;
- two points that several motions explain are not joined across a colour edge (`delta_e` CIELAB units
  apart): their motions cannot tell them apart, their colours can (41083's door CD-m 2.26 -> 0.16 without
  those edges; a blade sliding along itself in a handle of another colour); a point one motion explains
  keeps its edges, so a handle of another colour stays joined to its drawer (cutting those too gave the
  built-in storage CD-m 17.2 for 0.79);
- a point no motion explains may only take a label whose motion carries it somewhere the other state's
  cameras did not see through (visibility), else it is left out (-1);
- a smooth patch of points no motion explains (graph edges whose normals agree within `patch_cos`) is
  one piece of surface: its points that took a moving part's label take the moving label most of them
  reached, where that is allowed. Two labels spreading into one plane from different sides meet somewhere
  in its middle (the cabinet's open door's inside, unseen at the start, took the drawer's label near the
  hinge on 1,305 points, a sheet in the drawer's mesh; 242 after the vote). The base's points neither
  vote nor change: under depth noise smoothed normals chain a patch across a fridge's hinge crease, and
  letting the base's points follow moved 20,000 of its static points onto its doors.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix, diags
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from . import neighbours
from .gaussians import PixelSamples, StateImages
from .joints import rotation_angle_deg, transform_points
from .moving_parts import visibility_votes
from .part_motion import matched


def surface_graph(samples: PixelSamples, pixel_to_gauss: np.ndarray, points: np.ndarray,
                  image_shape: tuple[int, int, int], max_edge: float, max_views: int = 32,
                  max_px: int = 256) -> csr_matrix:
    """(n, n) symmetric sparse graph over the n Gaussians `points` (n, 3) of one state.

    Two Gaussians are joined when pixels of theirs are 8-neighbours in a view and the pixels' 3D points
    are closer than max_edge (depth jumps were already dropped by the back-projection). Weights are the
    distances between the Gaussians. At most max_views evenly spaced views, on a pixel grid of at most
    max_px per side, are used: connectivity needs no more, and 64 views at 512 px would cost seconds.
    samples : the state's pixel samples; pixel_to_gauss (n_samples,) their Gaussian (-1 = none);
    image_shape (V, H, W).
    """
    V, H, W = image_shape
    stride = max(1, int(np.ceil(max(H, W) / max_px)))
    views = np.unique(np.linspace(0, V - 1, min(V, max_views)).round().astype(int))
    col, row = samples.pixel % W, samples.pixel // W
    used = np.zeros(V, dtype=bool)
    used[views] = True
    keep = used[samples.view] & (col % stride == 0) & (row % stride == 0) & (pixel_to_gauss >= 0)
    idx = np.flatnonzero(keep)
    Hs, Ws = (H + stride - 1) // stride, (W + stride - 1) // stride
    vpos = np.searchsorted(views, samples.view[idx])
    cs, rs = col[idx] // stride, row[idx] // stride
    key = (vpos.astype(np.int64) * Hs + rs) * Ws + cs
    lut = np.full(len(views) * Hs * Ws, -1, dtype=np.int64)
    lut[key] = idx
    lo_all, hi_all = [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        ok = (rs + dr < Hs) & (cs + dc >= 0) & (cs + dc < Ws)
        s = idx[ok]
        t = lut[key[ok] + dr * Ws + dc]
        s, t = s[t >= 0], t[t >= 0]
        near = np.linalg.norm(samples.points[s] - samples.points[t], axis=1) < max_edge * np.hypot(dr, dc)
        a, b = pixel_to_gauss[s[near]], pixel_to_gauss[t[near]]
        lo_all.append(np.minimum(a, b)[a != b])
        hi_all.append(np.maximum(a, b)[a != b])
    n = len(points)
    # sort and drop repeats: np.unique's hashing (numpy 2.4) took seconds on these millions of pairs
    pair = np.sort(np.concatenate(lo_all).astype(np.int64) * n + np.concatenate(hi_all))
    pair = pair[np.r_[True, pair[1:] != pair[:-1]]] if len(pair) else pair
    lo, hi = pair // n, pair % n
    w = np.linalg.norm(points[lo] - points[hi], axis=1) + 1e-9
    return coo_matrix((np.r_[w, w], (np.r_[lo, hi], np.r_[hi, lo])), shape=(n, n)).tocsr()


def assign_labels(ps: np.ndarray, ns: np.ndarray, qe: np.ndarray, ne: np.ndarray, motions: list[np.ndarray],
                  tau: float, graphs: tuple[csr_matrix, csr_matrix] | None = None,
                  visibility: tuple[StateImages, StateImages, np.ndarray, float] | None = None,
                  k: int = 8, colors: tuple[np.ndarray, np.ndarray] | None = None,
                  delta_e: float = 20.0, proposals=None) -> tuple[np.ndarray, np.ndarray]:
    """Label every point of both states with the motion that explains it (see the module docstring).

    ps, ns : (n, 3) start points and normals; qe, ne : (m, 3) end points and normals in the start world.
    motions : list of (4, 4) start -> end motions in the start world, index 0 = the base (identity).
    graphs : (start, end) surface graphs (surface_graph); without them the unexplained take the vote of
    their k nearest explained points; with them, points the graph does not reach take the vote of their k
    nearest sources and points the sources reached.
    visibility : (start images, end images, T_end_from_start (4, 4) world to world, margin).
    colors : (start (n, 3), end (m, 3)) the points' colours in [0, 1], for the graphs' colour edges.
    proposals : a proposal_vote.StateProposals: the points that the base's motion and others explain take
    their proposal's label where it is one of theirs, and count as explained.
    Returns (labels_start (n,), labels_end (m,)), -1 = no label allowed.
    """
    inv = [np.linalg.inv(T) for T in motions]
    tree_s, tree_e = cKDTree(ps), cKDTree(qe)
    fits_s = _fits(ps, ns, tree_e, ne, motions, tau)
    fits_e = _fits(qe, ne, tree_s, ns, inv, tau)
    fits_s, fits_e = _mutual(ps, fits_s, tree_e, fits_e, motions), _mutual(qe, fits_e, tree_s, fits_s, inv)
    possible_s = possible_e = None
    slid_s, slid_e = fits_s, fits_e
    if visibility is not None:
        obs_s, obs_e, T_es, margin = visibility
        slid_s, slid_e = (_slid_along(ps, ns, fits_s, tree_e, fits_e, motions, T_es, obs_e, margin),
                          _slid_along(qe, ne, fits_e, tree_s, fits_s, inv, np.eye(4), obs_s, margin))
        possible_s = _possible(ps, slid_s, [T_es @ T for T in motions], obs_e, margin)
        possible_e = _possible(qe, slid_e, inv, obs_s, margin)
    decided = (None, None) if proposals is None else proposals.decided(ps, ns, qe, ne, slid_s, slid_e, motions, tau)
    out = []
    for i, (P, N, fits, slid, possible) in enumerate(((ps, ns, fits_s, slid_s, possible_s),
                                                     (qe, ne, fits_e, slid_e, possible_e))):
        g = None if graphs is None else graphs[i]
        c = None if colors is None else colors[i]
        out.append(_spread_slid(P, N, fits, slid, possible, decided[i], g, c, k, delta_e))
    return out[0], out[1]


def _spread_slid(P: np.ndarray, N: np.ndarray, fits: np.ndarray, slid: np.ndarray, possible: np.ndarray | None,
                 decided: np.ndarray | None, g: csr_matrix | None, colors: np.ndarray | None, k: int,
                 delta_e: float) -> np.ndarray:
    """(n,) labels by `_spread` from the fits `slid` (n, L): `fits` with the slides' added where they map a
    surface onto itself (`_slid_along`). Those points, decided by the spread, then count as explained by the
    motion they took, and the others are spread again: the base's along a drawer's slide still hold a door's
    label off the body by its hinge (45940 with depth noise: without the second spread 589 body points went
    to a door, its pivot 0.028 units off). What the slides took the first time stays theirs: the points given the
    base by mistake, made its sources, would take a drawer's back (20411 with depth noise, CD-m 0.97 -> 1.81).
    """
    lab = _spread(P, N, slid, possible, decided, g, colors, k, delta_e)
    again = (slid != fits).any(1) & (lab >= 0)
    if not again.any():
        return lab
    slides = np.flatnonzero((slid != fits).any(0))
    first, slid = lab, slid.copy()
    slid[again] = False
    slid[again, lab[again]] = True
    lab = _spread(P, N, slid, possible, decided, g, colors, k, delta_e)
    return np.where(np.isin(first, slides), first, lab)


def _spread(P: np.ndarray, N: np.ndarray, fits: np.ndarray, possible: np.ndarray | None, decided: np.ndarray | None,
            g: csr_matrix | None, colors: np.ndarray | None, k: int, delta_e: float) -> np.ndarray:
    """(n,) labels of one state's points P, normals N (n, 3) from their fits (n, L) (see assign_labels):
    one motion's points take it, the proposals' decided (n,) (>= 0) theirs, the rest spread over the graph g
    (or the k nearest without it) among their allowed labels; possible (n, L) the labels allowed the points
    no motion explains (None: all)."""
    allowed = np.where(fits.any(1, keepdims=True), fits, True if possible is None else possible)
    lab = np.where(fits.sum(1) == 1, np.argmax(fits, 1), -1)
    if decided is not None:
        lab = np.where(decided >= 0, decided, lab)
    if g is None:
        return _vote(P, lab, allowed, k, fill_base=possible is None)
    if colors is not None:
        g = _cut_colour_edges(g, colors, fits.sum(1) > 1, delta_e)
    # per label, the graph over the points allowed that label (an explained point is allowed its own): its
    # components prune the sources, its paths carry them
    within = [_restrict(g, allowed[:, label]) for label in range(allowed.shape[1])]
    sources = _prune(within, _erode(g, lab))
    reached = _patch_vote(g, N, np.where(lab >= 0, sources, _propagate(within, sources, allowed)), ~fits.any(1),
                          allowed)
    return np.where(lab >= 0, lab, _vote(P, reached, allowed, k, fill_base=possible is None, fill=lab < 0, graph=g))


def _fits(P: np.ndarray, Pn: np.ndarray, tree_other: cKDTree, Qn: np.ndarray, to_other: list[np.ndarray],
          tau: float) -> np.ndarray:
    """(n, L) bool: the (n, 3) points that each motion puts within tau of the other state's points (the
    tree's, normals Qn) with agreeing normals; without the normal test, the rims of a drawer fitted the
    cabinet's frame they pass."""
    return np.stack([matched(transform_points(T, P), Pn @ T[:3, :3].T, tree_other, Qn, tau, 0.5)
                     for T in to_other], 1)


def _mutual(P: np.ndarray, fits: np.ndarray, tree_other: cKDTree, fits_other: np.ndarray,
            to_other: list[np.ndarray]) -> np.ndarray:
    """(n, L) bool: fits without the moving parts' (labels >= 1) whose landing point, the other state's
    point nearest to P (n, 3) moved by to_other[l], fits one other motion only (fits_other (m, L)): a
    surface that lands on another part's under a foreign motion is a coincidence (the storage's lower
    drawer's side wall, seen only when open, landed on the body's slot face under the middle drawer's
    slide, a stripe across it that cut the wall's mesh in two)."""
    out = fits.copy()
    for label in range(1, fits.shape[1]):
        idx = np.flatnonzero(fits[:, label])
        if len(idx) == 0:
            continue
        _, j = neighbours.query(tree_other, transform_points(to_other[label], P[idx]))
        other = fits_other[j]
        out[idx[~other[:, label] & (other.sum(1) == 1)], label] = False
    return out


def _slid_along(P: np.ndarray, Pn: np.ndarray, fits: np.ndarray, tree_other: cKDTree, fits_other: np.ndarray,
                to_other: list[np.ndarray], T_obs: np.ndarray, other_obs: StateImages, margin: float,
                max_turn_deg: float = 1.0, max_cos: float = 0.3) -> np.ndarray:
    """(n, L) bool: fits, with a sliding part's added to the points the base alone explains where nothing
    tells the two apart. The part's motion is a slide (it turns by under max_turn_deg) and the point's
    surface runs along it (|normal . slide| <= max_cos), so the slide maps that surface onto itself; the
    point lands under the base's motion on a point (the other state's nearest, in the tree) that the slide
    explains too; and the slide puts it where the other state saw no free space. Seen where the base's
    motion puts it and unseen where the slide does, it could be either: an open drawer's side wall, landing
    on its own closed wall in the other state, whose continuation the body hides (20411 with depth noise:
    2,950 such start points, 2,406 of them the drawer's, most of its rear half labelled base), as much as
    the body's wall it runs along. Such points are left to the spreading below. Turns are left out: the
    surfaces a turn maps onto themselves are round about its axis, and what it maps onto others by chance
    (45940's body panels at a door's hinge, its front onto its side) moved a door's pivot by 0.024 units.
    P, Pn (n, 3) points and unit normals in the start world; to_other[l] maps them into the start world of
    the tree under motion l; T_obs maps the start world into the world of other_obs (the other state's
    images)."""
    out = fits.copy()
    for label in range(1, fits.shape[1]):
        T = to_other[label]
        length = np.linalg.norm(T[:3, 3])
        if rotation_angle_deg(T) > max_turn_deg or length == 0:
            continue
        slide = T[:3, 3] / length
        idx = np.flatnonzero(fits[:, 0] & ~fits[:, label] & (np.abs(Pn @ slide) <= max_cos))
        if len(idx) == 0:
            continue
        _, j = neighbours.query(tree_other, transform_points(to_other[0], P[idx]))
        idx = idx[fits_other[j, label]]
        if len(idx) == 0:
            continue
        free, occ = visibility_votes(transform_points(T_obs @ T, P[idx]), other_obs, margin)
        out[idx[~((free >= 2) & (free > occ))], label] = True
    return out


def _possible(points: np.ndarray, fits: np.ndarray, to_other: list[np.ndarray], other_obs: StateImages,
              margin: float) -> np.ndarray:
    """(n, L) bool: for points that fit no motion, the labels whose motion (to_other[l] maps this state's
    points into the other state's world) does not put them where the other state saw free space."""
    possible = np.ones(fits.shape, dtype=bool)
    none = np.flatnonzero(~fits.any(1))
    if len(none) == 0:
        return possible
    for label, T in enumerate(to_other):
        free, occ = visibility_votes(transform_points(T, points[none]), other_obs, margin)
        possible[none, label] = ~((free >= 2) & (free > occ))
    return possible


def _cut_colour_edges(graph: csr_matrix, colors: np.ndarray, ambiguous: np.ndarray,
                      delta_e: float) -> csr_matrix:
    """The (n, n) graph without its edges between two `ambiguous` (n,) bool points whose colours (n, 3) in
    [0, 1] differ by more than delta_e CIELAB units."""
    from skimage.color import rgb2lab

    lab = rgb2lab(np.asarray(colors, float).reshape(-1, 1, 3)).reshape(-1, 3)
    g = graph.tocoo()
    keep = ~(ambiguous[g.row] & ambiguous[g.col] & (np.linalg.norm(lab[g.row] - lab[g.col], axis=1) > delta_e))
    return coo_matrix((g.data[keep], (g.row[keep], g.col[keep])), shape=graph.shape).tocsr()


def _erode(graph: csr_matrix, lab: np.ndarray, rings: int = 5, frac: float = 0.75,
           keep: float = 0.25) -> np.ndarray:
    """(n,) labels with the rims of each labelled region peeled off: a point stays when at least `frac`
    of its graph neighbours carry its label; a label stops eroding before it keeps less than `keep` of its
    points (a thin part must keep a core)."""
    g = graph.copy()
    g.data[:] = 1.0
    deg = np.maximum(np.asarray(g.sum(1)).ravel(), 1)
    out = lab.copy()
    for label in range(int(lab.max()) + 1):
        mine = out == label
        n0 = mine.sum()
        for _ in range(rings):
            core = mine & (g @ mine.astype(float) >= frac * deg)
            if core.sum() < keep * n0:
                break
            mine = core
        out[(out == label) & ~mine] = -1
    return out


def _restrict(graph: csr_matrix, on: np.ndarray) -> csr_matrix:
    """The (n, n) graph with every edge touching a point outside the (n,) bool mask `on` removed."""
    d = diags(on.astype(float))
    return d @ graph @ d


def _prune(within: list[csr_matrix], lab: np.ndarray, frac: float = 0.2) -> np.ndarray:
    """(n,) labels without the labelled points cut off from their label's main region: those in
    components of within[label] (the graph over the points allowed that label) holding under `frac` of the
    largest one's labelled points."""
    out = lab.copy()
    for label, g in enumerate(within):
        mine = np.flatnonzero(lab == label)
        if len(mine) == 0:
            continue
        _, comp = connected_components(g, directed=False)
        count = np.bincount(comp[mine])
        out[mine[count[comp[mine]] < frac * count.max()]] = -1
    return out


def _propagate(within: list[csr_matrix], sources: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """(n,) the label of the nearest source along the graph among each point's allowed labels (n, L),
    travelling for each label only along within[label] (the graph over the points allowed it); -1 where
    no source is reachable."""
    n, L = allowed.shape
    dist = np.full((n, L), np.inf)
    for label, g in enumerate(within):
        src = np.flatnonzero(sources == label)
        if len(src):
            dist[:, label] = dijkstra(g, directed=False, indices=src, min_only=True)
    dist[~allowed] = np.inf
    best = np.argmin(dist, 1)
    return np.where(np.isfinite(dist[np.arange(n), best]), best, -1)


def _patch_vote(graph: csr_matrix, normals: np.ndarray, lab: np.ndarray, free: np.ndarray, allowed: np.ndarray,
                patch_cos: float = 0.9, min_points: int = 50) -> np.ndarray:
    """(n,) labels with the moving-part points of every smooth patch of the `free` (n,) bool points (those
    no motion explains) given the moving label (>= 1) most of them carry, where allowed (n, L). A patch: a
    component of the graph's edges between free points whose unit normals (n, 3) agree (cos > patch_cos),
    with at least min_points points. Points labelled 0 (the base) or -1 keep their label."""
    if not free.any():
        return lab
    g = graph.tocoo()
    keep = free[g.row] & free[g.col] & (np.einsum("ij,ij->i", normals[g.row], normals[g.col]) > patch_cos)
    n, L = allowed.shape
    _, comp = connected_components(coo_matrix((np.ones(keep.sum()), (g.row[keep], g.col[keep])), shape=(n, n)),
                                   directed=False)
    size = np.bincount(comp[free], minlength=comp.max() + 1)
    on = free & (lab >= 1)
    counts = np.zeros((comp.max() + 1, L), int)
    np.add.at(counts, (comp[on], lab[on]), 1)
    idx = np.flatnonzero(on & (size[comp] >= min_points))
    major = np.argmax(counts, 1)[comp[idx]]
    ok = allowed[idx, major]
    out = lab.copy()
    out[idx[ok]] = major[ok]
    return out


def _vote(points: np.ndarray, lab: np.ndarray, allowed: np.ndarray, k: int, fill_base: bool,
          fill: np.ndarray | None = None, graph: csr_matrix | None = None) -> np.ndarray:
    """Labels (n,) with the undecided (-1) filled by the vote of their k nearest decided points among
    their allowed labels (n, L); -1 when none is allowed, or 0 (the base) when fill_base. fill : (n,) bool,
    the undecided to fill (default all); the others stay -1. With no vote for an allowed label: the base
    where it is allowed, else the label of the nearest decided point among the allowed, along the (n, n)
    `graph` where it reaches one."""
    lab = lab.copy()
    todo = lab < 0 if fill is None else fill & (lab < 0)
    decided, und = np.flatnonzero(lab >= 0), np.flatnonzero(todo)
    if len(und) and len(decided):
        _, nb = neighbours.query(cKDTree(points[decided]), points[und], k=min(k, len(decided)))
        nb = nb.reshape(len(und), -1)
        votes = np.zeros((len(und), allowed.shape[1]))
        for j in range(nb.shape[1]):
            np.add.at(votes, (np.arange(len(und)), lab[decided[nb[:, j]]]), 1.0)
        ok = allowed[und]
        # no vote for an allowed label: the base where allowed, else the nearest voter's allowed label (the
        # lowest allowed index gave the storage's lower drawer's side wall, seen only open, to its top drawer)
        none = np.flatnonzero(ok.any(1) & ~(votes * ok).any(1) & ~ok[:, 0])
        if len(none):
            votes[none, _nearest_label(points, lab, und[none], ok[none], graph)] += 1.0
        votes = np.where(ok, votes + 1e-3, -1)  # ties and no votes: the allowed label first
        lab[und] = np.where(ok.any(1), np.argmax(votes, 1), -1)
    if fill_base:
        lab[todo & (lab < 0)] = 0
    return lab


def _nearest_label(points: np.ndarray, lab: np.ndarray, at: np.ndarray, allowed: np.ndarray,
                   graph: csr_matrix | None = None) -> np.ndarray:
    """(len(at),) for the points indexed `at`, the moving label (>= 1) among their allowed ones
    (len(at), L) whose labelled points (lab (n,)) come nearest: along the (n, n) graph where it joins
    them (a label the graph reaches beats one it does not), else in space (points (n, 3))."""
    dist = np.full(allowed.shape, np.inf)
    for label in range(1, allowed.shape[1]):
        mine = np.flatnonzero(lab == label)
        if len(mine):
            dist[:, label] = neighbours.query(cKDTree(points[mine]), points[at])[0]
            if graph is not None:
                along = dijkstra(graph, directed=False, indices=mine, min_only=True)[at]
                dist[:, label] = np.where(np.isfinite(along), along, dist[:, label] + 1e3)
    dist[~allowed] = np.inf
    return np.argmin(dist, 1)
