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

from collections.abc import Sequence
from typing import Literal

import torch
import torch.nn.functional as F
from jaxtyping import Float
from nerfstudio.data.scene_box import SceneBox
from nerfstudio.field_components.mlp import MLP
from nerfstudio.field_components.spatial_distortions import SpatialDistortion
from torch import Tensor, nn

from vqff_ns.fields.hash_encoding import KernelHashEncoding, use_kernel_hash_encodings
from vqff_ns.kernels.heads import composite_tail
from vqff_ns.kernels.launch import KernelBackend

Implementation = Literal["auto", "tcnn", "torch"]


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
    ) -> Float[Tensor, "M R D"]:
        """LERF's CLIP render of R rays of K samples at M scales, ``normalize(sum_k w_k normalize(head(f_k, s)))``,
        by three exact rewrites (a test compares it with :meth:`clip` composited per scale):

        - the scale is one input of the first layer, ``W [f; s] + b = (W_f f + b) + w_s s``: ``W_f f + b`` runs once
          per sample and each scale only adds ``w_s s`` before the first activation;
        - the last layer is linear, ``o = W h + c``, so a sample's norm is ``sqrt(h.(G h + 2 W^T c) + |c|^2)`` with
          ``G = W^T W`` (an H x H product instead of the D x H layer), and the weighted sum of unit outputs is
          ``W (sum_k a_k h_k) + c sum_k a_k`` with ``a_k = w_k / |o_k|``: the last layer runs once per ray and scale;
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

        Returns:
            [M, R, D] unit embeddings (zero for rays of zero weight), float32.
        """
        num_rays, num_samples = weights.shape
        scales = scales.to(device=features.device, dtype=torch.float32)
        layers = self._plain_layers(self.clip_head)
        if layers is None:
            return torch.stack(
                [
                    _normalized(
                        (weights[..., None] * self.clip(features, torch.full_like(weights[..., None], s))).sum(1)
                    )
                    for s in scales.tolist()
                ]
            )
        first, hidden, last = layers[0], layers[1:-1], layers[-1]
        width = first.out_features
        flat = features.reshape(num_rays * num_samples, self.feature_dim).to(compute_dtype)
        first_weight = first.weight[:, : self.feature_dim].to(compute_dtype).T  # [F, H]
        # The first layer's bias at each scale: b + s w_s (the scale is the layer's last input).
        first_bias = (first.bias.float()[None] + scales[:, None] * first.weight[:, self.feature_dim].float()).to(
            compute_dtype
        )  # [M, H]
        hidden_weights = [(layer.weight.to(compute_dtype), layer.bias.to(compute_dtype)) for layer in hidden]
        out_weight, out_bias = last.weight.float(), last.bias.float()
        half = compute_dtype in (torch.float16, torch.bfloat16)
        # The last layer per ray and scale: float16 tensor cores for 16-bit heads (a fifth of the composite's time
        # in float32 on an H100), float32 otherwise.
        out_dtype = torch.float16 if half else torch.float32
        out_weight_t = out_weight.T.to(out_dtype)
        gram = (out_weight.T @ out_weight).to(compute_dtype)  # [H, H], symmetric
        gram_bias = (2.0 * out_weight.T @ out_bias).to(compute_dtype)
        bias_sq = out_bias.square().sum()  # a tensor: no host sync
        # On CUDA the composite kernel takes 16-bit activations: float32 heads (no autocast) take the torch route.
        tail_backend = kernel_backend if half or not features.is_cuda else "torch"
        rendered = features.new_empty(scales.shape[0], num_rays, self.clip_dim, dtype=torch.float32)
        group = max(1, max_rows_per_pass // max(flat.shape[0], 1))
        for m0 in range(0, scales.shape[0], group):
            m1 = min(m0 + group, scales.shape[0])
            x = flat.new_empty(m1 - m0, flat.shape[0], width)
            for i in range(m1 - m0):  # the per-sample part of the first layer, with each scale's bias and the ReLU
                _linear_relu(flat, first_weight, first_bias[m0 + i], out=x[i])
            x = x.view(-1, width)
            for weight, bias in hidden_weights[:-1]:
                x = _linear_relu(x, weight.T, bias)
            # The last hidden layer, the norms and the weighted sum: one Triton kernel, or the torch route.
            last_hidden = (hidden_weights[-1][0].T, hidden_weights[-1][1]) if hidden_weights else None
            summed, totals = composite_tail(x, weights, gram, gram_bias, bias_sq, last_hidden, tail_backend)
            # Divided by the ray's total (the final normalization cancels a positive scale): the input is then a
            # convex combination of 16-bit activations, so it cannot overflow float16; zero-weight rays stay zero.
            totals = totals.view(-1, 1).float()
            inverse = 1.0 / totals.clamp_min(1e-30)
            bias = (out_bias[None] * (totals * inverse)).to(out_dtype)
            out = torch.addmm(bias, (summed.float() * inverse).to(out_dtype), out_weight_t).float()
            rendered[m0:m1] = _normalized(out).view(m1 - m0, num_rays, self.clip_dim)
        return rendered

    def dino_composite(self, features: Float[Tensor, "R K F"], weights: Float[Tensor, "R K"]) -> Float[Tensor, "R C"]:
        """The weighted mean of the DINO head over each ray's samples, with the (linear) last layer applied once per
        ray: ``sum_k w_k (W h_k + c) / sum_k w_k = W (sum_k w_k h_k / sum_k w_k) + c`` (zero for rays of zero
        weight, as the reference). float32."""
        if self.dino_head is None:
            raise ValueError("this language field has no DINO head (it was trained without DINO)")
        weights = weights.float()
        total = weights.sum(dim=-1, keepdim=True)
        layers = self._plain_layers(self.dino_head)
        if layers is None:
            values = self.dino(features)
            return (weights[..., None] * values).sum(dim=-2) / total.clamp_min(1e-8)
        x = features.float()
        for layer in layers[:-1]:
            x = torch.relu(layer(x))
        mean = torch.einsum("rk,rkh->rh", weights, x) / total.clamp_min(1e-8)
        return F.linear(mean, layers[-1].weight) + layers[-1].bias * (total / total.clamp_min(1e-8))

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


def _normalized(x: Float[Tensor, "*bs D"]) -> Float[Tensor, "*bs D"]:
    return x / x.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def _linear_relu(
    x: Float[Tensor, "N I"], weight_t: Float[Tensor, "I O"], bias: Float[Tensor, " O"], out: Tensor | None = None
) -> Float[Tensor, "N O"]:
    """``relu(x W^T + b)`` (``weight_t`` = W^T), into ``out`` if given: one matmul with the bias and the ReLU in its
    epilogue (cuBLASLt on CUDA), so the activations are written once."""
    return torch._addmm_activation(bias, x, weight_t, out=out)
