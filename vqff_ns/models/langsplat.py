"""vqff-langsplat: splatfacto whose Gaussians carry language latents at LangSplat's 3 semantic levels.

Every Gaussian has a ``latent_dim`` latent per level (subpart, part, whole: ``gauss_params["language_latents"]``
[N, 3, latent_dim]), rasterized in the same call as its colour: SH are evaluated per view and the latents appended
as extra channels, 3 + 3 * latent_dim in all (27 for the default 8, which gsplat pads to 32). A small MLP decoder,
trained on the scene, maps a rendered latent to a unit CLIP embedding. LangSplat instead compresses CLIP 512 -> 3
with a scene autoencoder trained before the splats; here the decoder is trained through the rendering, against the
teacher at ``language_pixels`` random pixels per level and iteration (cosine and L1 on unit vectors), so memory
does not grow with the image or CLIP size.

Latent size: 8 per level by default. Measured on the synthetic scene (``benchmarks/langsplat_benchmark.py --preset
tiny``: 24 frames of 48x64, 1500 Gaussians, 200 CPU iterations; mean cosine to the ground truth on the 2 held-out
views, subpart / part / whole): 3 latents 0.735 / 0.849 / 0.843, 8 latents 0.766 / 0.853 / 0.846, 16 latents
0.774 / 0.855 / 0.847. Three fit the finest level clearly worse; 16 add little while rasterizing 51 channels (gsplat
pads them to 64) instead of 27 (padded to 32).

Rendering goes through :func:`vqff_ns.render.rasterize`: gsplat on CUDA, the pure-torch rasterizer elsewhere, so the
model trains and renders with ``--machine.device-type cpu``; none of splatfacto's ``.cuda()`` calls is reached
(seed colours are set here on the CPU, the intrinsics follow the model's device). splatfacto's ``get_outputs`` has
no seam for extra channels or another rasterizer, so :meth:`VQFFLangSplatModel._rasterize` re-states its camera
handling (camera optimizer, crop box, resolution schedule, SH degree schedule, densification hooks) around our
rasterizer; everything else (losses, metrics, densification strategy, checkpoints) is splatfacto's through
``super()``. The latents live in ``gauss_params``, so splatfacto's densification (gsplat's DefaultStrategy, which
splits, duplicates and prunes every entry of ``gauss_params`` with its optimizer state) keeps them in sync.

Export reads the field through :meth:`render_feature_sets` (levels 0, 1, 2 and the RGB image from one
rasterization, on the CPU) or :meth:`render_feature_scales` with the RGB image rendered ahead (on CUDA; see
:attr:`one_pass_feature_sets`), and :meth:`feature_encoder_spec` (the model is a
:class:`vqff_ns.models.protocol.FeatureFieldModel`).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
import torch.nn.functional as F
from jaxtyping import Float
from nerfstudio.cameras.cameras import Cameras
from nerfstudio.models.splatfacto import SplatfactoModel, SplatfactoModelConfig
from torch import Tensor, nn
from torch.nn import Parameter

from vqff_ns.data.langsplat_datamanager import LANGUAGE_METADATA_KEY
from vqff_ns.data.regions import SEMANTIC_LEVELS
from vqff_ns.models.lpips import lazy_lpips
from vqff_ns.models.protocol import FeatureRender, ray_depth_from_z
from vqff_ns.models.splats import rasterize_splats, seed_colours_off_cuda, splat_colours, splat_view
from vqff_ns.viewer.relevancy import RelevancyPrompt

EXTRA_STATE_VERSION = 1
"""Version of the teacher description stored in checkpoints (``get_extra_state``)."""


@dataclass
class VQFFLangSplatModelConfig(SplatfactoModelConfig):
    """splatfacto with per-Gaussian language latents at 3 semantic levels and a latent -> CLIP decoder."""

    _target: type = field(default_factory=lambda: VQFFLangSplatModel)
    """Model class to instantiate."""
    latent_dim: int = 8
    """Latent channels per Gaussian and level (LangSplat: 3); 3 levels of 8 plus RGB rasterize as 27 -> 32 channels."""
    viewer_vqff: Path | None = None
    """A .vqff export of this run with depth (ns-vqff export) whose prompt points the viewer's "Show 3D points"
    draws; None: typed into the viewer's "3D points VQ-FF" box."""
    decoder_hidden_dims: tuple[int, ...] = (64, 128)
    """Hidden layer widths of the latent -> CLIP decoder MLP (shared by the levels)."""
    language_cosine_weight: float = 1.0
    """Weight of the mean (1 - cosine) between decoded and teacher embeddings."""
    language_l1_weight: float = 0.1
    """Weight of the mean L1 distance between the unit decoded and unit teacher embeddings (summed over channels)."""
    language_pixels: int = 4096
    """Teacher pixels per level per iteration that the language loss decodes and compares; 0: all of them."""
    latent_init_std: float = 0.1
    """Std of the random initial latents (new Gaussians from densification copy their parent's)."""
    language_dim: int | None = None
    """CLIP dimension D; None takes it from the teacher features (set it to check them)."""
    rasterize_backend: Literal["auto", "gsplat", "torch"] = "auto"
    """Rasterizer: gsplat (CUDA), the pure-torch one (any device), or auto (gsplat on CUDA, torch elsewhere)."""
    torch_chunk_elements: int = 1 << 21
    """Torch rasterizer: pixel-Gaussian pairs per compositing step (bounds its memory)."""
    decode_chunk_pixels: int = 1 << 16
    """Pixels decoded at once when rendering feature maps, evaluation metrics and relevancy."""


class LatentDecoder(nn.Module):
    """MLP from a rendered latent to a unit CLIP embedding: latent_dim -> hidden dims (ReLU) -> out_dim."""

    def __init__(self, latent_dim: int, hidden_dims: Sequence[int], out_dim: int) -> None:
        super().__init__()
        dims = [latent_dim, *hidden_dims, out_dim]
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
            layers.append(nn.Linear(a, b))
            if i < len(dims) - 2:
                layers.append(nn.ReLU(inplace=True))
        self.mlp = nn.Sequential(*layers)

    def forward(self, latents: Float[Tensor, "*bs L"]) -> Float[Tensor, "*bs D"]:
        return F.normalize(self.mlp(latents), dim=-1)


class VQFFLangSplatModel(SplatfactoModel):
    """splatfacto + language latents; see the module docstring.

    Attributes:
        language_dim: CLIP dimension D of the teacher.
        language_encoder_spec: spec of the teacher's CLIP encoder; None for foreign precomputed features.
        language_decoder: the latent -> CLIP decoder.
    """

    config: VQFFLangSplatModelConfig
    num_levels = len(SEMANTIC_LEVELS)

    @property
    def one_pass_feature_sets(self) -> bool:
        """Whether the export renders a view with one ``render_feature_sets(..., rgb=True)`` call (one rasterization
        of [RGB | latents], its superpixels overlapping the next view's render) rather than the RGB image ahead, on
        its own, with the latents after (``FeatureFieldModel``). On the CPU one pass: a rasterization costs as much
        as SLIC (tiny run, 48x64: export 0.151 vs 0.194 s/frame). On CUDA the RGB ahead: its rasterization is ~5 ms
        (H100, 256x256) and lets a whole batch's superpixels (~70 ms a frame inline) run on the threads at once,
        where one pass would let each frame's overlap only the next view's ~8 ms render."""
        return self.device.type != "cuda"

    def populate_modules(self) -> None:
        cfg = self.config
        if cfg.latent_dim < 1:
            raise ValueError(f"latent_dim must be >= 1, got {cfg.latent_dim}")
        teacher = (self.kwargs.get("metadata") or {}).get(LANGUAGE_METADATA_KEY)
        self.language_dim = _resolve_dim(cfg.language_dim, teacher)
        if teacher is not None and int(teacher.get("num_levels", self.num_levels)) != self.num_levels:
            raise ValueError(f"the teacher has {teacher['num_levels']} levels; vqff-langsplat needs {self.num_levels}")
        self.language_encoder_spec: dict[str, Any] | None = None if teacher is None else teacher.get("encoder_spec")

        with seed_colours_off_cuda(self), lazy_lpips():
            super().populate_modules()

        self.gauss_params["language_latents"] = Parameter(
            cfg.latent_init_std * torch.randn(self.num_points, self.num_levels, cfg.latent_dim)
        )
        self.language_decoder = LatentDecoder(cfg.latent_dim, cfg.decoder_hidden_dims, self.language_dim)

        # Viewer (vqff_ns.viewer.relevancy): a prompt box, found by nerfstudio's viewer among the model's
        # attributes; while a prompt is set, relevancy at every level is rendered as extra outputs.
        self.viewer_relevancy = RelevancyPrompt(
            self,
            hint="Text query; shows the 'relevancy' (level with the highest peak) and 'relevancy_composited' outputs",
            vqff_path=self.config.viewer_vqff,
        )
        for name, element in self.viewer_relevancy.viewer_elements().items():  # relevancy_prompt: the box
            setattr(self, name, element)

    @property
    def language_latents(self) -> Tensor:
        return self.gauss_params["language_latents"]

    # -- teacher description --------------------------------------------------------------------------------------

    def feature_encoder_spec(self, feature: str = "clip") -> dict[str, Any] | None:
        """Spec of the CLIP encoder of the teacher features; None when unknown (precomputed without a spec)."""
        if feature != "clip":
            raise ValueError(f"unknown feature {feature!r}; vqff-langsplat renders 'clip'")
        return self.language_encoder_spec

    def default_feature_scales(self) -> list[int]:
        """The semantic levels 0 (subpart), 1 (part), 2 (whole): LangSplat's three "scales"."""
        return list(range(self.num_levels))

    def export_feature_sets(self) -> dict[str, list[int]]:
        """Feature sets ``ns-vqff export`` writes: ``clip`` at the three levels."""
        return {"clip": self.default_feature_scales()}

    def feature_heads_precision(self) -> None:
        """None: the decoder always runs in float32 (nothing for the export to record)."""
        return None

    def get_extra_state(self) -> str:
        """The teacher description, saved in checkpoints so that a loaded model knows its encoder."""
        return json.dumps(
            {
                "version": EXTRA_STATE_VERSION,
                "language_dim": self.language_dim,
                "latent_dim": self.config.latent_dim,
                "encoder_spec": self.language_encoder_spec,
            }
        )

    def set_extra_state(self, state: Any) -> None:
        data = json.loads(state) if isinstance(state, str) else dict(state)
        for name, built in (("language_dim", self.language_dim), ("latent_dim", self.config.latent_dim)):
            if int(data.get(name, built)) != built:
                raise ValueError(
                    f"the checkpoint has {name}={data[name]}, but this model was built with {name}={built}; load it "
                    "with the config and teacher features it was trained with"
                )
        self.language_encoder_spec = data.get("encoder_spec", self.language_encoder_spec)

    # -- parameters -----------------------------------------------------------------------------------------------

    def get_gaussian_param_groups(self) -> dict[str, list[Parameter]]:
        groups = super().get_gaussian_param_groups()
        groups["language_latents"] = [self.gauss_params["language_latents"]]
        return groups

    def get_param_groups(self) -> dict[str, list[Parameter]]:
        groups = super().get_param_groups()
        groups["language_decoder"] = list(self.language_decoder.parameters())
        return groups

    # -- rendering ------------------------------------------------------------------------------------------------

    def _rasterize(self, camera: Cameras, *, rgb: bool, render_mode: str) -> tuple[Tensor, Tensor, int, int] | None:
        """Renders [rgb | latents] (``rgb``) or latents alone for one camera; None when the crop box is empty.

        splatfacto's camera handling around :func:`vqff_ns.render.rasterize`, device-agnostic.
        Returns (render [1, H, W, X], alpha [1, H, W, 1], H, W).
        """
        view = splat_view(self, camera)
        if view is None:
            return None
        latents = self.language_latents.reshape(-1, self.num_levels * self.config.latent_dim)
        if rgb:
            colors, sh_degree = splat_colours(self)
            features = latents
        else:
            colors, sh_degree, features = latents, None, None
        render, alpha = rasterize_splats(
            self,
            view,
            colors,
            sh_degree,
            features=features,
            render_mode=render_mode,
            backend=self.config.rasterize_backend,
        )
        H, W = view[3], view[2]
        return render, alpha, H, W

    def get_outputs(self, camera: Cameras) -> dict[str, Tensor | list]:
        """splatfacto's outputs (rgb, depth, accumulation, background) plus ``language_latents`` [H, W, 3 * L]; in
        evaluation also one ``latents_<level>`` [H, W, L] view per level and, while a prompt is set, ``relevancy``
        and ``relevancy_composited``."""
        if not isinstance(camera, Cameras):
            raise ValueError(f"get_outputs takes a nerfstudio Cameras, got {type(camera).__name__}")
        render_mode = "RGB+ED" if self.config.output_depth_during_training or not self.training else "RGB"
        result = self._rasterize(camera, rgb=True, render_mode=render_mode)
        if result is None:
            return self.get_empty_outputs(int(camera.width.item()), int(camera.height.item()), self.background_color)
        render, alpha, H, W = result
        background = self._get_background_color()
        rgb = torch.clamp(render[..., :3] + (1 - alpha) * background, 0.0, 1.0)
        if self.config.use_bilateral_grid and self.training:
            if camera.metadata is not None and "cam_idx" in camera.metadata:
                rgb = self._apply_bilateral_grid(rgb, camera.metadata["cam_idx"], H, W)
        channels = self.num_levels * self.config.latent_dim
        latents = render[0, ..., 3 : 3 + channels]
        depth = None
        if render_mode == "RGB+ED":
            depth = render[..., -1:]
            depth = torch.where(alpha > 0, depth, depth.detach().max()).squeeze(0)
        if background.shape[0] == 3 and not self.training:
            background = background.expand(H, W, 3)
        outputs: dict[str, Tensor | list] = {
            "rgb": rgb.squeeze(0),
            "depth": depth,  # type: ignore[dict-item]
            "accumulation": alpha.squeeze(0),
            "background": background,
            "language_latents": latents,
        }
        if not self.training:
            per_level = latents.view(H, W, self.num_levels, self.config.latent_dim)
            for level, name in enumerate(SEMANTIC_LEVELS):
                outputs[f"latents_{name}"] = per_level[:, :, level]
            prompt = self.viewer_relevancy
            if prompt.active:
                per_level_relevancy = torch.stack(
                    [self._decode_map(per_level[:, :, level], prompt) for level in range(self.num_levels)], -1
                )
                outputs.update(prompt.images(per_level_relevancy, outputs["rgb"]))  # type: ignore[arg-type]
        return outputs

    def _decode_map(self, latents: Float[Tensor, "H W L"], reduce=None) -> Tensor:
        """Decoded unit embeddings [H, W, D] of a latent map, or ``reduce(embeddings)`` [H, W] chunk by chunk."""
        h, w = latents.shape[:2]
        flat = latents.reshape(h * w, -1)
        chunk = self.config.decode_chunk_pixels
        parts = [self.language_decoder(flat[i : i + chunk]) for i in range(0, h * w, chunk)]
        if reduce is not None:
            parts = [reduce(p) for p in parts]
        return torch.cat(parts).view(h, w, *parts[0].shape[1:]) if parts else flat.new_zeros(h, w, self.language_dim)

    @torch.no_grad()
    def render_feature_scales(
        self,
        camera: Cameras,
        scales: Sequence[float] | Sequence[int],
        feature: str = "clip",
        *,
        dtype: torch.dtype = torch.float32,
        output_device: str | torch.device | None = None,
    ) -> Float[Tensor, "M H W D"]:
        """Unit CLIP feature maps of one camera at semantic levels ``scales`` (each 0, 1 or 2), the export's seam.

        One rasterization of the latents of all levels (no RGB), then the decoder per level in chunks of
        ``decode_chunk_pixels``. Renders in eval mode (restored after).

        Args:
            camera: one camera (``cameras[i : i + 1]``).
            scales: levels to render, e.g. :meth:`default_feature_scales`; integral floats (1.0) are accepted.
            feature: "clip" (the only feature of this model).
            dtype: dtype of the result (float16 halves the memory of large exports).
            output_device: where the result is assembled; None: the model's device.
        """
        if feature != "clip":
            raise ValueError(f"unknown feature {feature!r}; vqff-langsplat renders 'clip'")
        return self._render_levels(camera, scales, rgb=False, dtype=dtype, output_device=output_device).maps["clip"]

    def _render_levels(
        self,
        camera: Cameras,
        scales: Sequence[float] | Sequence[int],
        *,
        rgb: bool,
        dtype: torch.dtype,
        output_device: str | torch.device | None,
        depth: bool = False,
    ) -> FeatureRender:
        """The CLIP maps at ``scales`` from one rasterization of every level's latents and, with ``rgb``, the RGB
        image as three more channels of the same rasterization (what ``get_outputs(camera)["rgb"]`` gives in eval:
        the background composited, ``crop_box`` honoured); with ``depth``, the expected depth as one more channel
        (splatting's z-depth, turned into along-ray distance; NaN where no Gaussian covers the pixel). Renders in
        eval mode (restored after)."""
        levels = _levels(scales, self.num_levels)
        if not isinstance(camera, Cameras):
            raise ValueError(f"camera must be a nerfstudio Cameras, got {type(camera).__name__}")
        if camera.shape == ():
            camera = camera.reshape((1,))
        if camera.shape != (1,):
            raise ValueError(f"render one camera at a time (cameras[i : i + 1]), got a batch of shape {camera.shape}")
        was_training = self.training
        self.eval()
        try:
            result = self._rasterize(camera.to(self.device), rgb=rgb, render_mode="RGB+ED" if depth else "RGB")
            height, width = int(camera.height.item()), int(camera.width.item())
            device = output_device or self.device
            out = torch.zeros(len(levels), height, width, self.language_dim, dtype=dtype, device=device)
            if result is None:  # the crop box holds no Gaussian
                image = self.get_empty_outputs(width, height, self.background_color)["rgb"].to(device) if rgb else None
                empty = torch.full((height, width), float("nan"), device=device) if depth else None
                return FeatureRender({"clip": out}, image, empty)
            render, alpha = result[0][0], result[1][0]
            image = depth_map = None
            if depth:
                z = torch.where(alpha[..., 0] > 0, render[..., -1], torch.nan)
                depth_map = ray_depth_from_z(z.float(), camera).to(device)
                render = render[..., :-1]
            if rgb:
                background = self._get_background_color()
                image = torch.clamp(render[..., :3] + (1 - alpha) * background, 0.0, 1.0).to(device)
                render = render[..., 3:]
            latents = render.reshape(height, width, self.num_levels, self.config.latent_dim)
            for m, level in enumerate(levels):
                out[m] = self._decode_map(latents[:, :, level]).to(out)
            return FeatureRender({"clip": out}, image, depth_map)
        finally:
            self.train(was_training)

    @torch.no_grad()
    def render_feature_sets(
        self,
        camera: Cameras,
        sets: Mapping[str, Sequence[float] | Sequence[int]],
        *,
        rgb: bool = False,
        depth: bool = False,
        dtype: torch.dtype = torch.float32,
        output_device: str | torch.device | None = None,
    ) -> FeatureRender:
        """The feature sets of one camera (only ``clip``: :meth:`render_feature_scales`, all its levels from one
        rasterization) and, with ``rgb``, the RGB image (``get_outputs(camera)["rgb"]`` in eval, which is
        ``get_outputs_for_camera(camera)["rgb"]`` without a crop box) as three more channels of that rasterization.

        Args:
            camera: one camera (``cameras[i : i + 1]``).
            sets: feature set -> levels, e.g. ``{"clip": model.default_feature_scales()}``.
            rgb: also render the RGB image.
            depth: also render the depth along each pixel's unit ray (one more channel of the rasterization).
            dtype, output_device: as :meth:`render_feature_scales` (the RGB image too is put on ``output_device``).

        Returns:
            :class:`~vqff_ns.models.protocol.FeatureRender` ({"clip": [M, H, W, D]}, RGB or None, depth or None).
        """
        if not sets:
            raise ValueError("no feature set to render; pass e.g. {'clip': model.default_feature_scales()}")
        unknown = [name for name in sets if name != "clip"]
        if unknown:
            raise ValueError(f"unknown feature {unknown[0]!r}; vqff-langsplat renders 'clip'")
        return self._render_levels(camera, sets["clip"], rgb=rgb, dtype=dtype, output_device=output_device, depth=depth)

    # -- losses and metrics ---------------------------------------------------------------------------------------

    def _check_targets(self, index: Tensor, table: Tensor) -> None:
        if index.ndim != 3 or index.shape[0] != self.num_levels:
            raise ValueError(f"language_index must be [{self.num_levels}, h, w], got {tuple(index.shape)}")
        if table.ndim != 2 or table.shape[1] != self.language_dim:
            raise ValueError(
                f"language_table must be [R, {self.language_dim}] (the model's CLIP dimension), got "
                f"{tuple(table.shape)}; the teacher features changed since the model was built"
            )

    def _language_errors(
        self, latents: Float[Tensor, "H W C"], index: Tensor, table: Tensor, cells: Tensor
    ) -> tuple[Float[Tensor, " 3"], Float[Tensor, " 3"], Float[Tensor, " 3"]]:
        """Per level: mean (1 - cosine), mean L1 of unit vectors, and the number of teacher pixels compared.

        ``cells`` [3, S]: row-major teacher cells per level. A cell (i, j) of an h x w teacher map over an H x W
        render is compared with the rendered pixel that contains its centre; cells without a region are skipped.
        """
        H, W = latents.shape[:2]
        _, h, w = index.shape
        rows, cols = cells // w, cells % w
        rows_r = ((rows.float() + 0.5) * (H / h)).long().clamp_(max=H - 1).to(latents.device)
        cols_r = ((cols.float() + 0.5) * (W / w)).long().clamp_(max=W - 1).to(latents.device)
        ids = torch.gather(index.view(self.num_levels, -1), 1, cells).long()
        valid = (ids >= 0).to(latents.device)
        targets = F.normalize(table[ids.clamp_min(0)].to(latents.device, torch.float32), dim=-1)
        per_level = latents.view(H, W, self.num_levels, self.config.latent_dim)
        level_idx = torch.arange(self.num_levels, device=latents.device)[:, None]
        decoded = self.language_decoder(per_level[rows_r, cols_r, level_idx])  # [3, S, D]
        count = valid.sum(dim=1)
        cos = ((1 - (decoded * targets).sum(-1)) * valid).sum(1) / count.clamp_min(1)
        l1 = ((decoded - targets).abs().sum(-1) * valid).sum(1) / count.clamp_min(1)
        return cos, l1, count

    def _random_cells(self, index: Tensor, pixels: int) -> Tensor:
        """[3, S] random teacher cells per level (all cells when ``pixels`` is 0 or covers the map)."""
        cells = index.shape[1] * index.shape[2]
        if pixels <= 0 or pixels >= cells:
            return torch.arange(cells, device=index.device).expand(self.num_levels, -1)
        return torch.randint(cells, (self.num_levels, pixels), device=index.device)

    def get_metrics_dict(self, outputs, batch) -> dict[str, Tensor]:
        metrics = super().get_metrics_dict(outputs, batch)
        if self.training and "language_index" in batch and "language_latents" in outputs:
            index, table = batch["language_index"], batch["language_table"]
            self._check_targets(index, table)
            with torch.no_grad():
                latents = outputs["language_latents"].detach()
                cos, _, count = self._language_errors(latents, index, table, self._random_cells(index, 1024))
            metrics["language_cosine"] = 1 - (cos * count).sum() / count.sum().clamp_min(1)
        return metrics

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> dict[str, Tensor]:
        loss_dict = super().get_loss_dict(outputs, batch, metrics_dict)
        if not self.training:
            return loss_dict
        if "language_index" not in batch:
            raise ValueError(
                "the training batch has no language targets; train vqff-langsplat with VQFFLangSplatDataManager "
                "(pipeline.datamanager), which adds them"
            )
        index, table = batch["language_index"], batch["language_table"]
        self._check_targets(index, table)
        cells = self._random_cells(index, self.config.language_pixels)
        cos, l1, _ = self._language_errors(outputs["language_latents"], index, table, cells)
        loss_dict["language_loss"] = (
            self.config.language_cosine_weight * cos.mean() + self.config.language_l1_weight * l1.mean()
        )
        return loss_dict

    @torch.no_grad()
    def get_image_metrics_and_images(self, outputs, batch) -> tuple[dict[str, float], dict[str, Tensor]]:
        """splatfacto's image metrics plus ``language_cosine_<level>``: the mean cosine between decoded and teacher
        embeddings over all teacher pixels of the image (when the batch has teacher maps)."""
        metrics, images = super().get_image_metrics_and_images(outputs, batch)
        if "language_index" in batch and "language_latents" in outputs:
            latents, index, table = outputs["language_latents"], batch["language_index"], batch["language_table"]
            self._check_targets(index, table)
            cells, chunk = index.shape[1] * index.shape[2], max(1, self.config.decode_chunk_pixels)
            total = torch.zeros(self.num_levels, device=latents.device)
            compared = torch.zeros(self.num_levels, device=latents.device)
            for start in range(0, cells, chunk):  # all teacher pixels, never [3, h * w, D] at once
                chunk_cells = torch.arange(start, min(start + chunk, cells), device=index.device)
                cos, _, count = self._language_errors(latents, index, table, chunk_cells.expand(self.num_levels, -1))
                total += (1 - cos) * count
                compared += count
            for level, name in enumerate(SEMANTIC_LEVELS):
                if compared[level] > 0:
                    metrics[f"language_cosine_{name}"] = float(total[level] / compared[level])
        return metrics, images


def _levels(scales: Sequence[float] | Sequence[int], num_levels: int) -> list[int]:
    """Semantic level indices from ``scales`` (ints, or floats with integral values)."""
    levels = []
    for s in scales:
        if float(s) != int(float(s)) or not 0 <= int(float(s)) < num_levels:
            raise ValueError(
                f"vqff-langsplat renders semantic levels 0 (subpart), 1 (part), 2 (whole); got scale {s!r}. Pass "
                "levels such as model.default_feature_scales()"
            )
        levels.append(int(float(s)))
    if not levels:
        raise ValueError("scales is empty; pass at least one level (e.g. model.default_feature_scales())")
    return levels


def _resolve_dim(configured: int | None, teacher: dict | None) -> int:
    """The CLIP dimension: the teacher's, checked against the config where both are given."""
    found = None if teacher is None else int(teacher["dim"])
    if configured is not None and found is not None and int(configured) != found:
        raise ValueError(
            f"--pipeline.model.language-dim is {configured} but the teacher features have dimension {found}; fix "
            f"the setting or use features of dimension {configured}"
        )
    if configured is not None:
        return int(configured)
    if found is not None:
        return found
    raise ValueError(
        "VQFFLangSplatModel needs its teacher features' dimension: train it with VQFFLangSplatDataManager, which "
        f"records it in the dataset metadata ('{LANGUAGE_METADATA_KEY}'), or set --pipeline.model.language-dim"
    )
