"""Ground-truth meshes hold the surface the renderer draws: cut-out texels are cut away (sim_capture/drawn_surface)."""

import numpy as np
import pytest
import trimesh
from PIL import Image

from sim_capture.asset import link_mesh, load_asset
from sim_capture.drawn_surface import drawn_texels, load_drawn

# a unit square in the z = 0 plane, facing +z, UVs over the whole texture
SQUARE_V = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
SQUARE_F = np.array([[0, 1, 2], [0, 2, 3]])
SQUARE_UV = np.array([[0.0, 0], [1, 0], [1, 1], [0, 1]])


def _bars(h=8, w=8, drawn_columns=(1, 2, 5)):
    """(h, w) alpha: opaque columns (wires), the rest transparent."""
    a = np.zeros((h, w), np.uint8)
    a[:, list(drawn_columns)] = 255
    return a


def test_only_the_drawn_texels_remain_in_the_face_plane_with_its_winding():
    v, f = drawn_texels(SQUARE_V, SQUARE_F, SQUARE_UV, _bars())
    m = trimesh.Trimesh(v, f, process=False)
    assert m.area == pytest.approx(3 / 8, rel=1e-9)  # 3 of 8 columns, each 1/8 wide, full height
    assert np.allclose(v[:, 2], 0.0)
    assert np.all(m.face_normals[:, 2] > 0.999)  # faces +z like the square
    assert np.all(v[:, :2] >= -1e-12) and np.all(v[:, :2] <= 1 + 1e-12)
    # the wires lie where the texture's opaque columns are (u = x): x in [1/8, 3/8] and [5/8, 6/8]
    c = m.triangles_center[:, 0]
    assert np.all(((c > 1 / 8) & (c < 3 / 8)) | ((c > 5 / 8) & (c < 6 / 8)))


def test_a_mirrored_texture_keeps_the_winding_and_a_repeated_one_wraps():
    mirrored = SQUARE_UV * [-1, 1]  # u runs the other way: texel space mirrored
    v, f = drawn_texels(SQUARE_V, SQUARE_F, mirrored, _bars())
    m = trimesh.Trimesh(v, f, process=False)
    assert m.area == pytest.approx(3 / 8)
    assert np.all(m.face_normals[:, 2] > 0.999)
    v2, f2 = drawn_texels(SQUARE_V, SQUARE_F, SQUARE_UV * 2, _bars())  # the texture twice across
    assert trimesh.Trimesh(v2, f2).area == pytest.approx(3 / 8)  # the same share drawn, wires twice as thin


def test_a_triangle_keeps_only_its_own_part_of_each_run():
    # one triangle, half the square: opaque everywhere, so its drawn surface is itself (runs clipped)
    v, f = drawn_texels(SQUARE_V, SQUARE_F[:1], SQUARE_UV, np.full((8, 8), 255, np.uint8))
    m = trimesh.Trimesh(v, f, process=False)
    assert m.area == pytest.approx(0.5, rel=1e-9)
    assert np.all(m.face_normals[:, 2] > 0.999)


def _write_obj(tmp_path, image: Image.Image, name="texture.png") -> str:
    (tmp_path / "images").mkdir()
    image.save(tmp_path / "images" / name)
    (tmp_path / "objs").mkdir()
    (tmp_path / "objs" / "part.mtl").write_text(f"newmtl m0\nKd 1 1 1\nmap_Kd ../images/{name}\n")
    lines = ["mtllib part.mtl", "usemtl m0"]
    lines += [f"v {x} {y} {z}" for x, y, z in SQUARE_V]
    lines += [f"vt {u} {w}" for u, w in SQUARE_UV]
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in SQUARE_F]
    (tmp_path / "objs" / "part.obj").write_text("\n".join(lines) + "\n")
    return str(tmp_path / "objs" / "part.obj")


def test_an_obj_with_a_cut_out_texture_loads_as_its_drawn_texels(tmp_path):
    rgba = np.zeros((8, 8, 4), np.uint8)
    rgba[..., 3] = _bars()
    v, f = load_drawn(_write_obj(tmp_path, Image.fromarray(rgba, "RGBA")))
    assert trimesh.Trimesh(v, f).area == pytest.approx(3 / 8)


def test_an_opaque_texture_leaves_the_file_whole(tmp_path):
    assert load_drawn(_write_obj(tmp_path, Image.fromarray(np.full((8, 8, 3), 200, np.uint8), "RGB"))) is None
    rgba = np.full((8, 8, 4), 255, np.uint8)  # an alpha channel, every texel drawn
    other = tmp_path / "other"
    other.mkdir()
    assert load_drawn(_write_obj(other, Image.fromarray(rgba, "RGBA"))) is None


def test_the_dishwasher_racks_are_wires_in_the_ground_truth(shared_assets):
    # 12085's racks: two textured quads per wall, 81 % of the texture transparent; SAPIEN draws the wires
    link = load_asset(shared_assets / "12085").links["link_1"]
    m = link_mesh(link)
    racks = [v for v in link.visuals if v.filename.name in ("original-3.obj", "original-4.obj")]
    solid = [trimesh.load(str(v.filename), force="mesh", skip_materials=True) for v in racks]
    assert 8.5 < m.area < 10.0  # 17.7 square units of mesh before, of which the racks were 9.9
    for v, s in zip(racks, solid):
        d = trimesh.Trimesh(*load_drawn(str(v.filename)))
        assert 0.08 < d.area / s.area < 0.2
        assert np.all(d.bounds[0] >= s.bounds[0] - 1e-9) and np.all(d.bounds[1] <= s.bounds[1] + 1e-9)
