"""Batch relevant-frame selection over an OpenEQA question file (episodic-memory EQA, paper Tab. "EM-EQA").

OpenEQA's ``open-eqa-v0.json`` is a list of entries such as::

    {"question_id": "f2e8...", "question": "What is the white object on the wall above the TV?",
     "answer": "...", "category": "object recognition", "episode_history": "hm3d-v0/000-hm3d-BFRyYbPCCPE"}

Each episode history has one VQ-FF, found through a pattern (default ``{vqff_dir}/{episode}.vqff``). Per
question, :func:`run_eqa_batch` writes ``<output_dir>/<question_id>/`` (``selection.json``, ``frames/``,
``contact_sheet.png``: see :mod:`vqff_ns.eqa.outputs`) and, for all questions, ``<output_dir>/selections.json``
listing each question's frames in order - ready for any VLM. A :class:`VLMClient` may answer each question from
its frames; answers go to ``<output_dir>/answers.json`` as OpenEQA's evaluation expects
(``[{"question_id": ..., "answer": ...}]``). :class:`OpenAIChatVLMClient` talks to any OpenAI-compatible endpoint.

Importing this module is cheap (numpy, torch and PIL load inside the functions): ``vqff_ns.eqa.cli`` imports it.
"""

from __future__ import annotations

import base64
import io
import json
import os
import re
import string
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Protocol

import tyro

from vqff_ns.eqa.config import OutputConfig, SelectionConfig
from vqff_ns.eqa.keywords import QUESTION_PLACEHOLDER, KeywordExtractorConfig, chat_completion, chat_completions_url

if TYPE_CHECKING:
    from vqff_ns.eqa.keywords import KeywordExtractor
    from vqff_ns.query.masks import QueryEngine
    from vqff_ns.vqff import VQFeatureField

DEFAULT_VQFF_PATTERN = "{vqff_dir}/{episode}.vqff"
"""Where an episode's VQ-FF is; placeholders: {vqff_dir}, {frames_dir}, {episode} (the episode_history as given,
e.g. hm3d-v0/000-hm3d-BFRyYbPCCPE) and {episode_name} (its last path component)."""
INDEX_FILE = "selections.json"
ANSWERS_FILE = "answers.json"
_PLACEHOLDERS = ("vqff_dir", "frames_dir", "episode", "episode_name")
_REQUIRED_KEYS = ("question_id", "question", "episode_history")


@dataclass
class EQAQuestion:
    """One OpenEQA entry."""

    question_id: str
    """Unique id (also the name of the question's output folder, with unsafe characters replaced)."""
    question: str
    """The question."""
    episode_history: str
    """The episode's folder name in OpenEQA, e.g. hm3d-v0/000-hm3d-BFRyYbPCCPE."""
    entry: dict[str, Any] = field(default_factory=dict)
    """The whole entry (answer, category, ...), kept for the records."""


def load_openeqa_questions(path: Path) -> list[EQAQuestion]:
    """Reads an OpenEQA-format JSON file (a list of entries with question_id, question and episode_history)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"question file not found: {path}")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, list):
        raise ValueError(f"{path}: an OpenEQA question file is a JSON list of entries, got {type(data).__name__}")
    questions, seen = [], {}
    for k, entry in enumerate(data):
        if not isinstance(entry, dict):
            raise ValueError(f"{path}: entry {k} is a {type(entry).__name__}, not an object")
        missing = [key for key in _REQUIRED_KEYS if not isinstance(entry.get(key), str) or not entry[key].strip()]
        if missing:
            raise ValueError(f"{path}: entry {k} has no (string) {', '.join(missing)}; needs {list(_REQUIRED_KEYS)}")
        folder = output_folder_name(entry["question_id"])
        if folder in seen:
            raise ValueError(
                f"{path}: entries {seen[folder]} and {k} have the same question_id (or ids that map to one folder "
                f"name, {folder!r}); ids must be unique"
            )
        seen[folder] = k
        questions.append(EQAQuestion(entry["question_id"], entry["question"], entry["episode_history"], dict(entry)))
    return questions


def output_folder_name(question_id: str) -> str:
    """A question id made safe as a folder name (characters other than letters, digits, '.', '_', '-' -> '_')."""
    name = re.sub(r"[^A-Za-z0-9._-]", "_", question_id.strip())
    return "_" + name if name.startswith(".") or not name else name


def resolve_episode_path(
    pattern: str, episode: str, vqff_dir: Path | None = None, frames_dir: Path | None = None
) -> Path:
    """``pattern`` with {vqff_dir}, {frames_dir}, {episode} and {episode_name} filled in for one episode."""
    values = {
        "vqff_dir": vqff_dir,
        "frames_dir": frames_dir,
        "episode": episode.strip("/"),
        "episode_name": Path(episode.strip("/")).name,
    }
    try:
        used = {name for _, name, _, _ in string.Formatter().parse(pattern) if name is not None}
    except ValueError as e:
        raise ValueError(f"pattern {pattern!r} is not a valid format string ({e})") from None
    unknown = sorted(used - set(_PLACEHOLDERS))
    if unknown:
        raise ValueError(f"pattern {pattern!r} uses unknown placeholders {unknown}; known: {list(_PLACEHOLDERS)}")
    unset = sorted(name for name in used if values[name] is None)
    if unset:
        flags = ", ".join(f"--{name.replace('_', '-')}" for name in unset)
        raise ValueError(f"pattern {pattern!r} needs {flags}")
    return Path(pattern.format(**{k: ("" if v is None else str(v)) for k, v in values.items()}))


# ---------------------------------------------------------------------- VLM clients
class VLMClient(Protocol):
    """Answers a question from a few images (the selected frames, in order)."""

    def answer(self, question: str, frames: Sequence[Path]) -> str: ...


DEFAULT_VLM_PROMPT = """\
You are answering questions about an indoor space from images an agent recorded while walking through it. The \
images follow, in the order they were recorded. Answer the question in a few words; if the images do not show \
the answer, give your best guess.
Question: {question}"""
"""Default VLM prompt; ``{question}`` is replaced. (Not OpenEQA's prompt text: pass theirs as a template file.)"""


@dataclass
class OpenAIChatVLMConfig:
    """An OpenAI-compatible vision chat endpoint (GPT-4V/4o, or a local vLLM serving a VLM) that answers questions."""

    base_url: str = "https://api.openai.com/v1"
    """Endpoint base URL; requests go to <base-url>/chat/completions."""
    model: str = "gpt-4o"
    """Model name sent in the request."""
    api_key_env: str = "OPENAI_API_KEY"
    """Environment variable holding the API key (sent as a Bearer token when set)."""
    prompt_template: Path | None = None
    """Text file with the prompt and a {question} placeholder; None = a short built-in prompt."""
    image_size: int = 512
    """Longest image side sent, in pixels (OpenEQA's GPT-4V baseline: 512)."""
    max_tokens: int = 128
    """Most tokens of an answer."""
    temperature: float = 0.2
    """Sampling temperature."""
    timeout_s: float = 120.0
    """Seconds to wait for one answer."""

    def setup(self) -> OpenAIChatVLMClient:
        return OpenAIChatVLMClient(self)


class OpenAIChatVLMClient:
    """:class:`VLMClient` over an OpenAI-compatible ``/chat/completions`` endpoint; images go as JPEG data URLs."""

    def __init__(self, config: OpenAIChatVLMConfig) -> None:
        if config.image_size < 16:
            raise ValueError(f"image_size must be >= 16 pixels, got {config.image_size}")
        self.config = config
        self.url = chat_completions_url(config.base_url)
        if config.prompt_template is None:
            self.template = DEFAULT_VLM_PROMPT
        else:
            path = Path(config.prompt_template)
            if not path.is_file():
                raise FileNotFoundError(f"VLM prompt template not found: {path}")
            self.template = path.read_text(encoding="utf-8")
        if QUESTION_PLACEHOLDER not in self.template:
            raise ValueError(f"the VLM prompt template has no {QUESTION_PLACEHOLDER} placeholder")

    def messages(self, question: str, frames: Sequence[Path]) -> list[dict[str, Any]]:
        """The chat messages: one user message with the prompt, then the images in order."""
        content: list[dict[str, Any]] = [
            {"type": "text", "text": self.template.replace(QUESTION_PLACEHOLDER, question)}
        ]
        for path in frames:
            content.append({"type": "image_url", "image_url": {"url": self._data_url(Path(path))}})
        return [{"role": "user", "content": content}]

    def answer(self, question: str, frames: Sequence[Path]) -> str:
        payload = {
            "model": self.config.model,
            "messages": self.messages(question, frames),
            "max_tokens": self.config.max_tokens,
            "temperature": self.config.temperature,
        }
        api_key = os.environ.get(self.config.api_key_env) if self.config.api_key_env else None
        return chat_completion(self.config.base_url, payload, api_key=api_key, timeout_s=self.config.timeout_s).strip()

    def _data_url(self, path: Path) -> str:
        from PIL import Image

        if not path.is_file():
            raise FileNotFoundError(f"frame image not found: {path}")
        with Image.open(path) as im:
            im = im.convert("RGB")
            im.thumbnail((self.config.image_size, self.config.image_size))
            buf = io.BytesIO()
            im.save(buf, format="JPEG", quality=90)
        return "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode()


# ---------------------------------------------------------------------- batch runner
@dataclass
class EQABatchReport:
    """What :func:`run_eqa_batch` did."""

    output_dir: Path
    """Folder of the per-question folders and the index."""
    index: Path
    """``selections.json``."""
    records: list[dict[str, Any]]
    """One record per processed question (as in the index)."""
    skipped: list[dict[str, str]]
    """Questions skipped (question_id, reason), when missing episodes are skipped."""
    answers: Path | None = None
    """``answers.json`` when a VLM answered."""

    @property
    def mean_selected(self) -> float:
        return sum(r["num_selected"] for r in self.records) / max(1, len(self.records))

    @property
    def mean_frame_reduction(self) -> float:
        """Total baseline frames / total selected frames over the processed questions."""
        selected = sum(r["num_selected"] for r in self.records)
        return sum(r["uniform_baseline"] for r in self.records) / max(1, selected)


@dataclass
class EQABatchConfig:
    """Where a batch finds each episode's VQ-FF and images, and how it selects, writes and answers."""

    vqff_dir: Path | None = None
    """Value of {vqff_dir} in --vqff-pattern."""
    vqff_pattern: str = DEFAULT_VQFF_PATTERN
    """Path of an episode's .vqff; placeholders {vqff_dir}, {frames_dir}, {episode} (episode_history), {episode_name}."""
    frames_dir: Path | None = None
    """Value of {frames_dir} in the patterns (e.g. OpenEQA's data/frames)."""
    images_pattern: str | None = None
    """Path of an episode's images, e.g. "{frames_dir}/{episode}"; default: the folder recorded in each .vqff."""
    keywords: Annotated[KeywordExtractorConfig, tyro.conf.arg(name="")] = field(default_factory=KeywordExtractorConfig)
    """How questions become CLIP queries."""
    selection: Annotated[SelectionConfig, tyro.conf.arg(name="")] = SelectionConfig()
    """How each question's frames are selected."""
    output: Annotated[OutputConfig, tyro.conf.arg(name="")] = OutputConfig(frames="symlink")
    """What each question's folder gets: here the images are symlinked (one copy per episode on disk)."""
    skip_missing: bool = False
    """Skip questions whose episode has no .vqff (listed in selections.json) instead of stopping."""
    answer: bool = False
    """Also ask a VLM (--vlm.*) each question with its frames; answers go to answers.json (OpenEQA format)."""
    vlm: OpenAIChatVLMConfig = field(default_factory=OpenAIChatVLMConfig)
    """The OpenAI-compatible vision endpoint for --answer."""


def run_eqa_batch(
    questions: Path | Sequence[EQAQuestion],
    output_dir: Path,
    config: EQABatchConfig | None = None,
    *,
    extractor: KeywordExtractor | None = None,
    vlm: VLMClient | None = None,
    progress: bool = False,
) -> EQABatchReport:
    """Selects the relevant frames of every question (and optionally asks a VLM); see the module docstring.

    Args:
        questions: an OpenEQA-format JSON file, or entries already loaded.
        output_dir: where the per-question folders, ``selections.json`` and ``answers.json`` go.
        config: patterns, selection, outputs and VLM settings (:class:`EQABatchConfig`; None: its defaults).
        extractor: question -> CLIP query; None: ``config.keywords``'s (the rule-based extractor by default).
        vlm: answers each question from its selected frames (needs frames other than 'none'); None: the endpoint
            of ``config.vlm`` with ``config.answer``, else no answers.
        progress: show a Rich progress bar.
    """
    from vqff_ns.eqa.outputs import write_selection
    from vqff_ns.eqa.selection import select_relevant_frames
    from vqff_ns.io import write_atomic

    config = EQABatchConfig() if config is None else config
    vqff_pattern, vqff_dir, frames_dir, images_pattern = (
        config.vqff_pattern,
        config.vqff_dir,
        config.frames_dir,
        config.images_pattern,
    )
    settings = config.selection
    frames = config.output.frames
    if vlm is None and config.answer:
        vlm = config.vlm.setup()
    source = str(questions) if isinstance(questions, (str, os.PathLike)) else None
    items = load_openeqa_questions(Path(questions)) if source is not None else list(questions)
    if vlm is not None and frames == "none":
        raise ValueError("a VLM needs the frames on disk: use frames='copy' or 'symlink' with a VLM")
    if len({output_folder_name(q.question_id) for q in items}) != len(items):
        raise ValueError("question ids are not unique (as folder names)")
    extractor = extractor or config.keywords.setup()
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    episodes: OrderedDict[Path, tuple[VQFeatureField, QueryEngine]] = OrderedDict()
    records: list[dict[str, Any]] = []
    skipped: list[dict[str, str]] = []
    answers: list[dict[str, str]] = []
    answers_path = output_dir / ANSWERS_FILE if vlm is not None else None

    for q in _progress(items, progress):
        vqff_path = resolve_episode_path(vqff_pattern, q.episode_history, vqff_dir, frames_dir)
        if not vqff_path.is_file():
            reason = f"no VQ-FF for episode {q.episode_history!r} at {vqff_path} (pattern {vqff_pattern!r})"
            if not config.skip_missing:
                raise FileNotFoundError(reason + "; quantize the episode, fix --vqff-pattern, or pass --skip-missing")
            skipped.append({"question_id": q.question_id, "reason": reason})
            continue
        vqff, engine = _episode(episodes, vqff_path, settings.feature_set, settings.device)
        images_dir = (
            None
            if images_pattern is None
            else resolve_episode_path(images_pattern, q.episode_history, vqff_dir, frames_dir)
        )
        result = select_relevant_frames(vqff, q.question, config=settings, extractor=extractor, engine=engine)
        folder = output_dir / output_folder_name(q.question_id)
        written = write_selection(result, vqff, folder, images_dir=images_dir, config=config.output)
        record = {
            "question_id": q.question_id,
            "question": q.question,
            "episode_history": q.episode_history,
            "vqff": str(vqff_path),
            "keywords": result.keywords,
            "mode": "uniform_fallback" if result.selection.fallback else "relevant",
            "num_selected": result.selection.num_selected,
            "uniform_baseline": result.selection.baseline_count,
            "folder": folder.name,
            "frame_names": result.selected_names,
            "frames": [str(p.relative_to(output_dir)) for p in written.frames],
        }
        if vlm is not None:
            record["answer"] = vlm.answer(q.question, written.frames)
            answers.append({"question_id": q.question_id, "answer": record["answer"]})
            write_atomic(answers_path, json.dumps(answers, indent=2).encode())  # after each: a crash keeps answers
        records.append(record)

    index = output_dir / INDEX_FILE
    summary = {
        "questions_file": source,
        "settings": {
            "vqff_pattern": vqff_pattern,
            "images_pattern": images_pattern,
            "max_frames": settings.max_frames,
            "min_area": settings.min_area,
            "threshold": settings.threshold,
            "extractor": type(extractor).__name__,
        },
        "num_questions": len(items),
        "num_processed": len(records),
        "questions": records,
        "skipped": skipped,
    }
    write_atomic(index, json.dumps(summary, indent=2).encode())
    return EQABatchReport(output_dir, index, records, skipped, answers_path)


def _episode(
    cache: OrderedDict[Path, tuple[VQFeatureField, QueryEngine]], path: Path, feature_set: str | None, device: str
) -> tuple[VQFeatureField, QueryEngine]:
    """The episode's VQ-FF and query engine, kept for the next questions (the two latest episodes stay loaded)."""
    from vqff_ns.query.masks import QueryEngine
    from vqff_ns.vqff import VQFeatureField

    if path in cache:
        cache.move_to_end(path)
        return cache[path]
    vqff = VQFeatureField.load(path)
    cache[path] = (vqff, QueryEngine(vqff, feature_set=feature_set, device=device))
    while len(cache) > 2:
        cache.popitem(last=False)
    return cache[path]


def _progress(items: list[EQAQuestion], show: bool):
    if not show:
        return items
    from rich.progress import track

    return track(items, description="selecting frames", total=len(items))
