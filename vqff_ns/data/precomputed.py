"""Precomputed per-image feature maps on disk: ``features_dir/<image stem>.npy``.

Each file holds float [M, H, W, D] (M scales) or [H, W, D] (one scale), float16 or float32, channels last. Images
may be larger than the maps; they are resized for superpixels, so the maps must have the images' aspect ratio (a
channels-first [M, D, H, W] array is refused by that check, with the fix). This is the bring-your-own-features
path of ``ns-vqff quantize`` and the teacher-feature source that trains fields on given 2D features.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from jaxtyping import Float, UInt8
from numpy import ndarray

from vqff_ns.errors import FormatError, InputError
from vqff_ns.io import IMAGE_SUFFIXES, image_size, load_image, open_feature_map
from vqff_ns.quantize.quantizer import FrameInput
from vqff_ns.quantize.source import FrameSource

ASPECT_TOLERANCE = 0.05
"""Relative difference of aspect ratios (H/W) tolerated between feature maps and images, on top of the rounding of
one map pixel per side (e.g. 480x640 images with 34x45 maps of a ViT of patch 14)."""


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
        raise InputError(f"{images_dir}: several images share a name stem ({dupes[0]}.*); frames are named by stem")
    return files


@dataclass
class PrecomputedFeatures(FrameSource):
    """Pairs images with their feature files and loads them frame by frame (a :class:`FrameSource` that gives each
    image ahead of its maps).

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
            raise InputError(
                f"images in {self.images_dir} and features in {self.features_dir} do not match: "
                + "; ".join(parts)
                + ". Feature files must be named <image stem>.npy"
            )
        first = self._open(0)
        self.num_scales, self.height, self.width, self.dim = first.shape
        self.image_size = image_size(self.images[0])
        self._check_aspect(self.features_dir / f"{self.images[0].stem}.npy", first.shape)

    def _check_aspect(self, path: Path, shape: tuple[int, ...]) -> None:
        """Maps whose aspect ratio is not the images' are refused: superpixels would be stretched onto them, and the
        usual cause is a channels-first array read as [M, H, W, D]."""
        _, h, w, d = shape
        ih, iw = self.image_size
        ratio = (h / w) / (ih / iw)
        if abs(ratio - 1.0) <= ASPECT_TOLERANCE + 1.0 / h + 1.0 / w:
            return
        hint = ""
        if abs((w / d) / (ih / iw) - 1.0) <= ASPECT_TOLERANCE + 1.0 / w + 1.0 / d:
            hint = (
                f"; it looks channels-first ([M, D, H, W] = {list(shape)}, {h}-d maps of {w}x{d}): save "
                "np.moveaxis(features, -3, -1) instead"
            )
        raise InputError(
            f"{path}: feature maps of {h}x{w} (H x W, from shape {list(shape)}) do not have the aspect ratio of the "
            f"{ih}x{iw} image {self.images[0].name}; features must be channels-last [M, H, W, D] or [H, W, D] "
            f"at the image's aspect ratio{hint}"
        )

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
        arr = open_feature_map(path)
        if hasattr(self, "dim") and arr.shape != (self.num_scales, self.height, self.width, self.dim):
            raise InputError(
                f"{path}: shape {arr.shape} differs from the first file's "
                f"{(self.num_scales, self.height, self.width, self.dim)}; every frame needs the same [M, H, W, D]"
            )
        return arr

    def features(self, i: int) -> Float[ndarray, "M H W D"]:
        return np.array(self._open(i), dtype=np.float32)  # a writable copy (torch.from_numpy warns on a memmap)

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
            origin=str(self.features_dir / f"{self.images[i].stem}.npy"),
        )


FEATURES_ENCODER_SPEC = "encoder_spec.json"
"""The file beside the feature maps (``features_dir/encoder_spec.json``) that says which encoder made them: an encoder
spec (``FeatureEncoder.spec()``), or JSON ``null`` for features of no encoder. ``ns-vqff synth`` writes it."""

_SPEC_IDENTITY = ("type", "model_name", "pretrained", "model_config", "init_seed", "dim")
"""Spec keys that say which weights embed text (precision and device do not change the embedding space)."""


def recorded_encoder_spec(features_dir: Path) -> tuple[bool, dict | None]:
    """``(found, spec)`` from ``features_dir/encoder_spec.json``: ``(False, None)`` without that file, ``(True, None)``
    when it records that the features come from no encoder."""
    path = Path(features_dir) / FEATURES_ENCODER_SPEC
    if not path.is_file():
        return False, None
    try:
        spec = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise FormatError(f"{path} is not JSON ({e}); it must hold the features' encoder spec or null") from None
    if spec is not None and not (isinstance(spec, dict) and "type" in spec):
        raise FormatError(f"{path} must hold an encoder spec (a JSON object with a 'type') or null, got {spec!r}")
    return True, spec


def features_encoder_spec(features_dir: Path, given: dict | None) -> dict | None:
    """The encoder spec to record for the features in ``features_dir``: the one recorded beside them (see
    :data:`FEATURES_ENCODER_SPEC`), else ``given`` (``--clip-model``).

    Raises:
        InputError: ``given`` contradicts the recorded spec (other weights, or features of no encoder): a file made
            that way would embed prompts with an encoder the features do not come from.
    """
    found, recorded = recorded_encoder_spec(features_dir)
    if not found or given is None:
        return recorded if found else given
    path = Path(features_dir) / FEATURES_ENCODER_SPEC
    if recorded is None:
        raise InputError(
            f"{path} records that these features come from no encoder (random embeddings), so prompts embedded by "
            f"--clip-model {given.get('model_name')} would not match them: drop --clip-model and query with "
            "--embedding/--negatives, or write text-encoder features (ns-vqff synth --embeddings text)"
        )
    differ = [k for k in _SPEC_IDENTITY if recorded.get(k) != given.get(k)]
    if differ:
        shown = ", ".join(f"{k} {given.get(k)!r} vs {recorded.get(k)!r}" for k in differ)
        raise InputError(
            f"--clip-model/--clip-pretrained describe another encoder than the one that made the features, recorded in "
            f"{path} ({shown}): drop those flags (the recorded encoder is used)"
        )
    return recorded
