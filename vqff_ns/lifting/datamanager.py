"""Semantic-lifting datamanagers: nerfstudio's training images replaced by ``(1 - m_i) * x_i + m_i * edit(x_i)``.

Two thin subclasses share one :class:`SemanticLifting` (masks from a VQ-FF and a prompt, an editor, the composite):

- :class:`SemanticLiftingDataManager`: nerfstudio's ray-sampling ``VanillaDataManager`` (nerfacto's; nerfacto's
  default ``ParallelDataManager`` samples in worker processes that would not see edited images). The cached batch
  of all training images is composited in place, so ``next_train`` is nerfstudio's.
- :class:`SemanticLiftingFullImageDataManager`: splatfacto's ``FullImageDatamanager``; the cached images are
  composited when they are first loaded.

Static editors (a folder of edited images, the recolour editor) edit every training image once, before training.
In-loop editors (InstructPix2Pix by default) follow Instruct-NeRF2NeRF's iterative dataset update: training starts on
the original images and, every ``edit_every`` steps, ``edits_per_update`` views (in turn) are rendered by the model,
edited, composited with their mask again and written back into the training images. Evaluation images are not
edited. Naive lifting (``mode naive``) is the same code path with the mask turned off (m_i = 1).

Only training builds the lifting (``test_mode == 'val'``): ``eval_setup`` of an edited run (viewer, rendering,
export) needs neither the VQ-FF nor the editor.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from jaxtyping import Float
from nerfstudio.cameras.cameras import Cameras
from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManager, VanillaDataManagerConfig
from nerfstudio.data.datamanagers.full_images_datamanager import FullImageDatamanager, FullImageDatamanagerConfig
from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackAttributes, TrainingCallbackLocation
from nerfstudio.utils.rich_utils import CONSOLE
from torch import Tensor

from vqff_ns.devices import check_device
from vqff_ns.lifting.composite import composite, like, to_float
from vqff_ns.lifting.editors import EditorConfigs, EditView, InstructPix2PixEditorConfig, resize_image
from vqff_ns.lifting.masks import LiftingMaskConfig, LiftingMasks


@dataclass
class SemanticLiftingConfig:
    """What the training images become: the mode, the masks (VQ-FF + prompt), the editor and its schedule."""

    mode: Literal["semantic", "naive"] = "semantic"
    """semantic: the edit only inside each image's mask; naive: the edit everywhere (the mask turned off)."""
    masks: LiftingMaskConfig = field(default_factory=LiftingMaskConfig)
    """VQ-FF file, prompt, threshold, dilation and feathering of the masks (semantic mode)."""
    editor: EditorConfigs = field(default_factory=InstructPix2PixEditorConfig)
    """The 2D editor: instruct-pix2pix (in-loop), folder (already-edited images) or recolour (deterministic)."""
    edit_every: int = 10
    """In-loop editors: an update every this many training steps (Instruct-NeRF2NeRF: 10)."""
    edits_per_update: int = 1
    """In-loop editors: views rendered, edited and written back per update (Instruct-NeRF2NeRF: 1)."""


class SemanticLifting:
    """Masks, editor and composite for one training set; see the module docstring.

    Args:
        config: the lifting settings.
        image_names: training image file stems, in dataset order.
        known_names: every image name of the dataset (train and eval), to check a folder of edits against.
        device: where masks and edits are computed.
    """

    def __init__(
        self,
        config: SemanticLiftingConfig,
        image_names: Sequence[str],
        known_names: Sequence[str] | None = None,
        device: str | torch.device = "cpu",
    ) -> None:
        if config.mode not in ("semantic", "naive"):
            raise ValueError(f"unknown lifting mode {config.mode!r}; use 'semantic' or 'naive'")
        if config.edit_every < 1 or config.edits_per_update < 1:
            raise ValueError(
                f"edit_every and edits_per_update must be >= 1, got {config.edit_every} and {config.edits_per_update}"
            )
        self.config = config
        self.device = check_device(device)
        self.image_names = list(image_names)
        self.masks = LiftingMasks(config.masks, self.image_names, self.device) if config.mode == "semantic" else None
        self.editor = config.editor.setup(device=self.device)
        self.editor.prepare(self.image_names, known_names)
        self.originals: dict[int, Tensor] = {}
        """The unedited training images (as cached by nerfstudio), kept for in-loop editors."""
        self.updates = 0
        """In-loop updates done so far."""
        self.mask_fractions = np.full(len(self.image_names), np.nan)
        """Mean of each image's last mask (1 in naive mode); NaN before an image is composited."""
        self._order = itertools.cycle(range(len(self.image_names)))

    @property
    def in_loop(self) -> bool:
        return bool(self.editor.in_loop)

    def mask(self, i: int, size: tuple[int, int]) -> Float[Tensor, "H W"] | None:
        """The soft mask of image ``i`` at ``size``; None in naive mode (the mask turned off)."""
        return None if self.masks is None else self.masks.mask(i, size)

    def lift(
        self, i: int, original: Tensor, edit_input: Tensor | None = None, step: int | None = None
    ) -> Float[Tensor, "H W C"]:
        """``composite(original, edit(edit_input or original), mask_i)`` of image ``i``, float on ``device``.

        ``original`` may be uint8 or float, RGB or RGBA; ``edit_input`` is what the editor edits (the current render
        for in-loop updates), resized to the original's size when it differs.
        """
        original = to_float(original).to(self.device)
        size = (int(original.shape[0]), int(original.shape[1]))
        mask = self.mask(i, size)
        source = original[..., :3] if edit_input is None else to_float(edit_input)[..., :3].to(self.device)
        if tuple(source.shape[:2]) != size:
            source = resize_image(source, size)
        view = EditView(index=i, name=self.image_names[i], original=original[..., :3], mask=mask, step=step)
        edited = self.editor.edit(source, view)
        self.mask_fractions[i] = 1.0 if mask is None else float(mask.mean())
        return composite(original, edited, mask)

    def apply(self, get_image: Callable[[int], Tensor], set_image: Callable[[int, Tensor], None]) -> None:
        """Before training: composites every image (static editors) or keeps the originals (in-loop editors)."""
        from rich.progress import track

        n = len(self.image_names)
        if self.in_loop:
            self.originals = {i: get_image(i).clone() for i in range(n)}
            CONSOLE.print(
                f"Semantic lifting ({self.config.mode}): {type(self.editor).__name__} edits {self.config.edits_per_update}"
                f" view(s) every {self.config.edit_every} steps"
            )
            return
        for i in track(range(n), description=f"Semantic lifting ({self.config.mode})", transient=True):
            set_image(i, self.lift(i, get_image(i)))
        CONSOLE.print(self.summary())

    def update(self, step: int, render: Callable[[int], Tensor], set_image: Callable[[int, Tensor], None]) -> None:
        """One in-loop update: the next views are rendered, edited, composited with their originals and masks."""
        for _ in range(self.config.edits_per_update):
            i = next(self._order)
            set_image(i, self.lift(i, self.originals[i], edit_input=render(i), step=step))
            self.updates += 1

    def summary(self) -> str:
        done = self.mask_fractions[~np.isnan(self.mask_fractions)]
        if self.masks is None:
            return f"Semantic lifting (naive): {len(done)} images edited everywhere"
        prompt = self.config.masks.prompt or self.config.masks.prompt_embedding
        return (
            f"Semantic lifting: {prompt!r} masks cover {100 * float(done.mean() if len(done) else 0):.1f}% of the "
            f"pixels on average; {int((done > 0).sum())}/{len(done)} images edited"
        )


def _render_rgb(model, camera: Cameras) -> Tensor:
    """The model's RGB render of one camera, in evaluation mode, without gradients."""
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            return model.get_outputs_for_camera(camera.to(model.device))["rgb"]
    finally:
        model.train(was_training)


def _names(filenames: Sequence[Path | str]) -> list[str]:
    return [Path(p).stem for p in filenames]


def _check_unique(names: list[str]) -> None:
    if len(set(names)) != len(names):
        raise ValueError(
            "several training images share a file stem; semantic lifting matches images to VQ-FF frames and edits by "
            "stem, so stems must be unique"
        )


# ----------------------------------------------------------------------------------------------------------------------
# Ray-based (nerfacto)
# ----------------------------------------------------------------------------------------------------------------------


@dataclass
class SemanticLiftingDataManagerConfig(VanillaDataManagerConfig):
    """nerfstudio's ray-sampling datamanager whose training images are semantically lifted edits."""

    _target: type = field(default_factory=lambda: SemanticLiftingDataManager)
    """Datamanager class to instantiate."""
    lifting: SemanticLiftingConfig = field(default_factory=SemanticLiftingConfig)
    """Mode, masks, editor and in-loop schedule."""


class SemanticLiftingDataManager(VanillaDataManager):
    """:class:`VanillaDataManager` serving lifted training images; see the module docstring.

    Attributes:
        lifting: the :class:`SemanticLifting` (None outside training).
        image_batch: nerfstudio's cached batch of all training images, composited in place.
    """

    config: SemanticLiftingDataManagerConfig
    lifting: SemanticLifting | None = None

    def setup_train(self) -> None:
        super().setup_train()
        if self.test_mode != "val":
            return
        if not self.train_image_dataloader.cache_all_images:
            raise ValueError(
                "semantic lifting edits the cached training images, so all of them must stay cached: leave "
                "--pipeline.datamanager.train-num-images-to-sample-from at -1"
            )
        self.image_batch = next(self.iter_train_image_dataloader)  # the one cached batch, yielded every step
        self._positions = {int(idx): p for p, idx in enumerate(self.image_batch["image_idx"].tolist())}
        names = _names(self.train_dataset.image_filenames)
        _check_unique(names)
        self.lifting = SemanticLifting(
            self.config.lifting, names, names + _names(self.eval_dataset.image_filenames), device=self.device
        )
        self.lifting.apply(self._train_image, self._set_train_image)

    def _train_image(self, i: int) -> Tensor:
        """Training image ``i`` (dataset order) in the cached batch (which holds them shuffled)."""
        return self.image_batch["image"][self._positions[i]]

    def _set_train_image(self, i: int, image: Tensor) -> None:
        target = self._train_image(i)
        target.copy_(like(image, target))

    def get_training_callbacks(self, training_callback_attributes: TrainingCallbackAttributes) -> list:
        callbacks = list(super().get_training_callbacks(training_callback_attributes))
        return callbacks + _in_loop_callbacks(self, training_callback_attributes, self.train_dataset.cameras)


# ----------------------------------------------------------------------------------------------------------------------
# Full images (splatfacto)
# ----------------------------------------------------------------------------------------------------------------------


@dataclass
class SemanticLiftingFullImageDataManagerConfig(FullImageDatamanagerConfig):
    """splatfacto's full-image datamanager whose training images are semantically lifted edits."""

    _target: type = field(default_factory=lambda: SemanticLiftingFullImageDataManager)
    """Datamanager class to instantiate."""
    lifting: SemanticLiftingConfig = field(default_factory=SemanticLiftingConfig)
    """Mode, masks, editor and in-loop schedule."""


class SemanticLiftingFullImageDataManager(FullImageDatamanager):
    """:class:`FullImageDatamanager` serving lifted training images; see the module docstring.

    Attributes:
        lifting: the :class:`SemanticLifting` (None outside training).
    """

    config: SemanticLiftingFullImageDataManagerConfig

    def __init__(
        self,
        config: SemanticLiftingFullImageDataManagerConfig,
        device: torch.device | str = "cpu",
        test_mode: Literal["test", "val", "inference"] = "val",
        world_size: int = 1,
        local_rank: int = 0,
        **kwargs,
    ) -> None:
        super().__init__(
            config, device=device, test_mode=test_mode, world_size=world_size, local_rank=local_rank, **kwargs
        )
        self.lifting: SemanticLifting | None = None
        if test_mode == "val":
            names = _names(self.train_dataset.image_filenames)
            _check_unique(names)
            # Built now, so that a missing VQ-FF or a bad folder of edits fails before training starts.
            self.lifting = SemanticLifting(
                config.lifting, names, names + _names(self.eval_dataset.image_filenames), device=self.device
            )
            _ = self.cached_train  # cache and composite now: edits fail before training, in-loop updates find originals

    @cached_property
    def cached_train(self) -> list[dict[str, Tensor]]:
        """nerfstudio's cached training images, composited (or kept as originals for an in-loop editor); in training
        they are loaded when the datamanager is built."""
        cached = self._load_images("train", cache_images_device=self.config.cache_images)
        if self.lifting is not None:

            def set_image(i: int, image: Tensor) -> None:
                cached[i]["image"].copy_(like(image, cached[i]["image"]))

            self.lifting.apply(lambda i: cached[i]["image"], set_image)
        return cached

    def _set_train_image(self, i: int, image: Tensor) -> None:
        target = self.cached_train[i]["image"]
        target.copy_(like(image, target))

    def get_training_callbacks(self, training_callback_attributes: TrainingCallbackAttributes) -> list:
        callbacks = list(super().get_training_callbacks(training_callback_attributes))
        return callbacks + _in_loop_callbacks(self, training_callback_attributes, self.train_dataset.cameras)


def _in_loop_callbacks(datamanager, attributes: TrainingCallbackAttributes, cameras: Cameras) -> list:
    """The iterative dataset update of an in-loop editor, run before every ``edit_every``-th training step (before
    the step's forward pass, so that the update's render does not replace the step's rasterization info that
    splatfacto's densification reads after the backward pass)."""
    lifting: SemanticLifting | None = datamanager.lifting
    if lifting is None or not lifting.in_loop:
        return []
    pipeline = attributes.pipeline
    if pipeline is None:
        raise ValueError("in-loop editing renders views with the model: the training callbacks need the pipeline")

    def render(i: int) -> Tensor:
        return _render_rgb(pipeline.model, cameras[i : i + 1])

    def iterative_update(step: int) -> None:
        lifting.update(step, render, datamanager._set_train_image)

    return [
        TrainingCallback(
            [TrainingCallbackLocation.BEFORE_TRAIN_ITERATION],
            iterative_update,
            update_every_num_iters=lifting.config.edit_every,
        )
    ]
