"""The frame source: what the quantizer pulls frames from, one at a time (a trained field, files, the synthetic scene)."""

from __future__ import annotations

import abc
from collections.abc import Callable

from jaxtyping import UInt8
from numpy import ndarray

from vqff_ns.quantize.stages import FrameInput


class FrameSource(abc.ABC):
    """Returns frame i (rendering or loading its feature maps); the quantizer calls it only for frames of unfinished
    batches, in order within a batch.

    Subclasses implement ``__call__``. A source that can give a frame's superpixel image ahead of its feature maps,
    cheaper than the frame itself (e.g. an RGB render without the features), overrides :meth:`superpixel_input`:
    the quantizer then computes a batch's superpixels on worker threads while the source renders the features
    (skimage's SLIC releases the GIL). A source that keeps what it gave ahead (to reuse it in ``__call__``) overrides
    :meth:`drop_superpixel_inputs`. The file does not depend on either.
    """

    @abc.abstractmethod
    def __call__(self, i: int) -> FrameInput:
        """Frame ``i``: its RGB image and its feature maps per feature set."""

    def superpixel_input(self, i: int) -> tuple[UInt8[ndarray, "H0 W0 3"], tuple[int, int]] | None:
        """Frame ``i``'s superpixel image and the (H, W) of its feature maps, ahead of the frame; None (the default):
        the source cannot tell ahead, and that frame's superpixels are computed when it arrives."""
        return None

    def drop_superpixel_inputs(self) -> None:  # noqa: B027 (an optional hook: the default keeps nothing)
        """Forgets what :meth:`superpixel_input` kept; called after every batch, also when the batch failed."""


class FunctionSource(FrameSource):
    """A plain function ``i -> FrameInput`` (a lambda, a bound method) as a :class:`FrameSource` that offers nothing
    ahead."""

    def __init__(self, load: Callable[[int], FrameInput]) -> None:
        self.load = load

    def __call__(self, i: int) -> FrameInput:
        return self.load(i)


def as_frame_source(source: FrameSource | Callable[[int], FrameInput]) -> FrameSource:
    """``source`` itself when it is a :class:`FrameSource`, else the function wrapped (:class:`FunctionSource`).

    Raises:
        TypeError: ``source`` is not callable.
    """
    if isinstance(source, FrameSource):
        return source
    if not callable(source):
        raise TypeError(f"a frame source is a FrameSource or a function i -> FrameInput, got {type(source).__name__}")
    return FunctionSource(source)
