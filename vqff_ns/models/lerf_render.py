"""vqff-lerf's feature renders for export, eval and the viewer: every set's multi-scale maps (and the RGB image and
depth) of one camera from one sampling pass per ray chunk.

:class:`LerfFeatureRendering` is a mixin of :class:`vqff_ns.models.lerf.VQFFLerfModel` (the
:class:`~vqff_ns.models.protocol.FeatureFieldModel` render members). Two paths evaluate the language heads: the
reference (the heads once per scale, as ``get_outputs``) and the fused one (the heads' exact rewrite,
:meth:`vqff_ns.fields.lerf_field.VQFFLanguageField.clip_composite`); ``feature_render_path="auto"`` takes the fused
path on CUDA and the reference on the CPU.
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping, Sequence
from typing import Literal

import torch
from jaxtyping import Float
from nerfstudio.cameras.cameras import Cameras
from torch import Tensor

from vqff_ns.fields.lerf_field import CompositeCounts
from vqff_ns.models.protocol import FeatureRender


class FeatureRenderStats:
    """What a feature render computed, summed over its chunks (``summary()`` is JSON-ready)."""

    def __init__(self, path: str, precision: str, kernel_backend: str) -> None:
        self.path, self.precision, self.kernel_backend = path, precision, kernel_backend
        self.rays = 0
        self.language_samples = 0
        self.clip = CompositeCounts()

    def add(self, weights: Float[Tensor, "R K 1"]) -> None:
        self.rays += weights.shape[0]
        self.language_samples += weights.shape[0] * weights.shape[1]

    def summary(self) -> dict[str, float | int | str]:
        summary: dict[str, float | int | str] = {
            "path": self.path,
            "heads_precision": self.precision,
            "kernel_backend": self.kernel_backend,
            "rays": self.rays,
            "language_samples": self.language_samples,
        }
        if self.path == "fused":
            summary["clip_head_samples"] = self.clip.head_samples
            summary["clip_rays_every_sample"] = self.clip.every_sample_rays
            summary["clip_rays_rendered_again"] = self.clip.rendered_again
        return summary


class LerfFeatureRendering:
    """The feature-render members of vqff-lerf (a mixin: it uses the model's sampler, fields and config).

    Attributes:
        feature_render_stats: after a feature render, its path, precision, kernel backend, rays and samples
            (:meth:`FeatureRenderStats.summary`).
    """

    @torch.no_grad()
    def render_feature_scales(
        self,
        camera: Cameras,
        scales: Sequence[float],
        feature: str = "clip",
        *,
        dtype: torch.dtype = torch.float32,
        output_device: str | torch.device | None = None,
    ) -> Float[Tensor, "M H W D"]:
        """Feature maps of one camera at several scales, the export's hot path.

        Per chunk of ``config.eval_num_rays_per_chunk`` rays: proposal sampling, density and the language hash grids
        run once; only the scale-conditioned CLIP head runs per scale, on CUDA under the autocast of
        ``config.feature_heads_autocast`` (fused path: all scales in one batched computation, every language sample;
        ``feature_render_stats`` records the path, precision, kernel backend and sample count). Renders in eval mode
        (restored after). :meth:`render_feature_sets` does the same for several feature sets and the RGB image in one
        pass.

        Args:
            camera: one camera (``cameras[i : i + 1]``).
            scales: M world scales, e.g. :meth:`default_feature_scales`; ignored for "dino".
            feature: "clip" (unit-norm embeddings, [M, H, W, D]) or "dino" (raw, [1, H, W, Ddino]).
            dtype: dtype of the result (float16 halves the memory of large exports).
            output_device: where the result is assembled; None: the model's device.
        """
        return self.render_feature_sets(camera, {feature: scales}, dtype=dtype, output_device=output_device).maps[
            feature
        ]

    @torch.no_grad()
    def render_feature_sets(
        self,
        camera: Cameras,
        sets: Mapping[str, Sequence[float]],
        *,
        rgb: bool = False,
        depth: bool = False,
        dtype: torch.dtype = torch.float32,
        output_device: str | torch.device | None = None,
    ) -> FeatureRender:
        """Several feature sets of one camera, and optionally its RGB image and depth, from one sampling pass per
        chunk.

        What the export renders for each view (``FieldFrameSource``): the proposal sampling, density and language
        hash grids run once for all sets (and nerfacto's colour head once when ``rgb``), instead of once per set and
        again for the image. Each map equals :meth:`render_feature_scales` of its set, and the image equals
        ``get_outputs_for_camera(camera)["rgb"]``.

        Args:
            camera: one camera (``cameras[i : i + 1]``).
            sets: feature set -> scales, e.g. ``{"clip": model.default_feature_scales(), "dino": [0.0]}``.
            rgb: also render the RGB image.
            depth: also render nerfacto's ``expected_depth`` (along the unit rays) from the same samples.
            dtype, output_device: as :meth:`render_feature_scales` (the RGB image and depth too are put on
                ``output_device``).

        Returns:
            :class:`~vqff_ns.models.protocol.FeatureRender` ({set: [M, H, W, D]}, RGB [H, W, 3] or None, depth
            [H, W] or None).
        """
        camera = self._check_camera(camera)
        if not sets:
            raise ValueError("no feature set to render; pass e.g. {'clip': model.default_feature_scales()}")
        self._heads_autocast()  # checks the settings before any rendering
        self.resolved_feature_render_path()
        plan: dict[str, list[float]] = {}
        dims: dict[str, int] = {}
        for feature, scales in sets.items():
            if feature == "clip":
                plan[feature] = [float(s) for s in scales]
                if not plan[feature]:
                    raise ValueError("scales is empty; pass at least one scale (e.g. model.default_feature_scales())")
                dims[feature] = self.clip_dim
            elif feature == "dino":
                if self.dino_dim == 0:
                    raise ValueError("this model has no DINO head (trained with --pipeline.datamanager.use-dino False)")
                plan[feature], dims[feature] = [0.0], self.dino_dim
            else:
                raise ValueError(f"unknown feature {feature!r}; vqff-lerf renders 'clip' and 'dino'")
        was_training = self.training
        self.eval()
        try:
            bundle = camera.generate_rays(camera_indices=0, keep_shape=True)
            height, width = bundle.shape
            num_rays = height * width
            device = output_device or self.device
            out = {f: torch.empty(len(plan[f]), num_rays, dims[f], dtype=dtype, device=device) for f in plan}
            image = torch.empty(num_rays, 3, device=self.device) if rgb else None
            depth_map = torch.empty(num_rays, device=self.device) if depth else None
            chunk = self.config.eval_num_rays_per_chunk
            fused = self.resolved_feature_render_path() == "fused"
            stats = FeatureRenderStats(
                "fused" if fused else "reference", self.feature_heads_precision(), self.config.kernel_backend
            )
            for start in range(0, num_rays, chunk):
                rays = bundle.get_row_major_sliced_ray_bundle(start, start + chunk).to(self.device)
                end = start + len(rays)
                if self.collider is not None:
                    rays = self.collider(rays)
                if image is None:
                    ray_samples, weights = self._sample_density(rays)
                else:
                    nerfacto, ray_samples, weights = self._nerfacto_eval_outputs(rays)
                    image[start:end] = nerfacto["rgb"]
                if depth_map is not None:
                    depth_map[start:end] = self.renderer_expected_depth(weights=weights, ray_samples=ray_samples)[:, 0]
                samples = self._language_samples(ray_samples, weights)
                stats.add(samples.weights)
                features = self.language_field.encode(samples.positions)
                if fused:
                    chunk_out = {f: out[f][:, start:end] for f in plan}
                    maps = self._render_language_fused(features, samples.weights, plan, stats, out=chunk_out)
                    for feature, rendered in maps.items():
                        if rendered is not chunk_out[feature]:  # not rendered in place
                            chunk_out[feature].copy_(rendered)
                    continue
                with self._heads_autocast():
                    for feature, scales in plan.items():
                        if feature == "dino":
                            rendered = self._render_mean(self.language_field.dino(features), samples.weights)
                            out[feature][0, start:end] = rendered.to(out[feature])
                            continue
                        for m, scale in enumerate(scales):
                            scale_t = torch.full_like(samples.distances, scale)
                            out[feature][m, start:end] = self._render_clip(features, scale_t, samples.weights).to(
                                out[feature]
                            )
            maps = {f: out[f].view(len(plan[f]), height, width, dims[f]) for f in plan}
            self.feature_render_stats = stats.summary()
            return FeatureRender(
                maps,
                None if image is None else image.view(height, width, 3).to(device),
                None if depth_map is None else depth_map.view(height, width).to(device),
            )
        finally:
            self.train(was_training)

    @torch.no_grad()
    def render_feature_scales_naive(
        self, camera: Cameras, scales: Sequence[float], **kwargs
    ) -> Float[Tensor, "M H W D"]:
        """Reference for :meth:`render_feature_scales` (and its benchmark baseline): one full feature render per
        scale, each with its own proposal sampling, density and hash-grid pass."""
        if not len(scales):
            raise ValueError("scales is empty; pass at least one scale")
        return torch.cat([self.render_feature_scales(camera, [s], **kwargs) for s in scales])

    def _heads_autocast(self) -> contextlib.AbstractContextManager:
        """Autocast for the language heads of feature renders (``config.feature_heads_autocast``; CUDA only)."""
        setting = self.config.feature_heads_autocast
        if setting not in ("off", "float16", "bfloat16"):
            raise ValueError(f"feature_heads_autocast must be off, float16 or bfloat16, got {setting!r}")
        if setting == "off" or self.device.type != "cuda":
            return contextlib.nullcontext()
        return torch.autocast("cuda", dtype=getattr(torch, setting))

    def _check_camera(self, camera: Cameras) -> Cameras:
        if not isinstance(camera, Cameras):
            raise ValueError(f"camera must be a nerfstudio Cameras, got {type(camera).__name__}")
        if camera.shape == ():
            camera = camera.reshape((1,))
        if camera.shape != (1,):
            raise ValueError(f"render one camera at a time (cameras[i : i + 1]), got a batch of shape {camera.shape}")
        return camera

    def resolved_feature_render_path(self) -> Literal["fused", "reference"]:
        """``feature_render_path`` on this device: auto is fused on CUDA, reference elsewhere."""
        path = self.config.feature_render_path
        if path not in ("auto", "fused", "reference"):
            raise ValueError(f"feature_render_path must be auto, fused or reference, got {path!r}")
        if not 0.0 <= self.config.feature_render_tolerance < 1.0:
            raise ValueError(
                f"feature_render_tolerance must be in [0, 1) (0: every sample), got {self.config.feature_render_tolerance}"
            )
        if self.config.feature_head_kernel_layers not in ("all", "last"):
            raise ValueError(
                f"feature_head_kernel_layers must be all or last, got {self.config.feature_head_kernel_layers!r}"
            )
        if self.config.feature_head_rows_per_pass < 1:
            raise ValueError(f"feature_head_rows_per_pass must be >= 1, got {self.config.feature_head_rows_per_pass}")
        if path == "auto":
            return "fused" if self.device.type == "cuda" else "reference"
        return path

    def _render_language_fused(
        self,
        features: Float[Tensor, "R K F"],
        weights: Float[Tensor, "R K 1"],
        plan: Mapping[str, list[float]],
        stats: FeatureRenderStats,
        out: Mapping[str, Tensor] | None = None,
    ) -> dict[str, Float[Tensor, "M R D"]]:
        """The sets of ``plan`` for one chunk of rays by the heads' exact rewrites: CLIP by
        :meth:`VQFFLanguageField.clip_composite` (hidden layers in the heads' precision, norms and composites in
        float32; each ray from its heaviest samples within ``config.feature_render_tolerance``), DINO by
        :meth:`VQFFLanguageField.dino_composite` (hidden layers in the heads' precision, every sample). ``out``:
        where each set's maps go (the CLIP maps are written there when it is a float32 tensor on the model's
        device; the returned map is then that tensor)."""
        precision = self.feature_heads_precision()
        compute_dtype = torch.float32 if precision == "float32" else getattr(torch, precision)
        maps: dict[str, Tensor] = {}
        for feature, scales in plan.items():
            if feature == "dino":
                maps[feature] = self.language_field.dino_composite(features, weights[..., 0], compute_dtype)[None]
            else:
                target = None if out is None else out.get(feature)
                in_place = target is not None and target.dtype == torch.float32 and target.device == features.device
                maps[feature] = self.language_field.clip_composite(
                    features,
                    weights[..., 0],
                    torch.tensor(scales, dtype=torch.float32),
                    compute_dtype=compute_dtype,
                    max_rows_per_pass=self.config.feature_head_rows_per_pass,
                    kernel_backend=self.config.kernel_backend,
                    tolerance=self.config.feature_render_tolerance,
                    counts=stats.clip,
                    kernel_layers=self.config.feature_head_kernel_layers,
                    out=target if in_place else None,
                )
        return maps
