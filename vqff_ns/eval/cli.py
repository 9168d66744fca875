"""``ns-vqff eval``: the paper's tables on any scene (also ``python -m vqff_ns.eval.cli``).

A thin ``main()`` over :func:`vqff_ns.eval.run.run_eval`; importing this module is cheap (the configs only).
Errors are raised as UserError (or ValueError / FileNotFoundError) for ``vqff_ns.errors.run_cli`` to print cleanly.

    ns-vqff eval --synthetic --output-dir eval/                                   # generate, quantize, evaluate
    ns-vqff eval --vqff scene.vqff --features-dir scene/features --output-dir eval/
    ns-vqff eval --vqff scene.vqff --load-config outputs/.../config.yml --localization.lerf-dir lerf/figurines

The peers' benchmarks (``--protocol``; layouts in ``--help`` and in lerf_ovs.py, ovs3d.py, existence.py):

    ns-vqff eval --protocol lerf-ovs --vqff ramen.vqff --load-config .../config.yml --lerf-ovs.label-dir label/ramen
    ns-vqff eval --protocol 3d-ovs --ovs3d.scene-dir 3d_ovs/bed --ovs3d.convert        # transforms.json for ns-train
    ns-vqff eval --protocol 3d-ovs --vqff bed.vqff --features-dir bed/features --ovs3d.scene-dir 3d_ovs/bed
    ns-vqff eval --protocol existence --vqff teatime.vqff --load-config ... --existence.labels lerf/teatime
    ns-vqff eval --protocol peers --synthetic                                           # all three, synthetic world
"""

from __future__ import annotations

import shlex
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rich.console import Console

from vqff_ns.devices import check_device
from vqff_ns.errors import run_cli
from vqff_ns.eval import existence as ex
from vqff_ns.eval import lerf_mask as lm
from vqff_ns.eval import lerf_ovs as lo
from vqff_ns.eval import ovs3d as ov
from vqff_ns.eval.config import PEER_PROTOCOLS, EvalConfig
from vqff_ns.eval.existence import write_synthetic_existence_labels
from vqff_ns.eval.fidelity import sample_views
from vqff_ns.eval.lerf_mask import write_synthetic_lerf_mask
from vqff_ns.eval.lerf_ovs import write_synthetic_lerf_ovs
from vqff_ns.eval.metrics import generic_negatives
from vqff_ns.eval.ovs3d import write_synthetic_ovs3d_scene
from vqff_ns.eval.report import PEERS, paper_row, peers_markdown, scenes_markdown, write_json
from vqff_ns.eval.run import _make_synthetic, _negatives, _phrase_embeddings, _progress, machine_info, run_eval
from vqff_ns.eval.sources import held_out_warnings, precomputed_source, rendered_source, training_frame_names
from vqff_ns.io import write_atomic
from vqff_ns.query.masks import QueryEngine
from vqff_ns.synthetic import AVAILABLE_OBJECTS
from vqff_ns.vqff import VQFeatureField

CONSOLE = Console(width=120)


@dataclass
class Eval(EvalConfig):
    """Evaluate a VQ-FF against its original maps: fidelity, superpixel vs patch ablation, LERF-protocol
    localization, memory and timings; report.json, report.md (next to the paper's numbers) and PNG plots.
    With --protocol lerf-ovs / 3d-ovs / existence / peers: the peers' benchmarks on the datasets users bring
    (layouts under each protocol's options below), VQ-FF vs uncompressed maps, peers_report.json / .md next to
    the published numbers of LERF, LangSplat and LangSplatV2."""

    def main(self) -> None:
        from rich.table import Table

        args = sys.argv[1:]
        prefix = "ns-vqff" if args[:1] == ["eval"] else "python -m vqff_ns.eval.cli"
        command = " ".join([prefix, *(shlex.quote(a) for a in args)])
        if self.scenes:
            _print_scenes(run_scenes(self, progress=True, command=command))
            return
        if self.protocol != "paper":
            _print_peers(run_peers(self, progress=True, command=command))
            return
        report = run_eval(self, progress=True, command=command)
        table = Table(title=f"eval: {report['input']['description']} vs {report['input']['originals']}")
        for col in ("metric", "ours", "paper"):
            table.add_column(col)
        paper = report["paper"]
        method = report["paper_method"]["name"]

        for name, fid in report["fidelity"].items():
            row = paper_row(method, name)
            p = paper["fidelity"]["rows"].get(row or "", {})
            table.add_row(
                f"fidelity {name} (reference / VQ-FF)",
                f"{fid['reference']:.3f} / {fid['vqff']:.3f}",
                f"{p['reference']:.3f} / {p['vqff']:.3f} ({row})" if p else "-",
            )
        for name, m in report["memory"]["sets"].items():
            row = paper_row(method, name)
            p = paper["memory_mb_per_frame"]["rows"].get(row or "", {})
            table.add_row(
                f"MB/frame {name} (codebook + indices)",
                f"{m['codebook_mb']:.3f} + {m['indices_mb']:.3f}",
                f"{p['codebook_mb']:.3f} + {p['indices_mb']:.3f}" if p else "-",
            )
        loc = report["localization"]
        if "methods" in loc:
            for m, r in loc["methods"].items():
                table.add_row(
                    f"localization {m} (accuracy / AP)",
                    f"{r['accuracy']:.3f} / {r['average_precision']:.3f}",
                    "curves only",
                )
        CONSOLE.print(table)
        CONSOLE.print(f"report: {report['outputs']['markdown']} and {report['outputs']['json']}")


def _print_peers(report: dict[str, Any]) -> None:
    from rich.table import Table

    if "converted" in report:
        CONSOLE.print(f"wrote {report['converted']} (train with: ns-train <method> --data {report['scene_dir']})")
        return
    table = Table(title=f"eval --protocol {report['protocol']}: {report['input']}")
    for col in ("protocol", "metric", "VQ-FF", "uncompressed"):
        table.add_column(col)
    keys = {
        "lerf-ovs": ("miou", "localization_accuracy", "localization_accuracy_median_tie"),
        "lerf-mask": ("miou", "mbiou"),
        "3d-ovs": ("miou", "accuracy"),
        "existence": ("average_precision",),
    }
    for name, r in report["protocols"].items():
        for key in keys[name]:
            vals = [r["methods"].get(m, {}).get(key) for m in ("vqff", "dense")]
            table.add_row(name, key, *("-" if v is None else f"{v:.3f}" for v in vals))
    CONSOLE.print(table)
    CONSOLE.print(f"report: {report['outputs']['markdown']} and {report['outputs']['json']}")


def _print_scenes(report: dict[str, Any]) -> None:
    from rich.table import Table

    table = Table(title=f"eval --protocol {report['protocol']}: {len(report['scenes'])} scenes and their mean")
    for col in ("protocol", "metric", "method", *report["scenes"], "mean"):
        table.add_column(col)
    for name, per_method in report["mean"].items():
        for method, metrics in per_method.items():
            for key, mean in metrics.items():
                vals = [report["per_scene"][s][name][method][key] for s in report["scenes"]]
                table.add_row(name, key, method, *(f"{100 * v:.1f}" for v in vals), f"{100 * mean:.1f}")
    CONSOLE.print(table)
    CONSOLE.print(f"report: {report['outputs']['markdown']} and {report['outputs']['json']}")


SCENE_KEY = "{scene}"
"""The placeholder of --scenes in path options."""
SCENE_METRICS = {
    "lerf-ovs": ("miou", "localization_accuracy", "localization_accuracy_median_tie"),
    "lerf-mask": ("miou", "mbiou"),
    "3d-ovs": ("miou", "miou_present", "accuracy"),
    "existence": ("average_precision",),
}
"""The per-scene numbers that --scenes averages (what the papers' 'overall' columns are means of)."""


def _for_scene(obj: Any, scene: str) -> tuple[Any, bool]:
    """A copy of a config with '{scene}' in every path replaced by ``scene``; and whether any path held it."""
    import dataclasses

    changes, found = {}, False
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            value, sub = _for_scene(value, scene)
            changes[f.name], found = value, found or sub
        elif isinstance(value, Path) and SCENE_KEY in str(value):
            changes[f.name], found = Path(str(value).replace(SCENE_KEY, scene)), True
    return dataclasses.replace(obj, **changes), found


def run_scenes(config: EvalConfig, progress: bool = True, command: str | None = None) -> dict[str, Any]:
    """One peer protocol on every scene of ``config.scenes`` (paths templated with '{scene}'), each scene's report
    under ``output_dir/<scene>/``, then ``scenes_report.json`` / ``.md``: per scene and the mean over scenes of each
    protocol's numbers, next to the published per-scene values. Raises ValueError for a config that names no
    '{scene}' path, a synthetic run or a protocol that is not one peer benchmark."""
    import dataclasses

    if config.protocol in ("paper", "peers") or config.synthetic:
        raise ValueError("--scenes scores one peer protocol (--protocol lerf-ovs, lerf-mask, 3d-ovs or existence) on "
                         "scenes you bring, not --synthetic or --protocol paper/peers")  # fmt: skip
    if len(set(config.scenes)) != len(config.scenes):
        raise ValueError(f"--scenes names a scene twice: {config.scenes}")
    out = Path(config.output_dir)
    per_scene: dict[str, dict[str, Any]] = {}
    for scene in config.scenes:
        sub, found = _for_scene(dataclasses.replace(config, scenes=[], output_dir=out / scene), scene)
        if not found:
            raise ValueError(
                f"--scenes {' '.join(config.scenes)}: no path option holds '{SCENE_KEY}' (write e.g. --vqff "
                f"'vqff/{SCENE_KEY}.vqff' --lerf-ovs.label-dir 'lerf_ovs/label/{SCENE_KEY}')"
            )
        report = run_peers(sub, progress=progress, command=command)
        per_scene[scene] = {
            name: {m: {k: r["methods"][m].get(k) for k in SCENE_METRICS[name]} for m in r["methods"]}
            for name, r in report["protocols"].items()
        }
    mean: dict[str, Any] = {}
    for name in per_scene[config.scenes[0]]:
        methods = set.intersection(*(set(per_scene[s][name]) for s in config.scenes))
        mean[name] = {
            m: {
                k: float(sum(per_scene[s][name][m][k] for s in config.scenes) / len(config.scenes))
                for k in SCENE_METRICS[name]
                if all(per_scene[s][name][m][k] is not None for s in config.scenes)
            }
            for m in sorted(methods)
        }
    report = {
        "protocol": config.protocol,
        "scenes": list(config.scenes),
        "command": command or "vqff_ns.eval.cli.run_scenes",
        "per_scene": per_scene,
        "mean": mean,
        "scene_reports": {s: str(out / s / "peers_report.json") for s in config.scenes},
        "published": PEERS.get(config.protocol),
        "outputs": {"json": str(out / "scenes_report.json"), "markdown": str(out / "scenes_report.md")},
    }
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "scenes_report.json", report)
    write_atomic(out / "scenes_report.md", scenes_markdown(report).encode())
    return report


# ---------------------------------------------------------------------- the peers' benchmarks: wiring
def _synthetic_layouts(config: EvalConfig, scene, views: list[int]) -> dict[str, Path]:
    """Writes the synthetic world in each requested peer layout (what a user would bring), for the loaders to read:
    one writer per protocol, the same ones ``benchmarks/peer_protocols_benchmark.py`` uses."""

    out = Path(config.output_dir)
    wanted = _wanted(config)
    paths: dict[str, Path] = {}
    frames = {i: scene.render_frame(i) for i in (range(scene.num_frames) if "3d-ovs" in wanted else views)}
    min_pixels = config.localization.min_pixels
    if "lerf-ovs" in wanted:
        label_dir = Path(config.lerf_ovs.label_dir or out / "lerf_ovs_synthetic" / "label" / "synthetic")
        paths["lerf-ovs"] = write_synthetic_lerf_ovs(label_dir, scene, frames, views, min_pixels)
    if "lerf-mask" in wanted:
        mask_dir = Path(config.lerf_mask.scene_dir or out / "lerf_mask_synthetic")
        paths["lerf-mask"] = write_synthetic_lerf_mask(mask_dir, scene, frames, views, min_pixels)
    if "3d-ovs" in wanted:
        scene_dir = Path(config.ovs3d.scene_dir or out / "ovs3d_synthetic")
        class_ids = {name: k for k, name in enumerate(scene.instance_names)}
        paths["3d-ovs"] = write_synthetic_ovs3d_scene(scene_dir, scene, frames, class_ids, views)
    if "existence" in wanted:
        paths["existence"] = write_synthetic_existence_labels(out / "existence_synthetic", scene)
    return paths


def _wanted(config: EvalConfig) -> tuple[str, ...]:
    return PEER_PROTOCOLS if config.protocol == "peers" else (config.protocol,)


def run_peers(config: EvalConfig, progress: bool = True, command: str | None = None) -> dict[str, Any]:
    """Runs the peers' benchmarks (``--protocol``) and writes ``peers_report.json`` / ``peers_report.md``.

    One pass over the frames that any protocol needs (labelled frames; every frame for existence), each frame's
    uncompressed maps loaded once and fed to every protocol; the VQ-FF side is codebook queries through the tables.
    Returns the report. Raises ValueError / FileNotFoundError for bad input.
    """
    import dataclasses
    import time

    import numpy as np
    import torch

    config.validate()
    out = Path(config.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    if config.protocol == "3d-ovs" and config.ovs3d.convert:
        path = ov.poses_bounds_to_transforms(config.ovs3d.scene_dir)
        return {"converted": str(path), "scene_dir": str(config.ovs3d.scene_dir)}
    device = check_device(config.device)
    wanted = _wanted(config)
    timings: dict[str, float] = {}
    given: dict[str, Any] | None = None
    pipeline = None
    if config.synthetic:
        vqff, source, _, quant = _make_synthetic(config, str(device), progress)
        timings["quantize_seconds"] = quant["quantize_seconds"]
        scene = source.extra["scene"]
        views = sample_views(scene.num_frames, config.num_views)
        t = time.perf_counter()
        layouts = _synthetic_layouts(config, scene, views)
        timings["write_layouts_seconds"] = time.perf_counter() - t
        given = dict(zip(scene.instance_names, scene.embeddings, strict=True))

        extra = [n for n in AVAILABLE_OBJECTS if n not in given]  # absent labels: unrelated unit vectors
        given.update(zip(extra, generic_negatives(scene.feature_dim, len(extra), seed=4321), strict=True))
        # Stand-in for LERF's canonical phrases ("object", "stuff"...: about as close to everything): the world's
        # mean embedding. Random unit vectors would leave most of every view above LangSplat's min-max threshold.
        mean = scene.embeddings.mean(0)
        synthetic_negatives = (mean / np.linalg.norm(mean))[None].astype(np.float32)
        description = f"synthetic world ({scene.num_frames} frames), written in each layout under {out}"
    else:
        vqff = VQFeatureField.load(Path(config.vqff))
        if config.features_dir is not None:
            source = precomputed_source(vqff, Path(config.features_dir), config.images_dir, config.set_name)
        else:
            source, pipeline = rendered_source(vqff, Path(config.load_config), out)
        layouts = {
            "lerf-ovs": config.lerf_ovs.label_dir,
            "lerf-mask": config.lerf_mask.scene_dir,
            "3d-ovs": config.ovs3d.scene_dir,
            "existence": config.existence.labels,
        }
        description = f"{Path(config.vqff).name} ({vqff.num_frames} frames) vs {source.description}"

    def inputs(sub, names: list[str]):
        set_name = sub.feature_set or vqff.default_set.name
        if set_name not in source.sets:
            raise ValueError(f"feature set {set_name!r} is not among the original maps' sets {sorted(source.sets)}")
        fs = vqff.feature_set(set_name)
        positives = _phrase_embeddings(sub, fs, names, given)
        if given is not None:
            return set_name, positives, synthetic_negatives
        return set_name, positives, _negatives(sub, fs)[0] if hasattr(sub, "negatives") else None

    jobs: dict[str, tuple[Any, str, dict[int, int]]] = {}  # protocol -> (accumulator, set, frame -> key)
    if "lerf-ovs" in wanted:
        frames = lo.load_lerf_ovs(layouts["lerf-ovs"])
        idx = lo.match_frames(frames, vqff.frame_names)
        set_name, positives, negatives = inputs(config.lerf_ovs, sorted({p for f in frames for p in f.prompts}))
        c = config.lerf_ovs
        acc = lo.LERFOVSAccumulator(
            frames, idx, positives, negatives, c.scales, c.threshold, c.kernel, c.majority_radius, c.variant
        )
        t = time.perf_counter()
        acc.add_vqff(vqff, set_name)
        timings["lerf-ovs VQ-FF queries"] = time.perf_counter() - t
        jobs["lerf-ovs"] = (acc, set_name, {i: k for k, i in enumerate(idx)})
    if "lerf-mask" in wanted:
        mask_views = lm.load_lerf_mask(layouts["lerf-mask"])
        idx = lm.match_views(mask_views, vqff.frame_names)
        set_name, positives, negatives = inputs(config.lerf_mask, sorted({p for v in mask_views for p in v.masks}))
        c = config.lerf_mask
        acc = lm.LERFMaskAccumulator(
            mask_views,
            idx,
            positives,
            negatives,
            c.scales,
            c.threshold,
            c.kernel,
            c.majority_radius,
            c.variant,
            c.dilation_ratio,
        )
        t = time.perf_counter()
        acc.add_vqff(vqff, set_name)
        timings["lerf-mask VQ-FF queries"] = time.perf_counter() - t
        jobs["lerf-mask"] = (acc, set_name, {i: k for k, i in enumerate(idx)})
    if "3d-ovs" in wanted:
        ovs = ov.load_ovs3d(layouts["3d-ovs"])
        lookup = {n: i for i, n in enumerate(vqff.frame_names)}
        missing = [v.name for v in ovs.views if v.name not in lookup]
        if missing:
            raise ValueError(
                f"the VQ-FF has no frame for the 3D-OVS views {missing[:5]} (frames: {vqff.frame_names[:3]})"
            )
        idx = [lookup[v.name] for v in ovs.views]
        set_name, positives, _ = inputs(config.ovs3d, ovs.classes)
        acc = ov.OVS3DAccumulator(ovs, idx, positives, vqff.image_size, config.ovs3d.scale)
        t = time.perf_counter()
        acc.add_vqff(vqff, set_name)
        timings["3d-ovs VQ-FF queries"] = time.perf_counter() - t
        jobs["3d-ovs"] = (acc, set_name, {i: k for k, i in enumerate(idx)})
    if "existence" in wanted:
        labels = ex.load_existence_labels(layouts["existence"])
        set_name, positives, negatives = inputs(config.existence, sorted(labels))
        acc = ex.ExistenceAccumulator(labels, positives, negatives, device)
        t = time.perf_counter()
        acc.add_vqff(QueryEngine(vqff, feature_set=set_name, device=device))
        timings["existence VQ-FF queries (all frames)"] = time.perf_counter() - t
        jobs["existence"] = (acc, set_name, {i: i for i in range(vqff.num_frames)})

    labelled = {n: [vqff.frame_names[i] for i in keys] for n, (_, _, keys) in jobs.items() if n != "existence"}
    warnings = held_out_warnings(labelled, None if pipeline is None else training_frame_names(pipeline))
    for line in warnings:
        CONSOLE.print(f"[yellow]warning:[/yellow] {line}")
    needed = sorted({i for _, _, keys in jobs.values() for i in keys})
    dense_seconds = {name: 0.0 for name in jobs}
    source.seconds, source.calls = 0.0, 0

    with _progress(progress) as bar, torch.no_grad():
        task = bar.add_task("uncompressed maps", total=len(needed))
        for i in needed:
            frame = source.frame(i)
            for name, (acc, set_name, keys) in jobs.items():
                if i in keys:
                    t = time.perf_counter()
                    acc.add_dense(keys[i], frame.features[set_name].to(device))
                    dense_seconds[name] += time.perf_counter() - t
            del frame
            bar.advance(task)
    for name, seconds in dense_seconds.items():
        timings[f"{name} uncompressed queries"] = seconds
    if source.calls:
        timings["uncompressed maps, per frame"] = source.seconds / source.calls

    report: dict[str, Any] = {
        "protocol": config.protocol,
        "synthetic": config.synthetic,
        "input": description,
        "originals": source.kind,
        "layouts": {k: str(v) for k, v in layouts.items() if k in wanted},
        "command": command or "vqff_ns.eval.cli.run_peers",
        "machine": machine_info(device)["summary"],
        "protocols": {
            name: acc.report(vqff.num_frames) if name == "existence" else acc.report()
            for name, (acc, _, _) in jobs.items()
        },
        "timings": timings,
        "warnings": warnings,
        "published": {k: PEERS[k] for k in wanted},
        "config": dataclasses.asdict(config),
    }
    report["outputs"] = {"json": str(out / "peers_report.json"), "markdown": str(out / "peers_report.md")}
    if config.plots and "existence" in report["protocols"]:
        path = ex.plot_existence(report["protocols"]["existence"], out / "plots" / "existence_pr.png")
        report["outputs"]["existence_plot"] = str(path)
    write_json(out / "peers_report.json", report)
    write_atomic(out / "peers_report.md", peers_markdown(report).encode())
    return report


def entrypoint() -> None:
    """``python -m vqff_ns.eval.cli``: the same command as ``ns-vqff eval``, same clean errors."""
    import tyro

    sys.exit(run_cli(tyro.cli(Eval)))


if __name__ == "__main__":
    entrypoint()
