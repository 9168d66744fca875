"""The vqff-lerf datamanager: nerfstudio's ray sampling plus a 2D teacher target and a scale for every ray.

Each training batch gets, on top of nerfstudio's ``image`` and ``indices``:

- ``batch["clip"]`` [R, D]: the CLIP teacher at the ray's pixel and scale (unit norm);
- ``batch["clip_scale"]`` [R, 1]: that scale, in the teacher's units (see :data:`~vqff_ns.data.teachers.ScaleSpace`);
- ``batch["dino"]`` [R, Ddino]: the DINO teacher at the ray's pixel (when DINO is on).

Scales are drawn uniformly over the teacher's scale range, independently per ray (LERF draws a random tile-size
bin and a uniform weight inside it, which is the same distribution for evenly spaced tile sizes). The ray bundle
carries the scale to the model as ``metadata["clip_scale"]`` and ``metadata["clip_scale_per_distance"]`` [R, 1]:
a sample at distance t along the ray is conditioned on ``clip_scale + clip_scale_per_distance * t`` (world units).
For the CLIP pyramid (tile fractions) the first is 0 and the second ``fraction * H / f_y``, the tile's extent at unit
depth (LERF); for precomputed maps the first is the stored scale value and the second 0.

Teachers (choose with ``--pipeline.datamanager.teacher``):

- ``clip-pyramid`` (default): LERF's CLIP tile pyramid of the training images, encoded with ``--pipeline.
  datamanager.clip.*`` (open_clip) and cached on disk (``--pipeline.datamanager.cache-dir``).
- ``precomputed``: ``<features-dir>/<image stem>.npy`` maps, default ``features-dir``: ``DATA/features``; their scale
  values come from ``--pipeline.datamanager.feature-scales`` or else from the ``scales`` list of ``DATA/scene.json``
  (the synthetic scene's layout), or 0 for single-scale maps. ``--pipeline.datamanager.features-encoder-spec`` names
  a JSON file with the spec of the encoder that made them, which enables text prompts.

What the model needs before it is built (feature dimensions, the encoder spec, the scale range) goes into the
training dataset's metadata under :data:`TEACHER_METADATA_KEY`, which nerfstudio's pipeline hands to the model.
Targets are built only for training (``test_mode == "val"``); evaluation and export (``eval_setup``) only describe
them, which builds the encoders but encodes nothing.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
from nerfstudio.cameras.rays import RayBundle
from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManager, VanillaDataManagerConfig
from nerfstudio.utils.rich_utils import CONSOLE

from vqff_ns.data.cache import FeatureCache
from vqff_ns.data.pyramid import CLIPPyramidConfig
from vqff_ns.data.teachers import (
    CLIPPyramidSource,
    DINOSource,
    PrecomputedFeatureSource,
    TeacherInfo,
    TeacherSource,
)
from vqff_ns.encoders.dino import DINOEncoderConfig
from vqff_ns.encoders.openclip import OpenCLIPEncoderConfig

TEACHER_METADATA_KEY = "vqff_teachers"
"""Key of the dataset metadata entry ``{"clip": TeacherInfo dict, "dino": TeacherInfo dict | None}``."""


@dataclass
class VQFFLerfDataManagerConfig(VanillaDataManagerConfig):
    """Ray sampling with CLIP (and DINO) teacher targets and a random scale per ray."""

    _target: type = field(default_factory=lambda: VQFFLerfDataManager)
    """Datamanager class to instantiate."""
    teacher: Literal["clip-pyramid", "precomputed"] = "clip-pyramid"
    """Source of the CLIP targets: LERF's tile pyramid of the images, or feature maps read from features_dir."""
    clip: OpenCLIPEncoderConfig = field(default_factory=OpenCLIPEncoderConfig)
    """CLIP encoder of the tile pyramid (teacher clip-pyramid)."""
    pyramid: CLIPPyramidConfig = field(default_factory=CLIPPyramidConfig)
    """Tile sizes and strides of the pyramid (teacher clip-pyramid)."""
    features_dir: Path | None = None
    """Folder of <image stem>.npy feature maps [M, h, w, D] or [h, w, D] (teacher precomputed); None: DATA/features."""
    feature_scales: tuple[float, ...] | None = None
    """Scale value of each of the M stored maps, ascending (teacher precomputed); None: the "scales" list of
    DATA/scene.json, or 0 for single-scale maps."""
    features_encoder_spec: Path | None = None
    """JSON file with the spec (FeatureEncoder.spec()) of the encoder that made the precomputed features; enables
    text prompts in the viewer and export. None: unknown encoder."""
    use_dino: bool = True
    """Distill DINO features into the DINO head (LERF's regularizer)."""
    dino: DINOEncoderConfig = field(default_factory=DINOEncoderConfig)
    """DINO encoder (use_dino)."""
    cache_dir: Path | None = None
    """Teacher feature cache; None: $VQFF_NS_CACHE_DIR, else $XDG_CACHE_HOME/vqff_ns, else ~/.cache/vqff_ns."""
    use_cache: bool = True
    """Reuse (and write) cached teacher features; False always encodes."""
    teacher_max_gb: float = 16.0
    """Largest size in GB of precomputed features held in memory (float16)."""
    teacher_progress: bool = True
    """Show progress bars while encoding teacher features."""


class VQFFLerfDataManager(VanillaDataManager):
    """:class:`VanillaDataManager` whose training batches carry teacher targets; see the module docstring.

    Attributes:
        clip_source: the CLIP teacher (built in training mode only, else None).
        dino_source: the DINO teacher (None when off or not training).
        teacher_info: ``{"clip": TeacherInfo, "dino": TeacherInfo | None}``.
    """

    config: VQFFLerfDataManagerConfig

    def __init__(
        self,
        config: VQFFLerfDataManagerConfig,
        device: torch.device | str = "cpu",
        test_mode: Literal["test", "val", "inference"] = "val",
        world_size: int = 1,
        local_rank: int = 0,
        **kwargs,
    ) -> None:
        super().__init__(
            config, device=device, test_mode=test_mode, world_size=world_size, local_rank=local_rank, **kwargs
        )
        self.clip_source: TeacherSource | None = None
        self.dino_source: TeacherSource | None = None
        self.teacher_info: dict[str, TeacherInfo | None] = {}
        self._setup_teachers(build=test_mode == "val")
        self.train_dataset.metadata[TEACHER_METADATA_KEY] = {
            name: None if info is None else info.to_dict() for name, info in self.teacher_info.items()
        }

    # -- teachers ---------------------------------------------------------------------------------------------------

    def _data_dir(self) -> Path:
        data = self.config.data if self.config.data is not None else self.config.dataparser.data
        return Path(data)

    def _cache(self) -> FeatureCache | None:
        return FeatureCache(self.config.cache_dir) if self.config.use_cache else None

    def _train_images(self) -> list:
        return [self.train_dataset.get_numpy_image(i) for i in range(len(self.train_dataset))]

    def _image_sizes(self) -> torch.Tensor:
        cameras = self.train_dataset.cameras
        return torch.cat([cameras.height, cameras.width], dim=-1).long().cpu()

    def _setup_teachers(self, build: bool) -> None:
        cfg = self.config
        images = self._train_images() if build else None
        if cfg.teacher == "clip-pyramid":
            encoder = cfg.clip.setup(device=self.device)
            if build:
                self.clip_source = CLIPPyramidSource.build(
                    images, encoder, cfg.pyramid, self._cache(), device=self.device, progress=cfg.teacher_progress
                )
                self.teacher_info["clip"] = self.clip_source.info
            else:
                self.teacher_info["clip"] = CLIPPyramidSource.describe(encoder, cfg.pyramid)
            del encoder
        elif cfg.teacher == "precomputed":
            features_dir = Path(cfg.features_dir) if cfg.features_dir is not None else self._data_dir() / "features"
            spec = _read_spec(cfg.features_encoder_spec)
            kwargs: dict[str, Any] = dict(
                features_dir=features_dir,
                image_filenames=self.train_dataset.image_filenames,
                scales=cfg.feature_scales,
                scales_file=self._data_dir() / "scene.json",
                encoder_spec=spec,
            )
            if build:
                self.clip_source = PrecomputedFeatureSource.from_directory(
                    **kwargs, image_sizes=self._image_sizes(), device=self.device, max_gb=cfg.teacher_max_gb
                )
                self.teacher_info["clip"] = self.clip_source.info
            else:
                self.teacher_info["clip"] = PrecomputedFeatureSource.describe(**kwargs)
        else:
            raise ValueError(f"unknown teacher {cfg.teacher!r}; choose clip-pyramid or precomputed")

        self.teacher_info["dino"] = None
        if cfg.use_dino:
            dino = cfg.dino.setup(device=self.device)
            if build:
                self.dino_source = DINOSource.build(
                    images, dino, self._cache(), device=self.device, progress=cfg.teacher_progress
                )
                self.teacher_info["dino"] = self.dino_source.info
            else:
                self.teacher_info["dino"] = DINOSource.describe(dino)
            del dino
        if build:
            CONSOLE.print(
                f"Teacher features: clip ({cfg.teacher}, D={self.teacher_info['clip'].dim})"
                + (f", dino (D={self.teacher_info['dino'].dim})" if self.teacher_info["dino"] else ", no dino")
            )

    # -- batches ----------------------------------------------------------------------------------------------------

    def next_train(self, step: int) -> tuple[RayBundle, dict]:
        """nerfstudio's ray batch plus ``clip``, ``clip_scale`` (and ``dino``) targets; see the module docstring."""
        ray_bundle, batch = super().next_train(step)
        if self.clip_source is None:
            raise RuntimeError(
                f"this datamanager was built with test_mode={self.test_mode!r}, which builds no teacher targets; "
                "training needs test_mode='val'"
            )
        self.add_targets(ray_bundle, batch)
        return ray_bundle, batch

    def add_targets(self, ray_bundle: RayBundle, batch: dict) -> None:
        """Adds teacher targets and scales for the rays of ``batch["indices"]`` ([R, 3]: image, row, col)."""
        assert self.clip_source is not None
        indices = batch["indices"]
        device = self.clip_source.device
        image_idx = indices[:, 0].to(device).long()
        pixel_coords = indices[:, 1:].to(device).float() + 0.5
        scales = self.clip_source.random_scales(len(indices), device=device)
        batch["clip"] = self.clip_source.sample(image_idx, pixel_coords, scales)
        batch["clip_scale"] = scales[:, None]
        if self.clip_source.info.scale_space == "image":
            cameras = self.train_dataset.cameras
            height = cameras.height[image_idx.cpu(), 0].to(device).float()
            fy = cameras.fy[image_idx.cpu(), 0].to(device).float()
            offset, per_distance = torch.zeros_like(scales), scales * height / fy
        else:
            offset, per_distance = scales, torch.zeros_like(scales)
        ray_device = ray_bundle.origins.device
        ray_bundle.metadata["clip_scale"] = offset[:, None].to(ray_device)
        ray_bundle.metadata["clip_scale_per_distance"] = per_distance[:, None].to(ray_device)
        if self.dino_source is not None:
            batch["dino"] = self.dino_source.sample(image_idx, pixel_coords)


def _read_spec(path: Path | None) -> dict[str, Any] | None:
    if path is None:
        return None
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"features encoder spec {path} not found; write the encoder's spec() there as JSON, or leave "
            "--pipeline.datamanager.features-encoder-spec unset"
        )
    try:
        spec = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"features encoder spec {path} is not valid JSON: {err}") from err
    if not isinstance(spec, dict) or "type" not in spec:
        raise ValueError(f"features encoder spec {path} must be a JSON object with a 'type' key (an encoder spec)")
    return spec
