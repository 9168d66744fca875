"""Local quantization: one spherical mean per superpixel and scale (paper Sec. 4.2).

``c_{s_k} = sum_{f_j in s_k} f_j / || sum_{f_j in s_k} f_j ||`` over unit-normalized features, which is the point
that maximizes the summed cosine similarity to the superpixel's features. One ``index_add_`` pass for all
superpixels and all scales of a frame on the CPU (labels at the features' resolution; finer labels: one sparse
matmul per scale), a sorted segment sum on CUDA (:func:`sorted_segment_sums`: no atomics); no Python loop over
superpixels.

Superpixels may be finer than the feature maps (label maps at the image's resolution, features at 1/f): each
superpixel's sum then weighs every feature pixel by how much of the superpixel it carries - the sparse matrix
``A [S, h*w]`` of :func:`superpixel_feature_weights` ('area': image pixels of superpixel s whose feature pixel is j,
i.e. nearest upsampling; 'bilinear': the weights bilinear upsampling gives them). The result equals upsampling the
unit feature maps to the labels' resolution with those weights and taking the spherical mean per superpixel, without
materializing the upsampled maps.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from jaxtyping import Float, Int
from torch import Tensor

_EPS = 1e-12
_MAX_GATHER_ELEMENTS = 1 << 25
"""Most feature values gathered at once by the weighted sum (128 MiB of float32); bounds its extra memory."""

UpsampleWeights = Literal["area", "bilinear"]


def normalize(x: Tensor, dim: int = -1) -> Tensor:
    """Unit-normalizes along ``dim`` (zero vectors stay zero)."""
    return x / x.norm(dim=dim, keepdim=True).clamp_min(_EPS)


def superpixel_counts(labels: Int[Tensor, "H W"], num_segments: int) -> Int[Tensor, " S"]:
    """Pixels per superpixel."""
    return torch.bincount(labels.reshape(-1).long(), minlength=num_segments)


@dataclass
class SuperpixelWeights:
    """The sparse matrix ``A [S, h*w]`` (COO, one entry per (superpixel, feature pixel) pair that meet, sorted) of how
    much each feature pixel contributes to each superpixel of a finer label map."""

    segments: Int[Tensor, " E"]
    """Row (superpixel) of each entry."""
    pixels: Int[Tensor, " E"]
    """Column (feature pixel, row-major in [h, w]) of each entry."""
    weights: Float[Tensor, " E"]
    """Value of each entry: label-map pixels ('area') or summed bilinear weights ('bilinear')."""
    num_segments: int
    feature_size: tuple[int, int]

    def csr(self, device: torch.device | str | None = None) -> Tensor:
        """``A`` as a sparse CSR tensor [S, h*w] (the entries are sorted by superpixel, then pixel: CSR's order)."""
        device = self.segments.device if device is None else device
        rows = torch.zeros(self.num_segments + 1, dtype=torch.long, device=device)
        rows[1:] = torch.cumsum(torch.bincount(self.segments.to(device), minlength=self.num_segments), 0)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta state")
            return torch.sparse_csr_tensor(
                rows,
                self.pixels.to(device),
                self.weights.to(device),
                (self.num_segments, self.feature_size[0] * self.feature_size[1]),
                check_invariants=False,
            )

    def to(self, device: torch.device | str) -> SuperpixelWeights:
        return SuperpixelWeights(
            self.segments.to(device),
            self.pixels.to(device),
            self.weights.to(device),
            self.num_segments,
            self.feature_size,
        )


def nearest_cells(size_out: int, size_in: int) -> np.ndarray:
    """Per output index along one axis, the input cell its centre falls in: ``floor((i + 1/2) size_in / size_out)``
    in exact integer arithmetic (torch's 'nearest-exact' rule, which computes it in float32 and can take the lower
    cell where a centre falls exactly on a cell edge; for an integer ratio also ``i * size_in // size_out``)."""
    out = np.arange(size_out, dtype=np.int64)
    return np.minimum(((2 * out + 1) * size_in) // (2 * size_out), size_in - 1)


def _axis_weights(size_out: int, size_in: int, mode: UpsampleWeights) -> tuple[np.ndarray, np.ndarray]:
    """Per output index along one axis: the input indices [out, 2] and their weights [out, 2].

    'area': the input cell the output cell's centre falls in (weight 1, nearest upsampling by any ratio). 'bilinear':
    PyTorch's ``interpolate(mode='bilinear', align_corners=False)`` along the axis (source clamped at 0).
    """
    out = np.arange(size_out, dtype=np.float64)
    if mode == "area":
        idx = nearest_cells(size_out, size_in)
        return np.stack([idx, idx], 1), np.stack([np.ones(size_out), np.zeros(size_out)], 1)
    if mode != "bilinear":
        raise ValueError(f"unknown upsampling weights {mode!r}; use 'area' or 'bilinear'")
    # torch computes the source coordinate in float32: do the same so the reference test matches to rounding.
    src = np.maximum((out.astype(np.float32) + 0.5) * np.float32(size_in / size_out) - 0.5, 0).astype(np.float32)
    i0 = np.floor(src).astype(np.int64)
    i0 = np.minimum(i0, size_in - 1)
    i1 = np.minimum(i0 + 1, size_in - 1)
    lam = (src - i0).astype(np.float64)
    lam[i1 == i0] = 0.0
    return np.stack([i0, i1], 1), np.stack([1.0 - lam, lam], 1)


def superpixel_feature_weights(
    labels: Int[np.ndarray, "H W"] | Int[Tensor, "H W"],
    num_segments: int,
    feature_size: tuple[int, int],
    mode: UpsampleWeights = "area",
) -> SuperpixelWeights:
    """The matrix ``A [S, h*w]`` for label maps [H, W] over feature maps of ``feature_size`` (h, w) (see the module
    docstring). 'area' entries add up to each superpixel's pixel count; 'bilinear' ones too (bilinear weights of a
    pixel sum to 1). Computed on the CPU (numpy); move it with :meth:`SuperpixelWeights.to`."""
    labels = np.asarray(labels.cpu() if isinstance(labels, Tensor) else labels).astype(np.int64)
    if labels.ndim != 2:
        raise ValueError(f"labels must be [H, W], got {labels.shape}")
    big_h, big_w = labels.shape
    h, w = (int(v) for v in feature_size)
    if h < 1 or w < 1 or h > big_h or w > big_w:
        raise ValueError(f"feature maps {(h, w)} must be non-empty and no larger than the label map {(big_h, big_w)}")
    iy, wy = _axis_weights(big_h, h, mode)
    ix, wx = _axis_weights(big_w, w, mode)
    taps = 1 if mode == "area" else 2
    keys, vals = [], []
    seg = labels.reshape(-1) * (h * w)
    for a in range(taps):
        for b in range(taps):
            pix = (iy[:, a, None] * w + ix[None, :, b]).reshape(-1)
            keys.append(seg + pix)
            vals.append((wy[:, a, None] * wx[None, :, b]).reshape(-1))
    key = np.concatenate(keys)
    val = np.concatenate(vals)
    if taps > 1:
        keep = val > 0
        key, val = key[keep], val[keep]
    unique, inverse = np.unique(key, return_inverse=True)
    total = np.bincount(inverse, weights=val, minlength=unique.size)
    return SuperpixelWeights(
        segments=torch.from_numpy(unique // (h * w)),
        pixels=torch.from_numpy(unique % (h * w)),
        weights=torch.from_numpy(total.astype(np.float32)),
        num_segments=int(num_segments),
        feature_size=(h, w),
    )


def local_quantize(
    features: Float[Tensor, "M h w D"],
    labels: Int[Tensor, "H W"],
    num_segments: int,
    weights: SuperpixelWeights | None = None,
    deterministic: bool = True,
) -> Float[Tensor, "M S D"]:
    """Spherical mean of each superpixel's features, per scale.

    Args:
        features: feature maps of one frame at M scales; normalized here, so raw field outputs are fine.
        labels: superpixel label of each pixel, in [0, num_segments): at the feature maps' (h, w), or finer (H, W)
            with ``weights``.
        num_segments: S.
        weights: for labels finer than the maps, :func:`superpixel_feature_weights` of them (on any device).
        deterministic: on CUDA, sum each superpixel's rows in order (:func:`sorted_segment_sums`, the same bits every
            run) instead of ``index_add_``'s float atomics (bits differ run to run, so k-means ties can flip). Ignored on CPU, which is deterministic
            either way (``index_add_``, or the CSR matmul for finer labels: CPU files do not depend on this flag).
            Nothing global is switched: the caller decides (``QuantizerConfig.deterministic``).

    Returns:
        The frame's local codebook [M, S, D], unit rows (all-zero rows for labels with no pixels).
    """
    if features.ndim == 3:
        features = features[None]
    if features.ndim != 4:
        raise ValueError(f"features must be [M, H, W, D] (or [H, W, D]), got {tuple(features.shape)}")
    m, h, w, d = features.shape
    flat = normalize(features.reshape(m, h * w, d).float())
    device = flat.device
    if weights is None:
        if tuple(labels.shape) != (h, w):
            raise ValueError(
                f"labels {tuple(labels.shape)} do not match the feature maps' (H, W) = {(h, w)}; for finer label maps "
                "pass weights=superpixel_feature_weights(labels, S, (H, W))"
            )
        segments = labels.reshape(-1).to(device).long()
        pixels, values = None, None
    else:
        if tuple(weights.feature_size) != (h, w) or weights.num_segments != num_segments:
            raise ValueError(
                f"weights are for {weights.num_segments} superpixels over {weights.feature_size} maps, not "
                f"{num_segments} over {(h, w)}"
            )
        segments = weights.segments.to(device)
        pixels, values = weights.pixels.to(device), weights.weights.to(device)
    if device.type == "cuda" and deterministic:
        return normalize(sorted_segment_sums(flat, num_segments, segments, pixels, values))
    if pixels is not None and device.type == "cpu":
        # A sparse matmul per scale: ~10x faster than gathering the weighted feature rows, and the same bits (each
        # superpixel's row is summed in the entries' order, as index_add_ does).
        a = weights.csr(device)
        return normalize(torch.stack([a @ flat[i] for i in range(m)]))
    sums = torch.zeros(m, num_segments, d, dtype=flat.dtype, device=device)
    if pixels is None:
        sums.index_add_(1, segments, flat)
        return normalize(sums)
    step = max(1, _MAX_GATHER_ELEMENTS // max(1, pixels.numel() * d))
    for start in range(0, m, step):
        block = flat[start : start + step, pixels] * values[None, :, None]
        sums[start : start + step].index_add_(1, segments, block)
    return normalize(sums)


def sorted_segment_sums(
    flat: Float[Tensor, "M P D"],
    num_segments: int,
    segments: Int[Tensor, " E"],
    pixels: Int[Tensor, " E"] | None = None,
    values: Float[Tensor, " E"] | None = None,
) -> Float[Tensor, "M S D"]:
    """``sums[m, s] = sum_e values_e flat[m, pixels_e]`` over the entries e of superpixel s (``pixels`` None: one entry
    per pixel, ``segments`` its label, weight 1), without atomics: the rows are gathered in superpixel order and each
    superpixel's run is summed in that order (``torch.segment_reduce``), so the bits are the same every run.

    The export's local stage on CUDA: memory-bound (one gather and one read of the maps), where the dense ``A @ F``
    matmul it replaces cost ``2 S P D`` float32 FLOPs per scale (40 ms per 30-scale 240x320 frame at 1024 superpixels
    on an H100). Entries of ``pixels`` must be sorted by segment (:class:`SuperpixelWeights` are). Scales are gathered
    in blocks of at most ``_MAX_GATHER_ELEMENTS`` values. Runs on any device (the CPU path of :func:`local_quantize`
    keeps ``index_add_``; tests compare the two)."""
    m, _, d = flat.shape
    segments = segments.to(flat.device).long()
    if pixels is None:
        rows = torch.argsort(segments, stable=True)
        scale = None
    else:
        rows = pixels.to(flat.device).long()
        scale = values.to(flat)[None, :, None]
    lengths = torch.bincount(segments, minlength=num_segments)
    if lengths.numel() != num_segments:
        raise ValueError(f"segment labels reach {lengths.numel() - 1}, past the {num_segments} superpixels")
    sums = flat.new_empty(m, num_segments, d)
    step = max(1, _MAX_GATHER_ELEMENTS // max(1, rows.numel() * d))
    for start in range(0, m, step):
        block = flat[start : start + step, rows]
        if scale is not None:
            block = block * scale
        sums[start : start + step] = segment_run_sums(block, lengths)
    return sums


def segment_run_sums(block: Float[Tensor, "M E D"], lengths: Int[Tensor, " S"]) -> Float[Tensor, "M S D"]:
    """Per map of ``block``, the sum of each run of its entries (in segment order, ``lengths[s]`` entries for segment
    s; empty runs give zero), each run summed in order (no atomics: the same bits every run)."""
    return torch.segment_reduce(
        block, "sum", lengths=lengths.expand(block.shape[0], -1).contiguous(), axis=1, unsafe=True
    )


def decode_local(codebook: Float[Tensor, "M S D"], labels: Int[Tensor, "H W"]) -> Float[Tensor, "M H W D"]:
    """Feature maps reconstructed from a local codebook: each pixel takes its superpixel's code."""
    return codebook[:, labels.long()]


def decoded_cosine(
    features: Float[Tensor, "M h w D"],
    codes: Float[Tensor, "M S D"],
    labels: Int[Tensor, "H W"],
    weights: SuperpixelWeights | None = None,
) -> Float[Tensor, " M"]:
    """Mean cosine, per scale, of the decoded maps ``codes[:, labels]`` to the original maps, over the label map's
    pixels (each compared with the feature pixel it lies in: the original upsampled to the labels' resolution with
    'area' ``weights``; the plain per-pixel mean when labels and maps share (h, w)). Never decodes the [H, W, D] map:
    ``sum_{(s, j)} A[s, j] (c_s . f_j) / (H W)``."""
    m, h, w, d = features.shape
    flat = normalize(features.reshape(m, h * w, d).float())
    codes = normalize(codes.float().to(flat.device))
    if weights is None:
        if tuple(labels.shape) != (h, w):
            raise ValueError(f"labels {tuple(labels.shape)} differ from the maps' {(h, w)}: pass their weights")
        seg = labels.reshape(-1).to(flat.device).long()
        return (torch.gather(codes, 1, seg[None, :, None].expand(m, -1, d)) * flat).sum(-1).mean(1)
    # sum_{(s, j)} A[s, j] (c_s . f_j) = sum_s c_s . (A f)_s: one sparse matmul per scale, no [E, D] gather.
    a = weights.csr(flat.device)
    total = torch.stack([(codes[i] * (a @ flat[i])).sum() for i in range(m)])
    return total / float(labels.numel())
