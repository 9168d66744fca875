"""vqff-lerf benchmark on the synthetic scene: training speed, memory, fidelity, and multi-scale rendering for export.

Trains vqff-lerf on the scene's ground-truth multi-scale features (precomputed teacher) and reports (JSON to
--output, a Markdown summary to stdout):

  * training: iterations/s (median iteration and overall, setup excluded), peak GPU memory;
  * fidelity: mean cosine of rendered vs ground-truth features on held-out views, per stored scale, next to
    chance (the same renders against the ground truth with shuffled pixels);
  * export rendering: ms per frame for 30 scales (``model.default_feature_scales()``) with the amortized
    ``render_feature_scales`` (density and hash grids once, the CLIP head per scale) vs one full render per scale
    (``render_feature_scales_naive``), their speedup, and the largest difference between the two.

    python benchmarks/lerf_benchmark.py --preset tiny --device cpu --output bench_out/lerf_tiny.json
    python benchmarks/lerf_benchmark.py --preset gpu --device cuda --output bench_out/lerf_gpu.json

The scene is written to --scene-dir (reused when it exists with the same settings). Nothing is downloaded: the
teacher is the scene's ground truth, DINO (when on) a random-init ViT.
"""

from __future__ import annotations

import argparse
import collections
import json
import platform
import statistics
import sys
import time
import traceback
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from vqff_ns.recipes.training import TINY_LERF_MODEL, tiny_cpu_trainer
from vqff_ns.synthetic import SyntheticScene, SyntheticSceneConfig

# Small nerfacto + language field for a CPU check of the script (a few minutes on 2 cores).
TINY_MODEL = {**TINY_LERF_MODEL, "eval_num_rays_per_chunk": 4096}

PRESETS = {
    # CPU check of the script: the CI-sized scene, tiny model.
    "tiny": dict(
        scene=dict(num_frames=12, image_height=96, image_width=128, num_scales=4, feature_dim=64),
        model=TINY_MODEL,
        iterations=100,
        rays=512,
        dino=False,
        repeats=1,
    ),
    # GPU run: LERF's model settings (vqff-lerf default), 512-d features at 8 scales on 60-by-80 maps of
    # 240x320 images, a random ViT-S/8 as DINO teacher.
    "gpu": dict(
        scene=dict(
            num_frames=60,
            image_height=240,
            image_width=320,
            feature_downscale=4,
            num_scales=8,
            feature_dim=512,
            noise_std=0.4 / 512**0.5,
        ),
        model=dict(eval_num_rays_per_chunk=1 << 15),
        iterations=1000,
        rays=4096,
        dino=True,
        repeats=3,
    ),
}
# The export timing run when device time is short: the gpu preset on 24 frames (export timings per frame do not
# depend on how long the field trained; its fidelity does, so report that from "gpu").
PRESETS["gpu-export"] = {**PRESETS["gpu"], "scene": {**PRESETS["gpu"]["scene"], "num_frames": 24}, "repeats": 2}


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def write_scene(scene_dir: Path, scene_config: dict) -> Path:
    """Writes the scene (with ground-truth features) unless ``scene_dir`` already holds one with these settings."""
    marker = scene_dir / "benchmark_scene.json"
    if marker.is_file() and json.loads(marker.read_text()) == scene_config:
        return scene_dir
    t = time.perf_counter()
    SyntheticScene(SyntheticSceneConfig(**scene_config)).write(scene_dir, write_features=True)
    marker.write_text(json.dumps(scene_config))
    print(f"wrote the scene to {scene_dir} in {time.perf_counter() - t:.1f} s", file=sys.stderr)
    return scene_dir


def trainer_config(args, preset: dict, scene_dir: Path, output_dir: Path):
    from vqff_ns.configs.methods import make_vqff_lerf_method
    from vqff_ns.encoders import DINOEncoderConfig

    iterations = args.iterations or preset["iterations"]
    config = tiny_cpu_trainer(make_vqff_lerf_method("default").config, scene_dir, output_dir, iterations, args.device)
    datamanager = config.pipeline.datamanager
    datamanager.train_num_rays_per_batch = args.rays or preset["rays"]
    datamanager.teacher = "precomputed"
    datamanager.cache_dir = output_dir / "cache"
    datamanager.use_dino = preset["dino"] if args.dino is None else args.dino
    datamanager.dino = DINOEncoderConfig(model_name="vit_small_patch8_224_dino", pretrained=False)
    for key, value in preset["model"].items():
        setattr(config.pipeline.model, key, value)
    config.pipeline.model.camera_optimizer.mode = "off"  # exact synthetic poses
    config.pipeline.model.kernel_backend = args.kernel_backend
    return config


class TimeBudgetReached(Exception):
    """Raised by :class:`IterationTimer` before an iteration that would start past the time budget."""

    def __init__(self, step: int) -> None:
        super().__init__(f"time budget reached before step {step}")
        self.step = step


class IterationTimer:
    """Wraps ``trainer.train_iteration`` to time every iteration (synchronized on CUDA).

    With ``budget_s``, training stops (:class:`TimeBudgetReached`) once that many seconds of iterations have run.
    """

    def __init__(self, trainer, device: str, budget_s: float | None = None) -> None:
        self.durations: list[float] = []
        inner = trainer.train_iteration

        def timed(step: int):
            if budget_s is not None and sum(self.durations) >= budget_s:
                raise TimeBudgetReached(step)
            sync(device)
            t = time.perf_counter()
            out = inner(step)
            sync(device)
            self.durations.append(time.perf_counter() - t)
            return out

        trainer.train_iteration = timed


def held_out_fidelity(model, datamanager, scene_dir: Path, downscale: int) -> dict:
    """Cosine of rendered vs ground-truth features on the eval split, per stored scale, and chance."""
    scales = json.loads((scene_dir / "scene.json").read_text())["scales"]
    dataset = datamanager.eval_dataset
    generator = torch.Generator().manual_seed(0)
    per_scale, chance = [], []
    for i in range(len(dataset)):
        camera = dataset.cameras[i : i + 1]
        if downscale > 1:
            camera.rescale_output_resolution(1.0 / downscale)
        rendered = model.render_feature_scales(camera.to(model.device), scales).float().cpu()
        gt = np.load(scene_dir / "features" / f"{Path(dataset.image_filenames[i]).stem}.npy").astype(np.float32)
        gt = F.normalize(torch.from_numpy(gt), dim=-1)
        if gt.shape != rendered.shape:
            raise RuntimeError(f"rendered {tuple(rendered.shape)} vs ground truth {tuple(gt.shape)}")
        per_scale.append(F.cosine_similarity(rendered, gt, dim=-1).mean(dim=(1, 2)))
        m, h, w, d = gt.shape
        shuffled = gt.reshape(m, h * w, d)[:, torch.randperm(h * w, generator=generator)].view_as(gt)
        chance.append(F.cosine_similarity(rendered, shuffled, dim=-1).mean().item())
    per_scale_mean = torch.stack(per_scale).mean(dim=0)
    return {
        "views": len(dataset),
        "scales": scales,
        "cosine_per_scale": per_scale_mean.tolist(),
        "cosine_mean": float(per_scale_mean.mean()),
        "chance_mean": float(np.mean(chance)),
    }


def time_rendering(model, camera, scales: list[float], device: str, repeats: int, naive: bool = True) -> dict:
    """ms per frame for ``scales``: amortized (the model's head precision, and float32 heads when that differs) vs
    one render per scale; their largest differences and peak memory."""
    camera = camera.to(model.device)
    precision = model.config.feature_heads_autocast if device.startswith("cuda") else "off"

    def float32_heads(camera, scales):
        model.config.feature_heads_autocast = "off"
        try:
            return model.render_feature_scales(camera, scales)
        finally:
            model.config.feature_heads_autocast = precision

    modes = [("amortized", model.render_feature_scales)]
    if precision != "off":
        modes.append(("amortized_float32", float32_heads))
    if naive:
        modes.append(("naive", model.render_feature_scales_naive))
    results = {"head_precision": precision}
    outputs = {}
    for name, render in modes:
        render(camera, scales[:2])  # warm up
        if device.startswith("cuda"):
            torch.cuda.reset_peak_memory_stats()
        times = []
        for _ in range(repeats):
            sync(device)
            t = time.perf_counter()
            out = render(camera, scales)
            sync(device)
            times.append(time.perf_counter() - t)
        outputs[name] = out
        results[f"{name}_ms_per_frame"] = 1e3 * min(times)
        if device.startswith("cuda"):
            results[f"{name}_peak_gpu_mb"] = torch.cuda.max_memory_allocated() / 2**20
    for name in outputs:
        if name != "amortized":
            results[f"speedup_vs_{name}"] = results[f"{name}_ms_per_frame"] / results["amortized_ms_per_frame"]
            results[f"max_abs_diff_vs_{name}"] = float((outputs["amortized"] - outputs[name]).abs().max())
            cosine = torch.nn.functional.cosine_similarity(outputs["amortized"].float(), outputs[name].float(), dim=-1)
            results[f"min_cosine_vs_{name}"] = float(cosine.min())
    results["feature_render_path"] = model.config.feature_render_path
    results["render_stats"] = dict(getattr(model, "feature_render_stats", {}))  # of the last render
    results["num_scales"] = len(scales)
    results["resolution"] = [int(camera.height[0, 0]), int(camera.width[0, 0])]
    results["rays_per_chunk"] = model.config.eval_num_rays_per_chunk
    return results


class ProfileWindow:
    """Wraps ``trainer.train_iteration`` to run ``steps`` iterations, from the ``start``-th call on, under
    torch.profiler; :meth:`report` gives the top ops by self GPU time and the window's GPU-busy fraction (issue 25:
    where training's time goes)."""

    def __init__(self, trainer, start: int, steps: int) -> None:
        from torch.profiler import ProfilerActivity, profile

        activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if torch.cuda.is_available() else [])
        self.profiler = profile(activities=activities)
        self.start, self.steps, self.calls, self.wall_s = start, steps, 0, 0.0
        inner = trainer.train_iteration

        def profiled(step: int):
            self.calls += 1
            if self.calls == self.start:
                sync("cuda" if torch.cuda.is_available() else "cpu")
                self.profiler.__enter__()
                self._t = time.perf_counter()
            out = inner(step)
            if self.calls == self.start + self.steps - 1:
                sync("cuda" if torch.cuda.is_available() else "cpu")
                self.wall_s = time.perf_counter() - self._t
                self.profiler.__exit__(None, None, None)
            return out

        trainer.train_iteration = profiled

    def report(self, table_path: Path | None) -> dict:
        if self.wall_s == 0.0:
            return {"error": "training stopped before the profiled window ended"}
        events = self.profiler.key_averages()
        key = "self_device_time_total" if torch.cuda.is_available() else "self_cpu_time_total"
        if table_path is not None:
            table_path.write_text(
                events.table(sort_by=key, row_limit=40) + "\n\n" + events.table(sort_by="cpu_time_total", row_limit=25)
            )
        busy = sum(getattr(e, key) for e in events if e.device_type.name == "CUDA") / 1e3
        top = sorted(events, key=lambda e: getattr(e, key), reverse=True)[:15]
        return {
            "iterations": self.steps,
            "wall_ms_per_iteration": 1e3 * self.wall_s / self.steps,
            "gpu_kernel_ms_per_iteration": busy / self.steps,
            "top_ops": [
                {
                    "op": e.key,
                    "calls_per_iteration": e.count / self.steps,
                    "ms_per_iteration": getattr(e, key) / 1e3 / self.steps,
                }
                for e in top
            ],
        }


class SyncWindow:
    """Wraps ``trainer.train_iteration`` to run ``steps`` iterations, from the ``start``-th call on, under torch's
    CUDA sync debug mode; :meth:`report` counts the host-device synchronizations per iteration by the Python stack
    that made them (issue 25: training is host-bound, and every sync drains the launch queue). Warnings raised in the
    backward pass's threads reach Python at ``.backward()``: those are counted under that call."""

    def __init__(self, trainer, start: int, steps: int) -> None:
        self.start, self.steps, self.calls = start, steps, 0
        self.stacks: collections.Counter = collections.Counter()
        inner = trainer.train_iteration

        def watched(step: int):
            self.calls += 1
            if not self.start <= self.calls < self.start + self.steps:
                return inner(step)
            with warnings.catch_warnings():
                warnings.simplefilter("always")
                warnings.showwarning = self._record
                torch.cuda.set_sync_debug_mode("warn")
                try:
                    return inner(step)
                finally:
                    torch.cuda.set_sync_debug_mode("default")

        trainer.train_iteration = watched

    def _record(self, message, category, filename, lineno, file=None, line=None) -> None:
        if "synchronizing" not in str(message):
            return
        frames = [
            f"{Path(f.filename).name}:{f.lineno} {f.name}"
            for f in traceback.extract_stack()[:-1]
            if ("nerfstudio" in f.filename or "vqff_ns" in f.filename) and "lerf_benchmark" not in f.filename
        ]
        self.stacks[" < ".join(reversed(frames[-4:]))] += 1

    def report(self) -> dict:
        if self.calls < self.start + self.steps - 1:
            return {"error": "training stopped before the sync window ended"}
        return {
            "iterations": self.steps,
            "syncs_per_iteration": sum(self.stacks.values()) / self.steps,
            "by_stack": [
                {"per_iteration": count / self.steps, "stack": stack} for stack, count in self.stacks.most_common(20)
            ],
        }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", choices=sorted(PRESETS), default="tiny")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--iterations", type=int, default=None, help="training iterations (default: the preset's)")
    parser.add_argument(
        "--time-budget-s", type=float, default=None, help="stop training (and save) after this many seconds"
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="torch's seed before the trainer is built (initial weights)"
    )
    parser.add_argument("--rays", type=int, default=None, help="rays per batch (default: the preset's)")
    parser.add_argument("--dino", action=argparse.BooleanOptionalAction, default=None, help="train the DINO head")
    parser.add_argument("--render-downscale", type=int, default=1, help="render timing at 1/N of the image size")
    parser.add_argument("--skip-naive", action="store_true", help="time only the amortized multi-scale render")
    parser.add_argument("--repeats", type=int, default=None, help="timed repeats of each render (best is kept)")
    parser.add_argument("--scene-dir", type=Path, default=Path("bench_out/lerf_scene"))
    parser.add_argument(
        "--scene-only", action="store_true", help="write (or reuse) the preset's scene and stop: no training"
    )
    parser.add_argument("--work-dir", type=Path, default=Path("bench_out/lerf_runs"))
    parser.add_argument("--output", type=Path, default=None)
    parser.add_argument(
        "--kernel-backend",
        choices=["auto", "triton", "torch"],
        default="auto",
        help="the hash grids' kernel (issue 25: training it/s with torch vs Triton)",
    )
    parser.add_argument("--profile-steps", type=int, default=0, help="profile this many iterations (after 30)")
    parser.add_argument("--profile-table", type=Path, default=None, help="write the profiler's tables here")
    parser.add_argument(
        "--sync-steps", type=int, default=0, help="count host-device syncs by stack over this many iterations (CUDA)"
    )
    args = parser.parse_args()
    preset = PRESETS[args.preset]
    device = args.device

    from nerfstudio.engine.trainer import Trainer

    scene_dir = write_scene(args.scene_dir / args.preset, preset["scene"])
    if args.scene_only:
        print(f"the scene is in {scene_dir}")
        return
    config = trainer_config(args, preset, scene_dir, args.work_dir / args.preset)
    config.set_timestamp()
    torch.manual_seed(args.seed)
    t = time.perf_counter()
    trainer = Trainer(config)
    trainer.setup()
    setup_s = time.perf_counter() - t
    config.save_config()  # config.yml next to the checkpoint: the run loads with eval_setup (ns-vqff export)
    window = ProfileWindow(trainer, 30, args.profile_steps) if args.profile_steps > 0 else None
    syncs = SyncWindow(trainer, 15, args.sync_steps) if args.sync_steps > 0 and device.startswith("cuda") else None
    timer = IterationTimer(trainer, device, args.time_budget_s)
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    t = time.perf_counter()
    stopped_by_budget = False
    try:
        trainer.train()
    except TimeBudgetReached as stop:
        stopped_by_budget = True
        print(f"{stop}: saving the checkpoint", file=sys.stderr)
        trainer.save_checkpoint(stop.step - 1)
    train_s = time.perf_counter() - t
    peak_train_mb = torch.cuda.max_memory_allocated() / 2**20 if device.startswith("cuda") else None

    model = trainer.pipeline.model
    datamanager = trainer.pipeline.datamanager
    steady = timer.durations[min(10, len(timer.durations) // 2) :]
    report = {
        "preset": args.preset,
        "seed": args.seed,
        "device": torch.cuda.get_device_name() if device.startswith("cuda") else platform.processor() or "cpu",
        "torch": torch.__version__,
        "implementation": model.config.implementation,
        "kernel_backend": model.config.kernel_backend,
        "scene": preset["scene"],
        "training": {
            "iterations": len(timer.durations),
            "stopped_by_time_budget": stopped_by_budget,
            "rays_per_batch": datamanager.config.train_num_rays_per_batch,
            "dino": datamanager.config.use_dino,
            "setup_s": setup_s,
            "train_s": train_s,
            "iterations_per_s": len(timer.durations) / sum(timer.durations),
            "iterations_per_s_median": 1.0 / statistics.median(steady),
            "peak_gpu_mb": peak_train_mb,
        },
        **({"profile": window.report(args.profile_table)} if window is not None else {}),
        **({"syncs": syncs.report()} if syncs is not None else {}),
        "fidelity_held_out": held_out_fidelity(
            model, datamanager, scene_dir, preset["scene"].get("feature_downscale", 1)
        ),
    }
    camera = datamanager.eval_dataset.cameras[0:1]
    if args.render_downscale > 1:
        camera.rescale_output_resolution(1.0 / args.render_downscale)
    report["render_30_scales"] = time_rendering(
        model, camera, model.default_feature_scales(), device, args.repeats or preset["repeats"], not args.skip_naive
    )

    if args.output is not None:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps(report, indent=2))
    tr, fi, re = report["training"], report["fidelity_held_out"], report["render_30_scales"]
    peak = "n/a" if tr["peak_gpu_mb"] is None else f"{tr['peak_gpu_mb']:.0f} MB"
    print(f"## vqff-lerf benchmark ({args.preset}, {report['device']}, {report['implementation']} hash grids)\n")
    print("| metric | value |\n|---|---|")
    print(f"| training | {tr['iterations']} it x {tr['rays_per_batch']} rays, dino {tr['dino']} |")
    print(f"| iterations/s (overall / median) | {tr['iterations_per_s']:.2f} / {tr['iterations_per_s_median']:.2f} |")
    print(f"| peak GPU memory (training) | {peak} |")
    print(f"| held-out cosine vs GT (mean over {len(fi['scales'])} scales) | {fi['cosine_mean']:.3f} |")
    print(f"| held-out chance (shuffled GT) | {fi['chance_mean']:.3f} |")
    print(f"| cosine per scale | {', '.join(f'{c:.3f}' for c in fi['cosine_per_scale'])} |")
    res = "x".join(map(str, re["resolution"]))
    print(
        f"| render {re['num_scales']} scales at {res}: amortized, {re['head_precision']} heads | "
        f"{re['amortized_ms_per_frame']:.1f} ms/frame |"
    )
    for name, label in (("amortized_float32", "amortized, float32 heads"), ("naive", "one render per scale")):
        if f"{name}_ms_per_frame" in re:
            print(
                f"| render {re['num_scales']} scales at {res}: {label} | {re[f'{name}_ms_per_frame']:.1f} ms/frame "
                f"({re[f'speedup_vs_{name}']:.1f}x slower; min cosine {re[f'min_cosine_vs_{name}']:.4f}) |"
            )


if __name__ == "__main__":
    main()
