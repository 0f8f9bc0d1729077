"""Part labels per point of both states, from the part motions found by moving_parts.

A point that exactly one motion explains (it lands on the other state's surface under that motion) takes
that label; the others take their neighbours' vote among the labels still allowed for them.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .gaussians import StateImages
from .joints import transform_points
from .moving_parts import visibility_votes


def assign_labels(ps: np.ndarray, qe: np.ndarray, motions: list[np.ndarray], seeds_s: dict[int, np.ndarray],
                  seeds_e: dict[int, np.ndarray], tau: float, k: int = 8,
                  visibility: tuple[StateImages, StateImages, np.ndarray, float] | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Label every point of both states with the motion that explains it.

    motions : list of (4, 4) start -> end motions in the start world, index 0 = the base (identity).
    seeds_s / seeds_e : label -> indices already known (the inliers of the part fits).
    A point that exactly one motion explains takes it; the others (explained by several, e.g. near a
    hinge, or by none, e.g. hidden in the other state) take the vote of their k nearest decided points.
    visibility : (start images, end images, T_end_from_start (4, 4) world to world, margin): when given, a
    point that no motion explains (seen in one state only, e.g. a drawer's inside) may only take a label
    whose motion carries it to a place the other state's cameras did not see through; a point no label
    can take is left out (-1). Without it, such points took their neighbours' vote, which put a drawer's
    inside on the base and the base's inside on the door, and their surfaces into the wrong part meshes.
    Returns (labels_start (n,), labels_end (m,)).
    """
    lab_s, lab_e, _, _ = assign_labels_backed(ps, qe, motions, seeds_s, seeds_e, tau, k, visibility)
    return lab_s, lab_e


def assign_labels_backed(ps: np.ndarray, qe: np.ndarray, motions: list[np.ndarray],
                         seeds_s: dict[int, np.ndarray], seeds_e: dict[int, np.ndarray], tau: float, k: int = 8,
                         visibility: tuple[StateImages, StateImages, np.ndarray, float] | None = None
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """assign_labels, plus per point whether its label is backed by evidence rather than by the vote alone.

    Backed: a seed, a point its label's motion explains (geometry), or a point no motion explains for which
    the visibility rule allows that one label only. The rest (no motion explains them and several labels
    are allowed, so the neighbours' vote chose) are uncertain: a wrong vote puts a whole surface (a drawer's
    inside) into the wrong part's mesh, a right one may be its only source (reconstruct's
    --mesh-backed-labels leaves them out of the meshes; measured mixed, off by default).
    Returns (labels_start (n,), labels_end (m,), backed_start (n,) bool, backed_end (m,) bool).
    """
    tree_q, tree_p = cKDTree(qe), cKDTree(ps)
    fits_s = np.stack([np.isfinite(tree_q.query(transform_points(T, ps), distance_upper_bound=tau)[0])
                       for T in motions], 1)
    fits_e = np.stack([np.isfinite(tree_p.query(transform_points(np.linalg.inv(T), qe),
                                                distance_upper_bound=tau)[0]) for T in motions], 1)
    possible_s = possible_e = None
    if visibility is not None:
        obs_s, obs_e, T_es, margin = visibility
        possible_s = _possible(ps, fits_s, [T_es @ T for T in motions], obs_e, margin)
        possible_e = _possible(qe, fits_e, [np.linalg.inv(T) for T in motions], obs_s, margin)
    lab_s = _vote(ps, fits_s, seeds_s, k, possible_s)
    lab_e = _vote(qe, fits_e, seeds_e, k, possible_e)
    return (lab_s, lab_e, _backed(lab_s, fits_s, seeds_s, possible_s),
            _backed(lab_e, fits_e, seeds_e, possible_e))


def _backed(lab: np.ndarray, fits: np.ndarray, seeds: dict[int, np.ndarray],
            possible: np.ndarray | None) -> np.ndarray:
    """(n,) bool: lab (n,) is a seed, fits its own motion (fits (n, L)), or is the one `possible` label."""
    n = len(lab)
    ok = lab >= 0
    own = np.zeros(n, dtype=bool)
    own[ok] = fits[np.flatnonzero(ok), lab[ok]]
    backed = own.copy()
    for idx in seeds.values():
        backed[idx] = True
    if possible is not None:
        none = ok & ~fits.any(1)
        backed |= none & (possible.sum(1) == 1)
    return backed & ok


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


def _vote(points: np.ndarray, fits: np.ndarray, seeds: dict[int, np.ndarray], k: int,
          possible: np.ndarray | None = None) -> np.ndarray:
    """Labels from unique fits and seeds, the undecided filled by k-nearest-neighbour votes among the
    labels they fit (or, when they fit none, among the `possible` labels (n, L); -1 when none is)."""
    n, L = fits.shape
    lab = np.full(n, -1)
    one = fits.sum(1) == 1
    lab[one] = np.argmax(fits[one], 1)
    for label, idx in seeds.items():
        lab[idx] = label
    decided = np.flatnonzero(lab >= 0)
    und = np.flatnonzero(lab < 0)
    if len(und) and len(decided):
        _, nb = cKDTree(points[decided]).query(points[und], k=min(k, len(decided)))
        nb = nb.reshape(len(und), -1)
        votes = np.zeros((len(und), L))
        for j in range(nb.shape[1]):
            np.add.at(votes, (np.arange(len(und)), lab[decided[nb[:, j]]]), 1.0)
        allowed = np.where(fits[und].any(1, keepdims=True), fits[und], True if possible is None else possible[und])
        votes = np.where(allowed, votes + 1e-3, -1)  # ties and no votes: the allowed label first
        lab[und] = np.where(allowed.any(1), np.argmax(votes, 1), -1)
    if possible is None:
        lab[lab < 0] = 0
    return lab
