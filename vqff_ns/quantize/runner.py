"""The batch runner: one batch of frames through the local and global stages, with superpixels on worker threads.

It owns the superpixel thread pool and the overlap of superpixels with the source's rendering: superpixels of
frames the source offers ahead (:meth:`FrameSource.superpixel_input`) are submitted before the batch renders, and
with ``overlap`` a frame whose superpixel image came with its features has its superpixels computed while the next
frame renders. None of this changes the result: every partition is the one the main thread would compute.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor

from vqff_ns.quantize.source import FrameSource
from vqff_ns.quantize.stages import (
    FrameInput,
    LocalFrame,
    Partition,
    QuantizedBatch,
    QuantizerConfig,
    check_frame,
    frame_partition_ahead,
    global_stage,
    local_stage,
    partition_needs_features,
)


def default_superpixel_workers(processes_on_host: int = 1) -> int:
    """Threads for superpixels ahead of the frames: this process's share of the CPU cores it may use (the host's
    cores over ``processes_on_host``, e.g. torchrun's local world size), up to 16."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(16, cores // max(1, processes_on_host)))


class BatchRunner:
    """Quantizes batches of a source's frames (local stage per frame as it arrives, then the global stage).

    Use it as a context manager: the thread pool (``workers`` > 1) lives for the ``with`` block and is shut down at
    its end, also after an error (its threads joined, the superpixels not started cancelled).

    Args:
        source: the frames.
        sets: the feature sets every frame must hold.
        config: the settings the stages run with (the device this process computes on).
        workers: threads for superpixels; 1: all inline, nothing overlaps.
        overlap: compute the superpixels of a frame the source does not offer ahead while the next frame renders
            (two frames' maps exist at a time instead of one); a frame offered ahead is not held back.
        on_frame: called with each frame as it arrives, before its local stage.
    """

    def __init__(
        self,
        source: FrameSource,
        sets: Sequence[str],
        config: QuantizerConfig,
        workers: int = 1,
        overlap: bool = False,
        on_frame: Callable[[FrameInput], None] | None = None,
    ) -> None:
        if int(workers) < 1:
            raise ValueError(f"superpixel_workers must be >= 1 (1: inline), got {workers}")
        self.source, self.sets, self.config = source, list(sets), config
        self.workers, self.overlap, self.on_frame = int(workers), bool(overlap), on_frame
        self.pool: ThreadPoolExecutor | None = None
        self._stack = contextlib.ExitStack()

    def __enter__(self) -> BatchRunner:
        if self.workers > 1:
            self.pool = self._stack.enter_context(ThreadPoolExecutor(self.workers, thread_name_prefix="superpixels"))
        return self

    def __exit__(self, *exc) -> None:
        self.pool = None
        self._stack.close()

    def _ahead_possible(self) -> bool:
        config = self.config
        return self.pool is not None and config.local_quantizer == "superpixel" and not partition_needs_features(config)

    def _submit(self, image, size: tuple[int, int]) -> Future[Partition]:
        # skimage loads its submodules lazily: import SLIC in the submitting thread (a no-op after the first time) so
        # that the workers never race to load it.
        import skimage.segmentation  # noqa: F401

        return self.pool.submit(frame_partition_ahead, image, size, self.config)

    def _partitions_ahead(self, frames: range) -> dict[int, Future[Partition]]:
        """Submits the superpixels of ``frames`` the source offers ahead."""
        if not self._ahead_possible():
            return {}
        futures = {}
        for i in frames:
            given = self.source.superpixel_input(i)
            if given is not None:
                image, size = given
                futures[i] = self._submit(image, size)
        return futures

    def run(self, frames: range) -> QuantizedBatch:
        """Quantizes the batch of ``frames`` (source indices); its ``timings`` include the source's time."""
        local_frames: list[LocalFrame] = []
        source_time = 0.0
        partitions: dict[int, Future[Partition]] = {}
        waiting: tuple[FrameInput, Future[Partition]] | None = None  # its superpixels run while the next renders
        try:
            t = time.perf_counter()
            partitions = self._partitions_ahead(frames)
            source_time += time.perf_counter() - t
            for i in frames:
                t = time.perf_counter()
                frame = self.source(i)
                source_time += time.perf_counter() - t
                if self.on_frame is not None:
                    self.on_frame(frame)
                partition, overlapped = partitions.pop(i, None), None
                if partition is None and self.overlap and self._ahead_possible():
                    # Checked first: a bad frame is refused here, not one render later.
                    partition = overlapped = self._submit(frame.image, check_frame(frame, self.sets))
                if waiting is not None:
                    held, held_partition = waiting
                    waiting = None
                    local_frames.append(local_stage(held, self.config, self.sets, partition=held_partition))
                    del held, held_partition
                if overlapped is not None and i != frames[-1]:
                    waiting = (frame, overlapped)  # its local stage follows the next frame's render
                else:
                    local_frames.append(local_stage(frame, self.config, self.sets, partition=partition))
                del frame, partition, overlapped
        finally:
            # After a render error mid-batch: free the held frame's maps, drop the superpixels not started.
            if waiting is not None:
                waiting[1].cancel()
                waiting = None
            for future in partitions.values():
                future.cancel()
            self.source.drop_superpixel_inputs()  # what it kept for frames it did not get to (an error mid-batch)
        batch = global_stage(local_frames, self.config)
        batch.timings = {"source": source_time, **batch.timings}
        return batch
