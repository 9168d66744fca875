"""The viewer's relevancy prompt: a text box whose prompt scores the embeddings a model renders (LERF relevancy).

:class:`RelevancyPrompt` is the widget a feature-field model holds (``model.viewer_relevancy``, its text box as
``model.relevancy_prompt``, where nerfstudio's viewer finds it): the model renders per-scale relevancy through it
while a prompt is set and turns the maps into the ``relevancy`` and ``relevancy_composited`` outputs with
:meth:`RelevancyPrompt.images`. The text encoder is rebuilt from the encoder spec the model was trained with
(``model.feature_encoder_spec("clip")``, read when a prompt is typed) on the first prompt, so a run trained with a
pretrained CLIP embeds prompts with that same CLIP. Relevancy is LERF's, against the canonical negatives
(``vqff_ns.query.relevancy``).
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import torch
from jaxtyping import Float
from nerfstudio.utils import colormaps
from nerfstudio.utils.rich_utils import CONSOLE
from torch import Tensor

from vqff_ns.query.relevancy import CANONICAL_NEGATIVES, relevancy
from vqff_ns.viewer.points import RelevancyPointCloud


class PromptedField(Protocol):
    """What the prompt box reads of its model: the part of ``vqff_ns.models.protocol.FeatureFieldModel`` it needs,
    declared here so that the viewer sits below the models that hold it (no import of ``models``)."""

    @property
    def device(self) -> torch.device: ...

    def feature_encoder_spec(self, feature: str = "clip") -> dict[str, Any] | None: ...


PROMPT_BOX = "Relevancy prompt"
"""Label of the viewer's prompt text box."""
EMPTY_EMBEDDING_NORM = 1e-6
"""A rendered embedding is unit-norm where the field has weight on the ray and zero where it has none; below this
norm it counts as none (relevancy 0)."""


class PromptRelevancy:
    """Holds the current prompt's positive and negative embeddings and scores embeddings against them.

    Args:
        encoder_spec: spec of the CLIP encoder of the training features; None when unknown (prompts are refused).
        negatives: negative phrases (LERF's canonical negatives).
    """

    def __init__(self, encoder_spec: dict[str, Any] | None, negatives: Sequence[str] = CANONICAL_NEGATIVES) -> None:
        self.encoder_spec = encoder_spec
        self.negatives = tuple(negatives)
        self.prompt = ""
        self._encoder = None
        self._query: tuple[Tensor, Tensor] | None = None  # swapped as one object: the render thread reads it
        self._lock = threading.Lock()

    @property
    def active(self) -> bool:
        """Whether a prompt is set (relevancy outputs are rendered)."""
        return self._query is not None

    @property
    def embeddings(self) -> tuple[Tensor, Tensor] | None:
        """The current prompt's (positive [D], negatives [Q, D]) embeddings; None without a prompt."""
        return self._query

    def set_prompt(self, prompt: str, device: str | torch.device) -> None:
        """Embeds ``prompt`` (an empty prompt turns relevancy off).

        Raises:
            ValueError: when the training features came without an encoder spec, so prompts cannot be embedded.
        """
        prompt = prompt.strip()
        if not prompt:
            self.prompt, self._query = "", None
            return
        if self.encoder_spec is None:
            raise ValueError(
                "this model was trained on precomputed features without an encoder spec, so text prompts cannot be "
                "embedded; retrain with --pipeline.datamanager.features-encoder-spec spec.json"
            )
        with self._lock:
            if self._encoder is None:
                from vqff_ns.encoders import build_encoder_from_spec

                self._encoder = build_encoder_from_spec(self.encoder_spec, device=device)
            with torch.no_grad():
                positive = self._encoder.encode_text([prompt])[0].to(device)
                negatives = self._encoder.encode_text(list(self.negatives)).to(device)
        self.prompt, self._query = prompt, (positive, negatives)

    def __call__(self, embeddings: Float[Tensor, "*bs D"]) -> Float[Tensor, " *bs"]:
        """LERF relevancy in (0, 1) of each embedding to the current prompt; 0 for a zero embedding (a ray through
        empty space, where the field renders no feature)."""
        query = self._query
        if query is None:
            raise RuntimeError("no prompt is set")
        positive, negatives = query
        flat = embeddings.reshape(-1, embeddings.shape[-1])
        scores = relevancy(flat, positive.to(flat.device), negatives.to(flat.device))
        # A zero embedding scores exactly 0.5 (equal logits against every phrase), which the viewer's normalized
        # colormap paints mid-range over every empty region (outside the scene box); nothing there is the prompt.
        scores = torch.where(flat.norm(dim=-1) > EMPTY_EMBEDDING_NORM, scores, torch.zeros_like(scores))
        return scores.view(embeddings.shape[:-1])


def relevancy_images(
    per_scale: Float[Tensor, "H W M"], rgb: Float[Tensor, "H W 3"]
) -> dict[str, Float[Tensor, "H W C"]]:
    """LERF's viewer outputs from per-scale relevancy maps: the map of the scale whose peak is highest.

    Returns ``relevancy`` [H, W, 1] (values in (0, 1); the viewer applies its colormap) and
    ``relevancy_composited`` [H, W, 3]: turbo where relevancy exceeds 0.5 (rescaled to its peak), RGB elsewhere.
    """
    best = int(per_scale.reshape(-1, per_scale.shape[-1]).amax(dim=0).argmax())
    rel = per_scale[..., best : best + 1]
    above = (rel - 0.5).clamp(0, 1)
    heat = colormaps.apply_colormap(above / above.max().clamp_min(1e-6), colormaps.ColormapOptions("turbo"))
    composited = torch.where(rel > 0.5, heat, rgb.to(heat))
    return {"relevancy": rel, "relevancy_composited": composited}


class RelevancyPrompt:
    """The viewer's relevancy prompt for one feature-field model: a text box and the prompt it holds.

    ``text_box`` is a nerfstudio ``ViewerText`` labelled :data:`PROMPT_BOX`; the model keeps it as an attribute so
    that the viewer shows it. Typing a prompt embeds it (:meth:`set_prompt`); while one is set, the model scores its
    rendered embeddings with this object (``prompt(embeddings) -> relevancy``) and adds :meth:`images` to its outputs.

    Args:
        field: the model (its ``device`` and ``feature_encoder_spec(feature)`` are read when a prompt is typed, so a
            spec restored from a checkpoint after construction is the one used).
        hint: the text box's hint.
        feature: the feature set prompts are scored against.
        negatives: negative phrases (LERF's canonical negatives).
        vqff_path: a .vqff export of the run with depth, whose prompt points ``points`` shows (None: typed into
            its file box in the viewer).
    """

    def __init__(
        self,
        field: PromptedField,
        hint: str = "Text query; shows the 'relevancy' and 'relevancy_composited' outputs",
        feature: str = "clip",
        negatives: Sequence[str] = CANONICAL_NEGATIVES,
        vqff_path: Path | None = None,
    ) -> None:
        from nerfstudio.viewer.viewer_elements import ViewerText

        self.field = field
        self.feature = feature
        self._scorer = PromptRelevancy(None, negatives)
        self.text_box = ViewerText(PROMPT_BOX, "", cb_hook=self._on_text, hint=hint)
        self.points = RelevancyPointCloud(lambda: self._scorer.embeddings, vqff_path, feature)
        """The prompt's 3D points ("Show 3D points", off by default)."""

    def viewer_elements(self) -> dict[str, Any]:
        """Every element the model shows, by the attribute name it holds it as: the prompt box
        (``relevancy_prompt``) and the 3D points' (``relevancy_prompt_points*``, sorted after it)."""
        return {"relevancy_prompt": self.text_box, **self.points.elements("relevancy_prompt")}

    @property
    def prompt(self) -> str:
        """The prompt being scored ("" when none)."""
        return self._scorer.prompt

    @property
    def active(self) -> bool:
        """Whether a prompt is set (the model renders relevancy outputs)."""
        return self._scorer.active

    def set_prompt(self, prompt: str) -> None:
        """Embeds ``prompt`` with the model's encoder (empty: relevancy off), as typing it into the box does.

        Raises:
            ValueError: the model's features came without an encoder spec, so prompts cannot be embedded.
        """
        spec = self.field.feature_encoder_spec(self.feature)
        if spec != self._scorer.encoder_spec:  # first prompt, or a spec loaded from a checkpoint since
            self._scorer = PromptRelevancy(spec, self._scorer.negatives)
        self._scorer.set_prompt(prompt, device=self.field.device)
        self.points.refresh()

    def _on_text(self, element) -> None:
        """The text box's callback: a prompt that cannot be embedded is reported and ignored (the viewer runs on)."""
        try:
            self.set_prompt(element.value)
        except ValueError as err:
            CONSOLE.print(f"[bold yellow]Relevancy prompt ignored: {err}")

    def __call__(self, embeddings: Float[Tensor, "*bs D"]) -> Float[Tensor, " *bs"]:
        """LERF relevancy in (0, 1) of each embedding to the current prompt."""
        return self._scorer(embeddings)

    @staticmethod
    def images(per_scale: Float[Tensor, "H W M"], rgb: Float[Tensor, "H W 3"]) -> dict[str, Float[Tensor, "H W C"]]:
        """The viewer outputs ``relevancy`` and ``relevancy_composited`` (:func:`relevancy_images`)."""
        return relevancy_images(per_scale, rgb)
