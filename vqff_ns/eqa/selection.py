"""Relevant-frame selection for embodied question answering (paper Sec. "Efficient OpenEQA" and supplement).

Instead of the OpenEQA baseline's ``max_frames`` uniformly strided frames, a VLM gets the frames relevant to the
question: question -> short CLIP query (:mod:`vqff_ns.eqa.keywords`) -> relevancy mask area of every frame, straight
from the VQ-FF's codebook and tables (:class:`~vqff_ns.query.masks.QueryEngine`; nothing is rendered or decoded) ->
:func:`select_frames`:

1. drop frames whose mask covers less than ``min_area`` of the frame (the paper: 10%) or nothing at all;
2. rank the rest by mask area (ties: higher maximum relevancy, then lower frame index) and split them into the top
   half (the larger masks; it gets the middle frame of an odd count) and the bottom half;
3. from each half take up to ``max_frames / 2`` frames (the top half gets the extra one of an odd ``max_frames``)
   uniformly in time: the half's frames in frame order, strided with :func:`uniform_indices`;
4. when no frame passes, fall back to the baseline: ``max_frames`` frames uniformly strided over the episode.

At most ``max_frames`` frames come out, in frame (time) order; fewer whenever fewer frames are relevant, which is
where the paper's 1.8x frame reduction comes from. Everything is deterministic.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from jaxtyping import Float, Int
from numpy import ndarray

from vqff_ns.eqa.config import PAPER_MAX_FRAMES, PAPER_MIN_AREA, SelectionConfig
from vqff_ns.eqa.keywords import RuleKeywordExtractor
from vqff_ns.errors import InputError
from vqff_ns.query.masks import QueryEngine
from vqff_ns.query.relevancy import resolve_threshold
from vqff_ns.vqff import VQFeatureField

if TYPE_CHECKING:
    from vqff_ns.eqa.keywords import KeywordExtractor
    from vqff_ns.query.masks import QueryResult


def uniform_indices(num_frames: int, count: int) -> list[int]:
    """``count`` indices uniformly strided over ``range(num_frames)``, first and last included, increasing.

    All frames when ``count >= num_frames``. Rounding is half-up of ``linspace(0, num_frames - 1, count)``, so the
    stride is the same everywhere up to one frame; this is also the OpenEQA-style uniform baseline.
    """
    if num_frames < 0 or count < 0:
        raise ValueError(f"num_frames and count must be >= 0, got {num_frames} and {count}")
    if count >= num_frames:
        return list(range(num_frames))
    if count == 0:
        return []
    if count == 1:
        return [0]
    positions = np.floor(np.linspace(0.0, num_frames - 1, count) + 0.5).astype(np.int64)
    return positions.tolist()


@dataclass(frozen=True)
class Selection:
    """Frames chosen for a question by :func:`select_frames`."""

    indices: tuple[int, ...]
    """Selected frame indices, in frame (time) order."""
    groups: tuple[str, ...]
    """Per selected frame: 'top' / 'bottom' (half of the relevant frames by mask area) or 'uniform' (fallback)."""
    relevant: tuple[int, ...]
    """Every frame that passed the area filter, by decreasing mask area (the ranking the halves come from)."""
    num_frames: int
    """Frames of the episode."""
    max_frames: int
    """Most frames to select."""
    min_area: float
    """Area fraction a frame's mask needed to count as relevant."""

    @property
    def fallback(self) -> bool:
        """True when no frame was relevant and the frames are the uniform baseline."""
        return not self.relevant and bool(self.indices)

    @property
    def num_selected(self) -> int:
        return len(self.indices)

    @property
    def baseline_count(self) -> int:
        """Frames the uniform baseline would give: ``min(max_frames, num_frames)``."""
        return min(self.max_frames, self.num_frames)

    @property
    def frame_reduction(self) -> float:
        """Baseline frames / selected frames (the paper's "frame reduction"; 1.0 for the fallback)."""
        return self.baseline_count / max(1, self.num_selected)


def select_frames(
    area_fraction: Float[ndarray, " N"] | Sequence[float],
    scores: Float[ndarray, " N"] | Sequence[float] | None = None,
    max_frames: int = PAPER_MAX_FRAMES,
    min_area: float = PAPER_MIN_AREA,
) -> Selection:
    """The paper's selection on per-frame mask areas (see the module docstring for the steps).

    Args:
        area_fraction: [N] fraction of each frame covered by the question's relevancy mask, in [0, 1].
        scores: [N] maximum relevancy of each frame; breaks ties of equal area (None: ties go by frame index).
        max_frames: most frames to select (>= 1).
        min_area: least mask area fraction of a relevant frame, in [0, 1]; frames with an empty mask never are.
    """
    area = np.asarray(area_fraction, dtype=np.float64)
    if area.ndim != 1:
        raise ValueError(f"area_fraction must be one value per frame [N], got shape {area.shape}")
    n = area.shape[0]
    score = np.zeros(n) if scores is None else np.asarray(scores, dtype=np.float64)
    if score.shape != (n,):
        raise ValueError(f"scores must be [N={n}] like area_fraction, got shape {score.shape}")
    if not (np.isfinite(area).all() and np.isfinite(score).all()):
        raise ValueError("area_fraction and scores must be finite")
    if int(max_frames) != max_frames or max_frames < 1:
        raise ValueError(f"max_frames must be a positive integer, got {max_frames}")
    if not 0.0 <= min_area <= 1.0:
        raise ValueError(f"min_area is a fraction of the frame, in [0, 1]; got {min_area} (the paper uses 0.10)")
    max_frames = int(max_frames)

    passing = np.flatnonzero((area >= min_area) & (area > 0))
    if passing.size == 0:
        chosen = uniform_indices(n, max_frames)
        return Selection(tuple(chosen), ("uniform",) * len(chosen), (), n, max_frames, float(min_area))

    # Rank: larger area first, then higher score, then earlier frame (lexsort's last key is the primary one).
    ranked = passing[np.lexsort((passing, -score[passing], -area[passing]))]
    n_top = (ranked.size + 1) // 2
    halves = {"top": np.sort(ranked[:n_top]), "bottom": np.sort(ranked[n_top:])}
    quotas = {"top": (max_frames + 1) // 2, "bottom": max_frames // 2}
    group_of: dict[int, str] = {}
    for name, frames in halves.items():
        for j in uniform_indices(frames.size, quotas[name]):
            group_of[int(frames[j])] = name
    order = sorted(group_of)
    return Selection(
        indices=tuple(order),
        groups=tuple(group_of[i] for i in order),
        relevant=tuple(int(i) for i in ranked),
        num_frames=n,
        max_frames=max_frames,
        min_area=float(min_area),
    )


# ---------------------------------------------------------------------- question -> frames on a VQ-FF
@dataclass
class FrameSelection:
    """The frames a VQ-FF picks for one question, with the per-frame evidence."""

    question: str
    """The question as asked."""
    keywords: str
    """The CLIP query it became ("" when nothing was left: then the selection is the uniform fallback)."""
    frame_names: list[str]
    """Names of all N frames of the VQ-FF."""
    area_fraction: Float[ndarray, " N"]
    """Fraction of each frame above the relevancy threshold at its chosen scale."""
    mask_area: Int[ndarray, " N"]
    """Pixels (at the VQ-FF's label-map resolution) above the threshold."""
    max_relevancy: Float[ndarray, " N"]
    """Highest relevancy of each frame (the frame's score)."""
    best_scale: Int[ndarray, " N"]
    """Scale index each frame's mask comes from (LERF: the scale with the highest maximum)."""
    selection: Selection
    """The chosen frames."""
    threshold: float
    """Relevancy threshold of the masks."""
    query: QueryResult | None = field(default=None, repr=False)
    """The underlying query (for masks of the chosen frames); None when keywords are empty."""
    timings: dict[str, float] = field(default_factory=dict)
    """Seconds per stage: keywords, embed_text, query, select."""

    @property
    def indices(self) -> tuple[int, ...]:
        return self.selection.indices

    @property
    def selected_names(self) -> list[str]:
        return [self.frame_names[i] for i in self.selection.indices]

    def frames(self) -> list[dict[str, Any]]:
        """One dict per selected frame, in frame order: rank, index, name, group, area, mask area, score, scale."""
        return [
            {
                "rank": r,
                "index": int(i),
                "name": self.frame_names[i],
                "group": g,
                "area_fraction": float(self.area_fraction[i]),
                "mask_area": int(self.mask_area[i]),
                "max_relevancy": float(self.max_relevancy[i]),
                "scale_index": int(self.best_scale[i]),
            }
            for r, (i, g) in enumerate(zip(self.selection.indices, self.selection.groups, strict=True))
        ]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready record: question, query, settings, selected frames, and every frame's area and score."""
        s = self.selection
        return {
            "question": self.question,
            "keywords": self.keywords,
            "mode": "uniform_fallback" if s.fallback else "relevant",
            "num_frames": s.num_frames,
            "num_selected": s.num_selected,
            "num_relevant": len(s.relevant),
            "uniform_baseline": s.baseline_count,
            "frame_reduction": s.frame_reduction,
            "max_frames": s.max_frames,
            "min_area": s.min_area,
            "threshold": self.threshold,
            "selected": self.frames(),
            "all_frames": [
                {
                    "index": i,
                    "name": name,
                    "area_fraction": float(self.area_fraction[i]),
                    "max_relevancy": float(self.max_relevancy[i]),
                }
                for i, name in enumerate(self.frame_names)
            ],
            "timings_s": dict(self.timings),
        }


def select_relevant_frames(
    vqff: VQFeatureField | str | os.PathLike,
    question: str,
    keywords: str | None = None,
    *,
    config: SelectionConfig = SelectionConfig(),
    extractor: KeywordExtractor | None = None,
    engine: QueryEngine | None = None,
) -> FrameSelection:
    """Question -> CLIP query -> mask areas of every frame from the VQ-FF -> :func:`select_frames`. No rendering.

    Args:
        vqff: the episode's VQ-FF, or the path of its .vqff file.
        question: the question (kept in the record; used for keywords when ``keywords`` is None).
        keywords: the CLIP query to use as is (one text, e.g. "microwave door"); None: ``extractor`` makes it.
        config: max frames, least mask area, threshold, feature set and device (:class:`SelectionConfig`).
        extractor: question -> query; None: :class:`~vqff_ns.eqa.keywords.RuleKeywordExtractor`.
        engine: a :class:`QueryEngine` already built on ``vqff`` (reuse it for many questions on one episode).

    The query text is embedded with the feature set's own encoder and scored against LERF's canonical negatives.
    """
    if not isinstance(question, str):
        raise ValueError(f"the question must be a string, got {type(question).__name__}")
    if not question.strip() and keywords is None:
        raise InputError("the question is empty: ask about something in the scene, or give the CLIP query as keywords")
    if not isinstance(vqff, VQFeatureField):
        vqff = VQFeatureField.load(vqff)
    max_frames, min_area = config.max_frames, config.min_area
    threshold, _ = resolve_threshold(config.threshold, vqff.metadata)
    t0 = time.perf_counter()
    if keywords is None:
        if extractor is None:
            extractor = RuleKeywordExtractor()
        keywords = extractor.extract(question)
    keywords = " ".join(str(keywords).split())
    t1 = time.perf_counter()
    n = vqff.num_frames
    timings = {"keywords": t1 - t0}
    if not keywords:  # nothing to look for: the baseline
        selection = select_frames(np.zeros(n), max_frames=max_frames, min_area=min_area)
        zeros = np.zeros(n)
        return FrameSelection(
            question=question,
            keywords="",
            frame_names=list(vqff.frame_names),
            area_fraction=zeros,
            mask_area=zeros.astype(np.int64),
            max_relevancy=zeros,
            best_scale=zeros.astype(np.int64),
            selection=selection,
            threshold=float(threshold),
            query=None,
            timings=timings,
        )

    if engine is None:
        engine = QueryEngine(vqff, feature_set=config.feature_set, device=config.device)
    elif engine.vqff is not vqff:
        raise ValueError("the QueryEngine given was built on a different VQ-FF than the one to select from")
    positive = engine.embed([keywords])[0]  # the whole phrase is one CLIP text
    t2 = time.perf_counter()
    result = engine.query(positive, None, threshold=threshold)  # None: canonical negatives, the file's encoder
    t3 = time.perf_counter()
    selection = select_frames(result.area_fraction, result.max_relevancy, max_frames=max_frames, min_area=min_area)
    t4 = time.perf_counter()
    timings.update({"embed_text": t2 - t1, "query": t3 - t2, "select": t4 - t3})
    return FrameSelection(
        question=question,
        keywords=keywords,
        frame_names=list(vqff.frame_names),
        area_fraction=np.asarray(result.area_fraction, dtype=np.float64),
        mask_area=np.asarray(result.mask_area, dtype=np.int64),
        max_relevancy=np.asarray(result.max_relevancy, dtype=np.float64),
        best_scale=np.asarray(result.best_scale, dtype=np.int64),
        selection=selection,
        threshold=float(threshold),
        query=result,
        timings=timings,
    )
