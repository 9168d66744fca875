"""Multistage vector quantization of a stream of frames into a VQ-FF (paper Sec. 4.2, Fig. 2).

Frames arrive in batches of B consecutive views. Per batch: superpixels on each RGB frame (shared by all scales and
feature sets), local quantization (spherical mean per superpixel and scale), then global quantization (spherical
k-means over the batch's pooled local codebooks, per scale, K = ceil(alpha * pooled size)). Each finished batch
is written as a shard, so only one batch of feature maps is ever in memory and an interrupted run resumes from
the last finished batch; the final file is assembled from the shards and appears atomically.

Batches are independent, so a torchrun job splits them across ranks (``vqff_ns.distributed``): each rank quantizes
every world_size-th unfinished batch into the shared work dir, and rank 0 assembles the same file a single process
writes (same bytes: every batch is computed by the same code from the same inputs, and nothing about ranks is
recorded).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import time
import warnings
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from jaxtyping import Float, Int, UInt8
from numpy import ndarray
from torch import Tensor

from vqff_ns.distributed import DistributedContext, DistributedError, current
from vqff_ns.quantize.kmeans import KMeansConfig, num_clusters, spherical_kmeans
from vqff_ns.quantize.local import local_quantize
from vqff_ns.quantize.superpixels import SuperpixelConfig, compute_superpixels, patch_labels, patch_size_for_segments
from vqff_ns.vqff import FeatureSet, VQFeatureField, label_dtype, smallest_uint_dtype, write_atomic


@dataclass
class QuantizerConfig:
    """Local + global quantization settings (defaults are the paper's)."""

    superpixels: SuperpixelConfig = field(default_factory=SuperpixelConfig)
    """Superpixel partition of each frame (local quantization regions)."""
    local_quantizer: Literal["superpixel", "patch"] = "superpixel"
    """'superpixel' (the method) or 'patch' (the paper's baseline: a regular grid)."""
    patch_size: int | None = None
    """Patch size for the 'patch' quantizer; None picks the size whose grid has about n_superpixels patches."""
    alpha: float = 0.05
    """Global codebook size as a fraction of the pooled local codebook size, K = ceil(alpha * |C_pooled|)."""
    batch_size: int = 16
    """Consecutive frames pooled into one global quantization (B)."""
    codebook_size: int | None = None
    """Fixed K per batch and scale instead of ceil(alpha * pooled) (e.g. to compare quantizers at equal size)."""
    kmeans: KMeansConfig = field(default_factory=KMeansConfig)
    """Spherical k-means settings."""
    device: str = "cpu"
    """Where local and global quantization run ('cpu', 'cuda', 'cuda:1', ...)."""

    def __post_init__(self) -> None:
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if not 0 < self.alpha <= 1:
            raise ValueError(f"alpha must be in (0, 1], got {self.alpha}")
        if self.local_quantizer not in ("superpixel", "patch"):
            raise ValueError(f"unknown local quantizer {self.local_quantizer!r}; use 'superpixel' or 'patch'")
        if self.codebook_size is not None and self.codebook_size < 1:
            raise ValueError(f"codebook_size must be >= 1, got {self.codebook_size}")
        check_device(self.device)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class FrameInput:
    """One frame to quantize: its RGB image and its feature maps per feature set."""

    name: str
    """Frame name (image stem)."""
    image: UInt8[ndarray, "H0 W0 3"]
    """RGB image for superpixels, any resolution (resized to the feature maps')."""
    features: dict[str, Float[Tensor, "M H W D"]]
    """Feature maps per feature set; all sets share (H, W)."""
    camera_to_world: Float[ndarray, "4 4"] | None = None
    """Pose, if known."""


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

    def to_tensors(self) -> dict[str, ndarray]:
        out: dict[str, ndarray] = {"labels": self.labels, "counts": self.counts}
        if self.camera_to_worlds is not None:
            out["camera_to_worlds"] = self.camera_to_worlds.astype(np.float32)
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
        )


def frame_partition(
    image: UInt8[ndarray, "H0 W0 3"], size: tuple[int, int], config: QuantizerConfig
) -> tuple[Int[ndarray, "H W"], int]:
    """Local quantization regions of one frame at the feature-map size: superpixels or the patch grid."""
    if config.local_quantizer == "patch":
        patch = config.patch_size or patch_size_for_segments(size[0], size[1], config.superpixels.n_superpixels)
        return patch_labels(size[0], size[1], patch)
    return compute_superpixels(image, config.superpixels, size=size)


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


def _check_frame(frame: FrameInput, expected_sets: Sequence[str] | None) -> tuple[int, int]:
    """Validates one frame's feature maps; returns their (H, W)."""
    names = list(frame.features)
    if not names:
        raise ValueError(f"frame {frame.name!r} has no feature maps")
    if expected_sets is not None and sorted(names) != sorted(expected_sets):
        raise ValueError(f"frame {frame.name!r} has feature sets {names}, expected {list(expected_sets)}")
    size = None
    for name, feat in frame.features.items():
        if feat.ndim != 4:
            raise ValueError(
                f"frame {frame.name!r}, set {name!r}: features must be [M, H, W, D], got {tuple(feat.shape)}"
            )
        if size is None:
            size = tuple(feat.shape[1:3])
        elif tuple(feat.shape[1:3]) != size:
            raise ValueError(
                f"frame {frame.name!r}, set {name!r}: feature maps are {tuple(feat.shape[1:3])}, expected {size} "
                "(all feature sets of a frame must share one resolution)"
            )
    return size


def local_stage(
    frame: FrameInput,
    config: QuantizerConfig,
    expected_sets: Sequence[str] | None = None,
    partition: Future | None = None,
) -> LocalFrame:
    """Superpixels and local quantization of one frame; afterwards its feature maps can be freed.

    ``partition``: the frame's (labels, segments) being computed elsewhere (:func:`quantize_frames` computes them on
    worker threads ahead of the frame); its "superpixels" time is then the time spent waiting for them. Labels of
    another size than the feature maps are recomputed here.
    """
    size = _check_frame(frame, expected_sets)
    device = torch.device(config.device)
    t = time.perf_counter()
    if partition is None:
        labels, segments = frame_partition(frame.image, size, config)
    else:
        labels, segments = partition.result()
        if tuple(labels.shape) != tuple(size):  # the source guessed the feature-map size wrong: redo it here
            warnings.warn(
                f"frame {frame.name}: the superpixels computed ahead are {tuple(labels.shape)} but its feature maps are "
                f"{tuple(size)}; recomputing them in the main thread (the source's superpixel_input() should give the "
                "feature-map size; the file is unaffected, only slower)",
                stacklevel=2,
            )
            labels, segments = frame_partition(frame.image, size, config)
    t_sp = time.perf_counter() - t
    t = time.perf_counter()
    labels_t = torch.from_numpy(labels).to(device)
    codebooks = {name: local_quantize(feat.to(device), labels_t, segments) for name, feat in frame.features.items()}
    _sync(device)
    return LocalFrame(
        frame.name,
        labels,
        segments,
        codebooks,
        frame.camera_to_world,
        {"superpixels": t_sp, "local": time.perf_counter() - t},
    )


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
    device = torch.device(config.device)
    seg_counts = [f.num_segments for f in frames]
    s_max = max(seg_counts)
    counts = np.zeros((len(frames), s_max), dtype=np.int32)
    for i, f in enumerate(frames):
        counts[i, : f.num_segments] = np.bincount(f.labels.reshape(-1), minlength=f.num_segments)
    timings = {
        "superpixels": sum(f.timings["superpixels"] for f in frames),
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
        result = spherical_kmeans(pooled, k, config.kmeans)
        assignments = result.assignments.cpu().numpy()  # [M, n]
        _sync(device)
        timings["global"] += time.perf_counter() - t
        m = pooled.shape[0]
        batch_tables = np.zeros((len(frames), m, s_max), dtype=smallest_uint_dtype(k - 1))
        start = 0
        for i, s in enumerate(seg_counts):
            batch_tables[i, :, :s] = assignments[:, start : start + s]
            start += s
        codebooks[name] = result.codebook.cpu().numpy().astype(np.float16)
        tables[name] = batch_tables
    poses = [f.camera_to_world for f in frames]
    return QuantizedBatch(
        frame_names=[f.name for f in frames],
        labels=np.stack([f.labels for f in frames]).astype(label_dtype(s_max)),
        counts=counts,
        codebooks=codebooks,
        tables=tables,
        camera_to_worlds=None if any(p is None for p in poses) else np.stack(poses).astype(np.float32),
        timings=timings,
    )


def quantize_batch(frames: Sequence[FrameInput], config: QuantizerConfig) -> QuantizedBatch:
    """Superpixels, local and global quantization of one batch of frames (all feature sets)."""
    if not frames:
        raise ValueError("quantize_batch needs at least one frame")
    expected = list(frames[0].features)
    return global_stage([local_stage(f, config, expected) for f in frames], config)


def check_device(device: str | torch.device) -> torch.device:
    """Parses a device string; CUDA without a GPU is a clear error, not an assertion deep inside torch."""
    try:
        device = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise ValueError(f"invalid device {device!r}: use 'cpu', 'cuda' or 'cuda:N'") from e
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {str(device)!r} asked for, but CUDA is not available here: use --device cpu")
    return device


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


def assemble(
    batches: Sequence[QuantizedBatch],
    sets: dict[str, FeatureSetInfo],
    metadata: dict[str, Any] | None = None,
) -> VQFeatureField:
    """Joins per-batch results into one VQ-FF: per scale, the batches' codebooks are concatenated."""
    if not batches:
        raise ValueError("no batches to assemble")
    size = batches[0].labels.shape[1:]
    for b in batches:
        if b.labels.shape[1:] != size:
            raise ValueError(f"batch starting at {b.frame_names[0]!r} has maps of {b.labels.shape[1:]}, not {size}")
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
    return VQFeatureField(
        labels=labels,
        superpixel_counts=counts,
        feature_sets=feature_sets,
        frame_names=frame_names,
        camera_to_worlds=None if any(p is None for p in poses) else np.concatenate(poses),
        batches=[int(v) for v in np.concatenate([[0], np.cumsum([len(b.frame_names) for b in batches])])],
        metadata=dict(metadata or {}),
    )


SHARED_DIR_TIMEOUT_S = 30.0
"""How long a rank waits for files another rank wrote to show up in the work dir (network filesystems cache
directory listings) before it reports the folder as not shared."""

_SESSION_FILE = "session"


def parts_dir(output: Path) -> Path:
    """The work dir of an output: ``<output>.parts/`` next to it (shards, manifest; shared by every rank)."""
    output = Path(output)
    return output.with_name(output.name + ".parts")


def _wait_until(ready: Callable[[], bool], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not ready():
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.2)
    return True


class VQFFWriter:
    """Streams batches to shard files next to the output and assembles the final file atomically.

    Shards live in ``<output>.parts/``. A manifest pins the job (frame names, batch size, quantization config); a
    resumed run with a different job is refused rather than mixing results.

    In a distributed run every rank makes a writer (a collective): rank 0 prepares the folder and writes a fresh
    session token; every other rank must read that token and the same job hash back from the folder, which fails
    clearly when the folder is not shared or the ranks were given different inputs.

    Args:
        output: final .vqff path.
        job: JSON-able description of the job; must be identical when resuming (and on every rank).
        resume: keep and reuse finished shards of an interrupted run (otherwise they are discarded).
        distributed: the torchrun job this writer is part of (default: the current one, a single process outside).
    """

    def __init__(
        self,
        output: Path,
        job: dict[str, Any],
        resume: bool = False,
        distributed: DistributedContext | None = None,
    ) -> None:
        self.output = Path(output)
        self.parts = parts_dir(self.output)
        self.job_hash = hashlib.sha256(json.dumps(job, sort_keys=True, default=str).encode()).hexdigest()
        self.distributed = distributed or current()
        ctx = self.distributed
        token = None
        with ctx.collective_errors():
            if ctx.is_main:
                token = self._prepare(job, resume)
        token = ctx.broadcast_object(token)
        with ctx.collective_errors():
            if not ctx.is_main:
                self._attach(token)

    def _prepare(self, job: dict[str, Any], resume: bool) -> str | None:
        manifest = self.parts / "manifest.json"
        if self.parts.exists() and resume:
            if not manifest.is_file():
                raise ValueError(f"{self.parts} has no manifest; delete it to start over")
            previous = json.loads(manifest.read_text())
            if previous.get("job_hash") != self.job_hash:
                raise ValueError(
                    f"cannot resume: {self.parts} belongs to a different job (other frames, features or quantization "
                    "settings); run without --resume to start over"
                )
        else:
            if self.parts.exists():
                shutil.rmtree(self.parts)
            self.parts.mkdir(parents=True)
            write_atomic(manifest, json.dumps({"job_hash": self.job_hash, "job": job}, default=str).encode())
        if not self.distributed.is_distributed:
            return None
        import uuid

        token = uuid.uuid4().hex
        write_atomic(self.parts / _SESSION_FILE, token.encode())
        return token

    def _attach(self, token: str) -> None:
        """A non-zero rank checks that it sees the folder rank 0 just prepared, for the same job."""
        rank = self.distributed.rank
        session = self.parts / _SESSION_FILE

        def sees_token() -> bool:
            try:
                return session.read_text() == token
            except OSError:
                return False

        if not _wait_until(sees_token, SHARED_DIR_TIMEOUT_S):
            raise DistributedError(
                f"rank {rank} does not see the work dir {self.parts} that rank 0 prepared: the output's folder must be "
                "on a filesystem shared by every rank (several hosts: NFS, Lustre, ...), and only one run may write "
                "an output at a time"
            )
        previous = json.loads((self.parts / "manifest.json").read_text())
        if previous.get("job_hash") != self.job_hash:
            raise DistributedError(
                f"rank {rank} describes a different job than rank 0 (frames, features or settings differ between "
                "ranks): every rank must see the same inputs and get the same arguments"
            )

    def shard_path(self, index: int) -> Path:
        return self.parts / f"batch_{index:05d}.safetensors"

    def completed(self) -> set[int]:
        """Indices of batches whose shard is complete on disk."""
        return {int(p.stem.split("_")[1]) for p in self.parts.glob("batch_*.safetensors")}

    def write_batch(self, index: int, batch: QuantizedBatch) -> None:
        from safetensors.numpy import save

        meta = {"frame_names": batch.frame_names, "sets": list(batch.codebooks), "timings": batch.timings}
        write_atomic(self.shard_path(index), save(batch.to_tensors(), metadata={"meta": json.dumps(meta)}))

    def read_batch(self, index: int) -> QuantizedBatch:
        from safetensors.numpy import load

        raw = self.shard_path(index).read_bytes()
        header_len = int.from_bytes(raw[:8], "little")
        meta = json.loads(json.loads(raw[8 : 8 + header_len])["__metadata__"]["meta"])
        return QuantizedBatch.from_tensors(load(raw), meta)

    def _missing(self, batches: Iterable[int]) -> list[int]:
        wanted = set(batches)
        if self.distributed.is_distributed:
            # Shards of other ranks: stat each (a fresh lookup), allowing for a network filesystem's caches.
            _wait_until(lambda: all(self.shard_path(i).is_file() for i in wanted), SHARED_DIR_TIMEOUT_S)
            return sorted(i for i in wanted if not self.shard_path(i).is_file())
        return sorted(wanted - self.completed())

    def finalize(
        self, num_batches: int, sets: dict[str, FeatureSetInfo], metadata: dict[str, Any] | None = None
    ) -> VQFeatureField:
        missing = self._missing(range(num_batches))
        if missing and self.distributed.is_distributed:
            raise DistributedError(
                f"cannot finalize: the shards of batches {missing} are not in {self.parts} as seen from rank 0, though "
                "every rank reported its batches done; the output's folder must be on a filesystem shared by every rank"
            )
        if missing:
            raise RuntimeError(f"cannot finalize: batches {missing} are not finished")
        vqff = assemble([self.read_batch(i) for i in range(num_batches)], sets, metadata)
        vqff.save(self.output)
        shutil.rmtree(self.parts, ignore_errors=True)
        return vqff


FrameSource = Callable[[int], FrameInput]
"""Returns frame i (rendering or loading its features); called only for frames of unfinished batches.

A source may also offer ``superpixel_input(i) -> (image, (H, W)) | None``: frame i's superpixel image and the size of
its feature maps, cheaper than the frame itself (e.g. an RGB render without the feature maps). :func:`quantize_frames`
then computes a batch's superpixels on worker threads while the source renders the features (skimage's SLIC releases
the GIL); None means the source cannot tell ahead, and that frame's superpixels are computed inline. A source that
keeps what it gave ahead (to reuse it in ``source(i)``) may offer ``drop_superpixel_inputs()``, called after every
batch, also when the batch failed.
"""


def default_superpixel_workers(processes_on_host: int = 1) -> int:
    """Threads for superpixels ahead of the frames: this process's share of the CPU cores it may use (the host's
    cores over ``processes_on_host``, e.g. torchrun's local world size), up to 16."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(16, cores // max(1, processes_on_host)))


def _partition_ahead(
    source: FrameSource, frames: range, config: QuantizerConfig, pool: ThreadPoolExecutor | None
) -> dict[int, Future]:
    """Submits the superpixels of ``frames`` to ``pool`` where the source offers their images ahead."""
    ahead = getattr(source, "superpixel_input", None)
    if pool is None or ahead is None or config.local_quantizer != "superpixel":
        return {}
    # skimage loads its submodules lazily; import SLIC here, once, rather than racing to it from the threads.
    import skimage.segmentation  # noqa: F401

    futures = {}
    for i in frames:
        given = ahead(i)
        if given is not None:
            image, size = given
            futures[i] = pool.submit(frame_partition, image, tuple(int(x) for x in size), config)
    return futures


def quantize_frames(
    source: FrameSource,
    num_frames: int,
    sets: dict[str, FeatureSetInfo],
    config: QuantizerConfig,
    output: Path,
    metadata: dict[str, Any] | None = None,
    job: dict[str, Any] | None = None,
    resume: bool = False,
    progress: bool = True,
    on_batch: Callable[[int, QuantizedBatch], None] | None = None,
    distributed: DistributedContext | None = None,
    superpixel_workers: int | None = None,
) -> VQFeatureField | None:
    """Quantizes ``num_frames`` frames from ``source`` batch by batch into ``output`` (resumable).

    Peak memory holds one frame's feature maps plus one batch's local codebooks. ``job`` identifies the run for
    resuming (defaults to the config, frame count and feature sets). ``on_batch`` is called after each batch is
    written (e.g. for timing reports). ``superpixel_workers``: threads computing a batch's superpixels ahead of its
    frames when the source offers ``superpixel_input`` (see :data:`FrameSource`); None: one per CPU core up to 16,
    1: inline. The result does not depend on it.

    Distributed (``distributed``, default: the job :func:`vqff_ns.distributed.init_distributed` joined): a collective
    call on every rank. The unfinished batches are dealt round robin (rank r takes the r-th, (r + W)-th, ...), so
    ranks get equal shares on a fresh run and on a resume with any number of ranks; ``source`` is called only for
    this rank's frames and computes on ``cuda:LOCAL_RANK`` when ``config.device`` is CUDA. Rank 0 assembles the
    file once every rank is done and returns it; the other ranks return None. The file equals a single process's
    byte for byte: each batch's result depends only on its frames and the config (k-means seeds its own generator
    from ``config.kmeans.seed`` per batch), and the recorded config is the one given, not the per-rank device. (Same
    kind of device, and on CPU the same torch thread count: CPU reductions round by thread count.)
    """
    if num_frames < 1:
        raise ValueError("no frames to quantize")
    if superpixel_workers is not None and int(superpixel_workers) < 1:
        raise ValueError(f"superpixel_workers must be >= 1 (1: inline), got {superpixel_workers}")
    for name in sets:
        if not name or "/" in name:
            raise ValueError(f"feature-set name {name!r} must be non-empty and contain no '/'")
    ctx = distributed or current()
    run_config = replace(config, device=str(ctx.device(config.device))) if ctx.is_distributed else config
    job = job or {}
    job = {
        **job,
        "num_frames": num_frames,
        "quantizer": config.to_dict(),
        "sets": {k: asdict(v) for k, v in sets.items()},
    }
    writer = VQFFWriter(output, job, resume=resume, distributed=ctx)
    b = config.batch_size
    num_batches = -(-num_frames // b)
    done = writer.completed() if resume and ctx.is_main else set()
    done = ctx.broadcast_object(done)  # rank 0's view of the shared folder decides
    pending = [i for i in range(num_batches) if i not in done]
    mine = ctx.shard(pending)

    def frames_in(index: int) -> int:
        return min(b, num_frames - index * b)

    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    label = "quantize" if not ctx.is_distributed else f"quantize (rank 0 of {ctx.world_size})"
    columns = (
        TextColumn(f"[bold]{label}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    )
    # The bar shows this rank's frames (rank 0's only in a distributed run), counting finished batches as done.
    total = sum(frames_in(i) for i in mine) + (0 if ctx.is_distributed else sum(frames_in(i) for i in done))
    if superpixel_workers is not None:
        workers = int(superpixel_workers)
    else:  # under torchrun the ranks of a host share its cores
        workers = default_superpixel_workers(
            int(os.environ.get("LOCAL_WORLD_SIZE", ctx.world_size)) if ctx.is_distributed else 1
        )
    with (
        ctx.collective_errors(),
        Progress(*columns, disable=not progress or not ctx.is_main, transient=False) as bar,
        ThreadPoolExecutor(workers, thread_name_prefix="superpixels")
        if workers > 1
        else contextlib.nullcontext() as pool,
    ):
        task = bar.add_task("frames", total=total, completed=total - sum(frames_in(i) for i in mine))
        for index in mine:
            local_frames, source_time = [], 0.0
            frames = range(index * b, min(num_frames, (index + 1) * b))
            try:
                t = time.perf_counter()
                partitions = _partition_ahead(source, frames, run_config, pool)
                source_time += time.perf_counter() - t
                for i in frames:
                    t = time.perf_counter()
                    frame = source(i)
                    source_time += time.perf_counter() - t
                    # Local quantization right away: only one frame's maps exist at a time (memory O(M H W D)).
                    local_frames.append(
                        local_stage(frame, run_config, expected_sets=list(sets), partition=partitions.pop(i, None))
                    )
                    del frame
            finally:
                drop = getattr(source, "drop_superpixel_inputs", None)
                if drop is not None:
                    drop()  # what the source kept for frames it did not get to (an error mid-batch)
            batch = global_stage(local_frames, run_config)
            batch.timings = {"source": source_time, **batch.timings}
            t = time.perf_counter()
            writer.write_batch(index, batch)
            batch.timings["write"] = time.perf_counter() - t
            del local_frames
            if on_batch is not None:
                on_batch(index, batch)
            bar.advance(task, len(batch.frame_names))
    meta = {**(metadata or {}), "quantization": config.to_dict()}
    vqff = None
    with ctx.collective_errors():
        if ctx.is_main:
            vqff = writer.finalize(num_batches, sets, meta)
    return vqff
