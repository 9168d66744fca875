"""Masks of semantic lifting: a text prompt queried on a VQ-FF, one soft mask per training image.

The paper's ``m_i = h(g(p_i), prompt) > tau``: the prompt's relevancy is scored once on the VQ-FF codebook (see
:mod:`vqff_ns.query.masks`), each image's relevancy map is gathered at the VQ-FF's map resolution through its
superpixel labels, upsampled to the image's resolution, thresholded, optionally dilated (so that an edit that grows
past the object's outline is kept) and feathered (a soft edge, so that the composite has no seam). Masks are made on
request, one image at a time, on the device given (CUDA where training runs there, else the CPU): nothing at image
resolution is held for every image.

Pure functions (:func:`upsample_map`, :func:`dilate`, :func:`feather`, :func:`relevancy_to_mask`) do the pixel work
and run on any device; :class:`LiftingMasks` ties them to a VQ-FF and a list of images matched by name.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float
from torch import Tensor

from vqff_ns.devices import as_tensor, check_device
from vqff_ns.query.io import load_embedding_file
from vqff_ns.query.masks import QueryEngine
from vqff_ns.query.relevancy import resolve_threshold
from vqff_ns.vqff import VQFeatureField

if TYPE_CHECKING:
    from vqff_ns.vqff import VQFeatureField

ASPECT_TOLERANCE = 0.02
"""Largest relative difference of aspect ratio (H / W) between a VQ-FF map and its image that is taken as rounding
(a map made at 1/downscale of the image); more means the VQ-FF was made from other frames."""


@dataclass
class LiftingMaskConfig:
    """Where the masks of semantic lifting come from and how they are shaped (all sizes in image pixels)."""

    vqff: Path | None = None
    """The scene's .vqff file (``ns-vqff export`` of a feature field, or ``ns-vqff quantize``); its frames are
    matched to the training images by name (image file stem). Required in semantic mode."""
    prompt: str | None = None
    """What to edit, as text (e.g. 'coffee cup'); embedded with the encoder recorded in the VQ-FF. Give this or
    prompt_embedding."""
    prompt_embedding: Path | None = None
    """A .npy query embedding [D] instead of a text prompt (for VQ-FFs of features from no known encoder)."""
    negatives: tuple[str, ...] | None = None
    """Negative phrases of the relevancy score; None: LERF's canonical ones (object, things, stuff, texture)."""
    negatives_embedding: Path | None = None
    """A .npy [Q, D] of negative embeddings instead of phrases."""
    feature_set: str | None = None
    """Feature set of the VQ-FF to query; None: its first."""
    threshold: float | None = None
    """Mask = relevancy > threshold; None: the threshold recorded in the VQ-FF (``query_threshold``: 0.85 for
    random-init CLIP, 0.5 with pretrained weights), else 0.5 (LERF-style with pretrained CLIP: 0.5-0.6)."""
    upsample: Literal["bilinear", "nearest"] = "bilinear"
    """How the relevancy map goes from the VQ-FF's map resolution to the image's before thresholding."""
    dilation: int = 0
    """Grow the mask by this many pixels (a disc), e.g. to keep an edit that reaches past the object's outline."""
    feather: int = 0
    """Width in pixels of a soft edge outside the (dilated) mask, falling from 1 to 0; 0: a hard edge."""
    on_empty: Literal["warn", "error"] = "warn"
    """What to do when the prompt matches no pixel of any training image: warn (and edit nothing) or raise."""


# ----------------------------------------------------------------------------------------------------------------------
# Pixel operations (any device)
# ----------------------------------------------------------------------------------------------------------------------


def upsample_map(
    values: Float[Tensor, "h w"], size: tuple[int, int], mode: Literal["bilinear", "nearest"] = "bilinear"
) -> Float[Tensor, "H W"]:
    """A map resized to ``size`` = (H, W): bilinear (half-pixel centres) or nearest."""
    if values.ndim != 2:
        raise ValueError(f"a map to upsample must be [h, w], got {tuple(values.shape)}")
    if mode not in ("bilinear", "nearest"):
        raise ValueError(f"unknown upsampling mode {mode!r}; use 'bilinear' or 'nearest'")
    if tuple(values.shape) == tuple(size):
        return values.float()
    x = values.float()[None, None]
    if mode == "bilinear":
        out = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
    else:
        out = F.interpolate(x, size=size, mode="nearest-exact")
    return out[0, 0]


def _disc(radius: int, device: torch.device) -> Float[Tensor, "1 1 k k"]:
    r = torch.arange(-radius, radius + 1, device=device, dtype=torch.float32)
    return ((r[:, None] ** 2 + r[None, :] ** 2) <= radius**2 + 1e-6).float()[None, None]


def dilate(mask: Bool[Tensor, "H W"], radius: int) -> Bool[Tensor, "H W"]:
    """The mask grown by ``radius`` pixels (Euclidean disc); radius 0 returns it unchanged."""
    if radius < 0:
        raise ValueError(f"dilation radius must be >= 0, got {radius}")
    if radius == 0 or not mask.any():
        return mask.bool()
    kernel = _disc(radius, mask.device)
    hits = F.conv2d(mask.float()[None, None], kernel, padding=radius)
    return hits[0, 0] > 0.5


def feather(mask: Bool[Tensor, "H W"], width: int) -> Float[Tensor, "H W"]:
    """A soft mask: 1 on ``mask``, falling to 0 over ``width`` pixels outside it; width 0 gives the hard mask.

    The mask is dilated by half the width and box-blurred over the width (separably), so a straight edge gets a
    linear ramp from 1 at the mask's border to 0 at ``width`` pixels out; the mask itself always stays 1.
    """
    if width < 0:
        raise ValueError(f"feather width must be >= 0, got {width}")
    hard = mask.float()
    if width == 0 or not mask.any():
        return hard
    half = math.ceil(width / 2)
    grown = dilate(mask, half).float()[None, None]
    k = 2 * half + 1
    box = torch.full((1, 1, 1, k), 1.0 / k, device=mask.device)
    soft = F.conv2d(F.pad(grown, (half, half, 0, 0), mode="replicate"), box)
    soft = F.conv2d(F.pad(soft, (0, 0, half, half), mode="replicate"), box.transpose(2, 3))
    return torch.maximum(soft[0, 0].clamp(0.0, 1.0), hard)


def relevancy_to_mask(
    relevancy: Float[Tensor, "h w"],
    size: tuple[int, int],
    threshold: float,
    dilation: int = 0,
    feather_width: int = 0,
    upsample: Literal["bilinear", "nearest"] = "bilinear",
) -> Float[Tensor, "H W"]:
    """A relevancy map at map resolution -> the soft mask [H, W] in [0, 1] at image resolution ``size``."""
    mask = upsample_map(relevancy, size, upsample) > threshold
    return feather(dilate(mask, dilation), feather_width)


def check_aspect(map_size: tuple[int, int], image_size: tuple[int, int], what: str) -> None:
    """Raises ValueError when a VQ-FF map and an image differ in aspect ratio beyond rounding."""
    (h, w), (height, width) = map_size, image_size
    if abs((h / w) / (height / width) - 1.0) > ASPECT_TOLERANCE:
        raise ValueError(
            f"{what}: the VQ-FF's maps are {h}x{w} but the image is {height}x{width}, another aspect ratio; the VQ-FF "
            "must be made from this dataset's frames (ns-vqff export of a run on this data)"
        )


# ----------------------------------------------------------------------------------------------------------------------
# Masks for a list of images, from a VQ-FF
# ----------------------------------------------------------------------------------------------------------------------


class LiftingMasks:
    """Soft masks m_i of the given images from a VQ-FF and a prompt; see the module docstring.

    The query runs once, here; :meth:`mask` then makes one image's mask on request.

    Args:
        config: VQ-FF file, prompt and mask shaping.
        image_names: the images' names (file stems), matched to the VQ-FF's frame names.
        device: where the query and the pixel operations run ('cpu', 'cuda', 'cuda:N').
        vqff: an already loaded VQ-FF to use instead of reading ``config.vqff``.

    Raises:
        FileNotFoundError: no VQ-FF file.
        ValueError: no prompt, images without a VQ-FF frame, an empty match with ``on_empty='error'``, a CUDA device
            without CUDA.
    """

    def __init__(
        self,
        config: LiftingMaskConfig,
        image_names: Sequence[str],
        device: str | torch.device = "cpu",
        vqff: VQFeatureField | None = None,
    ) -> None:
        self.config = config
        self.device = check_device(device)
        if config.dilation < 0 or config.feather < 0:
            raise ValueError(f"dilation and feather must be >= 0 pixels, got {config.dilation} and {config.feather}")
        if vqff is None:
            if config.vqff is None:
                raise ValueError(
                    "semantic lifting needs the scene's VQ-FF (from ns-vqff export): pass --vqff FILE.vqff to "
                    "ns-vqff composite or --pipeline.datamanager.lifting.masks.vqff FILE.vqff to ns-train, or use "
                    "naive mode"
                )
            path = Path(config.vqff)
            if not path.is_file():
                raise FileNotFoundError(
                    f"VQ-FF file not found: {path}; make it with `ns-vqff export --load-config RUN/config.yml "
                    f"--output {path.name}` (or ns-vqff quantize)"
                )
            vqff = VQFeatureField.load(path)
        self.vqff = vqff
        self.threshold, _ = resolve_threshold(config.threshold, vqff.metadata, "the mask threshold")
        """The mask threshold in use: the config's, else the file's recorded one, else 0.5."""
        self.image_names = [str(n) for n in image_names]
        index = {name: i for i, name in enumerate(vqff.frame_names)}
        missing = [n for n in self.image_names if n not in index]
        if missing:
            raise ValueError(
                f"{len(missing)} of {len(self.image_names)} images have no frame in the VQ-FF (e.g. {missing[:3]}; its "
                f"frames are named like {vqff.frame_names[:3]}); export the VQ-FF from a run on this dataset "
                "(--split all covers train and eval images)"
            )
        self.frames = [index[n] for n in self.image_names]

        engine = QueryEngine(vqff, feature_set=config.feature_set, device=self.device)
        positive, negatives = _query_embeddings(engine, config)
        result = engine.query(positive, negatives, threshold=self.threshold)
        self._relevancy = torch.from_numpy(result.chosen_superpixel_relevancy[self.frames].astype(np.float32))
        self.max_relevancy = result.max_relevancy[self.frames]
        """Highest relevancy of each image (at its chosen scale), at map resolution."""
        self.area_fraction = result.area_fraction[self.frames]
        """Fraction of each image's map above the threshold (before upsampling, dilation and feathering)."""
        if len(self.frames) and not (self.area_fraction > 0).any():
            what = config.prompt if config.prompt is not None else str(config.prompt_embedding)
            message = (
                f"the prompt {what!r} matches no pixel of any of the {len(self.frames)} images at threshold "
                f"{self.threshold} (highest relevancy {float(self.max_relevancy.max()):.3f}); lower the mask "
                "threshold (--threshold, or --pipeline.datamanager.lifting.masks.threshold) below that, or rephrase "
                "the prompt"
            )
            if config.on_empty == "error":
                raise ValueError(message)
            warnings.warn(message + "; nothing will be edited", stacklevel=2)

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def map_size(self) -> tuple[int, int]:
        """(h, w) of the VQ-FF's maps."""
        return self.vqff.image_size

    def relevancy_map(self, i: int) -> Float[Tensor, "h w"]:
        """Relevancy of every map pixel of image ``i`` at its chosen scale, on ``device``."""

        labels = as_tensor(self.vqff.labels[self.frames[i]], self.device, torch.long)
        return self._relevancy[i].to(self.device)[labels]

    def mask(self, i: int, size: tuple[int, int]) -> Float[Tensor, "H W"]:
        """The soft mask in [0, 1] of image ``i`` at image resolution ``size`` = (H, W), on ``device``.

        Raises:
            ValueError: when the image's aspect ratio differs from the VQ-FF's maps.
        """
        size = (int(size[0]), int(size[1]))
        check_aspect(self.map_size, size, f"image {self.image_names[i]!r}")
        cfg = self.config
        return relevancy_to_mask(self.relevancy_map(i), size, self.threshold, cfg.dilation, cfg.feather, cfg.upsample)


def _query_embeddings(engine, config: LiftingMaskConfig):
    """(positive [D], negatives [Q, D] or None for the canonical phrases) from the config's prompt fields."""

    if (config.prompt is None) == (config.prompt_embedding is None):
        raise ValueError(
            "semantic lifting needs exactly one of a text prompt (--prompt 'coffee cup', or "
            "--pipeline.datamanager.lifting.masks.prompt) or a query embedding (--prompt-embedding FILE.npy)"
        )
    dim = engine.feature_set.dim
    if config.prompt is not None:
        positive = engine.embed([config.prompt])[0]
    else:
        positive = load_embedding_file(config.prompt_embedding, dim, "query embedding").reshape(-1, dim)
        if positive.shape[0] != 1:
            raise ValueError(f"{config.prompt_embedding}: expected one embedding [D], got {positive.shape[0]}")
        positive = positive[0]
    if config.negatives is not None and config.negatives_embedding is not None:
        raise ValueError("give negative phrases or a negatives embedding file, not both")
    if config.negatives_embedding is not None:
        return positive, load_embedding_file(config.negatives_embedding, dim, "negatives").reshape(-1, dim)
    if config.negatives is not None:
        if not config.negatives:
            raise ValueError("negatives is empty: give at least one phrase, or leave it unset for the canonical ones")
        return positive, engine.embed(list(config.negatives))
    if engine.feature_set.encoder is None:
        raise ValueError(
            "the VQ-FF's features come from no known encoder, so the canonical negatives cannot be embedded: give "
            "a negatives embedding file (--negatives-embedding FILE.npy, [Q, D])"
        )
    return positive, None
