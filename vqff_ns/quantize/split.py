"""Splitting high-variance superpixels: where a superpixel's features disagree (it straddles an object edge that the
colour does not show), split it in two along its features, so local quantization does not average two objects.

A superpixel's variance is the mean over feature sets and scales of ``1 - |spherical mean|`` of its (unit) feature
pixels, in [0, 1] (0: every pixel the same). The ``split_fraction`` of a frame's superpixels with the largest
distortion (pixels x variance: what local quantization loses there) whose variance exceeds ``split_variance`` are
split by a 2-means on their pixels' features (all sets and scales at once, seeded with the pixel farthest from the
mean and the one farthest from it). With labels finer than the features a superpixel's units are the feature pixels
it overlaps (nearest rule, weighted by its label pixels there), so the split follows the feature grid.
:func:`split_partition` is the local stage's hook; it returns the partition unchanged when splitting is off.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from typing import Literal

import numpy as np
import torch
from jaxtyping import Float, Int
from numpy import ndarray
from torch import Tensor

from vqff_ns.kernels.launch import KernelBackend, use_triton
from vqff_ns.kernels.segments import gathered_dots, gathered_dots_reference, segment_sums, segment_sums_reference
from vqff_ns.quantize.config import QuantizerConfig
from vqff_ns.quantize.local import (
    SuperpixelWeights,
    nearest_cells,
    normalize,
    segment_run_sums,
    superpixel_feature_weights,
)

SPLIT_ITERATIONS = 3
"""Lloyd iterations of each superpixel's 2-means after its farthest-pair seeding."""


def _units(
    labels: Int[ndarray, "H W"], segments: int, size: tuple[int, int], device: torch.device
) -> tuple[Tensor, Tensor | None, Tensor, Tensor | None]:
    """(segment, feature pixel, weight) of every unit, and for finer labels each label pixel's unit. At the features'
    resolution a unit is a pixel: the feature pixel and the label-pixel map are None (the identity)."""
    h, w = size
    if tuple(labels.shape) == (h, w):
        seg = torch.from_numpy(labels.reshape(-1).astype(np.int64)).to(device)
        return seg, None, torch.ones(h * w, device=device), None
    a = superpixel_feature_weights(labels, segments, size, "area")
    key = a.segments * (h * w) + a.pixels  # sorted (np.unique in superpixel_feature_weights)
    ys, xs = nearest_cells(labels.shape[0], h), nearest_cells(labels.shape[1], w)
    pixel_key = torch.from_numpy(labels.astype(np.int64) * (h * w) + (ys[:, None] * w + xs[None, :])).reshape(-1)
    unit = torch.searchsorted(key, pixel_key)
    return a.segments.to(device), a.pixels.to(device), a.weights.float().to(device), unit


MAX_SPLIT_ELEMENTS = {"cuda": 1 << 28, "cpu": 1 << 26}
"""Most feature values the split holds per block of maps, by device (1 GiB of float32 on CUDA, 256 MiB elsewhere): a
set's scales are taken a block at a time, so each step of the split runs once a block, not once a map (on CUDA the
launches, not the bytes, were its cost), and its extra memory stays bounded."""


def _map_blocks(features: dict[str, Float[Tensor, "M h w D"]], units: Tensor | None) -> Iterator[Tensor]:
    """The frame's (set, scale) maps as normalized unit rows, a block of a set's scales at a time: [B, U, D], U the
    pixels (``units`` None) or the feature pixels ``units`` (a frame's maps are never copied whole)."""
    for feat in features.values():
        m, h, w, d = feat.shape
        rows = h * w if units is None else units.numel()
        limit = MAX_SPLIT_ELEMENTS.get(feat.device.type, MAX_SPLIT_ELEMENTS["cpu"])
        step = max(1, limit // max(1, rows * d))
        for start in range(0, m, step):
            block = feat[start : start + step].reshape(-1, h * w, d)
            yield normalize((block if units is None else block[:, units]).float())


SumMode = Literal["kernel", "sorted", "index_add"]
"""How the split sums rows by segment: kernel (:func:`vqff_ns.kernels.segments.segment_sums`, Triton: each row read
once), sorted (torch: the rows gathered into segment order, ``local.segment_run_sums``) or index_add (torch). The
first two add each segment in a fixed order (the same bits every run); index_add is the CPU's (float atomics on
CUDA)."""


def _sum_mode(backend: KernelBackend, device: torch.device) -> SumMode:
    """The split's :data:`SumMode` for ``backend`` on ``device``: the Triton kernels where they run
    (:func:`~vqff_ns.kernels.launch.use_triton`: auto on CUDA), else sorted sums on CUDA and index_add elsewhere (the
    CPU path, whose bits the exports keep)."""
    if use_triton(backend, device):
        return "kernel"
    return "sorted" if device.type == "cuda" else "index_add"


class _Segments:
    """Units' segment ids and what summing rows by them needs, set up once for all of a split's sums (``mode``, a
    :data:`SumMode`; None: kernel on CUDA when Triton imports, else sorted on CUDA, index_add elsewhere): for kernel and
    sorted the units in segment order and the run lengths (the sort and the lengths' device sync happen once, not once
    a map and sum)."""

    def __init__(self, seg: Int[Tensor, " U"], count: int, mode: SumMode | None = None) -> None:
        self.seg, self.count = seg, int(count)
        self.mode = _sum_mode("auto", seg.device) if mode is None else mode
        if self.mode not in ("kernel", "sorted", "index_add"):
            raise ValueError(f"mode must be kernel, sorted or index_add, got {self.mode!r}")
        if self.mode != "index_add":
            self.order = torch.argsort(seg, stable=True)
            self.lengths = torch.bincount(seg, minlength=self.count)
            if self.lengths.numel() != self.count:
                raise ValueError(f"segment ids reach {self.lengths.numel() - 1}, past the {self.count} segments")
            self.offsets = torch.cat([self.lengths.new_zeros(1), torch.cumsum(self.lengths, 0)])

    def sum(self, rows: Float[Tensor, "B U D"], weight: Float[Tensor, " U"] | None = None) -> Float[Tensor, "B S D"]:
        """Per segment, the sum of its rows (times ``weight``), in each map of the block (empty segments: zero)."""
        if self.mode == "kernel":
            return segment_sums(rows, self.order, self.offsets, weight)
        if self.mode == "index_add":
            return segment_sums_reference(rows, self.seg, self.count, weight)
        if weight is not None:
            rows = rows * weight[None, :, None]
        return segment_run_sums(rows[:, self.order], self.lengths)


def superpixel_variance(
    blocks: Iterable[Tensor], segments: _Segments, weight: Tensor | None
) -> tuple[Float[Tensor, " S"], Float[Tensor, " S"]]:
    """(variance: mean over maps of 1 - |weighted spherical mean|, pixel weight) of every superpixel from the maps'
    unit rows in blocks (:func:`_map_blocks`); ``weight`` per unit, None: each unit a pixel of weight 1."""
    seg = segments.seg
    unit_weight = torch.ones(seg.numel(), dtype=torch.float64, device=seg.device) if weight is None else weight.double()
    total = torch.zeros(segments.count, dtype=torch.float64, device=seg.device).index_add_(0, seg, unit_weight)
    variance = torch.zeros(segments.count, dtype=torch.float64, device=seg.device)
    maps = 0
    for rows in blocks:
        norms = segments.sum(rows, weight).norm(dim=2).double()
        for norm in norms:  # map by map, as the mean is defined
            variance += 1.0 - norm / total.clamp_min(1e-12)
        maps += norms.shape[0]
    return (variance / max(1, maps)).clamp_min(0.0), total


def _segment_argmin(values: Tensor, seg: Tensor, segments: int) -> Tensor:
    """Per segment, the index (into ``values``) of its smallest value (ties: the first)."""
    low = torch.full((segments,), math.inf, dtype=values.dtype, device=values.device)
    low = low.scatter_reduce(0, seg, values, "amin")
    hit = values == low[seg]
    index = torch.arange(values.numel(), device=values.device)
    first = torch.full((segments,), values.numel(), dtype=torch.long, device=values.device)
    return first.scatter_reduce(0, seg[hit], index[hit], "amin")


def split_superpixels(
    labels: Int[ndarray, "H W"],
    segments: int,
    features: dict[str, Float[Tensor, "M h w D"]],
    fraction: float,
    min_variance: float = 0.0,
    backend: KernelBackend = "auto",
) -> tuple[Int[ndarray, "H W"], int]:
    """Splits the highest-distortion superpixels of one frame in two along their features (see the module docstring).

    Args:
        labels: superpixel labels in [0, segments), at the feature maps' (h, w) or finer.
        segments: S.
        features: the frame's feature maps per set, [M, h, w, D] each (raw: normalized here), on one device (the
            split runs there).
        fraction: at most ceil(fraction * S) superpixels are split (0: none).
        min_variance: only superpixels whose variance exceeds this are split.
        backend: the sums and dot products by the Triton kernels of :mod:`vqff_ns.kernels.segments` (auto: on CUDA;
            triton: on CPU tensors too, through Triton's interpreter) or torch (the reference; the CPU path).

    Returns:
        (labels int32 with values in [0, S'), S'): a split superpixel keeps its label for one half and gives the
        other a new one (S + its rank); the rest are unchanged.
    """
    budget = math.ceil(fraction * segments)
    if budget < 1:
        return labels, segments
    first = next(iter(features.values()))
    size = (int(first.shape[1]), int(first.shape[2]))
    labels = np.asarray(labels)
    device = first.device
    seg, pix, weight, pixel_unit = _units(labels, segments, size, device)
    mode = _sum_mode(backend, device)
    by_segment = _Segments(seg, segments, mode)
    variance, total = superpixel_variance(_map_blocks(features, pix), by_segment, None if pix is None else weight)
    units_per_segment = torch.bincount(seg, minlength=segments)
    distortion = total * variance
    eligible = (variance > min_variance) & (units_per_segment >= 2)
    distortion[~eligible] = -1.0
    order = torch.argsort(distortion, descending=True, stable=True)[:budget]
    chosen = order[distortion[order] > 0]
    if chosen.numel() == 0:
        return labels.astype(np.int32, copy=False), segments
    rank = torch.full((segments,), -1, dtype=torch.long, device=device)
    rank[chosen] = torch.arange(chosen.numel(), device=device)
    selected = rank[seg] >= 0
    chosen_units = torch.nonzero(selected)[:, 0]
    useg, uw = rank[seg[selected]], weight[selected]
    upix = chosen_units if pix is None else pix[selected]
    n = chosen.numel()
    by_half = _Segments(useg, n, mode)
    rows = list(_map_blocks(features, upix))  # [B, U, D] blocks: the chosen superpixels' units only

    def centroids(mask: Tensor) -> list[Tensor]:
        return [normalize(by_half.sum(r, uw * mask)) for r in rows]

    def dots(centres: list[Tensor], index: Tensor) -> Tensor:
        """Each unit's dot product with its row ``index`` of ``centres`` (blocks like ``rows``), over all maps."""
        return (gathered_dots if mode == "kernel" else gathered_dots_reference)(rows, centres, index)

    # Seeds: the unit farthest from the superpixel's mean, then the unit farthest from that one.
    a = _segment_argmin(dots(centroids(torch.ones_like(uw)), useg), useg, n)
    b = _segment_argmin(dots(rows, a[useg]), useg, n)
    ca, cb = [r[:, a] for r in rows], [r[:, b] for r in rows]
    side = torch.zeros(useg.numel(), dtype=torch.bool, device=device)
    for _ in range(SPLIT_ITERATIONS):
        diff = [x - y for x, y in zip(cb, ca, strict=True)]  # gathered once per unit: (x - y)[u] = x[u] - y[u]
        side = dots(diff, useg) > 0
        ca, cb = centroids((~side).to(uw.dtype)), centroids(side.to(uw.dtype))
    # A superpixel whose 2-means left one side empty stays whole.
    moved = torch.bincount(useg[side], minlength=n)
    real = (moved > 0) & (moved < torch.bincount(useg, minlength=n))
    new_id = torch.full((n,), -1, dtype=torch.long, device=device)
    new_id[real] = segments + torch.arange(int(real.sum()), device=device)
    unit_label = seg.clone()
    moves = side & real[useg]
    unit_label[chosen_units[moves]] = new_id[useg[moves]]
    out = unit_label.cpu() if pixel_unit is None else unit_label.cpu()[pixel_unit]
    return out.reshape(labels.shape).numpy().astype(np.int32), segments + int(real.sum())


def split_partition(
    labels: Int[ndarray, "H W"],
    segments: int,
    weights: SuperpixelWeights | None,
    features: dict[str, Float[Tensor, "M h w D"]],
    config: QuantizerConfig,
) -> tuple[Int[ndarray, "H W"], int, SuperpixelWeights | None]:
    """The local stage's hook: ``labels, segments, weights`` after :func:`split_superpixels` with ``config``'s
    ``superpixels.split_fraction`` / ``split_variance``;
    unchanged (the same objects) when splitting is off or nothing was split; weights None when the labels changed
    (the local stage recomputes them for finer labels)."""
    sp = config.superpixels
    if config.local_quantizer != "superpixel" or not sp.split_fraction:
        return labels, segments, weights
    new_labels, new_segments = split_superpixels(labels, segments, features, sp.split_fraction, sp.split_variance)
    if new_segments == segments:
        return labels, segments, weights
    return new_labels, new_segments, None
