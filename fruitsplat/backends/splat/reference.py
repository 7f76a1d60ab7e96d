"""The dense reference of the rasterizer: every Gaussian against every pixel, straight from the definitions.

Slow (memory grows with Gaussians × pixels) and obviously correct; `rasterize.rasterize` (tiles, the compiled
kernel) is tested against it in tests/test_splat_raster.py, forward and gradients.
"""

from __future__ import annotations

import torch

from fruitsplat.backends.splat.rasterize import Camera, RasterSettings, quat_to_rotmat


def reference_render(means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor, opacities: torch.Tensor,
                     feats: torch.Tensor, cam: Camera, s: RasterSettings, n_geom: int,
                     background: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Gaussians (N, 3) means, (N, 4) quats, (N, 3) scales, (N,) opacities, (N, C) features -> the image (H, W, C)
    and its alpha (H, W): full-matrix EWA projection, a per-pixel sort by depth, sequential compositing. The first
    n_geom channels carry gradients to the geometry; the rest see it detached, as the fast path does."""
    R = quat_to_rotmat(quats)
    sigma = R @ torch.diag_embed(scales**2) @ R.transpose(1, 2)
    p = means @ cam.R.T + cam.t
    keep = p[:, 2] > s.near
    p, sigma, o, f = p[keep], sigma[keep], opacities[keep], feats[keep]
    x, y, z = p.unbind(-1)
    lx, ly = s.fov_clamp * 0.5 * cam.width / cam.fx, s.fov_clamp * 0.5 * cam.height / cam.fy
    tx, ty = (x / z).clamp(-lx, lx) * z, (y / z).clamp(-ly, ly) * z
    J = torch.zeros(len(z), 2, 3)
    J[:, 0, 0], J[:, 0, 2] = cam.fx / z, -cam.fx * tx / z**2
    J[:, 1, 1], J[:, 1, 2] = cam.fy / z, -cam.fy * ty / z**2
    cov = J @ cam.R @ sigma @ cam.R.T @ J.transpose(1, 2) + s.low_pass * torch.eye(2)
    conic = torch.linalg.inv(cov)
    mu = torch.stack([cam.fx * x / z + cam.cx, cam.fy * y / z + cam.cy], -1)
    v, u = torch.meshgrid(torch.arange(cam.height) + 0.5, torch.arange(cam.width) + 0.5, indexing="ij")
    pix = torch.stack([u, v], -1).reshape(-1, 2)
    d = pix[:, None, :] - mu[None]  # (P, G, 2)
    power = -0.5 * torch.einsum("pgi,gij,pgj->pg", d, conic, d)
    alpha = (o[None] * torch.exp(power)).clamp(max=s.alpha_max)
    alpha = torch.where(alpha >= s.alpha_min, alpha, torch.zeros_like(alpha))
    order = torch.argsort(z)
    out = torch.zeros(len(pix), f.shape[1])
    T = torch.ones(len(pix))
    for g in order.tolist():
        a = alpha[:, g] * (T >= s.t_min)
        w = a * T
        geom = w[:, None] * f[g, :n_geom]
        rest = w.detach()[:, None] * f[g, n_geom:]
        out = out + torch.cat([geom, rest], 1)
        T = T * (1 - a)
    out = out + torch.cat([T[:, None] * background[:n_geom], T.detach()[:, None] * background[n_geom:]], 1)
    return out.reshape(cam.height, cam.width, -1), (1 - T).reshape(cam.height, cam.width)
