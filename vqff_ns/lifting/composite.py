"""The composite of semantic lifting, ``x' = (1 - m) * x + m * edit(x)``, and a composited copy of a dataset.

:func:`composite` is the one formula every path uses (the datamanagers, in-loop updates, ``ns-vqff composite``);
naive lifting is the same call with no mask (``m = 1``). :func:`write_composited_dataset` writes a copy of a
nerfstudio dataset whose images are composited, for users who prefer to retrain from scratch with any method.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import torch
import tyro
from jaxtyping import Float
from torch import Tensor

from vqff_ns.devices import check_device
from vqff_ns.errors import SceneMismatchError
from vqff_ns.identity import SCENE_KEY, check_images
from vqff_ns.io import load_image
from vqff_ns.lifting.editors import EditorConfigs, EditView, RecolourEditorConfig
from vqff_ns.lifting.masks import LiftingMaskConfig, LiftingMasks

PER_FRAME_FILE_KEYS: tuple[str, ...] = ("mask_path", "depth_file_path")
"""Per-frame files of transforms.json copied unchanged into the composited dataset."""
TOP_LEVEL_FILE_KEYS: tuple[str, ...] = ("ply_file_path",)
"""Top-level files of transforms.json copied unchanged."""


def composite(
    original: Float[Tensor, "H W C"], edited: Float[Tensor, "H W 3"], mask: Float[Tensor, "H W"] | None
) -> Float[Tensor, "H W C"]:
    """``(1 - mask) * original + mask * edited`` on RGB; an alpha channel of the original is kept.

    ``mask`` None is naive lifting (the edit everywhere). Float images in [0, 1]; the result is float32.
    """
    if original.ndim != 3 or original.shape[-1] not in (3, 4):
        raise ValueError(f"images must be [H, W, 3 or 4], got {tuple(original.shape)}")
    if tuple(edited.shape) != (*original.shape[:2], 3):
        raise ValueError(
            f"the edited image is {tuple(edited.shape)} but the original is {tuple(original.shape)}; an editor must "
            "return an [H, W, 3] image of the original's size"
        )
    rgb = original[..., :3].float()
    edited = edited.to(rgb.device).float()
    if mask is None:
        out = edited
    else:
        if tuple(mask.shape) != tuple(original.shape[:2]):
            raise ValueError(f"mask is {tuple(mask.shape)} but the image is {tuple(original.shape[:2])}")
        m = mask.to(rgb.device).float()[..., None]
        out = (1.0 - m) * rgb + m * edited
    if original.shape[-1] == 4:
        out = torch.cat([out, original[..., 3:].float()], dim=-1)
    return out


def to_float(image: Tensor) -> Float[Tensor, "H W C"]:
    """uint8 or float image -> float32 in [0, 1]."""
    return image.float() / 255.0 if image.dtype == torch.uint8 else image.float()


def like(image: Float[Tensor, "H W C"], reference: Tensor) -> Tensor:
    """A float image in [0, 1] in the dtype (uint8 or float) and device of ``reference``."""
    if reference.dtype == torch.uint8:
        return (image.clamp(0.0, 1.0) * 255.0 + 0.5).to(torch.uint8).to(reference.device)
    return image.to(device=reference.device, dtype=reference.dtype)


# ----------------------------------------------------------------------------------------------------------------------
# Composited copy of a nerfstudio dataset
# ----------------------------------------------------------------------------------------------------------------------


@dataclass
class CompositeConfig:
    """A composited copy of a nerfstudio dataset (``ns-vqff composite`` takes this config itself)."""

    data: Path
    """The nerfstudio dataset (a folder with transforms.json)."""
    output: Path
    """Folder to write the composited copy to (transforms.json, the composited images, the per-frame masks and
    depths and point cloud it names)."""
    mode: Literal["semantic", "naive"] = "semantic"
    """semantic: composite the edit inside the mask; naive: the edit everywhere (mask turned off)."""
    masks: Annotated[LiftingMaskConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=LiftingMaskConfig)
    """VQ-FF, prompt and mask shaping (semantic mode)."""
    editor: EditorConfigs = field(default_factory=RecolourEditorConfig)
    """The 2D editor (on the command line: editor:recolour, the default, which runs on any capture; editor:folder,
    already-edited images; editor:instruct-pix2pix); each original is edited once (in-loop editors too: their render
    is the original). Any :class:`~vqff_ns.lifting.editors.EditorConfig` in Python."""
    device: str = "cpu"
    """Device for masks and edits ('cpu', 'cuda')."""
    overwrite: bool = False
    """Replace an existing output folder."""
    write_masks: bool = True
    """Also write each image's mask as <output>/lifting_masks/<image stem>.png (uint8, 255 = edited)."""


def _frame_paths(transforms: dict[str, Any], data: Path) -> list[Path]:
    frames = transforms.get("frames")
    if not isinstance(frames, list) or not frames:
        raise ValueError(f"{data / 'transforms.json'} has no frames: it is not a nerfstudio dataset")
    paths = []
    for frame in frames:
        if not isinstance(frame, dict) or "file_path" not in frame:
            raise ValueError(f"{data / 'transforms.json'}: a frame without 'file_path'")
        paths.append(Path(frame["file_path"]))
    names = [p.stem for p in paths]
    if len(set(names)) != len(names):
        raise ValueError(
            f"{data / 'transforms.json'} has several images with the same file stem; masks and edits are matched by "
            "stem, so the stems must be unique"
        )
    return paths


def _relative(path: Path, what: str) -> Path:
    if path.is_absolute() or ".." in path.parts:
        raise ValueError(f"{what} {path} is not inside the dataset folder; composite copies relative paths only")
    return path


def write_composited_dataset(config: CompositeConfig, progress: bool = True) -> dict[str, Any]:
    """Writes ``config.output``: a copy of the dataset whose images are composited; returns a summary.

    The copy is built in a temporary folder beside the output and renamed into place at the end, so an interrupted
    run leaves no half-written dataset.

    Raises:
        FileNotFoundError: no dataset, VQ-FF or image file.
        FileExistsError: the output exists and ``overwrite`` is off.
        ValueError: mismatched names or sizes, and the errors of :class:`~vqff_ns.lifting.masks.LiftingMasks`.
        SceneMismatchError: the VQ-FF was made from other images (its frames' content hashes differ).
    """
    from PIL import Image

    data, output = Path(config.data), Path(config.output)
    transforms_path = data / "transforms.json"
    if not transforms_path.is_file():
        raise FileNotFoundError(f"{transforms_path} not found: --data must be a nerfstudio dataset folder")
    if config.mode not in ("semantic", "naive"):
        raise ValueError(f"unknown lifting mode {config.mode!r}; use 'semantic' or 'naive'")
    if output.exists() and not config.overwrite:
        raise FileExistsError(f"{output} exists; pass --overwrite to replace it")
    if output.resolve() == data.resolve():
        raise ValueError("the output folder must differ from the dataset folder")
    device = check_device(config.device)
    transforms = json.loads(transforms_path.read_text())
    paths = [_relative(p, "image") for p in _frame_paths(transforms, data)]
    missing = [p for p in paths if not (data / p).is_file()]
    if missing:
        raise FileNotFoundError(
            f"{len(missing)} images named in transforms.json are missing (e.g. {data / missing[0]})"
        )
    names = [p.stem for p in paths]

    masks = None
    if config.mode == "semantic":
        masks = LiftingMasks(config.masks, names, device=device)
        # Same frame names are not the same scene: the file's content hashes of its frames decide (when it has them).
        try:
            check_images(
                masks.vqff.metadata.get(SCENE_KEY),
                {name: data / path for name, path in zip(names, paths, strict=True)},
                f"--data {data} (for --vqff {config.masks.vqff})",
            )
        except SceneMismatchError as e:
            raise SceneMismatchError(f"{e}, or the --vqff exported from a run on this dataset") from None
    editor = config.editor.setup(device=device)
    editor.prepare(names, names)

    output.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=output.parent, prefix=f".{output.name}.", suffix=".tmp"))
    fractions = []
    try:
        from rich.progress import track

        for i, (path, name) in enumerate(
            track(list(zip(paths, names, strict=True)), description="Compositing", disable=not progress)
        ):
            original = torch.from_numpy(load_image(data / path).astype(np.float32) / 255.0).to(device)
            mask = None if masks is None else masks.mask(i, tuple(original.shape[:2]))
            edited = editor.edit(original, EditView(index=i, name=name, original=original, mask=mask))
            out = composite(original, edited, mask)
            target = tmp / path
            target.parent.mkdir(parents=True, exist_ok=True)
            pixels = (out.clamp(0, 1) * 255.0 + 0.5).to(torch.uint8).cpu().numpy()
            Image.fromarray(pixels).save(
                target, **({"quality": 95} if target.suffix.lower() in (".jpg", ".jpeg") else {})
            )
            fractions.append(1.0 if mask is None else float(mask.mean()))
            if config.write_masks:
                (tmp / "lifting_masks").mkdir(exist_ok=True)
                m = torch.ones(original.shape[:2]) if mask is None else mask.cpu()
                Image.fromarray((m.numpy() * 255.0 + 0.5).astype(np.uint8)).save(tmp / "lifting_masks" / f"{name}.png")
        for frame in transforms["frames"]:
            for key in PER_FRAME_FILE_KEYS:
                if key in frame:
                    _copy(data, tmp, _relative(Path(frame[key]), key))
        for key in TOP_LEVEL_FILE_KEYS:
            if key in transforms:
                _copy(data, tmp, _relative(Path(transforms[key]), key))
        summary = {
            "source": str(data.resolve()),
            "mode": config.mode,
            "prompt": config.masks.prompt,
            "threshold": None if masks is None else masks.threshold,
            "editor": type(editor).__name__,
            "images": len(paths),
            "mean_mask_fraction": float(np.mean(fractions)),
        }
        (tmp / "lifting.json").write_text(json.dumps(summary, indent=2, allow_nan=False))
        shutil.copy2(transforms_path, tmp / "transforms.json")
        os.chmod(tmp, 0o777 & ~_umask())
        _replace_dir(tmp, output)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    summary["output"] = str(output)
    return summary


def _copy(src_root: Path, dst_root: Path, relative: Path) -> None:
    src = src_root / relative
    if not src.exists():
        raise FileNotFoundError(f"{src} (named in transforms.json) not found")
    dst = dst_root / relative
    if dst.exists():
        return
    dst.parent.mkdir(parents=True, exist_ok=True)
    if src.is_dir():
        shutil.copytree(src, dst)
    else:
        shutil.copy2(src, dst)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _replace_dir(new: Path, target: Path) -> None:
    """Renames ``new`` to ``target``; an existing target is moved aside first and removed after the rename."""
    if not target.exists():
        os.replace(new, target)
        return
    old = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.", suffix=".old"))
    os.rmdir(old)
    os.replace(target, old)
    try:
        os.replace(new, target)
    except BaseException:
        os.replace(old, target)
        raise
    shutil.rmtree(old, ignore_errors=True)
