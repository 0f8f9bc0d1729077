"""Write an AssetSpec as a PartNet-Mobility folder.

    mobility.urdf        base -> body (fixed, y-up to z-up) -> movable links; visuals = OBJ files,
                         collisions = one box primitive per box
    textured_objs/       <link>-<part>.obj + .mtl (textures as ../images/<file>, as PartNet's MTLs)
    images/              procedural texture PNGs
    semantics.txt        "<link> <hinge|slider|heavy> <label>" per link
    mobility_v2.json     per link: id, parent, joint, name, parts, jointData (axis origin/direction, limit)
    meta.json            model_cat and ids

Same spec -> same bytes.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from .geometry import mtl_text, obj_text, unique_materials
from .spec import BASE_RPY, SEMANTIC_KIND, AssetSpec, JointSpec, LinkSpec
from .textures import save_png

GENERATOR_VERSION = "1"


def _num(v: float) -> str:
    """A number as URDF text: fixed precision (9 decimals), trailing zeros dropped, no "-0"."""
    s = f"{float(v):.9f}".rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


def _f(values) -> str:
    return " ".join(_num(v) for v in values)


def mesh_file(link: LinkSpec, part_name: str) -> str:
    """Path of a part's OBJ relative to the asset folder."""
    return f"textured_objs/{link.name}-{part_name}.obj"


def _link_xml(spec: AssetSpec, link: LinkSpec) -> list[str]:
    joint = spec.joint_of(link.name)
    # As in PartNet-Mobility: the child frame sits at the joint origin, meshes stay in the common frame.
    offset = [-c for c in joint.origin] if joint else [0.0, 0.0, 0.0]
    out = [f'\t<link name="{link.name}">']
    for part in link.parts:
        out += ["\t\t<visual>", f'\t\t\t<origin xyz="{_f(offset)}"/>',
                f'\t\t\t<geometry><mesh filename="{mesh_file(link, part.name)}"/></geometry>', "\t\t</visual>"]
    for box in link.boxes():
        xyz = [c + o for c, o in zip(box.center, offset)]
        out += ["\t\t<collision>", f'\t\t\t<origin xyz="{_f(xyz)}"/>',
                f'\t\t\t<geometry><box size="{_f(box.size)}"/></geometry>', "\t\t</collision>"]
    out.append("\t</link>")
    return out


def _joint_xml(j: JointSpec) -> list[str]:
    return [f'\t<joint name="{j.name}" type="{j.type}">', f'\t\t<origin xyz="{_f(j.origin)}"/>',
            f'\t\t<axis xyz="{_f(j.axis)}"/>', f'\t\t<child link="{j.child}"/>',
            f'\t\t<parent link="{j.parent}"/>',
            f'\t\t<limit lower="{_f([j.limit[0]])}" upper="{_f([j.limit[1]])}" effort="100" velocity="1"/>',
            "\t</joint>"]


def urdf_text(spec: AssetSpec) -> str:
    """mobility.urdf text, laid out like PartNet-Mobility's (base, then each link followed by its joint)."""
    out = ['<?xml version="1.0" ?>', f'<robot name="iaao_{spec.name}">', '\t<link name="base"/>']
    body_index = next(i for i, link in enumerate(spec.links) if link.name == spec.body)
    for link in spec.links:
        out += _link_xml(spec, link)
        joint = spec.joint_of(link.name)
        if joint:
            out += _joint_xml(joint)
    out += [f'\t<joint name="joint_{body_index}" type="fixed">',
            f'\t\t<origin rpy="{_f(BASE_RPY)}" xyz="0 0 0"/>',
            f'\t\t<child link="{spec.body}"/>', '\t\t<parent link="base"/>', "\t</joint>", "</robot>"]
    return "\n".join(out) + "\n"


def _v2_record(spec: AssetSpec, index: int, link: LinkSpec, part_ids: list[int]) -> dict:
    joint = spec.joint_of(link.name)
    body_index = next(i for i, lk in enumerate(spec.links) if lk.name == spec.body)
    rec = {"id": index, "parent": -1 if joint is None else body_index,
           "joint": SEMANTIC_KIND[joint.type] if joint else "heavy", "name": link.v2_name,
           "parts": [{"id": pid, "name": p.name, "children": []} for pid, p in zip(part_ids, link.parts)],
           "jointData": {}}
    if joint:
        lo, hi = joint.limit
        if joint.type == "revolute":  # PartNet-Mobility stores hinge limits in degrees
            lo, hi = math.degrees(lo), math.degrees(hi)
        rec["jointData"] = {"axis": {"origin": list(joint.origin), "direction": list(joint.axis)},
                            "limit": {"a": round(lo, 6), "b": round(hi, 6), "noLimit": False}}
    if joint and joint.parent != spec.body:
        rec["parent"] = next(i for i, lk in enumerate(spec.links) if lk.name == joint.parent)
    return rec


def write_asset(spec: AssetSpec, out: Path) -> None:
    """Write `spec` into the (existing, empty) folder `out`."""
    spec.validate()
    out = Path(out)
    (out / "textured_objs").mkdir()
    (out / "images").mkdir()
    for fname, img in sorted(spec.textures.items()):
        save_png(img, out / "images" / fname)
    v2, semantics, part_id = [], [], 0
    for index, link in enumerate(spec.links):
        ids = []
        for part in link.parts:
            obj = out / mesh_file(link, part.name)
            obj.with_suffix(".mtl").write_text(mtl_text(unique_materials(list(part.boxes))))
            obj.write_text(obj_text(list(part.boxes), obj.with_suffix(".mtl").name, f"{link.name}/{part.name}"))
            ids.append(part_id)
            part_id += 1
        v2.append(_v2_record(spec, index, link, ids))
        joint = spec.joint_of(link.name)
        semantics.append(f"{link.name} {SEMANTIC_KIND[joint.type] if joint else 'heavy'} {link.label}")
    (out / "mobility.urdf").write_text(urdf_text(spec))
    (out / "semantics.txt").write_text("\n".join(semantics) + "\n")
    (out / "mobility_v2.json").write_text(json.dumps(v2, separators=(",", ":")) + "\n")
    meta = {"model_id": f"iaao-{spec.name}", "anno_id": f"iaao-{spec.name}", "version": "2",
            "model_cat": spec.model_cat, "generator": f"iaao-twin scenes v{GENERATOR_VERSION}"}
    (out / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")
