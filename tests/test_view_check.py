"""Tests of the views' agreement check (view_check) on a rendered capture and its convention mistakes."""

from __future__ import annotations

import numpy as np
import pytest

from iaao_twin import gaussians as gs
from iaao_twin import view_check
from iaao_twin.cameras import GL_TO_CV, backproject
from iaao_twin.capture_format import load_capture
from iaao_twin.errors import UserError
from test_recon_synthetic import make_capture


@pytest.fixture(scope="module")
def views(tmp_path_factory):
    """(depth_m, mask, K_cv, T_world_cam_gl) of the start state of a small rendered cabinet."""
    cap = tmp_path_factory.mktemp("vc") / "cabinet"
    make_capture(cap, "cabinet", views=12, res=96)
    im = gs.backproject_state(load_capture(cap).start)[1]
    return im.depth_m, im.mask, im.K_cv, im.T_world_cam_gl


def test_a_capture_in_the_conventions_agrees_and_passes(views):
    share, note = view_check.check_views(*views, "start")
    assert share > 0.8 and note is None


@pytest.mark.parametrize("mistake, named", [
    (lambda D, T: (D, T @ GL_TO_CV), "OpenCV camera-to-world"),
    (lambda D, T: (D, np.linalg.inv(T)), "OpenGL world-to-camera"),
    (lambda D, T: (D, np.linalg.inv(T @ GL_TO_CV)), "OpenCV world-to-camera"),
    (lambda D, T: (D * 1000.0, T), "divide depth_unit_scale_factor by 1000"),
    (lambda D, T: (D / 1000.0, T), "multiply depth_unit_scale_factor by 1000"),
    (lambda D, T: (D * 10.0, T), "divide depth_unit_scale_factor by 10"),
    (lambda D, T: (D / 10.0, T), "multiply depth_unit_scale_factor by 10"),
    ("K x 2", "halve fl_x, fl_y, cx and cy"),  # the images were halved, their intrinsics kept
    ("K / 2", "double fl_x, fl_y, cx and cy"),
])
def test_a_convention_mistake_is_named_with_its_fix(views, mistake, named):
    D, M, K, T = views
    if isinstance(mistake, str):
        D2, T2, K2 = D, T, np.diag([2.0, 2.0, 1.0] if mistake == "K x 2" else [0.5, 0.5, 1.0]) @ K
    else:
        (D2, T2), K2 = mistake(D, T), K
    assert view_check.agreement(D2, M, K2, T2) < view_check.ViewCheckConfig().min_agreement
    with pytest.raises(UserError, match=named):
        view_check.check_views(D2, M, K2, T2, "start")


def test_views_that_agree_under_no_reading_get_a_note(views):
    D, M, K, T = views
    rng = np.random.default_rng(0)
    shuffled = T[rng.permutation(len(T))]  # every depth image with another view's camera
    share, note = view_check.check_views(D, M, K, shuffled, "start")
    assert view_check.ViewCheckConfig().refuse_below < share < 0.5 and "check the camera poses" in note


def test_views_that_cannot_line_up_are_refused(views):
    D, M, K, T = views
    scrambled = D * np.random.default_rng(1).uniform(0.7, 1.3, D.shape).astype(np.float32)  # no surface
    with pytest.raises(UserError, match="check the camera poses"):
        view_check.check_views(scrambled, M, K, T, "start")


def test_cameras_below_the_object_mean_world_z_is_not_up(views):
    D, M, K, T = views
    P = np.concatenate([backproject(D[i], K, T[i], M[i])[0] for i in range(len(D))])
    assert view_check.check_up(P, T, "start") == 0.0
    turn = np.eye(4)
    turn[1:3, 1:3] = [[0.0, -1.0], [1.0, 0.0]]  # a quarter about x: the capture in a y-up world
    with pytest.raises(UserError, match="world z is not up") as e:
        view_check.check_up(P @ turn[:3, :3].T, turn @ T, "start")
    # the turn the error names takes the capture back to z up
    R = next(np.array(R, float) for name, R in view_check._UPS if f"world {name} looks up" in str(e.value))
    assert np.allclose(R @ turn[:3, :3], np.eye(3))
