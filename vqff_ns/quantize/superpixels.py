"""Superpixels on an RGB frame: the partition that local quantization pools features over.

The paper computes ``S = FastSLIC(x, N_superpixels, lambda)`` once per frame; every feature scale of that frame
shares it. scikit-image's SLIC is the default backend (always installed); fast-slic is an optional faster one.
Both segment in CIELAB, as the paper does (skimage converts itself; fast-slic is given :func:`rgb_to_lab_uint8`).
Labels are returned contiguous in ``[0, S)`` so they index tables directly.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
import tyro
from jaxtyping import Float, Int, UInt8
from numpy import ndarray

if TYPE_CHECKING:
    from torch import Tensor

from vqff_ns.errors import DependencyError, InputError

SuperpixelBackend = Literal["auto", "skimage", "fast-slic"]

LabelResolution = Literal["features", "image"]
"""Where label maps live: at the feature maps' resolution (the paper) or at the RGB image's."""
DEFAULT_SUPERPIXELS: dict[str, int] = {"features": 1024, "image": 2048}
"""Superpixels per frame when none is asked, by label resolution: the paper's 1024 at the feature maps' resolution,
2048 at the image's (the measured best of the lossless ablation); capped to the label map's pixels."""
MIN_PIXELS_PER_SUPERPIXEL: dict[str, int] = {"features": 1, "image": 4}
"""A default count is capped to the label maps' pixels over this: one pixel each at the features' resolution (a
superpixel per feature pixel: lossless), four at the image's (segments of one or two image pixels are finer than the
features they average, and multiply the k-means work: the uncapped 2048 on 48x64 images took 178 s of k-means for 12
frames on the CPU)."""
DEFAULT_COMPACTNESS: dict[str, float] = {"features": 5.0, "image": 20.0}
"""SLIC compactness when none is asked, by label resolution: the paper's 5 at the feature maps' resolution; at the
image's SLIC needs 20 (at 5 it merges into about half the superpixels asked for on textured images)."""
DEFAULT_SPLIT_FRACTION: dict[str, float] = {"features": 0.0, "image": 0.5}
"""Superpixel splitting when none is asked, by label resolution: off at the feature maps' resolution (the paper's
partition); 0.5 at the image's where the label maps are at most :data:`SPLIT_MAX_LABEL_RATIO` times the feature maps'
(per side), off where they are finer. Measured (docs/benchmarks.md, issue 26): with labels no finer than 2x the
features the split closes the IoU gap to the uncompressed maps (f = 1: -0.05/-0.08 -> +0.013/-0.011) and stores fewer
bytes; at 4x it does not help and costs CPU time."""
SPLIT_MAX_LABEL_RATIO = 2.0
"""The finest label maps the default split is on for: label pixels per feature pixel, the larger of the two sides'."""


@dataclass
class SuperpixelConfig:
    """How each RGB frame is partitioned for local quantization."""

    n_superpixels: int | None = None
    """Target number of superpixels per frame (SLIC's n_segments; the result is close to, not exactly, this). None:
    1024 on label maps at the feature maps' resolution (the paper's), 2048 at the image's, capped to the label map's
    pixels (the file records the count used); a count given that is more than the pixels is refused."""
    compactness: float | None = None
    """SLIC compactness (lambda in the paper): higher gives squarer superpixels, lower follows colour edges. None:
    5 at the feature maps' resolution (the paper's), 20 at the image's."""
    backend: Annotated[SuperpixelBackend, tyro.conf.arg(name="superpixel-backend")] = "skimage"
    """'skimage' (default, always available), 'fast-slic' (optional, faster) or 'auto' (fast-slic when installed;
    resolved when the config is made, so the file and the resume check record the backend actually used)."""
    feature_components: int = 0
    """Feature-aware superpixels: SLIC clusters CIELAB plus this many principal components of the frame's coarsest-
    scale feature map (upsampled bilinearly to the label map), so superpixels also split where the features change
    and the colour does not. 0 (the paper): colour only. Needs the skimage backend."""
    feature_weight: float = 10.0
    """Weight of the feature components against colour: each component is scaled to this standard deviation in
    CIELAB units (L spans 0-100)."""
    split_fraction: float | None = None
    """Splitting high-variance superpixels (``vqff_ns.quantize.split``): SLIC makes n_superpixels / (1 + this)
    superpixels, then up to this fraction of them, those whose features vary most (pixels x the mean over scales of
    1 - |spherical mean|), are split in two by a 2-means on their features (so a superpixel across an edge the colour
    does not show stops averaging two objects); the total stays about n_superpixels. 0: off. None (default): 0.5
    where the label maps are at the image's resolution and at most 2x the feature maps' (images no larger than twice
    the features), else off (the paper preset never splits); the file records the value used."""
    split_variance: float = 0.0
    """With split_fraction: only superpixels whose variance (1 - |spherical mean|, averaged over scales; 0 to 1)
    exceeds this are split (0: the fraction alone decides)."""

    def __post_init__(self) -> None:
        if self.backend not in ("auto", "skimage", "fast-slic"):
            raise InputError(f"unknown superpixel backend {self.backend!r}; use 'skimage', 'fast-slic' or 'auto'")
        if self.backend == "auto":
            self.backend = "fast-slic" if _fast_slic_available() else "skimage"
        n = self.n_superpixels
        if n is not None and (isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1):
            raise InputError(f"n_superpixels (--n-superpixels) must be an integer >= 1, got {n!r}")
        if self.compactness is not None and (not np.isfinite(self.compactness) or self.compactness <= 0):
            raise InputError(f"compactness (--compactness) must be a finite number > 0, got {self.compactness!r}")
        k = self.feature_components
        if isinstance(k, bool) or not isinstance(k, int | np.integer) or k < 0:
            raise InputError(f"feature_components must be an integer >= 0, got {k!r}")
        if k and self.backend != "skimage":
            raise InputError("feature-aware superpixels (feature_components > 0) need the 'skimage' backend")
        if not np.isfinite(self.feature_weight) or self.feature_weight <= 0:
            raise InputError(f"feature_weight must be a finite number > 0, got {self.feature_weight!r}")
        for name, value in (("split_fraction", self.split_fraction), ("split_variance", self.split_variance)):
            if name == "split_fraction" and value is None:
                continue  # fitted to the label maps (:meth:`fitted`)
            if isinstance(value, bool) or not isinstance(value, int | float | np.number) or not 0 <= value < 1:
                raise InputError(
                    f"{name} (--{name.replace('_', '-')}) must be a number in [0, 1) (0: off), got {value!r}"
                )

    def fitted(
        self, height: int, width: int, resolution: LabelResolution, feature_size: tuple[int, int]
    ) -> tuple[SuperpixelConfig, dict[str, Any]]:
        """The settings used on (height, width) label maps at ``resolution`` over (h, w) feature maps of
        ``feature_size``: each value left at None takes its default there (:data:`DEFAULT_SUPERPIXELS`
        capped to the pixels over :data:`MIN_PIXELS_PER_SUPERPIXEL`, :data:`DEFAULT_COMPACTNESS`,
        :data:`DEFAULT_SPLIT_FRACTION` where the labels are at most :data:`SPLIT_MAX_LABEL_RATIO` times the features);
        a count given that cannot work is refused (:meth:`check_frame_size`). Also returns what a default had to give
        way to the frame (``{"n_superpixels": {"asked": None, "default": 2048, "used": 768, "label_size": [24,
        32]}}``), empty when nothing did."""
        adapted: dict[str, Any] = {}
        n = self.n_superpixels
        if n is None:
            default = DEFAULT_SUPERPIXELS[resolution]
            n = min(default, max(1, int(height) * int(width) // MIN_PIXELS_PER_SUPERPIXEL[resolution]))
            if n < default:
                adapted["n_superpixels"] = {
                    "asked": None,
                    "default": default,
                    "used": n,
                    "label_size": [int(height), int(width)],
                }
        compactness = DEFAULT_COMPACTNESS[resolution] if self.compactness is None else self.compactness
        split = self.split_fraction
        if split is None:
            fh, fw = (int(v) for v in feature_size)
            ratio = max(int(height) / max(1, fh), int(width) / max(1, fw))
            split = DEFAULT_SPLIT_FRACTION[resolution] if ratio <= SPLIT_MAX_LABEL_RATIO else 0.0
        if (n, compactness, split) == (self.n_superpixels, self.compactness, self.split_fraction):
            config = self
        else:
            config = replace(self, n_superpixels=n, compactness=compactness, split_fraction=split)
        config.check_frame_size(height, width)
        return config, adapted

    def check_frame_size(self, height: int, width: int) -> None:
        """Refuses more superpixels than a (height, width) frame has pixels (SLIC would quietly make fewer)."""
        if self.n_superpixels is not None and self.n_superpixels > height * width:
            raise InputError(
                f"--n-superpixels {self.n_superpixels} is more than the {height * width} pixels of the "
                f"{height}x{width} label maps: use at most {height * width} (a few pixels per superpixel at "
                "least; the paper's default is 1024)"
            )


def _fast_slic_available() -> bool:
    try:
        import fast_slic  # noqa: F401
    except ImportError:
        return False
    return True


def rgb_to_lab_uint8(image: UInt8[ndarray, "H W 3"]) -> UInt8[ndarray, "H W 3"]:
    """sRGB uint8 -> CIELAB in 8 bits, OpenCV's encoding (``cv2.COLOR_RGB2LAB``, what fast-slic expects for LAB):
    L * 255 / 100, a + 128, b + 128, rounded and clipped to [0, 255]."""
    from skimage.color import rgb2lab

    lab = rgb2lab(np.asarray(image, dtype=np.uint8))
    lab[..., 0] *= 255.0 / 100.0
    lab[..., 1:] += 128.0
    return np.clip(np.rint(lab), 0, 255).astype(np.uint8)


def relabel_contiguous(labels: Int[ndarray, "H W"]) -> tuple[Int[ndarray, "H W"], int]:
    """Maps arbitrary integer labels onto ``0..S-1`` (ordered by first label value); returns (labels, S)."""
    unique, inverse = np.unique(labels, return_inverse=True)
    return inverse.reshape(labels.shape).astype(np.int32), int(unique.shape[0])


def feature_guide(
    features: Float[Tensor, "h w D"], components: int, max_samples: int = 4096
) -> Float[ndarray, "h w k"]:
    """The first ``components`` principal components of a unit-normalized feature map, each scaled to unit standard
    deviation (the basis from at most ``max_samples`` evenly spaced pixels: a few ms on a 120x160x512 map)."""
    import torch

    from vqff_ns.quantize.local import normalize

    h, w, d = features.shape
    flat = normalize(features.reshape(h * w, d).float())
    sample = flat[:: max(1, (h * w) // max_samples)]
    mean = sample.mean(0)
    centred = sample - mean
    _, vectors = torch.linalg.eigh((centred.T @ centred).double().cpu())
    basis = vectors.flip(1)[:, :components].float().to(flat.device)
    proj = (flat - mean) @ basis
    proj = proj / proj.std(0).clamp_min(1e-6)
    return proj.reshape(h, w, -1).cpu().numpy()


def compute_superpixels(
    image: UInt8[ndarray, "H W 3"],
    config: SuperpixelConfig,
    size: tuple[int, int] | None = None,
    guide: Float[ndarray, "h0 w0 k"] | None = None,
) -> tuple[Int[ndarray, "h w"], int]:
    """Superpixel labels of one RGB frame.

    Args:
        image: uint8 RGB image [H, W, 3] (a float image in [0, 1] is accepted too).
        config: superpixel parameters (a count or compactness left at None: the paper's, the count capped to the
            pixels; a split fraction left at None: none; :meth:`SuperpixelConfig.fitted` gives those of label maps at
            the image's resolution).
        size: optional (h, w) to resize the image to first, e.g. the feature-map resolution.
        guide: for feature-aware superpixels (``config.feature_components > 0``), :func:`feature_guide` of the
            frame's coarsest-scale map at any resolution (upsampled bilinearly to the label map's).

    Returns:
        (labels int32 [h, w] with values in [0, S), S).
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise ValueError(f"superpixels need an RGB image of shape [H, W, 3], got {tuple(image.shape)}")
    image = image[..., :3]
    if config.n_superpixels is None or config.compactness is None:  # the defaults at this image's resolution
        h, w = size or image.shape[:2]
        n = config.n_superpixels or min(DEFAULT_SUPERPIXELS["features"], int(h) * int(w))
        config = replace(config, n_superpixels=n, compactness=config.compactness or DEFAULT_COMPACTNESS["features"])
    if config.split_fraction:  # SLIC makes n / (1 + fraction); the split adds up to the rest (the count asked)
        n_slic = max(1, round(config.n_superpixels / (1.0 + config.split_fraction)))
        config = replace(config, n_superpixels=n_slic)
    if image.dtype != np.uint8:
        if np.issubdtype(image.dtype, np.floating) and not np.isfinite(image).all():
            raise InputError("the RGB image for superpixels has NaN/Inf values; give a finite image in [0, 1]")
        image = (np.clip(image.astype(np.float32), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if size is not None and tuple(image.shape[:2]) != tuple(size):
        image = resize_image(image, size)

    backend = config.backend
    if backend == "auto":
        backend = "fast-slic" if _fast_slic_available() else "skimage"
    if backend == "fast-slic":
        try:
            from fast_slic import Slic
        except ImportError as e:
            raise DependencyError(
                "superpixel backend 'fast-slic' is not installed: run `pip install cython && "
                "pip install --no-build-isolation fast-slic`, or use --superpixel-backend skimage"
            ) from e
        slic = Slic(num_components=config.n_superpixels, compactness=config.compactness)
        # LAB like the skimage path (convert2lab=True): fast-slic clusters the channels it is given.
        labels = slic.iterate(np.ascontiguousarray(rgb_to_lab_uint8(image))).astype(np.int64)
    elif backend == "skimage" and config.feature_components > 0:
        if guide is None:
            raise ValueError("feature-aware superpixels need the frame's feature guide (see feature_guide)")
        labels = _feature_aware_slic(image, config, guide)
    elif backend == "skimage":
        from skimage.segmentation import slic

        labels = slic(
            image,
            n_segments=config.n_superpixels,
            compactness=config.compactness,
            start_label=0,
            channel_axis=-1,
            convert2lab=True,
        )
    else:
        raise ValueError(f"unknown superpixel backend {backend!r}; use 'auto', 'skimage' or 'fast-slic'")
    return relabel_contiguous(labels)


def _feature_aware_slic(
    image: UInt8[ndarray, "H W 3"], config: SuperpixelConfig, guide: Float[ndarray, "h w k"]
) -> Int[ndarray, "H W"]:
    """SLIC on [L, a, b, weighted feature components] (the paper's LAB clustering plus what the features see)."""
    import torch
    from skimage.color import rgb2lab
    from skimage.segmentation import slic

    h, w = image.shape[:2]
    g = torch.from_numpy(np.ascontiguousarray(guide, dtype=np.float32)).permute(2, 0, 1)[None]
    if tuple(g.shape[2:]) != (h, w):
        g = torch.nn.functional.interpolate(g, size=(h, w), mode="bilinear", align_corners=False)
    g = g[0].permute(1, 2, 0).numpy() * config.feature_weight
    rgb = image.astype(np.float64) / 255.0
    low, high = rgb.min(), rgb.max()
    rgb = (rgb - low) / (high - low) if high > low else rgb  # as skimage's SLIC stretches an RGB image before LAB
    stack = np.concatenate([rgb2lab(rgb), g], axis=2)
    # SLIC rescales its input to [0, 1]; dividing the compactness by the stack's range keeps it in LAB units.
    span = float(stack.max() - stack.min()) or 1.0
    return slic(
        stack,
        n_segments=config.n_superpixels,
        compactness=config.compactness / span,
        start_label=0,
        channel_axis=-1,
        convert2lab=False,
    )


def resize_image(image: UInt8[ndarray, "H W 3"], size: tuple[int, int]) -> UInt8[ndarray, "h w 3"]:
    """Area-averaged (anti-aliased) resize of a uint8 RGB image to (h, w)."""
    from skimage.transform import resize

    out = resize(image, size, order=1, anti_aliasing=True, preserve_range=True)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def patch_labels(height: int, width: int, patch_size: int) -> tuple[Int[ndarray, "H W"], int]:
    """The paper's baseline partition: a regular grid of ``patch_size`` x ``patch_size`` patches.

    Returns (labels int32 [H, W], number of patches). Edge patches are smaller when the size does not divide.
    """
    if patch_size < 1:
        raise InputError(f"patch_size (--patch-size) must be >= 1, got {patch_size}")
    cols = -(-width // patch_size)
    rows = -(-height // patch_size)
    ys = np.arange(height) // patch_size
    xs = np.arange(width) // patch_size
    labels = (ys[:, None] * cols + xs[None, :]).astype(np.int32)
    return labels, rows * cols


def patch_size_for_segments(height: int, width: int, n_segments: int) -> int:
    """Patch size whose grid has about ``n_segments`` patches (for comparisons at equal codebook size)."""
    return max(1, int(round(np.sqrt(height * width / max(1, n_segments)))))
