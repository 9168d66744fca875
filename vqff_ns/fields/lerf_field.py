"""The language branch of vqff-lerf: multi-resolution hash grids with a scale-conditioned CLIP head and a DINO head.

As LERF: positions (detached from the density field) go through the scene contraction, then through several
hash grids whose features are concatenated (LERF composes two 12-level grids, because tiny-cuda-nn allows at most 16
levels per grid). The CLIP head is an MLP on ``[hash features, scale]`` (one scalar) with unit-normalized output; the
DINO head an MLP on the hash features alone.

The branch is split so that :meth:`VQFFLanguageField.encode` (the hash grids) runs once per sample and
:meth:`VQFFLanguageField.clip` (the small head) once per sample and scale: multi-scale rendering pays for the grids
once. Hash grids and MLPs use tiny-cuda-nn when it is installed and the device is CUDA, the torch implementation
otherwise, whose hash grids run the Triton kernel on CUDA (``kernel_backend``). :meth:`VQFFLanguageField.clip_composite`
and :meth:`VQFFLanguageField.dino_composite` are the export's exact rewrites of the heads plus compositing.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from jaxtyping import Float
from nerfstudio.data.scene_box import SceneBox
from nerfstudio.field_components.mlp import MLP
from nerfstudio.field_components.spatial_distortions import SpatialDistortion
from torch import Tensor, nn

from vqff_ns.fields.hash_encoding import KernelHashEncoding, use_kernel_hash_encodings
from vqff_ns.kernels.heads import composite_head, composite_norms, composite_tail, last_layer_factor
from vqff_ns.kernels.launch import KernelBackend, use_triton

Implementation = Literal["auto", "tcnn", "torch"]
KernelLayers = Literal["all", "last"]
"""The hidden layers of the CLIP composite inside its kernel: all (:func:`vqff_ns.kernels.heads.composite_head`: the
first layer's per-sample products in, no activation of a (sample, scale) row goes to memory) or the last
(:func:`vqff_ns.kernels.heads.composite_tail`: the first layers as matmuls that write their activations). The same
arithmetic; the torch backend runs the same layers either way."""


def tcnn_available() -> bool:
    """Whether tiny-cuda-nn imports (nerfstudio's own check)."""
    from nerfstudio.utils.external import TCNN_EXISTS

    return bool(TCNN_EXISTS)


def resolve_implementation(
    implementation: Implementation, device: str | torch.device | None
) -> Literal["tcnn", "torch"]:
    """``auto`` -> ``tcnn`` when tiny-cuda-nn is installed and ``device`` is CUDA, else ``torch``.

    An explicit ``tcnn`` without tiny-cuda-nn falls back to torch (nerfstudio prints its speed warning).
    """
    if implementation not in ("auto", "tcnn", "torch"):
        raise ValueError(f"implementation must be auto, tcnn or torch, got {implementation!r}")
    if implementation != "auto":
        return implementation
    on_cuda = device is not None and torch.device(device).type == "cuda"
    return "tcnn" if on_cuda and tcnn_available() else "torch"


class VQFFLanguageField(nn.Module):
    """Hash-grid language field with a scale-conditioned CLIP head and an optional DINO head.

    Args:
        aabb: [2, 3] scene box, used to normalize positions when there is no spatial distortion.
        clip_dim: CLIP embedding dimension D.
        dino_dim: DINO feature dimension; 0 for no DINO head.
        grid_levels: levels of each hash grid (LERF: (12, 12)).
        grid_resolutions: (coarsest, finest) resolution of each grid (LERF: ((16, 128), (128, 512))).
        grid_log2_hashmap_sizes: log2 of each grid's table size (LERF: (19, 19)).
        features_per_level: features per level (LERF: 8).
        clip_hidden_dim: width of the CLIP head (LERF: 256).
        clip_num_hidden_layers: hidden layers of the CLIP head (LERF: 4).
        dino_hidden_dim: width of the DINO head (LERF: 256).
        dino_num_hidden_layers: hidden layers of the DINO head (LERF: 1).
        spatial_distortion: scene contraction applied to positions (nerfacto's), or None for the aabb.
        implementation: "tcnn" or "torch" (resolve "auto" with :func:`resolve_implementation` first).
        kernel_backend: the torch hash grids' kernel (:class:`vqff_ns.fields.hash_encoding.KernelHashEncoding`):
            auto (Triton on CUDA), triton or torch.
    """

    def __init__(
        self,
        aabb: Float[Tensor, "2 3"],
        clip_dim: int,
        dino_dim: int = 0,
        grid_levels: Sequence[int] = (12, 12),
        grid_resolutions: Sequence[tuple[int, int]] = ((16, 128), (128, 512)),
        grid_log2_hashmap_sizes: Sequence[int] = (19, 19),
        features_per_level: int = 8,
        clip_hidden_dim: int = 256,
        clip_num_hidden_layers: int = 4,
        dino_hidden_dim: int = 256,
        dino_num_hidden_layers: int = 1,
        spatial_distortion: SpatialDistortion | None = None,
        implementation: Literal["tcnn", "torch"] = "torch",
        kernel_backend: KernelBackend = "auto",
    ) -> None:
        super().__init__()
        if not (len(grid_levels) == len(grid_resolutions) == len(grid_log2_hashmap_sizes)) or not grid_levels:
            raise ValueError(
                "language grids need one entry each in grid_levels, grid_resolutions and grid_log2_hashmap_sizes, "
                f"got {list(grid_levels)}, {list(grid_resolutions)} and {list(grid_log2_hashmap_sizes)}"
            )
        if clip_dim < 1 or dino_dim < 0:
            raise ValueError(f"clip_dim must be >= 1 and dino_dim >= 0, got {clip_dim} and {dino_dim}")
        self.register_buffer("aabb", aabb.clone().float())
        # The CLIP head's last layer as a triangular factor, for the composite kernel's norms: the latest one, keyed
        # by the layer's tensors and their versions (an optimizer step makes a new one). Not state: derived.
        self._last_layer_factor: tuple[tuple, tuple[Tensor, Tensor, Tensor]] | None = None
        self.spatial_distortion = spatial_distortion
        self.clip_dim, self.dino_dim = int(clip_dim), int(dino_dim)
        self.grids = nn.ModuleList(
            KernelHashEncoding(
                num_levels=int(levels),
                min_res=int(res[0]),
                max_res=int(res[1]),
                log2_hashmap_size=int(log2_size),
                features_per_level=int(features_per_level),
                implementation=implementation,
            )
            for levels, res, log2_size in zip(grid_levels, grid_resolutions, grid_log2_hashmap_sizes, strict=True)
        )
        use_kernel_hash_encodings(self.grids, kernel_backend)
        self.feature_dim = sum(grid.get_out_dim() for grid in self.grids)
        self.clip_head = MLP(
            in_dim=self.feature_dim + 1,
            num_layers=clip_num_hidden_layers + 1,
            layer_width=clip_hidden_dim,
            out_dim=self.clip_dim,
            activation=nn.ReLU(),
            out_activation=None,
            implementation=implementation,
        )
        self.dino_head = (
            MLP(
                in_dim=self.feature_dim,
                num_layers=dino_num_hidden_layers + 1,
                layer_width=dino_hidden_dim,
                out_dim=self.dino_dim,
                activation=nn.ReLU(),
                out_activation=None,
                implementation=implementation,
            )
            if self.dino_dim > 0
            else None
        )

    def encode(self, positions: Float[Tensor, "*bs 3"]) -> Float[Tensor, "*bs F"]:
        """Hash-grid features of world positions (no gradient flows back to the positions)."""
        positions = positions.detach()
        if self.spatial_distortion is not None:
            x = (self.spatial_distortion(positions) + 2.0) / 4.0
        else:
            x = SceneBox.get_normalized_positions(positions, self.aabb)
        # Hash grids expect [0, 1]; points outside are sent to the origin, as nerfacto does for density.
        inside = ((x > 0.0) & (x < 1.0)).all(dim=-1, keepdim=True)
        x = (x * inside).reshape(-1, 3)
        features = torch.cat([grid(x).float() for grid in self.grids], dim=-1)
        return features.view(*positions.shape[:-1], self.feature_dim)

    def clip(self, features: Float[Tensor, "*bs F"], scales: Float[Tensor, "*bs 1"]) -> Float[Tensor, "*bs D"]:
        """Unit-norm CLIP embeddings of hash features at per-sample scales (world units)."""
        scales = scales.to(features).expand(*features.shape[:-1], 1)
        x = torch.cat([features, scales], dim=-1).reshape(-1, self.feature_dim + 1)
        out = self.clip_head(x).float().view(*features.shape[:-1], self.clip_dim)
        return out / out.norm(dim=-1, keepdim=True).clamp_min(1e-12)

    def clip_composite(
        self,
        features: Float[Tensor, "R K F"],
        weights: Float[Tensor, "R K"],
        scales: Float[Tensor, " M"],
        compute_dtype: torch.dtype = torch.float32,
        max_rows_per_pass: int = 1 << 22,
        kernel_backend: KernelBackend = "auto",
        tolerance: float = 0.0,
        counts: CompositeCounts | None = None,
        kernel_layers: KernelLayers = "all",
        out: Float[Tensor, "M R D"] | None = None,
    ) -> Float[Tensor, "M R D"]:
        """LERF's CLIP render of R rays of K samples at M scales, ``normalize(sum_k w_k normalize(head(f_k, s)))``,
        by three exact rewrites (a test compares it with :meth:`clip` composited per scale):

        - the scale is one input of the first layer, ``W [f; s] + b = (W_f f + b) + w_s s``: ``W_f f + b`` runs once
          per sample and each scale only adds ``w_s s`` before the first activation;
        - the last layer is linear, ``o = W h + c``, so a sample's norm is ``sqrt(h.(G h + 2 W^T c) + |c|^2)`` with
          ``G = W^T W`` (an H x H product instead of the D x H layer; the Triton kernel takes ``W``'s triangular
          factor instead, ``|R h + d|^2 + e``: :func:`~vqff_ns.kernels.heads.last_layer_factor`), and the weighted
          sum of unit outputs is ``W (sum_k a_k h_k) + c sum_k a_k`` with ``a_k = w_k / |o_k|``: the last layer runs
          once per ray and scale;
        - ``a`` is divided by its largest entry per ray and scale (the final normalization cancels it), so small
          weights cannot underflow in a half-precision composite.

        The hidden layers run in ``compute_dtype`` (float16 on CUDA: tensor cores); norms and weights in float32; the
        last layer, once per ray and scale, in float16 with float32 accumulation when the heads are 16-bit (its input,
        the per-ray sum divided by the ray's total, is a convex combination of 16-bit activations), else float32; the
        final normalization in float32. Scales are split into groups of at most ``max_rows_per_pass`` (sample, scale)
        rows (about 1.5 kB of activations per row in float16). With Triton (``kernel_backend``; auto: on CUDA) the
        last hidden layer, the norms' quadratic form and the weighted sum run as one kernel that keeps the last
        activations in registers (:func:`vqff_ns.kernels.heads.composite_tail`, float32 sums); the torch route writes
        them and reads them twice (the Gram norms, a half-precision ``bmm``). Heads that do not expose their layers
        (tiny-cuda-nn) composite :meth:`clip` per scale instead.

        ``tolerance`` > 0 renders each ray from its heaviest samples only, with a certified bound. A ray's render is
        ``S = sum_k w_k u_k`` (unit ``u_k``) normalized; leaving out samples of total weight ``d`` moves ``S`` by at
        most ``d``, so the angle between the render of the kept samples ``S'`` and the every-sample render is at most
        ``asin(d / |S'|)``. Each ray takes the fewest heaviest samples from :data:`PARTIAL_SAMPLE_COUNTS` whose
        left-out weight is at most ``tolerance * PARTIAL_MARGIN`` times their own (``|S'|`` is at most that, and is
        known only after the head has run), rays with the same count are rendered together, and every ray with
        ``d > tolerance * |S'|`` at some scale is rendered again from all its samples. So every ray's embedding is
        within ``asin(tolerance)`` of the every-sample render at every scale (0.005: cosine >= 0.9999875), in the
        same precision. 0: every sample (the exact rewrite).

        Args:
            kernel_layers: which hidden layers run inside the composite kernel (:data:`KernelLayers`).
            counts: if given, receives how many (ray, sample) pairs went through the head and how many rays were
                rendered again (:class:`CompositeCounts`; counting the latter syncs with the GPU once per call).
            out: a float32 [M, R, D] tensor on the features' device (a slice of a larger map is fine) to write the
                embeddings into, instead of a new one (the export's render: its maps are written once).

        Returns:
            [M, R, D] unit embeddings (zero for rays of zero weight), float32 (``out`` when given). For renders
            only: no gradient flows through it (its products use fused epilogues, ``_linear_relu``, and write in
            place).
        """
        if not 0.0 <= tolerance < 1.0:
            raise ValueError(f"tolerance must be in [0, 1), got {tolerance}")
        if kernel_layers not in ("all", "last"):
            raise ValueError(f"kernel_layers must be all or last, got {kernel_layers!r}")
        num_rays, num_samples = weights.shape
        scales = scales.to(device=features.device, dtype=torch.float32)
        shape = (len(scales), num_rays, self.clip_dim)
        if out is not None and (
            tuple(out.shape) != shape or out.dtype != torch.float32 or out.device != features.device
        ):
            raise ValueError(
                f"out must be a float32 tensor of shape {list(shape)} on {features.device}, got {out.dtype} "
                f"{list(out.shape)} on {out.device}"
            )
        layers = self._plain_layers(self.clip_head)
        if layers is None:
            if counts is not None:
                counts.head_samples += num_rays * num_samples
            rendered = torch.stack(
                [
                    _normalized(
                        (weights[..., None] * self.clip(features, torch.full_like(weights[..., None], s))).sum(1)
                    )
                    for s in scales.tolist()
                ]
            )
            return rendered if out is None else out.copy_(rendered)
        head = _CompositeHead(
            layers, self.feature_dim, scales, compute_dtype, features.is_cuda, kernel_backend, kernel_layers,
            self._clip_factor,
        )  # fmt: skip
        if tolerance == 0.0 or num_samples == 1:
            if counts is not None:
                counts.head_samples += num_rays * num_samples
            return head.render(features, weights, max_rows_per_pass, out=out)[0]
        return self._clip_composite_partial(features, weights, head, max_rows_per_pass, tolerance, counts, out)

    def _clip_composite_partial(
        self,
        features: Float[Tensor, "R K F"],
        weights: Float[Tensor, "R K"],
        head: _CompositeHead,
        max_rows_per_pass: int,
        tolerance: float,
        counts: CompositeCounts | None,
        out: Float[Tensor, "M R D"] | None = None,
    ) -> Float[Tensor, "M R D"]:
        """:meth:`clip_composite` with ``tolerance`` > 0: each ray from its heaviest samples, certified (into
        ``out`` when given)."""
        num_rays, num_samples = weights.shape
        sorted_weights, order = weights.float().sort(dim=-1, descending=True)
        kept = sorted_weights.cumsum(dim=-1)  # [R, K]: the weight of the k + 1 heaviest samples
        total = kept[:, -1]
        # The fewest heaviest samples whose left-out weight is at most tolerance * margin times their own.
        needed = (kept * (1.0 + tolerance * PARTIAL_MARGIN) < total[:, None]).sum(dim=-1) + 1
        sizes = [k for k in PARTIAL_SAMPLE_COUNTS if k < num_samples] + [num_samples]
        bounds = torch.tensor(sizes, device=weights.device)
        tier = torch.where(total > 0, torch.searchsorted(bounds, needed) + 1, 0)  # 0: zero weight, rendered zero
        # Rays grouped by tier: one stable sort and one count (a single host sync).
        by_tier = torch.sort(tier, stable=True)[1]
        per_tier = torch.bincount(tier, minlength=len(sizes) + 1).tolist()
        shape = (head.num_scales, num_rays, head.out_dim)
        rendered = features.new_zeros(shape, dtype=torch.float32) if out is None else out.zero_()
        again = torch.zeros(num_rays, dtype=torch.bool, device=weights.device)
        samples_used = every_sample = 0
        start = per_tier[0]
        for size, n in zip(sizes, per_tier[1:], strict=True):
            rays = by_tier[start : start + n]
            start += n
            if n == 0:
                continue
            if size == num_samples:  # the rays that need (almost) every sample: rendered with the rest below
                again[rays] = True
                every_sample += n
                continue
            columns = order[rays, :size]
            maps, lengths = head.render(
                features[rays[:, None], columns], sorted_weights[rays, :size], max_rows_per_pass, lengths=True
            )
            rendered[:, rays] = maps
            samples_used += n * size
            left_out = total[rays] - kept[rays, size - 1]
            again[rays] = left_out > tolerance * lengths.amin(dim=0)
        rays = again.nonzero()[:, 0]  # a host sync
        if len(rays):
            rendered[:, rays] = head.render(features[rays], weights[rays], max_rows_per_pass)[0]
        if counts is not None:
            counts.head_samples += samples_used + len(rays) * num_samples
            counts.every_sample_rays += every_sample
            counts.rendered_again += len(rays) - every_sample
        return rendered

    def dino_composite(
        self,
        features: Float[Tensor, "R K F"],
        weights: Float[Tensor, "R K"],
        compute_dtype: torch.dtype = torch.float32,
    ) -> Float[Tensor, "R C"]:
        """The weighted mean of the DINO head over each ray's samples, with the (linear) last layer applied once per
        ray: ``sum_k w_k (W h_k + c) / sum_k w_k = W (sum_k w_k h_k / sum_k w_k) + c`` (zero for rays of zero
        weight, as the reference). float32.

        ``compute_dtype`` float16 / bfloat16 (the heads' precision on CUDA): the hidden layers on the tensor cores
        in that dtype (float32 accumulation, the bias and ReLU in the product's epilogue) and the weighted mean as
        a product with the normalized weights (each ray's a convex combination: no overflow; the mean comes out
        in that dtype); the last layer, once per ray, in float32. float32: every step in float32."""
        if self.dino_head is None:
            raise ValueError("this language field has no DINO head (it was trained without DINO)")
        if compute_dtype not in (torch.float32, torch.float16, torch.bfloat16):
            raise ValueError(f"compute_dtype must be float32, float16 or bfloat16, got {compute_dtype}")
        weights = weights.float()
        total = weights.sum(dim=-1, keepdim=True)
        layers = self._plain_layers(self.dino_head)
        if layers is None:
            values = self.dino(features)
            return (weights[..., None] * values).sum(dim=-2) / total.clamp_min(1e-8)
        if compute_dtype in (torch.float16, torch.bfloat16):
            num_rays, num_samples = weights.shape
            x = features.reshape(num_rays * num_samples, -1).to(compute_dtype)
            for layer in layers[:-1]:
                x = _linear_relu(x, layer.weight.to(compute_dtype).T, layer.bias.to(compute_dtype))
            normalized = (weights / total.clamp_min(1e-8)).to(compute_dtype)  # [R, K]
            mean = torch.bmm(normalized[:, None, :], x.view(num_rays, num_samples, -1)).float()[:, 0]  # [R, H]
        else:
            x = features.float()
            for layer in layers[:-1]:
                x = torch.relu(layer(x))
            mean = torch.einsum("rk,rkh->rh", weights, x) / total.clamp_min(1e-8)
        return F.linear(mean, layers[-1].weight) + layers[-1].bias * (total / total.clamp_min(1e-8))

    def _clip_factor(self, last: nn.Linear, dtype: torch.dtype) -> tuple[Tensor, Tensor, Tensor]:
        """:func:`~vqff_ns.kernels.heads.last_layer_factor` of the CLIP head's last layer in ``dtype``, computed once
        per version of its weights (a QR in float64; the export renders every chunk with the same one)."""
        key = (last.weight.data_ptr(), last.weight._version, last.bias.data_ptr(), last.bias._version, dtype)
        if self._last_layer_factor is None or self._last_layer_factor[0] != key:
            with torch.no_grad():
                self._last_layer_factor = (key, last_layer_factor(last.weight, last.bias, dtype))
        return self._last_layer_factor[1]

    @staticmethod
    def _plain_layers(head: MLP) -> nn.ModuleList | None:
        """The linear layers of a torch MLP with ReLUs between them and no skip connection or output activation
        (the rewrites' assumptions), else None."""
        layers = getattr(head, "layers", None)
        plain = (
            head.tcnn_encoding is None
            and layers is not None
            and len(layers) >= 2
            and not head._skip_connections
            and type(head.activation) is nn.ReLU
            and head.out_activation is None
        )
        return layers if plain else None

    def dino(self, features: Float[Tensor, "*bs F"]) -> Float[Tensor, "*bs Ddino"]:
        """Raw DINO features of hash features."""
        if self.dino_head is None:
            raise ValueError("this language field has no DINO head (it was trained without DINO)")
        out = self.dino_head(features.reshape(-1, self.feature_dim)).float()
        return out.view(*features.shape[:-1], self.dino_dim)


PARTIAL_SAMPLE_COUNTS: tuple[int, ...] = (1, 2, 3, 4, 6, 8, 12, 16)
"""Sample counts a ray of :meth:`VQFFLanguageField.clip_composite` with a tolerance is rendered from (its heaviest;
beyond the last, every sample)."""
PARTIAL_MARGIN = 0.8
"""The share of the tolerance a ray's sample count is chosen for: the rendered length ``|S'|`` is at most the kept
weight, and is known only after the head has run (a smaller margin: more samples, fewer rays rendered again)."""


@dataclass
class CompositeCounts:
    """What :meth:`VQFFLanguageField.clip_composite` computed, summed over calls."""

    head_samples: int = 0
    """(ray, sample) pairs through the CLIP head (each at every scale)."""
    every_sample_rays: int = 0
    """Rays rendered from every sample at once (their weight is spread too far for fewer)."""
    rendered_again: int = 0
    """Rays rendered again from every sample (their partial render missed the tolerance)."""


class _CompositeHead:
    """A plain CLIP head's layers prepared for :meth:`VQFFLanguageField.clip_composite` at M scales: the first
    layer's per-scale biases, the hidden layers in the compute dtype, the last layer's Gram matrix; ``kernel_layers``
    picks the composite kernel (:data:`KernelLayers`)."""

    def __init__(
        self,
        layers: nn.ModuleList,
        feature_dim: int,
        scales: Float[Tensor, " M"],
        compute_dtype: torch.dtype,
        on_cuda: bool,
        kernel_backend: KernelBackend,
        kernel_layers: KernelLayers,
        factor_of: Callable[[nn.Linear, torch.dtype], tuple[Tensor, Tensor, Tensor]] | None = None,
    ) -> None:
        first, hidden, last = layers[0], layers[1:-1], layers[-1]
        self.feature_dim, self.width, self.compute_dtype = feature_dim, first.out_features, compute_dtype
        self.num_scales, self.out_dim = scales.shape[0], last.out_features
        self.first_weight = first.weight[:, :feature_dim].to(compute_dtype).T  # [F, H]
        # The first layer's bias at each scale: b + s w_s (the scale is the layer's last input).
        self.first_bias = (first.bias.float()[None] + scales[:, None] * first.weight[:, feature_dim].float()).to(
            compute_dtype
        )  # [M, H]
        # The hidden layers after the first as (W^T, b), the form both composite kernels and _linear_relu take.
        self.hidden = [(layer.weight.to(compute_dtype).T, layer.bias.to(compute_dtype)) for layer in hidden]
        self.out_bias = last.bias.float()
        out_weight = last.weight.float()
        half = compute_dtype in (torch.float16, torch.bfloat16)
        # The last layer per ray and scale: float16 tensor cores for 16-bit heads (a fifth of the composite's time
        # in float32 on an H100), float32 otherwise.
        self.out_dtype = torch.float16 if half else torch.float32
        self.out_weight_t = out_weight.T.to(self.out_dtype)
        self.gram = (out_weight.T @ out_weight).to(compute_dtype)  # [H, H], symmetric
        self.gram_bias = (2.0 * out_weight.T @ self.out_bias).to(compute_dtype)
        self.bias_sq = self.out_bias.square().sum()  # a tensor: no host sync
        # On CUDA the composite kernel takes 16-bit activations: float32 heads (no autocast) take the torch route.
        self.tail_backend = kernel_backend if half or not on_cuda else "torch"
        self.fuse_all_layers = kernel_layers == "all" and bool(self.hidden)
        # The kernel's norms from the last layer's triangular factor (VQFF_COMPOSITE_NORMS=factor) where it runs and
        # the layer has at least as many outputs as inputs; the torch route always takes the Gram matrix.
        self.factor = None
        kernel_runs = use_triton(self.tail_backend, last.weight.device)
        if factor_of is not None and kernel_runs and self.out_dim >= self.width and composite_norms() == "factor":
            self.factor = factor_of(last, compute_dtype)

    def render(
        self,
        features: Float[Tensor, "R K F"],
        weights: Float[Tensor, "R K"],
        max_rows_per_pass: int,
        lengths: bool = False,
        out: Float[Tensor, "M R D"] | None = None,
    ) -> tuple[Float[Tensor, "M R D"], Float[Tensor, "M R"] | None]:
        """Unit embeddings of R rays of K samples at every scale (written into ``out`` when given: float32, any
        strides) and, with ``lengths``, each one's length before the normalization, ``|sum_k w_k u_k|``."""
        num_rays, num_samples = weights.shape
        flat = features.reshape(num_rays * num_samples, self.feature_dim).to(self.compute_dtype)
        shape = (self.num_scales, num_rays, self.out_dim)
        rendered = flat.new_empty(shape, dtype=torch.float32) if out is None else out
        norms = flat.new_empty(self.num_scales, num_rays, dtype=torch.float32) if lengths else None
        group = max(1, max_rows_per_pass // max(flat.shape[0], 1))
        # Every hidden layer in the composite kernel: the first layer's per-sample products, once for all scales.
        pre = flat @ self.first_weight if self.fuse_all_layers else None
        for m0 in range(0, self.num_scales, group):
            m1 = min(m0 + group, self.num_scales)
            peaks = flat.new_empty((m1 - m0) * num_rays, dtype=torch.float32) if lengths else None
            if pre is not None:
                summed, totals = composite_head(
                    pre, self.first_bias[m0:m1], self.hidden, weights, self.gram,
                    self.gram_bias, self.bias_sq, self.tail_backend, peaks=peaks, factor=self.factor,
                )  # fmt: skip
            else:
                x = flat.new_empty(m1 - m0, flat.shape[0], self.width)
                for i in range(m1 - m0):  # the per-sample part of the first layer, with each scale's bias, the ReLU
                    _linear_relu(flat, self.first_weight, self.first_bias[m0 + i], out=x[i])
                x = x.view(-1, self.width)
                for weight_t, bias in self.hidden[:-1]:
                    x = _linear_relu(x, weight_t, bias)
                # The last hidden layer, the norms and the weighted sum: one Triton kernel, or the torch route.
                last_hidden = self.hidden[-1] if self.hidden else None
                summed, totals = composite_tail(
                    x, weights, self.gram, self.gram_bias, self.bias_sq, last_hidden, self.tail_backend, peaks=peaks,
                    factor=self.factor,
                )  # fmt: skip
            # Divided by the ray's total (the final normalization cancels a positive scale): the input is then a
            # convex combination of 16-bit activations, so it cannot overflow float16; zero-weight rays stay zero.
            totals = totals.view(-1, 1).float()
            inverse = 1.0 / totals.clamp_min(1e-30)
            bias = (self.out_bias[None] * (totals * inverse)).to(self.out_dtype)
            ray_sums = torch.addmm(bias, (summed.float() * inverse).to(self.out_dtype), self.out_weight_t)
            # Normalized straight into the destination: one pass reads the 16-bit sums, the division writes float32
            # (no float32 copy of the sums, no temporary map, nothing copied after).
            if ray_sums.dtype == torch.float32:
                length = ray_sums.norm(dim=-1, keepdim=True)
            else:
                length = torch.linalg.vector_norm(ray_sums, dim=-1, keepdim=True, dtype=torch.float32)
            grouped = (m1 - m0, num_rays, self.out_dim)
            divisor = length.clamp_min(1e-12).view(m1 - m0, num_rays, 1)
            torch.div(ray_sums.view(grouped), divisor, out=rendered[m0:m1])
            if norms is not None:
                # ray_sums = sum_k w_k u_k / sum_k (w_k / |o_k|), and sum_k w_k / |o_k| = totals * peaks.
                norms[m0:m1] = (length[:, 0] * totals[:, 0] * peaks).view(m1 - m0, num_rays)
        return rendered, norms


def _normalized(x: Float[Tensor, "*bs D"]) -> Float[Tensor, "*bs D"]:
    return x / x.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def _linear_relu(
    x: Float[Tensor, "N I"], weight_t: Float[Tensor, "I O"], bias: Float[Tensor, " O"], out: Tensor | None = None
) -> Float[Tensor, "N O"]:
    """``relu(x W^T + b)`` (``weight_t`` = W^T), into ``out`` if given: one matmul with the bias and the ReLU in its
    epilogue (cuBLASLt on CUDA), so the activations are written once."""
    return torch._addmm_activation(bias, x, weight_t, out=out)
