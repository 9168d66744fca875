"""Region-level CLIP teacher features at 3 semantic levels (LangSplat): masks, one CLIP embedding per region.

Per image, a mask generator partitions the pixels at three granularities, *subpart*, *part* and *whole* (levels 0,
1, 2, finest first). Each region's bounding-box crop, with the pixels outside the region blacked out and padded to
a square (LangSplat's ``get_seg_img`` + ``pad_img``), is embedded with the OpenCLIP image encoder, and every pixel of
the region takes that embedding. Stored compactly as :class:`RegionMaps`: an index map per level into a table of
region embeddings, never as dense [3, H, W, D] maps.

Mask generators:

- :class:`SuperpixelHierarchyMaskGenerator` (built in, no weights): SLIC superpixels at three segment counts, made
  to nest: each region of a level is the union of the finer level's regions it takes by majority vote.
- :class:`SAMMaskGenerator`: Segment Anything (``segment_anything`` package and a local checkpoint). A grid of
  point prompts, SAM's three multimask outputs per point sorted by area into subpart / part / whole, filtered by
  predicted IoU and stability, box-NMS per level, then painted largest first so every pixel keeps the smallest mask
  that covers it (LangSplat's ``mask2segmap``).

Results are cached on disk (:class:`~vqff_ns.data.cache.FeatureCache`), keyed by the image bytes, the encoder's spec
and name (which carries a local checkpoint's checksum) and the generator's config.
"""

from __future__ import annotations

import abc
import importlib.util
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from jaxtyping import Float, Int, UInt8
from nerfstudio.configs.base_config import InstantiateConfig
from numpy import ndarray
from torch import Tensor

from vqff_ns.data.cache import FeatureCache, cache_key
from vqff_ns.encoders.base import FeatureEncoder, file_sha256
from vqff_ns.encoders.openclip import OpenCLIPEncoderConfig
from vqff_ns.quantize.superpixels import SuperpixelBackend, SuperpixelConfig, compute_superpixels, relabel_contiguous

SEMANTIC_LEVELS: tuple[str, str, str] = ("subpart", "part", "whole")
"""LangSplat's three semantic levels, finest first; level i of every map and model is SEMANTIC_LEVELS[i]."""

CACHE_KIND = "langsplat-regions"
"""Kind under which region features are cached (part of the cache key)."""

_REGION_FORMAT = 1  # bump when the crop/encode recipe changes: part of the cache key


@dataclass
class RegionMaps:
    """Teacher maps of one image: per level, the table row each pixel takes (-1: no region).

    Attributes:
        index: int32 (or int16, see :meth:`compact`) [L, H, W], rows of ``table``; each level's regions take
            consecutive rows, subpart first.
        table: [R, D] unit region embeddings (float16 when cached).
    """

    index: Int[Tensor, "L H W"]
    table: Float[Tensor, "R D"]

    def __post_init__(self) -> None:
        if self.index.ndim != 3:
            raise ValueError(f"index must be [L, H, W], got {tuple(self.index.shape)}")
        if self.table.ndim != 2:
            raise ValueError(f"table must be [R, D], got {tuple(self.table.shape)}")

    @property
    def num_levels(self) -> int:
        return int(self.index.shape[0])

    @property
    def dim(self) -> int:
        return int(self.table.shape[1])

    def dense(self, level: int) -> Float[Tensor, "H W D"]:
        """The per-pixel embedding map of ``level`` (zeros where no region), for inspection and tests."""
        index = self.index[level].long()
        out = self.table[index.clamp_min(0)].float()
        return out * (index >= 0)[..., None]

    def to(self, device: str | torch.device) -> RegionMaps:
        return RegionMaps(self.index.to(device), self.table.to(device))

    def compact(self) -> RegionMaps:
        """The same maps with an int16 index when the table has fewer than 2**15 rows (half the memory)."""
        if self.table.shape[0] < 2**15 and self.index.dtype != torch.int16:
            return RegionMaps(self.index.to(torch.int16), self.table)
        return self


# ----------------------------------------------------------------------------------------------------------------------
# Mask generators
# ----------------------------------------------------------------------------------------------------------------------


class MaskGenerator(abc.ABC):
    """Partitions an image at the three semantic levels."""

    @abc.abstractmethod
    def generate(self, image: UInt8[ndarray, "H W 3"]) -> Int[ndarray, "3 H W"]:
        """int32 labels per level, contiguous ``0..R_l-1`` per level, -1 for pixels no region covers."""

    @abc.abstractmethod
    def spec(self) -> dict[str, Any]:
        """JSON-serializable settings that change the masks (part of the cache key)."""


@dataclass
class SuperpixelHierarchyMaskGeneratorConfig(InstantiateConfig):
    """A weight-free stand-in for SAM: nested SLIC superpixels at three granularities."""

    _target: type = field(default_factory=lambda: SuperpixelHierarchyMaskGenerator)
    """Generator class to instantiate."""
    segments: tuple[int, int, int] = (128, 32, 8)
    """SLIC segment counts of the subpart, part and whole levels (decreasing)."""
    compactness: float = 10.0
    """SLIC compactness: higher gives rounder regions, lower follows colour edges more."""
    backend: SuperpixelBackend = "auto"
    """SLIC implementation: 'skimage', 'fast-slic' (optional, faster) or 'auto'."""
    max_side: int = 512
    """Images are segmented at most this many pixels on their longer side; labels are upsampled (nearest)."""


class SuperpixelHierarchyMaskGenerator(MaskGenerator):
    """SLIC at ``segments[0] > segments[1] > segments[2]``, each coarser partition nested into the finer one.

    Level l > 0: every region of level l - 1 takes the level-l SLIC segment that covers most of its pixels, so a
    level-l region is a union of level-(l-1) regions (a true hierarchy) that follows the coarse SLIC boundaries.
    Every pixel is covered at every level.
    """

    def __init__(self, config: SuperpixelHierarchyMaskGeneratorConfig) -> None:
        segments = tuple(int(s) for s in config.segments)
        if len(segments) != 3 or any(s < 1 for s in segments):
            raise ValueError(f"segments must be three positive counts (subpart, part, whole), got {config.segments}")
        if not segments[0] >= segments[1] >= segments[2]:
            raise ValueError(f"segments must be decreasing from subpart to whole, got {segments}")
        if config.max_side < 8:
            raise ValueError(f"max_side must be >= 8, got {config.max_side}")
        self.config = config
        self.segments = segments

    def spec(self) -> dict[str, Any]:
        c = self.config
        backend = c.backend
        if backend == "auto":  # the key names the implementation that runs: their labels differ
            backend = "fast-slic" if importlib.util.find_spec("fast_slic") is not None else "skimage"
        return {
            "type": "superpixel-hierarchy",
            "segments": list(self.segments),
            "compactness": c.compactness,
            "backend": backend,
            "max_side": c.max_side,
        }

    def generate(self, image: UInt8[ndarray, "H W 3"]) -> Int[ndarray, "3 H W"]:
        image = _check_image(image)
        h, w = image.shape[:2]
        factor = min(1.0, self.config.max_side / max(h, w))
        size = (max(1, round(h * factor)), max(1, round(w * factor)))
        levels: list[ndarray] = []
        for count in self.segments:
            labels, n = compute_superpixels(
                image, SuperpixelConfig(count, self.config.compactness, self.config.backend), size=size
            )
            if levels:
                finer = levels[-1]
                n_finer = int(finer.max()) + 1
                votes = np.bincount((finer.astype(np.int64) * n + labels).ravel(), minlength=n_finer * n)
                labels, _ = relabel_contiguous(votes.reshape(n_finer, n).argmax(axis=1)[finer])
            levels.append(labels.astype(np.int32))
        stacked = np.stack(levels)
        if size != (h, w):
            rows = (np.arange(h) * size[0] // h)[:, None]
            cols = (np.arange(w) * size[1] // w)[None, :]
            stacked = stacked[:, rows, cols]
        return np.ascontiguousarray(stacked, dtype=np.int32)


@dataclass
class SAMMaskGeneratorConfig(InstantiateConfig):
    """Segment Anything masks at three levels (needs ``pip install segment-anything`` and a local checkpoint)."""

    _target: type = field(default_factory=lambda: SAMMaskGenerator)
    """Generator class to instantiate."""
    checkpoint: Path | None = None
    """SAM checkpoint file, e.g. sam_vit_h_4b8939.pth (from the segment-anything README)."""
    model_type: Literal["vit_h", "vit_l", "vit_b"] = "vit_h"
    """SAM architecture of the checkpoint."""
    points_per_side: int = 32
    """Point prompts on a points_per_side x points_per_side grid (LangSplat: 32)."""
    points_per_batch: int = 64
    """Point prompts per SAM decoder call."""
    pred_iou_thresh: float = 0.7
    """Keep masks whose predicted IoU is at least this (LangSplat: 0.7)."""
    stability_score_thresh: float = 0.85
    """Keep masks whose stability score (IoU of the mask at logit +-1) is at least this (LangSplat: 0.85)."""
    box_nms_thresh: float = 0.7
    """Box IoU above which a lower-scoring mask of the same level is dropped."""
    min_mask_area: int = 100
    """Masks of fewer pixels are dropped (LangSplat: 100)."""
    device: str | None = None
    """Device of SAM; None: the datamanager's device."""


class SAMMaskGenerator(MaskGenerator):
    """SAM masks sorted into subpart / part / whole; see the module docstring.

    Raises:
        ImportError: when ``segment_anything`` is not installed (with the install command).
        FileNotFoundError: when no checkpoint is given or the file does not exist.
    """

    def __init__(self, config: SAMMaskGeneratorConfig, device: str | torch.device = "cpu") -> None:
        if config.checkpoint is None:
            raise FileNotFoundError(
                "the SAM mask generator needs a local checkpoint: download e.g. sam_vit_h_4b8939.pth (see "
                "https://github.com/facebookresearch/segment-anything#model-checkpoints) and pass it with "
                "--pipeline.datamanager.teacher.mask-generator.checkpoint, or use the built-in superpixel generator"
            )
        checkpoint = Path(config.checkpoint).expanduser()
        if not checkpoint.is_file():
            raise FileNotFoundError(
                f"SAM checkpoint {checkpoint} not found; pass the path of a downloaded checkpoint "
                f"(model_type {config.model_type!r} needs sam_{config.model_type}_*.pth)"
            )
        try:
            import segment_anything
        except ImportError as err:
            raise ImportError(
                "the SAM mask generator needs the segment_anything package: pip install "
                "git+https://github.com/facebookresearch/segment-anything.git (or `pip install segment-anything`), "
                "or use the built-in superpixel generator"
            ) from err
        for name, value in (("points_per_side", config.points_per_side), ("points_per_batch", config.points_per_batch)):
            if value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        self.config = config
        self.checkpoint = checkpoint.resolve()
        self.device = torch.device(config.device or device)
        sam = segment_anything.sam_model_registry[config.model_type](checkpoint=str(self.checkpoint))
        self._predictor = segment_anything.SamPredictor(sam.to(self.device).eval())
        self._checksum: str | None = None

    def spec(self) -> dict[str, Any]:
        if self._checksum is None:
            self._checksum = file_sha256(self.checkpoint)
        c = self.config
        return {
            "type": "sam",
            "checkpoint_sha256": self._checksum,
            "model_type": c.model_type,
            "points_per_side": c.points_per_side,
            "pred_iou_thresh": c.pred_iou_thresh,
            "stability_score_thresh": c.stability_score_thresh,
            "box_nms_thresh": c.box_nms_thresh,
            "min_mask_area": c.min_mask_area,
        }

    @torch.no_grad()
    def generate(self, image: UInt8[ndarray, "H W 3"]) -> Int[ndarray, "3 H W"]:
        image = _check_image(image)
        h, w = image.shape[:2]
        c = self.config
        predictor = self._predictor
        predictor.set_image(image)
        n = c.points_per_side
        offsets = (np.arange(n) + 0.5) / n
        points = np.stack(np.meshgrid(offsets * w, offsets * h), axis=-1).reshape(-1, 2)  # (x, y) pixels
        masks_per_level: list[list[Tensor]] = [[], [], []]
        scores_per_level: list[list[Tensor]] = [[], [], []]
        for start in range(0, len(points), c.points_per_batch):
            batch = points[start : start + c.points_per_batch]
            coords = predictor.transform.apply_coords(batch, (h, w))
            coords_t = torch.as_tensor(coords, dtype=torch.float32, device=self.device)[:, None, :]
            labels_t = torch.ones(coords_t.shape[:2], dtype=torch.int64, device=self.device)
            logits, iou, _ = predictor.predict_torch(coords_t, labels_t, multimask_output=True, return_logits=True)
            threshold = float(getattr(predictor.model, "mask_threshold", 0.0))
            masks = logits > threshold  # [B, 3, H, W]
            # SAM's stability score: IoU of the mask thresholded at logit +1 and at -1.
            inner = (logits > threshold + 1).flatten(2).sum(-1)
            stability = inner / (logits > threshold - 1).flatten(2).sum(-1).clamp_min(1)
            # SAM's three outputs per point, sorted by area: subpart, part, whole.
            order = masks.flatten(2).sum(-1).argsort(dim=1)
            for level in range(3):
                pick = order[:, level]
                rows = torch.arange(len(pick), device=pick.device)
                m, s, q = masks[rows, pick], iou[rows, pick], stability[rows, pick]
                keep = (s >= c.pred_iou_thresh) & (q >= c.stability_score_thresh)
                keep &= m.flatten(1).sum(-1) >= c.min_mask_area
                # NMS per batch first (as SAM's automatic generator per crop) so few masks pile up in memory.
                kept, kept_scores = _nms(m[keep].cpu(), s[keep].float().cpu(), c.box_nms_thresh)
                masks_per_level[level].append(kept)
                scores_per_level[level].append(kept_scores)
        levels = []
        for level in range(3):
            masks = (
                torch.cat(masks_per_level[level]) if masks_per_level[level] else torch.zeros(0, h, w, dtype=torch.bool)
            )
            scores = torch.cat(scores_per_level[level]) if scores_per_level[level] else torch.zeros(0)
            levels.append(paint_masks(*_nms(masks, scores, c.box_nms_thresh)))
        return np.stack(levels)


def _nms(masks: Tensor, scores: Tensor, threshold: float) -> tuple[Tensor, Tensor]:
    """Box NMS of boolean masks [K, H, W] by score; returns the kept masks and scores."""
    if masks.shape[0] == 0:
        return masks, scores
    from torchvision.ops import nms

    ys, xs = masks.any(dim=2), masks.any(dim=1)  # [K, H], [K, W]
    ar_h, ar_w = torch.arange(masks.shape[1]), torch.arange(masks.shape[2])
    big = max(masks.shape[1], masks.shape[2])
    y0 = torch.where(ys, ar_h, big).amin(1)
    y1 = torch.where(ys, ar_h, -1).amax(1) + 1
    x0 = torch.where(xs, ar_w, big).amin(1)
    x1 = torch.where(xs, ar_w, -1).amax(1) + 1
    keep = nms(torch.stack([x0, y0, x1, y1], dim=1).float(), scores.float(), threshold)
    return masks[keep], scores[keep]


def paint_masks(masks: Tensor | ndarray, scores: Tensor | ndarray | None = None) -> Int[ndarray, "H W"]:
    """One label map from overlapping boolean masks [K, H, W]: painted largest first, so each pixel keeps the
    smallest mask covering it; -1 where none does. Labels are contiguous (masks fully painted over are dropped)."""
    masks = torch.as_tensor(masks).bool()
    k, h, w = masks.shape
    labels = torch.full((h, w), -1, dtype=torch.int64)
    for i in masks.flatten(1).sum(-1).argsort(descending=True).tolist():
        labels[masks[i]] = i
    out = labels.numpy()
    covered = out >= 0
    if covered.any():
        out[covered] = relabel_contiguous(out[covered])[0]
    return out.astype(np.int32)


def _check_image(image: ndarray) -> UInt8[ndarray, "H W 3"]:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise ValueError(f"images must be RGB [H, W, 3], got shape {tuple(image.shape)}")
    image = image[..., :3]
    if image.dtype != np.uint8:
        image = (np.clip(image.astype(np.float32), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    return np.ascontiguousarray(image)


# ----------------------------------------------------------------------------------------------------------------------
# Region embeddings
# ----------------------------------------------------------------------------------------------------------------------


def region_crops(
    image: UInt8[ndarray, "H W 3"], labels: Int[ndarray, "H W"], size: tuple[int, int]
) -> Float[Tensor, "R 3 h w"]:
    """LangSplat's region crops of one level: per label 0..R-1, its bounding box with the pixels outside the region
    black, zero-padded to a centred square and resized to ``size`` (antialiased); float in [0, 1]."""
    from scipy.ndimage import find_objects

    image = _check_image(image)
    count = int(labels.max()) + 1 if labels.size and labels.max() >= 0 else 0
    crops = torch.zeros(count, 3, *size)
    for r, box in enumerate(find_objects(labels.astype(np.int64) + 1, max_label=count + 1)[:count]):
        if box is None:
            continue
        patch = image[box] * (labels[box] == r)[..., None]
        ph, pw = patch.shape[:2]
        side = max(ph, pw)
        square = np.zeros((side, side, 3), dtype=np.uint8)
        top, left = (side - ph) // 2, (side - pw) // 2
        square[top : top + ph, left : left + pw] = patch
        tensor = torch.from_numpy(square).permute(2, 0, 1)[None].float() / 255.0
        crops[r] = F.interpolate(tensor, size=size, mode="bilinear", antialias=side > max(size), align_corners=False)[0]
    return crops.clamp_(0.0, 1.0)


def encode_regions(
    image: UInt8[ndarray, "H W 3"],
    labels: Int[ndarray, "L H W"],
    encoder: FeatureEncoder,
    batch_size: int = 64,
    crop_size: tuple[int, int] = (224, 224),
) -> RegionMaps:
    """CLIP embedding of every region of every level (see the module docstring); returns CPU :class:`RegionMaps`."""
    labels = np.asarray(labels)
    if labels.ndim != 3 or labels.shape[1:] != image.shape[:2]:
        raise ValueError(f"labels must be [L, H, W] with (H, W) = {image.shape[:2]}, got {tuple(labels.shape)}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    index = np.full(labels.shape, -1, dtype=np.int32)
    tables, offset = [], 0
    for level, level_labels in enumerate(labels):
        crops = region_crops(image, level_labels, crop_size)
        for start in range(0, len(crops), batch_size):
            tables.append(encoder.encode_image(crops[start : start + batch_size]).float().cpu())
        covered = level_labels >= 0
        index[level][covered] = level_labels[covered] + offset
        offset += len(crops)
    table = torch.cat(tables) if tables else torch.zeros(0, encoder.dim)
    if table.shape[1] != encoder.dim:
        raise ValueError(f"encoder {encoder.name} returned {table.shape[1]}-d embeddings, expected dim={encoder.dim}")
    return RegionMaps(torch.from_numpy(index), F.normalize(table, dim=-1))


# ----------------------------------------------------------------------------------------------------------------------
# The teacher
# ----------------------------------------------------------------------------------------------------------------------


@dataclass
class RegionTeacherConfig(InstantiateConfig):
    """LangSplat's teacher: CLIP embeddings of regions at 3 semantic levels, cached on disk."""

    _target: type = field(default_factory=lambda: RegionTeacher)
    """Teacher class to instantiate."""
    mask_generator: SuperpixelHierarchyMaskGeneratorConfig | SAMMaskGeneratorConfig = field(
        default_factory=SuperpixelHierarchyMaskGeneratorConfig
    )
    """Region masks: the built-in superpixel hierarchy (no weights) or SAM (segment_anything + checkpoint)."""
    encoder: OpenCLIPEncoderConfig = field(default_factory=OpenCLIPEncoderConfig)
    """CLIP image encoder of the region crops (its text tower embeds queries later)."""
    crop_batch_size: int = 64
    """Region crops per encoder call."""
    crop_size: int | None = None
    """Side in pixels crops are resized to before encoding; None: the encoder's input size (224 for ViT-B-16)."""
    cache_dir: Path | None = None
    """Feature cache; None: $VQFF_NS_CACHE_DIR, else $XDG_CACHE_HOME/vqff_ns, else ~/.cache/vqff_ns."""
    use_cache: bool = True
    """Reuse (and write) cached region features; False always recomputes."""
    device: str | None = None
    """Device of the CLIP encoder (and SAM); None: the datamanager's device."""


class RegionTeacher:
    """Builds (or loads from the cache) the :class:`RegionMaps` of images; see the module docstring.

    Args:
        config: generator, encoder and cache settings.
        device: default device of the encoder and SAM (``config.device`` overrides it).
    """

    num_levels = len(SEMANTIC_LEVELS)

    def __init__(self, config: RegionTeacherConfig, device: str | torch.device = "cpu") -> None:
        if config.crop_batch_size < 1:
            raise ValueError(f"crop_batch_size must be >= 1, got {config.crop_batch_size}")
        self.config = config
        device = torch.device(config.device or device)
        self.encoder: FeatureEncoder = config.encoder.setup(device=device)
        self.mask_generator: MaskGenerator = _setup_generator(config.mask_generator, device)
        self.cache = FeatureCache(config.cache_dir) if config.use_cache else None
        size = config.crop_size or getattr(self.encoder, "image_size", (224, 224))
        self.crop_size: tuple[int, int] = (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))
        self.encodes = 0  # images encoded (cache misses) since construction

    @property
    def dim(self) -> int:
        return self.encoder.dim

    @property
    def encoder_spec(self) -> dict[str, Any]:
        return self.encoder.spec()

    def key(self, image: UInt8[ndarray, "H W 3"]) -> str:
        """Cache key of ``image``'s region features."""
        config = {"format": _REGION_FORMAT, "generator": self.mask_generator.spec(), "crop_size": list(self.crop_size)}
        return cache_key(CACHE_KIND, [image], {"spec": self.encoder.spec(), "name": self.encoder.name}, config)

    def maps(self, image: UInt8[ndarray, "H W 3"]) -> RegionMaps:
        """The image's region maps: from the cache when present, else masks + CLIP crops (then cached)."""
        image = _check_image(image)
        key = self.key(image) if self.cache is not None else None
        if self.cache is not None and key is not None:
            hit = self.cache.load(key)
            if hit is not None and {"index", "table"} <= set(hit[0]):
                return RegionMaps(hit[0]["index"], hit[0]["table"])
        labels = self.mask_generator.generate(image)
        if labels.shape != (self.num_levels, *image.shape[:2]):
            raise ValueError(
                f"mask generator {type(self.mask_generator).__name__} returned labels {labels.shape}, expected "
                f"{(self.num_levels, *image.shape[:2])}"
            )
        maps = encode_regions(image, labels, self.encoder, self.config.crop_batch_size, self.crop_size)
        maps = RegionMaps(maps.index, maps.table.half())
        self.encodes += 1
        if self.cache is not None and key is not None:
            regions = [int((labels[level].max() + 1) if labels[level].size else 0) for level in range(self.num_levels)]
            self.cache.save(key, {"index": maps.index, "table": maps.table}, {"regions_per_level": regions})
        return maps


def _setup_generator(config: InstantiateConfig, device: torch.device) -> MaskGenerator:
    if isinstance(config, SAMMaskGeneratorConfig):
        return SAMMaskGenerator(config, device=device)
    if isinstance(config, SuperpixelHierarchyMaskGeneratorConfig):
        return SuperpixelHierarchyMaskGenerator(config)
    raise ValueError(f"unknown mask generator config {type(config).__name__}")


def levels_from_scales(num_scales: int, levels: Sequence[int] | None) -> tuple[int, int, int]:
    """Which 3 of M stored feature scales are the subpart/part/whole levels: ``levels`` (validated), or for M == 3
    all of them, or the first, middle and last scale."""
    if levels is not None:
        chosen = tuple(int(level) for level in levels)
        if len(chosen) != 3:
            raise ValueError(f"pick exactly 3 scales for the 3 semantic levels, got {list(levels)}")
        bad = [level for level in chosen if not 0 <= level < num_scales]
        if bad:
            raise ValueError(f"scale indices {bad} are out of range for feature maps with {num_scales} scales")
        return chosen  # type: ignore[return-value]
    if num_scales < 3:
        raise ValueError(
            f"the feature maps hold {num_scales} scale(s); vqff-langsplat needs 3 (subpart, part, whole): store "
            "[3, h, w, D] maps, or maps of more scales and pick 3 with --pipeline.datamanager.teacher.levels"
        )
    return (0, num_scales // 2, num_scales - 1) if num_scales > 3 else (0, 1, 2)
