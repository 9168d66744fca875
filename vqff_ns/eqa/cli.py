"""``ns-vqff select-frames`` and ``ns-vqff eqa-batch``: relevant frames for embodied question answering.

Thin ``main()``s over :mod:`vqff_ns.eqa`, whose settings objects they take as they are (their flags, defaults and
help come from :mod:`vqff_ns.eqa.config`, :class:`~vqff_ns.eqa.keywords.KeywordExtractorConfig` and
:class:`~vqff_ns.eqa.openeqa.EQABatchConfig`). Importing this module is cheap: numpy, torch and PIL load inside
``main``. Errors are raised as ValueError / FileNotFoundError for ``vqff_ns.scripts.vqff.run`` to print cleanly.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro
from rich.console import Console

from vqff_ns.eqa.config import OutputConfig, SelectionConfig
from vqff_ns.eqa.keywords import KeywordExtractorConfig
from vqff_ns.eqa.openeqa import EQABatchConfig, run_eqa_batch
from vqff_ns.errors import InputError

CONSOLE = Console(width=120)


@dataclass
class SelectFrames:
    """Pick the frames relevant to a question from a VQ-FF (no rendering): JSON list, frames, contact sheet."""

    vqff: Path
    """The episode's .vqff file (its feature set must record its CLIP text encoder)."""
    question: str
    """The question, e.g. "Is the microwave door closed?"."""
    output_dir: Path
    """Where selection.json, frames/ and contact_sheet.png go."""
    keywords: str | None = None
    """CLIP query to use as is (one text, e.g. "microwave door"); default: extracted from the question."""
    images_dir: Path | None = None
    """The episode's images (default: the folder recorded in the .vqff)."""
    extractor: Annotated[KeywordExtractorConfig, tyro.conf.arg(name="")] = field(default_factory=KeywordExtractorConfig)
    """How the question becomes a CLIP query (--keyword-extractor, --chat.*)."""
    selection: Annotated[SelectionConfig, tyro.conf.arg(name="")] = SelectionConfig()
    """How the frames are selected (--max-frames, --min-area, --threshold, --feature-set, --device)."""
    output: Annotated[OutputConfig, tyro.conf.arg(name="")] = OutputConfig()
    """What is written beside selection.json (--frames, --contact-sheet)."""

    def main(self) -> None:
        from vqff_ns.eqa.outputs import write_selection
        from vqff_ns.eqa.selection import select_relevant_frames
        from vqff_ns.vqff import VQFeatureField

        keywords = self.keywords
        if keywords is not None and not keywords.strip():
            raise InputError(
                '--keywords is empty: give the CLIP query (e.g. --keywords "microwave door") or leave it out'
            )
        if not self.question.strip():
            raise InputError(
                'the question is empty: ask about something in the scene (e.g. "Is the microwave door closed?")'
            )
        if keywords is None:
            keywords = self.extractor.setup().extract(self.question)
            if not keywords.strip():
                raise InputError(
                    f"nothing to look for in the question {self.question!r}: every word is a question or stop word; "
                    'name the object with --keywords (e.g. --keywords "microwave door")'
                )
        vqff = VQFeatureField.load(self.vqff)
        result = select_relevant_frames(vqff, self.question, keywords=keywords, config=self.selection)
        out = write_selection(result, vqff, self.output_dir, images_dir=self.images_dir, config=self.output)
        s = result.selection
        how = "no frame relevant: uniform fallback" if s.fallback else f"{len(s.relevant)} relevant"
        CONSOLE.print(
            f"[green]select-frames[/green] '{result.keywords}': {s.num_selected}/{s.num_frames} frames ({how}; "
            f"uniform baseline {s.baseline_count}); {out.selection_json}"
        )


@dataclass
class EQABatch:
    """Select the relevant frames of every question of an OpenEQA-format file, one folder per question."""

    questions: Path
    """OpenEQA-format JSON: a list of {question_id, question, episode_history, ...}."""
    output_dir: Path
    """Where <question_id>/ folders, selections.json (and answers.json with --answer) go."""
    config: Annotated[EQABatchConfig, tyro.conf.arg(name="")] = field(default_factory=EQABatchConfig)
    """Patterns, selection, outputs and the VLM: the library's EQABatchConfig, one flag per field."""

    def main(self) -> None:
        report = run_eqa_batch(self.questions, self.output_dir, self.config, progress=True)
        CONSOLE.print(
            f"[green]eqa-batch[/green] {len(report.records)} questions ({len(report.skipped)} skipped): "
            f"{report.mean_selected:.1f} frames on average, {report.mean_frame_reduction:.2f}x fewer than uniform; "
            f"{report.index}"
        )
