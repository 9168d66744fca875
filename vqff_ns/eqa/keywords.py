"""Question -> short CLIP query, for relevant-frame selection (paper supplement, OpenEQA: "CLIP token" extraction).

Two extractors with one interface, ``extract(question) -> str``:

- :class:`RuleKeywordExtractor` (default, offline): drops question words, auxiliaries, stop words, spatial
  relations, the attribute being asked about ("what *colour* is ...") and the state asked about in yes/no questions
  ("is the door *closed*?"); keeps objects and their attributes, in question order. Examples (tested)::

      "Is the microwave door closed?"                 -> "microwave door"
      "What color is the staircase railing?"          -> "staircase railing"        (paper's example)
      "What is on the table next to the sofa?"        -> "table sofa"   (both objects, no relation)
      "What is in between the two picture frames on the blue wall in the living room?"
                                                      -> "picture frames blue wall living room"  (paper's example)
      "What is the white object on the wall above the TV?"
                                                      -> "white object wall tv"  (the paper's LLM gave "white object
                                                         TV": a word list cannot tell the wall is only a landmark)

  Without part-of-speech tagging it is a word-list heuristic: a question that is only filler ("What is this?")
  gives "" and the selection falls back to uniform striding.
- :class:`ChatKeywordExtractor`: any OpenAI-compatible ``/v1/chat/completions`` endpoint (OpenAI, vLLM, Ollama,
  llama.cpp server, ...) with the paper's few-shot prompt (:data:`PAPER_KEYWORD_PROMPT`) or a template of yours.
  Standard library only (``urllib.request``); network errors and malformed replies raise
  :class:`ChatEndpointError` (a ``ValueError``) saying what to check.

Importing this module is cheap (standard library only).
"""

from __future__ import annotations

import json
import os
import re
import urllib.error
import urllib.request
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

PAPER_KEYWORD_PROMPT = """\
You are a CLIP token generator for vision-language retrieval tasks. Given a natural language question about a \
scene, extract the most relevant keywords and reformat them into a concise, CLIP-friendly query. Follow these rules:
- Keep only important objects, locations, and attributes.
- Remove filler words like 'what', 'is', 'the', 'in', 'on', 'above', etc.
- Do not include spatial associations or relationships (e.g., 'chest sofas' instead of 'chest color surrounded by \
sofas?').
- DO NOT return full sentences; only a short, descriptive phrase.

For example:
Q: What is the white object on the wall above the TV?
A: white object TV
Q: What color is the staircase railing?
A: staircase railing
Q: What is in between the two picture frames on the blue wall in the living room?
A: picture frames blue wall living room

Q: {question}
A:"""
"""The paper's GPT-4o prompt (supplement, OpenEQA): rules plus three examples; ``{question}`` is replaced."""

QUESTION_PLACEHOLDER = "{question}"
"""The one placeholder of a keyword prompt template (replaced literally, so other braces need no escaping)."""


class KeywordExtractor(Protocol):
    """Anything that turns a question into a short CLIP query ("" when nothing is left to look for)."""

    def extract(self, question: str) -> str: ...


# ---------------------------------------------------------------------- rule-based
_QUESTION_WORDS = frozenset("what which who whom whose where when why how whats wheres hows".split())
_AUXILIARIES = frozenset(
    "is are was were be been being am do does did done doing have has had having can could will would shall should "
    "may might must isnt arent wasnt werent dont doesnt didnt cant couldnt wont wouldnt shouldnt".split()
)
_STOP_WORDS = frozenset(
    "a an the this that these those there here it its i me my mine myself we us our ours you your yours he him his "
    "she her hers they them their theirs one ones some any each every all both either neither no not nor none much "
    "many more most few several other others another such own same of for to from by with without and or but if "
    "then than so as at into onto upon about also just only very too really please currently now ever still yet "
    "else anything something everything nothing someone anyone thing things kind sort type lot lots".split()
)
_SPATIAL_WORDS = frozenset(
    "on in inside outside within above below beneath under underneath over behind before after beside besides "
    "between among amongst near nearby nearest next close closest far farthest furthest against along across around "
    "through toward towards front back top bottom left right side sides middle center centre opposite adjacent "
    "facing up down off out away beyond via upstairs downstairs located situated placed positioned".split()
)
# The attribute a question asks about is not in the image: "what colour is the rocket" looks for a rocket.
_ASKED_ATTRIBUTES = frozenset(
    "color colour colors colours colored coloured shape shaped material materials made size sized brand pattern "
    "number count name named called style height width length weight texture".split()
)
# The state a yes/no question asks about ("is the door closed?"), and the asker's own verbs ("where did I leave").
_STATES_AND_VERBS = frozenset(
    "open opened closed shut locked unlocked empty full turned switched plugged unplugged lit running clean dirty "
    "tidy messy broken working visible present available occupied folded unfolded hanging standing sitting lying "
    "kept stored left put mounted attached leave find found see seen saw look looking use used using need want get "
    "got go going sit sleep cook eat watch store hold holding keep contain contains containing belong belongs "
    "happen happened say says show shows shown think know enough".split()
)
_NUMBER_WORDS = frozenset(
    "zero two three four five six seven eight nine ten eleven twelve dozen half first second".split()
)
_DEFAULT_DROPPED = (
    _QUESTION_WORDS
    | _AUXILIARIES
    | _STOP_WORDS
    | _SPATIAL_WORDS
    | _ASKED_ATTRIBUTES
    | _STATES_AND_VERBS
    | _NUMBER_WORDS
)
_TOKEN = re.compile(r"[a-z0-9]+(?:[-'][a-z0-9]+)*")


@dataclass
class RuleKeywordExtractor:
    """Offline question -> CLIP query by word lists (see the module docstring for what is dropped and examples)."""

    extra_stop_words: Sequence[str] = ()
    """More words to drop (lower case), e.g. words that name the whole scene ("house", "apartment")."""
    keep_words: Sequence[str] = ()
    """Words to keep even though a list drops them (lower case), e.g. "top" for questions about tops."""

    def __post_init__(self) -> None:
        self._dropped = (_DEFAULT_DROPPED | {w.lower() for w in self.extra_stop_words}) - {
            w.lower() for w in self.keep_words
        }

    def extract(self, question: str) -> str:
        """The kept words in question order, lower case, each once; "" when nothing is kept."""
        if not isinstance(question, str):
            raise ValueError(f"the question must be a string, got {type(question).__name__}")
        text = question.lower().replace("\u2019", "'").replace("\u2018", "'")
        kept: list[str] = []
        for token in _TOKEN.findall(text):
            token = re.sub(r"'s$", "", token).replace("'", "")  # possessive / contraction: "sofa's" -> "sofa"
            if not token or token in self._dropped or token.isdigit() or token in kept:
                continue
            kept.append(token)
        return " ".join(kept)


# ---------------------------------------------------------------------- OpenAI-compatible chat endpoint
class ChatEndpointError(ValueError):
    """An OpenAI-compatible endpoint that cannot be reached, refuses the request, or replies in an unusable form."""


def chat_completions_url(base_url: str) -> str:
    """``<base_url>/chat/completions``; a base URL that already ends in ``/chat/completions`` is used as is."""
    base = base_url.strip().rstrip("/")
    if not re.match(r"^https?://", base):
        raise ValueError(f"the chat base URL must start with http:// or https://, got {base_url!r}")
    return base if base.endswith("/chat/completions") else f"{base}/chat/completions"


def chat_completion(
    base_url: str,
    payload: dict[str, Any],
    api_key: str | None = None,
    timeout_s: float = 30.0,
) -> str:
    """POSTs an OpenAI chat-completions request; returns ``choices[0].message.content`` (a string).

    Raises:
        ChatEndpointError: the endpoint is unreachable or timed out, answered with an HTTP error, or replied with
            something that is not a chat completion.
    """
    url = chat_completions_url(base_url)
    headers = {"Content-Type": "application/json", "Accept": "application/json"}
    if api_key:
        headers["Authorization"] = f"Bearer {api_key}"
    request = urllib.request.Request(url, data=json.dumps(payload).encode(), headers=headers, method="POST")
    try:
        with urllib.request.urlopen(request, timeout=timeout_s) as response:
            body = response.read()
    except urllib.error.HTTPError as e:
        detail = _short(e.read().decode(errors="replace"))
        hint = " (check the API key)" if e.code in (401, 403) else ""
        raise ChatEndpointError(f"{url} answered HTTP {e.code} {e.reason}{hint}: {detail}") from None
    except (urllib.error.URLError, TimeoutError, ConnectionError) as e:
        reason = getattr(e, "reason", e)
        raise ChatEndpointError(
            f"could not reach the chat endpoint {url} within {timeout_s:g} s ({reason}); check the base URL and "
            "that the server is running, or use the rule-based keyword extractor"
        ) from None
    try:
        reply = json.loads(body)
        content = reply["choices"][0]["message"]["content"]
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, IndexError, TypeError):
        raise ChatEndpointError(
            f"{url} did not reply with an OpenAI chat completion (expected JSON with choices[0].message.content), "
            f"got: {_short(body.decode(errors='replace'))}"
        ) from None
    if isinstance(content, list):  # some servers return content parts
        content = "".join(part.get("text", "") for part in content if isinstance(part, dict))
    if not isinstance(content, str):
        raise ChatEndpointError(f"{url} replied with non-text message content: {_short(repr(content))}")
    return content


def load_prompt_template(path: Path | None) -> str:
    """The template in ``path`` (UTF-8 text with a ``{question}`` placeholder), or the paper's prompt for None."""
    if path is None:
        return PAPER_KEYWORD_PROMPT
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"prompt template not found: {path}")
    template = path.read_text(encoding="utf-8")
    if QUESTION_PLACEHOLDER not in template:
        raise ValueError(f"{path}: the prompt template has no {QUESTION_PLACEHOLDER} placeholder for the question")
    return template


@dataclass
class ChatKeywordExtractorConfig:
    """An OpenAI-compatible chat endpoint that turns questions into CLIP queries (the paper used GPT-4o).

    A plain dataclass with ``setup()`` like nerfstudio's ``InstantiateConfig``, without importing nerfstudio: the
    CLI nests it, and entry points stay cheap.
    """

    base_url: str = "https://api.openai.com/v1"
    """Endpoint base URL; requests go to <base-url>/chat/completions (e.g. http://127.0.0.1:8000/v1 for vLLM)."""
    model: str = "gpt-4o"
    """Model name sent in the request."""
    api_key_env: str = "OPENAI_API_KEY"
    """Environment variable holding the API key (sent as a Bearer token when set; local servers need none)."""
    prompt_template: Path | None = None
    """Text file with the few-shot prompt and a {question} placeholder; None = the paper's prompt."""
    timeout_s: float = 30.0
    """Seconds to wait for the endpoint before giving up."""
    temperature: float = 0.0
    """Sampling temperature (0 = deterministic keywords)."""
    max_tokens: int = 32
    """Most tokens of the reply (a query is a short phrase)."""

    def setup(self) -> ChatKeywordExtractor:
        return ChatKeywordExtractor(self)


class ChatKeywordExtractor:
    """Question -> CLIP query through an OpenAI-compatible chat endpoint (see :class:`ChatKeywordExtractorConfig`)."""

    def __init__(self, config: ChatKeywordExtractorConfig) -> None:
        if config.timeout_s <= 0:
            raise ValueError(f"timeout_s must be > 0, got {config.timeout_s}")
        self.config = config
        self.template = load_prompt_template(config.prompt_template)
        if QUESTION_PLACEHOLDER not in self.template:
            raise ValueError(f"the prompt template has no {QUESTION_PLACEHOLDER} placeholder for the question")
        self.url = chat_completions_url(config.base_url)

    def prompt(self, question: str) -> str:
        """The rendered prompt sent as the user message."""
        return self.template.replace(QUESTION_PLACEHOLDER, question.strip())

    def extract(self, question: str) -> str:
        if not isinstance(question, str) or not question.strip():
            raise ValueError("the question is empty")
        payload = {
            "model": self.config.model,
            "messages": [{"role": "user", "content": self.prompt(question)}],
            "temperature": self.config.temperature,
            "max_tokens": self.config.max_tokens,
        }
        api_key = os.environ.get(self.config.api_key_env) if self.config.api_key_env else None
        content = chat_completion(self.config.base_url, payload, api_key=api_key, timeout_s=self.config.timeout_s)
        query = clean_keyword_reply(content)
        if not query:
            raise ChatEndpointError(f"{self.url} replied without a query for {question!r}: {_short(repr(content))}")
        return query


@dataclass
class KeywordExtractorConfig:
    """Which extractor turns a question into its CLIP query: the built-in word rules or a chat endpoint."""

    keyword_extractor: Literal["rules", "chat"] = "rules"
    """How a question becomes a CLIP query: built-in word rules, or an OpenAI-compatible chat endpoint (--chat.*)."""
    chat: ChatKeywordExtractorConfig = field(default_factory=ChatKeywordExtractorConfig)
    """The chat endpoint for --keyword-extractor chat (the paper used GPT-4o with its few-shot prompt)."""

    def setup(self) -> KeywordExtractor:
        if self.keyword_extractor == "rules":
            return RuleKeywordExtractor()
        if self.keyword_extractor == "chat":
            return self.chat.setup()
        raise ValueError(f"unknown keyword extractor {self.keyword_extractor!r}; use 'rules' or 'chat'")


def clean_keyword_reply(text: str) -> str:
    """First non-empty line of a reply, without an "A:"/"Query:" prefix, quotes and end punctuation."""
    for line in text.strip().splitlines():
        line = re.sub(r"^\s*(?:a|answer|query|clip query|keywords?)\s*:\s*", "", line.strip(), flags=re.IGNORECASE)
        previous = None
        while line != previous:  # quotes and end punctuation in either order: '"white object TV".'
            previous, line = line, line.strip().strip("`\"'*").rstrip(".!?;,")
        if line:
            return line
    return ""


def _short(text: str, limit: int = 200) -> str:
    text = " ".join(text.split())
    return text if len(text) <= limit else text[:limit] + "..."
