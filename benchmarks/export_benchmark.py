"""`ns-vqff export` benchmark: seconds per frame by stage and peak GPU memory, plus query vs render speed.

For each trained run (``--load-config``, one or more: a vqff-lerf and a vqff-langsplat run), in one process:

  * export: the run is loaded with ``eval_setup`` and exported with the ``ns-vqff export`` code path (every
    feature set the model offers: vqff-lerf 30 CLIP scales + DINO, vqff-langsplat 3 levels); seconds per frame
    for each stage (render per feature set, render RGB, superpixels, local, global, write) and peak GPU memory;
  * query: one prompt over all frames with the exported VQ-FF (``QueryEngine``: codebook scoring + table gathers,
    and again with every frame's mask materialized) vs the same relevancy obtained by rendering every frame's
    feature maps from the field at every scale and scoring each pixel (what LERF's viewer does per view); their
    ratio, and how often both choose the same best scale.

The prompt is the scene's first object embedding (``embeddings.npy`` of the synthetic scene when the run's data has
it, else a random unit vector); the negatives are the scene's other embeddings or random unit vectors.

    python benchmarks/export_benchmark.py --load-config outputs/.../config.yml [more configs] --output out.json
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import itertools
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def prompt_vectors(data_dir: Path, dim: int) -> tuple[np.ndarray, np.ndarray, str]:
    """(positive [D], negatives [4, D], where they came from)."""
    path = Path(data_dir) / "embeddings.npy"
    if path.is_file():
        emb = np.load(path).astype(np.float32)
        if emb.shape[1] == dim and emb.shape[0] >= 5:
            return emb[1], emb[[0, 2, 3, 4]], f"{path} rows 1 vs 0,2,3,4"
    rng = np.random.default_rng(0)
    vectors = rng.standard_normal((5, dim)).astype(np.float32)
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    return vectors[0], vectors[1:], "random unit vectors"


def render_relevancy(source, feature_set: str, positive: torch.Tensor, negatives: torch.Tensor, frames=None):
    """Relevancy by rendering every frame (or ``frames`` of them) at every scale: ``query_by_rendering``, the
    package's LERF-style baseline, on the maps the export's source renders (the demo's comparison too).

    Returns (seconds, highest pixel relevancy of each frame at each scale [F, M]); LERF picks the argmax scale.
    """
    from vqff_ns.query.baseline import query_by_rendering

    scales = source.sets[feature_set].scales

    def maps_of(i: int) -> torch.Tensor:
        camera = source.cameras[i : i + 1].to(source.device)
        return source.model.render_feature_scales(camera, scales, feature=feature_set)  # [M, H, W, D]

    answered = query_by_rendering(maps_of, range(source.num_frames if frames is None else frames), positive, negatives)
    return answered.seconds, answered.max_per_scale


def record_render_stats(model, render_path: str | None) -> list[dict] | None:
    """Sets vqff-lerf's render path (``path``, ``path:kernel_backend``, ``path:kernel_backend:tolerance`` or
    ``path:kernel_backend:tolerance:kernel_layers``, e.g. ``fused:triton``, ``fused:triton:0``, ``fused:triton:0.005:all``) and collects ``feature_render_stats`` after every view the export renders
    (None for models without the setting)."""
    if not hasattr(model.config, "feature_render_path"):
        return None
    if render_path is not None:
        path, _, rest = render_path.partition(":")
        backend, _, rest = rest.partition(":")
        tolerance, _, layers = rest.partition(":")
        model.config.feature_render_path = path
        if backend:
            model.set_kernel_backend(backend)
        if tolerance:
            model.config.feature_render_tolerance = float(tolerance)
        if layers:
            model.config.feature_head_kernel_layers = layers
    collected: list[dict] = []
    inner = model.render_feature_sets

    def render_feature_sets(*a, **k):
        out = inner(*a, **k)
        collected.append(dict(model.feature_render_stats))
        return out

    model.render_feature_sets = render_feature_sets
    return collected


def summarize_render_stats(per_view: list[dict]) -> dict:
    """What the export's renders computed, over all its views."""
    if not per_view:
        return {}
    return {
        "views": len(per_view),
        "path": per_view[0]["path"],
        "heads_precision": per_view[0]["heads_precision"],
        "kernel_backend": per_view[0]["kernel_backend"],
        "language_samples": sum(v["language_samples"] for v in per_view),
        **{
            key: sum(v[key] for v in per_view)
            for key in ("clip_head_samples", "clip_rays_every_sample", "clip_rays_rendered_again")
            if key in per_view[0]
        },
    }


def _at_finer_resolution(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two [N, H, W] mask stacks at the larger one's resolution (the other nearest-upsampled)."""
    from vqff_ns.eval.masks import upsample_mask

    if a.shape[1] * a.shape[2] < b.shape[1] * b.shape[2]:
        return np.stack([upsample_mask(m, b.shape[1:]) for m in a]), b
    return a, np.stack([upsample_mask(m, a.shape[1:]) for m in b])


def compare_exports(path_a: Path, path_b: Path, data_dir: Path, device: torch.device) -> dict:
    """Query results of two exports of the same run: for each prompt (the scene's embeddings in turn, the others as
    negatives), the fraction of frames with the same best scale and the IoU of every frame's mask."""
    from vqff_ns.query.masks import QueryEngine, masks_for_frames
    from vqff_ns.vqff import VQFeatureField

    a, b = VQFeatureField.load(path_a), VQFeatureField.load(path_b)
    engine_a, engine_b = QueryEngine(a, device=device), QueryEngine(b, device=device)  # the default (first) set
    dim = int(engine_a.codebook.shape[-1])
    emb_path = Path(data_dir) / "embeddings.npy"
    if emb_path.is_file() and np.load(emb_path).shape[1] == dim:
        emb = np.load(emb_path).astype(np.float32)[:5]
        origin = f"{emb_path} rows 0..{len(emb) - 1}, each against the others"
    else:
        emb = np.random.default_rng(0).standard_normal((5, dim)).astype(np.float32)
        emb /= np.linalg.norm(emb, axis=1, keepdims=True)
        origin = "random unit vectors"
    same, ious, gaps, rel_diff = [], [], [], []
    for p in range(len(emb)):
        negatives = np.delete(emb, p, axis=0)
        ra, rb = engine_a.query(emb[p], negatives), engine_b.query(emb[p], negatives)
        same.append(np.mean(ra.best_scale == rb.best_scale))
        gaps.append(np.mean(np.abs(ra.best_scale - rb.best_scale)))
        rel_diff.append(np.abs(ra.max_relevancy - rb.max_relevancy).max())
        ma, mb = masks_for_frames(ra), masks_for_frames(rb)
        if ma.shape != mb.shape:  # label maps at another resolution (a 'lossless' export): compare at the finer
            ma, mb = _at_finer_resolution(ma, mb)
        inter = (ma & mb).sum(axis=(1, 2))
        union = (ma | mb).sum(axis=(1, 2))
        ious.extend(np.where(union > 0, inter / np.maximum(union, 1), 1.0).tolist())
    return {
        "a": str(path_a),
        "b": str(path_b),
        "prompts": origin,
        "same_best_scale_fraction": float(np.mean(same)),
        "best_scale_index_mean_abs_diff": float(np.mean(gaps)),
        "mask_iou_mean": float(np.mean(ious)),
        "mask_iou_min": float(np.min(ious)),
        "max_relevancy_max_abs_diff": float(np.max(rel_diff)),
    }


def _allocator_counts() -> dict[str, int]:
    """The CUDA caching allocator's event counters (empty without CUDA)."""
    if not torch.cuda.is_available():
        return {}
    stats = torch.cuda.memory_stats()
    keys = ("num_alloc_retries", "num_device_alloc", "num_device_free", "num_sync_all_streams", "num_ooms")
    return {k: int(stats.get(k, 0)) for k in keys}


@contextlib.contextmanager
def timed_calls(owner: type, name: str):
    """Times every call of ``owner.name`` inside the block (benchmark instrumentation, restored after): yields the
    list the durations (seconds) are appended to."""
    original, durations = getattr(owner, name), []

    @functools.wraps(original)
    def timed(*args, **kwargs):
        t = time.perf_counter()
        try:
            return original(*args, **kwargs)
        finally:
            durations.append(time.perf_counter() - t)

    setattr(owner, name, timed)
    try:
        yield durations
    finally:
        setattr(owner, name, original)


def bench_run(
    load_config: Path,
    args,
    on_export: Callable[[dict], None] | None = None,
    render_path: str | None = None,
    preset: str = "paper",
    overlap: bool = True,
    workers: int | None = None,
) -> dict:
    """Export and query figures of one run; ``on_export(report)`` gets the export's figures before the (slower)
    query comparison runs, so that they survive a comparison that runs out of time. ``render_path`` sets
    vqff-lerf's ``feature_render_path`` (None: the run's); ``preset`` is the quantizer preset (``--preset``);
    ``overlap``: ``ExportConfig.overlap_superpixels``; ``workers``: ``ExportConfig.superpixel_workers``."""
    from vqff_ns.export.exporter import ExportConfig, FieldFrameSource, export_pipeline
    from vqff_ns.quantize.shards import VQFFWriter
    from vqff_ns.quantize.stages import QUANTIZER_PRESETS
    from vqff_ns.query.masks import QueryEngine, masks_for_frames
    from vqff_ns.runs import load_run

    t = time.perf_counter()
    run = load_run(load_config)
    pipeline, step = run.pipeline, run.step
    load_s = time.perf_counter() - t
    render_stats = record_render_stats(pipeline.model, render_path)
    suffix = ("" if render_path is None else f"_{render_path.replace(':', '_')}") + (
        "" if preset == "paper" else f"_{preset}"
    )
    suffix += ("" if overlap else "_no_overlap") + ("" if workers is None else f"_{workers}_workers")
    output = Path(args.work_dir) / f"{load_config.parent.parent.name}_{load_config.parent.name}{suffix}.vqff"
    output.parent.mkdir(parents=True, exist_ok=True)
    output.unlink(missing_ok=True)
    quantizer = dataclasses.replace(
        QUANTIZER_PRESETS[preset], batch_size=args.batch_size, device=str(pipeline.model.device)
    )
    if args.codebook_size is not None:
        quantizer.codebook_size = args.codebook_size
    config = ExportConfig(
        load_config=load_config,
        output=output,
        downscale=args.downscale,
        quantizer=quantizer,
        overlap_superpixels=overlap,
        superpixel_workers=workers,
    )
    allocator_before = _allocator_counts()
    with timed_calls(VQFFWriter, "finalize") as assemble_s:  # the file's assembly from the shards, after the batches
        vqff, stats = export_pipeline(pipeline, config, progress=not args.quiet)
    allocator = {k: v - allocator_before.get(k, 0) for k, v in _allocator_counts().items()}
    frames = stats.frames
    source = FieldFrameSource(pipeline, config)  # the export's views and feature sets, for the query comparison
    report: dict = {
        "load_config": str(load_config),
        "method": type(pipeline.model).__name__,
        "step": step,
        "load_s": load_s,
        "frames": frames,
        "resolution": list(vqff.labels.shape[1:]),
        "feature_sets": {
            name: {"scales": len(info.scales), "dim": int(vqff.feature_set(name).codebook.shape[-1])}
            for name, info in source.sets.items()
        },
        "batch_size": quantizer.batch_size,
        "preset": preset,
        "superpixel_image": config.superpixel_image,
        "overlap_superpixels": overlap,
        "superpixel_workers": workers,
        "export_s_per_frame": stats.total_s / frames,
        "stage_s_per_frame": {k: v / frames for k, v in stats.stages.items()},
        "assemble_s_per_frame": sum(assemble_s) / frames,
        # What no stage and not the assembly counts (the source's own time besides its render, waits, the setup).
        "unattributed_s_per_frame": (stats.total_s - sum(stats.stages.values()) - sum(assemble_s)) / frames,
        "peak_gpu_mb": None if stats.peak_gpu_bytes is None else stats.peak_gpu_bytes / 2**20,
        # The caching allocator during the export: device allocations / frees (cudaMalloc / cudaFree: a request no
        # cached block could serve) and retries (a cudaMalloc that failed, the cache freed and the call retried).
        "allocator_during_export": allocator,
        "file_mb": output.stat().st_size / 2**20,
        "output": str(output),
        "data_dir": str(pipeline.datamanager.config.data),
    }
    if render_stats is not None:
        report["feature_render_path"] = render_path or pipeline.model.config.feature_render_path
        report["render_stats"] = summarize_render_stats(render_stats)
        render_stats.clear()  # the query comparison's renders are not the export's

    # Query: the VQ-FF vs rendering the field, same prompt, same scales, all frames.
    device = torch.device(pipeline.model.device)
    name = next(iter(source.sets))
    dim = int(vqff.feature_set(name).codebook.shape[-1])
    positive, negatives, origin = prompt_vectors(pipeline.datamanager.config.data, dim)
    engine = QueryEngine(vqff, feature_set=name, device=device)
    engine.query(positive, negatives)  # warm up
    times, with_masks = [], []
    for _ in range(args.repeats):
        sync(device)
        t = time.perf_counter()
        result = engine.query(positive, negatives)
        sync(device)
        times.append(time.perf_counter() - t)
        t = time.perf_counter()
        masks_for_frames(result)
        with_masks.append(times[-1] + time.perf_counter() - t)
    pos_t = torch.as_tensor(positive, device=device)
    neg_t = torch.as_tensor(negatives, device=device)
    if on_export is not None:
        on_export(report)
    render_relevancy(source, name, pos_t, neg_t, frames=1)  # warm up (kernels, allocator)
    rendered = frames if args.render_frames is None else min(frames, args.render_frames)
    render_s, render_per_scale = render_relevancy(source, name, pos_t, neg_t, frames=rendered)
    render_best = render_per_scale.argmax(axis=1)
    vqff_best = result.best_scale[:rendered]
    vqff_per_scale = result.max_relevancy_per_scale[:rendered]
    rows = np.arange(rendered)
    # Rendering costs the same for every view, so with --render-frames the all-frames time is extrapolated.
    render_all_s = render_s * frames / rendered
    report["query"] = {
        "feature_set": name,
        "prompt": origin,
        "frames": frames,
        "rendered_frames": rendered,
        "scales": len(source.sets[name].scales),
        "vqff_ms_all_frames": 1e3 * min(times),
        "vqff_with_masks_ms_all_frames": 1e3 * min(with_masks),
        "render_ms_all_frames": 1e3 * render_all_s,
        "render_ms_per_frame": 1e3 * render_s / rendered,
        "speedup": render_all_s / min(times),
        "speedup_with_masks": render_all_s / min(with_masks),
        # Agreement with the rendered field. With many close scales (vqff-lerf's 30) the argmax is fragile, so
        # also: how far apart the chosen scales are, how much rendered relevancy the VQ-FF's choice gives up, and
        # the correlation of the per-scale maxima (superpixel means on the VQ-FF side, single pixels on the other).
        "same_best_scale_fraction": float(np.mean(render_best == vqff_best)),
        "best_scale_index_mean_abs_diff": float(np.mean(np.abs(render_best - vqff_best))),
        "rendered_relevancy_at_best_scale": float(render_per_scale[rows, render_best].mean()),
        "rendered_relevancy_at_vqff_scale": float(render_per_scale[rows, vqff_best].mean()),
        "per_scale_max_spread": float((render_per_scale.max(axis=1) - render_per_scale.min(axis=1)).mean()),
        "per_scale_max_correlation": float(np.corrcoef(render_per_scale.ravel(), vqff_per_scale.ravel())[0, 1]),
    }
    del pipeline, source, engine
    if device.type == "cuda":
        torch.cuda.empty_cache()
    return report


def run_label(r: dict) -> str:
    """The method, with the render path, preset, overlap and superpixel workers where a benchmark varies them."""
    extra = [r["feature_render_path"]] if r.get("feature_render_path") else []
    extra += [r["preset"]] if r.get("preset", "paper") != "paper" else []
    extra += ["no superpixel overlap"] if r.get("overlap_superpixels") is False else []
    extra += [f"{r['superpixel_workers']} superpixel workers"] if r.get("superpixel_workers") else []
    return r["method"] + (f" ({', '.join(extra)})" if extra else "")


def markdown(reports: list[dict], device: str) -> str:
    lines = [f"## ns-vqff export ({device})\n"]
    stages = sorted({k for r in reports for k in r["stage_s_per_frame"]})
    lines.append("| run | frames | size | sets | total s/frame | " + " | ".join(stages) + " | peak GPU MB |")
    lines.append("|---" * (6 + len(stages)) + "|")
    for r in reports:
        sets = ", ".join(f"{k} {v['scales']}x{v['dim']}" for k, v in r["feature_sets"].items())
        size = "x".join(map(str, r["resolution"]))
        per = " | ".join(f"{r['stage_s_per_frame'].get(k, 0.0):.4f}" for k in stages)
        peak = "n/a" if r["peak_gpu_mb"] is None else f"{r['peak_gpu_mb']:.0f}"
        run = run_label(r)
        lines.append(f"| {run} | {r['frames']} | {size} | {sets} | {r['export_s_per_frame']:.4f} | {per} | {peak} |")
    lines.append("\n| run | query (VQ-FF) ms, all frames | + masks ms | render + relevancy ms | ratio | same scale |")
    lines.append("|---|---|---|---|---|---|")
    for r in reports:
        q = r["query"]
        run = run_label(r)
        lines.append(
            f"| {run} | {q['vqff_ms_all_frames']:.2f} | {q['vqff_with_masks_ms_all_frames']:.2f} | "
            f"{q['render_ms_all_frames']:.0f} | {q['speedup']:.0f}x ({q['speedup_with_masks']:.0f}x with masks) | "
            f"{q['same_best_scale_fraction']:.2f} (mean index gap {q['best_scale_index_mean_abs_diff']:.1f}) |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--load-config", type=Path, nargs="+", required=True)
    parser.add_argument("--downscale", type=float, default=1.0, help="render at 1/N of the dataset resolution")
    parser.add_argument("--batch-size", type=int, default=16, help="frames per global-quantization batch")
    parser.add_argument("--codebook-size", type=int, default=None, help="fixed K (default: the quantizer's)")
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats of the VQ-FF query (best kept)")
    parser.add_argument("--work-dir", type=Path, default=Path("bench_out/export"))
    parser.add_argument("--output", type=Path, default=None)
    parser.add_argument(
        "--render-frames",
        type=int,
        default=None,
        help="render this many frames for the query comparison and extrapolate to all (default: all frames)",
    )
    parser.add_argument(
        "--feature-render-paths",
        nargs="*",
        default=None,
        help="vqff-lerf: export once per render path, each 'reference', 'fused' or 'auto', optionally with the hash "
        "grids' kernel backend as 'fused:triton' / 'reference:torch', the fused path's feature_render_tolerance as "
        "'fused:triton:0' and its feature_head_kernel_layers as 'fused:triton:0.005:all' (the first is the baseline "
        "whose query results the others are compared with); default: the run's setting, once",
    )
    parser.add_argument(
        "--presets",
        nargs="+",
        default=["paper"],
        choices=["paper", "lossless"],
        help="quantizer presets to export with, one export each (issue 18: the export time of 'lossless' vs 'paper'; "
        "the first is the baseline whose query results the others are compared with)",
    )
    parser.add_argument(
        "--overlap-superpixels",
        nargs="+",
        default=["on"],
        choices=["on", "off"],
        help="ExportConfig.overlap_superpixels, one export each (issue 19: a one-pass render's superpixels while the "
        "next frame renders, vs inline)",
    )
    parser.add_argument(
        "--superpixel-workers",
        nargs="+",
        type=int,
        default=[0],
        help="ExportConfig.superpixel_workers, one export each (0: the default, the process's cores up to 16)",
    )
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args()
    device = torch.cuda.get_device_name() if torch.cuda.is_available() else "cpu"
    reports: list[dict] = []

    def write(partial: dict | None = None) -> None:
        if args.output is not None:
            runs = reports + ([partial] if partial is not None else [])
            args.output.parent.mkdir(parents=True, exist_ok=True)
            args.output.write_text(json.dumps({"device": device, "torch": torch.__version__, "runs": runs}, indent=2))

    comparisons: list[dict] = []
    for c in args.load_config:
        runs = []
        settings = itertools.product(
            args.feature_render_paths or [None], args.presets, args.overlap_superpixels, args.superpixel_workers
        )
        for render_path, preset, overlap, workers in settings:
            runs.append(
                bench_run(
                    Path(c),
                    args,
                    on_export=write,
                    render_path=render_path,
                    preset=preset,
                    overlap=overlap == "on",
                    workers=workers or None,
                )
            )
            reports.append(runs[-1])
            write()
        if len(runs) > 1:  # the first path's export is the baseline of the others' query results
            data_dir = Path(runs[0]["data_dir"])
            device_t = torch.device("cuda" if torch.cuda.is_available() else "cpu")
            for other in runs[1:]:
                comparison = compare_exports(Path(runs[0]["output"]), Path(other["output"]), data_dir, device_t)
                baseline = {
                    "baseline": runs[0].get("feature_render_path"),
                    "baseline_preset": runs[0]["preset"],
                    "baseline_overlap_superpixels": runs[0]["overlap_superpixels"],
                }
                comparisons.append({**baseline, **comparison})
                other["query_vs_baseline_export"] = comparisons[-1]
                write()
    print(markdown(reports, device))
    sys.stdout.flush()


if __name__ == "__main__":
    main()
