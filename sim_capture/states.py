"""Choosing the two joint states of a capture.

Rules (documented in docs/readme/capture.md):
- A built-in scene's default_state gives (start, end) for its joints; any other movable joint, and every
  joint of a plain asset folder, gets a seeded pair inside its limits that moves MIN_MOTION_FRACTION to
  MAX_MOTION_FRACTION of its range (direction random).
- `--joints A,B` picks which joints move; the others keep their start value (end = start).
- `--state NAME=START:END` sets values explicitly (checked against the limits); a joint moves iff its end
  differs from its start.
- A continuous joint has no limits; for the capture it is sampled in CONTINUOUS_RANGE.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from iaao_twin.errors import UserError

from .asset import Asset, UrdfJoint

MIN_MOTION_FRACTION = 0.2
MAX_MOTION_FRACTION = 0.6
CONTINUOUS_RANGE = (-np.pi / 2, np.pi / 2)  # radians, finite range for sampling continuous joints
RANGE_EPS = 1e-9  # a joint whose limits are closer than this cannot move
LIMIT_TOL = 1e-6  # --state values may exceed limits by this much (float round-off in URDFs)


@dataclass
class JointState:
    start: float
    end: float
    sample_range: tuple[float, float]  # the finite range values were chosen in

    @property
    def moving(self) -> bool:
        return abs(self.end - self.start) > 1e-12


def sample_range(j: UrdfJoint) -> tuple[float, float]:
    return CONTINUOUS_RANGE if j.limit is None else j.limit


def can_move(j: UrdfJoint) -> bool:
    lo, hi = sample_range(j)
    return hi - lo > RANGE_EPS


def sample_pair(j: UrdfJoint, rng: np.random.Generator) -> tuple[float, float]:
    """Seeded (start, end) inside the joint's range, moving 20-60% of it."""
    lo, hi = sample_range(j)
    span = hi - lo
    delta = rng.uniform(MIN_MOTION_FRACTION, MAX_MOTION_FRACTION) * span
    start = rng.uniform(lo, hi - delta)
    end = start + delta
    if rng.random() < 0.5:
        start, end = end, start
    return float(start), float(end)


def parse_state_arg(text: str) -> tuple[str, float, float]:
    """`NAME=START:END` -> (name, start, end)."""
    try:
        name, values = text.split("=", 1)
        a, b = values.split(":", 1)
        return name.strip(), float(a), float(b)
    except ValueError:
        raise UserError(f"--state {text!r} is not NAME=START:END (e.g. joint_0=0:1.2, radians or object units)")


def choose_states(asset: Asset, seed: int, default_state: dict[str, tuple[float, float]] | None = None,
                  joints: list[str] | None = None,
                  explicit: dict[str, tuple[float, float]] | None = None) -> dict[str, JointState]:
    """Start/end values of every movable joint of the asset, by joint name (URDF order)."""
    movable = {j.name: j for j in asset.movable_joints}
    _check_names(asset, movable, joints or [], "--joints")
    _check_names(asset, movable, list((explicit or {}).keys()), "--state")
    for name in default_state or {}:
        if name not in movable:
            raise UserError(f"the scene's default state names joint {name!r}, which {asset.urdf_path} does not "
                            "have as a movable joint; fix the scene definition")
    states: dict[str, JointState] = {}
    for k, (name, j) in enumerate(movable.items()):
        # One generator per joint (seed, position) so that --joints does not reshuffle the other joints.
        rng = np.random.default_rng([seed, k])
        picked = joints is None or name in joints
        if explicit and name in explicit:
            start, end = explicit[name]
            _check_limits(j, start, end, "--state")
        else:
            start, end = _default_pair(j, rng, default_state, must_move=joints is not None and picked)
            if not picked:
                end = start
        states[name] = JointState(float(start), float(end), sample_range(j))
    if not any(s.moving for s in states.values()):
        raise UserError(f"no joint of {asset.urdf_path} moves between the states; pick joints with --joints "
                        "or give different START:END values with --state")
    return states


def _default_pair(j: UrdfJoint, rng: np.random.Generator, default_state: dict | None,
                  must_move: bool) -> tuple[float, float]:
    """(start, end) of a joint without --state: scene default, else seeded; must_move: named in --joints."""
    if default_state is not None and j.name in default_state:
        start, end = map(float, default_state[j.name])
        _check_limits(j, start, end, "the scene's default state")
        if must_move and abs(end - start) < 1e-12 and can_move(j):
            return sample_pair(j, rng)
        return start, end
    if must_move and not can_move(j):
        raise UserError(f"--joints: joint {j.name} cannot move (limits {j.limit}); pick another joint")
    if default_state is not None and not must_move:
        rest = float(np.clip(0.0, *sample_range(j)))
        return rest, rest  # a scene joint without default values stays put unless picked
    if not can_move(j):
        lo = float(sample_range(j)[0])
        return lo, lo
    return sample_pair(j, rng)


def _check_names(asset: Asset, movable: dict[str, UrdfJoint], names: list[str], option: str) -> None:
    for name in names:
        if name not in movable:
            kind = "is fixed" if name in asset.joints else "does not exist"
            listed = ", ".join(list(movable)[:12]) + (" ..." if len(movable) > 12 else "")
            raise UserError(f"{option}: joint {name!r} {kind} in {asset.urdf_path}; movable joints: {listed}")


def _check_limits(j: UrdfJoint, start: float, end: float, where: str) -> None:
    if not (np.isfinite(start) and np.isfinite(end)):
        raise UserError(f"{where} {j.name}: values must be finite numbers")
    if j.limit is None:
        return
    lo, hi = j.limit
    for v in (start, end):
        if not (lo - LIMIT_TOL <= v <= hi + LIMIT_TOL):
            unit = "units" if j.type == "prismatic" else "rad"
            raise UserError(f"{where} {j.name}={start:g}:{end:g}: {v:g} is outside the joint's limits "
                            f"[{lo:g}, {hi:g}] {unit}; choose values inside them")
