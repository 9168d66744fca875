"""What a frame selection leaves on disk, ready for any VLM.

``output_dir/``

- ``selection.json``: question, CLIP query, settings, the selected frames in order (rank, name, group, mask area
  fraction, pixels, maximum relevancy, scale, file) and every frame's area and score;
- ``frames/<rank>_<frame name><suffix>``: the selected images, copied or symlinked from the images folder recorded
  in the VQ-FF (metadata ``images_dir``) or a given one; the rank prefix keeps the VLM's order when listed by name;
- ``contact_sheet.png``: thumbnails of the selected frames with their relevancy masks tinted and a caption each.

Every file is written atomically; re-running into the same folder replaces the frames a previous selection left.
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from jaxtyping import Bool, UInt8
from numpy import ndarray

from vqff_ns.eqa.config import OutputConfig
from vqff_ns.io import png_bytes, write_atomic

if TYPE_CHECKING:
    from vqff_ns.eqa.selection import FrameSelection
    from vqff_ns.vqff import VQFeatureField

SELECTION_FILE = "selection.json"
CONTACT_SHEET_FILE = "contact_sheet.png"
FRAMES_DIR = "frames"
_MASK_TINT = np.array([255.0, 40.0, 40.0])
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".JPG", ".JPEG", ".PNG")


@dataclass
class SelectionOutputs:
    """Paths written by :func:`write_selection`."""

    output_dir: Path
    """The folder."""
    selection_json: Path
    """``selection.json``."""
    frames: list[Path]
    """Selected frame files in order (empty with frames='none')."""
    contact_sheet: Path | None
    """``contact_sheet.png``, or None when not asked for."""


def frame_image_paths(vqff: VQFeatureField, images_dir: Path | None = None) -> list[Path | None]:
    """The image file of each frame (matched by stem to the frame name), None where there is none.

    ``images_dir`` overrides the folder recorded in the VQ-FF's metadata (``images_dir``). Raises
    FileNotFoundError when neither names an existing folder.
    """
    folder = images_dir if images_dir is not None else vqff.metadata.get("images_dir")
    if folder is None:
        raise FileNotFoundError(
            "this VQ-FF records no images folder: pass --images-dir (or frames='none' to write only the JSON)"
        )
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(
            f"images folder not found: {folder}; pass --images-dir with the episode's frames (or frames='none')"
        )
    by_stem: dict[str, Path] = {}
    for p in sorted(folder.iterdir()):
        if p.is_file() and p.suffix in _IMAGE_SUFFIXES:
            by_stem.setdefault(p.stem, p)
    return [by_stem.get(name) for name in vqff.frame_names]


def write_selection(
    result: FrameSelection,
    vqff: VQFeatureField,
    output_dir: Path,
    images_dir: Path | None = None,
    config: OutputConfig = OutputConfig(),
    *,
    thumbnail_width: int = 192,
    columns: int = 6,
) -> SelectionOutputs:
    """Writes ``selection.json``, the selected frames and the contact sheet (see the module docstring).

    Args:
        result: what :func:`~vqff_ns.eqa.selection.select_relevant_frames` returned for ``vqff``.
        vqff: the VQ-FF it selected from (frame names, images folder, label maps for the masks).
        output_dir: folder to write into (created).
        images_dir: folder of the frames' images; None: the one recorded in the VQ-FF.
        config: ``frames``: 'copy' the images, 'symlink' them (absolute links), or 'none' (JSON and contact sheet
            only); ``contact_sheet``: also write ``contact_sheet.png`` (thumbnails from the images when found, else
            masks only).
        thumbnail_width: width of each contact-sheet tile in pixels.
        columns: tiles per contact-sheet row.
    """
    frames, contact_sheet = config.frames, config.contact_sheet
    if frames not in ("copy", "symlink", "none"):
        raise ValueError(f"frames must be 'copy', 'symlink' or 'none', got {frames!r}")
    if result.frame_names != list(vqff.frame_names):
        raise ValueError("the selection was made on a different VQ-FF (its frame names differ)")
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    selected = result.frames()

    images: list[Path | None] | None = None
    if frames != "none":
        images = frame_image_paths(vqff, images_dir)
        missing = [f["name"] for f in selected if images[f["index"]] is None]
        if missing:
            folder = images_dir or vqff.metadata.get("images_dir")
            raise FileNotFoundError(
                f"no image for {len(missing)} selected frames in {folder} (e.g. {missing[0]}.png); images must be "
                "named <frame name>.<png|jpg>; pass the right --images-dir or frames='none'"
            )
    elif contact_sheet:
        try:
            images = frame_image_paths(vqff, images_dir)
        except FileNotFoundError:
            images = None  # the contact sheet then shows masks only

    _remove_previous_frames(output_dir)
    frame_paths: list[Path] = []
    if frames != "none":
        (output_dir / FRAMES_DIR).mkdir(exist_ok=True)
        for f in selected:
            source = images[f["index"]]
            target = output_dir / FRAMES_DIR / f"{f['rank']:03d}_{f['name']}{source.suffix}"
            if frames == "copy":
                write_atomic(target, source.read_bytes())
            else:
                _symlink_atomic(source.resolve(), target)
            f["file"] = str(target.relative_to(output_dir))
            frame_paths.append(target)

    sheet_path = None
    if contact_sheet:
        tiles, captions = [], []
        for f in selected:
            path = None if images is None else images[f["index"]]
            mask = result.query.mask(f["index"]) if result.query is not None else None
            tiles.append(_tile(path, mask, vqff.image_size, thumbnail_width))
            captions.append(f"#{f['rank']} {f['name']}  {100 * f['area_fraction']:.0f}% {f['group']}")
        title = f"{result.question}  ->  '{result.keywords}'  ({len(selected)}/{result.selection.num_frames} frames)"
        sheet_path = output_dir / CONTACT_SHEET_FILE
        write_atomic(sheet_path, png_bytes(make_contact_sheet(tiles, captions, columns=columns, title=title)))

    record = result.to_dict()
    record["selected"] = selected
    record["frames_mode"] = frames
    record["contact_sheet"] = CONTACT_SHEET_FILE if sheet_path is not None else None
    write_atomic(output_dir / SELECTION_FILE, json.dumps(record, indent=2).encode())
    return SelectionOutputs(output_dir, output_dir / SELECTION_FILE, frame_paths, sheet_path)


def make_contact_sheet(
    tiles: Sequence[UInt8[ndarray, "h w 3"]],
    captions: Sequence[str],
    columns: int = 6,
    title: str | None = None,
    caption_height: int = 14,
) -> UInt8[ndarray, "H W 3"]:
    """Tiles (all one size) in a grid, each with a caption below; an optional title line on top. [H, W, 3] uint8."""
    from PIL import Image, ImageDraw, ImageFont

    if len(tiles) != len(captions):
        raise ValueError(f"{len(tiles)} tiles but {len(captions)} captions")
    if columns < 1:
        raise ValueError(f"columns must be >= 1, got {columns}")
    font = ImageFont.load_default()
    th, tw = (tiles[0].shape[:2]) if tiles else (caption_height, 320)
    cols = max(1, min(columns, len(tiles)))
    rows = (len(tiles) + cols - 1) // cols
    top = caption_height + 4 if title else 0
    pad = 2
    sheet = Image.new("RGB", (cols * (tw + pad) + pad, top + rows * (th + caption_height + pad) + pad), (24, 24, 24))
    draw = ImageDraw.Draw(sheet)
    if title:
        draw.text((pad + 2, 2), title, fill=(255, 255, 255), font=font)
    if not tiles:
        draw.text((pad + 2, top + 2), "no frames selected", fill=(200, 200, 200), font=font)
    for k, (tile, caption) in enumerate(zip(tiles, captions, strict=True)):
        if tile.shape[:2] != (th, tw):
            raise ValueError(f"tile {k} is {tile.shape[:2]}, the first is {(th, tw)}; tiles must share one size")
        r, c = divmod(k, cols)
        x, y = pad + c * (tw + pad), top + pad + r * (th + caption_height + pad)
        sheet.paste(Image.fromarray(np.ascontiguousarray(tile)), (x, y))
        draw.text((x + 2, y + th + 1), caption, fill=(235, 235, 235), font=font)
    return np.asarray(sheet)


def _tile(
    image_path: Path | None, mask: Bool[ndarray, "H W"] | None, size: tuple[int, int], width: int
) -> UInt8[ndarray, "h w 3"]:
    """Thumbnail of a frame with its mask tinted red; grey (mask only) when the image is unknown."""
    from PIL import Image

    h, w = size
    height = max(1, round(width * h / w))
    if image_path is not None:
        with Image.open(image_path) as im:
            base = np.asarray(im.convert("RGB").resize((width, height), Image.Resampling.BILINEAR), dtype=np.float32)
    else:
        base = np.full((height, width, 3), 96.0, dtype=np.float32)
    if mask is not None:
        m = Image.fromarray(mask.astype(np.uint8) * 255).resize((width, height), Image.Resampling.NEAREST)
        alpha = 0.45 * (np.asarray(m) > 0)[..., None]
        base = (1 - alpha) * base + alpha * _MASK_TINT
    return base.clip(0, 255).astype(np.uint8)


def _symlink_atomic(source: Path, target: Path) -> None:
    """A symlink target -> source, replacing whatever is at target in one rename."""
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.parent / f".{target.name}.{secrets.token_hex(6)}.tmp"
    os.symlink(source, tmp)  # fails rather than follows if the name exists
    try:
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _remove_previous_frames(output_dir: Path) -> None:
    """Deletes the frame files a previous selection.json in this folder lists (never anything else)."""
    previous = output_dir / SELECTION_FILE
    if not previous.is_file():
        return
    try:
        entries = json.loads(previous.read_text()).get("selected", [])
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
        return
    frames_dir = (output_dir / FRAMES_DIR).resolve()
    for entry in entries:
        name = entry.get("file") if isinstance(entry, dict) else None
        if not name:
            continue
        path = output_dir / name
        if path.parent.resolve() == frames_dir and (path.is_file() or path.is_symlink()):
            path.unlink()
