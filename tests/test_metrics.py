"""The paper's metrics on analytic cases with known answers, and against plain reference versions."""

import itertools

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from iaao_twin.evaluate import match_joints
from iaao_twin.joints import Joint
from iaao_twin.metrics import (allowed_missing, axis_angle_deg, axis_position, chamfer_distance, chamfer_points,
                               joint_errors, line_distance, maps_onto_itself, part_motion_error,
                               rotation_geodesic_deg)


def _rev(name, o, d, v0, v1):
    return Joint(name, "revolute", "base", name, o, d, v0, v1, (-3.2, 3.2))


def _pri(name, o, d, v0, v1):
    return Joint(name, "prismatic", "base", name, o, d, v0, v1, (-1.0, 1.0))


def test_axis_angle_known_and_sign_invariant():
    a = [1.0, 0.0, 0.0]
    b = [np.cos(np.radians(30)), np.sin(np.radians(30)), 0.0]
    assert axis_angle_deg(a, b) == pytest.approx(30.0, abs=1e-9)
    assert axis_angle_deg(a, -np.array(b)) == pytest.approx(30.0, abs=1e-9)
    assert axis_angle_deg([0, 0, 2.0], [0, 1.0, 0]) == pytest.approx(90.0, abs=1e-9)
    assert axis_angle_deg([0, 0, 1.0], [0, 0, -5.0]) == pytest.approx(0.0, abs=1e-12)
    # small angles stay accurate (arccos of a dot product would lose them)
    tiny = np.radians(1e-5)
    assert axis_angle_deg([1, 0, 0], [np.cos(tiny), np.sin(tiny), 0]) == pytest.approx(1e-5, rel=1e-6)
    with pytest.raises(ValueError):
        axis_angle_deg([0, 0, 0], [1, 0, 0])


def test_line_distance_skew_and_parallel():
    # x axis through the origin vs a y-parallel line at height h: distance h
    assert line_distance([0, 0, 0], [1, 0, 0], [5.0, -2.0, 0.3], [0, 1, 0]) == pytest.approx(0.3)
    assert axis_position([0, 0, 0], [1, 0, 0], [5.0, -2.0, 0.3], [0, 1, 0]) == pytest.approx(3.0)
    # the same line through different points: 0
    assert line_distance([0, 0, 1], [0, 0, 1], [0, 0, -4], [0, 0, -2]) == pytest.approx(0.0, abs=1e-12)
    # parallel lines: the point-to-line distance (the skew formula would give 0/0)
    assert line_distance([0, 0, 0], [0, 0, 1], [3, 4, 7], [0, 0, -1]) == pytest.approx(5.0)
    # intersecting, non-parallel lines: 0
    assert line_distance([1, 1, 1], [1, 0, 0], [1, 1, 1], [0, 1, 1]) == pytest.approx(0.0, abs=1e-12)


def test_line_distance_matches_brute_force_closest_points():
    rng = np.random.default_rng(3)
    for _ in range(20):
        o1, d1, o2, d2 = rng.normal(size=(4, 3))
        # closest points by least squares over the two line parameters
        A = np.stack([d1, -d2], 1)
        st, *_ = np.linalg.lstsq(A, o2 - o1, rcond=None)
        ref = np.linalg.norm(o1 + st[0] * d1 - (o2 + st[1] * d2))
        assert line_distance(o1, d1, o2, d2) == pytest.approx(ref, rel=1e-9, abs=1e-12)


def test_rotation_geodesic_known_and_against_arccos_formula():
    Rz = lambda deg: Rotation.from_euler("z", deg, degrees=True).as_matrix()
    assert rotation_geodesic_deg(Rz(10), Rz(25)) == pytest.approx(15.0, abs=1e-9)
    assert rotation_geodesic_deg(Rz(170), Rz(-170)) == pytest.approx(20.0, abs=1e-9)
    Rs = Rotation.random(20, random_state=4).as_matrix()
    for Rp, Rg in zip(Rs[:10], Rs[10:]):
        ref = np.degrees(np.arccos(np.clip((np.trace(Rp @ Rg.T) - 1) / 2, -1, 1)))
        assert rotation_geodesic_deg(Rp, Rg) == pytest.approx(ref, abs=1e-6)


def test_part_motion_revolute_and_prismatic():
    gt = _rev("door", [0, 0, 0], [0, 0, 1], 0.0, 0.6)
    assert part_motion_error(_rev("p", [1, 2, 0], [0, 0, 1], 0.1, 0.6), gt) == pytest.approx(np.degrees(0.1))
    # a flipped axis with a negated angle is the same motion
    assert part_motion_error(_rev("p", [0, 0, 0], [0, 0, -1], 0.0, -0.6), gt) == pytest.approx(0.0, abs=1e-9)
    # same angle about an axis tilted by 90 degrees: geodesic of Rz(a) vs Rx(a)
    Rp, Rg = (Rotation.from_rotvec(np.array(v) * 0.6).as_matrix() for v in ([1, 0, 0], [0, 0, 1]))
    assert part_motion_error(_rev("p", [0, 0, 0], [1, 0, 0], 0.0, 0.6), gt) == \
        pytest.approx(rotation_geodesic_deg(Rp, Rg))

    gtp = _pri("drawer", [0, 0, 0], [1, 0, 0], 0.0, 0.2)
    assert part_motion_error(_pri("p", [0, 0, 0], [1, 0, 0], 0.05, 0.3), gtp) == pytest.approx(0.05)
    assert part_motion_error(_pri("p", [0, 0, 0], [-1, 0, 0], 0.0, -0.2), gtp) == pytest.approx(0.0, abs=1e-12)
    assert part_motion_error(_pri("p", [0, 0, 0], [0, 1, 0], 0.0, 0.2), gtp) == pytest.approx(0.2 * np.sqrt(2))
    with pytest.raises(ValueError):
        part_motion_error(gt, gtp)


def test_joint_errors_axis_pos_only_for_revolute():
    e = joint_errors(_pri("p", [0, 0, 5], [1, 0, 0], 0, 0.2), _pri("g", [0, 0, 0], [1, 0, 0], 0, 0.2))
    assert e.axis_pos is None and e.axis_ang == pytest.approx(0) and e.cost == pytest.approx(0, abs=1e-12)
    tilt = np.radians(2.0)
    e = joint_errors(_rev("p", [0.01, 0, 0], [0, np.sin(tilt), np.cos(tilt)], 0, 1.0),
                     _rev("g", [0, 0, 0], [0, 0, 1], 0, 1.0))
    assert e.axis_ang == pytest.approx(2.0)
    assert e.axis_pos == pytest.approx(0.1)  # 1 cm off, perpendicular to both axes
    Rp = Rotation.from_rotvec(np.array([0, np.sin(tilt), np.cos(tilt)])).as_matrix()
    assert e.part_motion == pytest.approx(rotation_geodesic_deg(Rp, Rotation.from_rotvec([0, 0, 1.0]).as_matrix()))
    assert 0 < e.part_motion < 2.0  # tilting the axis by 2 degrees moves a 57-degree rotation by less


def test_chamfer_points_exact_and_against_brute_force():
    rng = np.random.default_rng(0)
    a = rng.uniform(size=(500, 3))
    d = 0.07
    # a copy shifted along z: every nearest neighbour is the shifted copy of itself when d is small
    # compared with the spacing, so each direction's mean squared distance is d^2
    sparse = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0), [0.0]), -1).reshape(-1, 3)
    assert chamfer_points(sparse, sparse + [0, 0, d]) == pytest.approx(1000 * 2 * d * d)
    b = rng.uniform(size=(300, 3)) + 0.2
    D = np.sum((a[:, None] - b[None]) ** 2, -1)
    ref = 1000 * (D.min(1).mean() + D.min(0).mean())
    assert chamfer_points(a, b) == pytest.approx(ref, rel=1e-9)
    with pytest.raises(ValueError):
        chamfer_points(np.zeros((0, 3)), a)


def _square(z: float, flip: bool = False) -> trimesh.Trimesh:
    v = np.array([[0, 0, z], [1, 0, z], [1, 1, z], [0, 1, z]], dtype=float)
    f = [[0, 1, 3], [1, 2, 3]] if flip else [[0, 1, 2], [0, 2, 3]]
    return trimesh.Trimesh(v, f, process=False)


def _floor(area: float, n: int = 10_000) -> float:
    """Expected x1000 mean squared distance from a surface point to the nearest of n uniform samples on a
    flat-ish surface of that area (Poisson points: E[rho^2] = area / (pi n)), one direction."""
    return 1000 * area / (np.pi * n)


def test_chamfer_meshes_known_answers():
    # identical meshes, same seed: exactly 0
    assert chamfer_distance(_square(0.0), _square(0.0)) == 0.0
    # two unit squares offset by d (triangulated differently, so the samples do not pair up):
    # 2 * d^2 * 1000 plus the finite-sampling floor of both directions
    for d in (0.0, 0.05, 0.1):
        cd = chamfer_distance(_square(0.0), _square(d, flip=True))
        assert cd == pytest.approx(2000 * d * d + 2 * _floor(1.0), abs=0.01)
    # a sphere vs a rotated concentric sphere of 1.1 x the radius: (0.1^2 + 0.1^2) * 1000 = 20 plus floors
    s1 = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    s2 = trimesh.creation.icosphere(subdivisions=5, radius=1.1)
    s2.apply_transform(trimesh.transformations.rotation_matrix(0.3, [1, 2, 3]))
    expected = 20.0 + _floor(4 * np.pi) + _floor(4 * np.pi * 1.21)
    assert chamfer_distance(s1, s2) == pytest.approx(expected, abs=0.1)
    # seeded: the same call repeats exactly
    assert chamfer_distance(s1, s2, seed=5) == chamfer_distance(s1, s2, seed=5)
    with pytest.raises(ValueError):
        chamfer_distance(trimesh.Trimesh(np.zeros((3, 3)), [[0, 1, 2]], process=False), s1)


def _brute_force_match(pred, gt):
    """The plain reference: every injective assignment of same-type joints, minimum summed cost."""
    best_total, best = 0.0, []
    for type_ in ("revolute", "prismatic"):
        pi = [i for i, j in enumerate(pred) if j.type == type_]
        gi = [i for i, j in enumerate(gt) if j.type == type_]
        k = min(len(pi), len(gi))
        cands = []
        for ps in itertools.permutations(pi, k):
            for gs in itertools.combinations(gi, k):
                cands.append((sum(joint_errors(pred[p], gt[g]).cost for p, g in zip(ps, gs)), list(zip(ps, gs))))
        if cands:
            c, pairs = min(cands, key=lambda t: t[0])
            best_total += c
            best += pairs
    return best_total, best


def test_matching_equals_brute_force_permutations():
    rng = np.random.default_rng(7)
    mk = lambda t, i: (_rev if t == "r" else _pri)(f"{t}{i}", rng.normal(size=3), rng.normal(size=3),
                                                   0.0, rng.uniform(0.1, 1.5))
    for trial in range(15):
        gt = [mk(t, i) for i, t in enumerate(rng.choice(["r", "p"], size=rng.integers(1, 5)))]
        pred = [mk(t, i) for i, t in enumerate(rng.choice(["r", "p"], size=rng.integers(0, 5)))]
        pairs, missing, extra = match_joints(pred, gt)
        total = sum(joint_errors(pred[p], gt[g]).cost for p, g in pairs)
        ref_total, ref_pairs = _brute_force_match(pred, gt)
        assert total == pytest.approx(ref_total, rel=1e-9, abs=1e-9)
        assert len(pairs) == len(ref_pairs)
        assert len(pairs) + len(missing) == len(gt) and len(pairs) + len(extra) == len(pred)


def test_matching_recovers_a_permutation_of_two_doors():
    gt = [_rev("left", [0, 0, 0], [0, 0, 1], 0, 1.0), _rev("right", [1, 0, 0], [0, 0, 1], 0, -0.8)]
    pred = [_rev("b", [1.001, 0, 0], [0, 0.01, 1], 0, -0.79), _rev("a", [0, 0.002, 0], [0, 0, 1], 0, 1.01)]
    pairs, missing, extra = match_joints(pred, gt)
    assert pairs == [(1, 0), (0, 1)] and missing == [] and extra == []


def test_a_turn_maps_a_wheel_onto_itself_but_not_a_box():
    wheel = trimesh.creation.cylinder(radius=0.1, height=0.05, sections=64,
                                      transform=trimesh.transformations.translation_matrix([0.3, 0.2, 0.1]))
    spin = Joint("spin", "revolute", "base", "wheel", [0.3, 0.2, 0.0], [0, 0, 1], 0.0, 1.3, (0, 7))
    assert maps_onto_itself(spin, wheel)
    # the same turn about an axis off the wheel's centre moves it, and so does a roll about its diameter
    assert not maps_onto_itself(Joint.from_dict({**spin.to_dict(), "axis": {"origin": [0.32, 0.2, 0.0],
                                                                            "direction": [0, 0, 1]}}), wheel)
    assert not maps_onto_itself(Joint.from_dict({**spin.to_dict(), "axis": {"origin": [0.3, 0.2, 0.1],
                                                                            "direction": [1, 0, 0]}}), wheel)
    box = trimesh.creation.box(extents=[0.2, 0.1, 0.05])
    turn = Joint("turn", "revolute", "base", "box", [0, 0, 0], [0, 0, 1], 0.0, 0.5, (0, 4))
    assert not maps_onto_itself(turn, box)
    # a box turned half round does map onto itself, and a slide along a long bar does not
    assert maps_onto_itself(Joint.from_dict({**turn.to_dict(), "value_end": np.pi}), box)
    bar = trimesh.creation.box(extents=[1.0, 0.05, 0.05])
    assert not maps_onto_itself(Joint("slide", "prismatic", "base", "bar", [0, 0, 0], [1, 0, 0], 0.0, 0.2,
                                      (0, 1)), bar)
    assert allowed_missing(spin, lambda: wheel, 1.0) == "symmetric"
    nudge = Joint.from_dict({**spin.to_dict(), "value_end": 0.05})
    assert allowed_missing(nudge, lambda: wheel, 1.0) == "small"
    assert allowed_missing(turn, lambda: box, 1.0) is None
