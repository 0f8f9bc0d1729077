"""Joint records and their rigid motions, shared by gt.json, twin.json and the evaluation.

A joint is expressed in the world frame of the START state (DESIGN.md): unit axis direction, a point on
the axis, joint values at start and end (radians or object units), limits. The child's motion from start
to end is the rotation by (value_end - value_start) about the axis line, or the translation along it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from scipy.spatial.transform import Rotation

JointType = Literal["revolute", "prismatic"]


@dataclass
class Joint:
    name: str
    type: JointType
    parent: str
    child: str
    origin: np.ndarray  # (3,) a point on the axis, world frame at start
    direction: np.ndarray  # (3,) unit axis direction, world frame at start
    value_start: float
    value_end: float
    limit: tuple[float, float] | None = None  # None: continuous revolute
    label: str = ""
    residual: float | None = None
    confidence: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.origin = np.asarray(self.origin, dtype=float).reshape(3)
        d = np.asarray(self.direction, dtype=float).reshape(3)
        n = np.linalg.norm(d)
        if not np.isfinite(n):
            raise ValueError(f"joint {self.name}: axis direction is not finite")
        if n < 1e-9:
            raise ValueError(f"joint {self.name}: axis direction is zero")
        self.direction = d / n
        if self.type not in ("revolute", "prismatic"):
            raise ValueError(f"joint {self.name}: type must be revolute or prismatic, got {self.type!r}")

    def transform(self, delta: float) -> np.ndarray:
        """(4, 4) world-frame motion of the child for a joint change `delta` (rad or units)."""
        return joint_transform(self.type, self.origin, self.direction, delta)

    def motion(self) -> np.ndarray:
        """(4, 4) world-frame motion of the child from the start state to the end state."""
        return self.transform(self.value_end - self.value_start)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "name": self.name,
            "type": self.type,
            "parent": self.parent,
            "child": self.child,
            "axis": {"origin": self.origin.tolist(), "direction": self.direction.tolist()},
            "value_start": float(self.value_start),
            "value_end": float(self.value_end),
            "limit": None if self.limit is None else [float(self.limit[0]), float(self.limit[1])],
        }
        if self.label:
            d["label"] = self.label
        if self.residual is not None:
            d["residual"] = float(self.residual)
        if self.confidence is not None:
            d["confidence"] = float(self.confidence)
        d.update(self.extra)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Joint":
        known = {"name", "id", "type", "parent", "child", "axis", "value_start", "value_end", "limit",
                 "label", "residual", "confidence"}
        lim = d.get("limit")
        name = str(d.get("name", d.get("id")))
        values = [float(d["value_start"]), float(d["value_end"]), *np.asarray(d["axis"]["origin"], float).ravel()]
        if lim is not None:
            lim = (float(lim[0]), float(lim[1]))
            values += list(lim)
            if lim[0] > lim[1]:
                raise ValueError(f"joint {name}: limit {list(lim)} has its lower end above its upper end")
        if not np.all(np.isfinite(values)):
            raise ValueError(f"joint {name}: values, limit and axis origin must be finite numbers")
        return cls(
            name=name,
            type=d["type"],
            parent=str(d["parent"]),
            child=str(d["child"]),
            origin=d["axis"]["origin"],
            direction=d["axis"]["direction"],
            value_start=float(d["value_start"]),
            value_end=float(d["value_end"]),
            limit=lim,
            label=d.get("label", ""),
            residual=d.get("residual"),
            confidence=d.get("confidence"),
            extra={k: v for k, v in d.items() if k not in known},
        )


def joint_transform(type_: str, origin: np.ndarray, direction: np.ndarray, delta: float) -> np.ndarray:
    """(4, 4) rigid motion: rotation by `delta` rad about the line (origin, direction), or translation
    by `delta` along direction."""
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    T = np.eye(4)
    if type_ == "prismatic":
        T[:3, 3] = d * delta
        return T
    R = Rotation.from_rotvec(d * delta).as_matrix()
    o = np.asarray(origin, dtype=float)
    T[:3, :3] = R
    T[:3, 3] = o - R @ o
    return T


def rotation_angle_deg(T: np.ndarray) -> float:
    """Rotation angle (degrees) of the (3, 3) or (4, 4) matrix T."""
    return float(np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1))))


def perpendicular_basis(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (3,) completing the unit (3,) a to a right-handed orthonormal basis (a, e1, e2)."""
    e1 = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(a, e1)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to (n, 3) points."""
    P = np.asarray(points, dtype=float)
    return P @ T[:3, :3].T + T[:3, 3]
