"""neighbours: NearGrid never rules out a place with a cloud point within its radius, and coarse_scores
(which asks the KD-tree only about the places NearGrid keeps) counts what a plain KD-tree count gives."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from iaao_twin import neighbours, part_motion
from iaao_twin.part_motion import rotations_about


def _brute_scores(hyps, P, Pn, tree, Qn, tau):
    out = []
    for T in hyps:
        d, j = tree.query(P @ T[:3, :3].T + T[:3, 3], distance_upper_bound=tau)
        ok = np.isfinite(d)
        cos = np.einsum("nc,nc->n", Qn[np.where(ok, j, 0)], Pn @ T[:3, :3].T)
        out.append(int(np.count_nonzero(ok & (cos > 0.5))))
    return np.array(out)


@pytest.mark.parametrize("offset", [0.0, 1e5])  # 100 km from the origin: float32 cells must not lose points
def test_near_grid_keeps_every_place_with_a_point_within_the_radius(offset):
    rng = np.random.default_rng(0)
    cloud = rng.random((2000, 3)) * [1.0, 0.5, 0.2] + offset
    radius = 0.02
    tree = cKDTree(cloud)
    # places at exactly the radius, just inside, and random ones
    u = rng.normal(size=(6000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    near = cloud[rng.integers(0, len(cloud), 6000)] + u * radius * rng.choice([0.999, 1.0], 6000)[:, None]
    places = np.concatenate([near, rng.random((20000, 3)) * 1.4 - 0.2 + offset])
    within = np.isfinite(tree.query(places, distance_upper_bound=radius * (1 + 1e-9))[0])
    for max_cells in (2 ** 24, 500):  # a grid too large for max_cells gets wider cells and stays exact
        grid = neighbours.NearGrid(cloud, radius, max_cells=max_cells)
        maybe = grid.maybe_moved(places, np.eye(4)[None])[:, 0]
        assert maybe[within].all()
        if max_cells > 500:
            assert grid.cell < 1.01 * radius and maybe[len(near):].mean() < 0.5
        else:
            assert grid.cell > 2 * radius
    assert within.sum() > 5000


def test_coarse_scores_equal_a_plain_kd_tree_count():
    rng = np.random.default_rng(1)
    Q = rng.random((3000, 3)) * [0.4, 0.3, 0.02]  # a plate
    Qn = np.tile([0.0, 0.0, 1.0], (len(Q), 1))
    P = Q[rng.choice(len(Q), 400, replace=False)]
    Pn = Qn[:400]
    hyps = list(rotations_about(np.array([0.0, 1.0, 0.0]), np.zeros(3), np.deg2rad(np.arange(-180, 180, 3.0))))
    hyps += [np.eye(4)]
    tree = cKDTree(Q)
    got = part_motion.coarse_scores(hyps, P, Pn, tree, Qn, 0.01)
    want = _brute_scores(hyps, P, Pn, tree, Qn, 0.01)
    np.testing.assert_array_equal(got, want)
    assert got[-1] == 400 and got[:-1].max() > 0 and (got == 0).sum() > 10
