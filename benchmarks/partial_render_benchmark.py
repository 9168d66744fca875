"""How much of vqff-lerf's CLIP head the certified partial render saves on trained runs (issue 25).

The fused export render with ``feature_render_tolerance`` t > 0 runs each ray's CLIP head on its heaviest samples
only, and renders a ray again from every sample where the weight left out could turn it by more than asin(t)
(``VQFFLanguageField.clip_composite``). What that saves depends on how peaked a trained field's weights are. For
each run given (``--load-config``, e.g. the same scene trained for different numbers of iterations), on ``--views``
views spread over the training split, against the exact fused render (t = 0) of the same view:

  * the fraction of (ray, sample) pairs that went through the CLIP head, of rays rendered from every sample at once
    (their weight too spread) and of rays rendered again (their certificate failed);
  * the min and mean cosine over every pixel and scale (the bound: cos(asin(t)));
  * ms per view of both (best of ``--repeats``; on the CPU the torch backend).

    python benchmarks/partial_render_benchmark.py --load-config runA/config.yml runB/config.yml \\
        --output out/partial_render.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
import torch.nn.functional as F


def render(model, camera, sets, tolerance: float):
    model.config.feature_render_tolerance = tolerance
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    start = time.perf_counter()
    maps = model.render_feature_sets(camera, sets).maps
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    return maps["clip"], time.perf_counter() - start, dict(model.feature_render_stats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--load-config", type=Path, nargs="+", required=True)
    parser.add_argument("--output", type=Path, required=True)
    parser.add_argument("--tolerances", type=float, nargs="+", default=[0.005, 0.02])
    parser.add_argument("--views", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--downscale", type=float, default=1.0, help="render at 1/N of the dataset resolution")
    args = parser.parse_args()

    from vqff_ns.models.lerf import VQFFLerfModelConfig
    from vqff_ns.runs import load_run

    report: dict = {
        "device": torch.cuda.get_device_name() if torch.cuda.is_available() else "cpu",
        "torch": torch.__version__,
        "runs": [],
    }
    for config in args.load_config:
        run = load_run(config, expect_model=VQFFLerfModelConfig)
        model = run.model
        model.config.feature_render_path = "fused"
        cameras = run.pipeline.datamanager.train_dataparser_outputs.cameras
        cameras = cameras[torch.arange(len(cameras))]
        cameras.rescale_output_resolution(1.0 / args.downscale)
        n = len(cameras)
        views = sorted({round(i * (n - 1) / max(args.views - 1, 1)) for i in range(args.views)})
        sets = {"clip": model.default_feature_scales()}
        entry: dict = {
            "load_config": str(config),
            "step": run.step,
            "views": views,
            "resolution": [int(cameras.height[0, 0]), int(cameras.width[0, 0])],
            "num_scales": len(sets["clip"]),
            "num_language_samples": model.config.num_language_samples,
            "tolerances": {},
        }
        exact_ms, rows = [], {t: [] for t in args.tolerances}
        for i in views:
            camera = cameras[i : i + 1].to(model.device)
            best = float("inf")
            for _ in range(args.repeats):
                exact, seconds, _ = render(model, camera, sets, 0.0)
                best = min(best, seconds)
            exact_ms.append(1e3 * best)
            for t in args.tolerances:
                best = float("inf")
                for _ in range(args.repeats):
                    maps, seconds, stats = render(model, camera, sets, t)
                    best = min(best, seconds)
                cosine = F.cosine_similarity(maps.double(), exact.double(), dim=-1)
                zero = (maps.norm(dim=-1) == 0) & (exact.norm(dim=-1) == 0)
                cosine = torch.where(zero, torch.ones_like(cosine), cosine)
                rows[t].append(
                    {
                        "ms": 1e3 * best,
                        "head_sample_fraction": stats["clip_head_samples"] / stats["language_samples"],
                        "every_sample_fraction": stats["clip_rays_every_sample"] / stats["rays"],
                        "rendered_again_fraction": stats["clip_rays_rendered_again"] / stats["rays"],
                        "min_cosine": float(cosine.min()),
                        "mean_cosine": float(cosine.mean()),
                    }
                )
        entry["exact_ms_per_view"] = sum(exact_ms) / len(exact_ms)
        for t, per_view in rows.items():
            entry["tolerances"][str(t)] = {
                "bound_cosine": (1 - t * t) ** 0.5,
                "ms_per_view": sum(r["ms"] for r in per_view) / len(per_view),
                "head_sample_fraction": sum(r["head_sample_fraction"] for r in per_view) / len(per_view),
                "every_sample_fraction": sum(r["every_sample_fraction"] for r in per_view) / len(per_view),
                "rendered_again_fraction": sum(r["rendered_again_fraction"] for r in per_view) / len(per_view),
                "min_cosine": min(r["min_cosine"] for r in per_view),
                "mean_cosine": sum(r["mean_cosine"] for r in per_view) / len(per_view),
                "per_view": per_view,
            }
        report["runs"].append(entry)
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps(report, indent=2))
        print(
            json.dumps(
                {
                    "step": entry["step"],
                    "exact_ms": round(entry["exact_ms_per_view"], 1),
                    **{
                        t: {k: round(v[k], 7) for k in ("head_sample_fraction", "min_cosine", "ms_per_view")}
                        for t, v in entry["tolerances"].items()
                    },
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
