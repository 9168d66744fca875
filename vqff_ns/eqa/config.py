"""Settings of relevant-frame selection and of what it writes: the library's own, which the CLI takes as they are.

Cheap to import (standard library and tyro's annotations), so that ``ns-vqff`` can nest these configs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

import tyro

PAPER_MAX_FRAMES = 50
"""Frames the OpenEQA GPT-4V baseline gets, and the most the selection gives."""
PAPER_MIN_AREA = 0.10
"""Fraction of a frame the relevancy mask must cover for the frame to count as relevant (paper: 10%)."""

FrameMode = Literal["copy", "symlink", "none"]
"""How the selected images reach the output folder: copied, symlinked (absolute links), or not at all."""


@dataclass(frozen=True)
class SelectionConfig:
    """How :func:`~vqff_ns.eqa.selection.select_relevant_frames` picks a question's frames (paper: Efficient OpenEQA)."""

    max_frames: int = PAPER_MAX_FRAMES
    """Most frames to select (the OpenEQA baseline feeds 50 uniformly strided frames)."""
    min_area: float = PAPER_MIN_AREA
    """Least fraction of a frame the relevancy mask must cover for the frame to be relevant (paper: 10%)."""
    threshold: float | None = None
    """Relevancy above which a pixel is in the mask; default: the one recorded in the file (0.85 for random-weight
    CLIP), else 0.5 (pretrained CLIP)."""
    feature_set: str | None = None
    """Feature set to query (default: the first; it must record its CLIP text encoder)."""
    device: str = "cpu"
    """Device for scoring the codebook."""


@dataclass(frozen=True)
class OutputConfig:
    """What :func:`~vqff_ns.eqa.outputs.write_selection` writes beside ``selection.json``."""

    frames: FrameMode = "copy"
    """Copy the selected images into <output-dir>/frames, symlink them, or write none."""
    contact_sheet: Annotated[bool, tyro.conf.arg(aliases=("--contact-sheets",))] = True
    """Also write contact_sheet.png (thumbnails of the selected frames with their masks tinted)."""
