"""The honest end-to-end test of the feature fields: text prompt -> masks, with no ground-truth feature anywhere in
training.

Issue 16, item 2. Every other end-to-end check trains on the synthetic scene's ground-truth features (text
embeddings of the instance names), which measures plumbing and compression, not grounding. Here:

1. The synthetic room is written *without* feature maps: only images, poses and (for scoring) instance masks.
2. The field learns from teachers the shipped world CLIP (``vqff-world-clip``: an open_clip ViT of 32x32 inputs,
   64-d) computes on the rendered images (``GroundingConfig.field``):

   - ``"lerf"``: ``vqff-lerf`` (the ``vqff-lerf-tiny`` preset, room settings of ``SYNTHETIC_ROOM_LERF``) through the
     CLIP-pyramid teacher (``--pipeline.datamanager.teacher clip-pyramid``) on LERF's tiles;
   - ``"langsplat"``: ``vqff-langsplat`` (``langsplat_trainer_config``'s CPU sizes) through LangSplat's region
     teacher (``pipeline.datamanager.teacher:regions``): nested SLIC superpixels at 3 levels, each region's masked
     crop encoded by the world CLIP. Its Gaussians are seeded at random or, with ``seed_points_stride``, from a
     point cloud of the scene's depth (what COLMAP's sparse points are to splatfacto: geometry, no feature); random
     seeds do not converge in a few hundred CPU iterations.
3. The run is exported (``ns-vqff export`` code path) and queried by text through the encoder the file records
   (``ns-vqff query --prompt`` code path: :class:`~vqff_ns.query.masks.QueryEngine`).
4. Scores against the ground-truth instance masks: mask IoU per prompt, LERF's localization (the highest-relevancy
   pixels fall inside the object), and the same for the query by rendering every view from the field
   (:func:`~vqff_ns.query.baseline.query_by_rendering`'s per-frame :func:`~vqff_ns.query.baseline.query_maps`).
   Held-out phrasings ("the cat") are scored as their object; absent-object prompts ("dog", "banana") by their
   highest relevancy per frame (the right answer: below the threshold, empty masks).

:func:`run_grounding` returns the report (a JSON-ready dict); ``benchmarks/grounding_benchmark.py`` prints and writes
it, ``tests/test_grounding.py`` holds it to measured floors. The exported VQ-FF is what the other honest tests build on
(``tests/world_fixtures.py``: semantic lifting and EQA frame selection from the text query, scored against the
ground truth).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from vqff_ns.data.pyramid import CLIPPyramidConfig
from vqff_ns.data.regions import RegionTeacherConfig, SuperpixelHierarchyMaskGeneratorConfig
from vqff_ns.devices import torch_threads
from vqff_ns.encoders import DINOEncoderConfig
from vqff_ns.encoders.openclip import world_clip_config
from vqff_ns.eval.masks import downsample_mask, mean_mask_iou
from vqff_ns.export.exporter import ExportConfig, FieldFrameSource, export_pipeline
from vqff_ns.io import write_atomic
from vqff_ns.quantize.config import paper_preset
from vqff_ns.quantize.superpixels import SuperpixelConfig
from vqff_ns.query.baseline import query_maps
from vqff_ns.query.masks import QueryEngine
from vqff_ns.recipes.pipeline import NEGATIVES, write_scene
from vqff_ns.recipes.training import SYNTHETIC_ROOM_LERF, langsplat_trainer_config, lerf_variant_trainer_config, train
from vqff_ns.runs import load_run
from vqff_ns.synthetic import SyntheticGroundTruth, SyntheticScene, SyntheticSceneConfig, load_ground_truth

DEFAULT_PROMPTS: dict[str, str] = {"cat": "cat", "coffee cup": "coffee cup", "the cat": "cat", "the mug": "coffee cup"}
"""Prompts of objects in the scene -> the object whose ground-truth mask scores them ("the cat", "the mug": phrasings
the world CLIP never saw with these objects' crops)."""
DEFAULT_ABSENT: tuple[str, ...] = ("dog", "banana", "car")
"""Things not in the scene: "dog" and "banana" never trained (the world CLIP's held-out absent names), "car" trained
as an absent thing."""


TEACHERS: dict[str, str] = {"lerf": "clip-pyramid", "langsplat": "regions"}
"""The world-CLIP teacher of each field (the report's ``teacher``)."""

SWEEP_THRESHOLDS: tuple[float, ...] = (0.5, 0.55, 0.6, 0.65, 0.7, 0.75)
"""Thresholds of the report's IoU sweep."""


@dataclass
class GroundingConfig:
    """Sizes of the grounding run (defaults: the CI size, about two minutes on one CPU thread)."""

    num_frames: int = 24
    """Views on the camera arc (all trained on, as the peers' protocols do, and all exported)."""
    image_size: tuple[int, int] = (72, 96)
    """Image height and width of the scene."""
    arc_degrees: float = 90.0
    """Camera arc (as the demo's scene)."""
    fov_degrees: float = 50.0
    """Horizontal field of view (as the demo's scene)."""
    seed: int = 0
    """Scene layout seed."""
    iterations: int = 600
    """Training iterations."""
    rays: int = 512
    """Rays per training batch."""
    tile_size_range: tuple[float, float] = (0.1, 0.5)
    """CLIP pyramid tile sides as fractions of the image height (vqff-lerf-tiny's; LERF: 0.05 to 0.5)."""
    num_tile_sizes: int = 4
    """CLIP pyramid tile sizes (vqff-lerf-tiny's; LERF: 7)."""
    export_scales: int = 6
    """CLIP scales exported, evenly over the model's range 0 to 1.5 (LERF: 30)."""
    downscale: float = 2.0
    """Export (and rendered query) at 1/downscale of the images."""
    n_superpixels: int = 512
    """Superpixels per exported frame."""
    threshold: float = 0.55
    """Mask threshold on LERF relevancy (the demo's for trained CLIPs)."""
    num_threads: int = 1
    """torch threads (one is fastest on a shared 2-core machine)."""
    field: Literal["lerf", "langsplat"] = "lerf"
    """The feature field: vqff-lerf through the CLIP-pyramid teacher, or vqff-langsplat through the region teacher
    (its export has the 3 semantic levels as scales; ``tile_size_range``, ``num_tile_sizes`` and ``export_scales``
    are vqff-lerf's only)."""
    region_segments: tuple[int, int, int] = (128, 32, 8)
    """vqff-langsplat: SLIC segments of the region teacher's subpart, part and whole levels (the built-in
    generator's defaults)."""
    num_gaussians: int = 1500
    """vqff-langsplat: random seed Gaussians when there is no point cloud (no densification in a few hundred CPU
    iterations)."""
    seed_points_stride: int | None = None
    """vqff-langsplat: seed the Gaussians from a point cloud of every stride-th pixel's depth (as COLMAP's sparse
    points seed splatfacto; geometry, no feature); None: random seed Gaussians."""
    lerf_variant: Literal["tiny", "default"] = "tiny"
    """vqff-lerf's preset: 'tiny' (vqff-lerf-tiny with the room settings of ``SYNTHETIC_ROOM_LERF``: CPU sizes) or
    'default' (``ns-train vqff-lerf``: LERF's model sizes, for a GPU; scene contraction off, the room is bounded)."""
    use_dino: bool = False
    """vqff-lerf: train the DINO head too, on a random-init ViT-S/8 teacher (no DINO weights can be downloaded
    here: its cost and its loss are LERF's, its targets carry no semantics)."""


def room_scene(config: GroundingConfig):
    """The demo's synthetic room (``TextSceneConfig`` geometry) with no features: images, poses, instances."""
    return SyntheticScene(
        SyntheticSceneConfig(
            num_frames=config.num_frames,
            image_height=config.image_size[0],
            image_width=config.image_size[1],
            fov_degrees=config.fov_degrees,
            arc_degrees=config.arc_degrees,
            seed=config.seed,
        )
    )


def world_clip_trainer_config(scene_dir: Path, output_dir: Path, config: GroundingConfig, device: str = "cpu"):
    """vqff-lerf (``config.lerf_variant``; vqff-lerf-tiny with the room settings by default) trained through the
    CLIP-pyramid teacher encoded by the world CLIP: no precomputed features, no encoder spec file (the pyramid's
    encoder is the one recorded); DINO only with ``config.use_dino``."""
    overrides = SYNTHETIC_ROOM_LERF if config.lerf_variant == "tiny" else {"disable_scene_contraction": True}
    trainer = lerf_variant_trainer_config(
        scene_dir, output_dir, config.iterations, config.lerf_variant, device=device, model_overrides=overrides
    )
    dm = trainer.pipeline.datamanager
    dm.teacher = "clip-pyramid"
    dm.clip = world_clip_config()
    dm.pyramid = CLIPPyramidConfig(tile_size_range=config.tile_size_range, num_tile_sizes=config.num_tile_sizes)
    dm.features_encoder_spec = None
    dm.features_dir = None
    dm.use_dino = config.use_dino
    if config.use_dino:
        dm.dino = DINOEncoderConfig(model_name="vit_small_patch8_224_dino", pretrained=False)
    dm.train_num_rays_per_batch = config.rays
    return trainer


def langsplat_world_clip_trainer_config(
    scene_dir: Path, output_dir: Path, config: GroundingConfig, device: str = "cpu"
):
    """vqff-langsplat (``langsplat_trainer_config``'s CPU sizes) trained through LangSplat's region teacher encoded by
    the world CLIP: nested superpixels of the rendered images, one world-CLIP embedding per region crop, cached in
    ``output_dir/cache``; no precomputed features. Seed Gaussians from the scene's point cloud when it has one
    (``GroundingConfig.seed_points_stride``), else ``num_gaussians`` random ones."""
    trainer = langsplat_trainer_config(
        scene_dir, output_dir, config.iterations, device=device, num_random=config.num_gaussians
    )
    trainer.pipeline.datamanager.teacher = RegionTeacherConfig(
        mask_generator=SuperpixelHierarchyMaskGeneratorConfig(segments=config.region_segments),
        encoder=world_clip_config(),
        cache_dir=Path(output_dir) / "cache",
    )
    return trainer


def _localized(relevancy_map: np.ndarray, gt: np.ndarray) -> bool:
    """LERF's localization on masks: the pixels of highest relevancy (a superpixel's, for a VQ-FF: ties) lie mostly
    inside the object."""
    top = relevancy_map >= relevancy_map.max() - 1e-6
    return bool(gt[top].mean() > 0.5)


def _scores(masks: list[np.ndarray], maps: list[np.ndarray], gts: list[np.ndarray]) -> dict[str, Any]:
    """Mean IoU over frames where the object is visible or a mask is claimed (eval.masks' *visible or claimed*
    rule); localization over visible frames."""
    ious = mean_mask_iou(zip(masks, gts, strict=True))
    hits = [_localized(rel, gt) for rel, gt in zip(maps, gts, strict=True) if gt.any()]
    return {
        "mean_iou": ious.mean,
        "frames_scored": len(ious.frames),
        "localization": float(np.mean(hits)) if hits else 0.0,
        "frames_visible": len(hits),
    }


@dataclass
class _Queries:
    """The grounding run's text queries, answered through the VQ-FF and by rendering every view."""

    engine: QueryEngine
    results: dict[str, Any]
    """text -> the VQ-FF's :class:`~vqff_ns.query.masks.QueryResult`."""
    rendered: dict[str, dict[str, list]]
    """text -> ``{"maps": per-frame relevancy at the chosen scale, "max": per-frame highest relevancy}``."""


def _scene(output_dir: Path, config: GroundingConfig, reuse_run: Path | None, device: str) -> tuple[Path, Any]:
    """Step 1: the room written without features (``output_dir/scene``), or ``reuse_run`` loaded and its dataset;
    returns (scene folder, the loaded run or None)."""
    if reuse_run is not None:
        run = load_run(reuse_run, device=device)
        return Path(run.config.pipeline.datamanager.data), run
    stride = config.seed_points_stride if config.field == "langsplat" else None
    scene_dir = write_scene(
        room_scene(config), output_dir / "scene", None, write_features=False, seed_points_stride=stride, overwrite=True
    )
    return scene_dir, None


def _train(scene_dir: Path, output_dir: Path, config: GroundingConfig, device: str) -> Path:
    """Step 2: the field trained on world-CLIP teachers of the images (``output_dir/outputs``); its ``config.yml``."""
    make_trainer = world_clip_trainer_config if config.field == "lerf" else langsplat_world_clip_trainer_config
    return train(make_trainer(scene_dir, output_dir / "outputs", config, device))


def _export(run, run_config: Path, output_dir: Path, config: GroundingConfig, device: str):
    """Step 3: the run exported into ``output_dir/scene.vqff`` (``ns-vqff export``'s code path); (VQ-FF, config)."""
    export = ExportConfig(
        load_config=run_config,
        output=output_dir / "scene.vqff",
        downscale=config.downscale,
        # vqff-langsplat: its 3 semantic levels (the model's default scales).
        scales=np.linspace(0.0, 1.5, config.export_scales).tolist() if config.field == "lerf" else None,
        quantizer=paper_preset(superpixels=SuperpixelConfig(n_superpixels=config.n_superpixels), device=device),
    )
    (output_dir / "scene.vqff").unlink(missing_ok=True)
    vqff, _ = export_pipeline(run.pipeline, export, progress=False, job={"step": run.step})
    return vqff, export


def _query(
    vqff, run, export: ExportConfig, texts: list[str], config: GroundingConfig, device: str, timings
) -> _Queries:
    """Step 4: every text through the file's recorded encoder (as ``ns-vqff query --prompt``), then the same queries by
    rendering every view at every scale (one render per view for all texts)."""
    engine = QueryEngine(vqff, device=device)
    embeddings = engine.embed(texts)
    negatives = engine.embed(list(NEGATIVES))
    t = time.perf_counter()
    results = {text: engine.query(embeddings[k], negatives, threshold=config.threshold) for k, text in enumerate(texts)}
    timings["vqff_query_s"] = time.perf_counter() - t

    source = FieldFrameSource(run.pipeline, export)
    name = next(iter(source.sets))
    scales = source.sets[name].scales
    rendered: dict[str, dict[str, list]] = {text: {"maps": [], "max": []} for text in texts}
    render_s = score_s = 0.0
    pos = torch.as_tensor(embeddings, dtype=torch.float32, device=source.device)
    neg = torch.as_tensor(negatives, dtype=torch.float32, device=source.device)
    with torch.no_grad():
        for i in range(source.num_frames):
            t = time.perf_counter()
            maps = source.model.render_feature_scales(source.cameras[i : i + 1].to(source.device), scales, name)
            render_s += time.perf_counter() - t
            t = time.perf_counter()
            for k, text in enumerate(texts):
                _, top, rel, _ = query_maps(maps, pos[k], neg)
                rendered[text]["maps"].append(rel.numpy())
                rendered[text]["max"].append(top)
            score_s += time.perf_counter() - t
    timings["render_s"], timings["render_query_s"] = render_s, score_s
    return _Queries(engine, results, rendered)


def _present_scores(
    queries: _Queries, prompts: dict[str, str], truth: SyntheticGroundTruth, vqff, threshold: float
) -> dict[str, Any]:
    """Step 5, objects in the scene: IoU and localization of the VQ-FF's and the rendered field's masks against the
    ground truth, their agreement, the VQ-FF's IoU over :data:`SWEEP_THRESHOLDS`, and two references."""
    index = {n: i for i, n in enumerate(truth.frame_names)}
    frames = [index[n] for n in vqff.frame_names]
    size = tuple(vqff.labels.shape[1:])
    present: dict[str, Any] = {}
    for text, obj in prompts.items():
        result = queries.results[text]
        gts = [downsample_mask(truth.object_mask(obj, j), size) for j in frames]
        vq_masks = [result.mask(i) for i in range(vqff.num_frames)]
        vq_maps = [result.relevancy_map(i) for i in range(vqff.num_frames)]
        field_maps = queries.rendered[text]["maps"]
        field_masks = [rel > threshold for rel in field_maps]
        agreement = mean_mask_iou(zip(vq_masks, field_masks, strict=True))  # frames either one claims
        visible = [gt for gt in gts if gt.any()]
        present[text] = {
            "object": obj,
            "vqff": _scores(vq_masks, vq_maps, gts),
            "rendered": _scores(field_masks, field_maps, gts),
            # None: neither claims a pixel in any frame.
            "vqff_vs_rendered_iou": agreement.mean if agreement.frames else None,
            # The VQ-FF's IoU at other thresholds: whether the relevancy separates the object at all.
            "vqff_iou_by_threshold": {
                f"{thr:.2f}": _scores([result.mask(i, thr) for i in range(vqff.num_frames)], vq_maps, gts)["mean_iou"]
                for thr in SWEEP_THRESHOLDS
            },
            # What a mask of every pixel would score (IoU = the object's area share); an empty mask scores 0.
            "all_pixels_iou": float(np.mean([gt.mean() for gt in visible])) if visible else 0.0,
            "max_relevancy_mean_visible": float(
                np.mean([result.max_relevancy[i] for i, gt in enumerate(gts) if gt.any()] or [0.0])
            ),
        }
    return present


def _absent_scores(queries: _Queries, absent: tuple[str, ...], threshold: float) -> dict[str, Any]:
    """Step 5, things not in the scene: their highest relevancy and the share of empty frames, VQ-FF and rendered."""
    missing: dict[str, Any] = {}
    for text in absent:
        result = queries.results[text]
        field_max = np.asarray(queries.rendered[text]["max"])
        missing[text] = {
            "vqff_max_relevancy": float(result.max_relevancy.max()),
            "vqff_mean_max_relevancy": float(result.max_relevancy.mean()),
            "vqff_empty_frames": float(np.mean(result.mask_area == 0)),
            "rendered_max_relevancy": float(field_max.max()),
            "rendered_empty_frames": float(np.mean(field_max <= threshold)),
        }
    return missing


def run_grounding(
    output_dir: Path,
    config: GroundingConfig | None = None,
    prompts: dict[str, str] | None = None,
    absent: tuple[str, ...] = DEFAULT_ABSENT,
    device: str = "cpu",
    reuse_run: Path | None = None,
) -> dict[str, Any]:
    """Scene -> the field (``config.field``) trained on world-CLIP teachers of the images -> export -> text queries ->
    scores; the report dict (also ``output_dir/report.json``). See the module docstring.

    Args:
        prompts: prompt -> name of the scene object it means (default :data:`DEFAULT_PROMPTS`).
        absent: prompts of things not in the scene.
        device: "cpu" or "cuda" (training, export and queries).
        reuse_run: ``config.yml`` of a run already trained this way on this config's room (e.g. ``ns-vqff demo``'s,
            whose scene and training are this function's at its sizes): it is exported and scored instead of
            training one; its dataset is the scene scored.
    """
    config = config or GroundingConfig()
    if config.field not in ("lerf", "langsplat"):
        raise ValueError(f"unknown field {config.field!r}; choose 'lerf' or 'langsplat'")
    prompts = dict(DEFAULT_PROMPTS if prompts is None else prompts)
    output_dir = Path(output_dir)
    timings: dict[str, float] = {}
    with torch_threads(config.num_threads):
        t = time.perf_counter()
        scene_dir, run = _scene(output_dir, config, reuse_run, device)
        truth = load_ground_truth(scene_dir)
        unknown = sorted(set(prompts.values()) - set(truth.object_names))
        if unknown:
            raise ValueError(f"the scene has no object {unknown}; its objects are {truth.object_names}")
        timings["scene_s"] = time.perf_counter() - t
        t = time.perf_counter()
        if run is None:
            run_config = _train(scene_dir, output_dir, config, device)
            timings["train_s"] = time.perf_counter() - t  # includes the teacher (cached per content in outputs/cache)
            t = time.perf_counter()
            run = load_run(run_config, device=device)
        else:
            run_config = Path(reuse_run)
        vqff, export = _export(run, run_config, output_dir, config, device)
        timings["export_s"] = time.perf_counter() - t
        queries = _query(vqff, run, export, [*prompts, *absent], config, device, timings)

    report = {
        "config": {
            **asdict(config),
            "image_size": list(config.image_size),
            "tile_size_range": list(config.tile_size_range),
            "region_segments": list(config.region_segments),
        },
        "encoder": queries.engine.feature_set.encoder,
        "field": config.field,
        "teacher": TEACHERS[config.field],
        "frames": vqff.num_frames,
        "map_size": list(vqff.labels.shape[1:]),
        "scales": vqff.num_scales,
        "threshold": config.threshold,
        "present": _present_scores(queries, prompts, truth, vqff, config.threshold),
        "absent": _absent_scores(queries, absent, config.threshold),
        "torch_threads": config.num_threads,
        "timings_s": timings,
        "vqff": str(output_dir / "scene.vqff"),
        "scene_dir": str(scene_dir),
        "run_config": str(run_config),
    }
    write_atomic(output_dir / "report.json", json.dumps(report, indent=2).encode())
    return report
