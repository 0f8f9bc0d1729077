"""Evaluate a twin folder against a capture's ground truth (CAPTURE/gt/) with the paper's metrics.

Joints: only GT joints with "moving": true can be observed, so only they are evaluated (the others are
listed as not observed). Predicted joints are matched to them over assignments of same-type joints that
minimise the sum of Axis Ang + Axis Pos + Part Motion (the Hungarian algorithm gives the same optimum as
trying every permutation, without the factorial cost on objects with many joints). GT joints left without
a prediction are "missing", predictions left without a GT joint are "extra": both are reported, never dropped.
A missing joint is "allowed" (`n_missing_allowed`) when its part moves no more than 5 degrees or 2 % of the
object's bounding-box diagonal (GT, start state): "small", a button the accuracy target lets go undetected;
or when its motion maps the part onto itself: "symmetric", a wheel spinning on its axle (metrics.allowed_missing).

Chamfer distances, at the start state: CD-s = the predicted static part(s) (the base and every part that is
no joint's child) vs GT start_static; CD-m = a matched joint's child part vs the GT moving part of that
joint; CD-w = the union of all predicted parts vs the union of the GT static and moving parts.

Not a paper metric, but reported because captures may move the whole object (`capture --misalign`): the
error of the twin's global motion end -> start against the GT one.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy.optimize import linear_sum_assignment

from .errors import UserError
from .fsutil import read_json, write_json
from .joints import Joint
from .metrics import CD_SAMPLES, allowed_missing, chamfer_distance, joint_errors, rotation_geodesic_deg
from .twin_format import Twin, load_twin

SUMMARY_KEYS = ("axis_ang", "axis_pos", "part_motion", "cd_s", "cd_m", "cd_w")
LABELS = {"axis_ang": "Axis Ang", "axis_pos": "Axis Pos", "part_motion": "Part Motion", "cd_s": "CD-s",
          "cd_m": "CD-m", "cd_w": "CD-w"}


# ---------------------------------------------------------------- ground truth and meshes

def resolve_gt_dir(gt: Path) -> Path:
    """Accept CAPTURE/gt or the capture folder itself."""
    gt = Path(gt)
    if (gt / "gt.json").is_file():
        return gt
    if (gt / "gt" / "gt.json").is_file():
        return gt / "gt"
    raise UserError(f"no gt.json in {gt} or {gt / 'gt'}; pass --gt CAPTURE/gt of a simulated capture "
                    "(real captures have no ground truth to evaluate against)")


def load_gt(gt_dir: Path) -> tuple[list[Joint], list[Joint], dict[str, Path], Path, np.ndarray]:
    """Read gt.json: (moving joints, non-moving joints, {moving joint name: start mesh path}, static mesh,
    global motion end -> start (4, 4)).

    A joint without a "moving" key counts as moving when its start and end values differ.
    """
    data = read_json(gt_dir / "gt.json", "ground-truth file")
    global_motion = np.asarray(data.get("global_motion", np.eye(4)), dtype=float).reshape(4, 4)
    moving, still, meshes = [], [], {}
    for jd in data.get("joints", []):
        try:
            j = Joint.from_dict(jd)
        except (KeyError, TypeError, ValueError) as e:
            raise UserError(f"{gt_dir / 'gt.json'}: joint {jd.get('name', '?')} is invalid ({e}); "
                            "re-run capture") from e
        is_moving = bool(jd.get("moving", abs(j.value_end - j.value_start) > 1e-9))
        if not is_moving:
            still.append(j)
            continue
        moving.append(j)
        if jd.get("mesh_start"):
            meshes[j.name] = gt_dir / jd["mesh_start"]
    return moving, still, meshes, gt_dir / "meshes" / "start_static.ply", global_motion


def global_motion_error(T_pred: np.ndarray, T_gt: np.ndarray) -> dict[str, float]:
    """Error of the recovered global motion end -> start (4, 4) against the GT one: rotation (degrees,
    geodesic), translation (object units) and the predicted scale (a similarity transform may scale)."""
    T_pred, T_gt = np.asarray(T_pred, dtype=float), np.asarray(T_gt, dtype=float)
    scale = float(np.cbrt(np.linalg.det(T_pred[:3, :3])))
    if not np.isfinite(scale) or scale <= 0:
        return {"rot_err_deg": float("nan"), "trans_err": float("nan"), "scale": scale}
    return {"rot_err_deg": rotation_geodesic_deg(T_pred[:3, :3] / scale, T_gt[:3, :3]),
            "trans_err": float(np.linalg.norm(T_pred[:3, 3] - T_gt[:3, 3])), "scale": scale}


def load_mesh(path: Path) -> trimesh.Trimesh:
    """One triangle mesh from a mesh file (a multi-object file is concatenated)."""
    if not Path(path).is_file():
        raise UserError(f"mesh {path} is missing; re-run the stage that writes it")
    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for broken files
        raise UserError(f"mesh {path} cannot be read ({e}); re-run the stage that writes it") from e
    if not isinstance(mesh, trimesh.Trimesh):
        raise UserError(f"mesh {path} holds no triangles; re-run the stage that writes it")
    return mesh


def _concat(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh | None:
    meshes = [m for m in meshes if m is not None and len(m.faces)]
    return trimesh.util.concatenate(meshes) if meshes else None


def _cd(a: trimesh.Trimesh | None, b: trimesh.Trimesh | None, n: int, seed: int, what: str,
        notes: list[str]) -> float | None:
    """Chamfer distance, or None with a note when one side has no surface (never a silent number)."""
    if a is None or b is None:
        notes.append(f"{what}: no {'predicted' if a is None else 'ground-truth'} mesh")
        return None
    try:
        return chamfer_distance(a, b, n, seed)
    except ValueError as e:
        notes.append(f"{what}: {e}")
        return None


# ---------------------------------------------------------------- joint matching

def match_joints(pred: list[Joint], gt: list[Joint]) -> tuple[list[tuple[int, int]], list[int], list[int]]:
    """Match predicted to GT joints of the same type minimising the summed Axis Ang + Axis Pos + Part Motion.

    Returns (pairs [(pred index, gt index)], missing GT indices, extra predicted indices).
    """
    pairs: list[tuple[int, int]] = []
    for type_ in ("revolute", "prismatic"):
        pi = [i for i, j in enumerate(pred) if j.type == type_]
        gi = [i for i, j in enumerate(gt) if j.type == type_]
        if not pi or not gi:
            continue
        cost = np.array([[joint_errors(pred[p], gt[g]).cost for g in gi] for p in pi])
        rows, cols = linear_sum_assignment(cost)
        pairs += [(pi[r], gi[c]) for r, c in zip(rows, cols)]
    pairs.sort(key=lambda pg: pg[1])
    matched_p, matched_g = {p for p, _ in pairs}, {g for _, g in pairs}
    missing = [g for g in range(len(gt)) if g not in matched_g]
    extra = [p for p in range(len(pred)) if p not in matched_p]
    return pairs, missing, extra


# ---------------------------------------------------------------- evaluation

def _part_meshes(twin: Twin, twin_dir: Path) -> dict[str, trimesh.Trimesh]:
    """Part id -> mesh; a helper link without geometry (screw motion) has the mesh of the part on it."""
    meshes = {p.id: load_mesh(twin_dir / p.mesh) for p in twin.parts if p.mesh}
    return {p.id: meshes[twin.geometry_part(p.id).id] for p in twin.parts}


def _mean(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def evaluate(twin_dir: Path, gt_dir: Path, n_samples: int = CD_SAMPLES, seed: int = 0,
             write: bool = True) -> dict[str, Any]:
    """Evaluate TWIN against GT; returns the metrics dict and (if write) writes TWIN/metrics.json."""
    twin_dir = Path(twin_dir)
    gt_dir = resolve_gt_dir(gt_dir)
    twin = load_twin(twin_dir)
    gt_moving, gt_still, gt_mesh_paths, gt_static_path, gt_global = load_gt(gt_dir)
    pred_meshes = _part_meshes(twin, twin_dir)
    gt_meshes = {name: load_mesh(p) for name, p in gt_mesh_paths.items()}
    gt_static = load_mesh(gt_static_path)
    notes: list[str] = []

    pairs, missing, extra = match_joints(twin.joints, gt_moving)
    joint_rows = []
    for p, g in pairs:
        pj, gj = twin.joints[p], gt_moving[g]
        e = joint_errors(pj, gj)
        cd_m = _cd(pred_meshes.get(pj.child), gt_meshes.get(gj.name), n_samples, seed,
                   f"CD-m of {gj.name}", notes)
        joint_rows.append({"gt": gj.name, "pred": pj.name, "type": gj.type, "label": gj.label,
                           "axis_ang": e.axis_ang, "axis_pos": e.axis_pos, "part_motion": e.part_motion,
                           "cd_m": cd_m, "pred_child": pj.child, "confidence": pj.confidence})

    child_ids = {j.child for j in twin.joints}
    static = _concat([m for pid, m in pred_meshes.items() if pid not in child_ids])
    cd_s = _cd(static, gt_static, n_samples, seed, "CD-s", notes)
    gt_whole = _concat([gt_static, *gt_meshes.values()])
    cd_w = _cd(_concat([m for pid, m in pred_meshes.items() if twin.part(pid).mesh]), gt_whole,
               n_samples, seed, "CD-w", notes)
    diagonal = float(np.linalg.norm(np.ptp(gt_whole.vertices, axis=0))) if gt_whole is not None else 0.0
    allowed = {g: allowed_missing(gt_moving[g], lambda g=g: gt_meshes.get(gt_moving[g].name), diagonal)
               for g in missing}

    summary = {
        "axis_ang": _mean([r["axis_ang"] for r in joint_rows]),
        "axis_pos": _mean([r["axis_pos"] for r in joint_rows]),
        "part_motion": _mean([r["part_motion"] for r in joint_rows]),
        "cd_s": cd_s, "cd_m": _mean([r["cd_m"] for r in joint_rows]), "cd_w": cd_w,
        "n_gt_moving": len(gt_moving), "n_pred": len(twin.joints), "n_matched": len(pairs),
        "n_missing": len(missing), "n_missing_allowed": sum(a is not None for a in allowed.values()),
        "n_extra": len(extra),
    }
    result = {
        "twin": str(twin_dir.absolute()), "gt": str(gt_dir.absolute()),
        "settings": {"cd_samples": n_samples, "seed": seed, "matching": "same-type, min sum of "
                     "axis_ang + axis_pos + part_motion"},
        "units": {"axis_ang": "deg", "axis_pos": "0.1 object units", "part_motion": "deg (revolute) or "
                  "object units (prismatic)", "cd": "x1000 squared L2, object units"},
        "summary": summary,
        "joints": joint_rows,
        "missing": [{"gt": gt_moving[g].name, "type": gt_moving[g].type, "label": gt_moving[g].label,
                     "allowed": allowed[g]} for g in missing],
        "extra": [{"pred": twin.joints[p].name, "type": twin.joints[p].type, "child": twin.joints[p].child,
                   "confidence": twin.joints[p].confidence} for p in extra],
        "not_observed": [{"gt": j.name, "type": j.type, "label": j.label} for j in gt_still],
        "global_motion": global_motion_error(twin.global_motion, gt_global),
        "notes": notes,
    }
    if write:
        tmp = twin_dir / ".metrics.json.tmp"
        write_json(tmp, result)
        os.replace(tmp, twin_dir / "metrics.json")
    return result


# ---------------------------------------------------------------- printing

def _fmt(v: Any, digits: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def text_table(headers: list[str], rows: list[list[Any]]) -> str:
    """A plain fixed-width table."""
    cells = [[_fmt(c) for c in r] for r in rows]
    widths = [max(len(h), *(len(r[i]) for r in cells)) if cells else len(h) for i, h in enumerate(headers)]
    line = lambda r: "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths)))
    return "\n".join([line(headers), line(["-" * w for w in widths]), *(line(r) for r in cells)])


def missing_label(missing: dict[str, Any]) -> str:
    """The printed "predicted" cell of a missing GT joint: MISSING, or why it is allowed."""
    return f"missing ({missing['allowed']}, allowed)" if missing["allowed"] else "MISSING"


def format_result(result: dict[str, Any]) -> str:
    """The printed report: one row per GT joint (matched or missing), extra joints, then the summary."""
    rows = [[r["gt"], r["type"], r["pred"], r["axis_ang"], r["axis_pos"], r["part_motion"], r["cd_m"]]
            for r in result["joints"]]
    rows += [[m["gt"], m["type"], missing_label(m), None, None, None, None] for m in result["missing"]]
    rows += [["(extra)", x["type"], x["pred"], None, None, None, None] for x in result["extra"]]
    rows += [[n["gt"], n["type"], "not observed (did not move)", None, None, None, None]
             for n in result["not_observed"]]
    s = result["summary"]
    out = [text_table(["GT joint", "type", "predicted", "Axis Ang", "Axis Pos", "Part Motion", "CD-m"], rows),
           "",
           text_table(["", *[LABELS[k] for k in SUMMARY_KEYS]],
                      [["mean", *[s[k] for k in SUMMARY_KEYS]]]),
           f"joints: {s['n_matched']} matched of {s['n_gt_moving']} moving in GT, {s['n_missing']} missing "
           f"({s['n_missing_allowed']} of them allowed: small or symmetric), "
           f"{s['n_extra']} extra",
           "global motion end->start: rotation error {rot_err_deg:.3f} deg, translation error {trans_err:.4f} "
           "units, scale {scale:.4f}".format(**result["global_motion"]),
           "units: Axis Ang deg; Axis Pos 0.1 units; Part Motion deg (revolute) / units (prismatic); "
           "CD x1000 squared L2"]
    out += [f"note: {n}" for n in result["notes"]]
    return "\n".join(out)
