"""evaluate() and `iaao-twin evaluate` on twin / GT folders written here: known errors, a permutation, missing,
extra and not-observed joints, bad input."""

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from iaao_twin import cli
from iaao_twin.errors import UserError
from iaao_twin.evaluate import evaluate, format_result
from iaao_twin.fsutil import write_json
from iaao_twin.joints import Joint
from iaao_twin.twin_format import Part, Twin, save_twin

# a cabinet: body, a door hinged on the left front edge, a drawer sliding out along -y
BODY = trimesh.creation.box(extents=[0.6, 0.4, 0.8], transform=trimesh.transformations.translation_matrix([0, 0, 0.4]))
DOOR = trimesh.creation.box(extents=[0.3, 0.02, 0.5],
                            transform=trimesh.transformations.translation_matrix([-0.15, -0.21, 0.55]))
DRAWER = trimesh.creation.box(extents=[0.5, 0.35, 0.15],
                              transform=trimesh.transformations.translation_matrix([0, -0.05, 0.15]))
HINGE = Joint("door_hinge", "revolute", "base", "door", [-0.3, -0.22, 0.0], [0, 0, 1], 0.0, 1.2, (0.0, 1.6),
              label="door")
SLIDE = Joint("drawer_slide", "prismatic", "base", "drawer", [0, -0.2, 0.15], [0, -1, 0], 0.0, 0.25, (0.0, 0.3),
              label="drawer")
STUCK = Joint("lid", "revolute", "base", "lid", [0, 0, 0.8], [1, 0, 0], 0.0, 0.0, (0.0, 1.0), label="lid")


def write_gt(root: Path, moving=(HINGE, SLIDE), meshes=(DOOR, DRAWER), still=(STUCK,)) -> Path:
    gt = root / "gt"
    (gt / "meshes").mkdir(parents=True)
    BODY.export(gt / "meshes" / "start_static.ply")
    recs = []
    for i, (j, m) in enumerate(zip(moving, meshes)):
        m.export(gt / "meshes" / f"start_dynamic_{i}.ply")
        recs.append({**j.to_dict(), "moving": True, "mesh_start": f"meshes/start_dynamic_{i}.ply",
                     "mesh_end": f"meshes/end_dynamic_{i}.ply"})
    recs += [{**j.to_dict(), "moving": False} for j in still]
    write_json(gt / "gt.json", {"joints": recs, "global_motion": np.eye(4)})
    return gt


def write_twin(root: Path, joints: list[Joint], parts: dict[str, trimesh.Trimesh]) -> Path:
    twin = root / "twin"
    (twin / "parts").mkdir(parents=True)
    recs = []
    for pid, mesh in parts.items():
        mesh.export(twin / "parts" / f"{pid}.obj")
        recs.append(Part(pid, pid, f"parts/{pid}.obj", is_base=pid == "base", n_points=len(mesh.vertices)))
    save_twin(Twin(parts=recs, joints=joints), twin)
    return twin


def _copy(j: Joint, **kw) -> Joint:
    d = j.to_dict()
    d.update(kw)
    return Joint.from_dict(d)


def test_perfect_twin_scores_zero(tmp_path):
    gt = write_gt(tmp_path)
    twin = write_twin(tmp_path, [HINGE, SLIDE], {"base": BODY, "door": DOOR, "drawer": DRAWER})
    r = evaluate(twin, gt)
    s = r["summary"]
    for k in ("axis_ang", "axis_pos", "part_motion", "cd_s", "cd_m", "cd_w"):
        assert s[k] == pytest.approx(0.0, abs=1e-6), k
    assert (s["n_matched"], s["n_missing"], s["n_extra"], s["n_gt_moving"]) == (2, 0, 0, 2)
    assert [n["gt"] for n in r["not_observed"]] == ["lid"]
    on_disk = json.loads((twin / "metrics.json").read_text())
    assert on_disk["summary"]["n_matched"] == 2 and on_disk["joints"][0]["gt"] == "door_hinge"


def test_known_errors_and_renamed_permuted_joints(tmp_path):
    gt = write_gt(tmp_path)
    tilt = np.radians(3.0)
    # the twin lists the drawer first, under other names, with a tilted, shifted hinge and a short slide
    door = _copy(HINGE, name="j1", child="p_door",
                 axis={"origin": [-0.3, -0.22 + 0.02, 0.0], "direction": [np.sin(tilt), 0, np.cos(tilt)]})
    drawer = _copy(SLIDE, name="j0", child="p_drawer", value_end=0.2)
    shifted = DRAWER.copy().apply_translation([0, 0, 0.01])
    twin = write_twin(tmp_path, [drawer, door], {"base": BODY, "p_door": DOOR, "p_drawer": shifted})
    r = evaluate(twin, gt)
    rows = {row["gt"]: row for row in r["joints"]}
    assert rows["door_hinge"]["pred"] == "j1" and rows["drawer_slide"]["pred"] == "j0"
    assert rows["door_hinge"]["axis_ang"] == pytest.approx(3.0, abs=1e-9)
    # the origin moved 2 cm along y, perpendicular to both axes: 0.02 x 10 (to first order in the tilt)
    assert rows["door_hinge"]["axis_pos"] == pytest.approx(0.2, rel=0.01)
    assert rows["drawer_slide"]["part_motion"] == pytest.approx(0.05)
    assert rows["drawer_slide"]["axis_pos"] is None
    # the drawer mesh 1 cm off: CD-m about 2 * 0.01^2 * 1000 = 0.2 where the faces overlap
    assert 0.1 < rows["drawer_slide"]["cd_m"] < 0.3
    assert rows["door_hinge"]["cd_m"] == pytest.approx(0.0, abs=1e-9)
    assert r["summary"]["cd_s"] == pytest.approx(0.0, abs=1e-9)
    assert r["summary"]["axis_ang"] == pytest.approx(1.5, abs=1e-9)  # mean of 3 and 0


def test_missing_and_extra_joints_are_reported(tmp_path):
    gt = write_gt(tmp_path)
    spurious = Joint("ghost", "revolute", "base", "knob", [0.2, -0.2, 0.7], [0, 1, 0], 0.0, 0.4, (0, 1))
    knob = trimesh.creation.cylinder(radius=0.02, height=0.02)
    # no drawer joint (the drawer stayed part of the base) and an extra revolute knob
    twin = write_twin(tmp_path, [HINGE, spurious], {"base": trimesh.util.concatenate([BODY, DRAWER]),
                                                    "door": DOOR, "knob": knob})
    r = evaluate(twin, gt)
    s = r["summary"]
    assert (s["n_matched"], s["n_missing"], s["n_extra"]) == (1, 1, 1)
    assert r["missing"] == [{"gt": "drawer_slide", "type": "prismatic", "label": "drawer", "allowed": None}]
    assert s["n_missing_allowed"] == 0
    assert r["extra"][0]["pred"] == "ghost" and r["extra"][0]["child"] == "knob"
    # the door is matched to the hinge, not to the ghost: zero error
    assert r["joints"][0]["pred"] == "door_hinge" and r["joints"][0]["axis_ang"] == pytest.approx(0.0)
    assert s["cd_s"] > 0.1  # the drawer sits in the predicted static part
    text = format_result(r)
    assert "MISSING" in text and "ghost" in text and "not observed" in text


def test_a_missed_part_that_barely_moves_or_maps_onto_itself_is_allowed(tmp_path):
    # the object's diagonal is about 1.08, so the floor is 0.0216 units or 5 degrees
    button = _copy(SLIDE, name="button", value_end=0.02, label="button")
    nudged = _copy(HINGE, name="nudged", value_end=np.radians(4.9))
    wheel = trimesh.creation.cylinder(radius=0.1, height=0.05, sections=64)
    spin = Joint("spin", "revolute", "base", "wheel", [0, 0, 0], [0, 0, 1], 0.0, 1.3, (0, 7), label="wheel")
    gt = write_gt(tmp_path, moving=(HINGE, button, nudged, spin), meshes=(DOOR, DRAWER, DOOR, wheel))
    twin = write_twin(tmp_path, [], {"base": trimesh.util.concatenate([BODY, DOOR, DRAWER])})
    r = evaluate(twin, gt)
    assert [(m["gt"], m["allowed"]) for m in r["missing"]] == [("door_hinge", None), ("button", "small"),
                                                               ("nudged", "small"), ("spin", "symmetric")]
    assert (r["summary"]["n_missing"], r["summary"]["n_missing_allowed"]) == (4, 3)
    assert "missing (small, allowed)" in format_result(r)
    # the same button pushed 0.03 must be found
    pushed = write_gt(tmp_path / "b", moving=(_copy(button, value_end=0.03),), meshes=(DRAWER,))
    assert evaluate(twin, pushed)["summary"]["n_missing_allowed"] == 0


def test_wrong_type_is_missing_plus_extra(tmp_path):
    gt = write_gt(tmp_path)
    as_hinge = Joint("j", "revolute", "base", "drawer", [0, -0.2, 0.15], [0, -1, 0], 0.0, 0.25, (0, 1))
    twin = write_twin(tmp_path, [HINGE, as_hinge], {"base": BODY, "door": DOOR, "drawer": DRAWER})
    s = evaluate(twin, gt)["summary"]
    assert (s["n_matched"], s["n_missing"], s["n_extra"]) == (1, 1, 1)


def test_cli_evaluate_prints_table_and_writes_metrics(tmp_path, capsys):
    gt = write_gt(tmp_path)
    twin = write_twin(tmp_path, [HINGE, SLIDE], {"base": BODY, "door": DOOR, "drawer": DRAWER})
    assert cli.main(["evaluate", str(twin), "--gt", str(gt), "--samples", "2000"]) == 0
    out = capsys.readouterr().out
    assert "door_hinge" in out and "Axis Ang" in out and "metrics.json" in out
    assert json.loads((twin / "metrics.json").read_text())["settings"]["cd_samples"] == 2000
    # the capture folder itself is accepted in place of CAPTURE/gt
    assert cli.main(["evaluate", str(twin), "--gt", str(tmp_path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["summary"]["n_matched"] == 2


def test_cli_evaluate_bad_input(tmp_path, capsys):
    twin = write_twin(tmp_path, [HINGE], {"base": BODY, "door": DOOR})
    assert cli.main(["evaluate", str(twin), "--gt", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "gt.json" in err and len(err.strip().splitlines()) == 1
    assert cli.main(["evaluate", str(twin)]) == 2
    assert "--gt" in capsys.readouterr().err
    assert cli.main(["evaluate", str(tmp_path / "nothing"), "--gt", str(tmp_path)]) == 2
    assert "reconstruct" in capsys.readouterr().err
    assert not (twin / "metrics.json").exists()
    gt = write_gt(tmp_path)
    (gt / "meshes" / "start_dynamic_1.ply").unlink()
    with pytest.raises(UserError, match="start_dynamic_1.ply is missing"):
        evaluate(twin, gt)


def test_global_motion_error():
    from iaao_twin.evaluate import global_motion_error
    from scipy.spatial.transform import Rotation

    T_gt = np.eye(4)
    T_gt[:3, :3] = Rotation.from_euler("z", 20, degrees=True).as_matrix()
    T_gt[:3, 3] = [0.1, 0.2, 0.0]
    T_pred = T_gt.copy()
    T_pred[:3, :3] = 1.02 * Rotation.from_euler("z", 21.5, degrees=True).as_matrix()
    T_pred[:3, 3] += [0.0, 0.0, 0.03]
    e = global_motion_error(T_pred, T_gt)
    assert e["rot_err_deg"] == pytest.approx(1.5) and e["trans_err"] == pytest.approx(0.03)
    assert e["scale"] == pytest.approx(1.02)
