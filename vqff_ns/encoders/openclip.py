"""OpenCLIP: the vision-language encoder whose image features VQ-FF lifts and whose text features query them.

Weights come from an open_clip pretrained tag (downloaded once into the Hugging Face cache), from a local checkpoint
file, or from a seeded random init (tests, offline demos). ``open_clip`` is imported only when an encoder is built.
"""

import difflib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor

from vqff_ns.encoders.base import (
    FeatureEncoder,
    FeatureEncoderConfig,
    check_images,
    check_spec_keys,
    check_texts,
    file_sha256,
    looks_like_path,
)
from vqff_ns.encoders.world_clip import WORLD_CLIP_MODEL_NAME, WORLD_CLIP_TAG, resolve_bundled_weights
from vqff_ns.errors import InputError, OfflineError

BUNDLED_MODEL_CONFIG_DIR = Path(__file__).parent / "model_configs"
"""Model configs shipped with vqff_ns; a model named after one of them is registered with open_clip on demand."""
TINY_CLIP_MODEL_NAME = "vqff-tiny-clip"
"""A 3.4M-parameter CLIP (64-d embeddings, 32x32 input) that builds in ~0.1 s: for tests and offline demos."""
TINY_CLIP_CONFIG = BUNDLED_MODEL_CONFIG_DIR / f"{TINY_CLIP_MODEL_NAME}.json"
"""Path of the tiny CLIP's open_clip model config."""


class PromptTooLongError(InputError):
    """A prompt longer than the text encoder's context: its tokenizer would cut off the end without a word.

    ``index``, ``text``: which prompt; ``length``: its tokens, start and end included; ``context``: the most the
    encoder reads. Callers that word the error for their own users (``query --prompt``) read these."""

    def __init__(self, message: str, index: int = 0, text: str = "", length: int = 0, context: int = 0) -> None:
        super().__init__(message)
        self.index, self.text, self.length, self.context = index, text, length, context


_SPEC_TYPE = "open_clip"
# Longest slice of an underlying loading error that goes into our message (state-dict errors list every key).
_MAX_CAUSE_CHARS = 600


def _import_open_clip():
    try:
        import open_clip
    except ImportError as err:
        raise ImportError("OpenCLIPEncoder needs open_clip; install it with `pip install open_clip_torch`") from err
    return open_clip


@dataclass
class OpenCLIPEncoderConfig(FeatureEncoderConfig):
    """Configuration of an :class:`OpenCLIPEncoder`."""

    _target: type = field(default_factory=lambda: OpenCLIPEncoder)
    """Encoder class to instantiate."""
    model_name: str = "ViT-B-16"
    """open_clip architecture, e.g. ViT-B-16, or the name of a custom config (its JSON file name without .json)."""
    pretrained: str | None = "laion2b_s34b_b88k"
    """Weights: an open_clip pretrained tag (e.g. laion2b_s34b_b88k), a local checkpoint file, or None (random)."""
    model_config: Path | None = None
    """JSON config of a custom architecture, named <model_name>.json; not needed for open_clip's or bundled models."""
    init_seed: int = 0
    """Seed of the random init, so that every process rebuilds the same random weights (pretrained=None)."""
    precision: Literal["auto", "fp32", "fp16"] = "auto"
    """Weight precision: auto is fp16 on CUDA and fp32 elsewhere. Outputs are always float32."""

    @classmethod
    def from_spec(cls, spec: dict[str, Any]) -> "OpenCLIPEncoderConfig":
        """Config of the encoder described by ``spec`` (see :meth:`OpenCLIPEncoder.spec`)."""
        check_spec_keys(
            spec,
            _SPEC_TYPE,
            required=("model_name", "pretrained", "model_config", "init_seed"),
            optional=("precision",),
        )
        model_config = spec["model_config"]
        return cls(
            model_name=str(spec["model_name"]),
            pretrained=None if spec["pretrained"] is None else str(spec["pretrained"]),
            model_config=None if model_config is None else Path(model_config),
            init_seed=int(spec["init_seed"]),
            precision=spec.get("precision", "auto"),
        )


class OpenCLIPEncoder(FeatureEncoder):
    """An open_clip CLIP model: unit-norm image and text embeddings in one space.

    Args:
        config: which model and weights.
        device: where the model runs; outputs are returned there.

    Raises:
        ValueError: unknown model name or pretrained tag, a malformed model config, or a checkpoint that does not fit
            the model.
        FileNotFoundError: a checkpoint path or model config that does not exist.
        OfflineError: pretrained weights that could not be downloaded (e.g. offline); a RuntimeError.
    """

    config: OpenCLIPEncoderConfig

    def __init__(self, config: OpenCLIPEncoderConfig, device: str | torch.device = "cpu") -> None:
        open_clip = _import_open_clip()
        self.config = config
        self._device = torch.device(device)
        self._precision = _resolve_precision(config.precision, self._device)
        self._model_name = config.model_name if _is_hf_hub(config.model_name) else config.model_name.replace("/", "-")
        self._model_config_path = _register_model_config(open_clip, self._model_name, config.model_config)
        _check_model_name(open_clip, self._model_name)
        self._weights_kind, weights = _resolve_weights(open_clip, self._model_name, config.pretrained)
        self._checkpoint_path: Path | None = weights if self._weights_kind == "path" else None
        self._tag: str | None = weights if self._weights_kind == "tag" else None
        if self._tag is not None:
            _download_tag(open_clip, self._model_name, self._tag)

        # The random init draws from the CPU generator (open_clip builds on CPU, then moves): forking it keeps the
        # caller's RNG stream untouched and makes the weights a function of init_seed alone, on any device.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.init_seed)
            try:
                model, _, _ = open_clip.create_model_and_transforms(
                    self._model_name,
                    pretrained=None if weights is None else str(weights),
                    precision=self._precision,
                    device=self._device,
                )
            except torch.cuda.OutOfMemoryError:
                raise
            except Exception as err:
                if self._checkpoint_path is None:
                    raise
                raise ValueError(
                    f"checkpoint {self._checkpoint_path} does not fit open_clip model {self._model_name!r}: "
                    f"{_short(err)}. Check that model_name (and model_config) name the architecture the checkpoint "
                    "was trained with"
                ) from err
        model.eval().requires_grad_(False)
        self._model = model
        self._tokenizer = open_clip.get_tokenizer(self._model_name)

        preprocess_cfg = getattr(model.visual, "preprocess_cfg", {}) or {}
        size = getattr(model.visual, "image_size", None) or preprocess_cfg["size"]
        self._image_size: tuple[int, int] = (int(size), int(size)) if isinstance(size, int) else tuple(map(int, size))
        # preprocess_cfg carries the mean/std of the pretrained tag; it defaults to OPENAI_DATASET_MEAN/STD.
        mean = preprocess_cfg.get("mean", open_clip.constants.OPENAI_DATASET_MEAN)
        std = preprocess_cfg.get("std", open_clip.constants.OPENAI_DATASET_STD)
        self._mean = torch.tensor(mean, dtype=torch.float32, device=self._device).view(1, 3, 1, 1)
        self._std = torch.tensor(std, dtype=torch.float32, device=self._device).view(1, 3, 1, 1)
        self._input_dtype = open_clip.get_input_dtype(self._precision) or torch.float32
        model_cfg = open_clip.get_model_config(self._model_name)
        self._dim = int(model_cfg["embed_dim"]) if model_cfg else int(model.visual.output_dim)
        self._name: str | None = None

    @property
    def name(self) -> str:
        """``open_clip:<model>:<tag>``, ``open_clip:<model>:<file>@sha256:<digest>`` or
        ``open_clip:<model>:random-seed<n>``; a custom model_config adds ``@config-sha256:<digest>`` to the model."""
        if self._name is None:
            model = self._model_name
            if self._model_config_path is not None:
                model += f"@config-sha256:{file_sha256(self._model_config_path)}"
            if self._tag is not None:
                weights = self._tag
            elif self._checkpoint_path is not None:
                weights = f"{self._checkpoint_path.name}@sha256:{file_sha256(self._checkpoint_path)}"
            else:
                weights = f"random-seed{self.config.init_seed}"
            self._name = f"open_clip:{model}:{weights}"
        return self._name

    @property
    def dim(self) -> int:
        return self._dim

    @property
    def device(self) -> torch.device:
        return self._device

    @property
    def supports_text(self) -> bool:
        return True

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) the model takes; encode_image resizes its input to this."""
        return self._image_size

    @property
    def model(self) -> torch.nn.Module:
        """The underlying open_clip model (frozen, eval mode)."""
        return self._model

    @torch.no_grad()
    def encode_image(self, images: Float[Tensor, "B 3 H W"]) -> Float[Tensor, "B D"]:
        """Unit-norm float32 embeddings of RGB images in [0, 1].

        Images are resized (bicubic, antialiased) to :attr:`image_size` without keeping the aspect ratio: crop them
        square first where that matters. Then they are normalized with the model's mean/std (OpenAI's by default).
        """
        check_images(images)
        if images.shape[0] == 0:
            return torch.zeros(0, self._dim, device=self._device)
        x = images.to(device=self._device, dtype=torch.float32)
        if tuple(x.shape[-2:]) != self._image_size:
            x = F.interpolate(x, size=self._image_size, mode="bicubic", align_corners=False, antialias=True)
            x = x.clamp_(0.0, 1.0)  # bicubic overshoots; the PIL pipeline open_clip was trained with clips too
        x = (x - self._mean) / self._std
        features = self._model.encode_image(x.to(self._input_dtype))
        return F.normalize(features.float(), dim=-1)

    @property
    def context_length(self) -> int | None:
        """Tokens the text tower takes, start and end tokens included (77 for CLIP); None if unknown."""
        length = getattr(self._tokenizer, "context_length", None) or getattr(self._model, "context_length", None)
        return int(length) if length else None

    @torch.no_grad()
    def encode_text(self, texts: Sequence[str], truncate: bool = False) -> Float[Tensor, "P D"]:
        """Unit-norm float32 embeddings of text prompts.

        Args:
            texts: the prompts.
            truncate: embed only the first :attr:`context_length` tokens of longer prompts (open_clip's own
                behaviour); False refuses them, since the cut-off words would silently not count.

        Raises:
            ValueError: for a bare string, an empty list or an empty prompt.
            InputError: a prompt longer than the context length (without ``truncate``); a ValueError.
        """
        texts = check_texts(texts)
        if not truncate:
            self.check_prompt_lengths(texts)
        tokens = self._tokenizer(texts).to(self._device)
        features = self._model.encode_text(tokens)
        return F.normalize(features.float(), dim=-1)

    def check_prompt_lengths(self, texts: Sequence[str]) -> None:
        """Refuses prompts longer than :attr:`context_length`, which the tokenizer would cut off silently (counted
        with its own ``encode`` plus the start and end tokens; Hugging Face tokenizers are not counted).

        Raises:
            PromptTooLongError: the first prompt that is too long (an InputError).
        """
        context, encode = self.context_length, getattr(self._tokenizer, "encode", None)
        if context is None or encode is None:  # Hugging Face tokenizers (hf-hub models): not counted here
            return
        for i, text in enumerate(texts):
            length = len(encode(text)) + 2  # + start and end tokens
            if length > context:
                shown = text if len(text) <= 60 else text[:57] + "..."
                raise PromptTooLongError(
                    f"prompt {i} ({shown!r}) is {length} tokens long, longer than the {context} tokens the text "
                    f"encoder of {self._model_name} reads: its end would be cut off. Shorten it (or embed only its "
                    f"first {context - 2} tokens with encode_text(..., truncate=True))",
                    index=i,
                    text=text,
                    length=length,
                    context=context,
                )

    def spec(self) -> dict[str, Any]:
        """``{"type": "open_clip", "model_name", "pretrained" (tag, absolute path or None), "model_config" (absolute
        path or None), "init_seed", "precision", "dim"}``."""

        if self.config.pretrained == WORLD_CLIP_TAG:
            pretrained: str | None = WORLD_CLIP_TAG  # the shipped weights, wherever vqff_ns is installed
        elif self._checkpoint_path is not None:
            pretrained = str(self._checkpoint_path)
        else:
            pretrained = self._tag
        return {
            "type": _SPEC_TYPE,
            "model_name": self._model_name,
            "pretrained": pretrained,
            "model_config": None if self._model_config_path is None else str(self._model_config_path),
            "init_seed": int(self.config.init_seed),
            "precision": self.config.precision,
            "dim": self._dim,
        }


def world_clip_config(**overrides: Any) -> OpenCLIPEncoderConfig:
    """``OpenCLIPEncoderConfig`` of the shipped world CLIP (:mod:`vqff_ns.encoders.world_clip`): the tiny CLIP of the
    synthetic world, through the same local-checkpoint door as any open_clip model (``overrides`` replace fields)."""

    return OpenCLIPEncoderConfig(**{"model_name": WORLD_CLIP_MODEL_NAME, "pretrained": WORLD_CLIP_TAG, **overrides})


def _resolve_precision(precision: str, device: torch.device) -> str:
    if precision == "auto":
        return "fp16" if device.type == "cuda" else "fp32"
    if precision not in ("fp32", "fp16"):
        raise ValueError(f"precision must be 'auto', 'fp32' or 'fp16', got {precision!r}")
    return precision


def _is_hf_hub(model_name: str) -> bool:
    return model_name.startswith("hf-hub:")


def _bundled_model_names() -> list[str]:
    return sorted(path.stem for path in BUNDLED_MODEL_CONFIG_DIR.glob("*.json"))


def _register_model_config(open_clip, model_name: str, model_config: Path | None) -> Path | None:
    """Registers an explicit or bundled model config with open_clip; returns the explicit one's absolute path."""
    if model_config is not None:
        path = Path(model_config).expanduser().resolve()
        if not path.is_file():
            raise FileNotFoundError(f"open_clip model config {path} not found")
        if path.suffix != ".json":
            raise ValueError(f"open_clip model config {path} must be a .json file")
        if path.stem != model_name:
            raise ValueError(
                f"model config {path} registers the model name {path.stem!r} (its file name without .json), but "
                f"model_name is {model_name!r}; set model_name to {path.stem!r} or rename the file"
            )
        _add_model_config_file(open_clip, path)
        return path
    bundled = BUNDLED_MODEL_CONFIG_DIR / f"{model_name}.json"
    if bundled.is_file():
        _add_model_config_file(open_clip, bundled)
    return None


def _add_model_config_file(open_clip, path: Path) -> None:
    try:
        model_cfg = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"open_clip model config {path} is not valid JSON: {err}") from err
    missing = [key for key in ("embed_dim", "vision_cfg", "text_cfg") if key not in model_cfg]
    if missing:
        raise ValueError(f"open_clip model config {path} lacks {missing}; it needs embed_dim, vision_cfg and text_cfg")
    # add_model_config appends to a global search path and rescans it; do it only when this file is not what the
    # registry already holds under its name, so repeated builds do not grow the path.
    if open_clip.get_model_config(path.stem) != model_cfg:
        open_clip.add_model_config(path)


def _check_model_name(open_clip, model_name: str) -> None:
    if _is_hf_hub(model_name) or open_clip.get_model_config(model_name) is not None:
        return
    known = sorted(set(open_clip.list_models()) | set(_bundled_model_names()))
    by_lower = {name.lower(): name for name in known}
    matches = [by_lower[m] for m in difflib.get_close_matches(model_name.lower(), list(by_lower), n=5, cutoff=0.5)]
    suggestion = f"did you mean {', '.join(matches)}? " if matches else ""
    raise ValueError(
        f"unknown open_clip model {model_name!r}; {suggestion}For a custom architecture pass its JSON model config "
        "with model_config (--model-config on the command line), named <model_name>.json"
    )


def _resolve_weights(open_clip, model_name: str, pretrained: str | None) -> tuple[str, Any]:
    """Classifies ``pretrained`` as ("random", None), ("tag", tag) or ("path", absolute Path)."""
    if pretrained is None or str(pretrained).strip() == "":
        return "random", None

    # Weights shipped with vqff_ns (e.g. "vqff-world") are local checkpoints under a short name.
    pretrained = resolve_bundled_weights(model_name, str(pretrained))
    is_tag = bool(open_clip.get_pretrained_cfg(model_name, pretrained))
    if looks_like_path(pretrained) or (not is_tag and Path(pretrained).expanduser().is_file()):
        path = Path(pretrained).expanduser().resolve()
        if not path.is_file():
            raise FileNotFoundError(
                f"open_clip checkpoint file {path} not found; pass an open_clip pretrained tag such as "
                "laion2b_s34b_b88k, or a path to a local checkpoint"
            )
        return "path", path
    if not is_tag:
        tags = open_clip.list_pretrained_tags_by_model(model_name)
        available = f"known tags: {', '.join(tags)}" if tags else "open_clip has no pretrained weights for it"
        raise ValueError(
            f"unknown pretrained tag {pretrained!r} for open_clip model {model_name!r} ({available}); pass a known "
            "tag, a path to a local checkpoint file, or None for random weights"
        )
    return "tag", pretrained


def _download_tag(open_clip, model_name: str, tag: str) -> None:
    """Fetches a tag's weights into the cache (a no-op when cached), so a failure is reported as a download failure."""
    try:
        open_clip.download_pretrained(open_clip.get_pretrained_cfg(model_name, tag))
    except Exception as err:  # network stacks raise anything from OSError to HTTP errors
        raise OfflineError(
            f"the open_clip weights {model_name}/{tag} are not cached and could not be downloaded ({_short(err)}). "
            "Without internet, download open_clip_pytorch_model.bin elsewhere and pass that local file as the "
            f"weights (with model {model_name}): ns-train vqff-lerf --pipeline.datamanager.clip.pretrained PATH, "
            "ns-train vqff-langsplat pipeline.datamanager.teacher:regions "
            "--pipeline.datamanager.teacher.encoder.pretrained PATH, ns-vqff quantize (or synth) --clip-pretrained "
            "PATH; or copy a Hugging Face cache (~/.cache/huggingface) over and set HF_HUB_OFFLINE=1"
        ) from err


def _short(err: BaseException) -> str:
    text = f"{type(err).__name__}: {err}"
    return text if len(text) <= _MAX_CAUSE_CHARS else text[:_MAX_CAUSE_CHARS] + " ..."
