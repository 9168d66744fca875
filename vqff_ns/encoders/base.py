"""The feature-encoder interface: 2D foundation models whose features VQ-FF lifts into 3D.

An encoder maps images (and, for vision-language models, text prompts) to one shared embedding space. Its
``spec()`` is a small JSON-serializable dict from which :func:`build_encoder_from_spec` rebuilds the same encoder
(same architecture, same weights) in another process, e.g. to embed text queries against an exported field.

Importing this module is cheap: open_clip and timm are imported only when an encoder is built.
"""

import abc
import hashlib
import importlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from jaxtyping import Float
from nerfstudio.configs.base_config import InstantiateConfig
from torch import Tensor

# spec["type"] -> (module, config class). Resolved lazily so that this module never imports an encoder backend.
_SPEC_TYPES: dict[str, tuple[str, str]] = {
    "open_clip": ("vqff_ns.encoders.openclip", "OpenCLIPEncoderConfig"),
    "dino": ("vqff_ns.encoders.dino", "DINOEncoderConfig"),
}

# Tolerance of the [0, 1] range check on input images (resampling can overshoot by a hair).
_RANGE_TOLERANCE = 1e-3

# File endings that mark a weights argument as a local checkpoint path rather than a registry tag.
_CHECKPOINT_SUFFIXES = (".pt", ".pth", ".bin", ".safetensors", ".ckpt")


@dataclass
class FeatureEncoderConfig(InstantiateConfig):
    """Common base of feature-encoder configs; ``setup(device=...)`` returns a :class:`FeatureEncoder`."""

    _target: type = field(default_factory=lambda: FeatureEncoder)
    """Encoder class to instantiate."""


class FeatureEncoder(abc.ABC):
    """A frozen 2D feature extractor that embeds images (and optionally text) in one space of ``dim`` channels.

    Encoders run without gradients and return float32 tensors on the encoder's device, whatever the input device.
    """

    @property
    @abc.abstractmethod
    def name(self) -> str:
        """Stable identifier of the model and its weights, e.g. ``open_clip:ViT-B-16:laion2b_s34b_b88k``.

        Preprocessing settings are not part of it; key caches on ``spec()``, which has everything.
        """

    @property
    @abc.abstractmethod
    def dim(self) -> int:
        """Number of feature channels D."""

    @property
    @abc.abstractmethod
    def device(self) -> torch.device:
        """Device the model runs on; outputs are returned there."""

    @property
    def supports_text(self) -> bool:
        """Whether :meth:`encode_text` is available (vision-language encoders only)."""
        return False

    @abc.abstractmethod
    def encode_image(self, images: Float[Tensor, "B 3 H W"]) -> Float[Tensor, "B D"]:
        """Embeds RGB images with values in [0, 1] (any size: resized internally) into unit-norm vectors."""

    def encode_text(self, texts: Sequence[str]) -> Float[Tensor, "P D"]:
        """Embeds text prompts into unit-norm vectors in the image embedding space."""
        raise NotImplementedError(
            f"{type(self).__name__} ({self.name}) is an image-only encoder and cannot embed text; "
            "use a vision-language encoder such as OpenCLIPEncoder for text queries"
        )

    @abc.abstractmethod
    def spec(self) -> dict[str, Any]:
        """JSON-serializable description with a ``"type"`` key, enough for :func:`build_encoder_from_spec`."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, dim={self.dim}, device={str(self.device)!r})"


def build_encoder_from_spec(spec: Mapping[str, Any], device: str | torch.device = "cpu") -> FeatureEncoder:
    """Rebuilds the encoder described by ``spec`` (the output of :meth:`FeatureEncoder.spec`) on ``device``.

    Raises:
        ValueError: for an unknown ``"type"``, missing or unknown keys, or a rebuilt ``dim`` that differs from
            the spec's.
    """
    if not isinstance(spec, Mapping):
        raise ValueError(f"an encoder spec must be a dict, got {type(spec).__name__}")
    if "type" not in spec:
        raise ValueError(f"encoder spec has no 'type' key (known types: {', '.join(sorted(_SPEC_TYPES))}): {spec}")
    spec_type = spec["type"]
    if spec_type not in _SPEC_TYPES:
        raise ValueError(f"unknown encoder spec type {spec_type!r}; known types: {', '.join(sorted(_SPEC_TYPES))}")
    module_name, config_name = _SPEC_TYPES[spec_type]
    config_cls = getattr(importlib.import_module(module_name), config_name)
    encoder = config_cls.from_spec(spec).setup(device=device)
    if "dim" in spec and int(spec["dim"]) != encoder.dim:
        raise ValueError(
            f"encoder spec says dim={spec['dim']} but the rebuilt encoder {encoder.name} has dim={encoder.dim}; "
            "the model config or checkpoint changed since the spec was written"
        )
    return encoder


def check_spec_keys(spec: Mapping[str, Any], spec_type: str, required: Iterable[str], optional: Iterable[str]) -> None:
    """Raises ValueError if ``spec`` is not of ``spec_type`` or lacks a required key or has an unknown one."""
    if spec.get("type") != spec_type:
        raise ValueError(f"expected an encoder spec of type {spec_type!r}, got type {spec.get('type')!r}")
    required, optional = set(required), set(optional)
    missing = sorted(required - set(spec))
    if missing:
        raise ValueError(f"{spec_type!r} encoder spec is missing key(s) {missing}: {dict(spec)}")
    unknown = sorted(set(spec) - required - optional - {"type", "dim"})
    if unknown:
        raise ValueError(
            f"{spec_type!r} encoder spec has unknown key(s) {unknown} (written by a newer vqff_ns?); "
            f"known keys: {sorted(required | optional | {'type', 'dim'})}"
        )


def check_images(images: Tensor) -> None:
    """Raises ValueError unless ``images`` is a float [B, 3, H, W] tensor with values in [0, 1]."""
    if not isinstance(images, Tensor):
        raise ValueError(f"images must be a torch.Tensor of shape [B, 3, H, W], got {type(images).__name__}")
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"images must have shape [B, 3, H, W] (RGB, channels first), got {tuple(images.shape)}")
    if not images.is_floating_point():
        raise ValueError(f"images must be floating point in [0, 1], got dtype {images.dtype} (divide uint8 by 255)")
    if images.shape[2] == 0 or images.shape[3] == 0:
        raise ValueError(f"images must be non-empty, got shape {tuple(images.shape)}")
    if images.numel() > 0:
        lo, hi = images.aminmax()
        if lo < -_RANGE_TOLERANCE or hi > 1 + _RANGE_TOLERANCE:
            raise ValueError(f"images must have values in [0, 1], got range [{lo.item():.3g}, {hi.item():.3g}]")


def check_texts(texts: Sequence[str]) -> list[str]:
    """Returns ``texts`` as a list; raises ValueError for a bare string, an empty list or an empty prompt."""
    if isinstance(texts, str):
        raise ValueError(f"texts must be a sequence of strings, got the single string {texts!r}; wrap it in a list")
    texts = list(texts)
    if not texts:
        raise ValueError("texts is empty; pass at least one prompt")
    for i, text in enumerate(texts):
        if not isinstance(text, str):
            raise ValueError(f"texts[{i}] must be a string, got {type(text).__name__}")
        if not text.strip():
            raise ValueError(f"texts[{i}] is an empty prompt; every prompt needs some text")
    return texts


def file_sha256(path: Path, length: int = 12) -> str:
    """First ``length`` hex digits of the SHA-256 of a file: identifies weights by content, not by location."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()[:length]


def looks_like_path(value: str) -> bool:
    """Whether a weights argument names a file rather than a registry tag."""
    return "/" in value or "\\" in value or value.startswith("~") or value.endswith(_CHECKPOINT_SUFFIXES)
