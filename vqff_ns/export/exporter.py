"""Export a trained nerfstudio feature field into a VQ-FF, batch by batch (``ns-vqff export``).

The run is loaded with :func:`vqff_ns.runs.load_run` (nerfstudio's ``eval_setup`` steps, paths resolved against the
run, clear errors); every view of the chosen split is rendered at a downscale,
quantized as its batch fills (``quantize.quantizer.quantize_frames``: superpixels, local, global, shard), so only
one batch of feature maps exists at a time and an interrupted export resumes from the last finished batch.

The exporter talks to the model only through :class:`vqff_ns.models.protocol.FeatureFieldModel`
(:func:`~vqff_ns.models.protocol.as_feature_field`):

* feature-field models (``vqff-lerf``, ``vqff-langsplat``) implement it: their ``export_feature_sets()`` are
  rendered at their scales; a model whose ``render_feature_sets`` renders every set and the image in one pass
  (``one_pass_feature_sets``: vqff-lerf; vqff-langsplat on the CPU) is rendered with that one call per view (its
  superpixels computed on the superpixel threads while the next view renders, ``overlap_superpixels``), the others
  set by set with ``render_feature_scales`` and the RGB image ahead, on the superpixel threads;
* any other nerfstudio model is read through :class:`~vqff_ns.models.protocol.OutputFeatureField`, by naming the
  output of ``get_outputs_for_camera`` that holds a feature map (``--output-name``), as a single-scale feature set.

Unless ``depth=False`` (``--no-depth``), each view's expected depth comes out of the same render as its features
(``render_feature_sets(..., depth=True)``) and is stored with the view's intrinsics as the file's depth set.

Under torchrun (``vqff_ns.distributed``) every rank loads the run with ``load_run`` on its own device and renders
only the frames of its batches; rank 0 assembles the file, identical to a single process's.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from jaxtyping import Float, UInt8
from numpy import ndarray
from torch import Tensor

from vqff_ns.distributed import DistributedContext, current
from vqff_ns.errors import InputError
from vqff_ns.identity import SCENE_KEY, scene_record
from vqff_ns.io import image_size, load_image
from vqff_ns.models.protocol import FeatureFieldModel, as_feature_field
from vqff_ns.quantize.quantizer import FeatureSetInfo, FrameInput, FrameSource, QuantizerConfig, quantize_frames
from vqff_ns.runs import load_run
from vqff_ns.vqff import VQFeatureField


@dataclass
class ExportConfig:
    """What to render and how to quantize it."""

    load_config: Path
    """config.yml of the trained run (outputs/<scene>/<method>/<timestamp>/config.yml)."""
    output: Path
    """Output .vqff file."""
    split: Literal["train", "eval", "all"] = "all"
    """Cameras to export: every view of the dataset once, in image-file order (default: lifting and frame
    selection need every frame, and a method's held-out views are frames of the scene too), the training views, or
    the eval views."""
    downscale: float = 4.0
    """Render at 1/downscale of the dataset resolution (the paper's code renders at 1/4)."""
    scales: list[float] | None = None
    """CLIP scales to render (default: the model's, e.g. 30 from 0 to 1.5 for vqff-lerf)."""
    feature_sets: list[str] | None = None
    """Feature sets to export (default: all the model offers, e.g. clip and dino)."""
    output_name: str | None = None
    """For models without render_feature_scales: the output holding the feature map, e.g. 'clip'."""
    superpixel_image: Literal["rendered", "dataset"] | None = None
    """Superpixels on the rendered RGB (consistent with the field, at the render's resolution) or on the dataset
    image (at its full resolution). None: the dataset image when the quantizer's labels live at the image's
    resolution (``label_resolution='image'``: the default, lossless preset; a rendered RGB would be at the
    features'), else the rendered RGB (``--preset paper``)."""
    superpixel_workers: int | None = None
    """Threads computing a batch's superpixels while its feature maps render (None: one per CPU core, up to 16;
    1: one frame at a time, inline). Does not change the file."""
    overlap_superpixels: bool = True
    """Where the superpixel image comes out of the same render as the feature maps (the rendered RGB of a one-pass
    model: vqff-lerf, vqff-langsplat on the CPU, ``--output-name``), compute a frame's superpixels on those threads
    while the next frame renders: two frames' maps are held at a time instead of one (turn it off when one frame's
    maps barely fit in memory). Superpixels offered ahead (a dataset image, a separate RGB render) are not affected,
    and nothing overlaps with ``superpixel_workers=1``. Does not change the file."""
    quantizer: QuantizerConfig = field(default_factory=QuantizerConfig)
    """Local and global quantization (default: the lossless preset; ``QUANTIZER_PRESETS['paper']``: the paper's)."""
    depth: bool = True
    """Store each view's expected depth and intrinsics (the file's depth set, for ``ns-vqff points``) from the same
    render as its features. False: the file is version 2, as before the depth set."""
    resume: bool = False
    """Continue an interrupted export from its last finished batch."""
    eval_num_rays_per_chunk: int | None = None
    """Rays per forward pass while rendering (default: the model's)."""

    def __post_init__(self) -> None:
        """Refuses settings that cannot work (before the run loads: minutes on a big scene)."""
        if self.split not in ("train", "eval", "all"):
            raise InputError(f"--split must be 'all', 'train' or 'eval', got {self.split!r}")
        if self.superpixel_image not in (None, "rendered", "dataset"):
            raise InputError(f"--superpixel-image must be 'rendered' or 'dataset', got {self.superpixel_image!r}")
        if self.superpixel_workers is not None and self.superpixel_workers < 1:
            raise InputError(f"--superpixel-workers must be >= 1 (1: inline), got {self.superpixel_workers}")
        if not math.isfinite(self.downscale) or self.downscale <= 0:
            raise InputError(f"--downscale must be a number > 0 (4: a quarter of the resolution), got {self.downscale}")
        if self.superpixel_image is None:
            self.superpixel_image = "dataset" if self.quantizer.label_resolution == "image" else "rendered"


@dataclass
class ExportStats:
    """Seconds per stage, summed over the export (and over ranks in a distributed one)."""

    stages: dict[str, float] = field(default_factory=dict)
    frames: int = 0
    total_s: float = 0.0
    """Wall-clock seconds of the export (the slowest rank's), model loading excluded."""
    peak_gpu_bytes: int | None = None
    """Peak GPU memory of one rank (the largest)."""
    ranks: int = 1
    """Processes the export ran on."""

    def add(self, key: str, seconds: float) -> None:
        self.stages[key] = self.stages.get(key, 0.0) + seconds

    @classmethod
    def merge(cls, per_rank: list[ExportStats]) -> ExportStats:
        """One report for a distributed export: stage seconds summed over ranks, wall and memory of the largest."""
        merged = cls(frames=max(s.frames for s in per_rank), ranks=len(per_rank))
        for stats in per_rank:
            for key, seconds in stats.stages.items():
                merged.add(key, seconds)
        merged.total_s = max(s.total_s for s in per_rank)
        peaks = [s.peak_gpu_bytes for s in per_rank if s.peak_gpu_bytes is not None]
        merged.peak_gpu_bytes = max(peaks) if peaks else None
        return merged


def _natural_key(text: str) -> list:
    """Sort key that orders frame_2 before frame_10."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", text)]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _to_uint8(rgb: Float[Tensor, "H W 3"]) -> UInt8[ndarray, "H W 3"]:
    return (rgb.detach().clamp(0, 1).cpu().numpy() * 255 + 0.5).astype(np.uint8)


class FieldFrameSource(FrameSource):
    """Renders frame i of a loaded pipeline: RGB for superpixels and the feature maps of every set.

    Args:
        pipeline: a loaded nerfstudio pipeline (``eval_setup``).
        config: export settings.

    Attributes:
        model: the pipeline's model as a :class:`FeatureFieldModel` (the model itself, or its ``--output-name``
            adapter): the only object the source renders with.

    Raises:
        InputError: a model without the protocol and no ``output_name``; feature sets or scales it does not offer.
    """

    def __init__(self, pipeline, config: ExportConfig) -> None:
        self.pipeline = pipeline
        self.model: FeatureFieldModel = as_feature_field(pipeline.model, config.output_name)
        self.config = config
        self.device = torch.device(self.model.device)
        self.cameras, self.image_paths = self._cameras()
        self.cameras.rescale_output_resolution(1.0 / config.downscale)
        self.stats = ExportStats()
        self.sets = self._feature_sets()
        self._images: dict[int, UInt8[ndarray, "H W 3"]] = {}  # superpixel images given ahead, until rendered
        # One render_feature_sets call per view renders every set (and the RGB): vqff-lerf, vqff-langsplat on the
        # CPU, --output-name.
        self._fused = bool(self.model.one_pass_feature_sets)

    # ------------------------------------------------------------------ views
    def _cameras(self):
        dm = self.pipeline.datamanager
        splits = {"train": ["train"], "eval": ["eval"], "all": ["train", "eval"]}[self.config.split]
        cameras, paths = [], []
        for split in splits:
            if split == "train":
                outputs = dm.train_dataparser_outputs
            else:
                outputs = dm.dataparser.get_dataparser_outputs(split=getattr(dm, "test_split", "test"))
            cameras.append(outputs.cameras)
            paths.extend(Path(p) for p in outputs.image_filenames)
        if len(cameras) == 1:
            merged = cameras[0]
        else:
            from nerfstudio.cameras.cameras import Cameras

            merged = Cameras(
                camera_to_worlds=torch.cat([c.camera_to_worlds for c in cameras]),
                fx=torch.cat([c.fx for c in cameras]),
                fy=torch.cat([c.fy for c in cameras]),
                cx=torch.cat([c.cx for c in cameras]),
                cy=torch.cat([c.cy for c in cameras]),
                width=torch.cat([c.width for c in cameras]),
                height=torch.cat([c.height for c in cameras]),
                distortion_params=None
                if cameras[0].distortion_params is None
                else torch.cat([c.distortion_params for c in cameras]),
                camera_type=torch.cat([c.camera_type for c in cameras]),
            )
        order = torch.arange(len(merged))
        if self.config.split == "all":
            # Every view once (an eval split may repeat training views, e.g. eval_mode 'all'), in image-file order:
            # a stable order in which consecutive views share a batch, as global quantization assumes.
            first: dict[str, int] = {}
            for i, p in enumerate(paths):
                first.setdefault(str(p.resolve()), i)
            keep = sorted(first.values(), key=lambda i: _natural_key(str(paths[i])))
            order = torch.tensor(keep, dtype=torch.long)
            paths = [paths[i] for i in keep]
        # A copy: rescaling must not touch the datamanager's cameras.
        merged = merged[order]
        names = [p.stem for p in paths]
        if len(set(names)) != len(names):
            # Splits can share stems in odd datasets; keep names unique and stable.
            names = [f"{i:05d}_{n}" for i, n in enumerate(names)]
        self.frame_names = names
        return merged, paths

    @property
    def num_frames(self) -> int:
        return len(self.frame_names)

    def dataset_metadata(self) -> dict[str, Any]:
        """What lifting needs to map frames back to the dataset: folder, source size, nerfstudio's pose transform."""
        outputs = self.pipeline.datamanager.train_dataparser_outputs
        parents = {p.parent for p in self.image_paths}
        meta: dict[str, Any] = {
            "source_image_size": [
                int(round(float(self.cameras.height[0]) * self.config.downscale)),
                int(round(float(self.cameras.width[0]) * self.config.downscale)),
            ],
            # Poses in the file are in nerfstudio's normalized frame; these map them back to the dataset's.
            "dataparser_transform": outputs.dataparser_transform.cpu().numpy().tolist(),
            "dataparser_scale": float(outputs.dataparser_scale),
        }
        if len(parents) == 1 and self.frame_names == [p.stem for p in self.image_paths]:
            meta["images_dir"] = str(next(iter(parents)).resolve())
        return meta

    # ------------------------------------------------------------------ feature sets
    def _feature_sets(self) -> dict[str, FeatureSetInfo]:
        """The sets to export (``feature_sets``, default all the model offers) with their scales (``scales`` for the
        first set, else the model's) and encoder specs."""
        model, cfg = self.model, self.config
        offered: dict[str, Sequence[float] | None] = dict(model.export_feature_sets())
        wanted = cfg.feature_sets or list(offered)
        unknown = [s for s in wanted if s not in offered]
        if unknown:
            raise InputError(f"the model offers feature sets {list(offered)}, not {unknown}")
        sets = {}
        for name in wanted:
            scales = offered[name]
            if name == wanted[0] and cfg.scales is not None:
                if scales is not None and not set(cfg.scales) <= set(scales):
                    raise InputError(
                        f"the model renders feature set {name!r} at the scales {list(scales)} only, not "
                        f"{[s for s in cfg.scales if s not in scales]}; pass --scales among them, or none"
                    )
                scales = cfg.scales
            if scales is None:
                scales = model.default_feature_scales()
            sets[name] = FeatureSetInfo(scales=[float(s) for s in scales], encoder=model.feature_encoder_spec(name))
        return sets

    # ------------------------------------------------------------------ rendering
    @torch.no_grad()
    def superpixel_input(self, i: int) -> tuple[UInt8[ndarray, "H W 3"], tuple[int, int]] | None:
        """Frame i's superpixel image (rendered RGB or the dataset image) and its feature-map size, ahead of its
        feature maps, so the quantizer computes superpixels while they render (``quantize_frames``). None on the
        rendered RGB of a model that renders it with its features (``one_pass_feature_sets``: vqff-lerf,
        vqff-langsplat on the CPU, ``--output-name``): there the RGB comes with the features' render."""
        if self._fused and self.config.superpixel_image == "rendered":
            return None
        self._images[i] = self._superpixel_image(i)
        return self._images[i], (int(self.cameras.height[i]), int(self.cameras.width[i]))

    def drop_superpixel_inputs(self) -> None:
        """Forgets the images given ahead (``quantize_frames`` calls it after each batch)."""
        self._images.clear()

    def _superpixel_image(self, i: int) -> UInt8[ndarray, "H W 3"]:
        if self.config.superpixel_image == "rendered":
            t = time.perf_counter()
            image = _to_uint8(self.model.get_outputs_for_camera(self.cameras[i : i + 1].to(self.device))["rgb"])
            _sync(self.device)
            self.stats.add("render_rgb", time.perf_counter() - t)
            return image
        return load_image(self.image_paths[i])

    @torch.no_grad()
    def __call__(self, i: int) -> FrameInput:
        camera = self.cameras[i : i + 1].to(self.device)
        features: dict[str, Tensor] = {}
        image = self._images.pop(i, None)
        if self._fused:
            # One pass of the field for every set (and the RGB): the stage is "render" as a whole.
            t = time.perf_counter()
            want_rgb = image is None and self.config.superpixel_image == "rendered"
            maps, rgb, depth = self.model.render_feature_sets(
                camera, {n: info.scales for n, info in self.sets.items()}, rgb=want_rgb, depth=self.config.depth
            )
            features = {name: feat.float() for name, feat in maps.items()}
            if rgb is not None:
                image = _to_uint8(rgb)
            _sync(self.device)
            self.stats.add("render", time.perf_counter() - t)
        else:
            depth = None
            for name, info in self.sets.items():
                t = time.perf_counter()
                if self.config.depth and depth is None:  # the depth comes with the first set's render
                    maps, _, depth = self.model.render_feature_sets(camera, {name: info.scales}, depth=True)
                    features[name] = maps[name].float()
                else:
                    features[name] = self.model.render_feature_scales(camera, info.scales, feature=name).float()
                _sync(self.device)
                self.stats.add(f"render_{name}", time.perf_counter() - t)
        if image is None:
            image = self._superpixel_image(i)
        c2w = np.eye(4, dtype=np.float32)
        c2w[:3] = self.cameras.camera_to_worlds[i].cpu().numpy()
        origin = f"the run {self.config.load_config}, whose field rendered them (did its training diverge?)"
        frame = FrameInput(self.frame_names[i], image, features, camera_to_world=c2w, origin=origin)
        if depth is not None:
            frame.depth = depth.float().cpu().numpy()
            frame.depth_intrinsics = tuple(
                float(getattr(self.cameras, k)[i].reshape(-1)[0]) for k in ("fx", "fy", "cx", "cy")
            )
        return frame

    def frame_size(self) -> tuple[int, int]:
        """The smallest rendered (H, W) of the exported views (settings are checked against it up front)."""
        return int(self.cameras.height.min()), int(self.cameras.width.min())

    def scene_record(self) -> dict[str, Any] | None:
        """``metadata["scene"]`` of the exported views: their dataset image files (None if some are missing)."""
        if not self.image_paths or not all(p.is_file() for p in self.image_paths):
            return None
        return scene_record(self.image_paths, image_size(self.image_paths[0]), self.frame_names)


def _head_precision(model: FeatureFieldModel) -> dict[str, str]:
    """``{"feature_heads_precision": ...}`` for models with a reduced-precision feature path (vqff-lerf), else
    ``{}``."""
    precision = model.feature_heads_precision()
    return {} if precision is None else {"feature_heads_precision": precision}


def export_pipeline(
    pipeline,
    config: ExportConfig,
    progress: bool = True,
    job: dict[str, Any] | None = None,
    distributed: DistributedContext | None = None,
):
    """Exports a loaded pipeline; returns (VQFeatureField, ExportStats).

    Distributed (default: the current torchrun job, if any): call it on every rank with the pipeline that rank
    loaded; each renders its batches' frames. Rank 0 gets the field, the others None; every rank gets the stats of
    the whole export (:meth:`ExportStats.merge`).
    """
    ctx = distributed or current()
    source = FieldFrameSource(pipeline, config)
    device = source.device
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)

    def on_batch(_: int, batch) -> None:
        for key in ("superpixels", "split", "local", "global", "write"):
            source.stats.add(key, batch.timings.get(key, 0.0))

    t = time.perf_counter()
    vqff = quantize_frames(
        source,
        source.num_frames,
        source.sets,
        config.quantizer,
        config.output,
        metadata={
            **source.dataset_metadata(),
            "source": "ns-vqff export",
            "load_config": str(Path(config.load_config).resolve()),
            "method": type(pipeline.model).__name__,
            **_head_precision(source.model),
            "split": config.split,
            "downscale": config.downscale,
            "image_files": [str(p) for p in source.image_paths],
            # Scene identity (count, size, content hashes of the dataset images): query/composite check it.
            **({SCENE_KEY: record} if ctx.is_main and (record := source.scene_record()) is not None else {}),
        },
        job={
            **(job or {}),
            "frames": source.frame_names,
            "downscale": config.downscale,
            "split": config.split,
            "output_name": config.output_name,
            "superpixel_image": config.superpixel_image,
            **({"depth": True} if config.depth else {}),
        },
        resume=config.resume,
        progress=progress,
        on_batch=on_batch,
        distributed=ctx,
        superpixel_workers=config.superpixel_workers,
        frame_size=source.frame_size(),
        overlap_superpixels=config.overlap_superpixels,
    )
    stats = source.stats
    stats.total_s = time.perf_counter() - t
    stats.frames = source.num_frames
    if device.type == "cuda":
        stats.peak_gpu_bytes = int(torch.cuda.max_memory_allocated(device))
    if ctx.is_distributed:
        stats = ExportStats.merge(ctx.all_gather_object(stats))
    return vqff, stats


def export(
    config: ExportConfig, progress: bool = True, distributed: DistributedContext | None = None
) -> tuple[VQFeatureField | None, ExportStats]:
    """Loads the run (:func:`vqff_ns.runs.load_run`) and exports it.

    Distributed (default: the current torchrun job, if any): every rank loads the run on its device (the current
    CUDA device that :func:`vqff_ns.distributed.init_distributed` set, or the CPU) and renders its share; rank 0
    returns the field, the others None.
    """
    run = load_run(config.load_config, eval_num_rays_per_chunk=config.eval_num_rays_per_chunk)
    pipeline, job = run.pipeline, {"checkpoint": str(run.checkpoint), "step": run.step}
    return export_pipeline(pipeline, config, progress=progress, job=job, distributed=distributed)
