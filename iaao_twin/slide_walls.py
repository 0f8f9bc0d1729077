"""Continue a sliding part's walls into the body, where no camera saw them (pipeline stage 9, after TSDF).

A drawer that opens a little shows its front and the first centimetres of its sides and bottom; the rest
stays inside the body in both states and no camera sees it, so its TSDF mesh ends where the body's front
hid it (the built-in storage's drawers opened 13 and 22 cm: CD-m 75 and 48, nearly all of it missing
surface, while the one opened 30 cm, whose back the cameras saw from above, has 0.21).

A prismatic part's hidden surface can only run on along its slide. The part's surface is binned on a
voxel grid across the slide; in each cell its rearmost sample is where that line of surface was last seen.
A cell is continued when that end is a wall along the slide that vanished behind the base: of the views
of the more open state that saw the end, more saw the place just behind it covered by base pixels than by
the part's own (behind a drawer's back, seen from above, the part covers itself), and the end is the part's
own: no state's views saw it as the base's more than as the part's, each looking where the part had it
there (`_claimed_ends`; 101085 misaligned: its blade's mesh held the handle's surface around the mouth,
and walls continued from it followed the handle's cross-section, CD-m 1.79 with them, 0.58 without). From
each such end a column is marched backwards, a voxel at a time, and stops where
- a view of either state saw through the place (the column placed as the part was in that state);
- a base surface across the slide lies there with the part at its most closed (as seen, or fully closed
  where nothing seen ends it: see below): it cannot pass through the body (the inside of the body's back
  panel, a lid's pot). A base surface that only one state saw (no base point of the other state near it)
  stops nothing: it may be the part's own, labelled base (20411
  with depth noise: the open drawer's back, seen from above and labelled base, stopped the columns of one
  side wall 19 cm short, CD-m 3.76; 1.67 without it, the walls running on to the body's back; stopping
  a column only where such a surface stood in its state gave 0.79, but 12085's rack, whose noisy wires
  behind the seen ends are labelled base, then stopped after 8 voxels, CD-m 7.8 -> 13.2);
- one of the part's own panels across the slide is there (its back, seen from above).
The walls end together: at the part's own rearmost panel across them when it lies behind their seen ends,
else at the median of the columns' ends; a panel over the hull of the continued cells closes them there
where no view saw through it. Nothing is added when fewer than `min_columns` of the vanished ends run
`min_length_voxels` or more (a lid lifted off its pot: its rim ends in plain sight, above the pot), or
when more than `max_ran_out` of those ran out of the body without meeting anything: then nothing says
where the part ends (3763's cap, continued down the inside of its bottle, which no camera sees either). The
continuation is the surface of those columns (a voxel surface in the slide's frame), added to the part's
mesh; the twin's notes say how far it reaches.

With gravity (`up` given) a part that rises out of the top of its body gets nothing: it rests on the body
(a lid on its pot, a cap on its bottle), and what hides its lower rim is the body's opening, not a wall
running on below it. Where the lid sits inside its pot's rim, the rim's ends vanish behind the pot's walls
like a drawer's, and nothing the cameras saw stops the columns before the pot's bottom (100015 with depth
noise, whose TSDF reached 1.5 voxels further into the rim than clean: 322 columns, 0.12 units down, and a
panel across the pot, CD-m 0.34 -> 8.17). A telescoping part that rises (a pump's stem) stays as seen.

With gravity a part that slides horizontally also gets a floor: a drawer under another one
shows no camera its bottom, inside or out (the cameras look down, and the drawer above covers it), so its
bottom has no seen end to continue. A row of cells across the continued cells' span (the part's own
bottom's, where it was seen; else the lowest continued cell's) is marched back like the walls, from the
part's rearmost surface in each cell (its front's inside) to the walls' end, and stops where a view saw
through (the built-in storage's two lower drawers: CD-m 9.11 / 6.05 with the walls
alone, 1.69 / 0.47 with the floor).

Where a drawer was never seen at its most closed and nothing seen ends it (no back of its own), its
columns run to the body's panels with the part where it was seen most closed, as much too far as it could
still close (the storage's middle drawer, 5 cm open at the start: 7 cm too long). A closed drawer's front
rests on the body's rim, so the columns are marched again with the part closed that much further: from its
front panel's rear face to the body's rim (base points facing out of the body, within the part's outline,
behind that face; `_closing_travel`). Over 45 slides of the benches' default captures that estimate was
within 1 cm of the true travel on 28 (the storage's middle drawer 0.045 for 0.05, 12085's racks 0.097 for
0.105); 12085's noisy rack's walls end 3.9 voxels past its back instead of 19.7. On the pipeline's own
inputs (42 slides of 30 captures) 39 are within 1 cm since the front's face and the rim seen by both states
(`_closing_travel`). The joint's range then reaches that place too (reconstruct).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull, QhullError, cKDTree

from . import neighbours
from .gaussians import StateImages
from .joints import perpendicular_basis, transform_points
from .moving_parts import pixels, visibility_votes


@dataclass
class SlideWallsConfig:
    behind_voxels: float = 2.0  # a wall's end vanished when the place this far behind it was hidden by the base
    margin_voxels: float = 2.0  # depth tolerance of the see-through test
    min_free: int = 2  # views that must see through a place to stop a column there
    stop_cos: float = 0.7  # a base point whose normal is this close to the slide is a surface across it
    stop_radius_voxels: float = 1.5  # ... and stops a column passing this close
    own_skip_voxels: int = 3  # the part's own panels across the slide stop a column from this step on
    min_length_voxels: int = 4  # shorter continuations are not added
    min_columns: float = 0.1  # this fraction of the vanished ends must reach that length
    max_ran_out: float = 0.25  # ... and at most this fraction of those may run out of the body
    samples_per_voxel_area: float = 4.0  # surface samples of the part per voxel area (its cross-section)
    horizontal_cos: float = 0.3  # with `up`: a slide this close to horizontal gets a floor under its walls
    rising_cos: float = 0.9  # with `up`: a part sticking out this close to up rises out of the body's top
    static_radius_voxels: float = 2.0  # a base point with one of another state's this close was seen static
    min_back_share: float = 0.1  # the part's own back: a panel holding this share of its surface across the slide
    min_rim_points: int = 20  # the closing travel: points the front's rear face and the body's rim each need


@dataclass
class StateView:
    """One state as slide_walls sees it."""
    images: StateImages
    labels: list  # per view (H, W) int part index per pixel, -1 = none
    T_obs_from_start: np.ndarray  # (4, 4) start world -> this state's world, for the PART's points
    offset: float  # the part's displacement along the slide in this state, relative to the start


@dataclass
class SlideWalls:
    mesh: object  # trimesh.Trimesh, start world
    length: float  # the median column's length behind its seen end (metres)
    n_columns: int  # cross-section cells of the walls continued
    n_floor: int = 0  # cells of the floor under them (a horizontal slide with `up` given)
    travel: float = 0.0  # how much further than seen the part could close, where its columns were stopped
    closed_offset: float = 0.0  # the part's displacement along `direction` from the start at that place


def slide_walls(mesh, part: int, direction: np.ndarray, base_points: np.ndarray, base_normals: np.ndarray,
                views: list[StateView], voxel: float, config: SlideWallsConfig | None = None,
                seed: int = 0, up: np.ndarray | None = None,
                base_state: np.ndarray | None = None) -> SlideWalls | None:
    """The hidden continuation of a sliding part's walls, or None when nothing was hidden behind it.

    mesh : trimesh.Trimesh, part `part`'s TSDF mesh in the start world (the base is part 0).
    direction : (3,) the slide's direction in the start world.
    base_points, base_normals : (n, 3) the base's points and unit normals in the start world.
    views : each state's images, pixel labels, map from the start world and the part's offset there.
    voxel : cell size (metres).
    up : (3,) the world's up (gravity known), or None. A part sliding horizontally then also gets a floor
        under its walls, where no view saw through, and one rising out of the body's top gets nothing (see
        the module docstring).
    base_state : (n,) int, the index in `views` of the state each base point was seen in; None: every base
        point counts as seen in all states. Only base surfaces seen static stop a column.
    """
    cfg = config or SlideWallsConfig()
    d = np.asarray(direction, dtype=np.float64)
    d /= np.linalg.norm(d)
    B, Bn = np.asarray(base_points, np.float64), np.asarray(base_normals, np.float64)
    if len(B) < 10 or len(mesh.faces) == 0 or len(views) == 0:
        return None
    n_samples = int(np.clip(cfg.samples_per_voxel_area * mesh.area / voxel**2, 2000, 400_000))
    X, face = _sample(mesh, n_samples, seed)
    # "out": the way the part sticks out of the body; the body lies behind it
    out = d if (X.mean(0) - np.median(B, 0)) @ d >= 0 else -d
    if up is not None and out @ np.asarray(up, float) > cfg.rising_cos:
        return None
    offsets = np.array([v.offset * (d @ out) for v in views])  # along out
    closed, opened = float(offsets.min()), views[int(np.argmax(offsets))]
    e1, e2 = perpendicular_basis(out)
    s = X @ out
    uv = np.stack([X @ e1, X @ e2], 1)
    lo = uv.min(0) - voxel
    ij = np.floor((uv - lo) / voxel).astype(int)
    shape = tuple(ij.max(0) + 2)
    flat = np.ravel_multi_index(ij.T, shape)
    # each cell's rearmost sample: where the part's surface along that line was last seen
    order = np.lexsort((s, flat))
    first = order[np.r_[True, flat[order][1:] != flat[order][:-1]]]
    cell, s_end = flat[first], s[first]
    margin = cfg.margin_voxels * voxel
    along = np.abs(mesh.face_normals[face[first]] @ out) < cfg.stop_cos  # walls run along the slide
    cut = along & _vanished(X[first], X[first] - cfg.behind_voxels * voxel * out, part, opened, margin)
    if cut.any():
        cut[cut] = ~_claimed_ends(X[first[cut]], part, views, margin)
    cell, s_end = cell[cut], s_end[cut]
    if len(cell) < 4:
        return None
    ci, cj = np.unravel_index(cell, shape)
    centres = (lo + (np.stack([ci, cj], 1) + 0.5) * voxel) @ np.stack([e1, e2])
    max_steps = int(np.ceil((s_end.max() - (B @ out).min()) / voxel)) + 1
    if max_steps < cfg.min_length_voxels:
        return None
    facing = np.abs(Bn @ out) >= cfg.stop_cos
    if base_state is not None:
        facing &= _seen_static(B, np.asarray(base_state), cfg.static_radius_voxels * voxel)
    stop_tree = cKDTree(B[facing]) if facing.any() else None
    facing_out = mesh.face_normals[face] @ out  # (n,) each sample's normal . out
    across = np.abs(facing_out) >= cfg.stop_cos  # the part's own panels across the slide
    own_tree = cKDTree(X[across]) if across.any() else None
    radius = cfg.stop_radius_voxels * voxel

    def unseen(P):
        """(len(P),) bool: no view of either state saw through P (start world, the part at its start)."""
        ok = np.ones(len(P), bool)
        for v in views:
            ok &= visibility_votes(transform_points(v.T_obs_from_start, P), v.images, margin,
                                  dropouts="unknown")[0] < cfg.min_free
        return ok

    def base_panel(P, at):
        """(len(P),) bool: a base surface across the slide is at P with the part moved to `at` along out
        (its most closed place: as seen, or fully closed)."""
        if stop_tree is None:
            return np.zeros(len(P), bool)
        return np.isfinite(neighbours.query(stop_tree, P + at * out, distance_upper_bound=radius)[0])

    def own_panel(P):
        """(len(P),) bool: one of the part's own panels across the slide is at P (a drawer's back)."""
        if own_tree is None:
            return np.zeros(len(P), bool)
        return np.isfinite(neighbours.query(own_tree, P, distance_upper_bound=radius)[0])

    k = np.arange(1, max_steps + 1)
    P = (centres[:, None, :] + (s_end[:, None, None] - k[None, :, None] * voxel) * out).reshape(-1, 3)
    shape2 = (len(ci), max_steps)
    see = unseen(P).reshape(shape2)
    own = np.zeros(shape2, bool)
    # a column also ends at the part's own panel across it, past the rounded rim where its wall was cut
    own[:, cfg.own_skip_voxels:] = own_panel(P).reshape(shape2)[:, cfg.own_skip_voxels:]

    def columns(at):
        """Each column's length (voxels), which reach the body's inside, and whether the walls hold, with
        the part at `at` for the base's panels."""
        allowed = see & ~own & ~base_panel(P, at).reshape(shape2)
        length = np.where(allowed.all(1), max_steps, np.argmin(allowed, axis=1))
        long = length >= cfg.min_length_voxels
        # a column must end inside the body: one that ran out of it met nothing that held the part's end.
        # When many do, nothing says where the part ends (a cap's skirt continued down the inside of its
        # bottle, which no camera sees either: 48 of 77 ran out on 3763; none on the drawers)
        ran_out = long & (length >= max_steps)
        reach = long & ~ran_out
        holds = ran_out.sum() <= cfg.max_ran_out * long.sum() and reach.mean() >= cfg.min_columns
        return length, reach, holds

    at = closed
    length, reach, holds = columns(at)
    if not holds:
        return None
    # the walls end together: at the part's own panel across them behind their seen ends (a drawer's
    # back, seen from above), else at the median of the reaching columns' ends
    s_own = _own_back(s[across], float(np.median(s_end[reach])) - cfg.min_length_voxels * voxel, voxel,
                      cfg.min_back_share)
    if s_own is None:
        # nothing seen ends the part: its columns stop at the body's panels with the part fully closed,
        # its front on the body's rim, not where it was seen most closed (see the module docstring)
        state = np.zeros(len(B), int) if base_state is None else np.asarray(base_state)
        travel = _closing_travel(s + closed, facing_out, uv, B, Bn, state, out, voxel, cfg.stop_cos,
                                 cfg.min_rim_points)
        if travel > voxel:
            length2, reach2, holds2 = columns(closed - travel)
            if holds2:
                length, reach, at = length2, reach2, closed - travel
    s_back = float(np.median(s_end[reach] - length[reach] * voxel))
    if s_own is not None:
        s_back = max(s_back, s_own)
    steps = np.clip(np.floor((s_end - s_back) / voxel + 1e-6), 0, length).astype(int) * reach
    back = _hull_cells(ci[reach], cj[reach], shape)
    wall_steps, f_steps = steps, np.zeros(0, int)
    if up is not None and abs(out @ np.asarray(up, float)) < cfg.horizontal_cos:
        # a floor under the walls, across their span, from the part's rearmost seen surface in each cell
        # (its front's inside) back to the walls' end: at the part's own bottom where that was seen, else
        # at the lowest continued cell (always the lowest, a stray column beside asym_desk's drawer, a
        # base panel labelled with it, reached 5 cm lower and the floor went there, CD-m 0.22 -> 0.66)
        row = _seen_bottom_row(mesh.face_normals[face], s, ij, ci[reach], cj[reach], e1, e2,
                               np.asarray(up, float), voxel)
        fi, fj, fs = _floor_cells(ci[reach], cj[reach], e1, e2, np.asarray(up, float),
                                  np.unravel_index(flat[first], shape), s[first], s_end[reach], row)
        if len(fi):
            k2 = np.arange(1, max_steps + 1)
            fc = (lo + (np.stack([fi, fj], 1) + 0.5) * voxel) @ np.stack([e1, e2])
            Pf = (fc[:, None, :] + (fs[:, None, None] - k2[None, :, None] * voxel) * out).reshape(-1, 3)
            ok_f = (unseen(Pf) & ~base_panel(Pf, at)).reshape(len(fi), max_steps)
            f_len = np.where(ok_f.all(1), max_steps, np.argmin(ok_f, axis=1))
            f_steps = np.clip(np.floor((fs - s_back) / voxel + 1e-6), 0, f_len).astype(int)
            ci, cj = np.r_[ci, fi], np.r_[cj, fj]
            s_end, steps = np.r_[s_end, fs], np.r_[steps, f_steps]
    bi, bj = np.nonzero(back)
    bcentres = (lo + (np.stack([bi, bj], 1) + 0.5) * voxel) @ np.stack([e1, e2])
    Pb = bcentres + (s_back - 0.5 * voxel) * out
    # the body's panels are looked for where the columns ended, as the columns' own test did: with the part
    # fully closed its back rests against the body's back, within the stop radius of the back's layer (the
    # built-in storage's middle drawer at 32 x 256 px lost all 7,607 cells of its back, CD-m 2.91 -> 0.35)
    ok_back = unseen(Pb) & ~base_panel(Pb + 0.5 * voxel * out, at)
    # layer m spans s in [s_top - (m + 1) voxel, s_top - m voxel]
    s_top = float(s_end.max())
    layer = lambda x: np.floor((s_top - x) / voxel + 1e-6).astype(int)  # noqa: E731
    m_back = int(layer(s_back))
    occ = np.zeros(shape + (m_back + 1,), bool)
    m0 = layer(s_end)
    for i, j, a, n in zip(ci, cj, m0, steps):
        if n > 0:
            occ[i, j, a:min(a + n, m_back) + 1] = True
    occ[bi[ok_back], bj[ok_back], m_back] = True
    if not occ.any():
        return None
    verts, faces = _voxel_surface(occ)
    W = (lo[0] + verts[:, :1] * voxel) * e1 + (lo[1] + verts[:, 1:2] * voxel) * e2 \
        + (s_top - verts[:, 2:3] * voxel) * out
    import trimesh

    walls = trimesh.Trimesh(W, faces, process=True)
    if walls.volume < 0:  # (e1, e2, -out) is left-handed: the squares were wound inwards
        walls.invert()
    colors = _colors(mesh)
    if colors is not None:
        _, nn = cKDTree(mesh.vertices).query(walls.vertices)
        walls.visual.vertex_colors = colors[nn]
    return SlideWalls(mesh=walls, length=float(np.median(wall_steps[wall_steps > 0]) * voxel)
                      if wall_steps.any() else 0.0, n_columns=int(np.count_nonzero(wall_steps)),
                      n_floor=int(np.count_nonzero(f_steps)), travel=closed - at,
                      closed_offset=float(at * (d @ out)))


def _seen_static(B: np.ndarray, state: np.ndarray, radius: float) -> np.ndarray:
    """(n,) bool: base points B (n, 3), seen in states `state` (n,), that another state's base points come
    within `radius` of (every point when only one state is given)."""
    static = np.ones(len(B), bool)
    for k in np.unique(state):
        own, other = state == k, state != k
        if other.any():
            static[own] = np.isfinite(cKDTree(B[other]).query(B[own], distance_upper_bound=radius)[0])
    return static


def _vanished(ends: np.ndarray, behind: np.ndarray, part: int, view: StateView, margin: float) -> np.ndarray:
    """(n,) bool: the part's surface ends (n, 3) (start world) vanished behind the base, in `view`'s
    state: of the views that saw an end, more saw the place behind it (n, 3) covered by base pixels
    (label 0: a base surface there or in front of it) than by the part's own. A drawer's wall is last
    seen where the body's front hides it; behind a closed end (a drawer's back seen from above) the part
    covers itself."""
    obs = view.images
    E, Bh = (transform_points(view.T_obs_from_start, x) for x in (ends, behind))
    base, own = np.zeros(len(E), int), np.zeros(len(E), int)
    for v in range(obs.depth_m.shape[0]):
        r_e, c_e, z_e, ok_e = pixels(E, obs, v)
        r_b, c_b, z_b, ok_b = pixels(Bh, obs, v)
        ok = ok_e & ok_b
        d_e = np.where(ok, obs.depth_m[v, r_e * ok, c_e * ok], 0)
        seen = ok & (d_e > 0) & (np.abs(d_e - z_e) <= margin)
        d_b = np.where(seen, obs.depth_m[v, r_b * seen, c_b * seen], 0)
        hidden = seen & (d_b > 0) & (d_b <= z_b + margin)  # a surface at the place or in front of it
        lab = view.labels[v][r_b * hidden, c_b * hidden]
        base += hidden & (lab == 0)
        own += hidden & (lab == part)
    return base > own


def _floor_cells(ci, cj, e1, e2, up, all_cells, all_s, s_end, row: int | None = None):
    """The floor row under continued cells (ci, cj): (rows (f,), columns (f,), s (f,) where each starts).

    The row is `row` (the seen bottom's), else the continued cells' lowest along `up`; it spans their
    extent across it. A floor cell
    starts at the part's rearmost sample in it (all_cells (rows, columns) and all_s of every cell's
    rearmost sample), else at the continued cells' median start s_end.
    """
    A = np.stack([e1, e2])  # (2, 3): grid axes in the world
    a = int(np.argmax(np.abs(A @ up)))  # the grid axis closest to up
    if abs(A[a] @ up) < 0.9:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0)
    idx = np.stack([ci, cj], 1)
    h = idx[:, a] * np.sign(A[a] @ up)
    if row is None:
        row = int(idx[np.argmin(h), a])
    other = idx[:, 1 - a]
    span = np.arange(other.min(), other.max() + 1)
    cells = np.zeros((len(span), 2), int)
    cells[:, a], cells[:, 1 - a] = row, span
    start = np.full(len(span), float(np.median(s_end)))
    lut = {(int(i), int(j)): float(v) for i, j, v in zip(all_cells[0], all_cells[1], all_s)}
    for n, (i, j) in enumerate(cells):
        if (int(i), int(j)) in lut:
            start[n] = lut[(int(i), int(j))]
    taken = set(zip(ci.tolist(), cj.tolist()))
    keep = np.array([(int(i), int(j)) not in taken for i, j in cells], bool)
    return cells[keep, 0], cells[keep, 1], start[keep]


def _seen_bottom_row(normals, s, ij, ci, cj, e1, e2, up, voxel, front_voxels: float = 6.0,
                     band: float = 0.25, cover: float = 0.5) -> int | None:
    """The grid row of the part's own bottom where it was seen, else None: its samples (face normals
    (n, 3), s (n,) along the slide, grid cells ij (n, 2)) on horizontal panels more than front_voxels
    behind the part's front, in the lowest `band` of the continued cells' (ci, cj) height, across `cover`
    of their span (their median row)."""
    A = np.stack([e1, e2])
    a = int(np.argmax(np.abs(A @ up)))
    sign = np.sign(A[a] @ up)
    cells = np.stack([ci, cj], 1)
    h = cells[:, a] * sign
    span = cells[:, 1 - a]
    flat = (np.abs(normals @ up) > 0.9) & (s < s.max() - front_voxels * voxel) \
        & (ij[:, a] * sign <= h.min() + band * (h.max() - h.min())) \
        & (ij[:, 1 - a] >= span.min()) & (ij[:, 1 - a] <= span.max())
    if len(np.unique(ij[flat, 1 - a])) < cover * (span.max() - span.min() + 1):
        return None
    return int(np.median(ij[flat, a]))


def _sample(mesh, n: int, seed: int):
    """n area-weighted points on a trimesh (n, 3) and their faces (n,)."""
    import trimesh

    pts, face = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts, np.float64), np.asarray(face)


def _colors(mesh):
    """(n_vertices, 4) uint8 vertex colours of a trimesh, or None."""
    vc = getattr(mesh.visual, "vertex_colors", None)
    if vc is None or len(vc) != len(mesh.vertices):
        return None
    return np.asarray(vc).astype(np.uint8)


def _own_back(s_across: np.ndarray, before: float, voxel: float, share: float) -> float | None:
    """Where the part's own back lies along the slide, or None: the densest slab (3 voxels thick) of its
    surface samples across the slide (positions s_across (n,) along it) behind `before`, when that slab
    holds `share` of them (a panel, not stray pieces: under depth noise 4 % of asym_desk's drawer's
    across-facing surface lay behind its seen ends, spread over 17 cm, and its walls stopped 25 cm short).
    Returns the slab's rearmost position (1 % quantile)."""
    behind = s_across[s_across < before]
    if len(behind) < share * max(len(s_across), 1):
        return None
    b = np.floor(behind / voxel).astype(int)
    counts = np.bincount(b - b.min())
    dense = np.convolve(counts, np.ones(3, int), mode="same")
    centre = (int(np.argmax(dense)) + b.min() + 0.5) * voxel
    slab = behind[np.abs(behind - centre) <= 1.5 * voxel]
    if len(slab) < share * len(s_across):
        return None
    return float(np.quantile(slab, 0.01))


def _hull_cells(ci: np.ndarray, cj: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(shape) bool: the grid cells whose centres lie in the convex hull of cells (ci, cj)."""
    pts = np.stack([ci, cj], 1).astype(float)
    out = np.zeros(shape, bool)
    try:
        hull = ConvexHull(pts)
    except QhullError:  # collinear cells: the cells themselves
        out[ci, cj] = True
        return out
    gi, gj = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
    q = np.stack([gi.ravel(), gj.ravel()], 1).astype(float)
    inside = np.all(q @ hull.equations[:, :2].T + hull.equations[:, 2] <= 1e-9, axis=1)
    out.ravel()[inside] = True
    out[ci, cj] = True
    return out


def _voxel_surface(occ: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Boundary squares of an occupancy grid (A, B, M) bool: vertices (k, 3) in grid-corner units (cell
    (a, b, m) spans [a, a + 1] x [b, b + 1] x [m, m + 1]) and triangles (f, 3), facing out."""
    pad = np.pad(occ, 1)
    quads = []
    # for each axis and side: cells whose neighbour that way is empty get the square between them
    for axis in range(3):
        for side in (-1, 1):
            nb = np.roll(pad, -side, axis=axis)
            a, b, m = np.nonzero(pad & ~nb)
            c = np.stack([a, b, m], 1) - 1  # back to occ's indices
            if side == 1:
                c[:, axis] += 1
            quads.append(_squares(c, axis, side))
    q = np.concatenate(quads)  # (k, 4, 3) corners
    verts, inv = np.unique(q.reshape(-1, 3), axis=0, return_inverse=True)
    inv = inv.reshape(-1, 4)
    faces = np.concatenate([inv[:, [0, 1, 2]], inv[:, [0, 2, 3]]])
    return verts.astype(np.float64), faces


def _squares(c: np.ndarray, axis: int, side: int) -> np.ndarray:
    """(k, 4, 3) corners of the unit squares at corner points c (k, 3) across `axis`, wound to face `side`."""
    u, v = [a for a in range(3) if a != axis]
    du, dv = np.zeros(3, int), np.zeros(3, int)
    du[u], dv[v] = 1, 1
    if (side < 0) != (axis == 1):  # du x dv along +axis for axes 0 and 2, -axis for 1
        du, dv = dv, du
    return np.stack([c, c + du, c + du + dv, c + dv], 1)


def _closing_travel(s_closed: np.ndarray, along: np.ndarray, uv: np.ndarray, B: np.ndarray, Bn: np.ndarray,
                    state: np.ndarray, out: np.ndarray, voxel: float, min_cos: float, min_points: int) -> float:
    """How much further than where it was seen most closed the part could close (metres, >= 0).

    The part's surface samples: s_closed (n,) their positions along `out` with the part most closed, along
    (n,) their normals . out, uv (n, 2) their places across the slide (perpendicular_basis(out)). A closed
    front rests on the body's rim: from the front panel's rear face to the rim. The front panel's face is
    the densest voxel slab of the samples facing out (along > min_cos) in the part's front half (its
    median): a handle stands in front of it, and its rear face, not the panel's, lay in the front quarter
    of a part whose hidden walls were not yet continued (the built-in storage's middle drawer at 32 x 256
    px: 0.070 for 0.05). The rear face is the median position of the samples facing back into the body
    (along < -min_cos) within a quarter of the part's length behind that face. The rim: the base points B
    (m, 3), normals Bn, that face out of the body within the part's outline and lie behind the rear face
    (up to 2 voxels in front of it), their 0.98 quantile taken per state (state (m,): where each was seen)
    and the least of those kept, since the body's rim is where both states saw it (the same drawer: 93
    base points of the end state only, at the outline's sides 0.5-2 cm in front of the rim). 0 when the
    front, its rear face or every state's rim has fewer than min_points points.
    """
    length = s_closed.max() - s_closed.min()
    front = (along > min_cos) & (s_closed > s_closed.max() - 0.5 * length)
    if front.sum() < min_points:
        return 0.0
    slab = np.floor((s_closed[front] - s_closed.min()) / voxel).astype(int)
    s_face = float(np.median(s_closed[front][slab == np.argmax(np.bincount(slab))]))
    rear = (along < -min_cos) & (s_closed < s_face) & (s_closed >= s_face - 0.25 * length)
    if rear.sum() < min_points:
        return 0.0
    s_rear = float(np.median(s_closed[rear]))
    e1, e2 = perpendicular_basis(out)
    uv_b = np.stack([B @ e1, B @ e2], 1)
    lo, hi = np.quantile(uv, 0.01, axis=0), np.quantile(uv, 0.99, axis=0)
    s_b = B @ out
    rim = np.all((uv_b >= lo) & (uv_b <= hi), axis=1) & (Bn @ out > min_cos) & (s_b < s_rear + 2 * voxel)
    ends = [np.quantile(s_b[rim & (state == k)], 0.98) for k in np.unique(state)
            if np.count_nonzero(rim & (state == k)) >= min_points]
    if not ends:
        return 0.0
    return max(0.0, s_rear - float(min(ends)))


def _claimed_ends(ends: np.ndarray, part: int, views: list[StateView], margin: float) -> np.ndarray:
    """(n,) bool: surface ends (n, 3) (start world, the part at its start) that more views of some state saw
    as base surface than as the part's own, each state looking where the part had them there (part_mesh's
    claimed test): body surface that the part's mesh holds, whose walls would run along the body. 101085
    misaligned: its blade's mesh held the handle's surface around the mouth, and walls continued from there
    followed the handle's cross-section (8,236 faces, median 6 mm from the body, 68 mm from the blade)."""
    from .part_mesh import _claimed, seen_labelled

    return _claimed({i: seen_labelled(transform_points(v.T_obs_from_start, ends), v.images, v.labels, part, margin)
                     for i, v in enumerate(views)})
