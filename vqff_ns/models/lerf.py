"""vqff-lerf: nerfacto plus LERF's language field, with amortized multi-scale rendering for export.

The RGB/density part is nerfacto, untouched. The language branch (``vqff_ns.fields.lerf_field``) is rendered with
the weights of nerfacto's final samples (detached, so language losses do not move geometry), restricted to the
``num_language_samples`` heaviest samples of each ray (LERF: 24).

Scales: a sample is conditioned on one scalar scale in world units. In training it comes from the ray metadata the
datamanager writes (``clip_scale + clip_scale_per_distance * distance``: a CLIP tile's extent at the sample's
depth, or a precomputed map's scale value); for rendering it is given. LERF renders and queries 30 scales from 0 to
1.5 (:meth:`VQFFLerfModel.default_feature_scales`).

Export reads the field through :meth:`VQFFLerfModel.render_feature_sets` (CLIP at every scale, DINO and the RGB
image from one pass: density and hash-grid features are sampled once per ray and only the scale-conditioned CLIP
head runs per scale; :meth:`VQFFLerfModel.render_feature_scales` is the same for one set), and the encoder spec
through :meth:`VQFFLerfModel.feature_encoder_spec`. The fused feature render (``feature_render_path``, the default
on CUDA) is the heads' exact rewrite (:meth:`VQFFLanguageField.clip_composite`); the hash grids run the Triton
kernel on CUDA (``kernel_backend``).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from jaxtyping import Float
from nerfstudio.cameras.rays import RayBundle, RaySamples
from nerfstudio.field_components.field_heads import FieldHeadNames
from nerfstudio.models.nerfacto import NerfactoModel, NerfactoModelConfig
from torch import Tensor
from torch.nn import Parameter

from vqff_ns.data.datamanager import TEACHER_METADATA_KEY
from vqff_ns.fields.hash_encoding import use_kernel_hash_encodings
from vqff_ns.fields.lerf_field import VQFFLanguageField, resolve_implementation
from vqff_ns.models.lerf_render import LerfFeatureRendering
from vqff_ns.models.lpips import lazy_lpips
from vqff_ns.viewer.relevancy import RelevancyPrompt

EXTRA_STATE_VERSION = 1
"""Version of the teacher description stored in checkpoints (``get_extra_state``)."""


@dataclass
class VQFFLerfModelConfig(NerfactoModelConfig):
    """nerfacto with LERF's hash-grid language field (CLIP head conditioned on scale, DINO head)."""

    _target: type = field(default_factory=lambda: VQFFLerfModel)
    """Model class to instantiate."""
    implementation: Literal["auto", "tcnn", "torch"] = "auto"
    """Hash grids and MLPs: auto uses tiny-cuda-nn when it is installed and the device is CUDA, else torch."""
    clip_loss_weight: float = 0.1
    """Weight of the Huber loss between rendered and teacher CLIP embeddings (LERF: 0.1)."""
    clip_huber_delta: float = 1.25
    """Delta of the CLIP Huber loss (LERF: 1.25)."""
    dino_loss_weight: float = 1.0
    """Weight of the MSE loss between rendered and teacher DINO features (LERF: 1.0)."""
    num_language_samples: int = 24
    """The language field is evaluated at this many samples of highest weight per ray (LERF: 24); 0: all."""
    language_grid_levels: tuple[int, ...] = (12, 12)
    """Levels of each language hash grid (LERF: two grids of 12)."""
    language_grid_resolutions: tuple[tuple[int, int], ...] = ((16, 128), (128, 512))
    """(coarsest, finest) resolution of each language hash grid."""
    language_grid_log2_hashmap_sizes: tuple[int, ...] = (19, 19)
    """log2 of the table size of each language hash grid."""
    language_features_per_level: int = 8
    """Features per level of the language hash grids (LERF: 8)."""
    clip_hidden_dim: int = 256
    """Width of the CLIP head (LERF: 256)."""
    clip_num_hidden_layers: int = 4
    """Hidden layers of the CLIP head (LERF: 4)."""
    dino_hidden_dim: int = 256
    """Width of the DINO head (LERF: 256)."""
    dino_num_hidden_layers: int = 1
    """Hidden layers of the DINO head (LERF: 1)."""
    max_scale: float = 1.5
    """Largest world scale rendered for export and relevancy with a CLIP-pyramid teacher (LERF: 1.5)."""
    num_feature_scales: int = 30
    """Number of scales of default_feature_scales(), used by export and the viewer's relevancy (LERF: 30)."""
    viewer_vqff: Path | None = None
    """A .vqff export of this run with depth (ns-vqff export) whose prompt points the viewer's "Show 3D points"
    draws; None: typed into the viewer's "3D points VQ-FF" box."""
    feature_heads_autocast: Literal["off", "float16", "bfloat16"] = "float16"
    """Precision of the CLIP and DINO heads in render_feature_scales / render_feature_sets on CUDA (the export): the
    heads are most of the export's render time and run on tensor cores under autocast; off evaluates them in
    float32. Density, sampling and the hash grids stay in float32; training, evaluation renders and the viewer
    (get_outputs) are not affected, so on CUDA their "clip" differs from the export's by the float16 rounding."""
    feature_render_path: Literal["auto", "fused", "reference"] = "auto"
    """How render_feature_scales / render_feature_sets (the export) evaluate the language heads. fused: the exact
    rewrites of VQFFLanguageField.clip_composite / dino_composite (first CLIP layer once per sample, all scales in
    one batched computation, compositing before the last linear layer; CLIP's norms and composites in float32, DINO's
    hidden layer and weighted mean in the heads' precision, its last layer in float32); reference: the
    heads once per scale on every language sample, as get_outputs does; auto: fused on CUDA, reference on the CPU
    (whose exports then stay byte-identical to the reference's)."""
    feature_render_tolerance: float = 0.0
    """fused path: > 0 runs each ray's CLIP head on its heaviest samples only, as many as keep its embedding within
    asin(tolerance) of the every-sample render at every scale, a bound certified per ray after the head has run (rays
    that miss it are rendered again from every sample; VQFFLanguageField.clip_composite). 0.005: cosine >= 0.9999875
    to the every-sample render. It saves what a field's weights allow: nerfacto's proposal sampling spreads a ray's
    weight over its near-surface samples (at 0.005 it saved 0.5% of the head on the GPU benchmark's field and 4% on
    the CPU tiny preset's, docs/benchmarks.md). 0 (default): every sample, the exact rewrite. The reference path
    always renders every sample."""
    feature_head_kernel_layers: Literal["all", "last"] = "all"
    """fused path with Triton: the CLIP head's hidden layers inside the composite kernel, all (default: every
    activation of a (sample, scale) row stays in registers) or the last (the others as cuBLAS matmuls that write their
    activations); the same arithmetic (VQFFLanguageField.clip_composite). On an H200 all rendered a gpu-preset view in
    158 ms against 179, in 9.6 GB against 12.6, both within the quality guard (docs/benchmarks.md, session 16)."""
    feature_head_rows_per_pass: int = 1 << 22
    """fused path: at most this many (sample, scale) rows go through the CLIP head at once (bounds memory: about
    1.5 kB of activations per row in float16); the scales are split into groups to stay below it."""
    kernel_backend: Literal["auto", "triton", "torch"] = "auto"
    """The torch-implementation hash grids (language grids, nerfacto's density grid and proposal networks; not
    tiny-cuda-nn's): auto runs the Triton kernel on CUDA and nerfstudio's torch code on the CPU; triton everywhere
    (on the CPU through Triton's interpreter: slow, for tests); torch is the reference. Same parameters either way."""
    eval_clip_scale: float | None = None
    """Scale of the "clip" output in evaluation renders; None: the middle of the default feature scales."""
    clip_dim: int | None = None
    """CLIP dimension; None takes it from the teacher features (set it to check them)."""
    dino_dim: int | None = None
    """DINO dimension, 0 for no DINO head; None takes it from the teacher features."""


class LanguageSamples(NamedTuple):
    """The samples of a ray batch that the language field is evaluated at."""

    positions: Float[Tensor, "R K 3"]
    distances: Float[Tensor, "R K 1"]
    weights: Float[Tensor, "R K 1"]


class VQFFLerfModel(LerfFeatureRendering, NerfactoModel):
    """nerfacto + LERF language field; see the module docstring. A :class:`vqff_ns.models.protocol.FeatureFieldModel`.

    Attributes:
        clip_encoder_spec: spec of the CLIP encoder of the teacher features, None for foreign precomputed features.
        clip_dim: CLIP dimension D.
        dino_dim: DINO dimension (0: no DINO head).
        feature_scale_range: (lowest, highest) scale of :meth:`default_feature_scales`.
        feature_render_stats: after a feature render, its path, precision, kernel backend, rays and samples
            (:class:`vqff_ns.models.lerf_render.FeatureRenderStats`).
    """

    config: VQFFLerfModelConfig
    one_pass_feature_sets = True
    """:meth:`render_feature_sets` samples density and the language hash grids once per ray for every set and the
    RGB image (``FeatureFieldModel``)."""

    def populate_modules(self) -> None:
        teachers = (self.kwargs.get("metadata") or {}).get(TEACHER_METADATA_KEY) or {}
        clip, dino = teachers.get("clip"), teachers.get("dino")
        self.clip_dim = _resolve_dim("clip_dim", self.config.clip_dim, clip, required=True)
        self.dino_dim = _resolve_dim("dino_dim", self.config.dino_dim, dino, required=False)
        self.clip_encoder_spec: dict[str, Any] | None = None if clip is None else clip.get("encoder_spec")
        self.dino_encoder_spec: dict[str, Any] | None = None if dino is None else dino.get("encoder_spec")
        if clip is not None and clip.get("scale_space") == "world" and clip.get("scale_range") is not None:
            lo, hi = clip["scale_range"]
            self.feature_scale_range = (float(lo), float(hi))
        else:
            self.feature_scale_range = (0.0, float(self.config.max_scale))

        implementation = resolve_implementation(self.config.implementation, self.kwargs.get("device"))
        self.config = dataclasses.replace(self.config, implementation=implementation)
        with lazy_lpips():
            super().populate_modules()

        self.language_field = VQFFLanguageField(
            self.scene_box.aabb,
            clip_dim=self.clip_dim,
            dino_dim=self.dino_dim,
            grid_levels=self.config.language_grid_levels,
            grid_resolutions=self.config.language_grid_resolutions,
            grid_log2_hashmap_sizes=self.config.language_grid_log2_hashmap_sizes,
            features_per_level=self.config.language_features_per_level,
            clip_hidden_dim=self.config.clip_hidden_dim,
            clip_num_hidden_layers=self.config.clip_num_hidden_layers,
            dino_hidden_dim=self.config.dino_hidden_dim,
            dino_num_hidden_layers=self.config.dino_num_hidden_layers,
            spatial_distortion=self.field.spatial_distortion,
            implementation=implementation,
            kernel_backend=self.config.kernel_backend,
        )

        # nerfacto's density grid and proposal networks (torch implementation) through the same kernel.
        self.set_kernel_backend(self.config.kernel_backend)

        # Viewer (vqff_ns.viewer.relevancy): a prompt box, found by nerfstudio's viewer among the model's
        # attributes; while a prompt is set, relevancy at every default scale is rendered as extra outputs.
        self.viewer_relevancy = RelevancyPrompt(self, vqff_path=self.config.viewer_vqff)
        for name, element in self.viewer_relevancy.viewer_elements().items():  # relevancy_prompt: the box
            setattr(self, name, element)

    def set_kernel_backend(self, backend: Literal["auto", "triton", "torch"]) -> None:
        """Sets ``config.kernel_backend`` and turns every torch hash grid of the model (nerfacto's density grid and
        proposal networks, the language grids) to it in place; the fused render's Gram kernel reads the config."""
        use_kernel_hash_encodings(self, backend)
        self.config.kernel_backend = backend

    # -- teacher description --------------------------------------------------------------------------------------

    def feature_encoder_spec(self, feature: str = "clip") -> dict[str, Any] | None:
        """Spec of the encoder whose features ``feature`` ("clip" or "dino") was trained on; None when unknown.

        Rebuild the encoder (e.g. to embed text queries) with ``vqff_ns.encoders.build_encoder_from_spec(spec)``.
        """
        if feature == "clip":
            return self.clip_encoder_spec
        if feature == "dino":
            return self.dino_encoder_spec
        raise ValueError(f"unknown feature {feature!r}; vqff-lerf renders 'clip' and 'dino'")

    def default_feature_scales(self) -> list[float]:
        """LERF's scales for export and relevancy: ``num_feature_scales`` values evenly spaced over
        ``feature_scale_range`` (0 to max_scale = 1.5 for a CLIP pyramid; the stored range for precomputed maps)."""
        lo, hi = self.feature_scale_range
        return np.linspace(lo, hi, self.config.num_feature_scales).tolist()

    def export_feature_sets(self) -> dict[str, list[float] | None]:
        """The feature sets export writes, with their scales (None: :meth:`default_feature_scales`): CLIP at LERF's
        30 scales and, when the model has a DINO head, DINO at one scale (the paper quantizes both)."""
        sets: dict[str, list[float] | None] = {"clip": None}
        if self.dino_dim > 0:
            sets["dino"] = [0.0]
        return sets

    def feature_heads_precision(self) -> str:
        """The precision of the language heads in feature renders on this device: ``feature_heads_autocast`` on
        CUDA unless it is "off", else "float32" (what the export records as ``feature_heads_precision``)."""
        setting = self.config.feature_heads_autocast
        return setting if self.device.type == "cuda" and setting != "off" else "float32"

    def get_extra_state(self) -> str:
        """The teacher description, saved in checkpoints so that a loaded model knows its encoder."""
        return json.dumps(
            {
                "version": EXTRA_STATE_VERSION,
                "clip_dim": self.clip_dim,
                "dino_dim": self.dino_dim,
                "clip_encoder_spec": self.clip_encoder_spec,
                "dino_encoder_spec": self.dino_encoder_spec,
                "feature_scale_range": list(self.feature_scale_range),
            }
        )

    def set_extra_state(self, state: Any) -> None:
        data = json.loads(state) if isinstance(state, str) else dict(state)
        dims = {"clip_dim": self.clip_dim, "dino_dim": self.dino_dim}
        for name, built in dims.items():
            if int(data.get(name, built)) != built:
                raise ValueError(
                    f"the checkpoint's language field has {name}={data[name]}, but this model was built with "
                    f"{name}={built} from the current teacher features; load it with the features (and encoder) it "
                    "was trained with"
                )
        # The checkpoint knows what the field was trained with; it wins over the current datamanager's guess.
        self.clip_encoder_spec = data.get("clip_encoder_spec", self.clip_encoder_spec)
        self.dino_encoder_spec = data.get("dino_encoder_spec", self.dino_encoder_spec)
        self.feature_scale_range = tuple(data.get("feature_scale_range", self.feature_scale_range))

    def update_to_step(self, step: int) -> None:
        """Restores the proposal-weight annealing of ``step`` when a checkpoint is loaded (nerfacto sets it only in
        a training callback), so that a loaded model renders exactly as it did in training."""
        super().update_to_step(step)
        self.step = step
        if self.config.use_proposal_weight_anneal:
            fraction = float(np.clip(step / self.config.proposal_weights_anneal_max_num_iters, 0.0, 1.0))
            slope = self.config.proposal_weights_anneal_slope
            self.proposal_sampler.set_anneal(slope * fraction / ((slope - 1) * fraction + 1))

    # -- training -------------------------------------------------------------------------------------------------

    def get_param_groups(self) -> dict[str, list[Parameter]]:
        param_groups = super().get_param_groups()
        param_groups["language"] = list(self.language_field.parameters())
        return param_groups

    def get_outputs(self, ray_bundle: RayBundle) -> dict[str, Tensor | list]:
        if self.training:
            outputs = super().get_outputs(ray_bundle)
            # nerfacto returns its final samples and weights in training; the language field reuses them.
            ray_samples, weights = outputs["ray_samples_list"][-1], outputs["weights_list"][-1]
        else:  # eval and viewer: nerfacto's outputs without a second density pass for the language field
            outputs, ray_samples, weights = self._nerfacto_eval_outputs(ray_bundle)
        samples = self._language_samples(ray_samples, weights)
        features = self.language_field.encode(samples.positions)
        if self.training:
            scales = self._training_scales(ray_bundle, samples)
        else:
            scales = torch.full_like(samples.distances, self._eval_clip_scale())
        outputs["clip"] = self._render_clip(features, scales, samples.weights)
        if self.dino_dim > 0:
            outputs["dino"] = self._render_mean(self.language_field.dino(features), samples.weights)
        if not self.training and self.viewer_relevancy.active:
            outputs["relevancy_per_scale"] = torch.stack(
                [
                    self.viewer_relevancy(self._render_clip(features, torch.full_like(scales, s), samples.weights))
                    for s in self.default_feature_scales()
                ],
                dim=-1,
            )
        return outputs

    def get_metrics_dict(self, outputs, batch) -> dict[str, Tensor]:
        metrics = super().get_metrics_dict(outputs, batch)
        if self.training and "clip" in batch:
            target = batch["clip"].to(outputs["clip"])
            metrics["clip_cosine"] = F.cosine_similarity(outputs["clip"].detach(), target, dim=-1).mean()
        return metrics

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> dict[str, Tensor]:
        loss_dict = super().get_loss_dict(outputs, batch, metrics_dict)
        if not self.training:
            return loss_dict
        if "clip" not in batch:
            raise ValueError(
                "the training batch has no 'clip' targets; train vqff-lerf with VQFFLerfDataManager "
                "(pipeline.datamanager), which adds them"
            )
        clip = F.huber_loss(
            outputs["clip"], batch["clip"].to(outputs["clip"]), delta=self.config.clip_huber_delta, reduction="none"
        )
        loss_dict["clip_loss"] = self.config.clip_loss_weight * clip.sum(dim=-1).nanmean()
        if self.dino_dim > 0:
            if "dino" not in batch:
                raise ValueError(
                    "the model has a DINO head but the batch has no 'dino' targets; keep "
                    "--pipeline.datamanager.use-dino True or set --pipeline.model.dino-dim 0"
                )
            dino = F.mse_loss(outputs["dino"], batch["dino"].to(outputs["dino"]), reduction="none")
            loss_dict["dino_loss"] = self.config.dino_loss_weight * dino.sum(dim=-1).nanmean()
        return loss_dict

    # -- rendering ------------------------------------------------------------------------------------------------

    @torch.no_grad()
    def get_outputs_for_camera_ray_bundle(self, camera_ray_bundle: RayBundle) -> dict[str, Tensor]:
        outputs = super().get_outputs_for_camera_ray_bundle(camera_ray_bundle)
        per_scale = outputs.pop("relevancy_per_scale", None)
        if per_scale is not None:
            outputs.update(self.viewer_relevancy.images(per_scale, outputs["rgb"]))
        return outputs

    # -- helpers --------------------------------------------------------------------------------------------------

    def _nerfacto_eval_outputs(
        self, ray_bundle: RayBundle
    ) -> tuple[dict[str, Tensor], RaySamples, Float[Tensor, "R S 1"]]:
        """``NerfactoModel.get_outputs`` outside training (the same outputs; a test compares them), plus the final
        samples and weights, which nerfacto keeps only in training and the language field needs."""
        ray_samples, weights_list, ray_samples_list = self.proposal_sampler(ray_bundle, density_fns=self.density_fns)
        field_outputs = self.field.forward(ray_samples, compute_normals=self.config.predict_normals)
        weights = ray_samples.get_weights(field_outputs[FieldHeadNames.DENSITY])
        outputs = {
            "rgb": self.renderer_rgb(rgb=field_outputs[FieldHeadNames.RGB], weights=weights),
            "accumulation": self.renderer_accumulation(weights=weights),
            "depth": self.renderer_depth(weights=weights, ray_samples=ray_samples),
            "expected_depth": self.renderer_expected_depth(weights=weights, ray_samples=ray_samples),
        }
        if self.config.predict_normals:
            normals = self.renderer_normals(normals=field_outputs[FieldHeadNames.NORMALS], weights=weights)
            pred_normals = self.renderer_normals(field_outputs[FieldHeadNames.PRED_NORMALS], weights=weights)
            outputs["normals"] = self.normals_shader(normals)
            outputs["pred_normals"] = self.normals_shader(pred_normals)
        for i in range(self.config.num_proposal_iterations):
            outputs[f"prop_depth_{i}"] = self.renderer_depth(weights=weights_list[i], ray_samples=ray_samples_list[i])
        return outputs, ray_samples, weights

    def _sample_density(self, ray_bundle: RayBundle) -> tuple[RaySamples, Float[Tensor, "R S 1"]]:
        """nerfacto's final samples and their weights, without the colour head."""
        ray_samples, _, _ = self.proposal_sampler(ray_bundle, density_fns=self.density_fns)
        density, _ = self.field.get_density(ray_samples)
        return ray_samples, ray_samples.get_weights(density)

    def _language_samples(self, ray_samples: RaySamples, weights: Float[Tensor, "R S 1"]) -> LanguageSamples:
        """The ``num_language_samples`` heaviest samples of each ray (weights detached: no gradient to geometry)."""
        weights = weights.detach()
        frustums = ray_samples.frustums
        positions = frustums.get_positions().detach()
        distances = ((frustums.starts + frustums.ends) / 2).detach()
        k = self.config.num_language_samples
        if 0 < k < weights.shape[-2]:
            weights, idx = torch.topk(weights, k, dim=-2, sorted=False)
            positions = torch.gather(positions, -2, idx.expand(*idx.shape[:-1], 3))
            distances = torch.gather(distances, -2, idx)
        return LanguageSamples(positions, distances, weights)

    def _training_scales(self, ray_bundle: RayBundle, samples: LanguageSamples) -> Float[Tensor, "R K 1"]:
        metadata = ray_bundle.metadata or {}
        if "clip_scale" not in metadata or "clip_scale_per_distance" not in metadata:
            raise ValueError(
                "training rays carry no clip_scale metadata; train vqff-lerf with VQFFLerfDataManager, which adds "
                "a scale to every ray"
            )
        offset = metadata["clip_scale"][:, None, :]
        per_distance = metadata["clip_scale_per_distance"][:, None, :]
        return offset + per_distance * samples.distances

    def _eval_clip_scale(self) -> float:
        if self.config.eval_clip_scale is not None:
            return float(self.config.eval_clip_scale)
        return float(sum(self.feature_scale_range) / 2)

    def _render_clip(
        self, features: Tensor, scales: Float[Tensor, "R K 1"], weights: Float[Tensor, "R K 1"]
    ) -> Float[Tensor, "R D"]:
        """LERF's CLIP renderer: weighted sum of unit embeddings, renormalized."""
        summed = (weights * self.language_field.clip(features, scales)).sum(dim=-2)
        return summed / summed.norm(dim=-1, keepdim=True).clamp_min(1e-12)

    @staticmethod
    def _render_mean(values: Float[Tensor, "R K C"], weights: Float[Tensor, "R K 1"]) -> Float[Tensor, "R C"]:
        """Weighted mean over the samples of each ray."""
        return (weights * values).sum(dim=-2) / weights.sum(dim=-2).clamp_min(1e-8)


def _resolve_dim(name: str, configured: int | None, teacher: dict | None, required: bool) -> int:
    """The dimension of a head: the teacher's, checked against the config where both are given."""
    found = None if teacher is None else int(teacher["dim"])
    if configured is not None and found is not None and int(configured) != found:
        raise ValueError(
            f"--pipeline.model.{name.replace('_', '-')} is {configured} but the teacher features have dimension "
            f"{found}; fix the setting or use features of dimension {configured}"
        )
    if configured is not None:
        return int(configured)
    if found is not None:
        return found
    if required:
        raise ValueError(
            f"VQFFLerfModel needs its teacher features' dimension: train it with VQFFLerfDataManager, which records "
            f"it in the dataset metadata ('{TEACHER_METADATA_KEY}'), or set --pipeline.model.{name.replace('_', '-')}"
        )
    return 0
