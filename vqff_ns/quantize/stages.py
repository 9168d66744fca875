"""The stages of multistage vector quantization (paper Sec. 4.2, Fig. 2) and the file they assemble into.

Per frame, :func:`local_stage`: superpixels on the RGB frame (shared by all scales and feature sets), at the
feature maps' resolution (the paper) or at the image's (``label_resolution='image'``: masks follow object edges at
full resolution while the features stay at 1/f), and local quantization (spherical mean per superpixel and scale,
each feature pixel weighted by how much of the superpixel it carries); per batch of B consecutive frames,
:func:`global_stage`: spherical k-means over the batch's pooled local codebooks, per scale, K = ceil(alpha * pooled
size); then :func:`assemble` joins the batches into a :class:`~vqff_ns.vqff.VQFeatureField`. Pure functions of
their inputs and the :class:`QuantizerConfig`: the driver (``quantizer.py``) streams frames through them.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from jaxtyping import Float, Int, UInt8
from numpy import ndarray
from torch import Tensor

from vqff_ns.errors import InputError
from vqff_ns.quantize.config import QUANTIZER_PRESETS, QuantizerConfig, quantizer_config_from_dict
from vqff_ns.quantize.kmeans import KMeansConfig, num_clusters, spherical_kmeans
from vqff_ns.quantize.local import SuperpixelWeights, local_quantize, superpixel_feature_weights
from vqff_ns.quantize.split import split_partition
from vqff_ns.quantize.superpixels import (
    compute_superpixels,
    feature_guide,
    patch_labels,
    patch_size_for_segments,
    resize_image,
)
from vqff_ns.vqff import (
    DEFAULT_THRESHOLD,
    RANDOM_WEIGHTS_THRESHOLD,
    DepthSet,
    FeatureSet,
    VQFeatureField,
    label_dtype,
    smallest_uint_dtype,
)

__all__ = [  # the settings live in quantize/config.py; imported from here too
    "QUANTIZER_PRESETS",
    "FeatureSetInfo",
    "FrameInput",
    "LocalFrame",
    "Partition",
    "QuantizedBatch",
    "QuantizerConfig",
    "assemble",
    "check_frame",
    "frame_partition",
    "frame_partition_ahead",
    "global_stage",
    "local_stage",
    "partition_needs_features",
    "quantize_batch",
    "quantizer_config_from_dict",
    "query_threshold",
]


@dataclass
class FrameInput:
    """One frame to quantize: its RGB image and its feature maps per feature set."""

    name: str
    """Frame name (image stem)."""
    image: UInt8[ndarray, "H0 W0 3"]
    """RGB image for superpixels at its full resolution: with label_resolution 'image' the superpixels (and so the
    masks) are computed at this resolution (over label_downscale) while the features stay at theirs; with
    'features' it is resized to the feature maps'."""
    features: dict[str, Float[Tensor, "M H W D"]]
    """Feature maps per feature set; all sets share (H, W)."""
    camera_to_world: Float[ndarray, "4 4"] | None = None
    """Pose, if known."""
    origin: str | None = None
    """Where the feature maps come from (a file, a trained run), named in errors about them."""
    depth: Float[ndarray, "h w"] | None = None
    """Optional depth along each pixel's unit ray, in the units of ``camera_to_world`` (NaN/inf where unknown); with
    ``depth_intrinsics`` it becomes the file's depth set (:class:`vqff_ns.vqff.DepthSet`)."""
    depth_intrinsics: tuple[float, float, float, float] | None = None
    """fx, fy, cx, cy of the view in the depth map's pixels (with ``depth``)."""


@dataclass
class QuantizedBatch:
    """The compressed result of one batch of frames (what a shard holds)."""

    frame_names: list[str]
    labels: Int[ndarray, "B H W"]
    counts: Int[ndarray, "B S"]
    codebooks: dict[str, Float[ndarray, "M K D"]]
    """Per feature set: the batch's global codebook at each scale (float16)."""
    tables: dict[str, Int[ndarray, "B M S"]]
    """Per feature set: code (within the batch's block of the scale) of each superpixel."""
    camera_to_worlds: Float[ndarray, "B 4 4"] | None = None
    timings: dict[str, float] = field(default_factory=dict)
    feature_size: tuple[int, int] | None = None
    """(h, w) of the feature maps when the label maps are finer; None: the labels' own."""
    depth: Float[ndarray, "B h w"] | None = None
    """float16 depth of the batch's views (all NaN for a view without), when any view has one."""
    depth_intrinsics: Float[ndarray, "B 4"] | None = None
    """fx, fy, cx, cy per view with ``depth`` (NaN for a view without)."""

    def to_tensors(self) -> dict[str, ndarray]:
        out: dict[str, ndarray] = {"labels": self.labels, "counts": self.counts}
        if self.camera_to_worlds is not None:
            out["camera_to_worlds"] = self.camera_to_worlds.astype(np.float32)
        if self.depth is not None:
            out["depth"] = self.depth.astype(np.float16)
            out["depth_intrinsics"] = self.depth_intrinsics.astype(np.float32)
        for name in self.codebooks:
            out[f"codebook/{name}"] = self.codebooks[name]
            out[f"tables/{name}"] = self.tables[name]
        return {k: np.ascontiguousarray(v) for k, v in out.items()}

    @classmethod
    def from_tensors(cls, tensors: dict[str, ndarray], meta: dict[str, Any]) -> QuantizedBatch:
        names = meta["sets"]
        return cls(
            frame_names=list(meta["frame_names"]),
            labels=tensors["labels"],
            counts=tensors["counts"],
            codebooks={n: tensors[f"codebook/{n}"] for n in names},
            tables={n: tensors[f"tables/{n}"] for n in names},
            camera_to_worlds=tensors.get("camera_to_worlds"),
            timings=dict(meta.get("timings", {})),
            feature_size=tuple(meta["feature_size"]) if meta.get("feature_size") else None,
            depth=tensors.get("depth"),
            depth_intrinsics=tensors.get("depth_intrinsics"),
        )


def frame_partition(
    image: UInt8[ndarray, "H0 W0 3"],
    size: tuple[int, int],
    config: QuantizerConfig,
    guide: Float[ndarray, "h w k"] | None = None,
) -> tuple[Int[ndarray, "H W"], int]:
    """Local quantization regions of one frame whose feature maps are ``size`` (h, w): superpixels or the patch
    grid, at :meth:`QuantizerConfig.label_size`, with the settings :meth:`QuantizerConfig.fitted` gives there.
    ``guide``: :func:`~vqff_ns.quantize.superpixels.feature_guide` of the frame, for feature-aware superpixels."""
    image = np.asarray(image)
    target = config.label_size(image.shape[:2], size)
    config, _ = config.fitted(*target, size)
    if config.local_quantizer == "patch":
        patch = config.patch_size
        if patch is None:
            patch = patch_size_for_segments(size[0], size[1], config.superpixels.n_superpixels)
        return patch_labels(size[0], size[1], patch)
    if config.label_resolution == "image" and config.label_downscale > 1 and image.dtype == np.uint8:
        image = resize_image(image[..., :3], target)
    return compute_superpixels(image, config.superpixels, size=target, guide=guide)


@dataclass(frozen=True, eq=False)
class Partition:
    """A frame's local quantization regions computed from its image alone (:func:`frame_partition_ahead`), for
    :func:`local_stage` to use when the frame's feature maps arrive."""

    labels: Int[ndarray, "H W"]
    """Superpixel (or patch) id of each label-map pixel."""
    segments: int
    """Number of regions."""
    weights: SuperpixelWeights | None
    """:func:`~vqff_ns.quantize.local.superpixel_feature_weights` when the labels are finer than the feature maps."""
    feature_size: tuple[int, int]
    """(h, w) of the feature maps it was computed for (what the source announced); :func:`local_stage` checks the
    frame's real maps against it."""


def frame_partition_ahead(
    image: UInt8[ndarray, "H0 W0 3"], size: tuple[int, int], config: QuantizerConfig
) -> Partition:
    """:func:`frame_partition` plus, for label maps finer than the feature maps, their
    :func:`~vqff_ns.quantize.local.superpixel_feature_weights` (on the CPU): all of a frame's local quantization that
    needs only its image, for worker threads ahead of its feature maps (``quantize.runner.BatchRunner``). No weights
    where the superpixels will be split (:func:`local_stage` computes them for the split labels)."""
    size = (int(size[0]), int(size[1]))
    labels, segments = frame_partition(image, size, config)
    weights = None
    if tuple(labels.shape) != size and not _splits(config, labels.shape, size):
        weights = superpixel_feature_weights(labels, segments, size, config.upsample_weights)
    return Partition(labels, segments, weights, size)


def _splits(config: QuantizerConfig, label_size: tuple[int, int], size: tuple[int, int]) -> bool:
    """Whether ``config`` splits superpixels (:func:`~vqff_ns.quantize.split.split_partition`) of (H, W) label maps
    over (h, w) feature maps: a split fraction given or fitted there above 0."""
    fitted, _ = config.fitted(*label_size, size)
    return fitted.local_quantizer == "superpixel" and bool(fitted.superpixels.split_fraction)


def partition_needs_features(config: QuantizerConfig) -> bool:
    """Whether a frame's superpixels depend on its feature maps (feature-aware superpixels), so they cannot be
    computed ahead from the image alone."""
    return config.local_quantizer == "superpixel" and config.superpixels.feature_components > 0


@dataclass
class LocalFrame:
    """One frame after local quantization: its partition and its local codebooks (the maps are gone)."""

    name: str
    labels: Int[ndarray, "H W"]
    num_segments: int
    codebooks: dict[str, Float[Tensor, "M S D"]]
    """Per feature set: spherical mean of every superpixel at every scale (on the quantization device)."""
    camera_to_world: Float[ndarray, "4 4"] | None
    timings: dict[str, float]
    feature_size: tuple[int, int] | None = None
    """(h, w) of the feature maps when the labels are finer; None: the labels' own."""
    depth: Float[ndarray, "h w"] | None = None
    """The frame's depth (``FrameInput.depth``), float16."""
    depth_intrinsics: tuple[float, float, float, float] | None = None


def _non_finite_error(frame: FrameInput, set_name: str, features: Tensor) -> InputError:
    """The error for a frame whose feature maps hold NaN/Inf: where the first one is and what to fix."""
    bad = ~torch.isfinite(features)
    m, y, x, _ = (int(v) for v in torch.nonzero(bad)[0]) if features.ndim == 4 else (0, 0, 0, 0)
    origin = frame.origin or "the features given for this frame"
    return InputError(
        f"frame {frame.name!r}, feature set {set_name!r}: {int(bad.sum())} of {features.numel()} feature values are "
        f"NaN or Inf (the first at scale {m}, pixel row {y}, column {x}); feature maps must be finite: fix {origin}"
    )


def check_frame(frame: FrameInput, expected_sets: Sequence[str] | None) -> tuple[int, int]:
    """Validates one frame's feature maps; returns their (H, W)."""
    names = list(frame.features)
    if not names:
        raise InputError(f"frame {frame.name!r} has no feature maps")
    if expected_sets is not None and sorted(names) != sorted(expected_sets):
        raise InputError(f"frame {frame.name!r} has feature sets {names}, expected {list(expected_sets)}")
    size = None
    for name, feat in frame.features.items():
        if feat.ndim != 4:
            raise InputError(
                f"frame {frame.name!r}, set {name!r}: features must be [M, H, W, D], got {tuple(feat.shape)}"
            )
        if size is None:
            size = tuple(feat.shape[1:3])
        elif tuple(feat.shape[1:3]) != size:
            raise InputError(
                f"frame {frame.name!r}, set {name!r}: feature maps are {tuple(feat.shape[1:3])}, expected {size} "
                "(all feature sets of a frame must share one resolution)"
            )
    return size


def local_stage(
    frame: FrameInput,
    config: QuantizerConfig,
    expected_sets: Sequence[str] | None = None,
    partition: Partition | Future[Partition] | None = None,
) -> LocalFrame:
    """Superpixels and local quantization of one frame; afterwards its feature maps can be freed.

    ``partition``: the frame's :func:`frame_partition_ahead`, or a future of it computed elsewhere (the batch runner
    runs them on worker threads while frames render); its "superpixels" time is then the time spent waiting for it,
    and "split" the superpixel splitting's.
    If it was computed for another feature-map size than the frame's (its ``feature_size``, what the source
    announced), the partition is recomputed here with a warning (the file is the same, only slower).
    """
    size = check_frame(frame, expected_sets)
    label_size = config.label_size(np.asarray(frame.image).shape[:2], size)
    config, _ = config.fitted(*label_size, size)
    device = torch.device(config.device)
    t = time.perf_counter()
    guide = None
    weights = None
    if partition_needs_features(config):
        coarsest = next(iter(frame.features.values()))[-1]
        guide = feature_guide(coarsest.to(device), config.superpixels.feature_components)
        partition = None  # superpixels ahead cannot see the features
    if partition is None:
        labels, segments = frame_partition(frame.image, size, config, guide)
    else:
        if isinstance(partition, Future):
            partition = partition.result()
        labels, segments, weights = partition.labels, partition.segments, partition.weights
        # With labels at the image's resolution a wrong feature-map size changes the weights, not the label shape.
        claimed = tuple(partition.feature_size)
        if tuple(labels.shape) != tuple(label_size) or claimed != tuple(size):
            ahead = claimed if tuple(labels.shape) == tuple(label_size) else tuple(labels.shape)
            warnings.warn(  # the source guessed the feature-map size wrong: redo it here
                f"frame {frame.name}: the superpixels computed ahead are {ahead} but its feature maps are "
                f"{tuple(size)}; recomputing them in the main thread (the source's superpixel_input() should give the "
                "feature-map size; the file is unaffected, only slower)",
                stacklevel=2,
            )
            labels, segments = frame_partition(frame.image, size, config, guide)
            weights = None
    t_sp = time.perf_counter() - t
    t = time.perf_counter()
    # Superpixel splitting (SuperpixelConfig.split_fraction; the partition itself when off). Its end copies the labels
    # to the host, so its time is the device's too.
    labels, segments, weights = split_partition(labels, segments, weights, frame.features, config)
    t_split = time.perf_counter() - t
    t = time.perf_counter()
    labels_t = torch.from_numpy(labels).to(device)
    if tuple(labels.shape) == tuple(size):
        weights = None
    elif weights is None:
        weights = superpixel_feature_weights(labels, segments, size, config.upsample_weights)
    if weights is not None:
        weights = weights.to(device)
    codebooks = {
        name: local_quantize(feat.to(device), labels_t, segments, weights, deterministic=config.deterministic)
        for name, feat in frame.features.items()
    }
    for name, codebook in codebooks.items():
        # A NaN or Inf anywhere in the maps makes its superpixel's spherical mean NaN: checking the small local
        # codebook covers every source (files, synthetic, rendered fields) without another pass over the maps.
        if not bool(torch.isfinite(codebook).all()):
            raise _non_finite_error(frame, name, frame.features[name])
    _sync(device)
    return LocalFrame(
        frame.name,
        labels,
        segments,
        codebooks,
        frame.camera_to_world,
        {"superpixels": t_sp, "split": t_split, "local": time.perf_counter() - t},
        feature_size=None if weights is None else tuple(int(v) for v in size),
        **_frame_depth(frame),
    )


def _frame_depth(frame: FrameInput) -> dict[str, Any]:
    """``depth`` and ``depth_intrinsics`` of a :class:`LocalFrame` from its frame, checked."""
    if frame.depth is None:
        return {}
    depth = np.asarray(frame.depth)
    k = frame.depth_intrinsics
    if depth.ndim != 2 or depth.dtype.kind != "f" or 0 in depth.shape:
        raise InputError(f"frame {frame.name!r}: its depth must be a float map [h, w], got {depth.dtype} {depth.shape}")
    if k is None or len(k) != 4 or not np.isfinite(k).all() or min(k[0], k[1]) <= 0:
        raise InputError(
            f"frame {frame.name!r}: its depth comes without intrinsics fx, fy, cx, cy (focal lengths > 0), got {k}"
        )
    if frame.camera_to_world is None:
        raise InputError(f"frame {frame.name!r}: its depth comes without a pose (camera_to_world)")
    with np.errstate(over="ignore"):  # depths past float16's range become inf: no point
        return {"depth": depth.astype(np.float16), "depth_intrinsics": tuple(float(v) for v in k)}


def _cluster(pooled: Float[Tensor, "M n D"], k: int, config: KMeansConfig) -> tuple[ndarray, ndarray]:
    """Spherical k-means of each scale's pooled local vectors -> (codebook [M, K', D], assignments [M, n]).

    A superpixel whose features are all zero (a field renders zero where its rays hit nothing of weight, e.g. past
    the scene box) has no direction: it would seed centres that stay zero and, all cosines tying, take code 0, a
    real feature. Such vectors are left out of the clustering and get one all-zero code appended after the K
    centres (decoded as zero, relevancy 0.5 against any query: what the field's zero pixels score), so K' = K + 1;
    a scale with fewer than K non-zero vectors clusters those into as many centres and pads with zero rows. A batch
    without zero vectors is clustered as one batched problem and gives the same file as before."""
    zero = pooled.abs().amax(dim=2) == 0  # [M, n]
    if not bool(zero.any()):
        result = spherical_kmeans(pooled, k, config)
        return result.codebook.cpu().numpy(), result.assignments.cpu().numpy()
    m, n, d = pooled.shape
    codebook = np.zeros((m, k + 1, d), dtype=np.float32)
    assignments = np.full((m, n), k, dtype=np.int64)  # the zero code
    for scale in range(m):
        valid = torch.nonzero(~zero[scale])[:, 0]
        if len(valid) == 0:
            continue
        result = spherical_kmeans(pooled[scale, valid], min(k, len(valid)), config)
        codebook[scale, : result.codebook.shape[1]] = result.codebook[0].cpu().numpy()
        assignments[scale, valid.cpu().numpy()] = result.assignments[0].cpu().numpy()
    return codebook, assignments


def global_stage(frames: Sequence[LocalFrame], config: QuantizerConfig) -> QuantizedBatch:
    """Global quantization of a batch: spherical k-means over the pooled local codebooks, per set and scale."""
    if not frames:
        raise ValueError("a batch needs at least one frame")
    size = frames[0].labels.shape
    set_names = list(frames[0].codebooks)
    for f in frames:
        if f.labels.shape != size:
            raise ValueError(
                f"frame {f.name!r} has maps of {f.labels.shape}, expected {size} (all frames must share one resolution)"
            )
        if list(f.codebooks) != set_names:
            raise ValueError(f"frame {f.name!r} has feature sets {list(f.codebooks)}, expected {set_names}")
        if f.feature_size != frames[0].feature_size:
            raise ValueError(
                f"frame {f.name!r} has feature maps of {f.feature_size or f.labels.shape}, expected "
                f"{frames[0].feature_size or size} (all frames must share one resolution)"
            )
    device = torch.device(config.device)
    seg_counts = [f.num_segments for f in frames]
    s_max = max(seg_counts)
    counts = np.zeros((len(frames), s_max), dtype=np.int32)
    for i, f in enumerate(frames):
        counts[i, : f.num_segments] = np.bincount(f.labels.reshape(-1), minlength=f.num_segments)
    timings = {
        "superpixels": sum(f.timings["superpixels"] for f in frames),
        "split": sum(f.timings.get("split", 0.0) for f in frames),
        "local": sum(f.timings["local"] for f in frames),
        "global": 0.0,
    }
    codebooks: dict[str, ndarray] = {}
    tables: dict[str, ndarray] = {}
    for name in set_names:
        t = time.perf_counter()
        pooled = torch.cat([f.codebooks[name] for f in frames], dim=1)  # [M, n, D]
        n = pooled.shape[1]
        k = num_clusters(n, config.alpha) if config.codebook_size is None else min(config.codebook_size, n)
        codebook, assignments = _cluster(pooled, k, config.kmeans)  # [M, K', D], [M, n]
        _sync(device)
        timings["global"] += time.perf_counter() - t
        m = pooled.shape[0]
        batch_tables = np.zeros((len(frames), m, s_max), dtype=smallest_uint_dtype(codebook.shape[1] - 1))
        start = 0
        for i, s in enumerate(seg_counts):
            batch_tables[i, :, :s] = assignments[:, start : start + s]
            start += s
        codebooks[name] = codebook.astype(np.float16)
        tables[name] = batch_tables
    poses = [f.camera_to_world for f in frames]
    depth, depth_intrinsics = _stack_depth(
        [f.name for f in frames], [f.depth for f in frames], [f.depth_intrinsics for f in frames]
    )
    return QuantizedBatch(
        frame_names=[f.name for f in frames],
        labels=np.stack([f.labels for f in frames]).astype(label_dtype(s_max)),
        counts=counts,
        codebooks=codebooks,
        tables=tables,
        camera_to_worlds=None if any(p is None for p in poses) else np.stack(poses).astype(np.float32),
        timings=timings,
        feature_size=frames[0].feature_size,
        depth=depth,
        depth_intrinsics=depth_intrinsics,
    )


def _stack_depth(
    names: Sequence[str], maps: Sequence[ndarray | None], intrinsics: Sequence[Any]
) -> tuple[ndarray | None, ndarray | None]:
    """Views' depth maps stacked [B, h, w] float16 and intrinsics [B, 4] (NaN for views without); (None, None) when
    no view has depth. All maps must share one size."""
    given = [i for i, d in enumerate(maps) if d is not None]
    if not given:
        return None, None
    size = maps[given[0]].shape
    for i in given:
        if maps[i].shape != size:
            raise InputError(
                f"frame {names[i]!r} has a depth map of {maps[i].shape[0]}x{maps[i].shape[1]}, but frame "
                f"{names[given[0]]!r} one of {size[0]}x{size[1]}: every view's depth must have one size"
            )
    depth = np.full((len(maps), *size), np.nan, dtype=np.float16)
    k = np.full((len(maps), 4), np.nan, dtype=np.float32)
    for i in given:
        depth[i] = maps[i]
        k[i] = intrinsics[i]
    return depth, k


def quantize_batch(frames: Sequence[FrameInput], config: QuantizerConfig) -> QuantizedBatch:
    """Superpixels, local and global quantization of one batch of frames (all feature sets)."""
    if not frames:
        raise ValueError("quantize_batch needs at least one frame")
    expected = list(frames[0].features)
    return global_stage([local_stage(f, config, expected) for f in frames], config)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@dataclass
class FeatureSetInfo:
    """What the file records about a feature set besides its codes."""

    scales: list[float]
    """Scale value of each map of the set."""
    encoder: dict[str, Any] | None = None
    """Encoder spec (see vqff_ns.encoders) that lets query embed text; None if the features are foreign."""


def query_threshold(sets: dict[str, FeatureSetInfo]) -> float | None:
    """The mask threshold suited to text queries of a file with these feature sets (recorded as its
    ``metadata["query_threshold"]``): from the first set with an open_clip encoder, 0.85 when the encoder has no
    pretrained weights (random init), 0.5 otherwise; None when no set has a text encoder."""
    for info in sets.values():
        spec = info.encoder
        if isinstance(spec, dict) and spec.get("type") == "open_clip":
            return DEFAULT_THRESHOLD if spec.get("pretrained") else RANDOM_WEIGHTS_THRESHOLD
    return None


def assemble(
    batches: Sequence[QuantizedBatch],
    sets: dict[str, FeatureSetInfo],
    metadata: dict[str, Any] | None = None,
) -> VQFeatureField:
    """Joins per-batch results into one VQ-FF: per scale, the batches' codebooks are concatenated."""
    if not batches:
        raise ValueError("no batches to assemble")
    size = batches[0].labels.shape[1:]
    feature_size = batches[0].feature_size
    for b in batches:
        if b.labels.shape[1:] != size:
            raise ValueError(f"batch starting at {b.frame_names[0]!r} has maps of {b.labels.shape[1:]}, not {size}")
        if b.feature_size != feature_size:
            raise ValueError(f"batch starting at {b.frame_names[0]!r} has feature maps of {b.feature_size}")
    s_max = max(b.counts.shape[1] for b in batches)
    n = sum(len(b.frame_names) for b in batches)
    labels = np.concatenate([b.labels for b in batches]).astype(label_dtype(s_max))
    counts = np.zeros((n, s_max), dtype=np.int32)
    row = 0
    for b in batches:
        counts[row : row + len(b.frame_names), : b.counts.shape[1]] = b.counts
        row += len(b.frame_names)

    feature_sets = {}
    for name, info in sets.items():
        m = batches[0].codebooks[name].shape[0]
        for b in batches:
            if b.codebooks[name].shape[0] != m:
                raise ValueError(f"set {name!r}: batches disagree on the number of scales")
        block_sizes = [b.codebooks[name].shape[1] for b in batches]  # same K for every scale of a batch
        block_offsets = np.concatenate([[0], np.cumsum(block_sizes)])
        per_scale = int(block_offsets[-1])
        # Scale-major: [scale 0: batch 0 codes, batch 1 codes, ...], [scale 1: ...], ...
        codebook = np.concatenate([np.concatenate([b.codebooks[name][si] for b in batches]) for si in range(m)])
        tables = np.zeros((n, m, s_max), dtype=smallest_uint_dtype(max(0, per_scale - 1)))
        row = 0
        for b, offset in zip(batches, block_offsets[:-1], strict=False):
            t = b.tables[name]
            tables[row : row + t.shape[0], :, : t.shape[2]] = t.astype(np.int64) + int(offset)
            row += t.shape[0]
        if len(info.scales) != m:
            raise ValueError(f"set {name!r}: {len(info.scales)} scale values for {m} quantized scales")
        feature_sets[name] = FeatureSet(
            name=name,
            codebook=codebook.astype(np.float16),
            scale_offsets=np.arange(m + 1, dtype=np.int64) * per_scale,
            tables=tables,
            scales=list(info.scales),
            encoder=info.encoder,
        )
    poses = [b.camera_to_worlds for b in batches]
    frame_names = [name for b in batches for name in b.frame_names]
    depth = None
    if any(b.depth is not None for b in batches):
        # A batch without any view's depth contributes views without depth (NaN maps of the others' size).
        views = [(name, None, None) for b in batches for name in b.frame_names]
        row = 0
        for b in batches:
            for j in range(len(b.frame_names)):
                if b.depth is not None:
                    views[row] = (views[row][0], b.depth[j], b.depth_intrinsics[j])
                row += 1
        maps, intrinsics = _stack_depth(*zip(*views, strict=True))
        depth = DepthSet(maps=maps, intrinsics=intrinsics)
    return VQFeatureField(
        labels=labels,
        superpixel_counts=counts,
        feature_sets=feature_sets,
        frame_names=frame_names,
        camera_to_worlds=None if any(p is None for p in poses) else np.concatenate(poses),
        batches=[int(v) for v in np.concatenate([[0], np.cumsum([len(b.frame_names) for b in batches])])],
        metadata=dict(metadata or {}),
        feature_size=None if feature_size is None else (int(feature_size[0]), int(feature_size[1])),
        depth=depth,
    )
