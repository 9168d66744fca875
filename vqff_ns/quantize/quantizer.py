"""Multistage vector quantization of a stream of frames into a VQ-FF (paper Sec. 4.2, Fig. 2).

Frames arrive in batches of B consecutive views. Per batch: superpixels on each RGB frame (shared by all scales and
feature sets), local quantization (spherical mean per superpixel and scale), then global quantization (spherical
k-means over the batch's pooled local codebooks, per scale, K = ceil(alpha * pooled size)). Each finished batch
is written as a shard, so only one batch of feature maps is ever in memory and an interrupted run resumes from
the last finished batch; the final file is assembled from the shards and appears atomically.

Three parts: a :class:`QuantizeJob` (what is made: frames, feature sets, settings, output, resume), the
:class:`~vqff_ns.quantize.runner.BatchRunner` (one batch through the stages; owns the superpixel threads and their
overlap with the source's rendering) and a :class:`~vqff_ns.quantize.progress.QuantizeProgress` callback (the Rich
bar is one); :func:`run_job` joins them and :func:`quantize_frames` is the one-call form.

Batches are independent, so a torchrun job splits them across ranks (``vqff_ns.distributed``): each rank quantizes
every world_size-th unfinished batch into the shared work dir, and rank 0 assembles the same file a single process
writes (same bytes: every batch is computed by the same code from the same inputs, and nothing about ranks is
recorded).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from vqff_ns.distributed import DistributedContext, current
from vqff_ns.errors import InputError
from vqff_ns.quantize.progress import QuantizeProgress, RichProgressBar
from vqff_ns.quantize.runner import BatchRunner, default_superpixel_workers
from vqff_ns.quantize.shards import VQFFWriter
from vqff_ns.quantize.source import FrameSource, as_frame_source
from vqff_ns.quantize.stages import (
    FeatureSetInfo,
    FrameInput,
    QuantizedBatch,
    QuantizerConfig,
    check_frame,
    query_threshold,
)
from vqff_ns.vqff import VQFeatureField

__all__ = [  # the frame types and the settings are imported from here too
    "BatchRunner",
    "FeatureSetInfo",
    "FrameInput",
    "FrameSource",
    "QuantizeJob",
    "QuantizeProgress",
    "QuantizedBatch",
    "QuantizerConfig",
    "RichProgressBar",
    "adapted_note",
    "default_superpixel_workers",
    "quantize_frames",
    "run_job",
]


def adapted_note(adapted: dict[str, Any]) -> str:
    """One line saying which defaults gave way to the frames (:meth:`QuantizerConfig.fitted`) and how to set them."""
    parts = []
    for name, record in adapted.items():
        h, w = record["label_size"]
        what = {"n_superpixels": "superpixels are"}.get(name, name + " is")
        parts.append(
            f"the default {record['default']} {what} too many for the {h * w} pixels of the {h}x{w} label maps: "
            f"using {record['used']} (recorded in the file; --{name.replace('_', '-')} sets it)"
        )
    return "note: " + "; ".join(parts)


@dataclass
class QuantizeJob:
    """What a quantization makes: ``num_frames`` frames of ``source`` holding ``sets``, quantized with ``config``
    into ``output``, batch by batch (resumable).

    Raises:
        ValueError: no frames, a feature-set name that is empty or holds '/'.
        InputError: settings that cannot work at ``frame_size``.
    """

    source: FrameSource | Callable[[int], FrameInput]
    """The frames (a plain function ``i -> FrameInput`` is wrapped into a :class:`FrameSource`)."""
    num_frames: int
    sets: dict[str, FeatureSetInfo]
    """The feature sets every frame holds, with what the file records about them."""
    config: QuantizerConfig
    output: Path
    metadata: dict[str, Any] | None = None
    """Recorded in the file, with the settings and ``query_threshold`` (see :func:`query_threshold`) unless given."""
    identity: dict[str, Any] | None = None
    """What else identifies the run for ``resume`` (e.g. the frames' files); the config, the frame count and the
    feature sets always do."""
    resume: bool = False
    """Continue from the finished batches of an interrupted run of the same job."""
    frame_size: tuple[int, int] | None = None
    """The feature maps' (H, W) when known ahead: settings that cannot work there are refused before anything is
    written (every frame is checked anyway)."""

    def __post_init__(self) -> None:
        if self.num_frames < 1:
            raise ValueError("no frames to quantize")
        for name in self.sets:
            if not name or "/" in name:
                raise ValueError(f"feature-set name {name!r} must be non-empty and contain no '/'")
        if self.frame_size is not None and self.config.superpixel_resolution == "features":  # 'image': per frame
            size = (int(self.frame_size[0]), int(self.frame_size[1]))
            self.config.fitted(*size, size)
        self.source = as_frame_source(self.source)

    @property
    def num_batches(self) -> int:
        return -(-self.num_frames // self.config.batch_size)

    def batch_frames(self, index: int) -> range:
        """The frames of batch ``index``."""
        b = self.config.batch_size
        return range(index * b, min(self.num_frames, (index + 1) * b))

    def record(self) -> dict[str, Any]:
        """What a resume must match (:class:`~vqff_ns.quantize.shards.VQFFWriter`'s job)."""
        job = {
            **(self.identity or {}),
            "num_frames": self.num_frames,
            # As given: a default left at None is fitted to the frames, which the job's inputs identify.
            "quantizer": self.config.to_dict(),
            "sets": {k: asdict(v) for k, v in self.sets.items()},
        }
        if self.config.label_resolution == "image":
            # Finer label maps' feature-pixel rule (the cell of the pixel's centre; earlier versions took the top-left
            # corner's, which differs for ratios that do not divide): a work dir of the old rule is not resumed into.
            job["label_weights_rule"] = "pixel-centre"
        return job

    def file_metadata(self) -> dict[str, Any]:
        meta = {**(self.metadata or {}), "quantization": self.config.to_dict()}
        threshold = query_threshold(self.sets)
        if threshold is not None:
            meta.setdefault("query_threshold", threshold)
        return meta

    def settings_used(self, label_size: tuple[int, int], feature_size: tuple[int, int]) -> dict[str, Any]:
        """The settings used on the file's label maps over its feature maps (defaults fitted to them) and what gave
        way, if anything."""
        used, adapted = self.config.fitted(*label_size, feature_size)
        return {"quantization": used.to_dict(), **({"adapted_defaults": adapted} if adapted else {})}

    def adapted_defaults(self, frame: FrameInput) -> dict[str, Any]:
        """The defaults that give way to ``frame``'s label maps (:meth:`QuantizerConfig.fitted`); empty if none."""
        size = check_frame(frame, None)
        label_size = self.config.label_size(np.asarray(frame.image).shape[:2], size)
        return self.config.fitted(*label_size, size)[1]


def run_job(
    job: QuantizeJob,
    progress: QuantizeProgress | None = None,
    on_batch: Callable[[int, QuantizedBatch], None] | None = None,
    distributed: DistributedContext | None = None,
    superpixel_workers: int | None = None,
    overlap_superpixels: bool = False,
) -> VQFeatureField | None:
    """Quantizes this rank's unfinished batches of ``job`` with a :class:`BatchRunner`, writes each as a shard and
    reports it to ``on_batch``, then to ``progress`` (None: no report); rank 0 assembles the file and returns it, the
    other ranks None. The arguments are :func:`quantize_frames`'s."""
    progress = QuantizeProgress() if progress is None else progress
    ctx = distributed or current()
    config = job.config
    run_config = replace(config, device=str(ctx.device(config.device))) if ctx.is_distributed else config
    if superpixel_workers is not None:
        workers = int(superpixel_workers)
    else:  # under torchrun the ranks of a host share its cores
        workers = default_superpixel_workers(
            int(os.environ.get("LOCAL_WORLD_SIZE", ctx.world_size)) if ctx.is_distributed else 1
        )
    noted = False

    def note_adapted(frame: FrameInput) -> None:  # a default that gives way to the frames' size: said once
        nonlocal noted
        if not noted:
            noted = True
            adapted = job.adapted_defaults(frame)
            if adapted and ctx.is_main:
                progress.note(adapted_note(adapted))

    runner = BatchRunner(job.source, list(job.sets), run_config, workers, overlap_superpixels, note_adapted)
    writer = VQFFWriter(job.output, job.record(), resume=job.resume, distributed=ctx)
    try:
        done = writer.completed() if job.resume and ctx.is_main else set()
        done = ctx.broadcast_object(done)  # rank 0's view of the shared folder decides
        mine = ctx.shard([i for i in range(job.num_batches) if i not in done])
        # This rank's frames (rank 0's only in a distributed run), counting finished batches as done.
        todo = sum(len(job.batch_frames(i)) for i in mine)
        finished = 0 if ctx.is_distributed else sum(len(job.batch_frames(i)) for i in done)
        with ctx.collective_errors():
            try:
                progress.start(todo + finished, finished)
                with runner:
                    for index in mine:
                        batch = runner.run(job.batch_frames(index))
                        t = time.perf_counter()
                        writer.write_batch(index, batch)
                        batch.timings["write"] = time.perf_counter() - t
                        if on_batch is not None:
                            on_batch(index, batch)
                        progress.batch_done(index, batch)
            finally:
                progress.finish()
        vqff = None
        with ctx.collective_errors():
            if ctx.is_main:
                vqff = writer.finalize(job.num_batches, job.sets, job.file_metadata(), job.settings_used)
    except BaseException as e:
        writer.abandon(discard=isinstance(e, InputError))  # the lock, and a work dir with nothing to resume
        raise
    return vqff


def quantize_frames(
    source: FrameSource | Callable[[int], FrameInput],
    num_frames: int,
    sets: dict[str, FeatureSetInfo],
    config: QuantizerConfig,
    output: Path,
    metadata: dict[str, Any] | None = None,
    job: dict[str, Any] | None = None,
    resume: bool = False,
    progress: bool | QuantizeProgress = True,
    on_batch: Callable[[int, QuantizedBatch], None] | None = None,
    distributed: DistributedContext | None = None,
    superpixel_workers: int | None = None,
    frame_size: tuple[int, int] | None = None,
    overlap_superpixels: bool = False,
) -> VQFeatureField | None:
    """Quantizes ``num_frames`` frames from ``source`` batch by batch into ``output`` (resumable): a
    :class:`QuantizeJob` run by :func:`run_job`.

    Peak memory holds one frame's feature maps (two with ``overlap_superpixels``) plus one batch's local codebooks.
    ``job`` identifies the run for resuming (:attr:`QuantizeJob.identity`; the config, frame count and feature sets
    always do). ``progress``: True, a Rich bar (on rank 0); False, none; or a :class:`QuantizeProgress`. ``on_batch``
    is called after each batch is written (e.g. for timing reports). ``superpixel_workers``: threads computing a
    batch's superpixels ahead of its frames when the source offers them (:meth:`FrameSource.superpixel_input`); None:
    one per CPU core up to 16, 1: inline. ``frame_size``: :attr:`QuantizeJob.frame_size`. ``overlap_superpixels``:
    the superpixels of a frame the source does not offer ahead (it gives its superpixel image with its features,
    e.g. from one render) are computed on the worker threads while the next frame renders, and its local
    quantization follows that render (a batch's last frame at once): two frames' maps exist at a time instead of
    one. Frames offered ahead are not held back; without threads (``superpixel_workers=1``) nothing overlaps. The
    result depends on neither setting.

    Output: ``<output>.parts/`` holds the finished batches and a lock (another writer of the same output gets
    :class:`~vqff_ns.errors.OutputLockedError`); a failed run leaves the finished batches for ``resume`` and
    removes the folder when none finished or the input was refused (:class:`~vqff_ns.errors.InputError`). The
    file's metadata gets ``query_threshold`` (see :func:`query_threshold`) unless ``metadata`` gives one.

    Distributed (``distributed``, default: the job :func:`vqff_ns.distributed.init_distributed` joined): a collective
    call on every rank. The unfinished batches are dealt round robin (rank r takes the r-th, (r + W)-th, ...), so
    ranks get equal shares on a fresh run and on a resume with any number of ranks; ``source`` is called only for
    this rank's frames and computes on ``cuda:LOCAL_RANK`` when ``config.device`` is CUDA. Rank 0 assembles the
    file once every rank is done and returns it; the other ranks return None. The file equals a single process's
    byte for byte: each batch's result depends only on its frames and the config (k-means seeds its own generator
    from ``config.kmeans.seed`` per batch), and the recorded config is the one given, not the per-rank device. (Same
    kind of device, and on CPU the same torch thread count: CPU reductions round by thread count.)
    """
    the_job = QuantizeJob(source, num_frames, sets, config, Path(output), metadata, job, resume, frame_size)
    if isinstance(progress, QuantizeProgress):
        callback = progress
    elif progress:
        ctx = distributed or current()
        label = "quantize" if not ctx.is_distributed else f"quantize (rank 0 of {ctx.world_size})"
        callback = RichProgressBar(label, enabled=ctx.is_main)
    else:
        callback = None
    return run_job(the_job, callback, on_batch, distributed, superpixel_workers, overlap_superpixels)
