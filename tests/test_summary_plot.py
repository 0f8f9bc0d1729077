"""summary.png: parts coloured, joints drawn, the end state mapped into the start frame."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from iaao_twin.joints import Joint, transform_points
from iaao_twin.summary_plot import _colors, write_summary


def _scene(seed=0):
    rng = np.random.default_rng(seed)
    body = rng.uniform((-0.3, -0.3, 0), (0.3, 0.3, 0.8), (3000, 3))
    door = rng.uniform((0.3, -0.3, 0), (0.32, 0.3, 0.8), (800, 3))
    j = Joint("door_0", "revolute", "base", "door", origin=(0.31, -0.3, 0), direction=(0, 0, 1),
              value_start=0.0, value_end=np.radians(60), limit=(0, 2), confidence=0.3)
    T = j.motion()
    P = np.concatenate([body, door])
    lab = np.r_[np.zeros(len(body), int), np.ones(len(door), int)]
    Q = np.concatenate([body, transform_points(T, door)])
    return P, lab, Q, lab.copy(), j


def _pixels_of(img, rgb, tol=20):
    return int(np.sum(np.all(np.abs(img[..., :3].astype(int) - rgb) < tol, axis=-1)))


def test_summary_shows_parts_and_joint(tmp_path):
    P, lp, Q, lq, j = _scene()
    G = np.eye(4)
    G[:3, 3] = (1.0, 0.0, 0.0)  # end -> start: the end-state points are 1 m off in their own frame
    Q_end = transform_points(np.linalg.inv(G), Q)
    write_summary(tmp_path / "s.png", P, lp, Q_end, lq, [j], G, ["base", "door"], pts_end_frame="end")
    write_summary(tmp_path / "n.png", P, lp, Q, lq, [], np.eye(4), ["base", "door"])
    a = np.array(Image.open(tmp_path / "s.png"))
    b = np.array(Image.open(tmp_path / "n.png"))
    assert a.shape[0] > 400 and a.shape[1] > 800
    blue, orange = (_colors(np.array([0, 1]))[:, :3] * 255).astype(int)
    for img in (a, b):
        assert _pixels_of(img, blue) > 2000 and _pixels_of(img, orange) > 200
    # the two panels agree when the mapping by global_motion is right
    half = a.shape[1] // 2
    assert abs(_pixels_of(a[:, :half], blue) - _pixels_of(a[:, half:], blue)) < 0.25 * _pixels_of(a, blue) / 2
    # the joint arrow and legend add dark pixels
    assert _pixels_of(a, (0, 0, 0), 60) > _pixels_of(b, (0, 0, 0), 60) + 200


def test_summary_rejects_mismatched_labels(tmp_path):
    P, lp, Q, lq, j = _scene()
    with pytest.raises(ValueError, match="labels"):
        write_summary(tmp_path / "s.png", P, lp[:-1], Q, lq, [j], np.eye(4), ["base", "door"])
    assert not (tmp_path / "s.png").exists()


def test_motion_text():
    from iaao_twin.summary_plot import _motion_text

    assert _motion_text(np.eye(4)) == ""
    G = Joint("g", "revolute", "w", "o", (0, 0, 0), (0, 0, 1), 0.0, np.radians(30)).motion()
    G[:3, 3] = (0.03, 0.04, 0)
    assert "30.0 deg, 0.050 m" in _motion_text(G)


def test_joint_text_flags_low_confidence():
    from iaao_twin.summary_plot import _joint_text

    *_, j = _scene()
    t = _joint_text(j)
    assert "revolute" in t and "60.0 deg" in t and "LOW CONFIDENCE" in t
    p = Joint("drawer_0", "prismatic", "base", "drawer", (0, 0, 0), (1, 0, 0), 0.0, 0.2, confidence=0.9)
    assert "0.200" in _joint_text(p) and "LOW" not in _joint_text(p)
