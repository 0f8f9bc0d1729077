"""Tests of the capture loader's camera model: lens distortion undone as images are read, grey images."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from iaao_twin.capture_format import CaptureState, Frame, load_state
from iaao_twin.errors import UserError


def _state(tmp_path: Path, distortion=(0.0,) * 5) -> CaptureState:
    """A 128 x 128 state, focal 100, one frame (files written by the test that needs them)."""
    f = Frame(tmp_path / "rgb.png", tmp_path / "depth.png", None, np.eye(4))
    return CaptureState("start", tmp_path, 128, 128, 100.0, 100.0, 64.0, 64.0, 0.001, [f], tuple(distortion))


def test_lens_distortion_is_undone_as_images_are_read(tmp_path):
    st = _state(tmp_path, (-0.25, 0.05, 0.001, -0.002, 0.0))
    # the pinhole camera sees a point at pixel (110, 20); through the lens it lands elsewhere
    X = np.array([[(110 + 0.5 - 64) / 100, (20 + 0.5 - 64) / 100, 1.0]])
    K = st.K_cv.copy()
    K[:2, 2] -= 0.5  # OpenCV's pixel centres
    seen, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, np.array(st.distortion))
    u, v = np.round(seen.ravel()).astype(int)
    assert np.hypot(u - 110, v - 20) > 5
    depth = np.zeros((128, 128), np.uint16)
    depth[v - 1:v + 2, u - 1:u + 2] = 1500
    Image.fromarray(depth).save(st.frames[0].depth_path)
    d = st.load_depth_m(0)
    rows, cols = np.nonzero(d > 0)
    assert abs(cols.mean() - 110) < 1.5 and abs(rows.mean() - 20) < 1.5
    assert np.allclose(d[d > 0], 1.5)  # depth is sampled, never blended
    # without distortion the image is returned as it is
    assert np.array_equal(_state(tmp_path).load_depth_m(0) > 0, depth > 0)


def test_a_grey_rgb_image_reads_as_three_channels(tmp_path):
    st = _state(tmp_path)
    Image.fromarray(np.full((128, 128), 77, np.uint8)).save(st.frames[0].rgb_path)
    rgb = st.load_rgb(0)
    assert rgb.shape == (128, 128, 3) and (rgb == 77).all()


@pytest.mark.parametrize("kind", ["255", "0/1", "1-bit"])
def test_masks_read_as_255_0_1_or_1_bit(tmp_path, kind):
    st = _state(tmp_path)
    st.frames[0].mask_path = tmp_path / "mask.png"
    obj = np.zeros((128, 128), bool)
    obj[40:90, 30:70] = True
    img = {"255": Image.fromarray(obj.astype(np.uint8) * 255), "0/1": Image.fromarray(obj.astype(np.uint8)),
           "1-bit": Image.fromarray(obj).convert("1")}[kind]
    img.save(st.frames[0].mask_path)
    assert np.array_equal(st.load_mask(0), obj)


@pytest.mark.parametrize("edit, message", [
    ({"camera_model": "OPENCV_FISHEYE"}, "camera_model OPENCV_FISHEYE is not supported"),
    ({"k1": "strong"}, "must be numbers"),
])
def test_camera_models_and_coefficients_that_cannot_be_used_are_refused(tmp_path, edit, message):
    frames = [{"file_path": f"rgb/{i}.png", "depth_file_path": f"depth/{i}.png",
               "transform_matrix": np.eye(4).tolist()} for i in range(3)]
    tf = {"camera_model": "OPENCV", "w": 64, "h": 64, "fl_x": 50.0, "fl_y": 50.0, "cx": 32.0, "cy": 32.0,
          "frames": frames, **edit}
    (tmp_path / "transforms.json").write_text(json.dumps(tf))
    with pytest.raises(UserError, match=message):
        load_state(tmp_path, "start")
