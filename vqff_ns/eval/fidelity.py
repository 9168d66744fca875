"""Feature-map fidelity (paper Sec. 5, Table 2): decoded VQ-FF maps vs the original (freshly rendered) maps.

Views are sampled at stride ``s = floor(N / n)`` with ``n = 20`` (the paper's protocol); for every sampled view,
feature set and scale the mean per-pixel cosine of decoded vs original is recorded, next to the paper's reference
(each map replaced by its own spherical mean). Maps are scored one view at a time and dropped.
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from dataclasses import dataclass, field

from jaxtyping import Float
from torch import Tensor

from vqff_ns.eval.config import PAPER_VIEWS_PER_SEQUENCE
from vqff_ns.eval.metrics import mean_cosine, spherical_mean_reference


def sample_views(num_frames: int, num_views: int = PAPER_VIEWS_PER_SEQUENCE) -> list[int]:
    """Frame indices at stride ``max(1, floor(N / n))``: 0, s, 2s, ... (at most n of them)."""
    if num_frames < 1:
        raise ValueError("no frames to sample views from")
    if num_views < 1:
        raise ValueError(f"num_views must be >= 1, got {num_views}")
    stride = max(1, num_frames // num_views)
    return [i * stride for i in range(num_views) if i * stride < num_frames]


@dataclass
class FidelityAccumulator:
    """Per-scale mean cosine of decoded vs original maps of one feature set, and of the spherical-mean reference.

    Args:
        num_scales: M of the feature set.
    """

    num_scales: int
    ours: list[list[float]] = field(default_factory=list)
    """ours[m]: one mean cosine per view at scale m."""
    reference: list[list[float]] = field(default_factory=list)
    """reference[m]: the spherical-mean reference per view at scale m."""

    def __post_init__(self) -> None:
        self.ours = [[] for _ in range(self.num_scales)]
        self.reference = [[] for _ in range(self.num_scales)]

    def add_map(self, scale: int, original: Float[Tensor, "H W D"], decoded: Float[Tensor, "H W D"]) -> None:
        """Scores one view's map at one scale."""
        self.ours[scale].append(mean_cosine(decoded, original))
        self.reference[scale].append(spherical_mean_reference(original))

    def add_view(self, original: Float[Tensor, "M H W D"], decoded: Sequence[Float[Tensor, "H W D"]]) -> None:
        """Scores one view at every scale."""
        if original.shape[0] != self.num_scales or len(decoded) != self.num_scales:
            raise ValueError(
                f"expected {self.num_scales} scales, got {original.shape[0]} original and {len(decoded)} decoded maps"
            )
        for m in range(self.num_scales):
            self.add_map(m, original[m], decoded[m])

    @property
    def num_views(self) -> int:
        return len(self.ours[0]) if self.ours else 0

    def report(self) -> dict[str, object]:
        """Per-scale means over views, and their mean over scales (the number the paper's Table 2 gives)."""
        if self.num_views == 0:
            raise ValueError("no views were scored")
        ours = [statistics.fmean(v) for v in self.ours]
        ref = [statistics.fmean(v) for v in self.reference]
        return {
            "num_views": self.num_views,
            "vqff_per_scale": ours,
            "reference_per_scale": ref,
            "vqff": statistics.fmean(ours),
            "reference": statistics.fmean(ref),
        }
