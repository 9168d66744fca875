"""Brute-force reference rasterizer: one pixel at a time, one Gaussian at a time, in plain math.

Independent of ``rasterize``'s torch backend (which reuses gsplat's vectorized projection and composites dense
pixel x Gaussian blocks): this spells out EWA splatting as gsplat's CUDA kernels do it, with scalar torch operations
so that autograd gives reference gradients. Slow (Python loops over pixels and Gaussians): tests use a few
Gaussians on images of a few hundred pixels.
"""

from __future__ import annotations

import math

import torch
from jaxtyping import Float
from torch import Tensor

from vqff_ns.render.rasterize import ALPHA_MAX, ALPHA_MIN, TRANSMITTANCE_MIN


def _f(x: Tensor) -> float:
    """A scalar tensor's value for control flow (branching is not differentiated)."""
    return float(x.detach())


def _rotation(q: Tensor) -> Tensor:
    """3x3 rotation of a wxyz quaternion (normalized here)."""
    w, x, y, z = q / torch.sqrt((q * q).sum())
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return torch.stack([torch.stack(row) for row in rows])


def rasterize_reference(
    means: Float[Tensor, "N 3"],
    quats: Float[Tensor, "N 4"],
    scales: Float[Tensor, "N 3"],
    opacities: Float[Tensor, " N"],
    colors: Float[Tensor, "N D"],
    viewmat: Float[Tensor, "4 4"],
    K: Float[Tensor, "3 3"],
    width: int,
    height: int,
    eps2d: float = 0.3,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    tile_size: int = 16,
    background: Float[Tensor, " D"] | None = None,
) -> tuple[Float[Tensor, "H W D"], Float[Tensor, "H W 1"]]:
    """Renders one pinhole camera (world-to-camera ``viewmat``, OpenCV axes) by brute force.

    Returns (colors [H, W, D], alphas [H, W, 1]), differentiable with autograd.
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    lim_x_pos, lim_x_neg = (width - cx) / fx + 0.3 * tan_x, cx / fx + 0.3 * tan_x
    lim_y_pos, lim_y_neg = (height - cy) / fy + 0.3 * tan_y, cy / fy + 0.3 * tan_y
    tiles_x, tiles_y = math.ceil(width / tile_size), math.ceil(height / tile_size)

    splats = []  # (depth, mean2d x, y, conic a, b, c, opacity, color, tile box)
    for i in range(means.shape[0]):
        mc = R @ means[i] + t
        x, y, z = mc
        if not near_plane < _f(z) < far_plane:
            continue
        M = _rotation(quats[i]) * scales[i][None, :]
        cov_c = R @ (M @ M.T) @ R.T
        # The Jacobian is evaluated at the centre clamped to 1.3x the field of view (as gsplat and 3DGS do).
        tx = z * torch.clamp(x / z, -lim_x_neg, lim_x_pos)
        ty = z * torch.clamp(y / z, -lim_y_neg, lim_y_pos)
        zero = torch.zeros_like(z)
        J = torch.stack(
            [torch.stack([fx / z, zero, -fx * tx / (z * z)]), torch.stack([zero, fy / z, -fy * ty / (z * z)])]
        )
        cov2d = J @ cov_c @ J.T
        a, b, c = cov2d[0, 0] + eps2d, 0.5 * (cov2d[0, 1] + cov2d[1, 0]), cov2d[1, 1] + eps2d
        det = a * c - b * b
        if _f(det) <= 0:
            continue
        u, v = fx * x / z + cx, fy * y / z + cy
        half_trace = 0.5 * (a + c)
        radius = math.ceil(3.0 * math.sqrt(_f(half_trace) + math.sqrt(max(0.01, _f(half_trace**2 - det)))))
        if _f(u) + radius <= 0 or _f(u) - radius >= width or _f(v) + radius <= 0 or _f(v) - radius >= height:
            continue
        box = (
            min(max(0, math.floor((_f(u) - radius) / tile_size)), tiles_x),
            min(max(0, math.floor((_f(v) - radius) / tile_size)), tiles_y),
            min(max(0, math.ceil((_f(u) + radius) / tile_size)), tiles_x),
            min(max(0, math.ceil((_f(v) + radius) / tile_size)), tiles_y),
        )
        splats.append((_f(z), u, v, c / det, -b / det, a / det, opacities[i], colors[i], box))
    splats.sort(key=lambda s: s[0])

    rows, alpha_rows = [], []
    for py in range(height):
        row, alpha_row = [], []
        for px in range(width):
            tile_x, tile_y = px // tile_size, py // tile_size
            T = torch.ones((), dtype=means.dtype, device=means.device)
            out = torch.zeros(colors.shape[1], dtype=colors.dtype, device=colors.device)
            for _, u, v, ca, cb, cc, opacity, color, box in splats:
                if not (box[0] <= tile_x < box[2] and box[1] <= tile_y < box[3]):
                    continue
                dx, dy = u - (px + 0.5), v - (py + 0.5)
                sigma = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
                alpha = torch.clamp_max(opacity * torch.exp(-sigma), ALPHA_MAX)
                if _f(sigma) < 0 or _f(alpha) < ALPHA_MIN:
                    continue
                next_T = T * (1 - alpha)
                if _f(next_T) <= TRANSMITTANCE_MIN:
                    break
                out = out + color * alpha * T
                T = next_T
            if background is not None:
                out = out + T * background
            row.append(out)
            alpha_row.append((1 - T)[None])
        rows.append(torch.stack(row))
        alpha_rows.append(torch.stack(alpha_row))
    return torch.stack(rows), torch.stack(alpha_rows)
