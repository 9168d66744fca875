"""Relevant-frame selection for embodied question answering (paper: "Efficient OpenEQA").

A question becomes a short CLIP query (:mod:`~vqff_ns.eqa.keywords`), the VQ-FF gives every frame's relevancy
mask area without rendering, and the paper's rule keeps at most ``max_frames`` relevant frames
(:mod:`~vqff_ns.eqa.selection`); :mod:`~vqff_ns.eqa.outputs` writes them for a VLM and :mod:`~vqff_ns.eqa.openeqa`
runs a whole OpenEQA question file.

Example::

    from vqff_ns.eqa import select_relevant_frames, write_selection
    result = select_relevant_frames(vqff, "Is the microwave door closed?")   # keywords: "microwave door"
    # settings: select_relevant_frames(..., config=SelectionConfig(max_frames=20, min_area=0.05))
    write_selection(result, vqff, "out/")   # selection.json, frames/, contact_sheet.png

Importing this package is cheap: names are resolved on first access.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "ChatEndpointError": "vqff_ns.eqa.keywords",
    "ChatKeywordExtractor": "vqff_ns.eqa.keywords",
    "ChatKeywordExtractorConfig": "vqff_ns.eqa.keywords",
    "KeywordExtractor": "vqff_ns.eqa.keywords",
    "KeywordExtractorConfig": "vqff_ns.eqa.keywords",
    "OutputConfig": "vqff_ns.eqa.config",
    "SelectionConfig": "vqff_ns.eqa.config",
    "PAPER_KEYWORD_PROMPT": "vqff_ns.eqa.keywords",
    "RuleKeywordExtractor": "vqff_ns.eqa.keywords",
    "FrameSelection": "vqff_ns.eqa.selection",
    "Selection": "vqff_ns.eqa.selection",
    "select_frames": "vqff_ns.eqa.selection",
    "select_relevant_frames": "vqff_ns.eqa.selection",
    "uniform_indices": "vqff_ns.eqa.selection",
    "SelectionOutputs": "vqff_ns.eqa.outputs",
    "make_contact_sheet": "vqff_ns.eqa.outputs",
    "write_selection": "vqff_ns.eqa.outputs",
    "EQABatchConfig": "vqff_ns.eqa.openeqa",
    "EQABatchReport": "vqff_ns.eqa.openeqa",
    "EQAQuestion": "vqff_ns.eqa.openeqa",
    "OpenAIChatVLMClient": "vqff_ns.eqa.openeqa",
    "OpenAIChatVLMConfig": "vqff_ns.eqa.openeqa",
    "VLMClient": "vqff_ns.eqa.openeqa",
    "load_openeqa_questions": "vqff_ns.eqa.openeqa",
    "run_eqa_batch": "vqff_ns.eqa.openeqa",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'vqff_ns.eqa' has no attribute {name!r}")
