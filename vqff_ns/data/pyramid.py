"""LERF's multi-scale CLIP pyramid: CLIP embeddings of square image tiles at several sizes, per training image.

Tiles of side ``fraction * H`` pixels (LERF: 7 fractions from 0.05 to 0.5 of the image height) are cut on a regular
grid over the zero-padded image, encoded in batches and stored as float16 grids ``[N, n_rows, n_cols, D]``, one per
tile size. A training ray at pixel (y, x) with scale s (a tile fraction) gets the bilinear interpolation of the
four nearest tile centres of the two tile sizes around s, blended linearly across the scale axis.

Coordinates are continuous pixel coordinates: pixel (i, j) covers ``[i, i + 1) x [j, j + 1)``, so its centre is
``(i + 0.5, j + 0.5)``. Tile t of a size with side k, stride s and padding p covers pixels
``[t s - p, t s - p + k)``; its centre is ``t s - p + k / 2``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from jaxtyping import Float, Int
from torch import Tensor

from vqff_ns.encoders.base import FeatureEncoder

PYRAMID_FORMAT_VERSION = 1
"""Bumped whenever tiling or storage changes, so that cached pyramids of older versions are not reused."""


@dataclass
class CLIPPyramidConfig:
    """How the CLIP tile pyramid is cut and encoded (LERF's defaults)."""

    tile_size_range: tuple[float, float] = (0.05, 0.5)
    """Smallest and largest tile side, as fractions of the image height (LERF: 0.05 to 0.5)."""
    num_tile_sizes: int = 7
    """Number of tile sizes, spaced linearly over tile_size_range (LERF: 7)."""
    stride_ratio: float = 0.5
    """Step between neighbouring tiles as a fraction of the tile side, for tiles of small_tile_size and larger."""
    small_tile_size: float = 0.15
    """Below this tile fraction the stride ratio ramps linearly to 1.0 (no overlap) at the smallest size, as in
    LERF, which bounds the number of small tiles."""
    encode_batch_size: int = 256
    """Tiles per encoder call; affects speed and memory only, not the result (not part of the cache key)."""

    def __post_init__(self) -> None:
        lo, hi = (float(v) for v in self.tile_size_range)
        if not 0.0 < lo <= hi <= 1.0:
            raise ValueError(f"tile_size_range must satisfy 0 < min <= max <= 1, got {self.tile_size_range}")
        if self.num_tile_sizes < 1 or (lo == hi and self.num_tile_sizes != 1):
            raise ValueError(
                f"num_tile_sizes must be >= 1 (and 1 when the range is a single size), got {self.num_tile_sizes}"
            )
        if not 0.0 < self.stride_ratio <= 1.0:
            raise ValueError(f"stride_ratio must be in (0, 1], got {self.stride_ratio}")
        if self.encode_batch_size < 1:
            raise ValueError(f"encode_batch_size must be >= 1, got {self.encode_batch_size}")

    def tile_fractions(self) -> Float[np.ndarray, " L"]:
        """The tile sides as fractions of the image height, ascending."""
        return np.linspace(self.tile_size_range[0], self.tile_size_range[1], self.num_tile_sizes)

    def stride_ratio_for(self, fraction: float) -> float:
        """Stride / tile side for tiles of ``fraction``: 1.0 at the smallest size, ``stride_ratio`` from
        ``small_tile_size`` on."""
        lo = self.tile_size_range[0]
        if fraction >= self.small_tile_size or self.small_tile_size <= lo:
            return self.stride_ratio
        return float(np.interp(fraction, [lo, self.small_tile_size], [1.0, self.stride_ratio]))

    def cache_dict(self) -> dict[str, Any]:
        """The settings that change the pyramid's content (the cache key part)."""
        data = asdict(self)
        data.pop("encode_batch_size")
        data["tile_size_range"] = [float(v) for v in self.tile_size_range]
        data["format_version"] = PYRAMID_FORMAT_VERSION
        return data


@dataclass(frozen=True)
class TileGrid:
    """Geometry of the tiles of one size on an H x W image."""

    kernel: int
    """Tile side in pixels."""
    stride: int
    """Step between neighbouring tiles in pixels."""
    padding: int
    """Zero padding added on every side before tiling."""
    rows: int
    """Number of tiles along the height."""
    cols: int
    """Number of tiles along the width."""

    @classmethod
    def for_image(cls, height: int, width: int, fraction: float, stride_ratio: float) -> TileGrid:
        kernel = max(1, int(round(fraction * height)))
        stride = max(1, int(round(kernel * stride_ratio)))
        padding = kernel // 2
        rows = (height + 2 * padding - kernel) // stride + 1
        cols = (width + 2 * padding - kernel) // stride + 1
        return cls(kernel, stride, padding, rows, cols)

    @property
    def first_centre(self) -> float:
        """Continuous pixel coordinate of the centre of tile 0 (along either axis)."""
        return self.kernel / 2 - self.padding


def sample_grid_bilinear(
    grid: Float[Tensor, "N h w D"],
    image_idx: Int[Tensor, " R"],
    rows: Float[Tensor, " R"],
    cols: Float[Tensor, " R"],
) -> Float[Tensor, "R D"]:
    """Bilinear lookup in per-image feature grids at fractional cell coordinates (cell (i, j) sits at (i, j)).

    Coordinates outside the grid are clamped to its border cells. Returns float32 on the grid's device.
    """
    _, h, w, _ = grid.shape
    device = grid.device
    image_idx = image_idx.to(device=device, dtype=torch.long)
    r = rows.to(device=device, dtype=torch.float32).clamp(0, h - 1)
    c = cols.to(device=device, dtype=torch.float32).clamp(0, w - 1)
    r0, c0 = r.floor().long(), c.floor().long()
    r1, c1 = (r0 + 1).clamp(max=h - 1), (c0 + 1).clamp(max=w - 1)
    wr, wc = (r - r0)[:, None], (c - c0)[:, None]
    top = grid[image_idx, r0, c0].float() * (1 - wc) + grid[image_idx, r0, c1].float() * wc
    bottom = grid[image_idx, r1, c0].float() * (1 - wc) + grid[image_idx, r1, c1].float() * wc
    return top * (1 - wr) + bottom * wr


def scale_interpolation(
    values: Float[Tensor, " L"], scales: Float[Tensor, " R"]
) -> tuple[Int[Tensor, " R"], Float[Tensor, " R"]]:
    """For each scale, the index l of the lower of the two stored scales around it and the blend weight towards
    l + 1 (scales outside the stored range are clamped to it). ``values`` must be ascending; with a single stored
    scale, l = 0 and the weight is 0."""
    values = values.to(device=scales.device, dtype=torch.float32)
    if len(values) == 1:
        return torch.zeros_like(scales, dtype=torch.long), torch.zeros_like(scales, dtype=torch.float32)
    s = scales.float().clamp(values[0], values[-1])
    lower = (torch.searchsorted(values, s, right=True) - 1).clamp(0, len(values) - 2)
    span = (values[lower + 1] - values[lower]).clamp_min(1e-12)
    return lower, ((s - values[lower]) / span).clamp(0, 1)


class CLIPPyramid:
    """The CLIP tile pyramid of a set of equally sized images.

    Args:
        levels: per tile size, float16 embeddings ``[N, rows_l, cols_l, D]`` (unit rows as the encoder gives them).
        fractions: tile sides as fractions of the image height, ascending, one per level.
        grids: tile geometry of each level.
        image_size: (H, W) of the images in pixels.
    """

    def __init__(
        self,
        levels: Sequence[Tensor],
        fractions: Sequence[float],
        grids: Sequence[TileGrid],
        image_size: tuple[int, int],
    ) -> None:
        if not (len(levels) == len(fractions) == len(grids)) or not levels:
            raise ValueError(
                f"a pyramid needs one grid and one fraction per level, got {len(levels)} levels, "
                f"{len(fractions)} fractions and {len(grids)} grids"
            )
        for level, grid in zip(levels, grids, strict=True):
            if level.ndim != 4 or tuple(level.shape[1:3]) != (grid.rows, grid.cols):
                raise ValueError(f"level of shape {tuple(level.shape)} does not fit its {grid.rows}x{grid.cols} grid")
        if len({(level.shape[0], level.shape[3]) for level in levels}) != 1:
            raise ValueError("every pyramid level must hold the same number of images and channels")
        if any(b <= a for a, b in zip(fractions[:-1], fractions[1:], strict=True)):
            raise ValueError(f"tile fractions must be strictly ascending, got {list(fractions)}")
        self.levels = list(levels)
        self.fractions = torch.tensor([float(f) for f in fractions], dtype=torch.float32)
        self.grids = list(grids)
        self.image_size = (int(image_size[0]), int(image_size[1]))

    @property
    def num_images(self) -> int:
        return int(self.levels[0].shape[0])

    @property
    def dim(self) -> int:
        return int(self.levels[0].shape[3])

    @property
    def device(self) -> torch.device:
        return self.levels[0].device

    @property
    def scale_range(self) -> tuple[float, float]:
        """(smallest, largest) tile fraction."""
        return float(self.fractions[0]), float(self.fractions[-1])

    def num_bytes(self) -> int:
        return sum(level.numel() * level.element_size() for level in self.levels)

    def to(self, device: str | torch.device) -> CLIPPyramid:
        self.levels = [level.to(device) for level in self.levels]
        return self

    def _fractions_on(self, device: torch.device) -> Tensor:
        # ``fractions`` stays on the CPU (read as floats); a copy per device spares a host copy per batch.
        cached = getattr(self, "_device_fractions", None)
        if cached is None or cached.device != device:
            cached = self._device_fractions = self.fractions.to(device)
        return cached

    @classmethod
    @torch.no_grad()
    def build(
        cls,
        images: Sequence[np.ndarray | Tensor],
        encoder: FeatureEncoder,
        config: CLIPPyramidConfig,
        device: str | torch.device = "cpu",
        progress: bool = True,
    ) -> CLIPPyramid:
        """Cuts every image into tiles of every size and encodes them in batches of ``config.encode_batch_size``.

        Args:
            images: uint8 [H, W, 3] (or [H, W, 4]: alpha is dropped) or float [H, W, 3] in [0, 1], all of one size.
            encoder: the CLIP image encoder; runs on its own device.
            config: tile sizes and strides.
            device: where the float16 pyramid is stored.
            progress: show a Rich progress bar.
        """
        if not images:
            raise ValueError("cannot build a CLIP pyramid without images")
        sizes = {tuple(np.shape(image)[:2]) for image in images}
        if len(sizes) != 1:
            raise ValueError(
                f"the CLIP pyramid needs images of one size, got sizes {sorted(sizes)[:4]}; resize the images "
                "(or use precomputed features)"
            )
        (height, width) = sizes.pop()
        fractions = config.tile_fractions()
        grids = [TileGrid.for_image(height, width, float(f), config.stride_ratio_for(float(f))) for f in fractions]
        levels = [
            torch.empty(len(images), g.rows, g.cols, encoder.dim, dtype=torch.float16, device=device) for g in grids
        ]
        total = len(images) * len(grids)
        with progress_bar(progress, total, f"CLIP pyramid ({len(images)} images x {len(grids)} tile sizes)") as advance:
            for i, image in enumerate(images):
                x = image_to_tensor(image).to(encoder.device)
                for level, grid in zip(levels, grids, strict=True):
                    tiles = _cut_tiles(x, grid)
                    for start in range(0, len(tiles), config.encode_batch_size):
                        batch = tiles[start : start + config.encode_batch_size]
                        embeddings = encoder.encode_image(batch)
                        level[i].view(-1, encoder.dim)[start : start + len(batch)] = embeddings.to(
                            device=device, dtype=torch.float16
                        )
                    advance()
        return cls(levels, fractions.tolist(), grids, (height, width))

    def sample_level(
        self, level: int, image_idx: Int[Tensor, " R"], pixel_coords: Float[Tensor, "R 2"]
    ) -> Float[Tensor, "R D"]:
        """Bilinear interpolation over the tile centres of one tile size at continuous (row, col) pixel coords."""
        grid = self.grids[level]
        coords = pixel_coords.to(self.device, torch.float32)
        rows = (coords[:, 0] - grid.first_centre) / grid.stride
        cols = (coords[:, 1] - grid.first_centre) / grid.stride
        return sample_grid_bilinear(self.levels[level], image_idx, rows, cols)

    def sample(
        self, image_idx: Int[Tensor, " R"], pixel_coords: Float[Tensor, "R 2"], scales: Float[Tensor, " R"]
    ) -> Float[Tensor, "R D"]:
        """Embeddings at continuous (row, col) pixel coordinates and tile-fraction scales, float32, NOT normalized.

        Interpolates bilinearly over tile positions within each of the two tile sizes around the scale, then
        linearly between them; scales outside the pyramid's range are clamped to it.
        """
        if pixel_coords.ndim != 2 or pixel_coords.shape[1] != 2:
            raise ValueError(f"pixel_coords must be [R, 2] (row, col), got {tuple(pixel_coords.shape)}")
        if image_idx.shape != pixel_coords.shape[:1] or scales.shape != pixel_coords.shape[:1]:
            raise ValueError(
                f"image_idx {tuple(image_idx.shape)} and scales {tuple(scales.shape)} must be [R] with "
                f"R = {pixel_coords.shape[0]}"
            )
        image_idx = image_idx.to(self.device)
        pixel_coords = pixel_coords.to(self.device)
        lower, weight = scale_interpolation(self._fractions_on(self.device), scales.to(self.device))
        out = torch.zeros(len(image_idx), self.dim, device=self.device)
        if len(self.levels) == 1:
            return self.sample_level(0, image_idx, pixel_coords)
        # The rays grouped by their lower level (a stable sort: ascending within a level), with one host sync for
        # the group sizes instead of one per level.
        order = torch.argsort(lower, stable=True)
        counts = torch.bincount(lower, minlength=len(self.levels) - 1).tolist()
        starts = np.cumsum([0, *counts])
        for level in range(len(self.levels) - 1):
            if counts[level] == 0:
                continue
            rays = order[starts[level] : starts[level + 1]]
            below = self.sample_level(level, image_idx[rays], pixel_coords[rays])
            above = self.sample_level(level + 1, image_idx[rays], pixel_coords[rays])
            out[rays] = torch.lerp(below, above, weight[rays, None])
        return out

    def state(self) -> tuple[dict[str, Tensor], dict[str, Any]]:
        """Tensors and JSON metadata that :meth:`from_state` turns back into this pyramid (for the cache)."""
        tensors = {f"level_{i}": level.contiguous().cpu() for i, level in enumerate(self.levels)}
        meta = {
            "fractions": self.fractions.tolist(),
            "grids": [asdict(g) for g in self.grids],
            "image_size": list(self.image_size),
        }
        return tensors, meta

    @classmethod
    def from_state(
        cls, tensors: dict[str, Tensor], meta: dict[str, Any], device: str | torch.device = "cpu"
    ) -> CLIPPyramid:
        grids = [TileGrid(**g) for g in meta["grids"]]
        levels = [tensors[f"level_{i}"].to(device) for i in range(len(grids))]
        return cls(levels, meta["fractions"], grids, tuple(meta["image_size"]))


def image_to_tensor(image: np.ndarray | Tensor) -> Float[Tensor, "1 3 H W"]:
    """An [H, W, 3|4] uint8 (0..255) or float (0..1) image as a float [1, 3, H, W] batch in [0, 1]."""
    x = torch.as_tensor(np.asarray(image) if not isinstance(image, Tensor) else image)
    if x.ndim != 3 or x.shape[-1] not in (3, 4):
        raise ValueError(f"images must be [H, W, 3] (or [H, W, 4]), got shape {tuple(x.shape)}")
    x = x[..., :3]
    x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
    return x.permute(2, 0, 1)[None]


def _cut_tiles(image: Float[Tensor, "1 3 H W"], grid: TileGrid) -> Float[Tensor, "T 3 k k"]:
    """All tiles of one size in row-major order, zero padded at the border as LERF does."""
    k = grid.kernel
    patches = F.unfold(image, kernel_size=k, stride=grid.stride, padding=grid.padding)  # [1, 3 k k, T]
    tiles = patches[0].T.reshape(-1, 3, k, k)
    if len(tiles) != grid.rows * grid.cols:
        raise AssertionError(f"unfold gave {len(tiles)} tiles, expected {grid.rows} x {grid.cols}")
    return tiles


class progress_bar:  # noqa: N801 - used like a function
    """A Rich progress bar (or nothing) as a context that yields an ``advance()`` callable."""

    def __init__(self, enabled: bool, total: int, description: str) -> None:
        self.enabled, self.total, self.description = enabled, total, description
        self._progress = None

    def __enter__(self):
        if not self.enabled:
            return lambda: None
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self._progress = Progress(
            TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), transient=True
        )
        self._progress.__enter__()
        task = self._progress.add_task(self.description, total=self.total)
        return lambda: self._progress.advance(task)

    def __exit__(self, *exc) -> None:
        if self._progress is not None:
            self._progress.__exit__(*exc)
