"""Proposals deciding the points that several motions explain (proposal_vote, in part_labels)."""

import numpy as np

from iaao_twin import part_labels
from iaao_twin.proposal_vote import ProposalVoteConfig, StateProposals, decide, pair_labels

TAU = 0.015


def _plate(x0, x1, y0, y1, step=0.01):
    x, y = np.meshgrid(np.arange(x0, x1 + 1e-9, step), np.arange(y0, y1 + 1e-9, step), indexing="ij")
    P = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]
    return P, np.tile([0.0, 0.0, 1.0], (len(P), 1))


def _slide(dx):
    T = np.eye(4)
    T[0, 3] = dx
    return T


def _scene():
    """A rod along x sliding 0.4 along itself, beside a static plate that runs along its far stretch."""
    rod, rod_n = _plate(0.0, 1.0, -0.01, 0.01)
    body, body_n = _plate(0.4, 1.0, 0.05, 0.30)
    ps, ns = np.r_[rod, body], np.r_[rod_n, body_n]
    qe, ne = np.r_[rod + [0.4, 0, 0], body], ns.copy()
    is_rod = np.r_[np.ones(len(rod), bool), np.zeros(len(body), bool)]
    return ps, ns, qe, ne, is_rod, [np.eye(4), _slide(0.4)]


def test_a_pair_takes_the_motion_that_carries_all_of_it_onto_its_partner():
    ps, ns, qe, ne, is_rod, motions = _scene()
    prop = np.where(is_rod, 0, 1)
    # staying put carries the rod's overlap (0.6 of it) onto its partner, the slide all of it; the plate
    # the other way round
    lab_s, lab_e = pair_labels(prop, prop, [(0, 0, 1.0), (1, 1, 1.0)], ps, ns, qe, ne, motions, TAU,
                               ProposalVoteConfig())
    assert lab_s.tolist() == [1, 0] and lab_e.tolist() == [1, 0]
    # paired the wrong way round, no motion carries a proposal onto its partner: nothing is decided
    lab_s, lab_e = pair_labels(prop, prop, [(0, 1, 1.0), (1, 0, 1.0)], ps, ns, qe, ne, motions, TAU,
                               ProposalVoteConfig())
    assert lab_s.tolist() == [-1, -1] and lab_e.tolist() == [-1, -1]


def test_only_points_that_the_base_and_a_part_explain_are_decided_and_only_for_their_own_fits():
    prop = np.array([0, 0, 0, 0, -1])
    fits = np.array([[True, True], [True, False], [False, False], [True, True], [True, True]])
    out = decide(prop, np.array([1]), fits)
    assert out.tolist() == [1, -1, -1, 1, -1]
    # the proposal's label must be one of the point's fits; two parts without the base are left alone
    fits3 = np.array([[True, False, True], [True, True, False], [False, True, True], [True, True, True]])
    assert decide(np.zeros(4, int), np.array([1]), fits3).tolist() == [-1, 1, -1, 1]


def test_the_rods_stretch_along_itself_takes_the_rods_label_with_proposals():
    ps, ns, qe, ne, is_rod, motions = _scene()
    far = is_rod & (ps[:, 0] > 0.7)
    # without proposals the far stretch, which both motions explain, takes the vote of the plate beside it
    lab_s, _ = part_labels.assign_labels(ps, ns, qe, ne, motions, TAU)
    assert (lab_s[far] == 0).mean() > 0.9
    prop = np.where(is_rod, 0, 1)
    props = StateProposals(prop, prop, [(0, 0, 1.0), (1, 1, 1.0)], ProposalVoteConfig())
    lab_s, lab_e = part_labels.assign_labels(ps, ns, qe, ne, motions, TAU, proposals=props)
    assert (lab_s[is_rod] == 1).all() and (lab_s[~is_rod] == 0).all()
    assert (lab_e[is_rod] == 1).all() and (lab_e[~is_rod] == 0).all()
    assert props.n_decided[0] > 0


def test_the_mask_grid_is_finer_for_an_object_that_covers_little_of_the_image():
    from types import SimpleNamespace

    from iaao_twin.proposal_vote import work_size

    mask = np.zeros((2, 512, 512), bool)
    mask[:, 100:400, 100:400] = True  # a third of the image: the coarsest grid
    assert work_size(SimpleNamespace(mask=mask), np.arange(2), ProposalVoteConfig()) == 128
    mask[:] = False
    mask[:, 100:400, 240:270] = True  # a thin handle: 0.034 of the image
    assert 256 >= work_size(SimpleNamespace(mask=mask), np.arange(2), ProposalVoteConfig()) > 200
    mask[:] = False
    mask[:, 250:260, 250:260] = True
    assert work_size(SimpleNamespace(mask=mask), np.arange(2), ProposalVoteConfig()) == 256


def test_a_pair_that_straddles_a_part_and_the_body_leaves_the_points_by_the_parts_edge_alone():
    ps, ns, qe, ne, is_rod, motions = _scene()
    x_s, x_e = ps[:, 0], qe[:, 0]
    # one proposal holds the plate and the rod's near end (x < 0.42): staying put carries most of it onto its
    # partner, but the rod's stretch x < 0.4 only the slide explains, and the slide also puts the plate's
    # stretch x <= 0.6 (start) or x >= 0.8 (end) on the plate
    prop_s = np.where(~is_rod | (x_s < 0.42), 0, -1)
    prop_e = np.where(~is_rod | (x_e < 0.82), 0, -1)
    fits_s = np.c_[~is_rod | (x_s > 0.395), is_rod | (x_s < 0.605)]
    fits_e = np.c_[~is_rod | (x_e < 1.005), is_rod | (x_e > 0.795)]
    rod_bit = is_rod & (x_s > 0.395) & (x_s < 0.42)  # both explain it, within 2 tau of the moved stretch
    plate_bit = ~is_rod & (x_s < 0.605)  # both explain it, at least 0.04 from the rod
    for max_moved, rod_bit_decided in ((1.0, True), (ProposalVoteConfig().max_moved, False)):
        props = StateProposals(prop_s, prop_e, [(0, 0, 1.0)], ProposalVoteConfig(max_moved=max_moved))
        out_s, _ = props.decided(ps, ns, qe, ne, fits_s, fits_e, motions, TAU)
        assert (out_s[plate_bit] == 0).all()
        assert (out_s[rod_bit] == 0).all() if rod_bit_decided else (out_s[rod_bit] == -1).all()
        assert (out_s[is_rod & ~rod_bit] == -1).all()  # one motion explains them, or no proposal holds them
