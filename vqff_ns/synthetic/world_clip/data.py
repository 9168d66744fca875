"""Training and held-out data of the world CLIP: views of the synthetic world, class maps, crops, augmentations.

Views come from :class:`~vqff_ns.synthetic.scene.SyntheticScene` with every catalogue object, a layout per scene seed
and cameras drawn around the scene's default orbit. A view's class map labels every pixel with a class of
:func:`~vqff_ns.synthetic.world_clip.vocabulary.class_names` (objects, floor, wall, ceiling). Crops are cut from the
zero-padded view and resized as ``OpenCLIPEncoder.encode_image`` resizes LERF's pyramid tiles (bicubic,
antialiased, clamped to [0, 1]), so that the model sees at training time what the teacher feeds it.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from jaxtyping import Float, Int, UInt8
from torch import Tensor

from vqff_ns.synthetic.layouts import ORBIT_CAMERAS
from vqff_ns.synthetic.scene import AVAILABLE_OBJECTS, SyntheticScene, SyntheticSceneConfig
from vqff_ns.synthetic.world_clip.vocabulary import class_names

IGNORE = 255
"""Class label of pixels outside the view (zero padding) and of solid occluders: no class."""

HELD_OUT_SEED_LIMIT = 1000
"""Scene seeds below this are held out (evaluation, including the default scene, seed 0); training uses seeds from
``TRAIN_SEED_OFFSET`` on."""
TRAIN_SEED_OFFSET = 10_000
"""First scene seed used for training views."""


@dataclass
class WorldViewsConfig:
    """Which views of the synthetic world to render."""

    num_scenes: int = 40
    """Number of scenes (object layouts); scene k uses seed ``first_seed + k``."""
    views_per_scene: int = 5
    """Views per scene, evenly spaced on the scene's camera arc."""
    first_seed: int = TRAIN_SEED_OFFSET
    """Seed of the first scene; seeds below HELD_OUT_SEED_LIMIT are the held-out ones."""
    image_height: int = 96
    """View height in pixels."""
    image_width: int = 128
    """View width in pixels."""
    default_cameras: int = 0
    """The first this many scenes use the scene's default orbit (as the demo and tests render it); the others draw
    orbit radius, height, look-at height, field of view and layout radius at random."""
    supersampling: int = 2
    """Colour rays per pixel along each axis (the scene's default)."""
    orbit_every: int = 3
    """Every this-many-th scene (k % orbit_every == orbit_every - 1) uses the ``orbit`` layout (ground and sky)
    instead of the room; 0: rooms only."""


def scene_config(config: WorldViewsConfig, k: int) -> SyntheticSceneConfig:
    """The scene config of scene ``k``: its seed and layout, all catalogue objects and (unless default) a random
    camera."""
    seed = config.first_seed + k
    base = dict(
        num_frames=config.views_per_scene,
        image_height=config.image_height,
        image_width=config.image_width,
        num_objects=len(AVAILABLE_OBJECTS),
        seed=seed,
        supersampling=config.supersampling,
        num_scales=1,
        feature_dim=4,
        noise_std=0.0,
    )
    rng = np.random.default_rng(np.random.SeedSequence([seed, 77]))
    base["arc_start_degrees"] = float(rng.uniform(0.0, 360.0))
    orbit = config.orbit_every > 0 and k % config.orbit_every == config.orbit_every - 1
    if orbit:
        base["layout"] = "orbit"
        if k < config.default_cameras:
            return SyntheticSceneConfig(**{**base, **ORBIT_CAMERAS})
    elif k < config.default_cameras:
        return SyntheticSceneConfig(**base)
    layout_radius = float(rng.uniform(1.15, 1.5))
    return SyntheticSceneConfig(
        **base,
        layout_radius=layout_radius,
        orbit_radius=float(rng.uniform(layout_radius + 0.6, 3.6)),
        orbit_height=float(rng.uniform(0.45, 1.8 if orbit else 2.4)),
        look_at_height=float(rng.uniform(0.05, 0.7)),
        fov_degrees=float(rng.uniform(35.0, 70.0)),
    )


def class_map(scene: SyntheticScene, i: int, instance_ids: np.ndarray, depth: np.ndarray) -> UInt8[np.ndarray, "H W"]:
    """Class label per pixel of view ``i`` (see ``class_names()``): objects by instance, floor, and the scene's
    background split into ceiling (hit points at the ceiling's height) and wall, or, in the orbit layout, the sky."""
    names = class_names()
    labels = np.full(instance_ids.shape, IGNORE, dtype=np.uint8)
    for k, name in enumerate(scene.object_names):
        labels[instance_ids == k + 2] = names.index(name)
    labels[instance_ids == 1] = names.index("floor")
    background = instance_ids == 0
    if getattr(scene.config, "layout", "room") == "orbit":
        labels[background] = names.index("sky")
        return labels
    # World height of every pixel's hit point, from the public camera model: pixel rays have camera z = -1, so the
    # z-depth is the ray parameter.
    k = scene.intrinsics()
    c2w = scene.camera_to_world(i)
    rows = -(np.arange(k["h"]) + 0.5 - k["cy"]) / k["fl_y"]
    cols = (np.arange(k["w"]) + 0.5 - k["cx"]) / k["fl_x"]
    dz = c2w[2, 0] * cols[None, :] + c2w[2, 1] * rows[:, None] - c2w[2, 2]
    height = c2w[2, 3] + depth * dz
    ceiling = background & (height > scene.config.room_height - 1e-3)
    labels[background & ~ceiling] = names.index("wall")
    labels[ceiling] = names.index("ceiling")
    return labels


def iter_views(config: WorldViewsConfig) -> Iterator[tuple[UInt8[np.ndarray, "H W 3"], UInt8[np.ndarray, "H W"]]]:
    """Yields (RGB image, class map) for every view, scene by scene."""
    for k in range(config.num_scenes):
        scene = SyntheticScene(scene_config(config, k))
        for i in range(scene.num_frames):
            frame = scene.render_frame(i)
            yield frame.image, class_map(scene, i, frame.instance_ids, frame.depth)


@dataclass
class CropConfig:
    """How training crops are cut from a view."""

    crops_per_view: int = 160
    """Crops cut from every view."""
    size_range: tuple[float, float] = (0.04, 0.6)
    """Smallest and largest crop side as fractions of the view height, drawn log-uniformly (LERF's pyramid: 0.05 to
    0.5)."""
    centred_fraction: float = 0.7
    """Share of crops centred near a pixel of a class drawn uniformly among the view's classes (the rest are centred
    anywhere in the view, as pyramid tiles are)."""
    centre_jitter: float = 0.35
    """Offset of a class-centred crop's centre from the drawn pixel, up to this fraction of the crop side."""
    min_class_pixels: int = 6
    """A class needs this many pixels in a view to be a crop centre's class."""


def cut_crop(
    image: Float[Tensor, "3 H W"], labels: Int[Tensor, "H W"], top: int, left: int, side: int, out_size: int
) -> tuple[Float[Tensor, "3 s s"], Int[Tensor, "s s"]]:
    """The ``side`` x ``side`` window at (top, left) of the zero-padded image (labels: IGNORE outside), resized to
    ``out_size`` as ``OpenCLIPEncoder.encode_image`` resizes (bicubic, antialiased, clamped); labels by nearest."""
    _, h, w = image.shape
    canvas = torch.zeros(3, side, side)
    label_canvas = torch.full((side, side), IGNORE, dtype=torch.long)
    y0, y1, x0, x1 = max(top, 0), min(top + side, h), max(left, 0), min(left + side, w)
    if y1 > y0 and x1 > x0:
        canvas[:, y0 - top : y1 - top, x0 - left : x1 - left] = image[:, y0:y1, x0:x1]
        label_canvas[y0 - top : y1 - top, x0 - left : x1 - left] = labels[y0:y1, x0:x1]
    if side != out_size:
        canvas = F.interpolate(
            canvas[None], size=(out_size, out_size), mode="bicubic", align_corners=False, antialias=True
        )
        canvas = canvas[0].clamp_(0.0, 1.0)
        label_canvas = F.interpolate(label_canvas[None, None].float(), size=(out_size, out_size), mode="nearest")
        label_canvas = label_canvas[0, 0].long()
    return canvas, label_canvas


def sample_crops(
    image: UInt8[np.ndarray, "H W 3"],
    labels: UInt8[np.ndarray, "H W"],
    config: CropConfig,
    out_size: int,
    rng: np.random.Generator,
) -> tuple[UInt8[Tensor, "n 3 s s"], UInt8[Tensor, "n s s"]]:
    """``config.crops_per_view`` random square crops of one view at many scales, centred on its classes or anywhere;
    crops reaching past the border are zero padded (partial views, as LERF's border tiles)."""
    h, w = labels.shape
    x = torch.from_numpy(image).permute(2, 0, 1).float() / 255.0
    y = torch.from_numpy(labels.astype(np.int64))
    present = [c for c in np.unique(labels) if c != IGNORE and (labels == c).sum() >= config.min_class_pixels]
    lo, hi = config.size_range
    crops = torch.empty(config.crops_per_view, 3, out_size, out_size, dtype=torch.uint8)
    crop_labels = torch.empty(config.crops_per_view, out_size, out_size, dtype=torch.uint8)
    for n in range(config.crops_per_view):
        side = max(3, int(round(h * math.exp(rng.uniform(math.log(lo), math.log(hi))))))
        if present and rng.uniform() < config.centred_fraction:
            c = present[rng.integers(len(present))]
            ys, xs = np.nonzero(labels == c)
            j = rng.integers(len(ys))
            cy = ys[j] + 0.5 + rng.uniform(-1, 1) * config.centre_jitter * side
            cx = xs[j] + 0.5 + rng.uniform(-1, 1) * config.centre_jitter * side
        else:
            cy, cx = rng.uniform(0, h), rng.uniform(0, w)
        crop, crop_label = cut_crop(x, y, int(round(cy - side / 2)), int(round(cx - side / 2)), side, out_size)
        crops[n] = (crop * 255.0).round_().to(torch.uint8)
        crop_labels[n] = crop_label.to(torch.uint8)
    return crops, crop_labels


@dataclass
class AugmentConfig:
    """Augmentations applied to every training batch (all drawn from the training generator)."""

    flip: float = 0.5
    """Probability of a horizontal flip."""
    mix_in: float = 0.3
    """Probability of pasting the main class of another crop (its pixels only) onto the crop: objects on new
    backgrounds, and occlusion by other objects."""
    occlude: float = 0.25
    """Probability of an occluding rectangle (10-45% of the crop): another crop's window or a solid colour."""
    region: float = 0.15
    """Probability of blacking out every pixel but the crop's main class, as LangSplat's region crops do (a region's
    bounding box, the rest of it black)."""
    brightness: tuple[float, float] = (0.55, 1.45)
    """Range of a global brightness gain."""
    channel_gain: float = 0.12
    """Per-channel gains are drawn in 1 +- this (colour cast)."""
    shading: float = 0.45
    """Amplitude of a linear shading ramp across the crop in a random direction (1 +- this at the edges)."""
    noise_std: float = 0.02
    """Std of additive Gaussian pixel noise."""


def augment(
    images: Float[Tensor, "B 3 s s"], labels: Int[Tensor, "B s s"], config: AugmentConfig, generator: torch.Generator
) -> tuple[Float[Tensor, "B 3 s s"], Int[Tensor, "B s s"]]:
    """Augmented copies of a batch of crops in [0, 1] and their per-pixel labels (IGNORE: no class)."""
    b, _, s, _ = images.shape
    images, labels = images.clone(), labels.clone()

    def draw(*shape: int) -> Tensor:
        return torch.rand(*shape, generator=generator)

    flip = draw(b) < config.flip
    images[flip] = images[flip].flip(-1)
    labels[flip] = labels[flip].flip(-1)

    partner = torch.randperm(b, generator=generator)
    # Mix-in: the partner's most common class, its own pixels only, pasted over the crop.
    mix = draw(b) < config.mix_in
    counts = _class_counts(labels)
    main = counts.argmax(1)
    if mix.any():
        paste = (labels[partner] == main[partner][:, None, None]) & (counts[partner].amax(1) > 0)[:, None, None]
        paste &= mix[:, None, None]
        images = torch.where(paste[:, None], images[partner], images)
        labels = torch.where(paste, labels[partner], labels)

    # Region crops: only the main class's pixels, on black (drawn only when enabled, so that region=0 keeps the
    # random stream of the other augmentations).
    if config.region > 0:
        region = draw(b) < config.region
        main_now = _class_counts(labels).argmax(1)
        outside = (labels != main_now[:, None, None]) & region[:, None, None]
        images = images.masked_fill(outside[:, None], 0.0)
        labels = labels.masked_fill(outside, IGNORE)

    # Occlusion: a rectangle from the partner crop (same window) or a solid colour (no class).
    occlude = draw(b) < config.occlude
    if occlude.any():
        area = 0.1 + 0.35 * draw(b)
        aspect = torch.exp((draw(b) - 0.5) * 1.4)
        oh = (s * torch.sqrt(area * aspect)).clamp(2, s).long()
        ow = (s * torch.sqrt(area / aspect)).clamp(2, s).long()
        top = (draw(b) * (s - oh + 1)).long()
        left = (draw(b) * (s - ow + 1)).long()
        grid = torch.arange(s)
        rect = (
            (grid[None, :, None] >= top[:, None, None])
            & (grid[None, :, None] < (top + oh)[:, None, None])
            & (grid[None, None, :] >= left[:, None, None])
            & (grid[None, None, :] < (left + ow)[:, None, None])
        ) & occlude[:, None, None]
        solid = draw(b) < 0.3
        colour = draw(b, 3, 1, 1)
        fill = torch.where(solid[:, None, None, None], colour.expand(b, 3, s, s), images[partner])
        fill_labels = torch.where(solid[:, None, None], torch.full_like(labels, IGNORE), labels[partner])
        images = torch.where(rect[:, None], fill, images)
        labels = torch.where(rect, fill_labels, labels)

    # Shading: brightness, colour cast, a linear light ramp, noise.
    gain = config.brightness[0] + (config.brightness[1] - config.brightness[0]) * draw(b, 1, 1, 1)
    gain = gain * (1 + config.channel_gain * (2 * draw(b, 3, 1, 1) - 1))
    angle = 2 * math.pi * draw(b)
    ramp_axis = torch.linspace(-1, 1, s)
    ramp = (
        torch.cos(angle)[:, None, None] * ramp_axis[None, None, :]
        + torch.sin(angle)[:, None, None] * ramp_axis[None, :, None]
    )
    ramp = 1 + config.shading * draw(b)[:, None, None] * ramp
    images = images * gain * ramp[:, None]
    images = images + config.noise_std * torch.randn(images.shape, generator=generator)
    return images.clamp_(0.0, 1.0), labels


def _class_counts(labels: Int[Tensor, "B s s"]) -> Int[Tensor, "B 255"]:
    """Pixels per class label of each crop (IGNORE left out)."""
    flat = labels.reshape(labels.shape[0], -1)
    return torch.zeros(flat.shape[0], IGNORE + 1, dtype=torch.long).scatter_add_(1, flat, torch.ones_like(flat))[
        :, :IGNORE
    ]


def coverage(labels: Int[Tensor, "B s s"], num_classes: int) -> Float[Tensor, "B C"]:
    """Share of each crop's labelled pixels per class (rows sum to 1; all zero where no pixel has a class)."""
    b = labels.shape[0]
    flat = labels.view(b, -1).clamp(max=num_classes)
    counts = torch.zeros(b, num_classes + 1).scatter_add_(1, flat, torch.ones(flat.shape))[:, :num_classes]
    return counts / counts.sum(1, keepdim=True).clamp_min(1.0)
