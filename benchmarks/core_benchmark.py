"""Core VQ-FF benchmark on the synthetic scene, measured in one run against the uncompressed maps.

Reports (JSON to --output, a Markdown summary to stdout):
  * fidelity: mean cosine of decoded vs original maps per scale, on frames sampled at stride N/20 (the paper's
    protocol), next to the paper's reference (each map replaced by its own spherical mean);
  * superpixel vs patch local quantizer at equal codebook size (patch grid matched to the superpixels made);
  * masks vs ground-truth instance masks (IoU) for the VQ-FF and for the same query on the uncompressed maps;
  * memory per frame: VQ-FF vs uncompressed float32/float16 maps vs dense int32 index maps + float32 codebook;
  * query time for all frames (scores + areas; with masks) vs relevancy on the uncompressed maps, per device.

The scene is generated and quantized as a stream: only one batch of feature maps exists at a time.

    python benchmarks/core_benchmark.py --preset small --device cpu --output bench_out/core_small.json
    python benchmarks/core_benchmark.py --preset large --device cuda --query-devices cpu cuda --skip-patch
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from vqff_ns import VQFeatureField
from vqff_ns.eval.fidelity import FidelityAccumulator
from vqff_ns.eval.masks import MaskIoUs
from vqff_ns.eval.metrics import generic_negatives as _generic_negatives
from vqff_ns.eval.metrics import object_queries
from vqff_ns.eval.sources import synthetic_source
from vqff_ns.io import write_atomic
from vqff_ns.quantize.config import paper_preset
from vqff_ns.quantize.quantizer import FeatureSetInfo, FrameInput, FrameSource, QuantizerConfig, quantize_frames
from vqff_ns.quantize.superpixels import SuperpixelConfig, patch_size_for_segments
from vqff_ns.query.baseline import query_by_rendering
from vqff_ns.query.masks import QueryEngine
from vqff_ns.synthetic import SyntheticScene, SyntheticSceneConfig

# noise_std is per component: 0.4 / sqrt(512) gives noise of norm 0.4 (per-pixel cosine ~0.93 to the clean map),
# the same relative level as the scene's default at D = 64.
_NOISE_512 = 0.4 / 512**0.5
PRESETS = {
    # Laptop run.
    "small": dict(
        num_frames=48, image_height=120, image_width=160, num_scales=8, feature_dim=512, noise_std=_NOISE_512
    ),
    # The paper's LERF setting: 30 scales of 512-d CLIP; 300 frames.
    "large": dict(
        num_frames=300, image_height=120, image_width=160, num_scales=30, feature_dim=512, noise_std=_NOISE_512
    ),
}


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


class StreamedScene(FrameSource):
    """The synthetic scene streamed into the quantizer (``ns-vqff eval``'s synthetic source); while each frame's maps
    exist, the object-mask queries are answered on them the LERF way (``query_by_rendering``: the uncompressed
    baseline, timed) and the sampled frames' maps are kept for fidelity. Measurement only: the source, the query and
    the IoU protocol are the package's."""

    def __init__(
        self, scene: SyntheticScene, device: str, sampled: set[int], threshold: float, feature_device: str = "cpu"
    ) -> None:
        self.source = synthetic_source(scene, feature_device=feature_device, set_name="clip")
        self.device, self.sampled, self.threshold = device, sampled, threshold
        self.queries = object_queries(scene.embeddings, generic_negatives(scene))
        self.dense_seconds = 0.0
        self.dense_ious = MaskIoUs()
        self.originals: dict[int, np.ndarray] = {}  # sampled frames only, float16
        self.generate_seconds = 0.0

    def __call__(self, i: int) -> FrameInput:
        t = time.perf_counter()
        frame = self.source(i)
        x = frame.features["clip"].to(self.device)  # [M, H, W, D]
        ids = self.source.extra["instance_ids"](i)
        sync(self.device)
        self.generate_seconds += time.perf_counter() - t
        for q in self.queries:
            answered = query_by_rendering(lambda _: x, [i], q.positive, q.negatives, threshold=self.threshold)
            self.dense_seconds += answered.seconds
            self.dense_ious.add(q.protocol, answered.masks[0], ids == q.instance)
        if i in self.sampled:
            self.originals[i] = x.half().cpu().numpy()
        frame.features["clip"] = x
        return frame


class Fidelity:
    """Per-scale mean cosine of decoded vs original maps (and of the paper's reference, each map's own spherical
    mean), scored batch by batch from the batch's codebooks, so sampled maps are dropped as soon as they are used.
    The metrics are ``vqff_ns.eval.fidelity``'s (what `ns-vqff eval` reports)."""

    def __init__(self, num_scales: int) -> None:
        self.accumulator = FidelityAccumulator(num_scales)

    def add_batch(self, batch, names: list[str], originals: dict[int, np.ndarray]) -> None:
        for b, name in enumerate(batch.frame_names):
            i = names.index(name)
            if i not in originals:
                continue
            feats = originals.pop(i)
            labels = batch.labels[b].astype(np.int64)
            for m in range(feats.shape[0]):
                codes = batch.tables["clip"][b, m].astype(np.int64)[labels]
                decoded = torch.from_numpy(batch.codebooks["clip"][m][codes].astype(np.float32))
                self.accumulator.add_map(m, torch.from_numpy(feats[m].astype(np.float32)), decoded)

    def report(self) -> dict[str, list[float]]:
        r = self.accumulator.report()
        return {"vqff": r["vqff_per_scale"], "reference_spherical_mean": r["reference_per_scale"]}


def generic_negatives(scene: SyntheticScene, count: int = 4) -> np.ndarray:
    """Stand-ins for LERF's canonical phrases: fixed random unit vectors unrelated to the scene."""
    return _generic_negatives(scene.embeddings.shape[1], count)


def vqff_ious(vqff: VQFeatureField, scene: SyntheticScene, threshold: float) -> dict[str, float]:
    """Mean IoU over (object, frame with the object) for two negative sets: every other instance of the scene,
    and generic negatives (as LERF's canonical phrases); ``vqff_ns.eval.metrics``' object-mask protocol."""
    engine = QueryEngine(vqff)
    ious = MaskIoUs()
    for q in object_queries(scene.embeddings, generic_negatives(scene)):
        result = engine.query(q.positive, q.negatives, threshold=threshold)
        for i in range(vqff.num_frames):
            ious.add(q.protocol, result.mask(i), scene.instance_ids_at_feature_resolution(i) == q.instance)
    return ious.means()


def query_timings(
    vqff: VQFeatureField, scene: SyntheticScene, device: str, repeats: int, threshold: float
) -> dict[str, float]:
    t = time.perf_counter()
    engine = QueryEngine(vqff, device=device)
    sync(device)
    build = time.perf_counter() - t
    k = 2
    pos, neg = scene.embeddings[k], np.delete(scene.embeddings, k, axis=0)
    engine.query(pos, neg, threshold=threshold)  # warm-up
    scores, with_masks = [], []
    for _ in range(repeats):
        sync(device)
        t = time.perf_counter()
        result = engine.query(pos, neg, threshold=threshold)
        scores.append(time.perf_counter() - t)
        t = time.perf_counter()
        for i in range(result.num_frames):
            result.mask(i)
        with_masks.append(scores[-1] + time.perf_counter() - t)
    return {
        "engine_build_s": build,
        "scores_and_areas_s": statistics.median(scores),
        "with_all_masks_s": statistics.median(with_masks),
    }


def run_one(scene: SyntheticScene, config: QuantizerConfig, out: Path, args, sampled: set[int]):
    stream = StreamedScene(scene, args.device, sampled, args.threshold, args.feature_device)
    stages: dict[str, float] = {}
    fid = Fidelity(scene.config.num_scales)
    batch_sizes: list[int] = []

    def on_batch(_: int, batch) -> None:
        for key, value in batch.timings.items():
            stages[key] = stages.get(key, 0.0) + value
        fid.add_batch(batch, scene.frame_names, stream.originals)
        batch_sizes.append(int(batch.codebooks["clip"].shape[1]))

    if args.device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    t = time.perf_counter()
    vqff = quantize_frames(
        stream,
        scene.num_frames,
        {"clip": FeatureSetInfo([float(s) for s in scene.scales])},
        config,
        out,
        progress=not args.quiet,
        on_batch=on_batch,
    )
    total = time.perf_counter() - t
    stages["source"] = stages.get("source", 0.0) - stream.generate_seconds - stream.dense_seconds
    stages["generate_scene"] = stream.generate_seconds
    peak = torch.cuda.max_memory_allocated() / 2**30 if args.device.startswith("cuda") else None
    timing = {"total_s": total, "stages_s": stages, "peak_gpu_gib": peak, "codebook_size_per_batch": batch_sizes}
    return vqff, stream, fid.report(), timing


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", choices=sorted(PRESETS), default="small")
    parser.add_argument("--num-frames", type=int, default=None, help="override the preset's frame count")
    parser.add_argument("--device", default="cpu", help="device for quantization and the dense baseline")
    parser.add_argument("--query-devices", nargs="+", default=["cpu"])
    parser.add_argument("--feature-device", default="cpu", help="device that generates the synthetic maps")
    parser.add_argument("--n-superpixels", type=int, default=1024)
    parser.add_argument("--alpha", type=float, default=0.05)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--threshold", type=float, default=0.5)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--skip-patch", action="store_true", help="skip the patch-quantizer comparison")
    parser.add_argument("--workdir", type=Path, default=Path("bench_out"))
    parser.add_argument("--output", type=Path, default=None)
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args()

    preset = dict(PRESETS[args.preset])
    if args.num_frames:
        preset["num_frames"] = args.num_frames
    scene = SyntheticScene(SyntheticSceneConfig(**preset))
    n = scene.num_frames
    sampled = set(range(0, n, max(1, n // 20)))
    args.workdir.mkdir(parents=True, exist_ok=True)
    report: dict = {
        "command": " ".join(sys.argv),
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "cpu_count": torch.get_num_threads(),
            "gpu": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
            "torch": torch.__version__,
        },
        "scene": preset,
        "quantizer": {"n_superpixels": args.n_superpixels, "alpha": args.alpha, "batch_size": args.batch_size},
    }

    sp_config = paper_preset(
        superpixels=SuperpixelConfig(args.n_superpixels),
        alpha=args.alpha,
        batch_size=args.batch_size,
        device=args.device,
    )
    vqff, stream, fid, timing = run_one(scene, sp_config, args.workdir / f"core_{args.preset}.vqff", args, sampled)
    report["quantize"] = {**timing, "seconds_per_frame": timing["total_s"] / n}
    report["fidelity"] = {"superpixel": fid}
    report["iou"] = {
        "vqff_superpixel": vqff_ious(vqff, scene, args.threshold),
        "uncompressed": stream.dense_ious.means(),
    }
    # Seconds for one query over all frames on the uncompressed maps (relevancy + best scale + mask), compute only.
    report["dense_query_all_frames_s"] = {args.device: stream.dense_seconds / len(stream.queries)}
    mem = vqff.memory_report()
    fs = mem["feature_sets"]["clip"]
    report["memory_per_frame_bytes"] = {
        "vqff_total": mem["bytes_per_frame"],
        "vqff_codebook": fs["codebook_bytes"] / n,
        "vqff_tables": fs["table_bytes"] / n,
        "vqff_labels_and_counts": (mem["label_bytes"] + mem["count_bytes"]) / n,
        "uncompressed_float32": fs["uncompressed_float32_bytes"] / n,
        "uncompressed_float16": fs["uncompressed_float32_bytes"] / n / 2,
        "dense_int32_index_maps_plus_float32_codebook": fs["dense_int32_index_maps_plus_float32_codebook_bytes"] / n,
        "codebook_size": fs["codebook_size"],
        "index_bits": fs["index_bits"],
    }
    report["query"] = {dev: query_timings(vqff, scene, dev, args.repeats, args.threshold) for dev in args.query_devices}

    if not args.skip_patch:
        # Equal codebook size: both quantizers get the same fixed K per batch and scale (the superpixel run's first
        # batch K), and the patch grid is matched to the number of superpixels actually made.
        k = timing["codebook_size_per_batch"][0]
        segments = float((vqff.superpixel_counts > 0).sum(axis=1).mean())
        patch = patch_size_for_segments(*vqff.image_size, int(segments))
        common = dict(alpha=args.alpha, codebook_size=k, batch_size=args.batch_size, device=args.device)
        equal = {}
        for name, config in (
            ("superpixel", paper_preset(superpixels=SuperpixelConfig(args.n_superpixels), **common)),
            ("patch", paper_preset(local_quantizer="patch", patch_size=patch, **common)),
        ):
            out = args.workdir / f"core_{args.preset}_{name}_k{k}.vqff"
            qv, _, qfid, _ = run_one(scene, config, out, args, sampled)
            equal[name] = {
                "fidelity": qfid,
                "iou": vqff_ious(qv, scene, args.threshold),
                "codebook_size": qv.default_set.codebook_size,
            }
        report["patch_vs_superpixel_equal_codebook"] = {
            "codebook_size_per_batch_and_scale": k,
            "patch_size": patch,
            "mean_superpixels_per_frame": segments,
            **equal,
        }

    text = json.dumps(report, indent=2)
    if args.output:
        write_atomic(args.output, text.encode())
    print(text)


if __name__ == "__main__":
    main()
