"""Teacher-feature sources: for each training ray, the 2D feature the language field learns to render.

One interface, :class:`TeacherSource`, with ``sample(image_idx, pixel_coords, scales) -> [R, D]``; the model never
knows which source it was trained from. Three implementations:

- :class:`CLIPPyramidSource`: LERF's multi-scale CLIP tile pyramid (``vqff_ns.data.pyramid``); the scale of a ray
  is a tile side as a fraction of the image height (``scale_space == "image"``).
- :class:`PrecomputedFeatureSource`: per-image feature maps read from disk (``features_dir/<image stem>.npy``, float
  [M, h, w, D] or [h, w, D], the core's layout), e.g. the synthetic scene's ground truth or a user's own features.
  The M maps are labelled with scale values; a ray's scale is such a value and its target is interpolated between
  the two nearest stored scales (``scale_space == "world"``: the value itself conditions the field).
- :class:`DINOSource`: dense DINO features of every image (LERF's regularizing head); no scale.

Pixel coordinates are continuous (row, col): pixel (i, j) has its centre at (i + 0.5, j + 0.5). A feature map of
h x w cells spans its image, cell centres at ((i + 0.5) H / h, (j + 0.5) W / w).

Sources are built through the on-disk :class:`~vqff_ns.data.cache.FeatureCache` where they run an encoder.
"""

from __future__ import annotations

import abc
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from jaxtyping import Float, Int
from torch import Tensor

from vqff_ns.data.cache import FeatureCache, cache_key
from vqff_ns.data.pyramid import (
    CLIPPyramid,
    CLIPPyramidConfig,
    image_to_tensor,
    progress_bar,
    sample_grid_bilinear,
    scale_interpolation,
)
from vqff_ns.io import open_feature_map
from vqff_ns.quantize.local import normalize

ScaleSpace = Literal["image", "world", "none"]
"""What a source's scale values mean: a tile fraction of the image height ("image", converted to world units with
each sample's distance by the model), a value that conditions the field as is ("world"), or no scale ("none")."""


@dataclass(frozen=True)
class TeacherInfo:
    """What a model needs to know about a teacher before training: recorded in the dataset metadata."""

    dim: int
    """Feature channels D."""
    encoder_spec: dict[str, Any] | None
    """``FeatureEncoder.spec()`` of the encoder that made the features, None when unknown (foreign features)."""
    scale_space: ScaleSpace
    """Meaning of the scale values; see :data:`ScaleSpace`."""
    scale_range: tuple[float, float] | None
    """(lowest, highest) scale value a ray is given; None without scales."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "dim": self.dim,
            "encoder_spec": self.encoder_spec,
            "scale_space": self.scale_space,
            "scale_range": None if self.scale_range is None else list(self.scale_range),
        }


class TeacherSource(abc.ABC):
    """Targets of one feature kind for the training rays of a fixed list of images."""

    info: TeacherInfo

    @property
    def dim(self) -> int:
        return self.info.dim

    @abc.abstractmethod
    def sample(
        self,
        image_idx: Int[Tensor, " R"],
        pixel_coords: Float[Tensor, "R 2"],
        scales: Float[Tensor, " R"] | None = None,
    ) -> Float[Tensor, "R D"]:
        """float32 targets on the source's device for rays at continuous (row, col) pixel coordinates of images
        ``image_idx`` (indices into the image list the source was built for) and, where it has scales, ``scales``."""

    @abc.abstractmethod
    def to(self, device: str | torch.device) -> TeacherSource:
        """Moves the stored features to ``device``; returns self."""

    @property
    @abc.abstractmethod
    def device(self) -> torch.device:
        """Where the features are stored and :meth:`sample` returns its targets."""

    def random_scales(self, count: int, device: str | torch.device, generator=None) -> Float[Tensor, " R"]:
        """Scales drawn uniformly from ``info.scale_range`` (LERF: a uniform tile size between the smallest and the
        largest). Zeros for a source without scales."""
        if self.info.scale_range is None:
            return torch.zeros(count, device=device)
        lo, hi = self.info.scale_range
        return lo + (hi - lo) * torch.rand(count, device=device, generator=generator)


def _check_rays(image_idx: Tensor, pixel_coords: Tensor, num_images: int) -> None:
    if pixel_coords.ndim != 2 or pixel_coords.shape[1] != 2:
        raise ValueError(f"pixel_coords must be [R, 2] (row, col), got {tuple(pixel_coords.shape)}")
    if image_idx.shape != pixel_coords.shape[:1]:
        raise ValueError(f"image_idx must be [R={pixel_coords.shape[0]}], got {tuple(image_idx.shape)}")
    if len(image_idx):
        low, high = torch.stack(image_idx.aminmax()).tolist()  # one host sync for both bounds
        if low < 0 or high >= num_images:
            raise IndexError(f"image indices must be in [0, {num_images}), got {low} to {high}")


def _map_cells(pixel_coords: Tensor, image_sizes: Tensor, image_idx: Tensor, h: int, w: int) -> tuple[Tensor, Tensor]:
    """Fractional cell coordinates of an h x w map spanning each image, for continuous pixel coordinates."""
    sizes = image_sizes.to(pixel_coords.device)[image_idx.to(pixel_coords.device)].float()
    rows = pixel_coords[:, 0].float() * (h / sizes[:, 0]) - 0.5
    cols = pixel_coords[:, 1].float() * (w / sizes[:, 1]) - 0.5
    return rows, cols


# ----------------------------------------------------------------------------------------------------------------------
# CLIP pyramid
# ----------------------------------------------------------------------------------------------------------------------


class CLIPPyramidSource(TeacherSource):
    """LERF's CLIP tile pyramid as a teacher: unit-normalized interpolated tile embeddings.

    Args:
        pyramid: the built pyramid.
        encoder_spec: spec of the CLIP encoder that encoded it.
    """

    def __init__(self, pyramid: CLIPPyramid, encoder_spec: dict[str, Any]) -> None:
        self.pyramid = pyramid
        self.info = TeacherInfo(pyramid.dim, dict(encoder_spec), "image", pyramid.scale_range)

    def sample(self, image_idx, pixel_coords, scales=None):
        _check_rays(image_idx, pixel_coords, self.pyramid.num_images)
        if scales is None:
            raise ValueError("the CLIP pyramid needs a scale (tile fraction of the image height) per ray")
        return normalize(self.pyramid.sample(image_idx, pixel_coords, scales))

    def to(self, device):
        self.pyramid.to(device)
        return self

    @property
    def device(self):
        return self.pyramid.device

    @staticmethod
    def describe(encoder, pyramid_config: CLIPPyramidConfig) -> TeacherInfo:
        """The info of a pyramid that ``encoder`` would build, without building it."""
        fractions = pyramid_config.tile_fractions()
        return TeacherInfo(encoder.dim, encoder.spec(), "image", (float(fractions[0]), float(fractions[-1])))

    @classmethod
    def build(
        cls,
        images: Sequence[np.ndarray],
        encoder,
        pyramid_config: CLIPPyramidConfig,
        cache: FeatureCache | None,
        device: str | torch.device = "cpu",
        progress: bool = True,
    ) -> CLIPPyramidSource:
        """Loads the pyramid of ``images`` from ``cache`` or encodes it with ``encoder`` (and caches it).

        Args:
            images: uint8 [H, W, 3] training images, all of one size.
            encoder: a :class:`~vqff_ns.encoders.FeatureEncoder` with image embeddings (CLIP).
            pyramid_config: tile sizes and strides.
            cache: feature cache, None to always encode.
            device: where the pyramid is stored.
            progress: show a progress bar while encoding.
        """
        spec = encoder.spec()
        key = None
        if cache is not None:
            key = cache_key("clip-pyramid", images, {"spec": spec, "name": encoder.name}, pyramid_config.cache_dict())
            hit = cache.load(key)
            if hit is not None:
                tensors, meta = hit
                return cls(CLIPPyramid.from_state(tensors, meta["pyramid"], device=device), spec)
        pyramid = CLIPPyramid.build(images, encoder, pyramid_config, device=device, progress=progress)
        if cache is not None:
            tensors, meta = pyramid.state()
            cache.save(key, tensors, {"kind": "clip-pyramid", "encoder": spec, "pyramid": meta})
        return cls(pyramid, spec)


# ----------------------------------------------------------------------------------------------------------------------
# Precomputed feature maps
# ----------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _ScannedFeatures:
    paths: list[Path]
    shape: tuple[int, int, int, int]  # M, h, w, D
    scales: tuple[float, ...]


class PrecomputedFeatureSource(TeacherSource):
    """Per-image multi-scale feature maps read from disk, as unit-normalized targets.

    Args:
        features: float16 [N, M, h, w, D] maps, one per image and stored scale.
        scales: the M scale values, ascending.
        image_sizes: [N, 2] (H, W) in pixels of the images the rays are cast from.
        encoder_spec: spec of the encoder that made the features, when known (enables text queries later).
    """

    def __init__(
        self,
        features: Float[Tensor, "N M h w D"],
        scales: Sequence[float],
        image_sizes: Int[Tensor, "N 2"],
        encoder_spec: dict[str, Any] | None = None,
    ) -> None:
        if features.ndim != 5:
            raise ValueError(f"features must be [N, M, h, w, D], got {tuple(features.shape)}")
        if len(scales) != features.shape[1]:
            raise ValueError(f"{len(scales)} scale values for {features.shape[1]} stored scales")
        if tuple(image_sizes.shape) != (features.shape[0], 2):
            raise ValueError(f"image_sizes must be [N={features.shape[0]}, 2], got {tuple(image_sizes.shape)}")
        self.features = features
        self.scales = torch.tensor([float(s) for s in scales], dtype=torch.float32)
        self.image_sizes = image_sizes.long()
        self._on_device()
        self.info = TeacherInfo(int(features.shape[-1]), encoder_spec, "world", (float(scales[0]), float(scales[-1])))

    def sample(self, image_idx, pixel_coords, scales=None):
        n, m, h, w, d = self.features.shape
        _check_rays(image_idx, pixel_coords, n)
        device = self.features.device
        image_idx, pixel_coords = image_idx.to(device).long(), pixel_coords.to(device)
        if scales is None:
            scales = torch.full((len(image_idx),), float(self.scales[0]), device=device)
        rows, cols = _map_cells(pixel_coords, self._device_sizes, image_idx, h, w)
        lower, weight = scale_interpolation(self._device_scales, scales.to(device))
        flat = self.features.view(n * m, h, w, d)
        below = sample_grid_bilinear(flat, image_idx * m + lower, rows, cols)
        if m == 1:
            return normalize(below)
        above = sample_grid_bilinear(flat, image_idx * m + (lower + 1).clamp(max=m - 1), rows, cols)
        return normalize(torch.lerp(below, above, weight[:, None]))

    def to(self, device):
        self.features = self.features.to(device)
        self._on_device()
        return self

    def _on_device(self) -> None:
        # Copies beside the features of what every batch reads (the CPU originals are read as numbers).
        self._device_sizes = self.image_sizes.to(self.features.device)
        self._device_scales = self.scales.to(self.features.device)

    @property
    def device(self):
        return self.features.device

    @staticmethod
    def _scan(
        features_dir: Path,
        image_filenames: Sequence[Path],
        scales: Sequence[float] | None,
        scales_file: Path | None,
        encoder_spec: dict[str, Any] | None,
    ) -> _ScannedFeatures:
        features_dir = Path(features_dir)
        if not features_dir.is_dir():
            raise FileNotFoundError(
                f"features directory {features_dir} not found; it must hold one <image stem>.npy per training image "
                "(set --pipeline.datamanager.features-dir)"
            )
        paths = [features_dir / f"{Path(name).stem}.npy" for name in image_filenames]
        missing = [p for p in paths if not p.is_file()]
        if missing:
            raise FileNotFoundError(
                f"{len(missing)} of {len(paths)} training images have no feature file in {features_dir} "
                f"(e.g. {missing[0].name}); feature files must be named <image stem>.npy"
            )
        shape = None
        for path in paths:
            arr = open_feature_map(path)
            if shape is None:
                shape = arr.shape
            elif arr.shape != shape:
                raise ValueError(
                    f"{path}: feature shape {arr.shape} differs from {paths[0].name}'s {shape}; every frame needs "
                    "the same [M, h, w, D]"
                )
        assert shape is not None
        m, _, _, d = shape
        scales = _resolve_scales(scales, scales_file, m, features_dir)
        if encoder_spec is not None and "dim" in encoder_spec and int(encoder_spec["dim"]) != d:
            raise ValueError(
                f"the features in {features_dir} have dimension {d}, but their encoder spec says dim="
                f"{encoder_spec['dim']}; pass the spec of the encoder that made these features"
            )
        return _ScannedFeatures(paths, shape, scales)

    @classmethod
    def describe(
        cls,
        features_dir: Path,
        image_filenames: Sequence[Path],
        scales: Sequence[float] | None = None,
        scales_file: Path | None = None,
        encoder_spec: dict[str, Any] | None = None,
    ) -> TeacherInfo:
        """Validates the feature files (headers only) and returns their info without loading them."""
        scanned = cls._scan(features_dir, image_filenames, scales, scales_file, encoder_spec)
        return TeacherInfo(scanned.shape[-1], encoder_spec, "world", (scanned.scales[0], scanned.scales[-1]))

    @classmethod
    def from_directory(
        cls,
        features_dir: Path,
        image_filenames: Sequence[Path],
        image_sizes: Int[Tensor, "N 2"],
        scales: Sequence[float] | None = None,
        scales_file: Path | None = None,
        encoder_spec: dict[str, Any] | None = None,
        device: str | torch.device = "cpu",
        max_gb: float = 16.0,
    ) -> PrecomputedFeatureSource:
        """Reads ``features_dir/<stem>.npy`` for every image into one float16 tensor on ``device``.

        Args:
            features_dir: the feature files.
            image_filenames: training images, in dataset order (only their stems are used).
            image_sizes: [N, 2] (H, W) of those images as loaded for training.
            scales: the scale value of each of the M stored maps, ascending; None to read them from
                ``scales_file`` (a JSON with a "scales" list, like the synthetic scene's scene.json), or 0 when M = 1.
            scales_file: see ``scales``.
            encoder_spec: spec of the encoder that made the features, if known; its dim must match.
            device: where the features are kept.
            max_gb: refuse (with a hint) to hold more than this many GB of float16 features.

        Raises:
            FileNotFoundError: missing directory or files.
            ValueError: files of differing shapes, non-float data, a wrong dimension, or missing scale values.
        """
        scanned = cls._scan(features_dir, image_filenames, scales, scales_file, encoder_spec)
        m, h, w, d = scanned.shape
        n = len(scanned.paths)
        gb = n * m * h * w * d * 2 / 1e9
        if gb > max_gb:
            raise ValueError(
                f"the precomputed features take {gb:.1f} GB as float16 ({n} frames x {m} scales x {h}x{w} x {d}), "
                f"more than max_gb={max_gb}; downsample the maps or raise --pipeline.datamanager.teacher-max-gb"
            )
        features = torch.empty(n, m, h, w, d, dtype=torch.float16, device=device)
        for i, path in enumerate(scanned.paths):
            features[i] = torch.from_numpy(np.array(open_feature_map(path), dtype=np.float16)).to(device)
        return cls(features, scanned.scales, torch.as_tensor(image_sizes).long(), encoder_spec)


def _resolve_scales(
    scales: Sequence[float] | None, scales_file: Path | None, num_scales: int, features_dir: Path
) -> tuple[float, ...]:
    source = "feature_scales"
    if scales is None and scales_file is not None and Path(scales_file).is_file():
        data = json.loads(Path(scales_file).read_text())
        if "scales" in data:
            scales, source = data["scales"], str(scales_file)
    if scales is None:
        if num_scales == 1:
            return (0.0,)
        raise ValueError(
            f"the feature maps in {features_dir} hold {num_scales} scales but their scale values are unknown; pass "
            "them with --pipeline.datamanager.feature-scales (one value per stored map, ascending)"
        )
    scales = tuple(float(s) for s in scales)
    if len(scales) != num_scales:
        raise ValueError(f"{source} has {len(scales)} values but the feature maps hold {num_scales} scales")
    if any(b <= a for a, b in zip(scales[:-1], scales[1:], strict=True)):
        raise ValueError(f"scale values must be strictly ascending, got {list(scales)} (from {source})")
    return scales


# ----------------------------------------------------------------------------------------------------------------------
# DINO
# ----------------------------------------------------------------------------------------------------------------------


class DINOSource(TeacherSource):
    """Dense DINO features of every training image, bilinearly interpolated at the rays' pixels (raw, as LERF).

    Args:
        maps: float16 [N, h, w, D] feature maps.
        image_sizes: [N, 2] (H, W) of the training images.
        encoder_spec: spec of the DINO encoder.
    """

    def __init__(self, maps: Float[Tensor, "N h w D"], image_sizes: Int[Tensor, "N 2"], encoder_spec: dict) -> None:
        if maps.ndim != 4:
            raise ValueError(f"DINO maps must be [N, h, w, D], got {tuple(maps.shape)}")
        self.maps = maps
        self.image_sizes = image_sizes.long()
        self._device_sizes = self.image_sizes.to(maps.device)
        self.info = TeacherInfo(int(maps.shape[-1]), dict(encoder_spec), "none", None)

    def sample(self, image_idx, pixel_coords, scales=None):
        n, h, w, _ = self.maps.shape
        _check_rays(image_idx, pixel_coords, n)
        device = self.maps.device
        image_idx, pixel_coords = image_idx.to(device).long(), pixel_coords.to(device)
        rows, cols = _map_cells(pixel_coords, self._device_sizes, image_idx, h, w)
        return sample_grid_bilinear(self.maps, image_idx, rows, cols)

    def to(self, device):
        self.maps = self.maps.to(device)
        self._device_sizes = self.image_sizes.to(self.maps.device)
        return self

    @property
    def device(self):
        return self.maps.device

    @staticmethod
    def describe(encoder) -> TeacherInfo:
        return TeacherInfo(encoder.dim, encoder.spec(), "none", None)

    @classmethod
    @torch.no_grad()
    def build(
        cls,
        images: Sequence[np.ndarray],
        encoder,
        cache: FeatureCache | None,
        device: str | torch.device = "cpu",
        progress: bool = True,
    ) -> DINOSource:
        """Loads the DINO maps of ``images`` from ``cache`` or computes them with ``encoder`` (a DINOEncoder)."""
        if not images:
            raise ValueError("cannot compute DINO features without images")
        spec = encoder.spec()
        image_sizes = torch.tensor([np.shape(image)[:2] for image in images], dtype=torch.long)
        key = None
        if cache is not None:
            key = cache_key("dino", images, {"spec": spec, "name": encoder.name}, {})
            hit = cache.load(key)
            if hit is not None:
                return cls(hit[0]["maps"].to(device), image_sizes, spec)
        sizes = {tuple(np.shape(image)[:2]) for image in images}
        if len(sizes) != 1:
            raise ValueError(f"DINO features need images of one size, got sizes {sorted(sizes)[:4]}")
        h, w = encoder.feature_map_size(*sizes.pop())
        maps = torch.empty(len(images), h, w, encoder.dim, dtype=torch.float16, device=device)
        with progress_bar(progress, len(images), f"DINO features ({len(images)} images)") as advance:
            for i, image in enumerate(images):
                maps[i] = encoder.encode_image_dense(image_to_tensor(image).to(encoder.device))[0].to(
                    device=device, dtype=torch.float16
                )
                advance()
        if cache is not None:
            cache.save(key, {"maps": maps}, {"kind": "dino", "encoder": spec})
        return cls(maps, image_sizes, spec)
