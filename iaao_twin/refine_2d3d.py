"""Stage 7 (2D-3D): refine a part's rigid motion against the other state's images (the paper's 2D-3D
matching idea), with torch autograd on the CPU.

The part's start-state points, moved by the candidate motion, are projected into the end-state views; where
a view sees them (not hidden behind something nearer), the observed depth must equal the point's depth, the
pixel must be an object pixel and its colour must match the point's. The same is done in reverse: the
part's end-state points, moved back, against the start-state views. The motion update is a twist
xi = (rotation vector, translation) applied on the left, optimised with Adam on a robust (Geman-McClure)
loss; images are sampled bilinearly so that gradients flow through the pixel coordinates.

ICP only sees geometry; colour fixes what geometry leaves free (a flat door front sliding in its plane).
The result is kept only when the loss (same sampled points and views) went down.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Refine2D3DConfig:
    iters: int = 60
    lr_rot: float = 2e-3  # radians per step (Adam's scale)
    lr_trans: float = 1e-3  # metres per step
    max_points: int = 3000  # per direction, subsampled for speed
    max_views: int = 12  # per direction: the views that see most of the part
    w_depth: float = 1.0
    w_mask: float = 0.3
    w_color: float = 0.5
    depth_scale_vox: float = 1.0  # robust scale of the depth residual, in voxels
    decay: float = 0.93  # learning-rate factor per step


def _view_tensors(images, views):
    import torch

    depth = torch.from_numpy(images.depth_m[views].astype(np.float32))[:, None]  # (V, 1, H, W)
    rgb = torch.from_numpy(images.rgb[views].astype(np.float32) / 255.0).permute(0, 3, 1, 2)  # (V, 3, H, W)
    mask = (depth > 0).float() if images.mask is None else \
        torch.from_numpy(images.mask[views].astype(np.float32))[:, None]
    T_cam_world = np.linalg.inv(images.T_world_cam_gl[views])
    return depth, rgb, mask, torch.from_numpy(T_cam_world.astype(np.float32))


def _twist(xi):
    """(4, 4) torch transform exp of the twist (6,) = (rotation vector, translation), Rodrigues."""
    import torch

    w, t = xi[:3], xi[3:]
    th = torch.sqrt((w * w).sum() + 1e-12)
    k = w / th
    Kx = torch.zeros(3, 3, dtype=xi.dtype)
    Kx[0, 1], Kx[0, 2], Kx[1, 0] = -k[2], k[1], k[2]
    Kx[1, 2], Kx[2, 0], Kx[2, 1] = -k[0], -k[1], k[0]
    R = torch.eye(3, dtype=xi.dtype) + torch.sin(th) * Kx + (1 - torch.cos(th)) * (Kx @ Kx)
    T = torch.eye(4, dtype=xi.dtype)
    T = T.clone()
    T[:3, :3] = R
    T[:3, 3] = t
    return T


class _Term:
    """One direction: points (n, 3) with colours (n, 3), mapped by M(xi) into the target state's world,
    compared with that state's views."""

    def __init__(self, points, colors, images, T_pre, T_post, cfg: Refine2D3DConfig, margin: float, rng):
        import torch

        idx = rng.choice(len(points), min(cfg.max_points, len(points)), replace=False)
        self.P = torch.from_numpy(points[idx].astype(np.float32))
        self.C = torch.from_numpy(colors[idx].astype(np.float32))
        self.images, self.cfg, self.margin = images, cfg, margin
        self.T_pre = torch.from_numpy(T_pre.astype(np.float32))  # applied before the motion
        self.T_post = torch.from_numpy(T_post.astype(np.float32))  # applied after it (into target world)
        views = self._best_views(points[idx], T_post @ T_pre)
        self.depth, self.rgb, self.mask, self.T_cw = _view_tensors(images, views)
        K = images.K_cv
        self.fx, self.fy, self.cx, self.cy = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
        self.H, self.W = images.depth_m.shape[1:]

    def _best_views(self, pts, T):
        """Indices of the views where most of the (n, 3) points are seen (depth agrees within margin)."""
        im = self.images
        V, H, W = im.depth_m.shape
        X = pts @ T[:3, :3].T + T[:3, 3]
        K = im.K_cv
        counts = np.zeros(V, dtype=int)
        for v in range(V):
            Tc = np.linalg.inv(im.T_world_cam_gl[v])
            Xc = X @ Tc[:3, :3].T + Tc[:3, 3]
            z = -Xc[:, 2]
            ok = z > 1e-3
            u = np.floor(K[0, 0] * Xc[:, 0] / np.where(ok, z, 1) + K[0, 2]).astype(int)
            r = np.floor(-K[1, 1] * Xc[:, 1] / np.where(ok, z, 1) + K[1, 2]).astype(int)
            ok &= (u >= 0) & (u < W) & (r >= 0) & (r < H)
            d = im.depth_m[v, r[ok], u[ok]]
            counts[v] = int(np.sum(np.abs(d - z[ok]) < self.margin))
        order = np.argsort(-counts, kind="stable")
        return np.sort(order[: self.cfg.max_views])

    def loss(self, M):
        """Mean robust disagreement (scalar tensor) for the motion M (4, 4) (torch)."""
        import torch
        import torch.nn.functional as F

        T = self.T_post @ M @ self.T_pre
        X = self.P @ T[:3, :3].T + T[:3, 3]  # (n, 3) target world
        Xc = torch.einsum("vij,nj->vni", self.T_cw[:, :3, :3], X) + self.T_cw[:, None, :3, 3]  # (V, n, 3) GL
        z = -Xc[..., 2]
        zc = z.clamp(min=1e-4)
        u = self.fx * Xc[..., 0] / zc + self.cx
        r = self.fy * -Xc[..., 1] / zc + self.cy
        grid = torch.stack([2 * u / self.W - 1, 2 * r / self.H - 1], -1)[:, :, None]  # (V, n, 1, 2)
        d = F.grid_sample(self.depth, grid, align_corners=False, mode="bilinear").squeeze(-1).squeeze(1)
        m = F.grid_sample(self.mask, grid, align_corners=False).squeeze(-1).squeeze(1)
        c = F.grid_sample(self.rgb, grid, align_corners=False).squeeze(-1).permute(0, 2, 1)  # (V, n, 3)
        inside = (grid.squeeze(2).abs() < 1).all(-1) & (z > 1e-3)
        with torch.no_grad():
            # seen: the view's surface is not well in front of the point (else it is hidden: no evidence)
            seen = inside & (d > 0) & (d > z - self.margin)
        w = seen.float()
        n = w.sum().clamp(min=1.0)
        s = self.cfg.depth_scale_vox * self.margin / 3.0

        def gm(x, scale):  # Geman-McClure: bounded, so wrong pixels cannot pull hard
            x2 = (x / scale) ** 2
            return x2 / (1 + x2)

        l_depth = (gm(d - z, s) * w).sum() / n
        l_mask = ((1 - m) * w).sum() / n
        l_color = (gm((c - self.C[None]).norm(dim=-1), 0.1) * w).sum() / n
        return self.cfg.w_depth * l_depth + self.cfg.w_mask * l_mask + self.cfg.w_color * l_color


@dataclass
class RefineResult:
    T: np.ndarray  # (4, 4) refined start -> end motion in the start world
    loss_before: float
    loss_after: float
    accepted: bool


def refine_motion_2d3d(T: np.ndarray, pts_s: np.ndarray, col_s: np.ndarray, pts_e_in_s: np.ndarray,
                       col_e: np.ndarray, images_s, images_e, T_start_from_end: np.ndarray, voxel: float,
                       cfg: Refine2D3DConfig = Refine2D3DConfig(), seed: int = 0) -> RefineResult:
    """Refine a part's motion T (4, 4), start -> end in the start world (see the module docstring).

    pts_s (n, 3) / col_s (n, 3): the part's start points and colours in [0, 1]; pts_e_in_s (m, 3) / col_e:
    its end points mapped into the start world by T_start_from_end; images_s / images_e:
    gaussians.StateImages of the two states.
    """
    import torch

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    margin = 3.0 * voxel
    G_inv = np.linalg.inv(T_start_from_end)
    T = np.asarray(T, dtype=np.float64)
    # forward: start points --M--> end (start world) --G^-1--> end world, vs the end views
    fwd = _Term(pts_s, col_s, images_e, np.eye(4), G_inv, cfg, margin, rng)
    # reverse: end points (start world) --M^-1--> start, vs the start views (M^-1 from the same twist)
    rev = _Term(pts_e_in_s, col_e, images_s, np.eye(4), np.eye(4), cfg, margin, rng)
    T0 = torch.from_numpy(T.astype(np.float32))
    T0_inv = torch.from_numpy(np.linalg.inv(T).astype(np.float32))
    # the twist acts in a frame centred on the part so rotation and translation steps are decoupled
    c = torch.from_numpy(pts_s.mean(0).astype(np.float32))
    C, C_inv = torch.eye(4), torch.eye(4)
    C[:3, 3], C_inv[:3, 3] = c, -c
    xi = torch.zeros(6, requires_grad=True)
    opt = torch.optim.Adam([{"params": [xi]}], lr=1.0)
    scale = torch.tensor([cfg.lr_rot] * 3 + [cfg.lr_trans] * 3)

    def total(x):
        D = C @ _twist(x * scale) @ C_inv
        M = D @ T0
        M_inv = T0_inv @ torch.linalg.inv(D)
        return fwd.loss(M) + rev.loss(M_inv)

    with torch.no_grad():
        before = float(total(torch.zeros(6)))
    # decaying steps: coarse moves first, then settle (Adam's step is ~lr whatever the gradient's size)
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=cfg.decay)
    for _ in range(cfg.iters):
        opt.zero_grad()
        loss = total(xi)
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        after = float(total(xi.detach()))
        D = (C @ _twist(xi.detach() * scale) @ C_inv).double().numpy()
    accepted = after < before
    return RefineResult(D @ T if accepted else T, before, after, accepted)
