"""The CLIP composite's kernels on a GPU (issue 25), on one pass of vqff-lerf's export render (5 scales x 32768 rays x
24 samples x 256 wide, float16):

- the tail: the torch route (last hidden layer as a cuBLAS matmul, the Gram norms kernel, a half-precision bmm)
  against ``vqff_ns.kernels.heads.composite_tail`` at each launch configuration, with each result's min cosine to the
  float64 definition on a subset of rays;
- the whole head (the first layer's bias and ReLU per scale, 3 hidden layers, norms, weighted sums): the layered
  route ``clip_composite`` takes with ``kernel_layers="last"`` (cuBLAS matmuls, then composite_tail) against
  ``composite_head`` (every hidden layer in the kernel) at each launch configuration and column block
  (``HEAD_RUNS``: also 2 programs an SM, and the norms from the last layer's triangular factor), with TFLOP/s (of
  the Gram route's products) and each one's min cosine to the layered route; the layered route also with the
  tail kernel in 64-column blocks (``part`` = 64: no spills, but a wait for each tile product) and with its weight
  tiles through tensor descriptors (``LAYERED_RUNS``; TMA loads into shared memory, as some ``HEAD_RUNS`` do).

    python benchmarks/composite_kernel_bench.py --output out/composite_kernel_bench.json

Prints ``BEST=rows,warps,stages`` (the fastest tail configuration that ran, for ``VQFF_COMPOSITE_BLOCKS``) and
``BEST_HEAD=rows,warps,stages`` (for ``VQFF_COMPOSITE_HEAD_BLOCKS``, at the default column block). ``--head-only``
skips the tail's sweep.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from vqff_ns.kernels.heads import (
    COMPOSITE_PART,
    composite_head,
    composite_tail,
    gram_quadratic_form,
    last_layer_factor,
)

CONFIGS = [(128, 8, 2), (128, 8, 1), (128, 4, 2), (64, 4, 2), (64, 8, 2), (64, 4, 3), (32, 4, 2)]
HEAD_RUNS = [  # (column block, launch configuration, weight tiles through tensor descriptors, triangular factor)
    (COMPOSITE_PART, (128, 8, 1), False, True),
    (COMPOSITE_PART, (128, 8, 1), False, False),
    (256, (128, 8, 1), False, False),
    (64, (128, 8, 1), False, True),
    (128, (64, 4, 1), False, True),
    (256, (128, 8, 1), True, False),
    (128, (128, 8, 1), True, True),
    (128, (128, 8, 1), True, False),
    (128, (64, 4, 1), True, True),
]
"""composite_head's (column block, launch configuration, descriptors, factor) runs timed: 128 rows on 8 warps (one
program an SM) and 64 rows on 4 warps (two an SM at 128 or 64 columns: ``kernel_registers.py``), the norms from the
Gram matrix or from the last layer's triangular factor (``last_layer_factor``: R^T's zero blocks skipped);
``BEST_HEAD`` is the fastest configuration at the default column block, weight loads and norms."""
LAYERED_RUNS = [(64, False), (None, True), (64, True)]
"""The layered route's tail also timed with these (column block, weight tiles through tensor descriptors)."""


def torch_route(x, weights, gram, gram_bias, bias_sq, hidden):
    """``clip_composite``'s route without the fused kernel (Triton norms, bmm in float16)."""
    rays, samples = weights.shape
    h = torch._addmm_activation(hidden[1], x, hidden[0])
    squared = gram_quadratic_form(h, gram, gram_bias, "auto") + bias_sq
    norms = squared.clamp_min(1e-24).sqrt().view(-1, rays, samples)
    a = weights[None].float() / norms
    a = a / a.amax(dim=-1, keepdim=True).clamp_min(1e-30)
    summed = torch.bmm(a.view(-1, 1, samples).to(x.dtype), h.view(-1, samples, h.shape[1])).view(-1, h.shape[1])
    return summed.float(), a.sum(dim=-1).view(-1)


def time_ms(fn, repeats: int) -> float:
    fn()
    torch.cuda.synchronize()
    start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
    best = float("inf")
    for _ in range(repeats):
        start.record()
        fn()
        end.record()
        torch.cuda.synchronize()
        best = min(best, start.elapsed_time(end))
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--groups", type=int, default=5)
    parser.add_argument("--rays", type=int, default=32768)
    parser.add_argument("--samples", type=int, default=24)
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--output", type=Path, required=True)
    parser.add_argument("--head-only", action="store_true", help="time only the whole head (not the tail alone)")
    args = parser.parse_args()
    g = torch.Generator(device="cuda").manual_seed(0)
    dev, w = "cuda", args.width
    x = torch.randn(args.groups * args.rays * args.samples, w, generator=g, device=dev).relu_().half()
    weights = torch.rand(args.rays, args.samples, generator=g, device=dev) ** 4
    out_w, out_b = torch.randn(512, w, generator=g, device=dev) / w**0.5, torch.randn(512, generator=g, device=dev)
    hidden_w = (torch.randn(w, w, generator=g, device=dev) / w**0.5).half()
    hidden = (hidden_w, (torch.randn(w, generator=g, device=dev) / 4).half())
    gram, gram_bias = (out_w.T @ out_w).half(), (2 * out_w.T @ out_b).half()
    bias_sq = out_b.square().sum()

    # The definition in float64 on the first 2000 rays of the first group.
    n = 2000
    h = (x[: n * args.samples].double() @ hidden[0].double() + hidden[1].double()).relu()
    norms = (h @ out_w.double().T + out_b.double()).norm(dim=-1).view(n, args.samples)
    a = weights[:n].double() / norms
    a = a / a.amax(dim=-1, keepdim=True)
    exact = (a[..., None] * h.view(n, args.samples, w)).sum(1)

    def min_cosine(sums):
        return float(torch.nn.functional.cosine_similarity(sums[:n].double(), exact, dim=-1).min())

    report = {"device": torch.cuda.get_device_name(), "shape": vars(args) | {"output": str(args.output)}, "runs": []}
    sums, _ = torch_route(x, weights, gram, gram_bias, bias_sq, hidden)
    report["runs"].append(
        {
            "route": "torch (cuBLAS + Gram kernel + bmm)",
            "ms": time_ms(lambda: torch_route(x, weights, gram, gram_bias, bias_sq, hidden), args.repeats),
            "min_cosine": min_cosine(sums),
        }
    )
    best = None
    for config in [] if args.head_only else CONFIGS:
        entry = {"route": "composite_tail", "config": config}
        try:
            sums, _ = composite_tail(x, weights, gram, gram_bias, bias_sq, hidden, "triton", blocks=[config])
            entry["min_cosine"] = min_cosine(sums)
            entry["ms"] = time_ms(
                lambda c=config: composite_tail(x, weights, gram, gram_bias, bias_sq, hidden, "triton", blocks=[c]),
                args.repeats,
            )
            if best is None or entry["ms"] < best[1]:
                best = (config, entry["ms"])
        except Exception as error:  # a configuration this GPU cannot run
            entry["error"] = f"{type(error).__name__}: {str(error)[:200]}"
        report["runs"].append(entry)
        print(json.dumps(entry), flush=True)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(report, indent=2))
    print(json.dumps(report["runs"][0]))
    tail_blocks = [best[0]] if best is not None else None
    if best is not None:
        print("BEST=" + ",".join(map(str, best[0])), flush=True)
    factor = last_layer_factor(out_w, out_b, torch.half)
    best_head = bench_head(args, report, tail_blocks, gram, gram_bias, bias_sq, factor)
    args.output.write_text(json.dumps(report, indent=2))
    if best_head is not None:
        print("BEST_HEAD=" + ",".join(map(str, best_head)))


def bench_head(args, report: dict, tail_blocks, gram, gram_bias, bias_sq, factor):
    """The whole head both ways (see the module's docstring); returns the fastest composite_head configuration."""
    g = torch.Generator(device="cuda").manual_seed(1)
    dev, w, rays, samples = "cuda", args.width, args.rays, args.samples
    features = torch.randn(rays * samples, 192, generator=g, device=dev).half()
    first_t = (torch.randn(192, w, generator=g, device=dev) / 192**0.5).half()
    group_bias = (torch.randn(args.groups, w, generator=g, device=dev) / 4).half()
    hidden = [
        (
            (torch.randn(w, w, generator=g, device=dev) / w**0.5).half(),
            (torch.randn(w, generator=g, device=dev) / 4).half(),
        )
        for _ in range(3)
    ]  # (W^T, b)
    weights = torch.rand(rays, samples, generator=g, device=dev) ** 4
    rows = args.groups * rays * samples
    flop = rows * 2 * w * w * (len(hidden) + 1) + rays * samples * 2 * 192 * w  # hidden layers + Gram, first layer once

    def layered(part=None, descriptors=False):
        x = torch.empty(args.groups, rays * samples, w, dtype=torch.half, device=dev)
        for i in range(args.groups):
            torch._addmm_activation(group_bias[i], features, first_t, out=x[i])
        x = x.view(-1, w)
        for weight_t, bias in hidden[:-1]:
            x = torch._addmm_activation(bias, x, weight_t)
        return composite_tail(
            x, weights, gram, gram_bias, bias_sq, hidden[-1], "triton", blocks=tail_blocks, part=part,
            weight_descriptors=descriptors,
        )  # fmt: skip

    def fused(config, part, descriptors, factored=False):
        pre = features @ first_t
        return composite_head(
            pre, group_bias, hidden, weights, gram, gram_bias, bias_sq, "triton", blocks=[config], part=part,
            weight_descriptors=descriptors, factor=factor if factored else None,
        )  # fmt: skip

    def to_layered(sums) -> float:
        cosine = torch.nn.functional.cosine_similarity(sums.double(), reference.double(), dim=-1)
        return float(cosine[reference.norm(dim=-1) > 0].min())

    def timed(entry: dict, run) -> dict:
        try:
            entry["min_cosine_to_layered"] = to_layered(run()[0])
            entry["ms"] = time_ms(run, args.repeats)
            entry["tflops"] = flop / entry["ms"] / 1e9
        except Exception as error:  # a configuration this GPU cannot run
            entry["error"] = f"{type(error).__name__}: {str(error)[:200]}"
        print(json.dumps(entry), flush=True)
        return entry

    reference, _ = layered()
    runs = [{"route": "layered (cuBLAS layers + composite_tail)", "ms": time_ms(layered, args.repeats)}]
    runs[0]["tflops"] = flop / runs[0]["ms"] / 1e9
    print(json.dumps(runs[0]), flush=True)
    for part, descriptors in LAYERED_RUNS:
        entry = {"route": "layered", "tail_part": part, "weight_descriptors": descriptors}
        runs.append(timed(entry, lambda p=part, d=descriptors: layered(p, d)))
    best = None
    for part, config, descriptors, factored in HEAD_RUNS:
        entry = {"route": "composite_head", "config": config, "part": part, "weight_descriptors": descriptors}
        entry["factored"] = factored
        runs.append(timed(entry, lambda c=config, p=part, d=descriptors, f=factored: fused(c, p, d, f)))
        default = part == COMPOSITE_PART and not descriptors and factored
        if default and "ms" in entry and (best is None or entry["ms"] < best[1]):
            best = (config, entry["ms"])
    report["head"] = {"flop_per_pass": flop, "runs": runs}
    return None if best is None else best[0]


if __name__ == "__main__":
    main()
