"""A slide found by pairing the wrong bands of a cylinder is shortened to the one that explains most."""

from __future__ import annotations

import numpy as np

from iaao_twin.moving_parts import MovingPart
from iaao_twin.reconstruct import _shortest_slides

VOXEL = 0.005


def _cylinder(r, z0, z1, step=VOXEL / 2):
    """Side wall points and outward normals of a cylinder about z, radius r, z0 <= z <= z1."""
    t = np.arange(0, 2 * np.pi, step / r)
    z = np.arange(z0, z1 + 1e-9, step)
    T, Z = np.meshgrid(t, z)
    n = np.stack([np.cos(T).ravel(), np.sin(T).ravel(), np.zeros(T.size)], 1)
    return np.c_[r * n[:, :2], Z.ravel()], n


def _disc(r, z, step=VOXEL / 2):
    g = np.arange(-r, r + 1e-9, step)
    X, Y = np.meshgrid(g, g)
    keep = X ** 2 + Y ** 2 <= r ** 2
    p = np.stack([X[keep], Y[keep], np.full(keep.sum(), z)], 1)
    return p, np.tile([0.0, 0.0, 1.0], (len(p), 1))


def _cap(rise):
    """A cap (side wall 0.5-0.7 and top, radius 5 cm) over a neck (radius 3 cm), the cap risen by rise."""
    side, ns = _cylinder(0.05, 0.5 + rise, 0.7 + rise)
    top, nt = _disc(0.05, 0.7 + rise)
    neck, nn = _cylinder(0.03, 0.3, 0.5 + rise)
    return np.concatenate([side, top, neck]), np.concatenate([ns, nt, nn]), len(side), len(top)


def test_a_rising_cap_gets_its_rise_not_the_band_pairing():
    rise = 0.05
    P, Pn, n_side, _ = _cap(0.0)
    Q, Qn, _, n_top = _cap(rise)
    # what change detection sees: at the start the cap's lowest band (the end shows the neck there), at
    # the end its top band and its top (the start saw empty space there); the rest is seen in both states
    moved_s = np.zeros(len(P), bool)
    moved_s[:n_side] = P[:n_side, 2] < 0.5 + rise - VOXEL
    moved_e = np.zeros(len(Q), bool)
    moved_e[:n_side] = Q[:n_side, 2] > 0.7 + VOXEL
    moved_e[n_side:n_side + n_top] = True
    # the pairing of the two bands: a slide by the cap's height plus its rise
    T = np.eye(4)
    T[2, 3] = 0.2 + rise
    band_s = np.flatnonzero(moved_s)
    band_e = np.flatnonzero(moved_e[:n_side])
    part = MovingPart(T.copy(), band_s, band_e, len(band_s) + len(band_e))
    _shortest_slides([part], P, Pn, Q, Qn, moved_s, moved_e, VOXEL)
    assert abs(part.T[2, 3] - rise) <= VOXEL
    np.testing.assert_allclose(part.T[:3, :3], np.eye(3))
    assert np.isin(np.flatnonzero(moved_e[n_side:n_side + n_top]) + n_side, part.idx_end).mean() > 0.9


def test_a_drawer_keeps_its_slide():
    """A box front and side walls sliding 0.2 along x: only its own slide lands its front on the front."""
    rng = np.random.default_rng(0)

    def drawer(dx):
        front = np.c_[np.full(4000, -0.2 + dx), rng.uniform(-0.2, 0.2, 4000), rng.uniform(0, 0.2, 4000)]
        side = np.c_[rng.uniform(-0.2, 0.2, 4000) + dx, np.full(4000, 0.2), rng.uniform(0, 0.2, 4000)]
        return np.concatenate([front, side]), np.concatenate([np.tile([-1.0, 0, 0], (4000, 1)),
                                                              np.tile([0, 1.0, 0], (4000, 1))])

    P, Pn = drawer(0.0)
    Q, Qn = drawer(-0.2)
    moved_s = np.zeros(len(P), bool)
    moved_s[:4000] = True
    moved_e = np.zeros(len(Q), bool)
    moved_e[:4000] = True
    T = np.eye(4)
    T[0, 3] = -0.2
    part = MovingPart(T.copy(), np.arange(4000), np.arange(4000), 8000)
    _shortest_slides([part], P, Pn, Q, Qn, moved_s, moved_e, VOXEL)
    np.testing.assert_allclose(part.T, T)
