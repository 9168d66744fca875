"""Builds gsplat's CUDA kernels (gsplat 1.4.0 compiles them on the first rasterization, ~210 s on the H100
machine) with one tiny rasterization, so that later timed runs find them compiled."""

import time

import torch
from gsplat import rasterization

t = time.perf_counter()
device = "cuda"
n = 16
means = torch.randn(n, 3, device=device) * 0.2 + torch.tensor([0.0, 0.0, 3.0], device=device)
quats = torch.nn.functional.normalize(torch.randn(n, 4, device=device), dim=-1)
intrinsics = torch.tensor([[[50.0, 0.0, 16.0], [0.0, 50.0, 16.0], [0.0, 0.0, 1.0]]], device=device)
colours, alphas, _ = rasterization(
    means,
    quats,
    torch.full((n, 3), 0.1, device=device),
    torch.ones(n, device=device),
    torch.rand(n, 3, device=device),
    torch.eye(4, device=device)[None],
    intrinsics,
    32,
    32,
)
torch.cuda.synchronize()
print(f"gsplat ready in {time.perf_counter() - t:.0f} s; image {tuple(colours.shape)}, max alpha {alphas.max():.2f}")
