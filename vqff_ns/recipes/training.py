"""Tiny CPU training: the one place where a nerfstudio ``TrainerConfig`` is set for a short run on a CPU
(:func:`tiny_cpu_trainer`, used by the recipes, the tests and the benchmarks), and the recipes' trainer configs on the
synthetic scene's precomputed features (vqff-lerf, vqff-langsplat), which train on every view as the peers' protocols
do (:func:`train_on_every_view`).

Sizes here (``TINY_LERF_MODEL``, the langsplat settings) are chosen for 2 CPU cores: a few hundred iterations in one
to three minutes. They are not quality settings; the method presets are.
"""

from __future__ import annotations

import copy
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

from vqff_ns.configs.langsplat import vqff_langsplat
from vqff_ns.configs.methods import TINY_ITERATIONS, TINY_MODEL, make_vqff_lerf_method
from vqff_ns.data.langsplat_datamanager import PrecomputedTeacherConfig
from vqff_ns.recipes.pipeline import ENCODER_SPEC_FILE
from vqff_ns.runs import train_in_process

NEVER = 10**9
"""A step interval no short run reaches (evaluation, periodic checkpoints)."""


def tiny_cpu_trainer(
    config,
    data: Path,
    output_dir: Path,
    iterations: int,
    device: str = "cpu",
    experiment_name: str | None = None,
    log: bool = False,
    decay_groups: Sequence[str] = (),
):
    """``config`` (a ``TrainerConfig``, changed in place and returned) set for a short run without a viewer: on
    ``data`` (``config.data`` and the datamanager's, as ``ns-train --data``), into ``output_dir`` (and
    ``experiment_name``, None keeps the config's), ``iterations`` steps on ``device`` ('cpu' or 'cuda'), mixed
    precision only on CUDA and where the preset asks for it, tensorboard events, no evaluation, one checkpoint at the
    end (the latest only), nerfstudio's console log only with ``log``. The learning-rate decays of the optimizer
    groups in ``decay_groups`` are stretched over the run (a preset's 30,000-step decay would never start in 300).
    Model sizes are the caller's."""
    config.data = Path(data)
    config.pipeline.datamanager.data = Path(data)
    config.output_dir = Path(output_dir)
    if experiment_name is not None:
        config.experiment_name = experiment_name
    config.machine.device_type = "cuda" if str(device).startswith("cuda") else "cpu"
    config.mixed_precision = bool(config.mixed_precision) and config.machine.device_type == "cuda"
    config.vis = "tensorboard"
    config.viewer.quit_on_train_completion = True
    config.logging.local_writer.enable = log
    config.max_num_iterations = iterations
    config.steps_per_eval_batch = config.steps_per_eval_image = config.steps_per_eval_all_images = NEVER
    config.steps_per_save = NEVER  # saved once, at the end
    config.save_only_latest_checkpoint = True
    for group in decay_groups:
        scheduler = config.optimizers[group]["scheduler"]
        if scheduler is not None:
            scheduler.max_steps = max(iterations, 1)
    return config


def train_on_every_view(config):
    """``config`` (a ``TrainerConfig`` on nerfstudio-data, changed in place and returned) set to train on every frame:
    the dataparser's ``eval_mode='all'`` (``ns-train ... nerfstudio-data --eval-mode all``, as the docs' commands run),
    where its default holds 10% of the frames out as eval-only. The peers score views they trained on (LangSplat renders
    its training views, 3D-OVS trains on all images), so a labelled frame held out would become a novel view and
    ``ns-vqff eval`` warns about it (``vqff_ns.eval.sources.held_out_warnings``)."""
    config.pipeline.datamanager.dataparser.eval_mode = "all"
    return config


# vqff-lerf-tiny's nerfacto sizes (about 0.1-0.3 s per 512-ray iteration on 2 cores) with a smaller language branch,
# and nerfacto's own proposal annealing and initial density: what the demo and the CPU tests train.
TINY_LERF_MODEL: dict[str, Any] = {
    **{
        k: v
        for k, v in TINY_MODEL.items()
        if k not in ("average_init_density", "proposal_weights_anneal_max_num_iters")
    },
    "language_grid_levels": (6,),
    "language_grid_resolutions": ((16, 128),),
    "language_grid_log2_hashmap_sizes": (14,),
    "clip_hidden_dim": 64,
    "dino_hidden_dim": 32,
    "eval_num_rays_per_chunk": 2048,
}
"""vqff-lerf model settings for CPU demos and tests (LERF's are in ``vqff_ns.configs.methods``)."""

SYNTHETIC_ROOM_LERF: dict[str, Any] = dict(disable_scene_contraction=True, proposal_weights_anneal_max_num_iters=100)
"""nerfacto settings for the synthetic room in a few hundred CPU iterations (the demo's ``--field lerf``): the room
is bounded, so the hash grids cover nerfstudio's [-1, 1] scene box instead of a contracted unbounded space, and the
proposal weights anneal over 100 iterations instead of 1000. Measured on the 2-core dev VM (``ns-vqff demo`` scene,
prompt ``cat``, threshold 0.85): VQ-FF IoU 0.02 -> 0.53 at 400 iterations and 0.57 at 700 (0 at 150 and 300: the
relevancy crosses the threshold between 300 and 400 iterations), so the demo and its test train 600."""


def lerf_trainer_config(
    scene_dir: Path,
    output_dir: Path,
    iterations: int,
    rays: int = 512,
    device: Literal["cpu", "cuda"] = "cpu",
    model_overrides: dict[str, Any] | None = None,
):
    """A vqff-lerf ``TrainerConfig`` learning the scene's precomputed features (no DINO), tiny model settings."""
    config = _learn_synthetic_features(
        make_vqff_lerf_method("default").config, scene_dir, output_dir, iterations, device
    )
    config.pipeline.datamanager.train_num_rays_per_batch = rays
    for key, value in {**TINY_LERF_MODEL, **(model_overrides or {})}.items():
        setattr(config.pipeline.model, key, value)
    return config


def lerf_tiny_trainer_config(
    scene_dir: Path,
    output_dir: Path,
    iterations: int | None = None,
    device: Literal["cpu", "cuda"] = "cpu",
    model_overrides: dict[str, Any] | None = None,
):
    """The ``vqff-lerf-tiny`` preset as ``ns-train vqff-lerf-tiny`` runs it, learning the scene's precomputed
    features; only what a synthetic scene changes differs (teacher, exact poses, no evaluation, ``iterations``:
    None keeps the preset's)."""
    iterations = TINY_ITERATIONS if iterations is None else iterations
    return lerf_variant_trainer_config(scene_dir, output_dir, iterations, "tiny", device, model_overrides)


def lerf_variant_trainer_config(
    scene_dir: Path,
    output_dir: Path,
    iterations: int,
    variant: str = "default",
    device: Literal["cpu", "cuda"] = "cpu",
    model_overrides: dict[str, Any] | None = None,
):
    """The ``vqff-lerf`` preset of ``variant`` ('default': ``ns-train vqff-lerf``; 'tiny', 'lite', 'big') with its own
    model settings, learning the scene's precomputed features for ``iterations`` (as :func:`lerf_tiny_trainer_config`;
    :func:`lerf_trainer_config` is the default preset with ``TINY_LERF_MODEL``'s sizes)."""
    config = _learn_synthetic_features(make_vqff_lerf_method(variant).config, scene_dir, output_dir, iterations, device)
    for key, value in (model_overrides or {}).items():
        setattr(config.pipeline.model, key, value)
    return config


def _learn_synthetic_features(config, scene_dir: Path, output_dir: Path, iterations: int, device: str):
    """``config`` (a vqff-lerf ``TrainerConfig``) set to learn the scene's precomputed features for ``iterations``
    (:func:`tiny_cpu_trainer`, experiment 'synthetic', learning-rate decays over the run) on every view
    (:func:`train_on_every_view`): precomputed teacher with the scene's encoder spec, no DINO, no camera
    optimization (exact poses)."""
    config = tiny_cpu_trainer(
        config,
        scene_dir,
        output_dir,
        iterations,
        device,
        experiment_name="synthetic",
        decay_groups=("fields", "language"),
    )
    dm = config.pipeline.datamanager
    dm.teacher = "precomputed"
    dm.features_encoder_spec = Path(scene_dir) / ENCODER_SPEC_FILE
    dm.use_dino = False
    dm.cache_dir = Path(output_dir) / "cache"
    dm.teacher_progress = False
    config.pipeline.model.camera_optimizer.mode = "off"  # exact synthetic poses
    return train_on_every_view(config)


def langsplat_trainer_config(
    scene_dir: Path, output_dir: Path, iterations: int, device: Literal["cpu", "cuda"] = "cpu", num_random: int = 1500
):
    """A vqff-langsplat ``TrainerConfig`` learning the scene's precomputed features on every view
    (:func:`train_on_every_view`), small CPU settings."""
    config = tiny_cpu_trainer(
        copy.deepcopy(vqff_langsplat.config),
        scene_dir,
        output_dir,
        iterations,
        device,
        experiment_name="synthetic",
        decay_groups=("means", "language_decoder"),
    )
    config.pipeline.datamanager.teacher = PrecomputedTeacherConfig(encoder_spec=Path(scene_dir) / ENCODER_SPEC_FILE)
    model = config.pipeline.model
    # Seed points from the scene's point cloud (write_text_scene), as COLMAP points; random points without one.
    model.random_init = "ply_file_path" not in json.loads((Path(scene_dir) / "transforms.json").read_text())
    model.num_random, model.random_scale = num_random, 3.0
    model.num_downscales, model.sh_degree = 0, 1
    model.warmup_length = NEVER  # no densification in a few hundred CPU iterations
    return train_on_every_view(config)


def train(config, num_threads: int | None = None) -> Path:
    """Trains with nerfstudio's ``Trainer`` (as ``ns-train``, seed 0) and returns the run's ``config.yml``."""
    return train_in_process(config, num_threads=num_threads, seed=0)[1]
