"""Joint sweeps in MuJoCo: drive each joint through its range and watch for jams, NaNs and penetration.

Each movable joint in turn (the others held at the first keyframe) follows a ramp start -> lower limit ->
upper limit -> start through its position actuator, with holds at the limits. Gravity is compensated
(gravcomp = 1 on every body) during the sweep so the check measures jamming and collisions, not servo strength
against gravity. Without actuators (--no-actuators) the joint is placed kinematically along the ramp.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RAMP_S = 0.6  # seconds per ramp
HOLD_S = 0.4  # seconds held at each limit
REACH_TOL_REL = 0.02  # a limit counts as reached within 2% of the range...
REACH_TOL_MIN = 1e-3  # ... or 1e-3 rad / units, whichever is larger
PENETRATION_TOL_REL = 0.01  # contact deeper than 1% of the object's bounding-box diagonal = deep
MAX_SPEED = 1e3  # |qvel| above this (rad/s or units/s) = unstable
CONTINUOUS_SWEEP = np.pi  # a continuous joint sweeps +-pi around its start value


@dataclass
class SweepSettings:
    ramp_s: float = RAMP_S
    hold_s: float = HOLD_S
    check_every: int = 5  # penetration is read every n steps


def model_bounds(m, d) -> np.ndarray:
    """(2, 3) min / max corner of every geom's bounding box at the current pose (model units)."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for g in range(m.ngeom):
        R = d.geom_xmat[g].reshape(3, 3)
        c = d.geom_xpos[g] + R @ m.geom_aabb[g][:3]
        r = np.abs(R) @ m.geom_aabb[g][3:]
        lo, hi = np.minimum(lo, c - r), np.maximum(hi, c + r)
    return np.stack([lo, hi])


def model_extent(m, d) -> float:
    """Bounding-box diagonal of every geom at the current pose (model units)."""
    lo, hi = model_bounds(m, d)
    return float(np.linalg.norm(hi - lo))


def _targets(q0: float, lo: float, hi: float, dt: float, s: SweepSettings) -> tuple[np.ndarray, dict]:
    """Target trajectory (n,) and the step indices at which the lower / upper holds end."""
    n_ramp, n_hold = max(1, int(s.ramp_s / dt)), max(1, int(s.hold_s / dt))
    seg = [np.linspace(q0, lo, n_ramp), np.full(n_hold, lo), np.linspace(lo, hi, 2 * n_ramp),
           np.full(n_hold, hi), np.linspace(hi, q0, n_ramp)]
    ends = np.cumsum([len(x) for x in seg])
    return np.concatenate(seg), {"lower": int(ends[1]) - 1, "upper": int(ends[3]) - 1}


def _deepest_contact(m, d) -> tuple[float, str]:
    """Deepest penetration (positive metres) among contacts between two different bodies, and the pair."""
    if d.ncon == 0:
        return 0.0, ""
    dist = np.asarray(d.contact.dist[: d.ncon])
    k = int(np.argmin(dist))
    if dist[k] >= 0:
        return 0.0, ""
    b1, b2 = m.geom_bodyid[d.contact.geom1[k]], m.geom_bodyid[d.contact.geom2[k]]
    return float(-dist[k]), f"{m.body(b1).name}/{m.body(b2).name}"


def sweep_joint(m, joint_id: int, actuator_id: int | None, key: int | None, settings: SweepSettings,
                extent: float) -> dict:
    """Sweep one joint; returns the figures and pass/fail of this joint."""
    import mujoco

    d = mujoco.MjData(m)
    if key is not None:
        mujoco.mj_resetDataKeyframe(m, d, key)
    mujoco.mj_forward(m, d)
    adr = m.jnt_qposadr[joint_id]
    q0 = float(d.qpos[adr])
    limited = bool(m.jnt_limited[joint_id])
    lo, hi = (m.jnt_range[joint_id] if limited else (q0 - CONTINUOUS_SWEEP, q0 + CONTINUOUS_SWEEP))
    lo, hi = float(lo), float(hi)
    targets, marks = _targets(q0, lo, hi, m.opt.timestep, settings)
    reached, deepest, pair, finite, max_speed = {}, 0.0, "", True, 0.0
    q_min, q_max = q0, q0
    for i, target in enumerate(targets):
        if actuator_id is not None:
            d.ctrl[actuator_id] = target
            mujoco.mj_step(m, d)
        else:
            d.qpos[adr] = target
            mujoco.mj_forward(m, d)
        q = float(d.qpos[adr])
        if not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
            finite = False
            break
        q_min, q_max = min(q_min, q), max(q_max, q)
        max_speed = max(max_speed, float(np.max(np.abs(d.qvel))) if m.nv else 0.0)
        if i % settings.check_every == 0:
            depth, where = _deepest_contact(m, d)
            if depth > deepest:
                deepest, pair = depth, where
        for name, step in marks.items():
            if i == step:
                reached[name] = q
    tol = max(REACH_TOL_REL * (hi - lo), REACH_TOL_MIN)
    warnings = int(sum(w.number for w in d.warning))
    ok_reach = finite and abs(reached.get("lower", np.inf) - lo) <= tol and abs(reached.get("upper", np.inf) - hi) <= tol
    pen_tol = PENETRATION_TOL_REL * extent
    stable = finite and max_speed < MAX_SPEED and warnings == 0
    return {
        "joint": m.joint(joint_id).name, "driven": actuator_id is not None, "continuous": not limited,
        "range": [lo, hi], "start": q0, "reached_lower": reached.get("lower"), "reached_upper": reached.get("upper"),
        "reach_tolerance": tol, "swept_fraction": (q_max - q_min) / (hi - lo) if hi > lo else 1.0,
        "max_penetration": deepest, "penetration_pair": pair, "penetration_tolerance": pen_tol,
        "max_speed": max_speed, "mujoco_warnings": warnings,
        "pass_reach": bool(ok_reach), "pass_stable": bool(stable), "pass_penetration": bool(deepest <= pen_tol),
        "pass": bool(ok_reach and stable and deepest <= pen_tol),
    }


def sweep_model(xml_path, settings: SweepSettings | None = None) -> dict:
    """Sweep every hinge/slide joint of the MJCF at xml_path; returns {"joints": [...], "pass": bool}."""
    import mujoco

    settings = settings or SweepSettings()
    spec = mujoco.MjSpec.from_file(str(xml_path))
    for body in spec.bodies:  # set before compiling: MuJoCo skips gravcomp when the compiled model has none
        body.gravcomp = 1.0
    m = spec.compile()
    d = mujoco.MjData(m)
    key = 0 if m.nkey else None
    if key is not None:
        mujoco.mj_resetDataKeyframe(m, d, key)
    mujoco.mj_forward(m, d)
    extent = model_extent(m, d)
    actuator_of = {int(m.actuator_trnid[a, 0]): a for a in range(m.nu)
                   if int(m.actuator_trntype[a]) == int(mujoco.mjtTrn.mjTRN_JOINT)}
    results = []
    for jid in range(m.njnt):
        if int(m.jnt_type[jid]) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
            continue
        results.append(sweep_joint(m, jid, actuator_of.get(jid), key, settings, extent))
    return {"object_extent": extent, "gravity_compensated": True, "joints": results,
            "pass": all(r["pass"] for r in results)}
