"""Metrics shared by the demo, the benchmarks and `ns-vqff eval`: fidelity, IoU, dense (uncompressed) queries."""

from __future__ import annotations

import numpy as np
import torch
from jaxtyping import Bool, Float
from numpy import ndarray

from vqff_ns.quantize.local import normalize
from vqff_ns.query.relevancy import relevancy


def mask_iou(pred: Bool[ndarray, "H W"], gt: Bool[ndarray, "H W"]) -> float:
    """Intersection over union of two binary masks; 1.0 when both are empty."""
    if pred.shape != gt.shape:
        raise ValueError(f"mask shapes differ: {pred.shape} vs {gt.shape}")
    union = np.logical_or(pred, gt).sum()
    if union == 0:
        return 1.0
    return float(np.logical_and(pred, gt).sum() / union)


def cosine_similarity_maps(a: Float[ndarray, "... D"], b: Float[ndarray, "... D"]) -> Float[ndarray, ...]:
    """Per-pixel cosine similarity of two feature maps."""
    ta = normalize(torch.as_tensor(np.asarray(a, dtype=np.float32)))
    tb = normalize(torch.as_tensor(np.asarray(b, dtype=np.float32)))
    return (ta * tb).sum(-1).numpy()


def dense_query(
    features: Float[ndarray, "M H W D"],
    positive: Float[ndarray, " D"],
    negatives: Float[ndarray, "Q D"],
) -> tuple[int, float, Float[ndarray, "H W"]]:
    """LERF-style query of uncompressed maps: per-scale relevancy, the scale with the highest max, its map.

    Returns (chosen scale index, max relevancy, relevancy map [H, W] at that scale).
    """
    m, h, w, d = features.shape
    flat = torch.as_tensor(np.asarray(features, dtype=np.float32)).reshape(m * h * w, d)
    rel = relevancy(
        flat, torch.as_tensor(positive, dtype=torch.float32), torch.as_tensor(negatives, dtype=torch.float32)
    )
    rel = rel.reshape(m, h, w)
    per_scale = rel.reshape(m, -1).amax(dim=1)
    best = int(per_scale.argmax())
    return best, float(per_scale[best]), rel[best].numpy()
