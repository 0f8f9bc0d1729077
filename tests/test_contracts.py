"""Round trips of the shared folder formats and camera maths."""

import numpy as np
import pytest

from iaao_twin.cameras import backproject, intrinsics_matrix, look_at_gl, project, is_rigid
from iaao_twin.errors import UserError
from iaao_twin.fsutil import atomic_output_dir
from iaao_twin.joints import Joint, transform_points
from iaao_twin.twin_format import Part, Twin, load_twin, save_twin


def test_backproject_project_round_trip():
    K = intrinsics_matrix(100.0, 100.0, 32.0, 24.0)
    T = look_at_gl([1.0, -2.0, 1.5], [0.0, 0.0, 0.2])
    assert is_rigid(T)
    depth = np.full((48, 64), 2.0)
    pts, idx = backproject(depth, K, T)
    uv, z = project(pts, K, T)
    v, u = np.divmod(idx, 64)
    np.testing.assert_allclose(uv, np.stack([u + 0.5, v + 0.5], 1), atol=1e-9)
    np.testing.assert_allclose(z, 2.0, atol=1e-9)


def test_revolute_joint_motion_fixes_axis_points():
    j = Joint("door", "revolute", "base", "door", origin=[0.3, 0.1, 0.0], direction=[0, 0, 2],
              value_start=0.1, value_end=1.2, limit=(0.0, 1.5))
    on_axis = np.array([[0.3, 0.1, -1.0], [0.3, 0.1, 4.0]])
    np.testing.assert_allclose(transform_points(j.motion(), on_axis), on_axis, atol=1e-12)
    assert Joint.from_dict(j.to_dict()).to_dict() == j.to_dict()
    with pytest.raises(ValueError):
        Joint("x", "revolute", "a", "b", [0, 0, 0], [0, 0, 0], 0, 1)


def test_twin_round_trip_and_validation(tmp_path):
    (tmp_path / "parts").mkdir()
    for n in ("base", "door"):
        (tmp_path / "parts" / f"{n}.obj").write_text("v 0 0 0\n")
    j = Joint("j0", "prismatic", "base", "door", [0, 0, 0], [1, 0, 0], 0.0, 0.2, (0.0, 0.3), residual=1e-4,
              confidence=0.9)
    twin = Twin(parts=[Part("base", "body", "parts/base.obj", True, 10), Part("door", "door", "parts/door.obj", False, 5)],
                joints=[j])
    save_twin(twin, tmp_path)
    back = load_twin(tmp_path)
    assert back.joints[0].to_dict() == j.to_dict() and back.base.id == "base"
    (tmp_path / "parts" / "door.obj").unlink()
    with pytest.raises(UserError, match="missing"):
        load_twin(tmp_path)


def test_atomic_output_dir_leaves_nothing_on_error(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(RuntimeError):
        with atomic_output_dir(out) as tmp:
            (tmp / "f").write_text("x")
            raise RuntimeError("boom")
    assert not out.exists() and list(tmp_path.iterdir()) == []
    with atomic_output_dir(out) as tmp:
        (tmp / "f").write_text("x")
    assert (out / "f").read_text() == "x"
    with pytest.raises(UserError, match="not empty"):
        with atomic_output_dir(out):
            pass


def test_the_cli_imports_open3d_without_its_ml_bundle():
    import subprocess
    import sys

    code = ("import sys; from iaao_twin.cli import skip_open3d_ml; skip_open3d_ml(); import open3d as o3d; "
            "m = o3d.geometry.TriangleMesh.create_box(); m.compute_vertex_normals(); "
            "v = o3d.pipelines.integration.ScalableTSDFVolume(voxel_length=0.01, sdf_trunc=0.02, "
            "color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8); "
            "print(len(m.triangles), 'sklearn' in sys.modules, 'pandas' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["12", "False", "False"]
