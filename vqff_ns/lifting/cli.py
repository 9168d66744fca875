"""``ns-vqff composite``: write a semantically lifted copy of a nerfstudio dataset (thin over
:func:`vqff_ns.lifting.composite.write_composited_dataset`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import tyro
from rich.console import Console

from vqff_ns.lifting.editors import EditorConfigs, FolderEditorConfig
from vqff_ns.lifting.masks import LiftingMaskConfig

CONSOLE = Console(width=120)


@dataclass
class Composite:
    """Composite 2D edits into a copy of a nerfstudio dataset, x' = (1 - m) x + m edit(x), masks from a VQ-FF prompt."""

    data: Path
    """The nerfstudio dataset (folder with transforms.json)."""
    output: Path
    """Folder for the composited copy (transforms.json, images, the masks/depths/point cloud it names)."""
    mode: Literal["semantic", "naive"] = "semantic"
    """semantic: the edit inside the prompt's mask only; naive: the edit everywhere (the mask turned off)."""
    masks: Annotated[LiftingMaskConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=LiftingMaskConfig)
    editor: EditorConfigs = field(default_factory=FolderEditorConfig)
    """The 2D edits: folder (already-edited images), instruct-pix2pix, or recolour."""
    device: str = "cpu"
    """Device for masks and edits ('cpu', 'cuda')."""
    overwrite: bool = False
    """Replace an existing output folder."""
    write_masks: bool = True
    """Also write the masks as <output>/lifting_masks/<image stem>.png."""

    def main(self) -> None:
        from vqff_ns.lifting.composite import CompositeConfig, write_composited_dataset

        summary = write_composited_dataset(
            CompositeConfig(
                data=self.data,
                output=self.output,
                mode=self.mode,
                masks=self.masks,
                editor=self.editor,
                device=self.device,
                overwrite=self.overwrite,
                write_masks=self.write_masks,
            )
        )
        CONSOLE.print(
            f"[green]wrote[/green] {summary['output']}: {summary['images']} images ({summary['mode']} lifting, mean mask "
            f"{100 * summary['mean_mask_fraction']:.1f}% of the pixels); train on it with e.g. "
            f"ns-train splatfacto --data {summary['output']}"
        )
