"""summary.png of a twin (pipeline stage 11's picture): parts coloured, joint axes drawn, start and end.

Both panels use the start-state world frame and one viewpoint, so the moved parts are seen turning about
(or sliding along) the drawn axes: the end-state points are mapped with global_motion (end -> start)
first. Revolute axes are arrows through their origin (centred at the axis point nearest the child part);
prismatic axes are arrows through the child part's centroid, as long as the observed travel. The legend
lists each joint with its type and values; low-confidence joints are flagged.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .joints import Joint, rotation_angle_deg, transform_points

MAX_POINTS = 12000  # per panel: a 3D scatter of more points costs seconds and shows nothing more
LOW_CONFIDENCE = 0.5


def write_summary(path, pts_start: np.ndarray, labels_start: np.ndarray, pts_end: np.ndarray,
                  labels_end: np.ndarray, joints: list[Joint], global_motion: np.ndarray,
                  part_names: list[str], pts_end_frame: str = "start", title: str | None = None,
                  seed: int = 0) -> None:
    """Write the summary PNG.

    pts_start : (n, 3) start-state points (world frame at start); labels_start : (n,) part index, -1 none.
    pts_end : (m, 3) end-state points, already mapped into the start-state world frame
        (pts_end_frame="start", what reconstruct passes) or in the end-state world frame
        (pts_end_frame="end": mapped here by global_motion); labels_end : (m,).
    global_motion : (4, 4) end -> start; its rotation angle and translation are printed in the title.
    part_names : name of each part index (joint.child refers to them).
    """
    P, lp = _check(pts_start, labels_start, "start")
    Q, lq = _check(pts_end, labels_end, "end")
    if pts_end_frame not in ("end", "start"):
        raise ValueError("pts_end_frame must be 'end' or 'start'")
    if pts_end_frame == "end":
        Q = transform_points(np.asarray(global_motion, float), Q)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    rng = np.random.default_rng(seed)
    both = np.concatenate([P, Q]) if len(Q) else P
    lo, hi = (both.min(0), both.max(0)) if len(both) else (np.zeros(3), np.ones(3))
    size = float(np.max(hi - lo)) or 1.0
    azim = _view_azimuth(P, lp, joints, part_names)
    fig = plt.figure(figsize=(12, 6.2))
    for col, (pts, lab, name) in enumerate(((P, lp, "start"), (Q, lq, "end (mapped into the start frame)"))):
        ax = fig.add_subplot(1, 2, col + 1, projection="3d")
        sel = rng.choice(len(pts), MAX_POINTS, replace=False) if len(pts) > MAX_POINTS else slice(None)
        ax.scatter(*pts[sel].T, c=_colors(lab[sel]), s=3.0, depthshade=False, linewidths=0)
        for j in joints:
            _draw_joint(ax, j, pts, lab, part_names, size)
        _frame(ax, lo, hi, name, azim)
    parts = [Line2D([], [], ls="", marker="o", color=_colors(np.array([k]))[0], label=n)
             for k, n in enumerate(part_names)]
    fig.legend(handles=parts, loc="lower left", ncol=1, fontsize=9, frameon=False, title="parts")
    if joints:
        fig.legend(handles=[Line2D([], [], color="k", lw=2, label=_joint_text(j)) for j in joints],
                   loc="lower right", ncol=1, fontsize=9, frameon=False, title="joints")
    head = title or ("no articulated part found: one rigid body" if not joints else
                     f"{len(joints)} joint{'s' if len(joints) > 1 else ''}, {len(part_names)} parts")
    head += _motion_text(np.asarray(global_motion, float))
    fig.suptitle(head)
    rows = max(len(part_names), len(joints))
    fig.subplots_adjust(left=0, right=1, top=0.93, bottom=min(0.45, 0.06 + 0.032 * rows), wspace=0)
    fig.savefig(Path(path), dpi=90)
    plt.close(fig)


def _check(pts, labels, what):
    pts = np.asarray(pts, dtype=float).reshape(-1, 3)
    labels = np.asarray(labels).reshape(-1)
    if len(labels) != len(pts):
        raise ValueError(f"{what}: {len(pts)} points but {len(labels)} labels")
    return pts, labels.astype(np.int64)


def _colors(labels: np.ndarray) -> np.ndarray:
    """(n, 4) RGBA: tab10 by part index (cycling), grey for -1."""
    from matplotlib import colormaps

    tab = colormaps["tab10"](np.arange(10))
    out = tab[np.mod(labels, 10)]
    out[labels < 0] = (0.7, 0.7, 0.7, 1.0)
    return out


def _part_points(j: Joint, pts, lab, part_names):
    k = part_names.index(j.child) if j.child in part_names else None
    return pts[lab == k] if k is not None else pts[:0]


def _draw_joint(ax, j: Joint, pts, lab, part_names, size):
    child = _part_points(j, pts, lab, part_names)
    cen = child.mean(0) if len(child) else j.origin
    d = j.direction
    if j.type == "revolute":
        # centre the arrow where the axis line passes closest to the child part
        mid = j.origin + d * float(np.dot(cen - j.origin, d))
        length = 0.6 * size
    else:
        mid = cen
        length = max(abs(j.value_end - j.value_start), 0.3 * size)
    tail = mid - 0.5 * length * d
    ax.quiver(*tail, *(length * d), color="k", linewidth=2.0, arrow_length_ratio=0.15)
    if j.type == "revolute":
        ax.scatter(*j.origin, color="k", s=12)
    ax.text(*(tail + 1.05 * length * d), j.name, fontsize=8)


def _motion_text(G: np.ndarray) -> str:
    """'; object moved 12.3 deg, 0.045 m between the states' (nothing when it did not move)."""
    A = G[:3, :3]
    scale = float(np.cbrt(np.linalg.det(A)))
    R = A / scale
    ang = rotation_angle_deg(R)
    dist = float(np.linalg.norm(G[:3, 3]))
    if ang < 0.05 and dist < 1e-4 and abs(scale - 1) < 1e-4:
        return ""
    text = f"; object moved {ang:.1f} deg, {dist:.3f} m between the states"
    return text + (f", scale {scale:.3f}" if abs(scale - 1) >= 1e-4 else "")


def _joint_text(j: Joint) -> str:
    if j.type == "revolute":
        vals = f"{np.degrees(j.value_start):.1f} -> {np.degrees(j.value_end):.1f} deg"
    else:
        vals = f"{j.value_start:.3f} -> {j.value_end:.3f}"
    text = f"{j.name}: {j.type} ({j.parent} -> {j.child}), {vals}"
    if j.confidence is not None:
        text += f", confidence {j.confidence:.2f}"
        if j.confidence < LOW_CONFIDENCE:
            text += " LOW CONFIDENCE"
    return text


def _view_azimuth(P, lp, joints, part_names) -> float:
    """Azimuth (degrees) of a viewpoint that faces the moving parts: from the object's centre towards
    the mean centroid of the joints' child parts, turned 30 degrees for an oblique view."""
    if len(P) == 0:
        return -60.0
    centre = P.mean(0)
    cents = [c.mean(0) for c in (_part_points(j, P, lp, part_names) for j in joints) if len(c)]
    if not cents:
        return -60.0
    d = np.mean(cents, axis=0) - centre
    if np.hypot(d[0], d[1]) < 1e-9:
        return -60.0
    return float(np.degrees(np.arctan2(d[1], d[0]))) - 30.0


def _frame(ax, lo, hi, title, azim=-60.0):
    """Equal axis scales, an oblique view from azimuth `azim`, no axes clutter."""
    c, r = (lo + hi) / 2, max(float(np.max(hi - lo)) / 2, 1e-6)
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)
    ax.set_box_aspect((1, 1, 1), zoom=1.15)
    ax.view_init(elev=25, azim=azim)
    ax.set_axis_off()
    ax.set_title(title)
