"""Closed-loop check: render the exported MJCF at the captured start and end joint values from every
capture camera and compare depth and masks with what the cameras saw. Needs no ground truth.

End-state cameras live in the end-state world; the twin's global_motion (end -> start, a similarity
x -> sRx + t) moves them into the model's (start-state) world, and rendered depth is divided by s.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from iaao_twin.capture_format import Capture

from .render_mujoco import CameraSpec, RenderedView, model_with_cameras, principal_point_offset, render_views

DEPTH_MAE_TOL_REL = 0.01  # mean |depth error| below 1% of the object's bounding-box diagonal passes
MASK_IOU_MIN = 0.9  # object mask IoU at or above this passes
AGREEMENT_MIN = 0.9  # fraction of mask-union pixels seen by both with |depth error| <= ...
AGREEMENT_TOL_REL = 0.02  # ... 2% of the object's diagonal (sensor noise at 1.5 mm @ 1 m stays inside)


@dataclass
class ViewComparison:
    captured_depth: np.ndarray  # (H, W) metres, 0 = none
    rendered_depth: np.ndarray  # (H, W)
    captured_mask: np.ndarray  # (H, W) bool
    rendered_mask: np.ndarray  # (H, W) bool


def split_similarity(G: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(scale s, rotation R (3, 3), translation t (3,)) of a (4, 4) similarity x -> s R x + t."""
    A = np.asarray(G, dtype=float)[:3, :3]
    s = float(np.cbrt(np.linalg.det(A)))
    return s, A / s, np.asarray(G, dtype=float)[:3, 3]


def state_cameras(capture: Capture, state: str, global_motion: np.ndarray, max_views: int
                  ) -> tuple[list[CameraSpec], list[int], float]:
    """Cameras of one state in the model's world, the frame indices used, and the depth scale s."""
    st = capture.states[state]
    n = len(st.frames)
    idx = list(range(n)) if max_views <= 0 or max_views >= n else \
        sorted(set(np.linspace(0, n - 1, max_views).round().astype(int).tolist()))
    s, R, t = (1.0, np.eye(3), np.zeros(3)) if state == "start" else split_similarity(global_motion)
    cams = []
    for i in idx:
        T = st.frames[i].T_world_cam_gl
        T2 = np.eye(4)
        T2[:3, :3] = R @ T[:3, :3]
        T2[:3, 3] = s * R @ T[:3, 3] + t
        cams.append(CameraSpec(st.K_cv, T2, st.w, st.h))
    return cams, idx, s


def compare_state(capture: Capture, state: str, idx: list[int], views: list[RenderedView], depth_scale: float,
                  body_to_part: dict[int, str], agree_tol: float) -> tuple[dict, list[ViewComparison]]:
    """Per-state figures (depth error over pixels both see, mask IoU, agreement) and per-part depth error.

    Agreement: the fraction of pixels in either mask (less captured object pixels without a depth
    measurement) that both see with |depth error| <= agree_tol, so it drops both for depth errors and
    for silhouette mismatches.
    """
    st = capture.states[state]
    abs_err, inter, union, agree, judged_n = [], 0, 0, 0, 0
    per_part: dict[str, list[np.ndarray]] = {}
    part_in_mask: dict[str, list[int]] = {}
    comps = []
    for i, v in zip(idx, views):
        dc = st.load_depth_m(i).astype(np.float64)
        mc = st.load_mask(i)
        mc = (dc > 0) if mc is None else mc
        dr = v.depth_m / depth_scale
        mr = v.body >= 0
        both = mc & mr & (dc > 0) & (dr > 0)
        err = np.abs(dr - dc)
        abs_err.append(err[both])
        inter += int(np.sum(mc & mr))
        union += int(np.sum(mc | mr))
        judged = (mc | mr) & ~(mc & (dc <= 0))  # a captured object pixel without depth (dropout) says nothing
        agree += int(np.sum(both & (err <= agree_tol)))
        judged_n += int(np.sum(judged))
        for b, part in body_to_part.items():
            sel = (v.body == b)
            per_part.setdefault(part, []).append(err[sel & both])
            cnt = part_in_mask.setdefault(part, [0, 0])
            cnt[0] += int(np.sum(sel & mc))
            cnt[1] += int(np.sum(sel))
        comps.append(ViewComparison(dc, dr * mr, mc, mr))
    e = np.concatenate(abs_err) if abs_err else np.zeros(0)
    figures = {
        "views": len(idx), "pixels_compared": int(e.size),
        "depth_mae": float(e.mean()) if e.size else None,
        "depth_median": float(np.median(e)) if e.size else None,
        "depth_p90": float(np.percentile(e, 90)) if e.size else None,
        "mask_iou": inter / union if union else 0.0,
        "agreement": agree / judged_n if judged_n else 0.0,
        "parts": {},
    }
    for part, errs in per_part.items():
        pe = np.concatenate(errs)
        inside, total = part_in_mask[part]
        figures["parts"][part] = {"pixels": int(total), "depth_mae": float(pe.mean()) if pe.size else None,
                                  "in_mask_fraction": inside / total if total else None}
    return figures, comps


def closed_loop(xml_path: Path, capture: Capture, qpos: dict[str, np.ndarray], global_motion: np.ndarray,
                body_to_part_name: dict[str, str], extent: float, max_views: int = 0
                ) -> tuple[dict, dict[str, list[ViewComparison]]]:
    """Render and compare both states. qpos: state name -> full qpos vector of the model."""
    cams, idxs, scales = {}, {}, {}
    for state in ("start", "end"):
        cams[state], idxs[state], scales[state] = state_cameras(capture, state, global_motion, max_views)
    all_cams = cams["start"] + cams["end"]
    model = model_with_cameras(xml_path, all_cams)
    body_to_part = {model.body(name).id: part for name, part in body_to_part_name.items()}
    tol = DEPTH_MAE_TOL_REL * extent
    out: dict = {"depth_mae_tolerance": tol, "mask_iou_min": MASK_IOU_MIN, "agreement_min": AGREEMENT_MIN,
                 "agreement_tolerance": AGREEMENT_TOL_REL * extent,
                 "principal_point_offset_px": max(principal_point_offset(c) for c in all_cams), "states": {}}
    comparisons = {}
    first = 0
    for state in ("start", "end"):
        views = render_views(model, qpos[state], cams[state], first_camera=first)
        first += len(cams[state])
        fig, comps = compare_state(capture, state, idxs[state], views, scales[state], body_to_part,
                                   AGREEMENT_TOL_REL * extent)
        fig["pass"] = bool(fig["depth_mae"] is not None and fig["depth_mae"] <= tol and fig["mask_iou"] >= MASK_IOU_MIN
                           and fig["agreement"] >= AGREEMENT_MIN)
        out["states"][state] = fig
        comparisons[state] = comps
    out["pass"] = all(s["pass"] for s in out["states"].values())
    return out, comparisons


def residual_png(path: Path, comparisons: dict[str, list[ViewComparison]], tol: float, per_state: int = 3) -> None:
    """Rows = views (a few per state); columns = captured depth, rendered depth, |error| (clipped at
    5 x the tolerance), mask disagreement (red: captured only, blue: rendered only)."""
    import matplotlib
    from PIL import Image, ImageDraw

    turbo, inferno = matplotlib.colormaps["turbo"], matplotlib.colormaps["inferno"]
    rows = []
    for state, comps in comparisons.items():
        pick = np.linspace(0, len(comps) - 1, min(per_state, len(comps))).round().astype(int)
        for k in sorted(set(pick.tolist())):
            c = comps[k]
            valid = np.concatenate([c.captured_depth[c.captured_depth > 0], c.rendered_depth[c.rendered_depth > 0]])
            lo, hi = (np.percentile(valid, 1), np.percentile(valid, 99)) if valid.size else (0.0, 1.0)

            def depth_rgb(dm):
                rgb = turbo(np.clip((dm - lo) / max(hi - lo, 1e-9), 0, 1))[..., :3]
                rgb[dm <= 0] = 0
                return rgb

            both = (c.captured_depth > 0) & (c.rendered_depth > 0)
            err = inferno(np.clip(np.abs(c.rendered_depth - c.captured_depth) / (5 * tol), 0, 1))[..., :3]
            err[~both] = 0.15
            mask = np.full(c.captured_mask.shape + (3,), 0.1)
            mask[c.captured_mask & c.rendered_mask] = 0.8
            mask[c.captured_mask & ~c.rendered_mask] = (0.9, 0.1, 0.1)
            mask[~c.captured_mask & c.rendered_mask] = (0.1, 0.3, 0.9)
            row = np.concatenate([depth_rgb(c.captured_depth), depth_rgb(c.rendered_depth), err, mask], axis=1)
            img = Image.fromarray((row * 255).astype(np.uint8))
            ImageDraw.Draw(img).text((3, 2), f"{state} view {k}", fill=(255, 255, 255))
            rows.append(np.asarray(img))
    if rows:
        width = max(r.shape[1] for r in rows)
        rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows]
        Image.fromarray(np.concatenate(rows, axis=0)).save(path)
