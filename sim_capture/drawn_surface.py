"""The surface a renderer draws of a mesh file: texels of a cut-out texture cut away (ground-truth meshes).

Some PartNet-Mobility parts are drawn with a cut-out texture: 12085's dishwasher racks are a few large
quads per wall whose texture is 81 % transparent, and SAPIEN draws only the wires (alpha test). Ground truth
that kept the whole quads counted 8.6 square units of surface that no camera can see and no reconstruction
can hold (12085's racks: 9.9 square units of quads, 1.3 of them drawn). The GT meshes hold what is drawn:
each textured face with a texture that has transparent texels is replaced by the runs of its texels that are
drawn (alpha >= ALPHA_CUT), as flat quads in the face's plane; every other face is kept as it is.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

ALPHA_CUT = 128  # the renderer's alpha test: a texel below this alpha (of 255) is not drawn
MAX_TEXELS_PER_FACE = 4_000_000  # a face whose texture repeats more often than this is kept whole


def load_drawn(path: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(vertices (n, 3) float64, faces (m, 3) int64) of the drawn surface of an OBJ file whose materials
    have a cut-out texture, or None when none has one (the file is drawn whole)."""
    import trimesh
    from trimesh.resolvers import FilePathResolver

    if Path(path).suffix.lower() != ".obj" or not _has_alpha_texture(Path(path)):
        return None
    try:
        loaded = trimesh.load(path, process=False, resolver=FilePathResolver(path, allow_anywhere=True))
    except Exception:  # the caller's geometry-only load reports an unreadable file
        return None
    meshes = loaded.dump() if isinstance(loaded, trimesh.Scene) else [loaded]
    alphas = [_cut_alpha(m) for m in meshes]
    if all(a is None for a in alphas):
        return None
    verts, faces, n = [], [], 0
    for m, alpha in zip(meshes, alphas):
        if alpha is None:
            v, f = np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)
        else:
            v, f = drawn_texels(np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64),
                                np.asarray(m.visual.uv, np.float64), alpha)
        verts.append(v)
        faces.append(f + n)
        n += len(v)
    return np.concatenate(verts), np.concatenate(faces)


def _has_alpha_texture(obj: Path) -> bool:
    """Whether one of the OBJ's material libraries names a texture image with an alpha channel (a cheap
    test before loading the file with its materials)."""
    from PIL import Image

    try:
        libs = [line.split(maxsplit=1)[1].strip() for line in obj.read_text(errors="replace").splitlines()
                if line.startswith("mtllib ")]
        for lib in libs:
            mtl = obj.parent / lib
            if not mtl.is_file():
                continue
            for line in mtl.read_text(errors="replace").splitlines():
                parts = line.split()
                if len(parts) >= 2 and parts[0] in ("map_Kd", "map_d"):
                    img = mtl.parent / parts[-1]
                    if img.is_file():
                        with Image.open(img) as im:
                            if _has_alpha_channel(im):
                                return True
    except (OSError, IndexError):
        return False
    return False


def _has_alpha_channel(image) -> bool:
    """Whether a PIL image carries transparency (an alpha channel or a transparent palette entry)."""
    return image.mode in ("RGBA", "LA", "PA") or "transparency" in image.info


def _cut_alpha(mesh) -> np.ndarray | None:
    """(h, w) uint8 alpha of a mesh's texture when it has texels that are not drawn, else None."""
    visual = getattr(mesh, "visual", None)
    image = getattr(getattr(visual, "material", None), "image", None)
    if image is None or getattr(visual, "uv", None) is None or len(visual.uv) != len(mesh.vertices):
        return None
    if not _has_alpha_channel(image):
        return None
    alpha = np.asarray(image.convert("RGBA"))[..., 3]
    return alpha if (alpha < ALPHA_CUT).any() else None


def drawn_texels(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, alpha: np.ndarray,
                 cut: int = ALPHA_CUT) -> tuple[np.ndarray, np.ndarray]:
    """The drawn part of a textured mesh: for every face, the texels whose centres lie in the face's UV
    triangle and whose alpha is >= cut, merged into runs along texture rows, each run a quad in the face's
    plane (two triangles). Textures repeat (UVs outside [0, 1] wrap), OBJ convention (v up).

    vertices (n, 3), faces (m, 3), uv (n, 2) per vertex, alpha (h, w) uint8.
    Returns vertices (k, 3) and faces (f, 3) of the drawn surface.
    """
    h, w = alpha.shape
    T = np.stack([uv[:, 0] * w, (1.0 - uv[:, 1]) * h], 1)  # texel coordinates (x right, y down)
    out_v, out_f, n = [], [], 0
    for face in faces:
        t, p = T[face], vertices[face]
        A = np.stack([t[1] - t[0], t[2] - t[0]], 1)  # (2, 2) texel offsets of the face's edges
        det = np.linalg.det(A)
        lo, hi = np.floor(t.min(0)).astype(int), np.ceil(t.max(0)).astype(int)
        n_texels = (hi - lo).prod()
        if abs(det) < 1e-9 or n_texels > MAX_TEXELS_PER_FACE:
            # no texture extent (one texel's alpha) or a texture repeated very often: kept or cut whole
            c = np.floor(t.mean(0)).astype(int)
            if abs(det) >= 1e-9 or alpha[c[1] % h, c[0] % w] >= cut:
                out_v.append(p)
                out_f.append(np.array([[n, n + 1, n + 2]]))
                n += 3
            continue
        xs, ys = np.arange(lo[0], hi[0]), np.arange(lo[1], hi[1])
        X, Y = np.meshgrid(xs, ys)  # (rows, columns) texel indices
        b = np.linalg.solve(A, np.stack([X.ravel() + 0.5 - t[0, 0], Y.ravel() + 0.5 - t[0, 1]]))
        inside = (b[0] >= -1e-9) & (b[1] >= -1e-9) & (b[0] + b[1] <= 1 + 1e-9)
        keep = (inside & (alpha[Y.ravel() % h, X.ravel() % w] >= cut)).reshape(X.shape)
        if not keep.any():
            continue
        # runs of drawn texels along each row: [x0, x1) texel columns
        pad = np.pad(keep, ((0, 0), (1, 1))).astype(np.int8)
        step = np.diff(pad, axis=1)
        r0, c0 = np.nonzero(step == 1)
        _, c1 = np.nonzero(step == -1)  # the same rows, in the same order
        x0, x1, y = xs[0] + c0, xs[0] + c1, ys[0] + r0
        corners = np.stack([np.stack([x0, y], 1), np.stack([x1, y], 1), np.stack([x1, y + 1], 1),
                            np.stack([x0, y + 1], 1)], 1).astype(np.float64)  # (runs, 4, 2)
        M = np.stack([p[1] - p[0], p[2] - p[0]], 1) @ np.linalg.inv(A)  # (3, 2) texel offset -> 3D offset
        polys = _clip_to_triangle(corners, t)
        for m in sorted({len(q) for q in polys}):
            q = np.array([q for q in polys if len(q) == m])  # (runs, m, 2), wound as the corners were
            k = len(q)
            # fan triangles; the corners run the texel orientation's way, which M keeps when det > 0
            fan = np.stack([np.zeros(m - 2, int), np.arange(1, m - 1), np.arange(2, m)], 1)
            if det < 0:
                fan = fan[:, ::-1]
            out_v.append((p[0] + (q - t[0]) @ M.T).reshape(-1, 3))
            out_f.append(((n + m * np.arange(k))[:, None, None] + fan[None]).reshape(-1, 3))
            n += m * k
    if not out_v:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    V, F = np.concatenate(out_v), np.concatenate(out_f).astype(np.int64)
    # clipping leaves slivers where a triangle's edge runs through texel corners
    area2 = np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    return V, F[area2 > 1e-12 * max(float(area2.max()), 1e-300)]


def _clip_to_triangle(rects: np.ndarray, t: np.ndarray) -> list[np.ndarray]:
    """Texel runs (r, 4, 2) clipped to the triangle t (3, 2) (texel space): a polygon (m, 2) per run, m >= 3
    (runs whose corners all lie inside are kept as they are; a run's centre-inside texels keep it non-empty)."""
    sign = np.sign((t[1, 0] - t[0, 0]) * (t[2, 1] - t[0, 1]) - (t[1, 1] - t[0, 1]) * (t[2, 0] - t[0, 0]))
    edges = [(t[i], t[(i + 1) % 3]) for i in range(3)]

    def side(P, a, b):  # > 0 inside (the triangle's own orientation)
        return sign * ((b[0] - a[0]) * (P[..., 1] - a[1]) - (b[1] - a[1]) * (P[..., 0] - a[0]))

    inside = np.all([np.all(side(rects, a, b) >= -1e-9, axis=1) for a, b in edges], axis=0)
    out = []
    for poly, ok in zip(rects, inside):
        if not ok:
            for a, b in edges:  # Sutherland-Hodgman against each edge's half-plane
                if len(poly) == 0:
                    break
                s_ = side(poly, a, b)
                nxt = []
                for i in range(len(poly)):
                    j = (i + 1) % len(poly)
                    if s_[i] >= 0:
                        nxt.append(poly[i])
                    if (s_[i] > 0 and s_[j] < 0) or (s_[i] < 0 and s_[j] > 0):
                        f = s_[i] / (s_[i] - s_[j])
                        nxt.append(poly[i] + f * (poly[j] - poly[i]))
                poly = np.array(nxt)
        if len(poly) >= 3:
            out.append(poly)
    return out
