"""vqff-lerf end to end on CPU: method configs, training (CLI and in-process), multi-scale rendering, loading, errors.

Settings are tiny (256-512 rays, small hash grids, few samples) so that the file runs in a few minutes on 2 cores.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from vqff_ns.configs.methods import VARIANTS, make_vqff_lerf_method
from vqff_ns.data.datamanager import TEACHER_METADATA_KEY
from vqff_ns.encoders import DINOEncoderConfig, OpenCLIPEncoderConfig
from vqff_ns.models.lerf import VQFFLerfModel, VQFFLerfModelConfig
from vqff_ns.recipes.training import TINY_LERF_MODEL, tiny_cpu_trainer
from vqff_ns.runs import load_run

METHOD_ENV = {
    "NERFSTUDIO_METHOD_CONFIGS": "vqff-lerf=vqff_ns.configs.methods:vqff_lerf",
}

# Small nerfacto + language field: about 0.1-0.3 s per 256-ray iteration on a free 2-core CPU.
TINY_MODEL = {**TINY_LERF_MODEL, "eval_num_rays_per_chunk": 1024}

TINY_CLI = [
    "--pipeline.model.log2-hashmap-size", "14", "--pipeline.model.num-levels", "8", "--pipeline.model.max-res", "256",
    "--pipeline.model.num-proposal-samples-per-ray", "64", "32", "--pipeline.model.num-nerf-samples-per-ray", "24",
    "--pipeline.model.language-grid-levels", "6", "--pipeline.model.language-grid-resolutions", "16", "128",
    "--pipeline.model.language-grid-log2-hashmap-sizes", "14", "--pipeline.model.language-features-per-level", "4",
    "--pipeline.model.clip-hidden-dim", "64", "--pipeline.model.clip-num-hidden-layers", "2",
    "--pipeline.model.dino-hidden-dim", "32", "--pipeline.model.num-language-samples", "12",
]  # fmt: skip


def tiny_trainer_config(scene_dir: Path, tmp_path: Path, teacher: str, iterations: int, rays: int = 256):
    config = tiny_cpu_trainer(make_vqff_lerf_method("default").config, scene_dir, tmp_path / "outputs", iterations)
    datamanager = config.pipeline.datamanager
    datamanager.train_num_rays_per_batch = rays
    datamanager.teacher = teacher
    datamanager.cache_dir = tmp_path / "cache"
    datamanager.teacher_progress = False
    datamanager.clip = OpenCLIPEncoderConfig(model_name="vqff-tiny-clip", pretrained=None)
    datamanager.use_dino = teacher != "precomputed"
    datamanager.dino = DINOEncoderConfig(model_name="vit_tiny_patch16_224", pretrained=False, image_size=64)
    for key, value in TINY_MODEL.items():
        setattr(config.pipeline.model, key, value)
    config.pipeline.model.camera_optimizer.mode = "off"  # exact synthetic poses
    return config


def train(config):
    from nerfstudio.engine.trainer import Trainer

    torch.manual_seed(0)
    trainer = Trainer(config)
    trainer.setup()
    trainer.train()
    return trainer


def downscaled(cameras, i: int, factor: float):
    camera = cameras[i : i + 1]
    camera.rescale_output_resolution(factor)
    return camera


def ground_truth(scene_dir: Path, image_filename: Path, factor: int):
    """GT features [M, H/f, W/f, D] averaged over f x f blocks (the pixels of a camera downscaled by f)."""
    gt = torch.from_numpy(np.load(scene_dir / "features" / f"{Path(image_filename).stem}.npy").astype(np.float32))
    m, h, w, d = gt.shape
    return F.normalize(gt.view(m, h // factor, factor, w // factor, factor, d).mean(dim=(2, 4)), dim=-1)


def setup_model(config: VQFFLerfModelConfig, teacher_clip_dim: int = 16, teacher_dino_dim: int = 8) -> VQFFLerfModel:
    """A model built as the pipeline builds it, with teacher dimensions as the datamanager records them."""
    from nerfstudio.data.scene_box import SceneBox

    metadata = {
        TEACHER_METADATA_KEY: {
            "clip": {"dim": teacher_clip_dim, "encoder_spec": None, "scale_space": "world", "scale_range": [0.0, 1.5]},
            "dino": None if not teacher_dino_dim else {"dim": teacher_dino_dim, "encoder_spec": None},
        }
    }
    torch.manual_seed(0)
    scene_box = SceneBox(aabb=torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]))
    return config.setup(scene_box=scene_box, num_train_data=4, metadata=metadata, device="cpu")


def tiny_model(teacher_clip_dim: int = 16, teacher_dino_dim: int = 8, **overrides) -> VQFFLerfModel:
    return setup_model(VQFFLerfModelConfig(**{**TINY_MODEL, **overrides}), teacher_clip_dim, teacher_dino_dim)


def make_camera():
    from nerfstudio.cameras.cameras import Cameras

    c2w = torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 1.5]])[None]
    return Cameras(camera_to_worlds=c2w, fx=20.0, fy=20.0, cx=12.0, cy=9.0, width=24, height=18)


# ----------------------------------------------------------------------------------------------------------------------
# Configs and entry points
# ----------------------------------------------------------------------------------------------------------------------


def test_entry_point_module_is_cheap_and_variants_instantiate():
    code = (
        "import sys, time; import nerfstudio.engine.trainer, nerfstudio.models.nerfacto; t = time.time(); "
        "import vqff_ns.configs.methods as m; dt = time.time() - t; "
        "heavy = sorted(k for k in sys.modules if k.split('.')[0] in ('open_clip', 'timm', 'tinycudann')); "
        "print(dt, heavy); assert not heavy, heavy; assert dt < 2.0, dt; "
        "assert [v.config.method_name for v in (m.vqff_lerf, m.vqff_lerf_lite, m.vqff_lerf_big)] == "
        "['vqff-lerf', 'vqff-lerf-lite', 'vqff-lerf-big']"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stderr[-3000:]


@pytest.mark.parametrize("variant", VARIANTS)
def test_optimizer_keys_equal_param_groups(variant):
    config = make_vqff_lerf_method(variant).config
    levels = config.pipeline.model.language_grid_levels
    model_config = dataclasses.replace(  # the variant's model with small tables (the keys do not depend on sizes)
        config.pipeline.model,
        log2_hashmap_size=12,
        proposal_net_args_list=TINY_MODEL["proposal_net_args_list"],
        language_grid_log2_hashmap_sizes=(10,) * len(levels),
        language_features_per_level=2,
    )
    model = setup_model(model_config)
    assert model.config.camera_optimizer.mode != "off"
    assert set(model.get_param_groups()) == set(config.optimizers)
    assert model.config.implementation == "torch"  # auto without tiny-cuda-nn on CPU


def test_unknown_variant_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown vqff-lerf variant 'huge'; choose one of lite, default, big"):
        make_vqff_lerf_method("huge")


def test_ns_train_help_lists_our_flags():
    env = {**os.environ, **METHOD_ENV}
    result = subprocess.run(
        [str(Path(sys.executable).parent / "ns-train"), "vqff-lerf", "--help"],
        capture_output=True, text=True, timeout=240, env=env,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    for flag in (
        "--pipeline.datamanager.teacher",
        "--pipeline.datamanager.features-dir",
        "--pipeline.model.clip-loss-weight",
    ):
        assert flag in result.stdout


# ----------------------------------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------------------------------


def test_cli_smoke_train_with_clip_pyramid_and_dino(synthetic_dir, tmp_path):
    """ns-train vqff-lerf on CPU for a few iterations: tiny random-init CLIP pyramid teacher + tiny random DINO."""
    scene_dir, _ = synthetic_dir
    env = {**os.environ, **METHOD_ENV}
    args = [
        str(Path(sys.executable).parent / "ns-train"), "vqff-lerf", "--data", str(scene_dir),
        "--output-dir", str(tmp_path / "outputs"), "--timestamp", "run", "--machine.device-type", "cpu",
        "--vis", "tensorboard", "--max-num-iterations", "3", "--steps-per-eval-batch", "2",
        "--pipeline.datamanager.train-num-rays-per-batch", "128", "--pipeline.datamanager.eval-num-rays-per-batch", "64",
        "--pipeline.datamanager.cache-dir", str(tmp_path / "cache"),
        "--pipeline.datamanager.clip.model-name", "vqff-tiny-clip", "--pipeline.datamanager.clip.pretrained", "None",
        "--pipeline.datamanager.dino.model-name", "vit_tiny_patch16_224",
        "--pipeline.datamanager.dino.pretrained", "False", "--pipeline.datamanager.dino.image-size", "64",
        *TINY_CLI,
    ]  # fmt: skip
    result = subprocess.run(args, capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    run_dir = tmp_path / "outputs" / scene_dir.name / "vqff-lerf" / "run"
    assert list((run_dir / "nerfstudio_models").glob("step-*.ckpt"))
    assert len(list((tmp_path / "cache").glob("*.safetensors"))) == 2  # CLIP pyramid + DINO maps
    state = torch.load(next((run_dir / "nerfstudio_models").glob("*.ckpt")), map_location="cpu", weights_only=False)
    extra = state["pipeline"]["_model._extra_state"]
    assert '"model_name": "vqff-tiny-clip"' in extra and '"dino_dim": 192' in extra


@pytest.fixture(scope="module")
def gt_run(synthetic_dir, tmp_path_factory):
    """vqff-lerf trained on the synthetic scene's ground-truth features (precomputed teacher, no DINO)."""
    scene_dir, _ = synthetic_dir
    tmp_path = tmp_path_factory.mktemp("gt_run")
    config = tiny_trainer_config(scene_dir, tmp_path, "precomputed", iterations=100, rays=512)
    trainer = train(config)
    config.save_config()
    return trainer, config, scene_dir


def test_rendered_features_match_ground_truth_better_than_chance(gt_run):
    trainer, _, scene_dir = gt_run
    model = trainer.pipeline.model
    dataset = trainer.pipeline.datamanager.train_dataset
    scales = [0.0, 0.5, 1.0, 1.5]  # the synthetic scene's stored scales
    assert model.default_feature_scales() == pytest.approx(np.linspace(0.0, 1.5, 30).tolist())
    generator = torch.Generator().manual_seed(0)
    cosines, chances = [], []
    for i in range(0, len(dataset), 3):
        rendered = model.render_feature_scales(downscaled(dataset.cameras, i, 0.5), scales)
        gt = ground_truth(scene_dir, dataset.image_filenames[i], 2)
        assert rendered.shape == gt.shape
        cosines.append(F.cosine_similarity(rendered, gt, dim=-1).mean().item())
        # Chance: the same rendered maps against the ground truth with its pixels shuffled.
        m, h, w, d = gt.shape
        shuffled = gt.reshape(m, h * w, d)[:, torch.randperm(h * w, generator=generator)].view_as(gt)
        chances.append(F.cosine_similarity(rendered, shuffled, dim=-1).mean().item())
    cosine, chance = float(np.mean(cosines)), float(np.mean(chances))
    print(f"mean cosine to GT {cosine:.3f}, chance {chance:.3f}")
    # Training is not bit-reproducible on the CPU from run to run (the 2-core VM, session 18: cosine - chance 0.111,
    # 0.127 alone, 0.079 under the full suite's load); an untrained field is at chance, so 0.05 still tells them apart.
    assert cosine > chance + 0.05, (cosine, chance)
    assert cosine > 0.75, (cosine, chance)


def test_export_source_renders_each_view_in_one_pass_as_the_separate_renders(gt_run):
    from vqff_ns.export.exporter import ExportConfig, FieldFrameSource

    trainer, config, _ = gt_run
    pipeline = trainer.pipeline
    paths = dict(load_config=config.get_base_dir() / "config.yml", output=Path("unused.vqff"))
    pipeline.eval()  # as eval_setup leaves it
    try:
        for image in ("rendered", "dataset"):
            export = ExportConfig(**paths, downscale=4, scales=[0.0, 0.7, 1.5], superpixel_image=image)
            fused, separate = FieldFrameSource(pipeline, export), FieldFrameSource(pipeline, export)
            separate._fused = False
            assert fused._fused
            ahead = fused.superpixel_input(1)
            if image == "rendered":
                assert ahead is None  # the RGB comes with the features' render
            else:
                height, width = int(fused.cameras.height[1]), int(fused.cameras.width[1])
                assert ahead[1] == (height, width) and ahead[0].dtype == np.uint8
            a, b = fused(1), separate(1)
            np.testing.assert_array_equal(a.image, b.image)
            assert list(a.features) == list(b.features) == ["clip"]
            torch.testing.assert_close(a.features["clip"], b.features["clip"])
            assert "render" in fused.stats.stages and "render_clip" in separate.stats.stages
            fused.superpixel_input(2)
            fused.drop_superpixel_inputs()
            assert not fused._images
    finally:
        pipeline.train()


def test_trained_run_loads_from_its_checkpoint(gt_run, monkeypatch, tmp_path):
    trainer, config, _ = gt_run
    from nerfstudio.configs.method_configs import all_methods

    monkeypatch.setitem(all_methods, config.method_name, make_vqff_lerf_method("default").config)
    config_path = config.get_base_dir() / "config.yml"
    loaded = load_run(config_path, expect_model=VQFFLerfModelConfig).model
    assert isinstance(loaded, VQFFLerfModel) and not loaded.training
    assert loaded.feature_encoder_spec("clip") is None  # trained on foreign features without a spec
    camera = downscaled(trainer.pipeline.datamanager.train_dataset.cameras, 1, 0.25)
    torch.testing.assert_close(
        loaded.render_feature_scales(camera, [0.0, 1.0]),
        trainer.pipeline.model.render_feature_scales(camera, [0.0, 1.0]),
    )

    # The run moved elsewhere (its recorded output directory gone) loads from next to its config.yml.
    import yaml

    moved = tmp_path / "moved" / config.experiment_name / config.method_name / config.timestamp
    shutil.copytree(config.get_base_dir(), moved)
    moved_config = yaml.load((moved / "config.yml").read_text(), Loader=yaml.Loader)
    moved_config.output_dir = tmp_path / "gone"
    (moved / "config.yml").write_text(yaml.dump(moved_config))
    assert isinstance(load_run(moved / "config.yml", expect_model=VQFFLerfModelConfig).model, VQFFLerfModel)

    # Errors: a missing config file, and a run without checkpoint files.
    with pytest.raises(FileNotFoundError, match="config file .* not found"):
        load_run(tmp_path / "nowhere" / "config.yml")
    for ckpt in (moved / "nerfstudio_models").glob("*.ckpt"):
        ckpt.unlink()
    with pytest.raises(FileNotFoundError, match=r"no checkpoint file \(step-\*\.ckpt\) in .*moved"):
        load_run(moved / "config.yml")


# ----------------------------------------------------------------------------------------------------------------------
# Multi-scale rendering and errors (untrained tiny models: fast)
# ----------------------------------------------------------------------------------------------------------------------


def test_render_feature_scales_equals_naive_per_scale_rendering():
    model = tiny_model(teacher_clip_dim=16, teacher_dino_dim=8)
    camera = make_camera()
    scales = [0.0, 0.3, 1.5]
    model.train()
    out = model.render_feature_scales(camera, scales)
    assert model.training  # restored
    assert out.shape == (3, 18, 24, 16)
    torch.testing.assert_close(out.norm(dim=-1), torch.ones(3, 18, 24))
    torch.testing.assert_close(out, model.render_feature_scales_naive(camera, scales))
    assert not torch.allclose(out[0], out[2])  # the scale conditions the head
    # Chunking does not change the result.
    model.config.eval_num_rays_per_chunk = 100
    torch.testing.assert_close(model.render_feature_scales(camera, scales), out)
    half = model.render_feature_scales(camera, scales, dtype=torch.float16)
    assert half.dtype == torch.float16
    dino = model.render_feature_scales(camera, scales, feature="dino")
    assert dino.shape == (1, 18, 24, 8)
    assert model.export_feature_sets() == {"clip": None, "dino": [0.0]}  # the exporter's view of the model
    # The per-chunk "clip" output of a normal render equals the export path at the same scale.
    model.eval()
    outputs = model.get_outputs_for_camera(camera)
    assert outputs["clip"].shape == (18, 24, 16) and outputs["dino"].shape == (18, 24, 8)
    torch.testing.assert_close(outputs["clip"], model.render_feature_scales(camera, [0.75])[0])
    # The export's one-pass render of every set and the RGB equals the separate renders.
    model.train()
    maps, rgb, depth = model.render_feature_sets(camera, {"clip": scales, "dino": [0.0]}, rgb=True, depth=True)
    assert model.training
    torch.testing.assert_close(maps["clip"], out)
    torch.testing.assert_close(maps["dino"], dino)
    torch.testing.assert_close(rgb, outputs["rgb"])
    # The depth of the same pass is nerfacto's expected depth (along the unit rays).
    torch.testing.assert_close(depth, outputs["expected_depth"][..., 0])
    without = model.render_feature_sets(camera, {"dino": []})
    assert without.rgb is None and without.depth is None


@pytest.mark.parametrize("predict_normals", [False, True])
def test_eval_outputs_are_nerfactos_without_a_second_density_pass(predict_normals, monkeypatch):
    """Outside training vqff-lerf renders nerfacto's outputs itself (nerfacto keeps no samples in eval), so the
    language field reuses nerfacto's samples: every nerfacto output must stay the same, and density runs once."""
    from nerfstudio.models.nerfacto import NerfactoModel

    model = tiny_model(predict_normals=predict_normals)
    model.eval()
    bundle = model.collider(make_camera().generate_rays(camera_indices=0, keep_shape=False)[:64])
    with torch.no_grad():
        expected = NerfactoModel.get_outputs(model, bundle)
        calls = []
        density = model.field.get_density
        monkeypatch.setattr(model.field, "get_density", lambda *a, **k: calls.append(1) or density(*a, **k))
        outputs = model.get_outputs(bundle)
    assert len(calls) == 1  # nerfacto's field pass only (before: a second one for the language field)
    assert set(expected) <= set(outputs) and {"clip", "dino"} <= set(outputs)
    for key, value in expected.items():
        torch.testing.assert_close(outputs[key], value, msg=key)
    # The language maps are those of the export path at the eval scale.
    model.config.eval_num_rays_per_chunk = 1 << 12
    full = model.get_outputs_for_camera(make_camera())
    torch.testing.assert_close(full["clip"], model.render_feature_scales(make_camera(), [0.75])[0])


@pytest.mark.gpu
@pytest.mark.parametrize("precision", ["float16", "bfloat16"])
def test_autocast_heads_match_float32_heads_on_cuda(precision):
    model = tiny_model(teacher_clip_dim=16, teacher_dino_dim=8).to("cuda")
    camera = make_camera().to("cuda")
    scales = [0.0, 0.7, 1.5]
    model.config.feature_heads_autocast = "off"
    reference = model.render_feature_scales(camera, scales)
    reference_dino = model.render_feature_scales(camera, scales, feature="dino")
    model.config.feature_heads_autocast = precision
    out = model.render_feature_scales(camera, scales)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out.norm(dim=-1), torch.ones_like(out[..., 0]))
    assert F.cosine_similarity(out, reference, dim=-1).min() > 0.999
    dino = model.render_feature_scales(camera, scales, feature="dino")
    torch.testing.assert_close(dino, reference_dino, atol=0.05, rtol=0.05)


def test_render_errors_are_clear():
    model = tiny_model(teacher_dino_dim=0)
    camera = make_camera()
    assert model.export_feature_sets() == {"clip": None}
    with pytest.raises(ValueError, match="scales is empty"):
        model.render_feature_scales(camera, [])
    with pytest.raises(ValueError, match="unknown feature 'sam'"):
        model.render_feature_scales(camera, [0.0], feature="sam")
    with pytest.raises(ValueError, match="no DINO head"):
        model.render_feature_scales(camera, [0.0], feature="dino")
    with pytest.raises(ValueError, match="one camera at a time"):
        from nerfstudio.cameras.cameras import Cameras

        two = Cameras(
            camera_to_worlds=camera.camera_to_worlds.repeat(2, 1, 1),
            fx=20.0,
            fy=20.0,
            cx=12.0,
            cy=9.0,
            width=24,
            height=18,
        )
        model.render_feature_scales(two, [0.0])
    with pytest.raises(ValueError, match="unknown feature 'sam'"):
        model.feature_encoder_spec("sam")
    with pytest.raises(ValueError, match="no feature set to render"):
        model.render_feature_sets(camera, {})
    with pytest.raises(ValueError, match="unknown feature 'sam'"):
        model.render_feature_sets(camera, {"clip": [0.0], "sam": [0.0]})
    model.config.feature_heads_autocast = "fp8"
    with pytest.raises(ValueError, match="feature_heads_autocast must be off, float16 or bfloat16, got 'fp8'"):
        model.render_feature_scales(camera, [0.0])


def test_feature_dimension_mismatches_are_clear_errors():
    with pytest.raises(ValueError, match="clip-dim is 32 but the teacher features have dimension 16"):
        tiny_model(teacher_clip_dim=16, clip_dim=32)
    with pytest.raises(ValueError, match="needs its teacher features' dimension"):
        from nerfstudio.data.scene_box import SceneBox

        box = SceneBox(torch.tensor([[-1.0] * 3, [1.0] * 3]))
        VQFFLerfModelConfig(**TINY_MODEL).setup(scene_box=box, num_train_data=2, metadata={}, device="cpu")
    # A checkpoint of a field with other dimensions: the teacher description in it says so before shapes clash.
    source, target = tiny_model(teacher_clip_dim=16), tiny_model(teacher_clip_dim=24)
    with pytest.raises(ValueError, match="checkpoint's language field has clip_dim=16, but this model was built"):
        target.load_state_dict(source.state_dict())


def test_lpips_is_built_lazily_and_offline_failure_is_nan(monkeypatch):
    import torchmetrics.image.lpip as lpip_module

    calls = []

    def offline(**kwargs):
        calls.append(kwargs)
        raise OSError("no network")

    monkeypatch.setattr(lpip_module, "LearnedPerceptualImagePatchSimilarity", offline)
    model = tiny_model()
    assert not calls and not any("lpips" in name for name in model.state_dict())
    images = torch.rand(1, 3, 16, 16)
    assert torch.isnan(model.lpips(images, images)) and len(calls) == 1
    assert torch.isnan(model.lpips(images, images)) and len(calls) == 1  # tried once, warned once
