"""Box-built meshes for the built-in scenes, and their OBJ/MTL text.

All coordinates are in PartNet-Mobility's mesh frame: x right (seen from the front), y up, z towards the
viewer (the front face of a cabinet is at +z). The URDF's fixed base joint turns this into the project's
world frame (z up, front facing -x), exactly as for the real PartNet-Mobility assets.

Every box is a closed, watertight cuboid (8 shared vertex positions, 12 triangles); a part is a list of boxes
written to one OBJ file. UVs are per face, so texture images lie flat on each face.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# The 8 corners of the unit cube centred at the origin, index = 4*ix + 2*iy + iz (ix,iy,iz in {0,1}).
_CORNERS = np.array([[ix - 0.5, iy - 0.5, iz - 0.5] for ix in (0, 1) for iy in (0, 1) for iz in (0, 1)])

# Six faces: (outward normal, the 4 corner indices counter-clockwise seen from outside,
# (axis, sign) of the face's u and v directions, so that images read upright seen from outside).
_FACES = (
    ((1, 0, 0), (4, 6, 7, 5), ((2, -1), (1, 1))),   # +x: u along -z, v along +y
    ((-1, 0, 0), (0, 1, 3, 2), ((2, 1), (1, 1))),   # -x: u along +z
    ((0, 1, 0), (2, 3, 7, 6), ((0, 1), (2, -1))),   # +y (top): u along +x, v along -z
    ((0, -1, 0), (0, 4, 5, 1), ((0, 1), (2, 1))),   # -y (bottom)
    ((0, 0, 1), (1, 5, 7, 3), ((0, 1), (1, 1))),    # +z (front): u along +x, v along +y
    ((0, 0, -1), (0, 2, 6, 4), ((0, -1), (1, 1))),  # -z (back): u along -x
)


@dataclass(frozen=True)
class Material:
    """A diffuse material: plain colour `rgb`, or `texture`, a PNG in the asset's images/ folder.

    uv: "world" tiles the texture every `uv_scale` units; "fit" stretches it once over each face.
    """

    name: str
    rgb: tuple[float, float, float]
    texture: str | None = None
    uv: str = "world"
    uv_scale: float = 0.5


@dataclass(frozen=True)
class Box:
    """An axis-aligned cuboid in the mesh frame: centre and full edge lengths (object units)."""

    center: tuple[float, float, float]
    size: tuple[float, float, float]
    material: Material

    @property
    def lo(self) -> np.ndarray:
        return np.asarray(self.center) - 0.5 * np.asarray(self.size)

    @property
    def hi(self) -> np.ndarray:
        return np.asarray(self.center) + 0.5 * np.asarray(self.size)


def box_from_bounds(lo: tuple[float, float, float], hi: tuple[float, float, float],
                    material: Material) -> Box:
    """The box spanning corners lo..hi (each (3,) in the mesh frame)."""
    lo_a, hi_a = np.asarray(lo, float), np.asarray(hi, float)
    if np.any(hi_a <= lo_a):
        raise ValueError(f"box bounds must satisfy lo < hi, got {lo} {hi}")
    c = 0.5 * (lo_a + hi_a)
    return Box(tuple(round(float(v), 6) for v in c), tuple(round(float(v), 6) for v in hi_a - lo_a), material)


def box_vertices(box: Box) -> np.ndarray:
    """The 8 corners of `box`: (8, 3) float, index = 4*ix + 2*iy + iz."""
    return np.asarray(box.center) + _CORNERS * np.asarray(box.size)


def box_triangles() -> np.ndarray:
    """Triangle corner indices of any box: (12, 3) int, counter-clockwise seen from outside."""
    tris = []
    for _, quad, _ in _FACES:
        a, b, c, d = quad
        tris += [(a, b, c), (a, c, d)]
    return np.array(tris)


def _face_uvs(box: Box, quad: tuple[int, ...],
              uv_axes: tuple[tuple[int, int], ...]) -> list[tuple[float, float]]:
    """UVs of a face's 4 corners: world-tiled or fitted to the face."""
    verts = box_vertices(box)[list(quad)]
    uvs = []
    for axis, sign in uv_axes:
        coord = sign * verts[:, axis]
        if box.material.uv == "fit":
            span = coord.max() - coord.min()
            coord = (coord - coord.min()) / span
        else:
            coord = coord / box.material.uv_scale
        uvs.append(coord)
    return list(zip(uvs[0], uvs[1]))


def obj_text(boxes: list[Box], mtl_name: str, title: str) -> str:
    """Wavefront OBJ text of `boxes` with per-face normals and UVs, materials from `mtl_name`.

    Vertex positions are shared within a box (8 per box), so each box is watertight by index.
    """
    lines = ["# iaao-twin built-in scene", f"mtllib {mtl_name}", f"o {title}"]
    v_lines, vt_lines, vn_lines, f_lines = [], [], [], []
    n_vt = 0
    normals = [n for n, _, _ in _FACES]
    vn_lines = [f"vn {n[0]} {n[1]} {n[2]}" for n in normals]
    current = None
    for b_idx, box in enumerate(boxes):
        base = 8 * b_idx
        v_lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in box_vertices(box)]
        for f_idx, (_, quad, uv_axes) in enumerate(_FACES):
            uvs = _face_uvs(box, quad, uv_axes)
            vt_lines += [f"vt {u:.6f} {v:.6f}" for u, v in uvs]
            if box.material.name != current:
                current = box.material.name
                f_lines.append(f"usemtl {current}")
            idx = [(base + q + 1, n_vt + k + 1, f_idx + 1) for k, q in enumerate(quad)]
            for tri in ((0, 1, 2), (0, 2, 3)):
                f_lines.append("f " + " ".join(f"{idx[t][0]}/{idx[t][1]}/{idx[t][2]}" for t in tri))
            n_vt += 4
    return "\n".join(lines + v_lines + vt_lines + vn_lines + f_lines) + "\n"


def mtl_text(materials: list[Material]) -> str:
    """MTL text for `materials`; textures are referenced as ../images/<file> (PartNet's layout)."""
    out = ["# iaao-twin built-in scene"]
    for m in materials:
        # Textured materials get a white Kd, as PartNet's MTLs: renderers multiply Kd by the texture.
        kd = (1.0, 1.0, 1.0) if m.texture else m.rgb
        out += [f"newmtl {m.name}", "illum 2", "d 1", "Ns 20",
                f"Kd {kd[0]:.4f} {kd[1]:.4f} {kd[2]:.4f}", "Ks 0.0500 0.0500 0.0500"]
        if m.texture:
            out.append(f"map_Kd ../images/{m.texture}")
        out.append("")
    return "\n".join(out)


def unique_materials(boxes: list[Box]) -> list[Material]:
    """The materials used by `boxes`, in first-use order."""
    seen: dict[str, Material] = {}
    for b in boxes:
        seen.setdefault(b.material.name, b.material)
    return list(seen.values())
