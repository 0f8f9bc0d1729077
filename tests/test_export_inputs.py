"""Bad inputs to `iaao-twin export` / `verify`: one clear error line, exit code 2, nothing half-written."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from iaao_twin.cli import main
from test_export_fixtures import box_cabinet_meshes, write_box_twin

CHEAP = ["--coacd-threshold", "0.2", "--max-hulls", "6"]


def _edit_twin(twin: Path, fn) -> None:
    data = json.loads((twin / "twin.json").read_text())
    fn(data)
    (twin / "twin.json").write_text(json.dumps(data))


def _run(capsys, *argv) -> tuple[int, str]:
    rc = main(list(argv))
    err = capsys.readouterr().err.strip().splitlines()
    return rc, err[-1] if err else ""


def _nothing_written(twin: Path) -> bool:
    return not (twin / "urdf").exists() and not (twin / "mjcf").exists() and \
        not [p for p in twin.iterdir() if p.name.startswith(".tmp")]


@pytest.mark.parametrize("case, expect", [
    ("missing_mesh", "is missing"),
    ("zero_axis", "axis direction is zero"),
    ("unknown_parent", "unknown parent part"),
    ("flat_part", "zero volume"),
    ("few_triangles", "triangles"),
    ("two_parents", "child of two joints"),
    # these exported (a NaN value into the MJCF, then verify's traceback) or gave odd messages before
    ("nan_value", "must be finite numbers"),
    ("nan_axis", "axis direction is not finite"),
    ("reversed_limit", "lower end above its upper end"),
    ("not_an_object", "must be a JSON object"),
])
def test_bad_twin_is_refused(tmp_path, capsys, case, expect):
    meshes = box_cabinet_meshes()
    if case == "flat_part":
        meshes["door"] = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0.5, 0.2, 0]],
                                         [[0, 1, 2], [1, 3, 2], [0, 4, 1], [2, 3, 4]])
    if case == "few_triangles":
        meshes["door"] = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], [[0, 1, 2], [0, 1, 3]])
    twin = write_box_twin(tmp_path / "twin", meshes=meshes)
    if case == "missing_mesh":
        (twin / "parts" / "door.obj").unlink()
    if case == "zero_axis":
        _edit_twin(twin, lambda d: d["joints"][0]["axis"].update(direction=[0, 0, 0]))
    if case == "unknown_parent":
        _edit_twin(twin, lambda d: d["joints"][1].update(parent="shelf"))
    if case == "two_parents":
        _edit_twin(twin, lambda d: d["joints"][1].update(child="door"))
    if case == "nan_value":
        _edit_twin(twin, lambda d: d["joints"][0].update(value_end=float("nan")))
    if case == "nan_axis":
        _edit_twin(twin, lambda d: d["joints"][0]["axis"].update(direction=[float("nan"), 0, 1]))
    if case == "reversed_limit":
        _edit_twin(twin, lambda d: d["joints"][0].update(limit=[1.0, -1.0]))
    if case == "not_an_object":
        (twin / "twin.json").write_text("[1, 2]")
    rc, line = _run(capsys, "export", str(twin), *CHEAP)
    assert rc == 2
    assert line.startswith("error: ") and expect in line
    assert _nothing_written(twin)


def test_failed_reexport_keeps_the_old_one(tmp_path, capsys):
    twin = write_box_twin(tmp_path / "twin")
    assert main(["export", str(twin), *CHEAP]) == 0
    before = (twin / "mjcf" / "model.xml").read_bytes()
    rc, line = _run(capsys, "export", str(twin), *CHEAP)
    assert rc == 2 and "--overwrite" in line
    (twin / "parts" / "drawer.obj").write_text("v 0 0 0\n")  # now broken
    rc, line = _run(capsys, "export", str(twin), "--overwrite", *CHEAP)
    assert rc == 2 and "drawer" in line
    assert (twin / "mjcf" / "model.xml").read_bytes() == before


@pytest.mark.parametrize("argv, expect", [
    (["export"], "either a twin folder"),
    (["export", "{tmp}/nowhere"], "no twin.json"),
    (["export", "--from-urdf", "{tmp}/nowhere", "-o", "{tmp}/out"], "mobility.urdf"),
    (["export", "--from-urdf", "{tmp}"], "-o OUT"),
    (["export", "{twin}", "--density", "-3"], "--density"),
    (["export", "{twin}", "--max-hulls", "0"], "--max-hulls"),
    (["export", "{twin}", "--friction", "nan"], "--damping and --friction"),  # NaN went into the MJCF
    (["export", "{twin}", "--jobs", "-3"], "--jobs"),
    (["verify", "{twin}"], "run `iaao-twin export"),
])
def test_bad_arguments(tmp_path, capsys, argv, expect):
    twin = write_box_twin(tmp_path / "twin")
    argv = [a.format(tmp=tmp_path, twin=twin) for a in argv]
    rc, line = _run(capsys, *argv)
    assert rc == 2 and line.startswith("error: ") and expect in line
    assert _nothing_written(twin)
    assert not (tmp_path / "out").exists()


def test_bad_urdf_asset(tmp_path, capsys):
    asset = tmp_path / "asset"
    asset.mkdir()
    (asset / "mobility.urdf").write_text(
        '<robot name="r"><link name="base"/><link name="lid"><visual><geometry>'
        '<mesh filename="textured_objs/missing.obj"/></geometry></visual></link>'
        '<joint name="j" type="revolute"><parent link="base"/><child link="lid"/>'
        '<axis xyz="0 0 1"/><limit lower="0" upper="1"/></joint></robot>')
    rc, line = _run(capsys, "export", "--from-urdf", str(asset), "-o", str(tmp_path / "out"))
    assert rc == 2 and "missing.obj" in line and "is missing" in line
    assert not (tmp_path / "out").exists()
    assert np.all([not p.name.startswith(".out") for p in tmp_path.iterdir()])
