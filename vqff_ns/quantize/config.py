"""Settings of multistage vector quantization (:class:`QuantizerConfig`), its named presets and the record a file
keeps of them. The defaults are the 'lossless' preset; ``QUANTIZER_PRESETS['paper']`` keeps the paper's settings."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal

import numpy as np

from vqff_ns.devices import check_device
from vqff_ns.errors import InputError
from vqff_ns.quantize.kmeans import KMeansConfig
from vqff_ns.quantize.local import UpsampleWeights
from vqff_ns.quantize.superpixels import LabelResolution, SuperpixelConfig


@dataclass
class QuantizerConfig:
    """Local + global quantization settings. The defaults are the 'lossless' preset, the measured best of the lossless
    ablation (issue 18, ``benchmarks/lossless_benchmark.py``): superpixels at the image's resolution, 2048 of them
    (compactness 20), alpha 0.025 (the paper's codebook size for twice its superpixels), k-means|| seeding.
    ``QUANTIZER_PRESETS['paper']`` keeps the paper's exact settings (superpixels at the feature maps' resolution,
    1024 of them, compactness 5, alpha 0.05, k-means++) and its files byte for byte.

    A superpixel count, compactness or split fraction left at None takes its default for the label and feature maps
    at run time (:meth:`fitted`; the file records the values used): a default gives way to a frame too small for it
    (recorded in the file), a value given does not.
    Nested configs given whole keep their own defaults (``KMeansConfig()`` seeds with k-means++): start from a
    preset with ``dataclasses.replace`` to change one value of it."""

    superpixels: SuperpixelConfig = field(default_factory=SuperpixelConfig)
    """Superpixel partition of each frame (local quantization regions); its count and compactness default by label
    resolution (:data:`~vqff_ns.quantize.superpixels.DEFAULT_SUPERPIXELS`, ``DEFAULT_COMPACTNESS``)."""
    local_quantizer: Literal["superpixel", "patch"] = "superpixel"
    """'superpixel' (the method) or 'patch' (the paper's baseline: a regular grid)."""
    patch_size: int | None = None
    """Patch size for the 'patch' quantizer; None picks the size whose grid has about n_superpixels patches."""
    alpha: float = 0.025
    """Global codebook size as a fraction of the pooled local codebook size, K = ceil(alpha * |C_pooled|) (the
    paper: 0.05 with 1024 superpixels; the default 0.025 with 2048 gives the same codebook size)."""
    batch_size: int = 16
    """Consecutive frames pooled into one global quantization (B)."""
    codebook_size: int | None = None
    """Fixed K per batch and scale instead of ceil(alpha * pooled) (e.g. to compare quantizers at equal size)."""
    kmeans: KMeansConfig = field(default_factory=lambda: KMeansConfig(init="kmeans||"))
    """Spherical k-means settings (default: k-means|| seeding, the same masks and fidelity as the paper's k-means++
    in the lossless ablation, a quarter less quantization time on the CPU)."""
    device: str = "cpu"
    """Where local and global quantization run ('cpu', 'cuda', 'cuda:1', ...)."""
    label_resolution: LabelResolution = "image"
    """Where superpixels (label maps, masks) live: 'image' (default): at the RGB image's resolution (over
    ``label_downscale``) while the features stay at theirs, so masks follow object edges at full resolution (the
    label map is uint16 and shared by every scale); 'features': at the feature maps' resolution (the paper)."""
    label_downscale: int = 1
    """With label_resolution 'image': label maps at the image's resolution divided by this (2: half resolution)."""
    upsample_weights: UpsampleWeights = "area"
    """With label maps finer than the features: how each superpixel weighs the feature pixels it overlaps - 'area'
    (image pixels of the superpixel in each feature pixel, i.e. nearest upsampling) or 'bilinear' (the weights of
    bilinear upsampling of the features)."""
    deterministic: bool = True
    """On CUDA, local quantization sums with a matmul (the same file every run) rather than float atomics (bits
    differ run to run, so k-means ties can flip). CPU is deterministic either way and gives the same bytes."""

    def __post_init__(self) -> None:
        """Refuses settings that cannot work, before anything is written (never changes them quietly)."""
        if not _is_int(self.batch_size) or self.batch_size < 1:
            raise InputError(f"batch_size (--batch-size) must be an integer >= 1, got {self.batch_size!r}")
        if not 0 < self.alpha <= 1:  # also refuses NaN
            raise InputError(f"alpha (--alpha) must be in (0, 1], got {self.alpha!r}")
        if self.local_quantizer not in ("superpixel", "patch"):
            raise InputError(f"unknown local quantizer {self.local_quantizer!r}; use 'superpixel' or 'patch'")
        if self.codebook_size is not None and (not _is_int(self.codebook_size) or self.codebook_size < 1):
            raise InputError(f"codebook_size (--codebook-size) must be an integer >= 1, got {self.codebook_size!r}")
        if self.patch_size is not None and (not _is_int(self.patch_size) or self.patch_size < 1):
            raise InputError(
                f"patch_size (--patch-size) must be an integer >= 1 (or left out for about n-superpixels patches), "
                f"got {self.patch_size!r}"
            )
        if self.label_resolution not in ("features", "image"):
            raise InputError(f"unknown label_resolution {self.label_resolution!r}; use 'image' or 'features'")
        if not _is_int(self.label_downscale) or self.label_downscale < 1:
            raise InputError(f"label_downscale must be an integer >= 1, got {self.label_downscale!r}")
        if self.upsample_weights not in ("area", "bilinear"):
            raise InputError(f"unknown upsample_weights {self.upsample_weights!r}; use 'area' or 'bilinear'")
        check_device(self.device)

    def label_size(self, image_size: tuple[int, int], feature_size: tuple[int, int]) -> tuple[int, int]:
        """(H, W) of a frame's label map for an RGB image of ``image_size`` and feature maps of ``feature_size``:
        the feature maps' with label_resolution 'features' (and for the patch grid), else the image's over
        ``label_downscale`` (never coarser than the feature maps: an image smaller than them is refused)."""
        fh, fw = (int(v) for v in feature_size)
        if self.label_resolution == "features" or self.local_quantizer == "patch":
            return fh, fw  # the paper's patch baseline is a grid over the feature maps
        h, w = int(image_size[0]) // self.label_downscale, int(image_size[1]) // self.label_downscale
        if h < fh or w < fw:
            raise InputError(
                f"label_resolution 'image' needs an RGB image at least as large as the feature maps ({fh}x{fw}), got "
                f"{int(image_size[0])}x{int(image_size[1])} (over label_downscale {self.label_downscale}): pass the "
                "full-resolution image, or use label_resolution 'features'"
            )
        return h, w

    @property
    def superpixel_resolution(self) -> LabelResolution:
        """The resolution superpixels are computed at: the image's only for superpixels with label_resolution
        'image' (the patch grid is over the feature maps)."""
        return "image" if self.label_resolution == "image" and self.local_quantizer == "superpixel" else "features"

    def fitted(self, height: int, width: int, feature_size: tuple[int, int]) -> tuple[QuantizerConfig, dict[str, Any]]:
        """The settings used on (height, width) label maps (:meth:`label_size`) over feature maps of
        ``feature_size`` (h, w): the superpixel count, compactness and split fraction left at None take their
        defaults there (the count capped to the pixels; splitting on where the labels are at most 2x the features,
        :data:`~vqff_ns.quantize.superpixels.DEFAULT_SPLIT_FRACTION`), and a value given that cannot work is refused
        (:meth:`check_frame_size`). Also returns what a default gave way to, by setting (``{"n_superpixels":
        {"asked": None, "default": 2048, "used": 768, "label_size": [24, 32]}}``; empty when nothing did): what the
        file records as ``metadata["adapted_defaults"]``."""
        superpixels, adapted = self.superpixels.fitted(height, width, self.superpixel_resolution, feature_size)
        config = self if superpixels is self.superpixels else replace(self, superpixels=superpixels)
        config.check_frame_size(height, width)
        return config, adapted

    def check_frame_size(self, height: int, width: int) -> None:
        """Refuses settings that cannot work on (height, width) label maps (the feature maps', or the image's with
        label_resolution 'image'): more superpixels than pixels, a patch larger than the maps."""
        if self.local_quantizer == "superpixel":
            self.superpixels.check_frame_size(height, width)
        elif self.patch_size is not None and self.patch_size > max(height, width):
            raise InputError(
                f"--patch-size {self.patch_size} is larger than the {height}x{width} feature maps (one patch per "
                f"frame): use at most {max(height, width)}"
            )

    def to_dict(self) -> dict[str, Any]:
        """The settings as recorded in the file and hashed for ``--resume``. Settings added after the paper preset
        are left out while they keep the paper's behaviour, so a paper-preset file stays byte-identical to one made
        before they existed (:func:`quantizer_config_from_dict` reads a missing one as that value)."""
        data = asdict(self)
        for key, legacy in _LEGACY_VALUES.items():
            if data.get(key) == legacy:
                del data[key]
        for key, legacy in _LEGACY_SUPERPIXEL_VALUES.items():
            if data["superpixels"].get(key) == legacy:
                del data["superpixels"][key]
        if data["kmeans"]["init"] != "kmeans||":  # k-means||'s own settings, recorded where they are used
            for key in _KMEANS_PARALLEL_KEYS:
                del data["kmeans"][key]
        return data


_LEGACY_VALUES: dict[str, Any] = {
    "label_resolution": "features",
    "label_downscale": 1,
    "upsample_weights": "area",
    "deterministic": True,
}
"""QuantizerConfig fields newer than the paper preset, with the value that reproduces the files made before them."""
_LEGACY_SUPERPIXEL_VALUES: dict[str, Any] = {
    "feature_components": 0,
    "feature_weight": 10.0,
    "split_fraction": 0.0,
    "split_variance": 0.0,
}
_KMEANS_PARALLEL_KEYS = ("parallel_rounds", "parallel_oversampling")


def quantizer_config_from_dict(data: dict[str, Any] | None, device: str | None = None) -> QuantizerConfig:
    """The :class:`QuantizerConfig` a file recorded (``metadata['quantization']``, see :meth:`QuantizerConfig.to_dict`),
    on ``device`` (default: the recorded one); settings it does not record take the value files had before them (the
    paper's), not today's defaults. None or {}: the paper preset."""
    if not data:
        paper = QUANTIZER_PRESETS["paper"]
        return paper if device is None else replace(paper, device=device)
    data = dict(data)
    superpixels = {**_LEGACY_SUPERPIXEL_VALUES, **dict(data.pop("superpixels", {}) or {})}
    kmeans = dict(data.pop("kmeans", {}) or {})
    fields = {**_LEGACY_VALUES, **data}
    if device is not None:
        fields["device"] = device
    try:
        return QuantizerConfig(superpixels=SuperpixelConfig(**superpixels), kmeans=KMeansConfig(**kmeans), **fields)
    except TypeError as e:
        raise ValueError(f"the recorded quantization settings are not understood ({e})") from None


def _is_int(value: Any) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool)


def paper_preset(**changes: Any) -> QuantizerConfig:
    """The paper's exact settings: superpixels at the feature maps' resolution, 1024 of them (capped to a smaller
    map's pixels) at compactness 5, alpha 0.05, k-means++ with 30 Lloyd iterations; ``changes``: fields set otherwise
    (``paper_preset(superpixels=SuperpixelConfig(512))``: the paper's settings with 512 superpixels)."""
    return QuantizerConfig(**{"alpha": 0.05, "kmeans": KMeansConfig(), "label_resolution": "features", **changes})


QUANTIZER_PRESETS: dict[str, QuantizerConfig] = {
    "lossless": QuantizerConfig(),
    "paper": paper_preset(),
}
"""Named quantizer settings (copy one with ``dataclasses.replace`` before changing it). 'lossless' (the defaults):
superpixels at the image's resolution, 2048 at compactness 20, alpha 0.025, k-means|| seeding: masks within 0.02 IoU
of the uncompressed maps at the paper's codebook size on the CPU ablation (``benchmarks/lossless_benchmark.py``;
LERF's per-frame sizes, images at 4x the feature maps); 'paper': the paper's exact settings (:func:`paper_preset`),
which reproduce its files byte for byte."""
