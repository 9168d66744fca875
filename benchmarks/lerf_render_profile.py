"""Profile of vqff-lerf's export render (issues 19, 25): where the time of the 30-scale CLIP + DINO + RGB render goes,
for the baseline (reference path, torch hash grids), the new default on CUDA (fused path: the heads' exact rewrite,
Triton hash grids) and the steps between, and the quality guard of the fast maps.

For one trained run (``--load-config``), the export's feature sets (``model.export_feature_sets()``) and RGB through
``render_feature_sets`` on the export's views (the training split), in one process; everything goes to one JSON
(``--output``), rewritten after each step so that a run stopped by its time limit keeps what it measured:

  * timing: ms per view (best of ``--repeats``) and peak GPU memory of every path in PATHS;
  * stages: the baseline's and the fused path's renders with every stage synchronized and timed (proposal sampling,
    nerfacto field, language hash grids, CLIP head / composite, DINO head; the rest is "other"). Synchronizing
    serializes the GPU, so the stages sum to more than the timed render;
  * profile: ``torch.profiler`` of one render of each of "baseline", "fused" and "fused_all_layers" (the default)
    in ``--paths``: the top ops by GPU (self) time, and GPU busy time vs wall time (a host-bound render shows a
    gap); the tables also go to ``--profile-table``;
  * guard: on ``--views`` views spread over the split, min and mean cosine over every pixel (CLIP at every scale;
    DINO) of the fused maps and of the baseline's vs the float32 reference render (torch hash grids, float32 heads);
    issue 25's bar: min >= 0.9999 and mean >= 0.99999.

    python benchmarks/lerf_render_profile.py --load-config <run>/config.yml --output out/lerf_render_profile.json
"""

from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict
from pathlib import Path

import torch
import torch.nn.functional as F

# name -> (feature_render_path, heads autocast, kernel_backend, tolerance, feature_head_kernel_layers); the names are
# kept from earlier sessions' JSON: "fused" is the layered head, "fused_all_layers" the default since session 16.
PATHS = {
    "baseline": ("reference", "float16", "torch", 0.0, "last"),
    "reference_triton": ("reference", "float16", "triton", 0.0, "last"),
    "fused_torch": ("fused", "float16", "torch", 0.0, "last"),
    "fused": ("fused", "float16", "triton", 0.0, "last"),
    "fused_all_layers": ("fused", "float16", "triton", 0.0, "all"),
    "fused_partial": ("fused", "float16", "triton", 0.005, "last"),
    "fused_all_layers_partial": ("fused", "float16", "triton", 0.005, "all"),
    "fused_tolerance_0.02": ("fused", "float16", "triton", 0.02, "last"),
    "fused_bfloat16": ("fused", "bfloat16", "triton", 0.0, "last"),
    "reference_float32": ("reference", "off", "torch", 0.0, "last"),
}
GUARD_MIN, GUARD_MEAN = 0.9999, 0.99999


def sync() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def configure(model, name: str) -> None:
    path, precision, backend, tolerance, layers = PATHS[name]
    model.config.feature_render_path = path
    model.config.feature_heads_autocast = precision
    model.config.feature_render_tolerance = tolerance
    model.config.feature_head_kernel_layers = layers
    model.set_kernel_backend(backend)


def render(model, camera, sets):
    sync()
    t = time.perf_counter()
    maps, rgb, _ = model.render_feature_sets(camera, sets, rgb=True)
    sync()
    return maps, time.perf_counter() - t


def cosines(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cosine between the maps' vectors, every pixel and scale (two zero vectors agree)."""
    cosine = F.cosine_similarity(a.double(), b.double(), dim=-1)
    both_zero = (a.norm(dim=-1) == 0) & (b.norm(dim=-1) == 0)
    return torch.where(both_zero, torch.ones_like(cosine), cosine)


class StageTimer:
    """Wraps the render's stages (instance attributes shadow the methods) with synchronized timers."""

    def __init__(self, model) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        field = model.language_field
        self._targets = [
            (model.proposal_sampler, "forward", "proposal_sampling"),
            (model.field, "forward", "nerfacto_field"),
            (field, "encode", "language_hash_grids"),
            (field, "clip", "clip_head_reference"),
            (field, "clip_composite", "clip_composite_fused"),
            (field, "dino", "dino_head"),
            (field, "dino_composite", "dino_composite_fused"),
        ]

    def __enter__(self) -> StageTimer:
        for obj, attr, name in self._targets:
            inner = getattr(obj, attr)

            def timed(*args, _inner=inner, _name=name, **kwargs):
                sync()
                t = time.perf_counter()
                out = _inner(*args, **kwargs)
                sync()
                self.seconds[_name] += time.perf_counter() - t
                self.calls[_name] += 1
                return out

            setattr(obj, attr, timed)
        return self

    def __exit__(self, *exc) -> None:
        for obj, attr, _ in self._targets:
            delattr(obj, attr)  # the class's method again

    def report(self, total_s: float) -> dict:
        ms = {k: 1e3 * v for k, v in self.seconds.items()}
        ms["other"] = 1e3 * total_s - sum(ms.values())
        return {"total_ms": 1e3 * total_s, "stages_ms": ms, "calls": dict(self.calls)}


def profile_render(model, camera, sets, table_rows: int, stacks: int = 0) -> tuple[dict, str]:
    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if torch.cuda.is_available() else [])
    sync()
    with profile(activities=activities, with_stack=stacks > 0) as prof:
        _, wall = render(model, camera, sets)
    averages = prof.key_averages()

    def device_self(e) -> float:
        return float(getattr(e, "self_device_time_total", getattr(e, "self_cuda_time_total", 0.0)))

    rows = sorted(averages, key=device_self, reverse=True)
    busy_us = sum(device_self(e) for e in averages)
    top = [
        {
            "op": e.key,
            "calls": int(e.count),
            "self_gpu_ms": device_self(e) / 1e3,
            "self_gpu_fraction": device_self(e) / max(busy_us, 1e-9),
            "cpu_total_ms": float(e.cpu_time_total) / 1e3,
        }
        for e in rows[:table_rows]
    ]
    sort_by = "self_cuda_time_total" if torch.cuda.is_available() else "self_cpu_time_total"
    table = averages.table(sort_by=sort_by, row_limit=table_rows, max_name_column_width=60)
    if stacks > 0:
        by_site = prof.key_averages(group_by_stack_n=stacks)
        table += "\n\n== by call site ==\n" + by_site.table(
            sort_by=sort_by, row_limit=table_rows, max_name_column_width=60, max_src_column_width=100
        )
    return {"wall_ms_profiled": 1e3 * wall, "gpu_busy_ms": busy_us / 1e3, "top_ops": top}, table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--load-config", type=Path, required=True)
    parser.add_argument("--output", type=Path, required=True)
    parser.add_argument("--profile-table", type=Path, default=None, help="the profiler tables (text)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--views", type=int, default=8, help="views of the quality guard, spread over the split")
    parser.add_argument("--top", type=int, default=25, help="rows of the profile tables")
    parser.add_argument(
        "--profile-stacks",
        type=int,
        default=0,
        help="also tabulate the profiled ops by their Python call site (this many innermost frames): which line of "
        "the render launched them",
    )
    parser.add_argument("--downscale", type=float, default=1.0, help="render at 1/N of the dataset resolution")
    parser.add_argument("--skip", nargs="*", default=[], choices=["timing", "stages", "profile", "guard"])
    parser.add_argument("--paths", nargs="*", default=list(PATHS), choices=list(PATHS), help="paths timed")
    parser.add_argument(
        "--sequence",
        type=int,
        default=0,
        help="also render this many distinct views back to back per path, without RGB, each timed (what the export "
        "does, vs the best of --repeats on one view)",
    )
    parser.add_argument(
        "--sequence-chunks",
        type=int,
        nargs="*",
        default=[],
        help="rays per chunk (eval_num_rays_per_chunk) to run the sequence with, besides the run's own",
    )
    args = parser.parse_args()

    from vqff_ns.models.lerf import VQFFLerfModelConfig
    from vqff_ns.runs import load_run

    run = load_run(args.load_config, expect_model=VQFFLerfModelConfig)
    model = run.model
    cameras = run.pipeline.datamanager.train_dataparser_outputs.cameras
    cameras = cameras[torch.arange(len(cameras))]  # a copy: rescaling must not touch the datamanager's
    cameras.rescale_output_resolution(1.0 / args.downscale)
    device = model.device
    sets = {
        name: (model.default_feature_scales() if s is None else s) for name, s in model.export_feature_sets().items()
    }
    camera = cameras[0:1].to(device)
    report: dict = {
        "device": torch.cuda.get_device_name() if torch.cuda.is_available() else "cpu",
        "torch": torch.__version__,
        "load_config": str(args.load_config),
        "step": run.step,
        "implementation": model.config.implementation,
        "resolution": [int(camera.height[0, 0]), int(camera.width[0, 0])],
        "feature_sets": {k: len(v) for k, v in sets.items()},
        "rays_per_chunk": model.config.eval_num_rays_per_chunk,
        "num_language_samples": model.config.num_language_samples,
        "feature_head_rows_per_pass": model.config.feature_head_rows_per_pass,
        "paths": {
            k: dict(
                zip(("feature_render_path", "heads", "kernel_backend", "tolerance", "kernel_layers"), v, strict=True)
            )
            for k, v in PATHS.items()
        },
    }
    tables: list[str] = []

    def write() -> None:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps(report, indent=2))
        if args.profile_table is not None and tables:
            args.profile_table.write_text("\n\n".join(tables))

    write()
    if "timing" not in args.skip:
        report["timing"] = {}
        for name in args.paths:
            configure(model, name)
            render(model, camera, sets)  # warm up (Triton compiles on first use)
            if torch.cuda.is_available():
                torch.cuda.reset_peak_memory_stats()
            times = [render(model, camera, sets)[1] for _ in range(args.repeats)]
            report["timing"][name] = {
                "ms_per_view": 1e3 * min(times),
                "ms_all": [1e3 * t for t in times],
                "peak_gpu_mb": torch.cuda.max_memory_allocated() / 2**20 if torch.cuda.is_available() else None,
                "render_stats": dict(model.feature_render_stats),
            }
            write()
        t = report["timing"]
        for name in t.copy():
            if name != "baseline" and "baseline" in t:
                t[f"speedup_{name}_vs_baseline"] = t["baseline"]["ms_per_view"] / t[name]["ms_per_view"]
        write()
    if args.sequence > 0:
        report["sequence"] = {}
        # Each path as it is and, for the exact fused paths, ":copied": the CLIP maps rendered into new tensors
        # and copied into the view's map after (the composite's `out` dropped; the rest of the render the same).
        own_chunk = model.config.eval_num_rays_per_chunk
        in_place = [n for n in args.paths if PATHS[n][0] == "fused" and PATHS[n][3] == 0.0]
        variants = [(n, False, own_chunk) for n in args.paths] + [(n, True, own_chunk) for n in in_place]
        variants += [(n, False, k) for n in args.paths for k in args.sequence_chunks if k != own_chunk]
        for name, copied, chunk in variants:
            configure(model, name)
            model.config.eval_num_rays_per_chunk = chunk
            if copied:
                model._render_language_fused = lambda *a, _inner=model._render_language_fused, **k: _inner(
                    *a, **{**k, "out": None}
                )
            times = []
            for i in range(args.sequence):
                cam = cameras[i % len(cameras) : i % len(cameras) + 1].to(device)
                sync()
                t = time.perf_counter()
                model.render_feature_sets(cam, sets)
                sync()
                times.append(time.perf_counter() - t)
            if copied:
                del model._render_language_fused  # the class's method again
            model.config.eval_num_rays_per_chunk = own_chunk
            ms = sorted(1e3 * t for t in times[1:] or times)  # the first view may still compile
            key = name + (":copied" if copied else "") + ("" if chunk == own_chunk else f":chunk_{chunk}")
            report["sequence"][key] = {
                "views": args.sequence,
                "rays_per_chunk": chunk,
                "ms_each": [1e3 * t for t in times],
                "ms_median": ms[len(ms) // 2],
                "ms_mean": sum(ms) / len(ms),
                "ms_min": ms[0],
            }
            write()
    if "stages" not in args.skip:
        report["stages"] = {}
        for name in (n for n in ("baseline", "fused", "fused_all_layers", "fused_partial") if n in args.paths):
            configure(model, name)
            with StageTimer(model) as timer:
                _, total = render(model, camera, sets)
            report["stages"][name] = timer.report(total)
            write()
    if "profile" not in args.skip:
        report["profile"] = {}
        for name in (n for n in ("baseline", "fused", "fused_all_layers") if n in args.paths):
            configure(model, name)
            render(model, camera, sets)
            report["profile"][name], table = profile_render(model, camera, sets, args.top, args.profile_stacks)
            tables.append(f"== {name} (top {args.top} ops by self GPU time) ==\n{table}")
            write()
    if "guard" not in args.skip:
        n = len(cameras)
        views = sorted({round(i * (n - 1) / max(args.views - 1, 1)) for i in range(args.views)})
        compared = tuple(
            n
            for n in ("fused", "fused_all_layers", "fused_partial", "fused_all_layers_partial", "fused_tolerance_0.02")
            if n in args.paths
        )
        guard: dict = {"views": views, "bar": {"min": GUARD_MIN, "mean": GUARD_MEAN}, "per_view": []}
        sums: dict = {}
        for i in views:
            cam = cameras[i : i + 1].to(device)
            configure(model, "reference_float32")
            ref, _ = render(model, cam, sets)
            row: dict = {"view": i}
            for who in compared:
                configure(model, who)
                maps, _ = render(model, cam, sets)
                for k in ref:
                    c = cosines(maps[k], ref[k])
                    row[f"min_cosine_{k}_{who}"] = float(c.min())
                    row[f"mean_cosine_{k}_{who}"] = float(c.mean())
                    total, count = sums.get((k, who), (0.0, 0))
                    sums[(k, who)] = (total + float(c.sum()), count + c.numel())
            guard["per_view"].append(row)
            for k in ref:
                for who in compared:
                    guard[f"min_cosine_{k}_{who}"] = min(r[f"min_cosine_{k}_{who}"] for r in guard["per_view"])
                    guard[f"mean_cosine_{k}_{who}"] = sums[(k, who)][0] / sums[(k, who)][1]
            guard["passed"] = {
                who: all(
                    guard[f"min_cosine_{k}_{who}"] >= GUARD_MIN and guard[f"mean_cosine_{k}_{who}"] >= GUARD_MEAN
                    for k in ref
                )
                for who in compared
            }
            report["guard"] = guard
            write()
    configure(model, "fused")
    write()
    summary = {k: report[k] for k in ("device",) if k in report}
    summary["ms_per_view"] = {k: v["ms_per_view"] for k, v in report.get("timing", {}).items() if isinstance(v, dict)}
    summary["guard_passed"] = report.get("guard", {}).get("passed")
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
