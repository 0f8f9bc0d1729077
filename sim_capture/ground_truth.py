"""Ground truth of a capture: gt/gt.json, gt/trans.json, gt/meshes/*.ply, gt/seg/ (DESIGN.md).

Mesh grouping: a link belongs to the dynamic group of its nearest moving ancestor joint (the moving joint's
child link plus descendants attached by fixed or unmoved joints, stopping at descendants that move
themselves); links without a moving ancestor form the static group. dynamic_<i> indexes the moving joints
in gt.json order. A moving joint whose group has no geometry (e.g. a PartNet-Mobility helper link between
a slider and a screw joint) gets mesh_start / mesh_end = null.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from iaao_twin.fsutil import write_json
from iaao_twin.joints import Joint

from .asset import Asset, link_mesh
from .states import JointState


@dataclass
class GroupMeshes:
    static: trimesh.Trimesh | None
    dynamic: list[trimesh.Trimesh | None]  # one per moving joint, gt.json order


def link_ids(asset: Asset) -> dict[str, int]:
    """Segmentation id of every link: 1, 2, ... in URDF order (0 = background)."""
    return {name: i + 1 for i, name in enumerate(asset.links)}


def link_groups(asset: Asset, moving: list[str]) -> dict[str, str | None]:
    """link name -> name of its nearest moving ancestor joint (None: static group)."""
    out: dict[str, str | None] = {}
    for name in asset.links:
        link, group = name, None
        while (j := asset.parent_joint(link)) is not None:
            if j.name in moving:
                group = j.name
                break
            link = j.parent
        out[name] = group
    return out


def joints_world(asset: Asset, states: dict[str, JointState], poses_start: dict[str, np.ndarray]) -> list[Joint]:
    """Every movable joint as a Joint record in the world frame of the start state."""
    out = []
    for uj in asset.movable_joints:
        T_world_joint = poses_start[uj.parent] @ uj.T_parent_joint
        s = states[uj.name]
        out.append(Joint(
            name=uj.name, type="prismatic" if uj.type == "prismatic" else "revolute",
            parent=uj.parent, child=uj.child, origin=T_world_joint[:3, 3],
            direction=T_world_joint[:3, :3] @ uj.axis, value_start=s.start, value_end=s.end,
            limit=uj.limit, label=asset.links[uj.child].label or _first_label_below(asset, uj.child),
        ))
    return out


def _first_label_below(asset: Asset, link: str) -> str:
    """Label of a helper link's first labelled descendant (helper links have no semantics line)."""
    for j in asset.joints.values():
        if j.parent == link:
            return asset.links[j.child].label or _first_label_below(asset, j.child)
    return ""


def link_meshes(asset: Asset) -> dict[str, trimesh.Trimesh | None]:
    """Every link's visuals merged, in its link frame."""
    return {name: link_mesh(link) for name, link in asset.links.items()}


def group_meshes(meshes_link: dict[str, trimesh.Trimesh | None], poses: dict[str, np.ndarray],
                 groups: dict[str, str | None], moving: list[str]) -> GroupMeshes:
    """Static and per-moving-joint meshes in the world frame of one state (link poses of that state)."""
    buckets: dict[str | None, list[trimesh.Trimesh]] = {None: [], **{m: [] for m in moving}}
    for name, m in meshes_link.items():
        if m is None:
            continue
        w = m.copy()
        w.apply_transform(poses[name])
        buckets[groups[name]].append(w)

    def merge(parts):
        return trimesh.util.concatenate(parts) if parts else None

    return GroupMeshes(merge(buckets[None]), [merge(buckets[m]) for m in moving])


def whole_bounds(g: GroupMeshes) -> tuple[np.ndarray, np.ndarray]:
    """(min (3,), max (3,)) of all of a state's geometry."""
    parts = [m for m in [g.static, *g.dynamic] if m is not None]
    v = np.concatenate([m.vertices for m in parts])
    return v.min(axis=0), v.max(axis=0)


def write_meshes(mesh_dir: Path, state: str, g: GroupMeshes) -> tuple[str | None, list[str | None]]:
    """Write <state>_static.ply and <state>_dynamic_<i>.ply; returns their paths relative to gt/."""
    mesh_dir.mkdir(parents=True, exist_ok=True)

    def save(m, name):
        if m is None:
            return None
        m.export(mesh_dir / name, file_type="ply")
        return f"meshes/{name}"

    static = save(g.static, f"{state}_static.ply")
    dyn = [save(m, f"{state}_dynamic_{i}.ply") for i, m in enumerate(g.dynamic)]
    return static, dyn


def gt_record(asset: Asset, joints: list[Joint], states: dict[str, JointState], moving: list[str],
              groups: dict[str, str | None], mesh_paths: dict[str, tuple], global_motion: np.ndarray) -> dict:
    """The gt.json document."""
    ids = link_ids(asset)
    recs = []
    for jt in joints:
        i = moving.index(jt.name) if jt.name in moving else None
        uj = asset.joints[jt.name]
        rec = jt.to_dict()
        rec.update({
            "label": jt.label, "moving": jt.name in moving, "urdf_type": uj.type,
            "sample_range": list(states[jt.name].sample_range),
            "mesh_start": None if i is None else mesh_paths["start"][1][i],
            "mesh_end": None if i is None else mesh_paths["end"][1][i],
            "dynamic_index": i,
        })
        recs.append(rec)
    links = {name: {"id": ids[name], "label": asset.links[name].label, "n_visuals": len(asset.links[name].visuals),
                    "group": "static" if groups[name] is None else f"dynamic_{moving.index(groups[name])}",
                    "moving_joint": groups[name]}
             for name in asset.links}
    return {
        "joints": recs,
        "moving_joints": moving,
        "global_motion": np.asarray(global_motion).tolist(),
        "global_motion_convention": "end-state world -> start-state world (4x4); identity unless misaligned",
        "links": links,
        "meshes": {"start_static": mesh_paths["start"][0], "end_static": mesh_paths["end"][0]},
        "seg_legend": "seg/legend.json",
        "root_link": asset.root_link,
    }


def trans_record(joints: list[Joint], moving: list[str], global_motion: np.ndarray, source: str) -> dict:
    """PARIS / DigitalTwinArt trans.json: per moving part axis o, d, type, and l (start) -> r (end).

    Rotations in degrees, translations in object units; DTA reads a list, PARIS a single dict.
    """
    infos = []
    for jt in joints:
        if jt.name not in moving:
            continue
        kind = "translate" if jt.type == "prismatic" else "rotate"
        conv = np.rad2deg if kind == "rotate" else float
        infos.append({"axis": {"o": jt.origin.tolist(), "d": jt.direction.tolist()}, "type": kind,
                      kind: {"l": float(conv(jt.value_start)), "r": float(conv(jt.value_end))},
                      "name": jt.name, "child": jt.child})
    return {
        "input": {"source": source, "joint_names": moving},
        "trans_info": infos[0] if len(infos) == 1 else infos,
        "global_motion": np.asarray(global_motion).tolist(),
    }


def entity_lookup(entity_ids: dict[str, int], ids: dict[str, int]) -> np.ndarray:
    """Array mapping a SAPIEN entity id to a link id (0 for anything that is not a link): lut[entity_image]
    is the (H, W) link-id image."""
    lut = np.zeros(max(entity_ids.values()) + 1, dtype=np.uint16)
    for name, eid in entity_ids.items():
        lut[eid] = ids[name]
    return lut


def link_id_image(entity_id: np.ndarray, lut: np.ndarray) -> np.ndarray:
    """(H, W) SAPIEN entity ids -> (H, W) uint16 link ids (anything unknown -> 0)."""
    e = np.where(entity_id < len(lut), entity_id, 0)
    return lut[e]


def write_gt_json(gt_dir: Path, gt: dict, trans: dict, legend: dict[str, int]) -> None:
    write_json(gt_dir / "gt.json", gt)
    write_json(gt_dir / "trans.json", trans)
    write_json(gt_dir / "seg" / "legend.json",
               {"format": "seg/<state>/<view>.png: uint16 PNG, pixel = link id, 0 = background",
                "ids": {"0": "background", **{str(i): name for name, i in legend.items()}}})
