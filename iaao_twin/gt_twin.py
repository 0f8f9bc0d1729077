"""A twin folder built from a capture's ground truth (CAPTURE/gt/): the reference a perfect
reconstruction would produce.

Parts: "base" = gt/meshes/start_static.ply, and one part per moving joint i = start_dynamic_<i>.ply
(named <label>_<i>, e.g. door_0); a joint whose child link has no mesh (a screw's helper link) gives a
part without geometry. Joints: the moving joints of gt.json, their parent mapped to the part
whose mesh group holds the parent link. The global motion is copied from gt.json.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import trimesh

from .errors import UserError
from .fsutil import atomic_output_dir, read_json
from .joints import Joint
from .twin_format import Part, Twin, save_twin


def _part_id(label: str, i: int) -> str:
    stem = re.sub(r"[^A-Za-z0-9_]+", "_", label).strip("_") or "part"
    return f"{stem}_{i}"


def write_gt_twin(capture_dir: Path, twin_dir: Path, overwrite: bool = False) -> Twin:
    """Write twin_dir (twin.json + parts/*.obj) from capture_dir/gt/; returns the Twin."""
    capture_dir = Path(capture_dir)
    gt_dir = capture_dir / "gt"
    gt = read_json(gt_dir / "gt.json", "ground-truth file")
    links = gt.get("links", {})
    moving = [jd for jd in gt.get("joints", []) if jd.get("moving", True)]
    if not moving:
        raise UserError(f"{gt_dir / 'gt.json'} lists no moving joint; capture a state where a joint moves")
    group_part = {"static": "base"}
    for i, jd in enumerate(moving):
        group_part[f"dynamic_{jd.get('dynamic_index', i)}"] = _part_id(jd.get("label", "") or "part", i)
    parts = [Part("base", "base", "parts/base.obj", True)]
    meshes = {"base": gt_dir / "meshes" / "start_static.ply"}
    joints = []
    for i, jd in enumerate(moving):
        k = jd.get("dynamic_index", i)
        pid = group_part[f"dynamic_{k}"]
        parent_group = links.get(jd["parent"], {}).get("group", "static")
        j = Joint.from_dict({**jd, "parent": group_part.get(parent_group, "base"), "child": pid})
        j.extra = {}
        joints.append(j)
        mesh = jd.get("mesh_start", f"meshes/start_dynamic_{k}.ply")
        # no mesh: a helper link (a screw's slide carries the link that turns), no geometry of its own
        parts.append(Part(pid, jd.get("label", "") or pid, f"parts/{pid}.obj" if mesh else "", False))
        if mesh:
            meshes[pid] = gt_dir / mesh
    twin = Twin(parts=parts, joints=joints,
                global_motion=np.asarray(gt.get("global_motion", np.eye(4)), dtype=float),
                notes=[f"ground-truth twin of {capture_dir.absolute()}"])
    with atomic_output_dir(Path(twin_dir), overwrite) as tmp:
        (tmp / "parts").mkdir()
        for p in parts:
            if not p.mesh:
                continue
            if not meshes[p.id].is_file():
                raise UserError(f"ground-truth mesh {meshes[p.id]} is missing; re-run capture")
            mesh = trimesh.load(meshes[p.id], force="mesh", process=False)
            p.n_points = int(len(mesh.vertices))
            mesh.export(tmp / p.mesh)
        save_twin(twin, tmp)
    return twin
