"""``--preset`` of ``ns-vqff quantize`` and ``export``: the quantizer flags default to the named preset's values,
each flag overriding one of them, and values the config refuses are reported by ``main()`` (one line, exit 2).

tyro takes defaults from default instances (``tyro.conf.subcommand(default=...)``) but has no flag that picks the
defaults of the others, so :func:`preset_in` reads ``--preset`` from the arguments first and ``parse_args`` hands
tyro the subcommands' default instances on that preset (:func:`on_preset`). tyro reports a check that fails while it
builds a config as a multi-line box, so :func:`checks_deferred` gives it a subclass whose checks wait for
:func:`checked`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Annotated, Any, Literal, get_type_hints

import torch
import tyro

from vqff_ns.errors import InputError
from vqff_ns.quantize.config import QUANTIZER_PRESETS, QuantizerConfig

PresetName = Literal["paper", "lossless"]
"""Names of :data:`vqff_ns.quantize.config.QUANTIZER_PRESETS`, as ``--preset`` takes them."""

DEFAULT_PRESET: PresetName = "lossless"
"""The preset of a command line that names none: the library's ``QuantizerConfig()``."""


def default_device() -> str:
    """The device of a command that names none: CUDA when available, else the CPU (the one place ns-vqff picks)."""
    return "cuda" if torch.cuda.is_available() else "cpu"


def preset_quantizer(preset: str = DEFAULT_PRESET) -> QuantizerConfig:
    """The settings of ``preset`` on :func:`default_device` (the quantizer of a command built in Python: lossless)."""
    return dataclasses.replace(QUANTIZER_PRESETS[preset], device=default_device())


def preset_in(args: Sequence[str]) -> str:
    """The value of ``--preset`` in ``args`` (:data:`DEFAULT_PRESET` without one; an unknown name is left to tyro to
    refuse)."""
    name = DEFAULT_PRESET
    for i, arg in enumerate(args):
        if arg == "--preset" and i + 1 < len(args):
            name = args[i + 1]
        elif arg.startswith("--preset="):
            name = arg.split("=", 1)[1]
    return name if name in QUANTIZER_PRESETS else DEFAULT_PRESET


def on_preset(cls: type, preset: str, **values: Any) -> Any:
    """A default instance for tyro of the config dataclass ``cls`` (``QuantizerConfig``, or one with a ``quantizer``
    field) on ``--preset preset``: its :func:`checks_deferred` class, the quantizer on the preset's values, the other
    fields from ``values`` (``tyro.MISSING`` for those the flags must give) or ``cls``'s defaults."""
    if cls is QuantizerConfig:
        quantizer = preset_quantizer(preset)
        values = {f.name: getattr(quantizer, f.name) for f in dataclasses.fields(quantizer)}
    else:
        values["quantizer"] = on_preset(QuantizerConfig, preset)
    return checks_deferred(cls)(**values)


def mark_parsed(command: Any, preset: str) -> Any:
    """Records on the parsed command's quantizer which preset its flags were parsed onto (for :func:`resolve_preset`;
    a command parsed by ``tyro.cli`` alone has none)."""
    for holder in (command, getattr(command, "config", None)):  # export: the quantizer of its ExportConfig
        if isinstance(getattr(holder, "quantizer", None), QuantizerConfig):
            holder.quantizer._built_from_preset = preset
    return command


def resolve_preset(preset: str, quantizer: QuantizerConfig) -> QuantizerConfig:
    """``quantizer`` as a command built in Python gets it: a preset other than the default replaces a quantizer left
    at the defaults; a parsed command's quantizer already holds the preset (:func:`mark_parsed`)."""
    if type(quantizer) is not QuantizerConfig:  # parsed from flags: built on the preset's values
        if preset != getattr(quantizer, "_built_from_preset", DEFAULT_PRESET):
            raise InputError(
                f"--preset {preset} was not applied to the quantizer flags: parse ns-vqff's arguments with "
                "vqff_ns.scripts.vqff.parse_args (it reads --preset before the other flags)"
            )
        return quantizer
    default = dataclasses.replace(QUANTIZER_PRESETS[DEFAULT_PRESET], device=quantizer.device)
    if preset != DEFAULT_PRESET and quantizer == default:
        return dataclasses.replace(QUANTIZER_PRESETS[preset], device=quantizer.device)
    if preset != DEFAULT_PRESET and quantizer != dataclasses.replace(
        QUANTIZER_PRESETS[preset], device=quantizer.device
    ):
        raise InputError(
            f"preset={preset!r} and a quantizer with other settings were both given: pass one of them (start from "
            f"dataclasses.replace(QUANTIZER_PRESETS[{preset!r}], ...) to change a preset)"
        )
    return quantizer


_DEFERRED: dict[type, type] = {}


def checks_deferred(cls: type) -> type:
    """A subclass of the config dataclass ``cls`` (and of its nested config fields) whose checks wait for
    :func:`checked`. Same fields, flags and help as ``cls``: nothing is re-typed."""
    if cls in _DEFERRED.values():
        return cls
    if cls not in _DEFERRED:
        hints = get_type_hints(cls, include_extras=True)
        nested = [
            (
                f.name,
                Annotated[hints[f.name], tyro.conf.arg(constructor=checks_deferred(hints[f.name]))],
                field_like(f),
            )
            for f in dataclasses.fields(cls)
            if isinstance(hints[f.name], type) and dataclasses.is_dataclass(hints[f.name])
        ]
        namespace = {"__post_init__": lambda self: None, "__doc__": cls.__doc__, "__module__": cls.__module__}
        _DEFERRED[cls] = dataclasses.make_dataclass(cls.__name__, nested, bases=(cls,), namespace=namespace)
    return _DEFERRED[cls]


def field_like(f: dataclasses.Field) -> dataclasses.Field:
    """A field with ``f``'s default (nested configs are built by a default_factory)."""
    if f.default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=f.default_factory)
    if f.default is not dataclasses.MISSING:
        return dataclasses.field(default=f.default)
    return dataclasses.field()


def checked(config: Any) -> Any:
    """The config dataclass built by tyro (:func:`checks_deferred`) as its real class, checks run; a real one as is."""
    cls = next((base for base, sub in _DEFERRED.items() if type(config) is sub), None)
    if cls is None:
        return config
    return cls(**{f.name: checked(getattr(config, f.name)) for f in dataclasses.fields(cls)})


PresetFlag = Annotated[
    PresetName,
    tyro.conf.arg(
        help="Quantizer settings the flags below start from: 'lossless' (the default: superpixels at the image's "
        "resolution, 2048, compactness 20, alpha 0.025, k-means|| seeding, and --split-fraction 0.5 where the images "
        "are at most twice the feature maps (none where finer): masks within 0.02 IoU of the uncompressed maps in the "
        "lossless benchmark) or 'paper' (the paper's exact settings and files: superpixels at the feature maps' "
        "resolution, 1024, compactness 5, alpha 0.05, k-means++, no splitting). A superpixel count left out is capped "
        "to the label maps' pixels (noted, and recorded in the file). Read before the other flags, which override "
        "single values of it."
    ),
]
"""``--preset`` as ``quantize`` and ``export`` take it (:func:`parse_args` applies it)."""

QuantizerFlags = Annotated[
    QuantizerConfig,
    tyro.conf.OmitArgPrefixes,
    tyro.conf.arg(
        constructor=checks_deferred(QuantizerConfig),
        help="Local and global quantization (defaults: the --preset's; --device: CUDA when available, else the CPU).",
    ),
]
"""``QuantizerConfig`` as ``quantize`` and ``export`` take it: one flag per field, without prefixes."""
