"""The capture folder format (DESIGN.md): one loader and one saver, with validation.

CAPTURE/capture.json, CAPTURE/{start,end}/transforms.json (Nerfstudio-style) with rgb/, depth/ (uint16
PNG, millimetres, 0 = no measurement), optional mask/ (uint8 PNG, 255 = object). CAPTURE/gt/ is not read
here: reconstruction never looks at it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from .cameras import intrinsics_matrix, is_rigid
from .errors import UserError
from .fsutil import read_json, write_json

STATES = ("start", "end")
MIN_VIEWS = 3


@dataclass
class Frame:
    rgb_path: Path
    depth_path: Path
    mask_path: Path | None
    T_world_cam_gl: np.ndarray  # (4, 4) camera-to-world, OpenGL camera frame


@dataclass
class CaptureState:
    """One joint state: intrinsics shared by all its views, and its frames."""

    name: str
    root: Path
    w: int
    h: int
    fl_x: float
    fl_y: float
    cx: float
    cy: float
    depth_scale: float  # metres per depth-PNG unit (0.001 for millimetres)
    frames: list[Frame]
    # OpenCV lens distortion (k1, k2, p1, p2, k3); images are undistorted as they are read when any is not 0
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    _maps: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False, compare=False)

    @property
    def K_cv(self) -> np.ndarray:
        """(3, 3) intrinsics, pixel centres at +0.5."""
        return intrinsics_matrix(self.fl_x, self.fl_y, self.cx, self.cy)

    def load_rgb(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 (a grey image as three equal channels)."""
        rgb = _read_image(self.frames[i].rgb_path, self, "RGB")
        rgb = np.repeat(rgb[..., None], 3, axis=2) if rgb.ndim == 2 else rgb[..., :3]
        if rgb.shape[2] < 3:  # grey + alpha
            rgb = np.repeat(rgb[..., :1], 3, axis=2)
        return self._undistort(np.ascontiguousarray(rgb), nearest=False)

    def load_depth_m(self, i: int) -> np.ndarray:
        """(H, W) float32 metres; 0 = no measurement."""
        raw = _read_image(self.frames[i].depth_path, self, "depth")
        if raw.ndim != 2:
            raise UserError(f"depth image {self.frames[i].depth_path} is not single-channel; "
                            "write depth as a 16-bit grey PNG in millimetres")
        if raw.dtype == np.uint8 or raw.dtype == bool:  # 8 bits hold 0-255 mm: no object fits in them
            raise UserError(f"depth image {self.frames[i].depth_path} is {8 if raw.dtype == np.uint8 else 1}-bit; "
                            "write depth as a 16-bit grey PNG in millimetres")
        d = raw.astype(np.float32) * np.float32(self.depth_scale)
        d[~np.isfinite(d)] = 0
        return self._undistort(d, nearest=True)  # nearest: no depth mixed across an object's edge

    def load_mask(self, i: int) -> np.ndarray | None:
        """(H, W) bool object mask, or None when the capture has no masks."""
        p = self.frames[i].mask_path
        if p is None:
            return None
        m = _read_image(p, self, "mask")
        if m.ndim == 3:
            m = m[..., 0]
        # 255 = object; a 1-bit PNG (bool) or a 0/1 mask holds 1 for the object, and `> 127` lost it all
        obj = m if m.dtype == bool else m > (0 if m.max(initial=0) <= 1 else 127)
        return self._undistort(obj.astype(np.uint8), nearest=True) > 0

    def _undistort(self, img: np.ndarray, nearest: bool) -> np.ndarray:
        """img (H, W[, C]) resampled to the pinhole camera of K_cv (the same K, no distortion); as it is
        when the state has no distortion."""
        if not any(self.distortion):
            return img
        import cv2

        if self._maps is None:
            K = self.K_cv.copy()
            K[:2, 2] -= 0.5  # OpenCV's pixel centres are at integers, ours at +0.5
            self._maps = cv2.initUndistortRectifyMap(K, np.asarray(self.distortion), None, K, (self.w, self.h),
                                                     cv2.CV_32FC1)
        return cv2.remap(img, *self._maps, cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)


@dataclass
class Capture:
    root: Path
    meta: dict[str, Any]
    start: CaptureState
    end: CaptureState
    states: dict[str, CaptureState] = field(init=False)

    def __post_init__(self) -> None:
        self.states = {"start": self.start, "end": self.end}


def _read_image(path: Path, state: CaptureState, what: str) -> np.ndarray:
    if not path.is_file():
        raise UserError(f"{what} image {path} is missing; re-run capture or fix transforms.json")
    try:
        with Image.open(path) as im:
            arr = np.array(im)
    except Exception as e:  # PIL raises many types for corrupt files
        raise UserError(f"{what} image {path} cannot be read ({e}); replace the file") from e
    if arr.shape[:2] != (state.h, state.w):
        raise UserError(f"{what} image {path} is {arr.shape[1]}x{arr.shape[0]} but transforms.json says "
                        f"{state.w}x{state.h}; all images of a state must have the size of its intrinsics")
    return arr


def load_state(state_dir: Path, name: str) -> CaptureState:
    """Read and validate STATE/transforms.json (not the images: see validate_images)."""
    state_dir = Path(state_dir)
    tf_path = state_dir / "transforms.json"
    if not state_dir.is_dir():
        raise UserError(f"state folder {state_dir} is missing; a capture needs start/ and end/")
    tf = read_json(tf_path, "transforms file")
    try:
        w, h = int(tf["w"]), int(tf["h"])
        fl_x, fl_y, cx, cy = (float(tf[k]) for k in ("fl_x", "fl_y", "cx", "cy"))
        frames_raw = tf["frames"]
    except KeyError as e:
        raise UserError(f"{tf_path} lacks {e}; it needs w, h, fl_x, fl_y, cx, cy and frames") from e
    except (TypeError, ValueError) as e:
        raise UserError(f"{tf_path}: w, h, fl_x, fl_y, cx and cy must be numbers ({e})") from e
    if not isinstance(frames_raw, list):
        raise UserError(f"{tf_path}: frames must be a list of frame records")
    if w < 1 or h < 1:
        raise UserError(f"{tf_path}: w and h must be positive image sizes in pixels (got {w} x {h})")
    if not all(np.isfinite(v) and v > 0 for v in (fl_x, fl_y)):
        raise UserError(f"{tf_path}: fl_x and fl_y must be positive focal lengths in pixels (got {fl_x}, {fl_y})")
    if not (np.isfinite(cx) and np.isfinite(cy) and 0 <= cx <= w and 0 <= cy <= h):
        raise UserError(f"{tf_path}: the principal point cx, cy = {cx}, {cy} must lie in the {w} x {h} image "
                        "(pixels from its top-left corner)")
    model = str(tf.get("camera_model", "OPENCV"))
    if model not in ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE"):
        raise UserError(f"{tf_path}: camera_model {model} is not supported; undistort the images to a pinhole "
                        "camera, or give OPENCV with k1, k2, p1, p2 (and k3)")
    try:
        distortion = tuple(float(tf.get(k, 0.0)) for k in ("k1", "k2", "p1", "p2", "k3"))
    except (TypeError, ValueError) as e:
        raise UserError(f"{tf_path}: the distortion coefficients k1, k2, p1, p2, k3 must be numbers ({e})") from e
    if not all(np.isfinite(distortion)):
        raise UserError(f"{tf_path}: the distortion coefficients k1, k2, p1, p2, k3 must be finite")
    try:
        scale = float(tf.get("depth_unit_scale_factor", 0.001))
    except (TypeError, ValueError):
        scale = float("nan")
    if not (scale > 0 and np.isfinite(scale)):
        raise UserError(f"{tf_path}: depth_unit_scale_factor must be positive (0.001 for millimetres)")
    if len(frames_raw) < MIN_VIEWS:
        raise UserError(f"state {name} has {len(frames_raw)} views; at least {MIN_VIEWS} are needed")
    frames = []
    for j, fr in enumerate(frames_raw):
        try:
            T = np.asarray(fr["transform_matrix"], dtype=float)
            rgb, depth = fr["file_path"], fr["depth_file_path"]
        except (KeyError, TypeError, ValueError) as e:
            raise UserError(f"{tf_path} frame {j} lacks {e}; each frame needs file_path, "
                            "depth_file_path and transform_matrix") from e
        if not is_rigid(T):
            raise UserError(f"{tf_path} frame {j}: transform_matrix is not a rigid camera-to-world "
                            "matrix (orthonormal rotation, det +1, last row 0 0 0 1)")
        mask = fr.get("mask_path")
        frames.append(Frame(state_dir / rgb, state_dir / depth, None if mask is None else state_dir / mask, T))
    distinct = len(np.unique(np.round([f.T_world_cam_gl[:3].ravel() for f in frames], 6), axis=0))
    if distinct < MIN_VIEWS:
        raise UserError(f"state {name}: its {len(frames)} frames have {distinct} distinct transform_matrix; views "
                        f"from at least {MIN_VIEWS} camera poses are needed")
    return CaptureState(name, state_dir, w, h, fl_x, fl_y, cx, cy, scale, frames, distortion)


def validate_images(state: CaptureState) -> None:
    """Check every image of a state exists, has the right size, and that depth is not empty or broken."""
    any_depth = False
    for i in range(len(state.frames)):
        state.load_rgb(i)
        d = state.load_depth_m(i)
        any_depth |= bool(np.any(d > 0))
        state.load_mask(i)
    if not any_depth:
        raise empty_depth_error(state.name)


def empty_depth_error(state_name: str) -> UserError:
    """The error for a state whose depth images are all zero or invalid (validate_images, and
    gaussians.backproject_state, which reads every image of a reconstruction once)."""
    return UserError(f"state {state_name}: every depth image is zero or invalid; "
                     "depth must be 16-bit PNG in millimetres with 0 = no measurement")


def load_capture(root: Path, check_images: bool = True) -> Capture:
    """Load a capture folder; raises UserError naming the first problem found."""
    root = Path(root)
    if not root.is_dir():
        raise UserError(f"capture folder {root} not found")
    meta_path = root / "capture.json"
    meta = read_json(meta_path, "capture file") if meta_path.exists() else {}
    start, end = (load_state(root / s, s) for s in STATES)
    if (start.w, start.h) != (end.w, end.h):
        raise UserError(f"start images are {start.w}x{start.h} but end images are {end.w}x{end.h}; "
                        "both states must use one image size")
    if check_images:
        validate_images(start)
        validate_images(end)
    return Capture(root, meta, start, end)


def save_transforms(state_dir: Path, w: int, h: int, K_cv: np.ndarray, poses_world_cam_gl: list[np.ndarray],
                    with_masks: bool = True, depth_scale: float = 0.001) -> None:
    """Write STATE/transforms.json for frames named rgb/%04d.png, depth/%04d.png, mask/%04d.png."""
    frames = []
    for i, T in enumerate(poses_world_cam_gl):
        fr = {"file_path": f"rgb/{i:04d}.png", "depth_file_path": f"depth/{i:04d}.png",
              "transform_matrix": np.asarray(T, dtype=float).tolist()}
        if with_masks:
            fr["mask_path"] = f"mask/{i:04d}.png"
        frames.append(fr)
    write_json(Path(state_dir) / "transforms.json", {
        "camera_model": "OPENCV", "w": int(w), "h": int(h),
        "fl_x": float(K_cv[0, 0]), "fl_y": float(K_cv[1, 1]), "cx": float(K_cv[0, 2]), "cy": float(K_cv[1, 2]),
        "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
        "depth_unit_scale_factor": depth_scale, "frames": frames,
    })


def save_depth_png(path: Path, depth_m: np.ndarray, depth_scale: float = 0.001) -> None:
    """Write (H, W) metres as uint16 PNG in units of depth_scale; 0 / non-finite / out of range -> 0."""
    d = np.asarray(depth_m, dtype=np.float64) / depth_scale
    d = np.where(np.isfinite(d) & (d > 0) & (d < 65535), np.round(d), 0)
    Image.fromarray(d.astype(np.uint16)).save(path)
