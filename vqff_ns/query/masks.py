"""Instant queries on a VQ-FF: codebook scores -> per-frame scores, chosen scales, mask areas, and masks.

The codebook is scored once (``relevancy`` on K rows); the scores are gathered through the per-(frame, scale)
tables, so every frame's maximum relevancy, its chosen scale (LERF: the scale with the highest maximum) and its
mask area (pixel counts of superpixels above the threshold) come without touching a pixel. Pixels are touched only
by :meth:`QueryResult.mask` and :meth:`QueryResult.relevancy_map`. Masks, areas and maps are at the label maps'
resolution (``vqff.image_size``): the image's for files quantized with superpixels at the image's resolution (the
default), the feature maps' for the paper preset's.

Under torchrun (``vqff_ns.distributed``) each rank holds and scores a contiguous block of the codebook's rows and the
scores are all-gathered, so every rank ends with the same result (rank 0 writes the outputs).
"""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from jaxtyping import Bool, Float, Int
from numpy import ndarray
from torch import Tensor

from vqff_ns.devices import as_tensor, check_device
from vqff_ns.distributed import current
from vqff_ns.errors import InputError
from vqff_ns.query.relevancy import CANONICAL_NEGATIVES, check_query_vectors, relevancy

if TYPE_CHECKING:
    from vqff_ns.distributed import DistributedContext
    from vqff_ns.vqff import FeatureSet, VQFeatureField


# ---------------------------------------------------------------------- text embeddings
@functools.lru_cache(maxsize=4)
def _cached_encoder(spec_json: str, device: str):
    from vqff_ns.encoders import build_encoder_from_spec

    return build_encoder_from_spec(json.loads(spec_json), device=device)


def embed_text(feature_set: FeatureSet, texts: Sequence[str], device: str = "cpu") -> Float[ndarray, "P D"]:
    """Embeds text with the encoder recorded in the feature set (the one whose space the features live in)."""
    texts = list(texts)
    if not texts or any(not t.strip() for t in texts):
        raise ValueError("the prompt is empty: give a non-empty text, e.g. --prompt 'red apple'")
    if feature_set.encoder is None:
        raise ValueError(
            f"feature set {feature_set.name!r} came from no known encoder, so text cannot be embedded into its "
            "space: pass the query as an embedding instead (--embedding FILE.npy, plus --negatives FILE.npy)"
        )
    from vqff_ns.encoders.openclip import PromptTooLongError

    encoder = _cached_encoder(json.dumps(feature_set.encoder, sort_keys=True), str(device))
    try:
        with torch.no_grad():  # the encoder refuses prompts longer than its context (OpenCLIPEncoder does)
            emb = encoder.encode_text(texts).float().cpu().numpy()
    except PromptTooLongError as e:  # worded for `query --prompt`
        raise InputError(
            f"the prompt {_shorten(e.text)!r} is {e.length} tokens but the text encoder reads at most {e.context}; "
            "the rest would be cut off silently - shorten the prompt (--prompt)"
        ) from None
    if emb.shape[1] != feature_set.dim:
        raise ValueError(
            f"the recorded encoder gives {emb.shape[1]}-d embeddings but feature set {feature_set.name!r} is "
            f"{feature_set.dim}-d; the file's encoder spec does not match its features"
        )
    return emb


def _shorten(text: str, length: int = 40) -> str:
    return text if len(text) <= length else text[: length - 3] + "..."


def canonical_negative_embeddings(feature_set: FeatureSet, device: str = "cpu") -> Float[ndarray, "Q D"]:
    """LERF's canonical negatives (object, things, stuff, texture) in the feature set's embedding space."""
    return embed_text(feature_set, CANONICAL_NEGATIVES, device=device)


def superpixel_relevancy(
    feature_set: FeatureSet,
    positive: Float[ndarray, " D"],
    negatives: Float[ndarray, "Q D"],
    frames: Sequence[int] | None = None,
) -> Float[ndarray, "n M S"]:
    """Relevancy of every superpixel of the given frames at every scale (numpy, float32)."""
    check_query_vectors(positive, "the query embedding")
    check_query_vectors(negatives, "the negative embeddings")
    scores = relevancy(
        torch.from_numpy(feature_set.codebook.astype(np.float32)), _as_tensor(positive), _as_tensor(negatives)
    )
    codes = feature_set.global_codes(slice(None) if frames is None else list(frames))
    return scores.numpy()[codes]


def dense_relevancy(
    vqff: VQFeatureField,
    positives: Float[ndarray, "*P D"],
    negatives: Float[ndarray, "Q D"] | None = None,
    frames: Sequence[int] | None = None,
    feature_set: str | None = None,
) -> Float[ndarray, "*P N M H W"]:
    """LERF relevancy of every pixel of every frame at every scale of a VQ-FF, float32 [N, M, H, W].

    Scored on the codebook once and gathered through the tables. A [P, D] ``positives`` gives [P, N, M, H, W].
    ``negatives`` default to the canonical phrases embedded with the file's encoder. This materializes pixel maps;
    for per-frame scores and mask areas without touching pixels use :class:`QueryEngine`.
    """
    fs = vqff.feature_set(feature_set)
    positives = np.asarray(positives, dtype=np.float32)
    if negatives is None:
        negatives = canonical_negative_embeddings(fs)
    frame_ids = list(range(vqff.num_frames)) if frames is None else [vqff.frame_index(f) for f in frames]
    n, (h, w) = len(frame_ids), vqff.image_size
    pixels = vqff.labels[frame_ids].astype(np.int64).reshape(n, 1, h * w)
    out = []
    for positive in positives[None] if positives.ndim == 1 else positives:
        tables = superpixel_relevancy(fs, positive, negatives, frames=frame_ids)  # [n, M, S]
        out.append(np.take_along_axis(tables, pixels, axis=2).reshape(n, fs.num_scales, h, w))
    return out[0] if positives.ndim == 1 else np.stack(out)


def _as_tensor(x: ndarray | Tensor) -> Tensor:
    return x if isinstance(x, Tensor) else torch.from_numpy(np.asarray(x, dtype=np.float32))


# ---------------------------------------------------------------------- queries
@dataclass
class QueryResult:
    """What a query gives for every frame; masks are materialized only on request."""

    frame_names: list[str]
    scales: list[float]
    threshold: float
    max_relevancy_per_scale: Float[ndarray, "N M"]
    """Highest superpixel relevancy of each frame at each scale."""
    best_scale: Int[ndarray, " N"]
    """Index of the scale with the highest maximum, per frame (LERF's choice)."""
    max_relevancy: Float[ndarray, " N"]
    """Highest relevancy of each frame (at its chosen scale)."""
    mask_area: Int[ndarray, " N"]
    """Pixels above the threshold at the chosen scale (from superpixel counts, no pixels touched)."""
    chosen_superpixel_relevancy: Float[ndarray, "N S"]
    """Relevancy of each superpixel at the frame's chosen scale."""
    labels: Int[ndarray, "N H W"] = field(repr=False)
    """The VQ-FF's superpixel label maps (a view, not a copy)."""
    timings: dict[str, float] = field(default_factory=dict)
    """Seconds spent in each stage."""

    @property
    def num_frames(self) -> int:
        return len(self.frame_names)

    @property
    def area_fraction(self) -> Float[ndarray, " N"]:
        h, w = self.labels.shape[1:]
        return self.mask_area / float(h * w)

    def relevancy_map(self, frame: int) -> Float[ndarray, "H W"]:
        """Relevancy of every pixel of a frame at its chosen scale."""
        return self.chosen_superpixel_relevancy[frame][self.labels[frame].astype(np.int64)]

    def mask(self, frame: int, threshold: float | None = None) -> Bool[ndarray, "H W"]:
        """Binary mask (relevancy > threshold) of a frame at its chosen scale."""
        thr = self.threshold if threshold is None else threshold
        return (self.chosen_superpixel_relevancy[frame] > thr)[self.labels[frame].astype(np.int64)]

    def summary(self) -> dict[str, Any]:
        h, w = self.labels.shape[1:]
        return {
            "threshold": self.threshold,
            "image_size": [int(h), int(w)],
            "timings_s": self.timings,
            "frames": [
                {
                    "name": name,
                    "scale_index": int(self.best_scale[i]),
                    "scale": float(self.scales[int(self.best_scale[i])]),
                    "max_relevancy": float(self.max_relevancy[i]),
                    "mask_area": int(self.mask_area[i]),
                    "mask_fraction": float(self.mask_area[i]) / float(h * w),
                }
                for i, name in enumerate(self.frame_names)
            ],
        }


class QueryEngine:
    """Holds a feature set's codebook and tables on a device, for many instant queries.

    Args:
        vqff: the field.
        feature_set: name of the set to query (default set for None).
        device: where scoring and gathers run ('cpu' or 'cuda'; 'cuda' is ``cuda:LOCAL_RANK`` under torchrun).
        scales: optional subset of scale indices to search over (default: all).
        distributed: the torchrun job whose ranks share the scoring (default: the current one, if any).
    """

    def __init__(
        self,
        vqff: VQFeatureField,
        feature_set: str | None = None,
        device: str | torch.device = "cpu",
        scales: Sequence[int] | None = None,
        distributed: DistributedContext | None = None,
    ) -> None:
        self.vqff = vqff
        self.feature_set = vqff.feature_set(feature_set)
        self.distributed = distributed or current()
        self.device = self.distributed.device(check_device(device))
        m = self.feature_set.num_scales
        if scales is not None and any(not -m <= int(s) < m for s in scales):
            raise ValueError(f"scale indices {list(scales)} out of range for {m} scales")
        self.scale_ids = list(range(m)) if scales is None else [int(s) % m for s in scales]
        if not self.scale_ids:
            raise ValueError("scales must name at least one scale")
        # Rows [lo, hi) of the codebook this rank holds and scores: all of them in a single process.
        self.code_rows = self.distributed.row_range(self.feature_set.codebook_size)
        lo, hi = self.code_rows
        self.codebook = as_tensor(self.feature_set.codebook[lo:hi], self.device, torch.float32)
        codes = self.feature_set.global_codes()[:, self.scale_ids]
        self.codes = as_tensor(codes, self.device)  # [N, M', S] rows of the codebook
        self.counts = as_tensor(vqff.superpixel_counts, self.device, torch.long)  # [N, S]
        self.valid = self.counts > 0

    def embed(self, texts: Sequence[str]) -> Float[ndarray, "P D"]:
        return embed_text(self.feature_set, texts, device=str(self.device))

    def query(
        self,
        positive: Float[ndarray, " D"] | Tensor,
        negatives: Float[ndarray, "Q D"] | Tensor | None = None,
        threshold: float = 0.5,
    ) -> QueryResult:
        """Scores, chosen scales and mask areas for every frame (see :class:`QueryResult`)."""
        sync = torch.cuda.synchronize if self.device.type == "cuda" else (lambda: None)
        t0 = time.perf_counter()
        if negatives is None:
            negatives = canonical_negative_embeddings(self.feature_set, device=str(self.device))
        positive, negatives = _as_tensor(positive), _as_tensor(negatives)
        check_query_vectors(positive, "the query embedding")
        check_query_vectors(negatives, "the negative embeddings")
        if self.distributed.is_distributed:  # one query for all ranks, whatever each embedded
            positive, negatives = self.distributed.broadcast_object((positive.cpu(), negatives.cpu()))
        t1 = time.perf_counter()
        codebook_scores = relevancy(self.codebook, positive.to(self.device), negatives.to(self.device))
        codebook_scores = self.distributed.all_gather_rows(codebook_scores)  # [K]: every rank's block, in order
        sync()
        t2 = time.perf_counter()
        scores = codebook_scores[self.codes]  # [N, M', S]
        per_scale = scores.masked_fill(~self.valid[:, None], -1.0).amax(dim=2)  # [N, M']
        best_local = per_scale.argmax(dim=1)
        chosen = torch.gather(scores, 1, best_local[:, None, None].expand(-1, 1, scores.shape[2]))[:, 0]
        area = ((chosen > threshold) & self.valid).long().mul(self.counts).sum(dim=1)
        max_rel = per_scale.gather(1, best_local[:, None])[:, 0]
        sync()
        t3 = time.perf_counter()
        best_scale = torch.as_tensor(self.scale_ids, device=self.device)[best_local]
        full = torch.full((per_scale.shape[0], self.feature_set.num_scales), float("nan"), device=self.device)
        full[:, self.scale_ids] = per_scale
        return QueryResult(
            frame_names=self.vqff.frame_names,
            scales=self.feature_set.scales,
            threshold=float(threshold),
            max_relevancy_per_scale=full.cpu().numpy(),
            best_scale=best_scale.cpu().numpy(),
            max_relevancy=max_rel.cpu().numpy(),
            mask_area=area.cpu().numpy(),
            chosen_superpixel_relevancy=chosen.cpu().numpy(),
            labels=self.vqff.labels,
            timings={"negatives": t1 - t0, "score_codebook": t2 - t1, "gather_tables": t3 - t2},
        )


def query(
    vqff: VQFeatureField,
    positive: Float[ndarray, " D"] | Tensor,
    negatives: Float[ndarray, "Q D"] | Tensor | None = None,
    threshold: float = 0.5,
    feature_set: str | None = None,
    device: str | torch.device = "cpu",
) -> QueryResult:
    """One instant query over every frame (builds a :class:`QueryEngine`; keep one for repeated queries)."""
    return QueryEngine(vqff, feature_set=feature_set, device=device).query(positive, negatives, threshold)


def masks_for_frames(result: QueryResult, frames: Sequence[int] | None = None) -> Bool[ndarray, "n H W"]:
    """Stacked masks for some frames (all by default)."""
    ids = range(result.num_frames) if frames is None else frames
    return np.stack([result.mask(i) for i in ids])
