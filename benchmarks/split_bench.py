"""The superpixel split (``vqff_ns.quantize.split``, the lossless preset's) on one frame of the vqff-lerf gpu preset's
size, side by side in one process: the torch code (sorted segment sums and gathered dot products; the path before
session 16) against the Triton kernels of ``vqff_ns.kernels.segments`` (the default on CUDA), with whether both split
the same superpixels the same way.

The frame: 30 CLIP scales x 240x320 x 512 and DINO 1 x 384 (float16, as the export renders them), features that vary
smoothly across the image plus noise, and ~1365 superpixels of uneven sizes (what SLIC gives for the lossless preset's
2048 at split fraction 0.5), split at fraction 0.5.

    python benchmarks/split_bench.py --output out/split_bench.json            # CUDA
    python benchmarks/split_bench.py --device cpu --scales 3 --backends torch  # a quick look on the CPU
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from vqff_ns.quantize.split import split_superpixels


def frame(scales: int, height: int, width: int, segments: int, device: torch.device, seed: int = 0):
    """(labels [H, W] int32, segments, {"clip": [M, H, W, 512], "dino": [1, H, W, 384]} float16 on ``device``)."""
    g = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    # Uneven superpixels: nearest of `segments` random centres (a Voronoi partition) under a jittered metric.
    centres = rng.uniform([0, 0], [height, width], size=(segments, 2))
    ys, xs = np.mgrid[0:height, 0:width]
    labels = np.empty((height, width), dtype=np.int32)
    for row in range(0, height, 16):  # in bands: the distance table of a whole frame is large
        d = (ys[row : row + 16, :, None] - centres[:, 0]) ** 2 + (xs[row : row + 16, :, None] - centres[:, 1]) ** 2
        labels[row : row + 16] = np.argmin(d, axis=2)
    used = np.unique(labels)
    labels = np.searchsorted(used, labels).astype(np.int32)
    smooth = torch.nn.functional.interpolate(torch.randn(1, 64, 6, 8, generator=g), (height, width), mode="bilinear")
    features = {}
    for name, (m, d) in {"clip": (scales, 512), "dino": (1, 384)}.items():
        project = torch.randn(64, d, generator=g)
        base = (smooth[0].permute(1, 2, 0) @ project)[None]  # [1, H, W, D]
        maps = base + 0.5 * torch.randn(m, height, width, d, generator=g)
        features[name] = maps.half().to(device)
    return labels, len(used), features


def timed(fn, device: torch.device, repeats: int) -> tuple[list[float], object]:
    times, result = [], None
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        result = fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
    return times, result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--scales", type=int, default=30)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--segments", type=int, default=1365)
    parser.add_argument("--fraction", type=float, default=0.5)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--backends", nargs="+", default=["torch", "auto"])
    parser.add_argument("--output", type=Path)
    args = parser.parse_args()
    device = torch.device(args.device)
    labels, segments, features = frame(args.scales, args.height, args.width, args.segments, device)
    report = {
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "torch": torch.__version__,
        "frame": {"scales": args.scales, "size": [args.height, args.width], "segments": segments},
        "fraction": args.fraction,
        "runs": {},
    }
    results = {}
    for backend in args.backends:
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        times, result = timed(
            lambda b=backend: split_superpixels(labels, segments, features, args.fraction, backend=b),
            device,
            args.repeats + 1,
        )  # the first run compiles the kernels: left out
        results[backend] = result
        run = {"s": sorted(times[1:])[len(times[1:]) // 2], "s_all": times, "segments_after": result[1]}
        if device.type == "cuda":
            run["peak_gpu_mb"] = torch.cuda.max_memory_allocated(device) / 2**20
        report["runs"][backend] = run
        print(json.dumps({"backend": backend, **{k: v for k, v in run.items() if k != "s_all"}}))
    if len(results) > 1:
        first, *rest = results.values()
        report["same_split"] = all(r[1] == first[1] and np.array_equal(r[0], first[0]) for r in rest)
        report["label_agreement"] = [float((r[0] == first[0]).mean()) for r in rest]
        a, b = (report["runs"][k]["s"] for k in list(results)[:2])
        report["speedup"] = a / b
        print(json.dumps({k: report[k] for k in ("same_split", "label_agreement", "speedup")}))
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
