"""Precomputed per-image feature maps on disk: ``features_dir/<image stem>.npy``.

Each file holds float [M, H, W, D] (M scales) or [H, W, D] (one scale), float16 or float32. Images may be larger
than the maps; they are resized for superpixels. This is the bring-your-own-features path of ``ns-vqff quantize``
and the teacher-feature source that trains fields on given 2D features.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from jaxtyping import Float, UInt8
from numpy import ndarray

from vqff_ns.quantize.quantizer import FrameInput

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def load_image(path: Path) -> UInt8[ndarray, "H W 3"]:
    """Reads an image file as uint8 RGB."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))
    except (UnidentifiedImageError, OSError) as e:
        raise ValueError(f"cannot read image {path}: {e}") from None


def list_images(images_dir: Path) -> list[Path]:
    """Image files of a directory, sorted by name."""
    images_dir = Path(images_dir)
    if not images_dir.is_dir():
        raise FileNotFoundError(f"images directory not found: {images_dir}")
    files = sorted(p for p in images_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise FileNotFoundError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {images_dir}")
    stems = [p.stem for p in files]
    dupes = sorted({s for s in stems if stems.count(s) > 1})
    if dupes:
        raise ValueError(f"{images_dir}: several images share a name stem ({dupes[0]}.*); frames are named by stem")
    return files


@dataclass
class PrecomputedFeatures:
    """Pairs images with their feature files and loads them frame by frame.

    Args:
        images_dir: folder of RGB images.
        features_dir: folder of ``<image stem>.npy`` feature maps.
        set_name: feature-set name the maps are stored under in the VQ-FF.
    """

    images_dir: Path
    features_dir: Path
    set_name: str = "features"
    _ahead: dict[int, ndarray] = field(default_factory=dict, init=False, repr=False, compare=False)
    """Images read by superpixel_input, until their frame is read."""

    def __post_init__(self) -> None:
        self.images = list_images(self.images_dir)
        self.features_dir = Path(self.features_dir)
        if not self.features_dir.is_dir():
            raise FileNotFoundError(f"features directory not found: {self.features_dir}")
        stems = {p.stem for p in self.images}
        feats = {p.stem for p in self.features_dir.glob("*.npy")}
        missing, extra = sorted(stems - feats), sorted(feats - stems)
        if missing or extra:
            parts = []
            if missing:
                parts.append(f"{len(missing)} images have no feature file (e.g. {missing[0]}.npy)")
            if extra:
                parts.append(f"{len(extra)} feature files have no image (e.g. {extra[0]}.npy)")
            raise ValueError(
                f"images in {self.images_dir} and features in {self.features_dir} do not match: "
                + "; ".join(parts)
                + ". Feature files must be named <image stem>.npy"
            )
        first = self._open(0)
        self.num_scales, self.height, self.width, self.dim = first.shape

    def fingerprint(self) -> list[tuple[str, int, int]]:
        """(name, size, mtime_ns) of every feature file: a resumed run with changed files is a different job."""
        out = []
        for p in self.images:
            st = (self.features_dir / f"{p.stem}.npy").stat()
            out.append((p.stem, st.st_size, st.st_mtime_ns))
        return out

    @property
    def frame_names(self) -> list[str]:
        return [p.stem for p in self.images]

    def __len__(self) -> int:
        return len(self.images)

    def _open(self, i: int) -> Float[ndarray, "M H W D"]:
        path = self.features_dir / f"{self.images[i].stem}.npy"
        try:
            arr = np.load(path, mmap_mode="r", allow_pickle=False)
        except ValueError as e:
            raise ValueError(f"{path}: not a plain numpy array file ({e})") from None
        if arr.ndim == 3:
            arr = arr[None]
        if arr.ndim != 4:
            raise ValueError(f"{path}: features must be [M, H, W, D] or [H, W, D], got shape {arr.shape}")
        if not np.issubdtype(arr.dtype, np.floating):
            raise ValueError(f"{path}: features must be float16/float32, got {arr.dtype}")
        if hasattr(self, "dim") and arr.shape != (self.num_scales, self.height, self.width, self.dim):
            raise ValueError(
                f"{path}: shape {arr.shape} differs from the first file's "
                f"{(self.num_scales, self.height, self.width, self.dim)}; every frame needs the same [M, H, W, D]"
            )
        return arr

    def features(self, i: int) -> Float[ndarray, "M H W D"]:
        return np.asarray(self._open(i), dtype=np.float32)

    def __call__(self, i: int) -> FrameInput:
        """Frame i (the quantizer's ``FrameSource``)."""
        return self.frame(i)

    def superpixel_input(self, i: int) -> tuple[UInt8[ndarray, "H0 W0 3"], tuple[int, int]]:
        """Frame i's image and feature-map size, so the quantizer computes superpixels ahead of its features."""
        self._ahead[i] = load_image(self.images[i])
        return self._ahead[i], (self.height, self.width)

    def drop_superpixel_inputs(self) -> None:
        """Forgets the images read ahead (the quantizer calls it after each batch)."""
        self._ahead.clear()

    def frame(self, i: int) -> FrameInput:
        image = self._ahead.pop(i, None)
        return FrameInput(
            name=self.images[i].stem,
            image=load_image(self.images[i]) if image is None else image,
            features={self.set_name: torch.from_numpy(self.features(i))},
        )
