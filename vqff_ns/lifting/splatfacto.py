"""splatfacto as ``vqff-edit-splatfacto`` runs it: unchanged on CUDA, and on any other device too.

On CUDA (rasterizer ``auto`` or ``gsplat``) :meth:`EditSplatfactoModel.get_outputs` is splatfacto's own. Elsewhere
(``--machine.device-type cpu``, tests, the benchmark's CPU preset) it renders through the pure-torch rasterizer of
:func:`vqff_ns.render.rasterize` (gsplat's math), with splatfacto's camera handling (camera optimizer, crop box,
resolution schedule, SH degree schedule, densification hooks) re-stated around it, since splatfacto's
``get_outputs`` moves its intrinsics to CUDA. The model adds no parameters: a plain ``splatfacto`` checkpoint loads
into it, which is what editing on top of an existing run needs. LPIPS is built on first use (no download at
construction; see :class:`vqff_ns.models.lpips.LazyLPIPS`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch
from nerfstudio.cameras.cameras import Cameras
from nerfstudio.models.splatfacto import SplatfactoModel, SplatfactoModelConfig
from torch import Tensor

from vqff_ns.models.lpips import lazy_lpips
from vqff_ns.models.splats import rasterize_splats, seed_colours_off_cuda, splat_colours, splat_view
from vqff_ns.render.rasterize import resolve_backend


@dataclass
class EditSplatfactoModelConfig(SplatfactoModelConfig):
    """splatfacto on any device (gsplat on CUDA, the pure-torch rasterizer elsewhere)."""

    _target: type = field(default_factory=lambda: EditSplatfactoModel)
    """Model class to instantiate."""
    rasterize_backend: Literal["auto", "gsplat", "torch"] = "auto"
    """Rasterizer: auto (splatfacto's gsplat call on CUDA, the pure-torch one elsewhere), gsplat, or torch."""
    torch_chunk_elements: int = 1 << 21
    """Torch rasterizer: pixel-Gaussian pairs per compositing step (bounds its memory)."""


class EditSplatfactoModel(SplatfactoModel):
    """See the module docstring."""

    config: EditSplatfactoModelConfig

    def populate_modules(self) -> None:
        with seed_colours_off_cuda(self), lazy_lpips():
            super().populate_modules()

    def _uses_gsplat(self) -> bool:
        return resolve_backend(self.config.rasterize_backend, self.means.device) == "gsplat"

    def get_outputs(self, camera: Cameras) -> dict[str, Tensor | list]:
        """splatfacto's outputs (rgb, depth, accumulation, background), rendered with gsplat or the torch rasterizer."""
        if not isinstance(camera, Cameras):
            raise ValueError(f"get_outputs takes a nerfstudio Cameras, got {type(camera).__name__}")
        if self._uses_gsplat():
            return super().get_outputs(camera)
        view = splat_view(self, camera)
        if view is None:  # the crop box holds no Gaussian
            return self.get_empty_outputs(int(camera.width.item()), int(camera.height.item()), self.background_color)
        H, W = view[3], view[2]
        render_mode = "RGB+ED" if self.config.output_depth_during_training or not self.training else "RGB"
        colors, sh_degree = splat_colours(self)
        render, alpha = rasterize_splats(self, view, colors, sh_degree, render_mode=render_mode, backend="torch")
        background = self._get_background_color()
        rgb = torch.clamp(render[..., :3] + (1 - alpha) * background, 0.0, 1.0)
        if self.config.use_bilateral_grid and self.training:
            if camera.metadata is not None and "cam_idx" in camera.metadata:
                rgb = self._apply_bilateral_grid(rgb, camera.metadata["cam_idx"], H, W)
        depth = None
        if render_mode == "RGB+ED":
            depth = render[..., 3:4]
            depth = torch.where(alpha > 0, depth, depth.detach().max()).squeeze(0)
        if background.shape[0] == 3 and not self.training:
            background = background.expand(H, W, 3)
        return {
            "rgb": rgb.squeeze(0),
            "depth": depth,  # type: ignore[dict-item]
            "accumulation": alpha.squeeze(0),
            "background": background,
        }
