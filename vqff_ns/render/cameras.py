"""nerfstudio cameras to the matrices ``rasterize`` takes."""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor


def world_to_camera(camera_to_worlds: Float[Tensor, "C 3 4"]) -> Float[Tensor, "C 4 4"]:
    """gsplat view matrices (world to camera, OpenCV axes: x right, y down, z forward) of nerfstudio
    camera-to-world matrices (OpenGL axes: y up, z backward).

    The same as splatfacto's ``get_viewmat``, without its ``torch.compile`` (which needs a C++ toolchain on CPU).
    """
    if camera_to_worlds.ndim != 3 or camera_to_worlds.shape[1:] not in ((3, 4), (4, 4)):
        raise ValueError(f"camera_to_worlds must be [C, 3, 4] (or [C, 4, 4]), got {tuple(camera_to_worlds.shape)}")
    R = camera_to_worlds[:, :3, :3] * torch.tensor(
        [1.0, -1.0, -1.0], device=camera_to_worlds.device, dtype=camera_to_worlds.dtype
    )
    T = camera_to_worlds[:, :3, 3:4]
    R_inv = R.transpose(1, 2)
    viewmats = torch.zeros(R.shape[0], 4, 4, device=R.device, dtype=R.dtype)
    viewmats[:, 3, 3] = 1.0
    viewmats[:, :3, :3] = R_inv
    viewmats[:, :3, 3:4] = -torch.bmm(R_inv, T)
    return viewmats
