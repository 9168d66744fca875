"""What the splatfacto subclasses (vqff-langsplat, the edit model) share to run on any device, not only CUDA."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from jaxtyping import Float
from nerfstudio.cameras.cameras import Cameras
from nerfstudio.models.splatfacto import RGB2SH, SplatfactoModel
from torch import Tensor
from torch.nn import Parameter


@contextlib.contextmanager
def seed_colours_off_cuda(model: SplatfactoModel) -> Iterator[None]:
    """Wraps ``SplatfactoModel.populate_modules``: splatfacto moves seed colours to the GPU with ``.cuda()``, so
    inside the block it sees none; on success the seed colours become ``features_dc`` (and zero ``features_rest``)
    on the CPU, as splatfacto would have set them."""
    seed_points, seed_colors = model.seed_points, None
    if seed_points is not None and not model.config.random_init and seed_points[1].shape[0] > 0:
        seed_colors = seed_points[1]
        model.seed_points = (seed_points[0], seed_points[1][:0])
    try:
        yield
    finally:
        model.seed_points = seed_points
    if seed_colors is not None:
        rgb = seed_colors.float() / 255
        features_dc = RGB2SH(rgb) if model.config.sh_degree > 0 else torch.logit(rgb, eps=1e-10)
        model.gauss_params["features_dc"] = Parameter(features_dc)
        model.gauss_params["features_rest"] = Parameter(torch.zeros_like(model.gauss_params["features_rest"]))


def splat_view(
    model: SplatfactoModel, camera: Cameras
) -> tuple[Float[Tensor, "1 4 4"], Float[Tensor, "1 3 3"], int, int, Tensor | None] | None:
    """splatfacto's camera handling before rasterizing one camera, device-agnostic.

    Camera optimizer (training), crop box (eval), resolution schedule; returns (viewmats, Ks, W, H, crop ids or
    None) and records ``model.last_size`` as splatfacto does, or None when the crop box holds no Gaussian.
    """
    from vqff_ns.render.cameras import world_to_camera

    if model.training:
        if camera.shape[0] != 1:
            raise ValueError(f"training renders one camera at a time, got {camera.shape[0]}")
        camera_to_worlds = model.camera_optimizer.apply_to_camera(camera)
    else:
        camera_to_worlds = camera.camera_to_worlds
    crop_ids = None
    if model.crop_box is not None and not model.training:
        crop_ids = model.crop_box.within(model.means).squeeze()
        if crop_ids.sum() == 0:
            return None
    scale = model._get_downscale_factor()
    camera.rescale_output_resolution(1 / scale)
    viewmats = world_to_camera(camera_to_worlds.to(model.device))
    Ks = camera.get_intrinsics_matrices().to(model.device)
    W, H = int(camera.width.item()), int(camera.height.item())
    model.last_size = (H, W)
    camera.rescale_output_resolution(scale)
    if model.config.rasterize_mode not in ("antialiased", "classic"):
        raise ValueError(f"unknown rasterize_mode {model.config.rasterize_mode!r}; use 'classic' or 'antialiased'")
    return viewmats, Ks, W, H, crop_ids
