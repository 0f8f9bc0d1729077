"""Do a state's views line up? A check of the capture's camera and depth conventions.

Cameras in the wrong convention (OpenCV camera-to-world matrices, or world-to-camera ones, where DESIGN.md
asks for OpenGL camera-to-world) or depth in the wrong unit still load, back-project and fuse, and every
stage after that works on a cloud that is no object. So each state's views are tested against each other
before anything else: points back-projected from a view, projected into the views whose cameras stand
nearest, should land on what those views measured (`agreement`). When too few do, the usual mistakes are
undone one at a time, and a reading under which the views agree is named in the error, with its fix.

With gravity (reconstruct's default) the world must also be z up with the object on the ground: a capture
in a y-up world (most SfM and many renderers) lines up as well, but the ground, the base's closed bottom
and the drawers' floors would be put on one of its sides. No camera stands below the object's lowest points
when z is up and the object stands on the ground (`check_up`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cameras import GL_TO_CV, backproject, project
from .errors import UserError


@dataclass
class ViewCheckConfig:
    max_views: int = 16  # views sampled, evenly through the state
    neighbours: int = 2  # each sampled view is tested against the views whose cameras stand nearest
    max_points: int = 1500  # pixels per sampled view, on a regular grid
    rel_tol: float = 0.01  # a point lands on a view's surface within this share of its depth ...
    footprints: float = 2.0  # ... plus this many pixel footprints
    min_agreement: float = 0.5  # below it, other readings of the cameras and depth are tried
    gain: float = 2.0  # a reading is named when its agreement is this many times the given one's
    refuse_below: float = 0.2  # with no reading named, an agreement below this is refused, above it noted


# the readings tried, as (name, fix, pose map (V, 4, 4) -> (V, 4, 4), depth factor, intrinsics factor)
_READINGS = (
    ("when read as OpenCV camera-to-world matrices",
     "multiply every transform_matrix on the right by diag(1, -1, -1, 1) to get OpenGL camera-to-world",
     lambda T: T @ GL_TO_CV, 1.0, 1.0),
    ("when read as OpenGL world-to-camera matrices", "invert every transform_matrix",
     lambda T: np.linalg.inv(T), 1.0, 1.0),
    ("when read as OpenCV world-to-camera matrices",
     "invert every transform_matrix, then multiply it on the right by diag(1, -1, -1, 1)",
     lambda T: np.linalg.inv(T) @ GL_TO_CV, 1.0, 1.0),
    ("with the depth 1000 times smaller", "divide depth_unit_scale_factor by 1000", lambda T: T, 1e-3, 1.0),
    ("with the depth 1000 times larger", "multiply depth_unit_scale_factor by 1000", lambda T: T, 1e3, 1.0),
    # camera positions in centimetres beside depth in millimetres, or the reverse
    ("with the depth 10 times smaller", "divide depth_unit_scale_factor by 10", lambda T: T, 0.1, 1.0),
    ("with the depth 10 times larger", "multiply depth_unit_scale_factor by 10", lambda T: T, 10.0, 1.0),
    # images resized without their intrinsics
    ("with intrinsics for images twice as large", "halve fl_x, fl_y, cx and cy", lambda T: T, 1.0, 0.5),
    ("with intrinsics for images half as large", "double fl_x, fl_y, cx and cy", lambda T: T, 1.0, 2.0),
)

def agreement(depth_m: np.ndarray, mask: np.ndarray | None, K_cv: np.ndarray, T_world_cam_gl: np.ndarray,
              cfg: ViewCheckConfig = ViewCheckConfig()) -> float:
    """Share in [0, 1] of the points back-projected from sampled views that their nearest views confirm:
    projected there in front of the camera, inside the image, on a measured (and masked) pixel whose depth
    is theirs within rel_tol * depth + footprints pixel footprints.

    depth_m (V, H, W) metres along the viewing axis (0 = none); mask (V, H, W) bool or None;
    K_cv (3, 3); T_world_cam_gl (V, 4, 4) camera-to-world, OpenGL camera frame.
    """
    V, H, W = depth_m.shape
    centres = T_world_cam_gl[:, :3, 3]
    sampled = np.unique(np.linspace(0, V - 1, min(V, cfg.max_views)).round().astype(int))
    confirmed = total = 0
    for i in sampled:
        valid = depth_m[i] > 0
        if mask is not None:
            valid &= mask[i]
        n = int(valid.sum())
        if n == 0:
            continue
        stride = max(1, int(np.ceil(np.sqrt(n / cfg.max_points))))
        grid = np.zeros((H, W), bool)
        grid[::stride, ::stride] = True
        P, _ = backproject(depth_m[i], K_cv, T_world_cam_gl[i], valid & grid)
        dist = np.linalg.norm(centres - centres[i], axis=1)
        dist[i] = np.inf
        for j in np.argsort(dist)[:min(cfg.neighbours, V - 1)]:
            uv, z = project(P, K_cv, T_world_cam_gl[j])
            with np.errstate(invalid="ignore"):
                u, v = np.floor(uv[:, 0]), np.floor(uv[:, 1])
                inside = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
            ui, vi = u[inside].astype(int), v[inside].astype(int)
            d = depth_m[j][vi, ui]
            ok = d > 0
            if mask is not None:
                ok &= mask[j][vi, ui]
            tol = cfg.rel_tol * z[inside] + cfg.footprints * z[inside] / K_cv[0, 0]
            confirmed += int(np.count_nonzero(ok & (np.abs(z[inside] - d) < tol)))
            total += len(P)
    return confirmed / total if total else 1.0


def check_views(depth_m: np.ndarray, mask: np.ndarray | None, K_cv: np.ndarray, T_world_cam_gl: np.ndarray,
                state_name: str, cfg: ViewCheckConfig = ViewCheckConfig()) -> tuple[float, str | None]:
    """The state's view agreement, and a note when it is low but no other reading does better.

    Raises UserError naming the reading (and its fix) when the views agree under one of the usual
    mistakes (_READINGS) at least `gain` times as well and above min_agreement, and when no reading does and
    the agreement is below refuse_below. Arrays as in agreement.
    """
    given = agreement(depth_m, mask, K_cv, T_world_cam_gl, cfg)
    if given >= cfg.min_agreement:
        return given, None
    best, name, fix = max((agreement(depth_m * factor, mask, np.diag([f, f, 1.0]) @ K_cv, pose(T_world_cam_gl), cfg),
                           name, fix) for name, fix, pose, factor, f in _READINGS)
    if best >= cfg.min_agreement and best >= cfg.gain * given:
        raise UserError(f"state {state_name}: the views do not line up as given ({given:.0%} of sampled points "
                        f"seen again by the nearest views) but line up {name} ({best:.0%}); {fix} "
                        "(DESIGN.md: OpenGL camera-to-world, depth in millimetres with factor 0.001)")
    problem = (f"state {state_name}: only {given:.0%} of sampled points are seen again by the nearest of its "
               f"{len(depth_m)} views; check the camera poses (OpenGL camera-to-world), intrinsics and depth units "
               "(no other usual reading does better)")
    if given < cfg.refuse_below:
        raise UserError(problem)
    # 3 or 4 views far apart see little of the same surface: 0.35-0.91 on four real captures' views
    return given, problem + ", unless the views stand far apart"



# the world axes that may look up instead of +z, each with the turn (3, 3) that takes it onto +z
_UPS = (("+y", [[1, 0, 0], [0, 0, -1], [0, 1, 0]]), ("-y", [[1, 0, 0], [0, 0, 1], [0, -1, 0]]),
        ("+x", [[0, 0, -1], [0, 1, 0], [1, 0, 0]]), ("-x", [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]),
        ("-z", [[1, 0, 0], [0, -1, 0], [0, 0, -1]]))


def cameras_below(points: np.ndarray, T_world_cam_gl: np.ndarray, up=(0.0, 0.0, 1.0)) -> float:
    """Share of the cameras (T_world_cam_gl (V, 4, 4)) lower along `up` than the 0.5th percentile of the
    (n, 3) points' heights."""
    u = np.asarray(up, float)
    return float(np.mean(T_world_cam_gl[:, :3, 3] @ u < np.percentile(points @ u, 0.5)))


def check_up(points: np.ndarray, T_world_cam_gl: np.ndarray, state_name: str, max_below: float = 0.2) -> float:
    """cameras_below for world z; raises UserError above max_below, naming the world axis along which no
    more cameras stand below the object, and the turn that makes it z. Measured on the 178 states of the
    cached bench and test captures: 0 as they are, 0.33-0.50 turned to a y-up world, 0.81-1.00 upside down."""
    below = cameras_below(points, T_world_cam_gl)
    if below <= max_below:
        return below
    fits = [(cameras_below(points, T_world_cam_gl, np.asarray(R[2], float)), name, R) for name, R in _UPS]
    least, name, R = min(fits, key=lambda f: f[0])
    fix = (f"world {name} looks up ({least:.0%} of the cameras below along it): multiply every transform_matrix "
           f"of both states on the left by the turn {R} (as a 4x4 with translation 0) so that z is up"
           if least <= max_below else "turn the poses so that z is up")
    raise UserError(f"state {state_name}: {below:.0%} of the cameras stand below the object's lowest points, "
                    f"so world z is not up or the object is not on the ground (DESIGN.md: world z up); {fix}, "
                    "or pass --no-gravity for an object that does not stand on the ground")
