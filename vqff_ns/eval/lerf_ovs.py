"""LERF-OVS in LangSplat's protocol: open-vocabulary mask IoU and localization accuracy on labelled frames.

The dataset (LangSplat's release of LERF scenes with polygon labels) is, per scene::

    <scene>/images/frame_00001.jpg ...        COLMAP images (plus sparse/0/), what the field is trained on
    label/<scene>/frame_00041.json           one file per labelled frame, next to
    label/<scene>/frame_00041.jpg            the frame itself

and each ``frame_XXXXX.json`` holds ``info.{height, width, name}`` (``name`` is the image file, ``frame_00041.jpg``)
and ``objects``, a list of ``{category, bbox: [x1, y1, x2, y2], segmentation: [[x, y], ...]}`` in pixels of that
image. Objects sharing a category are one prompt: the union of their polygons is its mask, any of their boxes
counts for localization.

Per labelled frame and per prompt (the categories of that frame only), LangSplat's evaluation
(``eval/evaluate_iou_loc.py`` of github.com/minghanqin/LangSplat) does, at each level (their 3 SAM levels; our
scales, or ``scales``):

* **mask IoU**: relevancy ``r`` (LERF's, canonical negatives), smoothed ``s = (box_30(r) + r) / 2`` (a 30 x 30 mean
  filter, border reflected as OpenCV's default), min-max normalized to ``n``, then ``clip(2 n - 1, 0, 1) > 0.4``,
  then a 7 x 7 majority vote (:func:`majority_smooth`); the level whose ``s`` has the highest maximum is chosen and
  its IoU with the polygon mask counts. mIoU is the mean over all (frame, prompt) pairs.
* **localization**: ``box_30(r)`` alone; the level with the highest maximum is chosen; LangSplat's literal rule
  counts a hit when any pixel that attains that maximum, as integer (x, y), lies in any of the prompt's boxes
  (corners sorted, edges inclusive). A VQ-FF's map is constant per superpixel, so after the mean filter many pixels
  can tie at the maximum and the literal rule gives it many chances; the VQ-FF authors' rule (``efficient-lerf``
  ``experiments/evaluate_localization.py``, our paper protocol's :func:`vqff_ns.eval.metrics.max_relevancy_pixel`)
  keeps one pixel, the lower median row and column of the tied pixels. Both are reported, each labelled.
  Accuracy = hits / (frame, prompt) pairs.

``variant="langsplat-v2"`` is LangSplatV2's ``eval_lerf.py`` instead: the mean filter is a 29 x 29
``AvgPool2d(stride 1, padding 14, count_include_pad=False)`` (a centred window, the mean of its pixels inside the
image; :func:`window_mean`) and the vote a 7 x 7 ``AvgPool2d(count_include_pad=False) > 0.5`` (:func:`average_vote`);
the rest (min-max, threshold, level choice, boxes) is LangSplat's.

Everything runs at the label image's resolution: relevancy maps of another size are resized to it (bilinear) before
smoothing, so the 30-pixel kernel means what it means in LangSplat's evaluation. The VQ-FF side scores the codebook
once per prompt and reads every labelled frame's per-scale relevancy through its tables
(:func:`vqff_ns.query.masks.superpixel_relevancy`); the dense side computes the same relevancy on every pixel of the
uncompressed (rendered or precomputed) maps.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from jaxtyping import Bool, Float
from numpy import ndarray
from torch import Tensor

from vqff_ns.eval.lerf_ovs_layout import (  # the protocol's layout writer, re-exported where its callers look
    mask_rectangles as mask_rectangles,
)
from vqff_ns.eval.lerf_ovs_layout import write_colmap_model as write_colmap_model
from vqff_ns.eval.lerf_ovs_layout import write_labelled_frame as write_labelled_frame
from vqff_ns.eval.lerf_ovs_layout import write_synthetic_lerf_ovs as write_synthetic_lerf_ovs
from vqff_ns.eval.masks import mask_iou
from vqff_ns.eval.metrics import max_relevancy_pixel
from vqff_ns.query.baseline import query_maps
from vqff_ns.query.masks import superpixel_relevancy

Box = tuple[float, float, float, float]
"""(x1, y1, x2, y2) as written in the label file (corners possibly swapped)."""

LANGSPLAT_THRESHOLD = 0.4
"""``--mask_thresh`` default of LangSplat's evaluation."""
LANGSPLAT_KERNEL = 30
"""Side of the mean filter in LangSplat's evaluation (pixels of the label image)."""
LANGSPLAT_MAJORITY_RADIUS = 3
"""Half-width of the majority vote on the thresholded mask (a 7 x 7 window)."""
LANGSPLAT_V2_KERNEL = 29
"""Side of LangSplatV2's mean filter (``AvgPool2d(29, stride=1, padding=14, count_include_pad=False)``)."""
VARIANTS = ("langsplat", "langsplat-v2")
"""Post-processing of the relevancy maps: LangSplat's ``evaluate_iou_loc.py`` or LangSplatV2's ``eval_lerf.py``."""
VARIANT_KERNELS = {"langsplat": LANGSPLAT_KERNEL, "langsplat-v2": LANGSPLAT_V2_KERNEL}
"""Each variant's mean filter side (pixels of the label image)."""
TIE_RULES = {
    "any_tie": "LangSplat's rule: a hit when any pixel tied at the maximum lies in any box",
    "median_tie": "the VQ-FF authors' rule: the lower median row and column of the tied pixels, in any box",
}
"""The two localization rules reported, keyed as in the report (``localization_accuracy`` is ``any_tie``)."""


# ---------------------------------------------------------------------- layout
@dataclass
class LabelledFrame:
    """One ``frame_XXXXX.json`` of LERF-OVS: the prompts of the frame with their masks and boxes."""

    path: Path
    """The label file."""
    name: str
    """Stem of ``info.name`` (``frame_00041``): the frame's name in a VQ-FF of the scene."""
    index: int
    """``int(number) - 1``: the frame's position among the scene's sorted images (how LangSplat picks renders)."""
    size: tuple[int, int]
    """(height, width) of the labelled image (``info``)."""
    masks: dict[str, Bool[ndarray, "H W"]] = field(default_factory=dict)
    """Category -> union of its polygons."""
    boxes: dict[str, list[Box]] = field(default_factory=dict)
    """Category -> its boxes."""

    @property
    def prompts(self) -> list[str]:
        return list(self.masks)


def polygon_mask(size: tuple[int, int], points: Sequence[Sequence[float]]) -> Bool[ndarray, "H W"]:
    """Pixels of a polygon in an image of size (H, W), as LangSplat rasterizes labels: vertices truncated to integers,
    interior and outline filled (``cv2.fillPoly``; a vertex (x, y) is pixel column x, row y).

    OpenCV comes with nerfstudio; without it Pillow draws the polygon, identical for axis-aligned edges and at most
    a pixel off along slanted ones.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) == 0:
        raise ValueError(f"a polygon must be [[x, y], ...], got an array of shape {pts.shape}")
    pts = pts.astype(np.int32)
    h, w = size
    try:
        import cv2
    except ImportError:
        from PIL import Image, ImageDraw

        image = Image.new("L", (w, h), 0)
        draw = ImageDraw.Draw(image)
        vertices = [(int(x), int(y)) for x, y in pts]
        if len(vertices) == 1:
            draw.point(vertices, fill=1)
        else:
            draw.polygon(vertices, fill=1, outline=1)
        return np.asarray(image) > 0
    mask = np.zeros((h, w), dtype=np.uint8)
    cv2.fillPoly(mask, [pts], 1)
    return mask > 0


def _frame_number(name: str, path: Path) -> int:
    match = re.search(r"(\d+)(?!.*\d)", Path(name).stem)
    if match is None:
        raise ValueError(f"{path}: info.name {name!r} has no frame number (expected frame_XXXXX.jpg)")
    return int(match.group(1))


def load_labelled_frame(path: str | Path) -> LabelledFrame:
    """Reads one ``frame_XXXXX.json`` (layout in the module docstring)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a readable LERF-OVS label file ({e})") from None
    info = data.get("info")
    if not isinstance(info, dict) or not info.get("height") or not info.get("width"):
        raise ValueError(f"{path}: needs info.height and info.width (the labelled image's size)")
    size = (int(info["height"]), int(info["width"]))
    name = str(info.get("name") or path.with_suffix(".jpg").name)
    objects = data.get("objects")
    if not isinstance(objects, list):
        raise ValueError(f"{path}: needs an 'objects' list of {{category, bbox, segmentation}}")
    frame = LabelledFrame(path, Path(name).stem, _frame_number(name, path) - 1, size)
    for k, obj in enumerate(objects):
        label = obj.get("category")
        if not isinstance(label, str) or not label.strip():
            raise ValueError(f"{path}: object {k} has no category")
        label = label.strip()
        try:
            box = np.asarray(obj["bbox"], dtype=np.float64).reshape(-1)
        except (KeyError, ValueError, TypeError):
            raise ValueError(f"{path}: object {k} ({label!r}) has no bbox [x1, y1, x2, y2]") from None
        if box.shape != (4,):
            raise ValueError(f"{path}: object {k} ({label!r}): bbox must be 4 numbers, got {box.size}")
        try:
            mask = polygon_mask(size, obj["segmentation"])
        except (KeyError, TypeError):
            raise ValueError(f"{path}: object {k} ({label!r}) has no segmentation polygon [[x, y], ...]") from None
        except ValueError as e:
            raise ValueError(f"{path}: object {k} ({label!r}): {e}") from None
        frame.masks[label] = frame.masks[label] | mask if label in frame.masks else mask
        frame.boxes.setdefault(label, []).append(tuple(float(v) for v in box))  # type: ignore[arg-type]
    return frame


def load_lerf_ovs(label_dir: str | Path) -> list[LabelledFrame]:
    """Every labelled frame of one scene: ``label/<scene>/frame_*.json``, sorted by name."""
    label_dir = Path(label_dir)
    if not label_dir.is_dir():
        raise FileNotFoundError(
            f"LERF-OVS label folder not found: {label_dir} (give label/<scene> of LangSplat's lerf_ovs release)"
        )
    paths = sorted(label_dir.glob("frame_*.json"))
    if not paths:
        raise ValueError(
            f"{label_dir}: no frame_*.json label files; --lerf-ovs.label-dir must be label/<scene> of the LERF-OVS "
            "release (frame_XXXXX.json next to frame_XXXXX.jpg)"
        )
    frames = [load_labelled_frame(p) for p in paths]
    if not any(f.prompts for f in frames):
        raise ValueError(f"{label_dir}: the label files hold no objects - nothing to evaluate")
    return frames


def match_frames(frames: Sequence[LabelledFrame], frame_names: Sequence[str]) -> list[int]:
    """Index in ``frame_names`` (a VQ-FF's frames) of each labelled frame, by name; raises naming the missing."""
    lookup = {n: i for i, n in enumerate(frame_names)}
    missing = [f.name for f in frames if f.name not in lookup]
    if missing:
        raise ValueError(
            f"the VQ-FF has no frame for the labelled frames {missing[:5]} (its frames look like "
            f"{list(frame_names[:3])}): quantize or export the scene's images including the labelled ones"
        )
    return [lookup[f.name] for f in frames]


# ---------------------------------------------------------------------- LangSplat's post-processing
def box_filter(x: Float[ndarray, "H W"], size: int = LANGSPLAT_KERNEL) -> Float[ndarray, "H W"]:
    """Mean over a size x size window, as ``cv2.filter2D`` with a constant kernel: the window of pixel p spans
    [p - size // 2, p + size - 1 - size // 2] (OpenCV's anchor for even sizes), borders reflected without repeating
    the edge (``BORDER_REFLECT_101``)."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.size == 0:
        raise ValueError(f"box_filter needs a non-empty [H, W] map, got {x.shape}")
    if size < 1:
        raise ValueError(f"the filter size must be >= 1, got {size}")
    if size == 1:
        return x.copy()
    before, after = size // 2, size - 1 - size // 2
    padded = _reflect101(x, before, after)
    c = np.cumsum(np.cumsum(padded, axis=0), axis=1)
    c = np.pad(c, ((1, 0), (1, 0)))
    h, w = x.shape
    total = c[size : size + h, size : size + w] - c[:h, size : size + w] - c[size : size + h, :w] + c[:h, :w]
    return total / (size * size)


def _reflect101(x: ndarray, before: int, after: int) -> ndarray:
    """Pad both axes by reflection about the edge pixels (``cba|abcd|dcb``); maps of one pixel repeat it."""
    for axis in (0, 1):
        n = x.shape[axis]
        if n == 1:
            x = np.repeat(x, before + after + 1, axis=axis)
            continue
        period = 2 * (n - 1)
        idx = np.arange(-before, n + after) % period
        idx = np.where(idx >= n, period - idx, idx)
        x = np.take(x, idx, axis=axis)
    return x


def smooth_relevancy(
    rel: Float[ndarray, "H W"], size: int = LANGSPLAT_KERNEL, variant: str = "langsplat"
) -> Float[ndarray, "H W"]:
    """LangSplat's smoothed relevancy for masks: the mean of the map and its size x size mean filter
    (:func:`mean_filter` of the variant)."""
    rel = np.asarray(rel, dtype=np.float64)
    return 0.5 * (mean_filter(rel, size, variant) + rel)


def majority_smooth(mask: Bool[ndarray, "H W"], radius: int = LANGSPLAT_MAJORITY_RADIUS) -> Bool[ndarray, "H W"]:
    """LangSplat's majority vote: pixel (i, j) becomes the more frequent value of rows [max(0, i - r), min(i + r + 1,
    H - 1)) x columns [max(0, j - r), min(j + r + 1, W - 1)) - their window, which never includes the last row or
    column - with ties (and empty windows) going to background."""
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 2:
        raise ValueError(f"a mask must be [H, W], got {m.shape}")
    h, w = m.shape
    c = np.pad(np.cumsum(np.cumsum(m.astype(np.int64), 0), 1), ((1, 0), (1, 0)))
    r0 = np.maximum(np.arange(h) - radius, 0)
    r1 = np.minimum(np.arange(h) + radius + 1, h - 1)
    c0 = np.maximum(np.arange(w) - radius, 0)
    c1 = np.minimum(np.arange(w) + radius + 1, w - 1)
    r1 = np.maximum(r1, r0)
    c1 = np.maximum(c1, c0)
    ones = c[r1][:, c1] - c[r0][:, c1] - c[r1][:, c0] + c[r0][:, c0]
    count = (r1 - r0)[:, None] * (c1 - c0)[None, :]
    return 2 * ones > count


def window_mean(x: Float[ndarray, "H W"], radius: int) -> Float[ndarray, "H W"]:
    """Mean over the pixels of the (2 radius + 1)-square window centred on each pixel that lie inside the map:
    ``torch.nn.AvgPool2d(2 radius + 1, stride=1, padding=radius, count_include_pad=False)``, LangSplatV2's filter."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.size == 0:
        raise ValueError(f"window_mean needs a non-empty [H, W] map, got {x.shape}")
    if radius < 0:
        raise ValueError(f"the window radius must be >= 0, got {radius}")
    h, w = x.shape
    c = np.pad(np.cumsum(np.cumsum(x, 0), 1), ((1, 0), (1, 0)))
    r0, r1 = np.maximum(np.arange(h) - radius, 0), np.minimum(np.arange(h) + radius + 1, h)
    c0, c1 = np.maximum(np.arange(w) - radius, 0), np.minimum(np.arange(w) + radius + 1, w)
    total = c[r1][:, c1] - c[r0][:, c1] - c[r1][:, c0] + c[r0][:, c0]
    return total / ((r1 - r0)[:, None] * (c1 - c0)[None, :])


def average_vote(mask: Bool[ndarray, "H W"], radius: int = LANGSPLAT_MAJORITY_RADIUS) -> Bool[ndarray, "H W"]:
    """LangSplatV2's vote: a pixel is kept when more than half of its centred window's in-image pixels are
    (``AvgPool2d(2 radius + 1, stride=1, padding=radius, count_include_pad=False)(mask) > 0.5``)."""
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 2:
        raise ValueError(f"a mask must be [H, W], got {m.shape}")
    return window_mean(m.astype(np.float64), radius) > 0.5


def mean_filter(rel: Float[ndarray, "H W"], size: int, variant: str = "langsplat") -> Float[ndarray, "H W"]:
    """The variant's mean filter of side ``size``: LangSplat's :func:`box_filter` (OpenCV, reflected borders) or
    LangSplatV2's :func:`window_mean` (radius ``size // 2``; its 29 is odd, so the window is centred)."""
    if variant == "langsplat":
        return box_filter(rel, size)
    if variant == "langsplat-v2":
        return window_mean(rel, size // 2)
    raise ValueError(f"unknown LERF-OVS variant {variant!r}; use one of {', '.join(VARIANTS)}")


def relevancy_mask(
    smoothed: Float[ndarray, "H W"],
    threshold: float = LANGSPLAT_THRESHOLD,
    majority_radius: int = LANGSPLAT_MAJORITY_RADIUS,
    variant: str = "langsplat",
) -> Bool[ndarray, "H W"]:
    """LangSplat's mask of a smoothed relevancy map: min-max normalized to n, ``clip(2 n - 1, 0, 1) > threshold``,
    then the variant's vote (:func:`majority_smooth` or :func:`average_vote`; ``majority_radius`` 0 skips it)."""
    s = np.asarray(smoothed, dtype=np.float64)
    n = (s - s.min()) / (s.max() - s.min() + 1e-9)
    mask = np.clip(2.0 * n - 1.0, 0.0, 1.0) > threshold
    if majority_radius <= 0:
        return mask
    return average_vote(mask, majority_radius) if variant == "langsplat-v2" else majority_smooth(mask, majority_radius)


def in_box(x: float, y: float, box: Box) -> bool:
    """Whether integer pixel (x = column, y = row) lies in a box whose corners may be swapped (edges inclusive)."""
    x1, y1, x2, y2 = box
    return min(x1, x2) <= x <= max(x1, x2) and min(y1, y2) <= y <= max(y1, y2)


@dataclass
class PromptScore:
    """One (frame, prompt) pair scored by LangSplat's rules."""

    iou: float
    """Mask IoU at the level chosen for masks."""
    mask_level: int
    """Level (index into the candidate levels' scale ids) chosen for the mask: highest max of the smoothed map."""
    hit: bool
    """Localization, LangSplat's rule: any maximum of the mean-filtered map at the chosen level lies in a box."""
    loc_level: int
    """Level chosen for localization: highest max of the mean-filtered map."""
    pixel: tuple[int, int]
    """(x, y) of the first maximum at the localization level (for the report)."""
    hit_median: bool = False
    """Localization, the VQ-FF authors' rule: the lower-median tied pixel (``median_pixel``) lies in a box."""
    median_pixel: tuple[int, int] = (0, 0)
    """(x, y) of the lower median row and column of the pixels tied at the maximum."""
    ties: int = 1
    """Pixels tied at the maximum of the mean-filtered map at the localization level."""


def predicted_mask(
    relevancy_levels: Float[ndarray, "L H W"],
    threshold: float = LANGSPLAT_THRESHOLD,
    kernel: int = LANGSPLAT_KERNEL,
    majority_radius: int = LANGSPLAT_MAJORITY_RADIUS,
    variant: str = "langsplat",
) -> tuple[Bool[ndarray, "H W"], int, list[Float[ndarray, "H W"]]]:
    """The protocol's mask of one prompt: (the mask at the level whose smoothed map peaks highest, that level, every
    level's mean-filtered map for localization)."""
    rel = np.asarray(relevancy_levels, dtype=np.float64)
    filtered = [mean_filter(r, kernel, variant) for r in rel]
    smoothed = [0.5 * (f + r) for f, r in zip(filtered, rel, strict=True)]
    level = int(np.argmax([s.max() for s in smoothed]))
    return relevancy_mask(smoothed[level], threshold, majority_radius, variant), level, filtered


def score_prompt(
    relevancy_levels: Float[ndarray, "L H W"],
    gt_mask: Bool[ndarray, "H W"],
    boxes: Sequence[Box],
    threshold: float = LANGSPLAT_THRESHOLD,
    kernel: int = LANGSPLAT_KERNEL,
    majority_radius: int = LANGSPLAT_MAJORITY_RADIUS,
    variant: str = "langsplat",
) -> PromptScore:
    """Mask IoU and localization (both tie rules) of one prompt on one frame from its relevancy at each level."""
    rel = np.asarray(relevancy_levels, dtype=np.float64)
    if rel.ndim != 3 or rel.shape[1:] != np.asarray(gt_mask).shape:
        raise ValueError(
            f"relevancy must be [L, H, W] at the label's size {np.asarray(gt_mask).shape}, got {rel.shape}"
        )
    mask, mask_level, filtered = predicted_mask(rel, threshold, kernel, majority_radius, variant)
    iou = mask_iou(mask, np.asarray(gt_mask, dtype=bool))
    loc_level = int(np.argmax([f.max() for f in filtered]))
    f = filtered[loc_level]
    ys, xs = np.nonzero(f == f.max())
    hit = any(in_box(float(x), float(y), b) for x, y in zip(xs, ys, strict=True) for b in boxes)
    row, col = max_relevancy_pixel(f)
    hit_median = any(in_box(float(col), float(row), b) for b in boxes)
    return PromptScore(iou, mask_level, hit, loc_level, (int(xs[0]), int(ys[0])), hit_median, (col, row), int(len(ys)))


def check_same_aspect(map_size: tuple[int, int], label_size: tuple[int, int], what: str) -> None:
    """Raises unless maps of (h, w) are a resize of labels of (H, W): the aspect ratios agree to within a map pixel
    in each dimension (|h W - w H| <= H + W, what rounding a downscale leaves). A VQ-FF exported from other images
    than the labelled ones (a scene's original captures vs a cropped or undistorted release of it, say) would
    otherwise be stretched onto the labels silently."""
    (h, w), (big_h, big_w) = map_size, label_size
    if abs(h * big_w - w * big_h) > big_h + big_w:
        raise ValueError(
            f"{what}: the maps are {w}x{h} but the labels {big_w}x{big_h}, another aspect ratio - the VQ-FF was not "
            "made from the labelled images (export or quantize the images the labels were drawn on)"
        )


def resize_maps(maps: Float[Tensor, "L h w"], size: tuple[int, int]) -> Float[ndarray, "L H W"]:
    """Relevancy maps at the label's (H, W): bilinear (half-pixel centres), unchanged when the size matches.

    Raises:
        ValueError: the maps' aspect ratio is not the label's (:func:`check_same_aspect`).
    """
    maps = torch.as_tensor(maps, dtype=torch.float32)
    check_same_aspect(tuple(maps.shape[1:]), tuple(size), "LERF-OVS")
    if tuple(maps.shape[1:]) != tuple(size):
        maps = torch.nn.functional.interpolate(maps[None], size=size, mode="bilinear", align_corners=False)[0]
    return maps.cpu().numpy()


# ---------------------------------------------------------------------- relevancy of a labelled frame
def vqff_relevancy(
    feature_set, labels: ndarray, positive: Float[ndarray, " D"], negatives: Float[ndarray, "Q D"], frames: list[int]
) -> dict[int, Float[Tensor, "M h w"]]:
    """Per-scale relevancy of some frames through the VQ-FF: the codebook scored once, read through the tables."""

    per_superpixel = superpixel_relevancy(feature_set, positive, negatives, frames)  # [n, M, S]
    out = {}
    for k, i in enumerate(frames):
        lab = labels[i].astype(np.int64)
        out[i] = torch.from_numpy(per_superpixel[k][:, lab])  # [M, h, w]
    return out


@torch.no_grad()
def per_scale_map_relevancy(
    features: Float[Tensor, "M h w D"], positive: Float[ndarray, " D"], negatives: Float[ndarray, "Q D"]
) -> Float[Tensor, "M h w"]:
    """Per-scale relevancy of every pixel of uncompressed maps (one scale at a time), on the CPU."""
    if features.ndim != 4:
        raise ValueError(f"features must be [M, H, W, D], got {tuple(features.shape)}")
    pos = torch.as_tensor(np.asarray(positive, dtype=np.float32))
    neg = torch.as_tensor(np.asarray(negatives, dtype=np.float32))
    # query_maps of one scale is that scale's map: every level is a candidate here, not only the best.
    return torch.stack([query_maps(features[s : s + 1].float(), pos, neg)[2] for s in range(features.shape[0])])


class LERFOVSAccumulator:
    """LangSplat's scores of the labelled frames, VQ-FF and dense side by side.

    Args:
        frames: the labelled frames.
        views: for each, its frame index in the VQ-FF (and the dense source).
        positives: prompt -> [D] embedding.
        negatives: [Q, D].
        scales: candidate levels (scale indices; None: all).
        threshold, kernel, majority_radius: LangSplat's post-processing (defaults theirs; kernel None: the
            variant's, 30 or 29).
        variant: 'langsplat' (``evaluate_iou_loc.py``) or 'langsplat-v2' (``eval_lerf.py``).
    """

    METHODS = ("vqff", "dense")

    def __init__(
        self,
        frames: Sequence[LabelledFrame],
        views: Sequence[int],
        positives: dict[str, ndarray],
        negatives: ndarray,
        scales: Sequence[int] | None = None,
        threshold: float = LANGSPLAT_THRESHOLD,
        kernel: int | None = None,
        majority_radius: int = LANGSPLAT_MAJORITY_RADIUS,
        variant: str = "langsplat",
    ) -> None:
        if variant not in VARIANTS:
            raise ValueError(f"unknown LERF-OVS variant {variant!r}; use one of {', '.join(VARIANTS)}")
        if len(frames) != len(views):
            raise ValueError(f"{len(frames)} labelled frames but {len(views)} views")
        missing = sorted({p for f in frames for p in f.prompts} - set(positives))
        if missing:
            raise ValueError(f"no embedding for the prompts {missing[:5]}")
        self.frames, self.views = list(frames), list(views)
        self.positives, self.negatives = positives, np.asarray(negatives, dtype=np.float32)
        self.scales = None if scales is None else [int(s) for s in scales]
        self.variant = variant
        self.kernel = VARIANT_KERNELS[variant] if kernel is None else int(kernel)
        self.threshold, self.majority_radius = threshold, majority_radius
        self.scores: dict[str, dict[tuple[int, str], PromptScore]] = {m: {} for m in self.METHODS}

    def _levels(self, maps: Tensor) -> Tensor:
        return maps if self.scales is None else maps[self.scales]

    def _score(self, method: str, k: int, prompt: str, maps: Tensor) -> None:
        frame = self.frames[k]
        rel = resize_maps(self._levels(maps), frame.size)
        self.scores[method][(k, prompt)] = score_prompt(
            rel,
            frame.masks[prompt],
            frame.boxes[prompt],
            self.threshold,
            self.kernel,
            self.majority_radius,
            self.variant,
        )

    def add_vqff(self, vqff, set_name: str | None = None) -> None:
        """Scores every (frame, prompt) through the VQ-FF (one codebook scoring per prompt)."""
        fs = vqff.feature_set(set_name)
        for prompt in sorted({p for f in self.frames for p in f.prompts}):
            ks = [k for k, f in enumerate(self.frames) if prompt in f.masks]
            maps = vqff_relevancy(fs, vqff.labels, self.positives[prompt], self.negatives, [self.views[k] for k in ks])
            for k in ks:
                self._score("vqff", k, prompt, maps[self.views[k]])

    def add_dense(self, k: int, features: Float[Tensor, "M h w D"]) -> None:
        """Scores the prompts of labelled frame k on its uncompressed maps."""
        for prompt in self.frames[k].prompts:
            self._score(
                "dense", k, prompt, per_scale_map_relevancy(features, self.positives[prompt], self.negatives).cpu()
            )

    def report(self) -> dict[str, Any]:
        pairs = [(k, p) for k, f in enumerate(self.frames) for p in f.prompts]
        methods = {}
        for method, scores in self.scores.items():
            if len(scores) != len(pairs):
                continue
            methods[method] = {
                "miou": float(np.mean([scores[q].iou for q in pairs])),
                "localization_accuracy": float(np.mean([scores[q].hit for q in pairs])),
                "localization_accuracy_median_tie": float(np.mean([scores[q].hit_median for q in pairs])),
                "median_tied_pixels": float(np.median([scores[q].ties for q in pairs])),
            }
        return {
            "num_frames": len(self.frames),
            "num_prompts": len(pairs),
            "prompts": sorted({p for _, p in pairs}),
            "variant": self.variant,
            "tie_rules": {
                "localization_accuracy": TIE_RULES["any_tie"],
                "localization_accuracy_median_tie": TIE_RULES["median_tie"],
            },
            "threshold": self.threshold,
            "kernel": self.kernel,
            "majority_radius": self.majority_radius,
            "scales": self.scales,
            "methods": methods,
            "pairs": [
                {
                    "frame": self.frames[k].name,
                    "prompt": p,
                    **{
                        m: {
                            "iou": s[(k, p)].iou,
                            "hit": s[(k, p)].hit,
                            "hit_median_tie": s[(k, p)].hit_median,
                            "mask_level": s[(k, p)].mask_level,
                            "loc_level": s[(k, p)].loc_level,
                            "pixel": list(s[(k, p)].pixel),
                            "median_pixel": list(s[(k, p)].median_pixel),
                            "tied_pixels": s[(k, p)].ties,
                        }
                        for m, s in self.scores.items()
                        if (k, p) in s
                    },
                }
                for k, p in pairs
            ],
        }


# ---------------------------------------------------------------------- writing the layout (synthetic data)
