"""The peers' protocols on the world-CLIP world (issues 17, 26): LERF-OVS, LERF-Mask, 3D-OVS and scene-level
existence, VQ-FF vs rendering the field, each run through the code of ``ns-vqff eval --protocol ...`` on the dataset
layouts a user brings, written from the synthetic room by the writers ``ns-vqff eval --synthetic`` uses.

1. The room of :mod:`vqff_ns.recipes.grounding` (``room_scene``) is written as a nerfstudio dataset without
   features, and ``vqff-lerf-tiny`` is trained through the CLIP-pyramid teacher encoded by the shipped world CLIP
   (``world_clip_trainer_config``; or ``--reuse-run`` a previous run). No ground-truth feature is used anywhere.
2. The run is exported (``ns-vqff export``'s code, every view) to ``world.vqff``; its feature set records the world
   CLIP, so prompts are embedded by its text tower and the negatives are LERF's canonical phrases, as for a user.
3. The scene is written in each protocol's on-disk layout: LERF-OVS (``<scene>/images/`` + ``label/<scene>/
   frame_XXXXX.json`` with polygons traced from the ground-truth instance masks, next to ``frame_XXXXX.jpg``),
   LERF-Mask (``test_mask/<view>/<prompt>.png``), 3D-OVS (``images/``, ``segmentations/classes.txt``, ``segmentations/<view>/<class>.png``, LLFF
   ``poses_bounds.npy`` from the synthetic cameras), existence (``labels.yaml``: the placed objects true; unplaced
   catalogue objects, held-out and trained absent things false).
4. Each protocol runs through :func:`vqff_ns.eval.cli.run_peers` (``--vqff world.vqff --load-config <run>``): the
   VQ-FF side is codebook queries read through the tables, the reference renders each view from the field.

    python benchmarks/peer_protocols_benchmark.py --work-dir /tmp/peers [--reuse-run /tmp/peers [--reuse-export]] \\
        --output benchmarks/results/peer_protocols_world_cpu.json

Writes the JSON report (every protocol's report, per-view numbers, timings, machine) and, next to it, the Markdown
tables (ours marked synthetic, beside the published numbers).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from grounding_benchmark import machine  # noqa: E402 - benchmarks/ is on sys.path when run as a script

LERF_OVS_WIDTH = 986
"""Width in pixels of the LERF-OVS label images LangSplat's 30-pixel mean filter was made for (about a thousand;
figurines is 986 x 728 - an assumption, not read from the release here). ``--kernel scaled`` keeps the filter's
share of the image width."""
ABSENT = ("dog", "banana", "car")
"""Absent labels beyond the unplaced catalogue objects: "dog" and "banana" never trained by the world CLIP, "car"
trained as an absent thing (as ``vqff_ns.recipes.grounding.DEFAULT_ABSENT``)."""
WORLD_NOTE = (
    "Ours are on the synthetic world, written in each dataset's layout: a vqff-lerf-tiny field trained through the "
    "CLIP-pyramid teacher of the shipped world CLIP (a 64-d CLIP of the synthetic world) on the rendered images, no "
    "ground-truth feature; prompts through its text tower, LERF's canonical negatives. They check each protocol end "
    "to end on a text-grounded field and compare the VQ-FF with rendering that field; they do not rank methods: "
    "published numbers are on the real datasets with CLIP ViT-B/16."
)
WALL = "wall"
"""3D-OVS class name of the scene's instance 0 ("background": the walls and the ceiling), in the world CLIP's
words."""


def find_run(path: Path) -> Path:
    """config.yml of a run: the file itself, or the newest ``outputs/**/config.yml`` under a work dir."""
    path = Path(path)
    if path.is_file():
        return path
    runs = sorted(path.glob("outputs/**/config.yml"), key=lambda p: p.stat().st_mtime)
    if not runs:
        raise FileNotFoundError(f"no outputs/**/config.yml under {path}: give a run's config.yml to --reuse-run")
    return runs[-1]


def train_or_reuse(work: Path, gconfig, reuse: Path | None, device: str) -> tuple[Path, Path, float | None]:
    """(scene dir, run config.yml, training seconds or None): the room written and trained, or a previous run."""
    from vqff_ns.recipes.grounding import room_scene, world_clip_trainer_config
    from vqff_ns.recipes.pipeline import write_scene
    from vqff_ns.recipes.training import train

    if reuse is not None:
        run = find_run(reuse)
        data = Path(_recorded_data(run))
        if not (data / "transforms.json").is_file():
            raise FileNotFoundError(f"{run} was trained on {data}, which is gone: train again without --reuse-run")
        return data, run, None  # reused
    t = time.perf_counter()
    scene_dir = write_scene(room_scene(gconfig), work / "scene", None, write_features=False, overwrite=True)
    # On every view (the recipe's train_on_every_view): the peers score views they trained on.
    run = train(world_clip_trainer_config(scene_dir, work / "outputs", gconfig, device))
    return scene_dir, run, time.perf_counter() - t


def _recorded_data(run: Path) -> str:
    from vqff_ns.runs import read_run_config

    return str(read_run_config(run).pipeline.datamanager.data)


def export(run: Path, output: Path, gconfig, device: str) -> tuple[Path, float]:
    """``ns-vqff export`` of every view (as ``run_grounding``: 1/downscale, export_scales CLIP scales)."""
    from vqff_ns.export.exporter import ExportConfig, export_pipeline
    from vqff_ns.quantize.config import paper_preset
    from vqff_ns.quantize.superpixels import SuperpixelConfig
    from vqff_ns.runs import load_run

    t = time.perf_counter()
    pipeline = load_run(run, device=device).pipeline
    config = ExportConfig(
        load_config=run,
        output=output,
        split="all",
        downscale=gconfig.downscale,
        scales=np.linspace(0.0, 1.5, gconfig.export_scales).tolist(),
        quantizer=paper_preset(superpixels=SuperpixelConfig(n_superpixels=gconfig.n_superpixels)),
    )
    output.unlink(missing_ok=True)
    export_pipeline(pipeline, config, progress=False)
    return output, time.perf_counter() - t


def _exported_from(path: Path) -> str | None:
    from vqff_ns.vqff import VQFeatureField

    return VQFeatureField.load(path).metadata.get("load_config")


# ---------------------------------------------------------------------- the layouts
def labelled_views(num_frames: int, count: int) -> list[int]:
    """``count`` views spread over the arc (stride N / count, as the paper's view sampling)."""
    from vqff_ns.eval.fidelity import sample_views

    return sample_views(num_frames, count)


def write_layouts(root: Path, scene, views: list[int], min_pixels: int) -> dict[str, Path]:
    """Writes the world in the four layouts under ``root`` with the writers ``ns-vqff eval --synthetic`` uses;
    returns protocol -> what ``ns-vqff eval`` is given."""
    from vqff_ns.eval.existence import write_synthetic_existence_labels
    from vqff_ns.eval.lerf_mask import write_synthetic_lerf_mask
    from vqff_ns.eval.lerf_ovs import write_synthetic_lerf_ovs
    from vqff_ns.eval.ovs3d import write_synthetic_ovs3d_scene

    frames = [scene.render_frame(i) for i in range(scene.num_frames)]
    ids = {name: k for k, name in enumerate(scene.instance_names)}
    # LERF-OVS: the scene's images + COLMAP sparse/0 (what the field is trained on) and label/<scene>/.
    label_dir = write_synthetic_lerf_ovs(
        root / "lerf_ovs" / "label" / "world", scene, frames, views, min_pixels, scene_dir=root / "lerf_ovs" / "world"
    )
    mask_dir = write_synthetic_lerf_mask(root / "lerf_mask" / "world", scene, frames, views, min_pixels)
    # 3D-OVS: every pixel is one class - the objects, the floor, and the walls/ceiling as "wall".
    names = {**{n: n for n in scene.object_names}, "floor": "floor", "background": WALL}
    by_class = {names[n]: ids[n] for n in scene.instance_names}
    ovs = write_synthetic_ovs3d_scene(root / "ovs3d" / "world", scene, frames, by_class, views)
    existence = write_synthetic_existence_labels(root / "existence" / "world", scene, ABSENT)
    return {"lerf-ovs": label_dir, "lerf-mask": mask_dir, "3d-ovs": ovs, "existence": existence}


# ---------------------------------------------------------------------- the protocols
def protocol_configs(work: Path, vqff: Path, run: Path, layouts: dict[str, Path], label_width: int, device: str):
    """name -> (EvalConfig, the equivalent ``ns-vqff eval`` command line)."""
    from vqff_ns.eval.config import EvalConfig, ExistenceConfig, LERFMaskConfig, LERFOVSConfig, OVS3DConfig

    scaled = max(1, round(30 * label_width / LERF_OVS_WIDTH))
    common = {"vqff": vqff, "load_config": run, "device": device}
    runs = {
        "lerf-ovs": (
            "lerf_ovs",
            LERFOVSConfig(label_dir=layouts["lerf-ovs"], kernel=scaled, majority_radius=1),
            ["--lerf-ovs.label-dir", layouts["lerf-ovs"], "--lerf-ovs.kernel", scaled, "--lerf-ovs.majority-radius", 1],
        ),
        "lerf-ovs-v2": (  # LangSplatV2's eval_lerf.py post-processing, its 29 px scaled as LangSplat's 30
            "lerf_ovs",
            LERFOVSConfig(label_dir=layouts["lerf-ovs"], variant="langsplat-v2", kernel=scaled, majority_radius=1),
            [
                "--lerf-ovs.label-dir",
                layouts["lerf-ovs"],
                "--lerf-ovs.variant",
                "langsplat-v2",
                "--lerf-ovs.kernel",
                scaled,
                "--lerf-ovs.majority-radius",
                1,
            ],
        ),  # fmt: skip
        "lerf-ovs-literal": (  # LangSplat's pixels as they are, on a label image a tenth of LERF-OVS's width
            "lerf_ovs",
            LERFOVSConfig(label_dir=layouts["lerf-ovs"]),
            ["--lerf-ovs.label-dir", layouts["lerf-ovs"]],
        ),
        "lerf-mask": (
            "lerf_mask",
            LERFMaskConfig(scene_dir=layouts["lerf-mask"], kernel=scaled, majority_radius=1),
            [
                "--lerf-mask.scene-dir",
                layouts["lerf-mask"],
                "--lerf-mask.kernel",
                scaled,
                "--lerf-mask.majority-radius",
                1,
            ],
        ),
        "3d-ovs": ("ovs3d", OVS3DConfig(scene_dir=layouts["3d-ovs"]), ["--ovs3d.scene-dir", layouts["3d-ovs"]]),
        "existence": (
            "existence",
            ExistenceConfig(labels=layouts["existence"]),
            ["--existence.labels", layouts["existence"]],
        ),
    }
    out = {}
    for name, (key, sub, flags) in runs.items():
        protocol = name.removesuffix("-literal").removesuffix("-v2")
        config = EvalConfig(output_dir=work / "eval" / name, protocol=protocol, **common, **{key: sub})
        command = ["ns-vqff", "eval", "--protocol", protocol, "--vqff", vqff, "--load-config", run, *flags]
        command += ["--output-dir", config.output_dir, "--device", device]
        out[name] = (config, " ".join(shlex.quote(str(a)) for a in command))
    return out


def per_view(reports: dict[str, Any], views: list[str]) -> list[dict[str, Any]]:
    """Per labelled view: LERF-OVS mIoU / localization and 3D-OVS mIoU, VQ-FF and the rendered field."""
    rows = []
    lerf = reports["lerf-ovs"]["protocols"]["lerf-ovs"]
    ovs = reports["3d-ovs"]["protocols"]["3d-ovs"]
    for view in views:
        pairs = [p for p in lerf["pairs"] if p["frame"] == view]
        row: dict[str, Any] = {"view": view, "prompts": len(pairs)}
        for m in ("vqff", "dense"):
            row[f"lerf_ovs_iou_{m}"] = float(np.mean([p[m]["iou"] for p in pairs])) if pairs else None
            row[f"lerf_ovs_loc_{m}"] = float(np.mean([p[m]["hit"] for p in pairs])) if pairs else None
            row[f"ovs3d_miou_{m}"] = ovs["methods"][m]["view_miou"].get(view)
            row[f"ovs3d_miou_present_{m}"] = ovs["methods"][m].get("view_miou_present", {}).get(view)
        rows.append(row)
    return rows


def diagnostics(vqff, run: Path, views: list[int], work: Path) -> dict[str, Any]:
    """What explains a VQ-FF / rendering gap: per labelled view the share of pixels whose rendered CLIP feature is
    all zero (rays the field gives no language feature, e.g. through empty space beyond its scene box), and per
    scale the codebook rows that are all zero."""
    import torch

    from vqff_ns.eval.sources import rendered_source

    fs = vqff.default_set
    norms = np.linalg.norm(fs.codebook.astype(np.float32), axis=1)
    bounds = [*map(int, fs.scale_offsets[: fs.num_scales]), len(norms)]
    zero_rows = [int((norms[a:b] < 1e-3).sum()) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    source, _ = rendered_source(vqff, run, work / "eval" / "diagnostics")
    zero_pixels = {}
    with torch.no_grad():
        for i in views:
            maps = source.frame(i).features[fs.name].float()  # [M, H, W, D]
            zero_pixels[vqff.frame_names[i]] = float((maps.norm(dim=-1) < 1e-6).float().mean())
    return {
        "codebook_rows_per_scale": [b - a for a, b in zip(bounds[:-1], bounds[1:], strict=True)],
        "codebook_zero_rows_per_scale": zero_rows,
        "zero_feature_pixel_fraction": zero_pixels,
    }


def markdown(result: dict[str, Any]) -> str:
    from vqff_ns.eval.report import peers_markdown

    reports = result["protocols"]
    header = {
        **reports["lerf-ovs"],
        "protocol": "peers",
        "synthetic": True,
        "synthetic_note": WORLD_NOTE,
        "input": "the world-CLIP world (vqff-lerf-tiny trained on world-CLIP pyramid tiles of the synthetic room)",
        "command": result["command"],
        "protocols": {k: reports[k]["protocols"][k] for k in ("lerf-ovs", "lerf-mask", "3d-ovs", "existence")},
        "timings": {},
    }
    out = [peers_markdown(header), ""]
    lit = reports["lerf-ovs-literal"]["protocols"]["lerf-ovs"]
    out += [
        "## LERF-OVS with LangSplat's literal pixel sizes",
        "",
        f"{lit['kernel']} px mean filter and {2 * lit['majority_radius'] + 1} px vote on {result['label_size'][1]} px "
        f"wide labels (the table above scales them to the width: {reports['lerf-ovs']['protocols']['lerf-ovs']['kernel']}"
        " px, 3 px vote).",
        "",
        "| method | mIoU | localization, any tie (LangSplat's) | localization, median tie (the VQ-FF authors') |",
        "| --- | --- | --- | --- |",
    ]
    names = {"vqff": "VQ-FF (codebook query)", "dense": "the field rendered per view"}
    for m, v in lit["methods"].items():
        out.append(
            f"| ours, {names[m]} (synthetic) | {100 * v['miou']:.1f} | {100 * v['localization_accuracy']:.1f} | "
            f"{100 * v['localization_accuracy_median_tie']:.1f} |"
        )
    if "lerf-ovs-v2" in reports:
        v2 = reports["lerf-ovs-v2"]["protocols"]["lerf-ovs"]
        out += [
            "",
            "## LERF-OVS with LangSplatV2's post-processing (--lerf-ovs.variant langsplat-v2)",
            "",
            f"{v2['kernel']} px AvgPool2d mean of the in-image pixels and a {2 * v2['majority_radius'] + 1} px average "
            "vote > 0.5 (eval_lerf.py's 29 px and 7 px, scaled to the label width as above).",
            "",
            "| method | mIoU | localization, any tie | localization, median tie |",
            "| --- | --- | --- | --- |",
        ]
        for m, v in v2["methods"].items():
            out.append(
                f"| ours, {names[m]} (synthetic) | {100 * v['miou']:.1f} | {100 * v['localization_accuracy']:.1f} | "
                f"{100 * v['localization_accuracy_median_tie']:.1f} |"
            )
    out += ["", "## Per labelled view (VQ-FF / rendered field)", ""]
    out += [
        "| view | prompts | LERF-OVS IoU | LERF-OVS loc. | 3D-OVS mIoU (all classes) | 3D-OVS mIoU (classes in view) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]

    def pair(row, key):
        a, b = row[f"{key}_vqff"], row[f"{key}_dense"]
        return "-" if a is None or b is None else f"{100 * a:.1f} / {100 * b:.1f}"

    for row in result["per_view"]:
        out.append(
            f"| {row['view']} | {row['prompts']} | {pair(row, 'lerf_ovs_iou')} | {pair(row, 'lerf_ovs_loc')} | "
            f"{pair(row, 'ovs3d_miou')} | {pair(row, 'ovs3d_miou_present')} |"
        )
    diag = result["diagnostics"]
    out += [
        "",
        "Rendered pixels with an all-zero CLIP feature, per labelled view: "
        + ", ".join(f"{k} {100 * v:.0f}%" for k, v in diag["zero_feature_pixel_fraction"].items())
        + f". All-zero codebook rows per scale: {diag['codebook_zero_rows_per_scale']} of "
        f"{diag['codebook_rows_per_scale']}.",
    ]
    out += ["", "## Timings (seconds, loaded shared machine)", "", "| step | seconds |", "| --- | --- |"]
    out += [f"| {k} | {'reused' if v is None else f'{v:.1f}'} |" for k, v in result["timings_s"].items()]
    for name, r in reports.items():
        out += [f"| {name}: {k} | {v:.2f} |" for k, v in r["timings"].items()]
    return "\n".join(out) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work-dir", type=Path, required=True, help="scene, run, layouts, VQ-FF, eval outputs")
    parser.add_argument("--output", type=Path, default=Path("peer_protocols.json"), help="JSON report (+ .md)")
    parser.add_argument("--reuse-run", type=Path, default=None, help="a run's config.yml, or a work dir holding one")
    parser.add_argument("--reuse-export", action="store_true", help="keep work-dir/world.vqff if made from the run")
    parser.add_argument("--iterations", type=int, default=600, help="training iterations (GroundingConfig's)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--views", type=int, default=6, help="labelled views (LERF-OVS and 3D-OVS)")
    parser.add_argument("--min-pixels", type=int, default=20, help="smallest labelled object (label pixels)")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()

    import torch

    from vqff_ns.eval.cli import run_peers
    from vqff_ns.recipes.grounding import GroundingConfig, room_scene

    torch.set_num_threads(args.threads)
    info = machine()
    t0 = time.perf_counter()
    work = args.work_dir
    work.mkdir(parents=True, exist_ok=True)
    gconfig = GroundingConfig(iterations=args.iterations, num_threads=args.threads)
    scene = room_scene(gconfig)
    timings: dict[str, float | None] = {}
    scene_dir, run, timings["train_s"] = train_or_reuse(work, gconfig, args.reuse_run, args.device)
    vqff = work / "world.vqff"
    if args.reuse_export and vqff.is_file() and _exported_from(vqff) == str(run.resolve()):
        timings["export_s"] = None  # reused
    else:
        vqff, timings["export_s"] = export(run, vqff, gconfig, args.device)

    t = time.perf_counter()
    views = labelled_views(scene.num_frames, args.views)
    layouts = write_layouts(work / "datasets", scene, views, args.min_pixels)
    timings["write_layouts_s"] = time.perf_counter() - t

    reports, commands = {}, {}
    for name, (config, command) in protocol_configs(
        work, vqff, run, layouts, gconfig.image_size[1], args.device
    ).items():
        t = time.perf_counter()
        reports[name] = run_peers(config, progress=False, command=command)
        timings[f"{name}_s"] = time.perf_counter() - t
        commands[name] = command
        print(f"{name}: {time.perf_counter() - t:.1f} s", flush=True)
    timings["wall_s"] = time.perf_counter() - t0

    from vqff_ns.vqff import VQFeatureField

    frame_names = [scene.frame_names[i] for i in views]
    vq = VQFeatureField.load(vqff)
    result = {
        "command": " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv]),
        "machine": {**info, "load_average_at_end": list(os.getloadavg()) if hasattr(os, "getloadavg") else None},
        "torch_threads": args.threads,
        "run": str(run),
        "scene_dir": str(scene_dir),
        "vqff": str(vqff),
        "encoder": vq.default_set.encoder,
        "map_size": list(vq.image_size),
        "scales": vq.default_set.num_scales,
        "label_size": list(gconfig.image_size),
        "labelled_views": frame_names,
        "layouts": {k: str(v) for k, v in layouts.items()},
        "commands": commands,
        "timings_s": timings,
        "protocols": reports,
        "per_view": per_view(reports, frame_names),
        "diagnostics": diagnostics(vq, run, views, work),
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(result, indent=2, default=str))
    args.output.with_suffix(".md").write_text(markdown(result))
    print(args.output.with_suffix(".md").read_text())
    print(f"wrote {args.output} and {args.output.with_suffix('.md')}")


if __name__ == "__main__":
    main()
