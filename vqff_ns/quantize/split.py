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

import numpy as np
import torch
from jaxtyping import Float, Int
from numpy import ndarray
from torch import Tensor

from vqff_ns.quantize.config import QuantizerConfig
from vqff_ns.quantize.local import (
    SuperpixelWeights,
    nearest_cells,
    normalize,
    sorted_segment_sums,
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


def _maps(features: dict[str, Float[Tensor, "M h w D"]]) -> Iterator[Tensor]:
    """Every (set, scale) map as unit rows [h*w, D], one at a time (a frame's maps are not copied whole)."""
    for feat in features.values():
        m, h, w, d = feat.shape
        for i in range(m):
            yield normalize(feat[i].reshape(h * w, d).float())


def _segment_sum(
    rows: Float[Tensor, "U D"], seg: Int[Tensor, " U"], segments: int, sorted_sums: bool | None = None
) -> Float[Tensor, "S D"]:
    """Per segment, the sum of its rows: ``index_add_`` on the CPU; on CUDA (``sorted_sums`` None: by device) the
    local stage's sorted segment sums (no float atomics: the same bits every run). A dense one-hot matmul here cost
    the lossless export 0.25 s per 240x320 frame on an H200 (a 2048 x 76,800 one-hot per map and scale)."""
    if sorted_sums is None:
        sorted_sums = rows.device.type == "cuda"
    if sorted_sums:
        return sorted_segment_sums(rows[None], segments, seg)[0]
    return torch.zeros(segments, rows.shape[1], dtype=rows.dtype, device=rows.device).index_add_(0, seg, rows)


def superpixel_variance(
    maps: Iterable[Tensor], seg: Tensor, pix: Tensor | None, weight: Tensor, segments: int
) -> tuple[Float[Tensor, " S"], Float[Tensor, " S"]]:
    """(variance: mean over maps of 1 - |weighted spherical mean|, pixel weight) of every superpixel; ``pix`` None:
    unit j is feature pixel j, weight 1."""
    device = seg.device
    total = torch.zeros(segments, dtype=torch.float64, device=device).index_add_(0, seg, weight.double())
    variance = torch.zeros(segments, dtype=torch.float64, device=device)
    count = 0
    for flat in maps:
        rows = flat if pix is None else flat[pix] * weight[:, None]
        sums = _segment_sum(rows, seg, segments)
        variance += 1.0 - sums.norm(dim=1).double() / total.clamp_min(1e-12)
        count += 1
    return (variance / max(1, count)).clamp_min(0.0), total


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
) -> tuple[Int[ndarray, "H W"], int]:
    """Splits the highest-distortion superpixels of one frame in two along their features (see the module docstring).

    Args:
        labels: superpixel labels in [0, segments), at the feature maps' (h, w) or finer.
        segments: S.
        features: the frame's feature maps per set, [M, h, w, D] each (raw: normalized here), on one device (the
            split runs there).
        fraction: at most ceil(fraction * S) superpixels are split (0: none).
        min_variance: only superpixels whose variance exceeds this are split.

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
    variance, total = superpixel_variance(_maps(features), seg, pix, weight, segments)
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
    rows = [flat[upix] for flat in _maps(features)]  # [U, D] per map: the chosen superpixels' units only

    def centroids(mask: Tensor) -> list[Tensor]:
        w = (uw * mask)[:, None]
        return [normalize(_segment_sum(r * w, useg, n)) for r in rows]

    # Seeds: the unit farthest from the superpixel's mean, then the unit farthest from that one.
    mean = centroids(torch.ones_like(uw))
    a = _segment_argmin(sum((r * c[useg]).sum(1) for r, c in zip(rows, mean, strict=True)), useg, n)
    b = _segment_argmin(sum((r * r[a][useg]).sum(1) for r in rows), useg, n)
    ca, cb = [r[a] for r in rows], [r[b] for r in rows]
    side = torch.zeros(useg.numel(), dtype=torch.bool, device=device)
    for _ in range(SPLIT_ITERATIONS):
        diff = [x - y for x, y in zip(cb, ca, strict=True)]  # gathered once per unit: (x - y)[u] = x[u] - y[u]
        side = sum((r * g[useg]).sum(1) for r, g in zip(rows, diff, strict=True)) > 0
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
