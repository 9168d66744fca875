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

from vqff_ns.render.cameras import world_to_camera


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


def splat_colours(model: SplatfactoModel) -> tuple[Tensor, int | None]:
    """splatfacto's per-Gaussian colours for rasterizing and the SH degree of the current step: SH coefficients
    [N, K, 3] with ``sh_degree > 0``, else sigmoid RGB [N, 3] and None."""
    colors = torch.cat((model.features_dc[:, None, :], model.features_rest), dim=1)
    if model.config.sh_degree > 0:
        return colors, min(model.step // model.config.sh_degree_interval, model.config.sh_degree)
    return torch.sigmoid(colors).squeeze(1), None


def rasterize_splats(
    model: SplatfactoModel,
    view: tuple[Tensor, Tensor, int, int, Tensor | None],
    colors: Tensor,
    sh_degree: int | None = None,
    *,
    features: Tensor | None = None,
    render_mode: str = "RGB",
    backend: str = "torch",
) -> tuple[Float[Tensor, "1 H W X"], Float[Tensor, "1 H W 1"]]:
    """Rasterizes ``model``'s Gaussians for one :func:`splat_view` with :func:`vqff_ns.render.rasterize`, as
    splatfacto does: the view's crop applied to the Gaussians and to ``colors`` / ``features`` (per Gaussian), the
    rasterization info kept in ``model.info`` and, in training, the densification strategy's pre-backward step.
    Returns (render, alpha)."""
    from vqff_ns.render.rasterize import rasterize  # not at import: the methods' entry points stay cheap

    viewmats, Ks, W, H, crop_ids = view

    def crop(x: Tensor) -> Tensor:
        return x if crop_ids is None else x[crop_ids]

    render, alpha, model.info = rasterize(
        means=crop(model.means),
        quats=crop(model.quats),
        scales=torch.exp(crop(model.scales)),
        opacities=torch.sigmoid(crop(model.opacities)).squeeze(-1),
        colors=crop(colors),
        features=None if features is None else crop(features),
        viewmats=viewmats,
        Ks=Ks,
        width=W,
        height=H,
        backend=backend,  # type: ignore[arg-type]
        near_plane=0.01,
        far_plane=1e10,
        render_mode=render_mode,  # type: ignore[arg-type]
        sh_degree=sh_degree,
        absgrad=model.strategy.absgrad,
        rasterize_mode=model.config.rasterize_mode,
        chunk_elements=model.config.torch_chunk_elements,
    )
    if model.training:
        model.strategy.step_pre_backward(
            model.gauss_params, model.optimizers, model.strategy_state, model.step, model.info
        )
    return render, alpha
