"""The quantizer's seams: the declared frame source, the Partition computed ahead, the batch runner's thread pool and
the progress callback."""

from __future__ import annotations

import threading
import warnings
from concurrent.futures import Future

import numpy as np
import pytest
import torch

from vqff_ns.quantize.quantizer import (
    BatchRunner,
    FeatureSetInfo,
    FrameInput,
    FrameSource,
    QuantizeProgress,
    QuantizerConfig,
    quantize_frames,
)
from vqff_ns.quantize.source import FunctionSource, as_frame_source
from vqff_ns.quantize.stages import Partition, frame_partition, frame_partition_ahead, local_stage
from vqff_ns.quantize.superpixels import SuperpixelConfig

CONFIG = QuantizerConfig(superpixels=SuperpixelConfig(32, backend="skimage"), batch_size=4, alpha=0.2)
UNSPLIT = QuantizerConfig(superpixels=SuperpixelConfig(32, split_fraction=0.0), batch_size=4, alpha=0.2)
"""CONFIG without superpixel splitting (which the default does at f = 1, in the local stage after the partition):
the partition computed ahead is the frame's own."""
SETS = {"clip": FeatureSetInfo(scales=[0.0, 0.5])}


@pytest.fixture
def frames(blocky_frame):
    """10 noisy frames of the blocky scene (3 batches of 4, 4, 2)."""
    image, _, _, features = blocky_frame
    rng = np.random.default_rng(3)
    return [
        FrameInput(
            f"frame_{i:03d}",
            image,
            {"clip": torch.from_numpy(features + 0.02 * rng.normal(size=features.shape).astype(np.float32))},
        )
        for i in range(10)
    ]


class Crash(Exception):
    pass


class OnlyFrames(FrameSource):
    """A source with nothing but ``__call__`` (no superpixels ahead, nothing to drop)."""

    def __init__(self, frames, crash_at: int | None = None) -> None:
        self.frames, self.crash_at, self.calls = frames, crash_at, []

    def __call__(self, i: int) -> FrameInput:
        self.calls.append(i)
        if i == self.crash_at:
            raise Crash(f"frame {i}")
        return self.frames[i]


class Ahead(OnlyFrames):
    """Offers every frame's image ahead, at ``size`` (default: the maps' own), and records the drops."""

    def __init__(self, frames, crash_at=None, size=None) -> None:
        super().__init__(frames, crash_at)
        self.size, self.offered, self.drops = size, [], 0

    def superpixel_input(self, i):
        self.offered.append(i)
        frame = self.frames[i]
        return frame.image, self.size or tuple(frame.features["clip"].shape[1:3])

    def drop_superpixel_inputs(self) -> None:
        self.drops += 1


class Recorder(QuantizeProgress):
    def __init__(self) -> None:
        self.events = []

    def start(self, total_frames, done_frames):
        self.events.append(("start", total_frames, done_frames))

    def note(self, message):
        self.events.append(("note", message))

    def batch_done(self, index, batch):
        self.events.append(("batch", index, list(batch.frame_names)))

    def finish(self):
        self.events.append(("finish",))


def _superpixel_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith("superpixels")]


def test_a_source_without_the_optional_methods_gives_the_file_of_a_function(frames, tmp_path):
    function_path, class_path, ahead_path = tmp_path / "f.vqff", tmp_path / "c.vqff", tmp_path / "a.vqff"
    quantize_frames(lambda i: frames[i], 10, SETS, CONFIG, function_path, progress=False)
    source = OnlyFrames(frames)
    quantize_frames(source, 10, SETS, CONFIG, class_path, progress=False, superpixel_workers=2)
    assert source.calls == list(range(10))
    assert class_path.read_bytes() == function_path.read_bytes()
    ahead = Ahead(frames)
    quantize_frames(ahead, 10, SETS, CONFIG, ahead_path, progress=False, superpixel_workers=2)
    assert ahead.offered == list(range(10)) and ahead.drops == 3  # once per batch
    assert ahead_path.read_bytes() == function_path.read_bytes()


def test_frame_source_declaration():
    class NoCall(FrameSource):
        pass

    with pytest.raises(TypeError, match="abstract"):
        NoCall()
    wrapped = as_frame_source(lambda i: i * 2)
    assert isinstance(wrapped, FunctionSource) and wrapped(3) == 6
    assert wrapped.superpixel_input(0) is None and wrapped.drop_superpixel_inputs() is None
    source = OnlyFrames([])
    assert as_frame_source(source) is source
    with pytest.raises(TypeError, match="FrameSource or a function"):
        as_frame_source([1, 2])


def test_a_partition_of_the_announced_size_is_used_as_it_is(frames):
    frame = frames[0]
    size = tuple(frame.features["clip"].shape[1:3])
    partition = frame_partition_ahead(frame.image, size, UNSPLIT)
    assert isinstance(partition, Partition) and partition.feature_size == size and partition.weights is None
    future = Future()
    future.set_result(partition)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for given in (partition, future):
            assert local_stage(frame, UNSPLIT, ["clip"], partition=given).labels is partition.labels
    with pytest.raises(AttributeError):
        partition.segments = 1  # frozen


@pytest.mark.parametrize("label_resolution", ["features", "image"])
def test_a_partition_for_another_feature_size_is_recomputed_with_a_warning(frames, label_resolution):
    import dataclasses

    import torch.nn.functional as F

    config = dataclasses.replace(UNSPLIT, label_resolution=label_resolution)
    frame = frames[0]
    if label_resolution == "image":  # maps at half the image's resolution: the labels keep the image's shape
        coarse = F.avg_pool2d(frame.features["clip"].permute(0, 3, 1, 2), 2).permute(0, 2, 3, 1).contiguous()
        frame = FrameInput(frame.name, frame.image, {"clip": coarse})
    size = tuple(frame.features["clip"].shape[1:3])
    wrong = (size[0] // 2, size[1] // 2)
    partition = frame_partition_ahead(frame.image, wrong, config)
    assert partition.feature_size == wrong
    expected = local_stage(frame, config, ["clip"])
    with pytest.warns(UserWarning, match=rf"computed ahead are \({wrong[0]}, {wrong[1]}\).*recomputing"):
        got = local_stage(frame, config, ["clip"], partition=partition)
    labels, segments = frame_partition(frame.image, size, config)  # what the main thread computes
    np.testing.assert_array_equal(got.labels, labels)
    np.testing.assert_array_equal(got.labels, expected.labels)
    assert got.num_segments == segments and got.feature_size == expected.feature_size
    torch.testing.assert_close(got.codebooks["clip"], expected.codebooks["clip"], rtol=0, atol=0)


def test_progress_receives_each_batch_once_in_order_also_on_resume(frames, tmp_path):
    full, out = tmp_path / "full.vqff", tmp_path / "resumed.vqff"
    quantize_frames(lambda i: frames[i], 10, SETS, CONFIG, full, progress=False)
    first, written = Recorder(), []
    with pytest.raises(Crash):
        quantize_frames(
            OnlyFrames(frames, crash_at=9),
            10,
            SETS,
            CONFIG,
            out,
            progress=first,
            on_batch=lambda index, batch: written.append(index),
        )
    names = [f.name for f in frames]
    assert first.events == [
        ("start", 10, 0),
        ("batch", 0, names[0:4]),
        ("batch", 1, names[4:8]),
        ("finish",),  # also after the error
    ]
    assert written == [0, 1]
    second = Recorder()
    source = OnlyFrames(frames)
    quantize_frames(source, 10, SETS, CONFIG, out, progress=second, resume=True)
    assert source.calls == [8, 9]
    assert second.events == [("start", 10, 8), ("batch", 2, names[8:10]), ("finish",)]
    assert out.read_bytes() == full.read_bytes()


def test_progress_gets_the_note_of_defaults_that_gave_way_once(frames, tmp_path):
    """The default superpixel count (2048) is more than the 48x64 label maps hold: one note, before the batches."""
    recorder = Recorder()
    quantize_frames(
        lambda i: frames[i], 10, SETS, QuantizerConfig(batch_size=4), tmp_path / "d.vqff", progress=recorder
    )
    kinds = [e[0] for e in recorder.events]
    assert kinds == ["start", "note", "batch", "batch", "batch", "finish"]
    assert recorder.events[1][1].startswith("note: the default 2048 superpixels are too many for the 3072 pixels")


@pytest.mark.parametrize("overlap", [False, True])
def test_the_runner_shuts_its_pool_down_on_error(frames, tmp_path, overlap):
    assert _superpixel_threads() == []
    source = Ahead(frames, crash_at=6) if not overlap else OnlyFrames(frames, crash_at=6)
    with pytest.raises(Crash):
        quantize_frames(
            source,
            10,
            SETS,
            CONFIG,
            tmp_path / "x.vqff",
            progress=False,
            superpixel_workers=3,
            overlap_superpixels=overlap,
        )
    assert _superpixel_threads() == []  # joined, none leaked
    if not overlap:
        assert source.drops == 2  # after batch 0 and after the failed batch 1

    runner = BatchRunner(Ahead(frames, crash_at=1), ["clip"], CONFIG, workers=2)
    with pytest.raises(Crash), runner:
        pool = runner.pool
        assert pool is not None
        runner.run(range(0, 4))
    assert runner.pool is None and _superpixel_threads() == []
    with pytest.raises(RuntimeError, match="shutdown"):
        pool.submit(print)
    with pytest.raises(ValueError, match="superpixel_workers must be >= 1"):
        BatchRunner(OnlyFrames(frames), ["clip"], CONFIG, workers=0)


def test_a_runner_without_threads_computes_inline(frames):
    with BatchRunner(Ahead(frames), ["clip"], CONFIG, workers=1) as runner:
        assert runner.pool is None
        batch = runner.run(range(4))
    assert batch.frame_names == [f.name for f in frames[:4]] and runner.source.offered == []
    assert set(batch.timings) >= {"source", "superpixels", "split", "local", "global"}
