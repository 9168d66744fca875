"""Lossless-compression ablation (issue 18): VQ-FF masks vs the uncompressed maps, per quantizer idea, on two scenes.

Scenes (features at 1/4 of the image, ground-truth instance masks at the image's resolution):
  * room: the synthetic room (``vqff_ns.synthetic``, ray-cast 3D objects, camera orbit);
  * pan: an independent one (``vqff_ns.synthetic.pan``): a 2D pan over a dozen photo-textured irregular blobs.

Rows: the paper preset and each idea (``ROWS``). Columns, per scene: mask IoU vs ground truth with scene negatives
(every other instance) and with generic negatives (4 fixed random unit vectors standing in for LERF's canonical
phrases), for the VQ-FF and for the same query on the uncompressed maps (their masks nearest-upsampled to the
image), the gap (VQ-FF - uncompressed, scene negatives), fidelity (mean cosine of decoded vs original maps over the
label map's pixels, frames at stride N/20), stored MB/frame at 30 scales x 512-d (codebook and tables scaled from
the scene's M to 30 and the codebook from its dim to 512; deflated label maps and counts as they are) and quantize s/frame (superpixels + local + global + write; the scene's
generation is not counted). IoUs are over (object, frame where the object covers >= 20 feature pixels), at the
image's resolution.

    python benchmarks/lossless_benchmark.py --preset cpu --device cpu --output bench_out/lossless_cpu.json
    python benchmarks/lossless_benchmark.py --preset gpu --device cuda --output bench_out/lossless_gpu.json

The GPU preset is the LERF size (room: 300 frames x 30 scales x 120x160 x 512-d, images 480x640; pan: 120 frames x
4 scales at the same sizes); it renders each scene once (room frames on a process pool) and streams the features.
Writes JSON (--output) and a Markdown table (next to it, .md).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vqff_ns.eval.masks import frame_counts, upsampled_iou
from vqff_ns.eval.metrics import generic_negatives
from vqff_ns.io import write_atomic
from vqff_ns.quantize.kmeans import KMeansConfig
from vqff_ns.quantize.local import decoded_cosine, superpixel_feature_weights
from vqff_ns.quantize.quantizer import FeatureSetInfo, FrameInput, FrameSource, QuantizerConfig, quantize_frames
from vqff_ns.quantize.stages import QUANTIZER_PRESETS
from vqff_ns.query.baseline import query_maps
from vqff_ns.query.masks import QueryEngine

THRESHOLD = 0.5
MIN_FEATURE_PIXELS = 20

PRESETS: dict[str, dict[str, Any]] = {
    # 2 shared cores: features at the LERF size (120x160), images at 2x; 8 scales; few frames.
    "cpu": {
        "room": dict(num_frames=12, image_height=240, image_width=320, feature_downscale=2, num_scales=8),
        "pan": dict(num_frames=12, image_height=240, image_width=320, feature_downscale=2, num_scales=4),
        "feature_dim": 512,
        "n_superpixels": 1024,
    },
    # The LERF size: 300 frames x 30 scales x 120x160 x 512-d, images 4x (480x640).
    "gpu": {
        "room": dict(num_frames=300, image_height=480, image_width=640, feature_downscale=4, num_scales=30),
        "pan": dict(num_frames=120, image_height=480, image_width=640, feature_downscale=4, num_scales=4),
        "feature_dim": 512,
        "n_superpixels": 1024,
        # Rows of ROWS run by default (the 8-minute budget on an H100; --rows all runs every row).
        "rows": [0, 1, 3, 5, 7, 8, 9, 10],
    },
}


def _replace(config: QuantizerConfig, n_superpixels: int | None = None, **changes) -> QuantizerConfig:
    sp = config.superpixels
    keys = ("feature_components", "feature_weight", "compactness", "split_fraction", "split_variance")
    sp_changes = {k: changes.pop(k) for k in keys if k in changes}
    if n_superpixels is not None:
        sp_changes["n_superpixels"] = n_superpixels
    return dataclasses.replace(config, superpixels=dataclasses.replace(sp, **sp_changes), **changes)


def rows(n: int) -> dict[str, QuantizerConfig]:
    """The ablation's quantizers (n: the paper's superpixel count). At the image's resolution SLIC needs a higher
    compactness than the paper's 5 (textured images: at 5 it merges into about half the superpixels asked for).
    Rows 0-11 split no superpixel (``split_fraction`` 0, as they were measured; the default splits where the labels
    are at most 2x the features); row 15 is the lossless preset as it is, its split fitted to f."""
    paper = QUANTIZER_PRESETS["paper"]
    lossless = _replace(QUANTIZER_PRESETS["lossless"], split_fraction=0.0)
    image = _replace(paper, label_resolution="image", compactness=20.0, split_fraction=0.0)
    return {
        "paper (labels at feature res.)": _replace(paper, n),
        f"paper, {4 * n} superpixels": _replace(paper, 4 * n),
        "image res., compactness 5 (paper's)": _replace(image, n, compactness=5.0),
        "image res., area weights": _replace(image, n),
        "image res., bilinear weights": _replace(image, n, upsample_weights="bilinear"),
        "1/2 image res., area weights": _replace(image, n, label_downscale=2),
        "image res. + feature-aware SLIC (3 PCA comps)": _replace(image, n, feature_components=3),
        f"image res., {2 * n} superpixels, alpha 0.025 (k-means++)": _replace(image, 2 * n, alpha=0.025),
        "lossless + feature-aware SLIC (3 PCA comps)": _replace(image, 2 * n, alpha=0.025, feature_components=3),
        f"1/2 image res., {2 * n} superpixels, alpha 0.025": _replace(image, 2 * n, alpha=0.025, label_downscale=2),
        "the lossless preset without splitting (row 7 with k-means|| seeding)": _replace(lossless, 2 * n),
        "paper, k-means|| seeding": _replace(paper, n, kmeans=KMeansConfig(init="kmeans||")),
        "lossless + splitting, fraction 0.5 (SLIC 2/3 of the count)": _replace(
            QUANTIZER_PRESETS["lossless"], 2 * n, split_fraction=0.5
        ),
        "lossless + splitting, fraction 0.25 (SLIC 4/5 of the count)": _replace(
            QUANTIZER_PRESETS["lossless"], 2 * n, split_fraction=0.25
        ),
        f"lossless, {3 * n} superpixels + splitting 0.5": _replace(
            QUANTIZER_PRESETS["lossless"], 3 * n, split_fraction=0.5
        ),
        "the lossless preset (splitting 0.5 where f <= 2, else none)": _replace(QUANTIZER_PRESETS["lossless"], 2 * n),
    }


# ---------------------------------------------------------------------- scenes
def _render_room(args: tuple[dict, int]):
    from vqff_ns.synthetic import SyntheticScene, SyntheticSceneConfig

    config, i = args
    frame = SyntheticScene(SyntheticSceneConfig(**config)).render_frame(i)
    return frame.image, frame.instance_ids, frame.depth


class Scene:
    """One scene rendered once (images, ground-truth ids) with features streamed on demand."""

    def __init__(self, kind: str, config: dict, feature_dim: int, device: str, workers: int) -> None:
        self.kind, self.device = kind, device
        if kind == "room":
            from vqff_ns.synthetic import SyntheticFrame, SyntheticScene, SyntheticSceneConfig

            config = dict(config, feature_dim=feature_dim, noise_std=0.4 / feature_dim**0.5)
            self.scene = SyntheticScene(SyntheticSceneConfig(**config))
            n = self.scene.num_frames
            jobs = [(config, i) for i in range(n)]
            if workers > 1:
                import multiprocessing

                with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as pool:
                    frames = list(pool.map(_render_room, jobs, chunksize=max(1, n // (4 * workers))))
            else:
                frames = [_render_room(j) for j in jobs]
            self.frames = [SyntheticFrame(*f) for f in frames]
            self.images = [f.image for f in self.frames]
            self.ids = [f.instance_ids for f in self.frames]
            self.queried = list(range(2, self.scene.num_instances))  # objects (not walls or floor)
            self.downscale = self.scene.config.feature_downscale
        else:
            from vqff_ns.synthetic.pan import PanScene, PanSceneConfig

            self.scene = PanScene(PanSceneConfig(**config, feature_dim=feature_dim))
            n = self.scene.num_frames
            self.images = [self.scene.image(i) for i in range(n)]
            self.ids = [self.scene.instance_ids(i) for i in range(n)]
            self.queried = list(range(1, self.scene.num_instances))
            self.downscale = self.scene.config.feature_downscale
        self.num_frames = n
        self.frame_names = list(self.scene.frame_names)
        self.scales = [float(s) for s in self.scene.scales]
        self.embeddings = self.scene.embeddings
        self.feature_size = (self.scene.feature_height, self.scene.feature_width)

    def features(self, i: int) -> torch.Tensor:
        if self.kind == "room":
            return self.scene.features_tensor(i, self.frames[i], device=self.device)
        return self.scene.features_tensor(i, device=self.device)

    def queries(self) -> list[tuple[str, int, np.ndarray, np.ndarray]]:
        e = self.embeddings
        generic = generic_negatives(e.shape[1])
        out = []
        for k in self.queried:
            out.append(("scene", k, e[k], np.delete(e, k, axis=0)))
            out.append(("generic", k, e[k], generic))
        return out

    def gt(self, i: int, k: int) -> np.ndarray | None:
        """Ground-truth mask of instance k in frame i (image resolution), None if it covers < 20 feature pixels."""
        mask = self.ids[i] == k
        return mask if frame_counts(mask, min_pixels=MIN_FEATURE_PIXELS * self.downscale**2) else None


class Source(FrameSource):
    """quantize_frames' frame source; on the first pass it also scores the uncompressed maps, and it keeps the
    sampled frames' maps until their batch is scored for fidelity."""

    def __init__(self, scene: Scene, sampled: set[int], dense: dict[str, list[float]] | None) -> None:
        self.scene, self.sampled, self.dense = scene, sampled, dense
        self.originals: dict[int, torch.Tensor] = {}
        self.generate_seconds = 0.0
        self.queries = [(p, k, torch.from_numpy(pos), torch.from_numpy(neg)) for p, k, pos, neg in scene.queries()]

    def superpixel_input(self, i: int):
        return self.scene.images[i], self.scene.feature_size

    def __call__(self, i: int) -> FrameInput:
        t = time.perf_counter()
        x = self.scene.features(i)
        if self.scene.device.startswith("cuda"):
            torch.cuda.synchronize()
        self.generate_seconds += time.perf_counter() - t
        if self.dense is not None:
            t = time.perf_counter()
            for protocol, k, pos, neg in self.queries:
                gt = self.scene.gt(i, k)
                if gt is None:
                    continue
                _, _, rel, _ = query_maps(x, pos, neg)
                mask = (rel > THRESHOLD).numpy()
                self.dense[protocol].append(upsampled_iou(mask, gt))
            self.generate_seconds += time.perf_counter() - t  # the baseline's cost is not the quantizer's
        if i in self.sampled:
            self.originals[i] = x.half()
        return FrameInput(self.scene.frame_names[i], self.scene.images[i], {"clip": x})


def vqff_ious(vqff, scene: Scene, device: str) -> dict[str, float]:
    engine = QueryEngine(vqff, device=device)
    ious: dict[str, list[float]] = {"scene": [], "generic": []}
    for protocol, k, pos, neg in scene.queries():
        result = engine.query(pos, neg, threshold=THRESHOLD)
        for i in range(vqff.num_frames):
            gt = scene.gt(i, k)
            if gt is not None:
                ious[protocol].append(upsampled_iou(result.mask(i), gt))
    return {p: statistics.fmean(v) for p, v in ious.items()}


def megabytes_at_30_scales(vqff) -> float:
    """Stored MB/frame projected to LERF's 30 scales x 512-d: codebook bytes scaled by 512 / dim, codebook and tables
    by 30 / M; label maps (deflated, as stored) and counts as they are."""
    mem = vqff.memory_report()
    fs = mem["feature_sets"]["clip"]
    per_scale = (fs["codebook_bytes"] * 512 / fs["dim"] + fs["table_bytes"]) / fs["num_scales"]
    return (mem["label_bytes"] + mem["count_bytes"] + 30 * per_scale) / vqff.num_frames / 1e6


def run_row(scene: Scene, name: str, config: QuantizerConfig, out: Path, dense, quiet: bool, workers: int):
    n = scene.num_frames
    sampled = set(range(0, n, max(1, n // 20)))
    source = Source(scene, sampled, dense)
    stages: dict[str, float] = {}
    cosines: list[torch.Tensor] = []

    def on_batch(_: int, batch) -> None:
        for key, value in batch.timings.items():
            stages[key] = stages.get(key, 0.0) + value
        for b, frame_name in enumerate(batch.frame_names):
            i = scene.frame_names.index(frame_name)
            if i not in source.originals:
                continue
            feats = source.originals.pop(i).float()
            labels = batch.labels[b].astype(np.int64)
            codebook = torch.from_numpy(batch.codebooks["clip"].astype(np.float32)).to(feats.device)  # [M, K, D]
            tables = torch.from_numpy(batch.tables["clip"][b].astype(np.int64)).to(feats.device)  # [M, S]
            codes = torch.gather(codebook, 1, tables[:, :, None].expand(-1, -1, codebook.shape[2]))
            weights = None
            if labels.shape != scene.feature_size:
                weights = superpixel_feature_weights(labels, tables.shape[1], scene.feature_size, "area")
            cosines.append(decoded_cosine(feats, codes, torch.from_numpy(labels), weights).cpu())

    t = time.perf_counter()
    vqff = quantize_frames(
        source,
        n,
        {"clip": FeatureSetInfo(scene.scales)},
        dataclasses.replace(config, device=scene.device),
        out,
        progress=not quiet,
        on_batch=on_batch,
        superpixel_workers=workers,
    )
    wall = time.perf_counter() - t
    quantize = sum(v for k, v in stages.items() if k != "source")
    ious = vqff_ious(vqff, scene, scene.device)
    out.unlink(missing_ok=True)
    fidelity = float(torch.stack(cosines).mean()) if cosines else float("nan")
    segments = float((vqff.superpixel_counts > 0).sum(axis=1).mean())
    return {
        "row": name,
        "config": config.to_dict(),
        "iou_scene": ious["scene"],
        "iou_generic": ious["generic"],
        "fidelity": fidelity,
        "mb_per_frame_30_scales": megabytes_at_30_scales(vqff),
        "label_map": list(vqff.image_size),
        "superpixels_per_frame": segments,
        "codebook_size": vqff.default_set.codebook_size,
        "quantize_s_per_frame": quantize / n,
        "stages_s": stages,
        "wall_s": wall,
    }


def markdown(report: dict) -> str:
    lines = [
        f"Machine: {report['machine']['summary']}. Command: `{report['command']}`.",
        "",
    ]
    for scene_name, scene in report["scenes"].items():
        base = scene["uncompressed"]
        lines += [
            f"### {scene_name}: {scene['description']}",
            "",
            f"Uncompressed maps: IoU {base['scene']:.3f} (scene negatives), {base['generic']:.3f} (generic).",
            "",
            "| row | IoU scene neg. | IoU generic neg. | gap vs uncompressed (scene neg.) | fidelity | stored MB/frame "
            "(30 scales x 512-d) | quantize s/frame | time vs paper |",
            "| --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        paper_time = scene["rows"][0]["quantize_s_per_frame"]
        for r in scene["rows"]:
            lines.append(
                f"| {r['row']} | {r['iou_scene']:.3f} | {r['iou_generic']:.3f} | {r['iou_scene'] - base['scene']:+.3f} "
                f"| {r['fidelity']:.4f} | {r['mb_per_frame_30_scales']:.2f} | {r['quantize_s_per_frame']:.3f} | "
                f"{r['quantize_s_per_frame'] / paper_time:.2f}x |"
            )
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--scenes", nargs="+", default=["room", "pan"], choices=["room", "pan"])
    parser.add_argument(
        "--rows",
        nargs="+",
        default=None,
        help="row indices of rows() to run, or 'all' (default: the preset's; 0 is the paper)",
    )
    parser.add_argument("--num-frames", type=int, default=None, help="override the preset's frame counts")
    parser.add_argument("--feature-dim", type=int, default=None, help="override the preset's feature dimension")
    parser.add_argument(
        "--feature-downscale",
        type=int,
        default=None,
        help="images at this many times the features (the preset's feature size kept; 1: images = features, where "
        "label resolution cannot help)",
    )
    parser.add_argument("--workers", type=int, default=None, help="threads/processes for superpixels and rendering")
    parser.add_argument("--workdir", type=Path, default=Path("bench_out"))
    parser.add_argument("--output", type=Path, default=None)
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args()

    preset = dict(PRESETS[args.preset])
    if args.feature_dim:
        preset["feature_dim"] = args.feature_dim
    workers = args.workers or max(1, min(16, len(os.sched_getaffinity(0))))
    args.workdir.mkdir(parents=True, exist_ok=True)
    gpu = torch.cuda.get_device_name() if args.device.startswith("cuda") else None
    report: dict[str, Any] = {
        "command": " ".join(sys.argv),
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "cores": len(os.sched_getaffinity(0)),
            "torch_threads": torch.get_num_threads(),
            "gpu": gpu,
            "torch": torch.__version__,
            "summary": f"{gpu + ', ' if gpu else ''}{len(os.sched_getaffinity(0))} CPU cores, torch {torch.__version__}",
        },
        "preset": args.preset,
        "scenes": {},
    }
    all_rows = list(rows(preset["n_superpixels"]).items())
    picked = args.rows if args.rows is not None else preset.get("rows")
    chosen = all_rows if picked is None or picked == ["all"] else [all_rows[int(r)] for r in picked]
    t_all = time.perf_counter()
    for kind in args.scenes:
        config = dict(preset[kind])
        if args.num_frames:
            config["num_frames"] = args.num_frames
        if args.feature_downscale:
            f0, f = config["feature_downscale"], args.feature_downscale
            config["image_height"] = config["image_height"] // f0 * f
            config["image_width"] = config["image_width"] // f0 * f
            config["feature_downscale"] = f
        t = time.perf_counter()
        scene = Scene(kind, config, preset["feature_dim"], args.device, workers)
        render_s = time.perf_counter() - t
        dense: dict[str, list[float]] = {"scene": [], "generic": []}
        results = []
        for j, (name, qconfig) in enumerate(chosen):
            r = run_row(
                scene,
                name,
                qconfig,
                args.workdir / f"lossless_{kind}_{j}.vqff",
                dense if j == 0 else None,
                args.quiet,
                workers,
            )
            results.append(r)
            keys = ("row", "iou_scene", "iou_generic", "fidelity", "mb_per_frame_30_scales", "quantize_s_per_frame")
            print(json.dumps({"scene": kind, **{k: r[k] for k in keys}}), flush=True)  # each row as it finishes
            _store(report, kind, scene, config, preset, render_s, dense, results, args.output)
    report["total_s"] = time.perf_counter() - t_all
    if args.output:
        write_atomic(args.output, json.dumps(report, indent=2).encode())
    print(markdown(report))


def _store(report, kind, scene, config, preset, render_s, dense, results, output: Path | None) -> None:
    """Adds a scene's rows so far to the report and writes it (a run cut short keeps what it measured)."""
    h, w = scene.images[0].shape[:2]
    report["scenes"][kind] = {
        "description": f"{scene.num_frames} frames x {len(scene.scales)} scales, features "
        f"{scene.feature_size[0]}x{scene.feature_size[1]} x {preset['feature_dim']}-d, images {h}x{w}",
        "config": config,
        "render_s": render_s,
        "uncompressed": {p: statistics.fmean(v) for p, v in dense.items()},
        "rows": list(results),
    }
    if output is not None:
        write_atomic(output, json.dumps(report, indent=2).encode())
        write_atomic(output.with_suffix(".md"), markdown(report).encode())


if __name__ == "__main__":
    main()
