"""Local quantization: one spherical mean per superpixel and scale (paper Sec. 4.2).

``c_{s_k} = sum_{f_j in s_k} f_j / || sum_{f_j in s_k} f_j ||`` over unit-normalized features, which is the point
that maximizes the summed cosine similarity to the superpixel's features. One ``index_add_`` pass for all
superpixels and all scales of a frame; no Python loop over superpixels.
"""

from __future__ import annotations

import contextlib

import torch
from jaxtyping import Float, Int
from torch import Tensor

_EPS = 1e-12


def normalize(x: Tensor, dim: int = -1) -> Tensor:
    """Unit-normalizes along ``dim`` (zero vectors stay zero)."""
    return x / x.norm(dim=dim, keepdim=True).clamp_min(_EPS)


def superpixel_counts(labels: Int[Tensor, "H W"], num_segments: int) -> Int[Tensor, " S"]:
    """Pixels per superpixel."""
    return torch.bincount(labels.reshape(-1).long(), minlength=num_segments)


def local_quantize(
    features: Float[Tensor, "M H W D"], labels: Int[Tensor, "H W"], num_segments: int
) -> Float[Tensor, "M S D"]:
    """Spherical mean of each superpixel's features, per scale.

    Args:
        features: feature maps of one frame at M scales; normalized here, so raw field outputs are fine.
        labels: superpixel label of each pixel, in [0, num_segments).
        num_segments: S.

    Returns:
        The frame's local codebook [M, S, D], unit rows (all-zero rows for labels with no pixels).
    """
    if features.ndim == 3:
        features = features[None]
    if features.ndim != 4:
        raise ValueError(f"features must be [M, H, W, D] (or [H, W, D]), got {tuple(features.shape)}")
    m, h, w, d = features.shape
    if tuple(labels.shape) != (h, w):
        raise ValueError(f"labels {tuple(labels.shape)} do not match the feature maps' (H, W) = {(h, w)}")
    flat = normalize(features.reshape(m, h * w, d).float())
    sums = torch.zeros(m, num_segments, d, dtype=flat.dtype, device=flat.device)
    with _deterministic(flat.device):
        sums.index_add_(1, labels.reshape(-1).to(flat.device).long(), flat)
    return normalize(sums)


@contextlib.contextmanager
def _deterministic(device: torch.device):
    """index_add_ on CUDA sums with float atomics (bits differ run to run, k-means ties flip); PyTorch's
    deterministic mode switches it to a deterministic kernel. Scoped to this call; CPU is deterministic already."""
    if device.type != "cuda" or torch.are_deterministic_algorithms_enabled():
        yield
        return
    warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(False, warn_only=warn_only)


def decode_local(codebook: Float[Tensor, "M S D"], labels: Int[Tensor, "H W"]) -> Float[Tensor, "M H W D"]:
    """Feature maps reconstructed from a local codebook: each pixel takes its superpixel's code."""
    return codebook[:, labels.long()]
