"""Where the export's quantization time goes on a GPU (issue 25): local and global stages of one batch of rendered
frames, with the implementations before and after session 11, in one process on the same frames.

For one trained run (``--load-config``), ``--frames`` views are rendered as the export renders them
(``FieldFrameSource``) and quantized with each preset in ``--presets``:

  * local: ``local_stage`` per frame, with the dense ``A @ F`` matmul of before (rebuilt here) and with today's
    sorted segment sums (``vqff_ns.quantize.local.sorted_segment_sums``); the two codebooks' max difference;
  * global: per feature set, k-means seeding (k-means++ and k-means||) and the Lloyd iterations with the one-hot
    matmul centre sums of before and the sorted ones of today (iterations, objective, seconds each).

    python benchmarks/quantize_stage_profile.py --load-config <run>/config.yml --output out/quantize_profile.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import torch

from vqff_ns.export.exporter import ExportConfig, FieldFrameSource
from vqff_ns.quantize import kmeans, local
from vqff_ns.quantize.config import QUANTIZER_PRESETS
from vqff_ns.quantize.kmeans import num_clusters, spherical_kmeans
from vqff_ns.quantize.stages import local_stage
from vqff_ns.runs import load_run


def sync() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def timed(fn):
    sync()
    t = time.perf_counter()
    out = fn()
    sync()
    return out, time.perf_counter() - t


def dense_segment_sums(flat, num_segments, segments, pixels=None, values=None):
    """The CUDA local stage before session 11: ``A [S, h*w]`` densely, one matmul."""
    _, p, _ = flat.shape
    dense = torch.zeros(num_segments, p, dtype=flat.dtype, device=flat.device)
    if pixels is None:
        dense[segments.to(flat.device).long(), torch.arange(p, device=flat.device)] = 1.0
    else:
        dense[segments.to(flat.device).long(), pixels.to(flat.device).long()] = values.to(flat)
    return torch.matmul(dense, flat)


def one_hot_centre_sums(x, indices, k, ordered=None):
    """The CUDA centre sums before session 11: a one-hot matmul in row blocks."""
    g, n, d = x.shape
    sums = torch.zeros(g, k, d, dtype=x.dtype, device=x.device)
    rows = max(1, min(n, (1 << 25) // max(1, g * k)))
    for start in range(0, n, rows):
        idx = indices[:, start : start + rows]
        one_hot = torch.zeros(g, idx.shape[1], k, dtype=x.dtype, device=x.device)
        one_hot.scatter_(2, idx[..., None], 1.0)
        sums.baddbmm_(one_hot.transpose(1, 2), x[:, start : start + rows])
    counts = torch.zeros(g, k, dtype=torch.long, device=x.device)
    counts.scatter_add_(1, indices, torch.ones_like(indices))
    return sums, counts


def profile_preset(source: FieldFrameSource, num_frames: int, preset: str, device: str) -> dict:
    config = dataclasses.replace(QUANTIZER_PRESETS[preset], device=device)
    report: dict = {"preset": preset, "frames": num_frames}
    impls = (("dense_matmul", dense_segment_sums), ("sorted_segments", local.sorted_segment_sums))
    locals_by_impl: dict[str, list] = {name: [] for name, _ in impls}
    seconds = dict.fromkeys(locals_by_impl, 0.0)
    original = local.sorted_segment_sums
    for i in range(num_frames):  # one frame's maps at a time (30 x 240 x 320 x 512 float32 is 4.7 GB)
        frame = source(i)
        for name, fn in impls:
            local.sorted_segment_sums = fn
            try:
                if i == 0:
                    local_stage(frame, config)  # warm-up
                out, s = timed(lambda frame=frame: local_stage(frame, config))
            finally:
                local.sorted_segment_sums = original
            locals_by_impl[name].append(out)
            seconds[name] += s
        del frame
    for name in locals_by_impl:
        report[f"local_s_per_frame_{name}"] = seconds[name] / num_frames
    report["local_max_abs_diff"] = max(
        float((a.codebooks[n] - b.codebooks[n]).abs().max())
        for a, b in zip(*locals_by_impl.values(), strict=True)
        for n in a.codebooks
    )
    pooled_sets = {
        name: torch.cat([f.codebooks[name] for f in locals_by_impl["sorted_segments"]], dim=1)
        for name in locals_by_impl["sorted_segments"][0].codebooks
    }
    report["global"] = {}
    for name, pooled in pooled_sets.items():
        n = pooled.shape[1]
        k = num_clusters(n, config.alpha) if config.codebook_size is None else min(config.codebook_size, n)
        entry: dict = {"groups": pooled.shape[0], "n": n, "k": k, "dim": pooled.shape[2]}
        for init in ("kmeans++", "kmeans||"):
            seed_only = dataclasses.replace(config.kmeans, init=init, max_iters=0)
            result, s = timed(lambda p=pooled, k=k, c=seed_only: spherical_kmeans(p, k, c))
            entry[f"seed_s_{init}"] = s
            entry[f"seed_objective_{init}"] = float(result.objective.mean())
        for impl, fn in (("one_hot", one_hot_centre_sums), ("sorted", kmeans._centre_sums)):
            original = kmeans._centre_sums
            kmeans._centre_sums = fn
            try:
                result, s = timed(lambda p=pooled, k=k: spherical_kmeans(p, k, config.kmeans))
            finally:
                kmeans._centre_sums = original
            entry[f"kmeans_s_{impl}"] = s
            entry[f"iterations_{impl}"] = result.iterations
            entry[f"objective_{impl}"] = float(result.objective.mean())
        report["global"][name] = entry
    return report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--load-config", type=Path, required=True)
    parser.add_argument("--frames", type=int, default=16, help="frames of the batch (the export's batch size)")
    parser.add_argument("--presets", nargs="+", default=["paper", "lossless"])
    parser.add_argument("--output", type=Path, required=True)
    args = parser.parse_args()
    run = load_run(args.load_config)
    device = str(run.pipeline.model.device)
    source = FieldFrameSource(run.pipeline, ExportConfig(load_config=args.load_config, output=Path("unused.vqff")))
    num_frames = min(args.frames, source.num_frames)
    report = {"device": torch.cuda.get_device_name() if torch.cuda.is_available() else "cpu", "presets": []}
    for preset in args.presets:
        report["presets"].append(profile_preset(source, num_frames, preset, device))
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps(report, indent=2))
        print(json.dumps(report["presets"][-1]))


if __name__ == "__main__":
    main()
