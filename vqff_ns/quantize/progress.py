"""Progress of a quantization, reported through a callback; the Rich bar of the CLI is one implementation."""

from __future__ import annotations

from vqff_ns.quantize.stages import QuantizedBatch


class QuantizeProgress:
    """Receives a quantization's progress on this process; every method does nothing by default.

    The order of calls: :meth:`start` once, :meth:`note` at any time, :meth:`batch_done` once per batch this process
    quantizes (in increasing batch index; on a resume only the unfinished ones), :meth:`finish` once at the end, also
    after an error.
    """

    def start(self, total_frames: int, done_frames: int) -> None:
        """``total_frames`` frames to account for, of which ``done_frames`` were finished by an earlier run."""

    def note(self, message: str) -> None:
        """A line for the user (e.g. which defaults gave way to the frames' size); said once, on rank 0."""

    def batch_done(self, index: int, batch: QuantizedBatch) -> None:
        """Batch ``index`` was quantized and written (``batch.timings`` has its stage times, in seconds)."""

    def finish(self) -> None:
        """The run ended (or failed)."""


class RichProgressBar(QuantizeProgress):
    """A Rich progress bar of frames (finished batches of an earlier run counted as done).

    Args:
        label: the bar's title.
        enabled: False shows nothing (e.g. on ranks but 0).
    """

    def __init__(self, label: str = "quantize", enabled: bool = True) -> None:
        self.label, self.enabled = label, enabled
        self._bar = None
        self._task = None

    def start(self, total_frames: int, done_frames: int) -> None:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        columns = (
            TextColumn(f"[bold]{self.label}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
        )
        self._bar = Progress(*columns, disable=not self.enabled, transient=False)
        self._bar.start()
        self._task = self._bar.add_task("frames", total=total_frames, completed=done_frames)

    def note(self, message: str) -> None:
        if self.enabled and self._bar is not None:
            self._bar.console.print(message, highlight=False, soft_wrap=True)

    def batch_done(self, index: int, batch: QuantizedBatch) -> None:
        self._bar.advance(self._task, len(batch.frame_names))

    def finish(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None
