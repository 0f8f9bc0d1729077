"""Camera placement: seeded views on the upper hemisphere around an object's bounding box.

Directions are spread evenly (a Fibonacci spiral over the spherical band between ELEVATION_RANGE_DEG,
uniform in area) with a seeded azimuth offset and a small seeded jitter, so two states get different but
equally good camera sets. Every camera looks at the box centre from the distance at which the box's
bounding sphere just fits the field of view, so the object fills most of the image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from iaao_twin.cameras import intrinsics_matrix, look_at_gl

ELEVATION_RANGE_DEG = (12.0, 72.0)  # above the horizontal plane through the box centre
FIT_MARGIN = 1.03  # > 1: the bounding sphere's image stays a little inside the frame
JITTER_DEG = 4.0  # random perturbation of each direction, degrees


@dataclass
class Rig:
    K_cv: np.ndarray  # (3, 3)
    poses: list[np.ndarray]  # (4, 4) T_world_cam_gl each
    distance: float  # camera-to-centre distance, world units
    near: float
    far: float


def intrinsics_for(resolution: int, fov_deg: float) -> np.ndarray:
    """(3, 3) K_cv of a square image with the given vertical (= horizontal) field of view."""
    f = resolution / 2.0 / np.tan(np.deg2rad(fov_deg) / 2.0)
    return intrinsics_matrix(f, f, resolution / 2.0, resolution / 2.0)


def hemisphere_directions(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) unit vectors from the centre towards the cameras, z >= sin(min elevation)."""
    lo, hi = np.sin(np.deg2rad(ELEVATION_RANGE_DEG))
    k = np.arange(n) + 0.5
    z = hi - (hi - lo) * k / n  # uniform in z = uniform in area on the band
    az = rng.uniform(0, 2 * np.pi) + k * np.pi * (3.0 - np.sqrt(5.0))  # golden angle
    r = np.sqrt(1.0 - z**2)
    d = np.stack([r * np.cos(az), r * np.sin(az), z], axis=1)
    d += rng.normal(scale=np.deg2rad(JITTER_DEG), size=d.shape)
    d[:, 2] = np.clip(d[:, 2], lo * 0.5, None)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def make_rig(bbox_min: np.ndarray, bbox_max: np.ndarray, n_views: int, resolution: int, fov_deg: float,
             rng: np.random.Generator) -> Rig:
    """Cameras around the box [bbox_min, bbox_max] (each (3,), world frame)."""
    centre = (np.asarray(bbox_min) + np.asarray(bbox_max)) / 2.0
    radius = float(np.linalg.norm(np.asarray(bbox_max) - np.asarray(bbox_min)) / 2.0)
    radius = max(radius, 1e-3)
    dist = radius / np.sin(np.deg2rad(fov_deg) / 2.0) * FIT_MARGIN
    poses = [look_at_gl(centre + dist * d, centre) for d in hemisphere_directions(n_views, rng)]
    near = max((dist - radius) * 0.5, 1e-4)
    far = (dist + radius) * 2.0
    return Rig(intrinsics_for(resolution, fov_deg), poses, dist, near, far)
