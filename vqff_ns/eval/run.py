"""`ns-vqff eval`: the paper's tables for one scene, next to the paper's numbers.

Inputs: a .vqff plus the original maps it approximates (``--features-dir`` precomputed, or ``--load-config`` of
the trained run, rendered fresh), or ``--synthetic`` (a synthetic scene is generated and quantized here).

One streaming pass over the evaluated views (stride N/20, the paper's protocol) scores, per view:

* fidelity of the VQ-FF (and of re-quantized files of the codebook-size sweep) per feature set and scale, next to
  the paper's reference (:mod:`vqff_ns.eval.fidelity`);
* the local quantization ablation, superpixel vs patch (:mod:`vqff_ns.eval.ablation`);
* LERF-protocol localization on the uncompressed maps (:mod:`vqff_ns.eval.localization`); the VQ-FF side is one
  codebook query per phrase for all views.

Then memory (:mod:`vqff_ns.eval.memory`) and timings, a JSON report, PNG plots and a Markdown summary with the
paper's numbers (:mod:`vqff_ns.eval.report`). Only one view's maps exist at a time.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vqff_ns import __version__
from vqff_ns.devices import check_device
from vqff_ns.eval.ablation import AblationAccumulator
from vqff_ns.eval.config import EvalConfig, LocalizationConfig
from vqff_ns.eval.fidelity import FidelityAccumulator, sample_views
from vqff_ns.eval.localization import (
    LocalizationAccumulator,
    ViewTruth,
    boxes_from_instance_ids,
    ids_at_resolution,
    load_lerf_localization,
    match_lerf_views,
)
from vqff_ns.eval.masks import MaskIoUAccumulator, MaskTruth, mask_truth
from vqff_ns.eval.memory import memory_table
from vqff_ns.eval.metrics import generic_negatives, spherical_mean_reference
from vqff_ns.eval.plots import write_plots
from vqff_ns.eval.report import PAPER, paper_method, write_json, write_markdown
from vqff_ns.eval.sources import EvalSource, keyframe_source, precomputed_source, rendered_source, synthetic_source
from vqff_ns.quantize.config import paper_preset
from vqff_ns.quantize.local import decoded_cosine, nearest_cells, superpixel_feature_weights
from vqff_ns.quantize.quantizer import quantize_frames
from vqff_ns.quantize.stages import quantizer_config_from_dict as from_dict
from vqff_ns.quantize.superpixels import SuperpixelConfig
from vqff_ns.query.masks import QueryEngine, canonical_negative_embeddings, embed_text
from vqff_ns.synthetic import SyntheticScene, SyntheticSceneConfig, load_ground_truth
from vqff_ns.vqff import VQFeatureField


# ---------------------------------------------------------------------- helpers
def machine_info(device: torch.device) -> dict[str, Any]:
    gpu = torch.cuda.get_device_name(device) if device.type == "cuda" else None
    cpu = platform.processor() or platform.machine()
    try:  # the model name says more than 'x86_64'
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    cores = os.cpu_count()
    return {
        "cpu": cpu,
        "cpu_count": cores,
        "torch_threads": torch.get_num_threads(),
        "gpu": gpu,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "summary": f"{gpu + ', ' if gpu else ''}{cores} CPU cores ({cpu}), {torch.get_num_threads()} torch threads, "
        f"torch {torch.__version__}",
    }


def quantizer_config_from_dict(data: dict[str, Any] | None, device: str):
    """The QuantizerConfig a VQ-FF recorded (``metadata['quantization']``), on ``device``; settings it does not record
    take the values of the files made before them (the paper preset's), see
    :func:`vqff_ns.quantize.stages.quantizer_config_from_dict`."""

    try:
        return from_dict(data, device=device)
    except ValueError as e:
        raise ValueError(f"the VQ-FF's {e}") from None


def _vqff_pixels_to_feature_grid(accumulator: LocalizationAccumulator, vqff) -> None:
    """Boxes are in feature-map pixels (where the uncompressed maps are scored): a VQ-FF with finer label maps has
    its max-relevancy pixels mapped onto that grid (the feature pixel each lies in)."""
    if vqff.feature_size is None:
        return

    (h, w), (big_h, big_w) = vqff.feature_size, vqff.image_size
    rows, cols = nearest_cells(big_h, h), nearest_cells(big_w, w)  # the quantizer's 'area' rule
    for q in accumulator.queries:
        if "vqff" in q.pixels:
            r, c = q.pixels["vqff"]
            q.pixels["vqff"] = (int(rows[r]), int(cols[c]))


def _decoded_cosines(vqff, i: int, set_name: str, original: torch.Tensor, device) -> list[float]:
    """Mean cosine per scale of frame i's decoded maps to its original maps [M, h, w, D] over the label map's pixels
    (for label maps finer than the features: each label pixel against the feature pixel it lies in)."""

    fs = vqff.feature_set(set_name)
    labels = vqff.labels[i].astype(np.int64)
    codes = torch.from_numpy(fs.codebook[fs.global_codes(i)].astype(np.float32)).to(device)  # [M, S, D]
    weights = superpixel_feature_weights(labels, codes.shape[1], tuple(original.shape[1:3]), "area")
    return decoded_cosine(original.to(device), codes, torch.from_numpy(labels), weights).cpu().tolist()


def _progress(enabled: bool):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(
        TextColumn("[bold]eval[/bold] {task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        disable=not enabled,
    )


def _load_npz_embeddings(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: np.asarray(data[k], dtype=np.float32).reshape(-1) for k in data.files}
    except (ValueError, OSError) as e:
        raise ValueError(f"{path}: not a .npz of phrase -> embedding arrays ({e})") from None


# ---------------------------------------------------------------------- localization setup
@dataclass
class _Localization:
    accumulator: LocalizationAccumulator
    vqff: Any
    """The VQ-FF the queries run on (the evaluated one, or one of LERF's keyframes made here)."""
    set_name: str
    ground_truth: str
    negatives: str
    dense_source: EvalSource | None = None
    """None: dense scores come from the main pass; else a separate source (LERF keyframes)."""


def _phrase_embeddings(
    config: LocalizationConfig, fs, phrases: list[str], given: dict[str, np.ndarray] | None
) -> dict[str, np.ndarray]:
    if config.embeddings is not None:
        table = _load_npz_embeddings(config.embeddings)
    elif given is not None:
        table = given
    elif fs.encoder is not None:
        table = dict(zip(phrases, embed_text(fs, phrases), strict=True))
    else:
        raise ValueError(
            f"feature set {fs.name!r} records no text encoder, so the phrases {phrases[:3]} cannot be embedded: pass "
            "--localization.embeddings FILE.npz (phrase -> embedding)"
        )
    missing = [p for p in phrases if p not in table]
    if missing:
        raise ValueError(f"no embedding for the phrases {missing[:5]} (have {sorted(table)[:5]})")
    for p in phrases:
        if table[p].shape != (fs.dim,):
            raise ValueError(f"the embedding of {p!r} has shape {table[p].shape}, the features are {fs.dim}-d")
    return {p: table[p] for p in phrases}


def _negatives(config: LocalizationConfig, fs) -> tuple[np.ndarray, str]:
    if config.negatives is not None:
        neg = np.load(config.negatives, allow_pickle=False).astype(np.float32)
        if neg.ndim == 1:
            neg = neg[None]
        if neg.ndim != 2 or neg.shape[1] != fs.dim:
            raise ValueError(f"{config.negatives}: negatives must be [Q, {fs.dim}], got {neg.shape}")
        return neg, f"{len(neg)} from {config.negatives}"
    if fs.encoder is not None:
        return canonical_negative_embeddings(fs), "LERF's canonical phrases (object, things, stuff, texture)"
    return generic_negatives(fs.dim), "4 fixed random unit vectors (no text encoder: stand-ins for LERF's phrases)"


def _setup_localization(
    config: EvalConfig, vqff, source: EvalSource, views: list[int], pipeline, qconfig, progress: bool
) -> _Localization | str:
    """The localization queries, or the reason there are none."""

    loc = config.localization
    set_name = loc.feature_set or vqff.default_set.name
    fs = vqff.feature_set(set_name)
    query_absent = loc.query_absent
    if loc.lerf_dir is not None:
        lerf = load_lerf_localization(loc.lerf_dir)
        negatives, neg_text = _negatives(loc, fs)
        positives = _phrase_embeddings(loc, fs, lerf.phrases, None)
        desc = f"LERF annotations in {loc.lerf_dir} ({len(lerf.boxes)} labelled keyframes)"
        if config.load_config is not None:
            kf = keyframe_source(pipeline, vqff, config.load_config, lerf, loc.downscale, set_name, config.output_dir)
            annotated = sorted(lerf.boxes)
            kvqff = quantize_frames(
                kf,
                kf.num_frames,
                kf.sets,
                qconfig,
                Path(config.output_dir) / "lerf_keyframes.vqff",
                metadata={"source": "ns-vqff eval: LERF keyframes", "lerf_dir": str(loc.lerf_dir)},
                progress=progress,
            )
            truths = [ViewTruth(k, lerf.boxes_at(k, kvqff.feature_map_size)) for k in annotated]
            acc = LocalizationAccumulator(truths, positives, negatives, bool(query_absent), config.device)
            return _Localization(acc, kvqff, set_name, desc + ", keyframes rendered and quantized here", neg_text, kf)
        mapping = match_lerf_views(lerf, vqff.frame_names)
        truths = [ViewTruth(view, lerf.boxes_at(k, vqff.feature_map_size)) for k, view in sorted(mapping.items())]
        acc = LocalizationAccumulator(truths, positives, negatives, bool(query_absent), config.device)
        return _Localization(acc, vqff, set_name, desc + ", matched to the VQ-FF's frames by name", neg_text)

    if loc.synthetic_gt is not None or config.synthetic:
        if loc.synthetic_gt is not None:
            gt = load_ground_truth(loc.synthetic_gt)
            lookup = {n: i for i, n in enumerate(gt.frame_names)}
            missing = [n for n in vqff.frame_names if n not in lookup]
            if missing:
                raise ValueError(f"{loc.synthetic_gt} has no ground truth for the VQ-FF's frames {missing[:3]}")
            instance_names, labels = gt.instance_names, gt.object_names
            embeddings = dict(zip(gt.instance_names, gt.embeddings(), strict=True))

            def ids(i: int) -> np.ndarray:
                return ids_at_resolution(gt.instance_ids(lookup[vqff.frame_names[i]]), vqff.feature_map_size)

            desc = f"synthetic ground truth in {loc.synthetic_gt}"
        else:
            scene = source.extra["scene"]
            instance_names, labels = scene.instance_names, scene.object_names
            embeddings = dict(zip(scene.instance_names, scene.embeddings, strict=True))

            def ids(i: int) -> np.ndarray:
                return scene.instance_ids_at_feature_resolution(i)

            desc = "synthetic ground truth (bounding box of each object instance)"
        frames = views if loc.views == "sampled" else list(range(vqff.num_frames))
        truths = []
        for i in frames:
            boxes, absent = boxes_from_instance_ids(ids(i), instance_names, labels, loc.min_pixels)
            truths.append(ViewTruth(i, boxes, absent))
        if not any(t.boxes for t in truths):
            raise ValueError(
                f"no object covers {loc.min_pixels} feature pixels in any evaluated view: no boxes for localization "
                "(lower --localization.min-pixels or use --localization.views all)"
            )
        negatives, neg_text = _negatives(loc, fs)
        positives = _phrase_embeddings(loc, fs, list(labels), embeddings)
        acc = LocalizationAccumulator(truths, positives, negatives, query_absent is not False, config.device)
        desc += f", objects of >= {loc.min_pixels} feature pixels"
        return _Localization(acc, vqff, set_name, desc, neg_text)

    if loc.mode == "require":
        raise ValueError(
            "no boxes for localization: pass --localization.lerf-dir (LERF's annotations) or "
            "--localization.synthetic-gt (a scene written by `ns-vqff synth`), or --localization.mode off"
        )
    return "no ground-truth boxes given (--localization.lerf-dir or --localization.synthetic-gt)"


# ---------------------------------------------------------------------- the run
def _make_synthetic(config: EvalConfig, device: str, progress: bool):
    s = config.scene
    scene = SyntheticScene(
        SyntheticSceneConfig(
            num_frames=s.num_frames,
            image_height=s.height,
            image_width=s.width,
            feature_downscale=s.feature_downscale,
            num_scales=s.num_scales,
            feature_dim=s.feature_dim,
            noise_std=s.noise / s.feature_dim**0.5,
            num_objects=s.num_objects,
            seed=s.seed,
        )
    )
    source = synthetic_source(scene, feature_device=s.feature_device or device)
    qconfig = paper_preset(
        superpixels=SuperpixelConfig(s.n_superpixels, s.compactness),
        label_resolution=s.label_resolution,
        alpha=s.alpha,
        batch_size=s.batch_size,
        device=device,
    )
    stages: dict[str, float] = {}

    def on_batch(_: int, batch) -> None:
        for key, value in batch.timings.items():
            stages[key] = stages.get(key, 0.0) + value

    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)
    t = time.perf_counter()
    vqff = quantize_frames(
        source,
        scene.num_frames,
        source.sets,
        qconfig,
        Path(config.output_dir) / "synthetic.vqff",
        metadata={"source": "ns-vqff eval --synthetic", "synthetic_scene": dataclasses.asdict(s)},
        progress=progress,
        on_batch=on_batch,
    )
    total = time.perf_counter() - t
    generation = stages.pop("source", 0.0)
    timings = {
        "quantize_seconds": total - generation,
        "quantize_seconds_per_frame": (total - generation) / scene.num_frames,
        "quantize_stages_seconds": stages,
        "synthetic_generation_seconds": generation,
    }
    source.seconds, source.calls = 0.0, 0
    return vqff, source, qconfig, timings


def _time_queries(vqff, set_name: str, positive, negatives, device: str, repeats: int) -> float:
    engine = QueryEngine(vqff, feature_set=set_name, device=device)
    engine.query(positive, negatives)  # warm-up
    seconds = []
    for _ in range(repeats):
        if engine.device.type == "cuda":
            torch.cuda.synchronize(engine.device)
        t = time.perf_counter()
        engine.query(positive, negatives)
        if engine.device.type == "cuda":
            torch.cuda.synchronize(engine.device)
        seconds.append(time.perf_counter() - t)
    return statistics.median(seconds)


def run_eval(config: EvalConfig, progress: bool = True, command: str | None = None) -> dict[str, Any]:
    """Runs the evaluation and writes ``report.json``, ``report.md`` and ``plots/`` under ``config.output_dir``.

    Returns the report (as written to report.json). Raises ValueError / FileNotFoundError for bad input.
    """

    config.validate()
    device = check_device(config.device)
    out = Path(config.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, Any] = {}
    pipeline = None
    if config.synthetic:
        vqff, source, qconfig, quant_timings = _make_synthetic(config, str(device), progress)
        timings.update(quant_timings)
        vqff_path = out / "synthetic.vqff"
        originals_kind = "ground truth"
    else:
        vqff_path = Path(config.vqff)
        vqff = VQFeatureField.load(vqff_path)
        if config.features_dir is not None:
            source = precomputed_source(vqff, Path(config.features_dir), config.images_dir, config.set_name)
            originals_kind = "precomputed"
        else:
            source, pipeline = rendered_source(vqff, Path(config.load_config), out)
            originals_kind = "rendered"
        qconfig = quantizer_config_from_dict(vqff.metadata.get("quantization"), str(device))
    sets = [name for name in vqff.feature_sets if name in source.sets]
    n = vqff.num_frames
    views = sample_views(n, config.num_views)

    # Codebook-size sweep: the same frames re-quantized at other alphas (one full pass each).
    sweep: dict[float, Any] = {}
    for alpha in config.alpha_sweep:
        path = out / "sweep" / f"alpha_{alpha:g}.vqff"
        sweep[alpha] = quantize_frames(
            source,
            n,
            {s: source.sets[s] for s in sets},
            dataclasses.replace(qconfig, alpha=alpha, codebook_size=None),
            path,
            metadata={"source": "ns-vqff eval --alpha-sweep"},
            progress=progress,
        )
        if not config.keep_sweep_files:
            path.unlink(missing_ok=True)
    if sweep and not config.keep_sweep_files:
        try:
            (out / "sweep").rmdir()
        except OSError:
            pass
    source.seconds, source.calls = 0.0, 0

    loc_setup = None
    loc_skipped = None
    if config.localization.mode != "off":
        result = _setup_localization(config, vqff, source, views, pipeline, qconfig, progress)
        if isinstance(result, str):
            loc_skipped = result
        else:
            loc_setup = result
    else:
        loc_skipped = "off (--localization.mode off)"

    fidelity = {s: FidelityAccumulator(vqff.feature_set(s).num_scales) for s in sets}
    sweep_fidelity = {(a, s): FidelityAccumulator(vqff.feature_set(s).num_scales) for a in sweep for s in sets}
    ablation = (
        AblationAccumulator(config.ablation, {s: vqff.feature_set(s).num_scales for s in sets}, device)
        if config.ablation.enabled
        else None
    )
    ablation_seconds = 0.0
    dense_in_main = loc_setup is not None and loc_setup.dense_source is None
    loc_views = set(loc_setup.accumulator.views) if dense_in_main else set()
    all_views = sorted(set(views) | loc_views)

    if loc_setup is not None:
        engine = QueryEngine(loc_setup.vqff, feature_set=loc_setup.set_name, device=device)
        loc_setup.accumulator.add_vqff(engine)
        del engine
        _vqff_pixels_to_feature_grid(loc_setup.accumulator, loc_setup.vqff)

    # Mask IoU vs ground-truth instance masks, VQ-FF and uncompressed maps (the gap compression costs).
    mask_set = config.localization.feature_set or vqff.default_set.name
    truth = mask_truth(config, vqff, source) if mask_set in sets else "the feature set has no original maps"
    masks = None
    if isinstance(truth, MaskTruth):
        dim = vqff.feature_set(mask_set).dim
        masks = MaskIoUAccumulator(truth, views, dim, config.localization.min_pixels, device)
        masks.add_vqff(vqff, mask_set)

    with _progress(progress) as bar:
        task = bar.add_task("views", total=len(all_views))
        for i in all_views:
            frame = source.frame(i)
            for name in sets:
                original = frame.features[name]
                fs = vqff.feature_set(name)
                if tuple(original.shape[1:3]) != vqff.feature_map_size or original.shape[0] != fs.num_scales:
                    raise ValueError(
                        f"frame {frame.name!r}, set {name!r}: original maps are {tuple(original.shape)}, the VQ-FF "
                        f"has {fs.num_scales} scales of {vqff.feature_map_size}: not the maps it was made from"
                    )
                if i not in views:
                    continue
                if vqff.feature_size is not None:  # label maps finer than the features: score at the labels' pixels
                    refs = [spherical_mean_reference(original[m].to(device)) for m in range(fs.num_scales)]
                    for acc, field in [(fidelity[name], vqff)] + [
                        (sweep_fidelity[(a, name)], sv) for a, sv in sweep.items()
                    ]:
                        for m, cos in enumerate(_decoded_cosines(field, i, name, original, device)):
                            acc.ours[m].append(cos)
                            acc.reference[m].append(refs[m])
                    continue
                for m in range(fs.num_scales):
                    orig = original[m].to(device).float()
                    fidelity[name].add_map(m, orig, torch.from_numpy(vqff.decode(i, m, name)).to(device))
                    for a, sv in sweep.items():
                        sweep_fidelity[(a, name)].add_map(m, orig, torch.from_numpy(sv.decode(i, m, name)).to(device))
            if ablation is not None and i in views:
                t = time.perf_counter()
                ablation.add_view(frame.image, {name: frame.features[name] for name in sets})
                ablation_seconds += time.perf_counter() - t
            if dense_in_main and i in loc_views:
                loc_setup.accumulator.add_dense(i, frame.features[loc_setup.set_name])
            if masks is not None and i in views:
                masks.add_dense(i, frame.features[mask_set])
            del frame
            bar.advance(task)
        if loc_setup is not None and loc_setup.dense_source is not None:
            kf = loc_setup.dense_source
            task = bar.add_task("LERF keyframes", total=len(loc_setup.accumulator.views))
            for k in loc_setup.accumulator.views:
                frame = kf.frame(k)
                loc_setup.accumulator.add_dense(k, frame.features[loc_setup.set_name])
                del frame
                bar.advance(task)
    if source.calls:
        timings["source_seconds_per_view"] = source.seconds / source.calls
    if ablation is not None:
        timings["ablation_seconds"] = ablation_seconds

    # Query timing: one phrase over every frame of the evaluated file.
    set0 = loc_setup.set_name if loc_setup is not None else sets[0]
    if loc_setup is not None:
        acc = loc_setup.accumulator
        positive, negatives = next(iter(acc.positives.values())).numpy(), acc.negatives.numpy()
        if acc.dense_queries:
            timings["dense_query_seconds_per_view"] = acc.dense_seconds / acc.dense_queries
    else:
        dim = vqff.feature_set(set0).dim
        positive, negatives = generic_negatives(dim, 1, seed=7)[0], generic_negatives(dim)
    timings["vqff_query_seconds"] = _time_queries(vqff, set0, positive, negatives, str(device), config.query_repeats)

    method, reason = paper_method(vqff.metadata, config.synthetic)
    fid_report = {}
    for name in sets:
        fs = vqff.feature_set(name)
        fid_report[name] = {
            **fidelity[name].report(),
            "scales": list(fs.scales),
            "codebook_size": fs.codebook_size,
            "codes_per_map": float(np.mean(fs.scale_codebook_sizes())) / n,
        }
    sweep_report = {
        name: [
            {
                "alpha": a,
                "codebook_size": sv.feature_set(name).codebook_size,
                "codes_per_map": float(np.mean(sv.feature_set(name).scale_codebook_sizes())) / n,
                "cosine": sweep_fidelity[(a, name)].report()["vqff"],
            }
            for a, sv in sorted(sweep.items())
        ]
        for name in sets
    }
    if loc_setup is not None:
        loc_report = {
            "ground_truth": loc_setup.ground_truth,
            "negatives": loc_setup.negatives,
            "feature_set": loc_setup.set_name,
            **loc_setup.accumulator.report(),
        }
    else:
        loc_report = {"skipped": loc_skipped}
    report: dict[str, Any] = {
        "vqff_ns_version": __version__,
        "command": command or "vqff_ns.eval.run.run_eval",
        "machine": machine_info(device),
        "input": {
            "description": f"synthetic scene ({n} frames)" if config.synthetic else f"{vqff_path.name} ({n} frames)",
            "kind": "synthetic" if config.synthetic else source.kind,
            "vqff": str(vqff_path),
            "originals": source.description,
            "originals_kind": originals_kind,
        },
        "num_frames": n,
        "image_size": list(vqff.image_size),
        "feature_size": list(vqff.feature_map_size),
        "views": views,
        "view_names": [vqff.frame_names[i] for i in views],
        "view_stride": max(1, n // config.num_views),
        "quantizer": qconfig.to_dict(),
        "paper_method": {"name": method, "reason": reason},
        "fidelity": fid_report,
        "codebook_sweep": sweep_report,
        "ablation": ablation.report() if ablation is not None else None,
        "localization": loc_report,
        "mask_iou": masks.report() if masks is not None else {"skipped": truth},
        "memory": memory_table(vqff),
        "timings": timings,
        "paper": PAPER,
        "config": dataclasses.asdict(config),
    }
    if config.plots:
        report["plots"] = write_plots(report, out / "plots")
    report["outputs"] = {"json": str(out / "report.json"), "markdown": str(out / "report.md")}
    write_json(out / "report.json", report)
    write_markdown(out / "report.md", report)
    return report
