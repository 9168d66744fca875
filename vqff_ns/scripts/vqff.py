"""``ns-vqff``: build, inspect and query Vector-Quantized Feature Fields.

One dataclass per subcommand, each with a thin ``main()`` over library functions.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal, Union

import tyro
from rich.console import Console
from rich.table import Table

from vqff_ns.data.depth import DepthFrames, load_cameras
from vqff_ns.data.precomputed import PrecomputedFeatures, features_encoder_spec
from vqff_ns.distributed import distributed_session
from vqff_ns.encoders.openclip import OpenCLIPEncoderConfig
from vqff_ns.eqa.cli import EQABatch, SelectFrames
from vqff_ns.errors import InputError, run_cli
from vqff_ns.eval.cli import Eval
from vqff_ns.export.exporter import ExportConfig, export
from vqff_ns.identity import SCENE_KEY, scene_record
from vqff_ns.lifting.cli import Composite
from vqff_ns.quantize.config import QuantizerConfig
from vqff_ns.quantize.quantizer import FeatureSetInfo, quantize_frames
from vqff_ns.quantize.shards import check_output
from vqff_ns.query.io import load_query_embeddings, query_record, write_query_outputs
from vqff_ns.query.masks import QueryEngine
from vqff_ns.query.relevancy import resolve_threshold
from vqff_ns.recipes.pipeline import ENCODER_SPEC_FILE, write_synthetic_dataset
from vqff_ns.scripts.points import Points
from vqff_ns.scripts.presets import (
    DEFAULT_PRESET,
    PresetFlag,
    QuantizerFlags,
    checked,
    checks_deferred,
    default_device,
    mark_parsed,
    on_preset,
    preset_in,
    preset_quantizer,
    resolve_preset,
)
from vqff_ns.synthetic.world_clip.train import WorldCLIPTrainConfig
from vqff_ns.vqff import VQFeatureField

CONSOLE = Console(width=120)


@dataclass
class EncoderArgs:
    """The open_clip model whose embedding space the features live in (lets `query --prompt` embed text)."""

    clip_model: str | None = None
    """open_clip model name, e.g. ViT-B-16; None when the features come from no CLIP model."""
    clip_pretrained: str | None = None
    """open_clip pretrained tag (e.g. laion2b_s34b_b88k) or path to a local checkpoint; None = random init."""
    clip_model_config: Path | None = None
    """JSON model config to register for a custom architecture."""

    def spec(self, device: str = "cpu") -> dict | None:
        if self.clip_model is None:
            return None

        encoder = OpenCLIPEncoderConfig(
            model_name=self.clip_model, pretrained=self.clip_pretrained, model_config=self.clip_model_config
        ).setup(device=device)
        return encoder.spec()


@dataclass
class Quantize:
    """Quantize your own per-image feature maps (features-dir/<image stem>.npy, [M, H, W, D] or [H, W, D])."""

    images_dir: Path
    """Folder of the RGB frames (superpixels are computed on them)."""
    features_dir: Path
    """Folder of <image stem>.npy feature maps."""
    output: Path
    """Output .vqff file."""
    scales: list[float] | None = None
    """Scale value of each of the M maps (default 0..M-1)."""
    set_name: str = "features"
    """Name of the feature set in the file."""
    depth_dir: Path | None = None
    """Optional folder of <image stem>.npy depth maps [h, w] (any resolution of the images' aspect ratio), stored as
    the file's depth set for `ns-vqff points` (needs --cameras); a frame without one is stored without depth."""
    cameras: Path | None = None
    """The scene's nerfstudio transforms.json (pinhole intrinsics, camera-to-world poses): the cameras of
    --depth-dir's maps; points come out in its frame and units."""
    depth_type: Literal["z", "ray"] = "z"
    """What --depth-dir's maps hold: z-depth along the viewing axis (depth sensors, nerfstudio's depth_file_path) or
    the distance along each pixel's ray."""
    depth_scale: float = 1.0
    """Multiplies --depth-dir's values into the units of --cameras' poses (e.g. 0.001 for millimetres)."""
    preset: PresetFlag = DEFAULT_PRESET
    quantizer: QuantizerFlags = field(default_factory=preset_quantizer)
    encoder: Annotated[EncoderArgs, tyro.conf.OmitArgPrefixes] = field(default_factory=EncoderArgs)
    resume: bool = False
    """Continue an interrupted run from its last finished batch (with any number of torchrun ranks)."""
    overwrite: bool = False
    """Replace an existing --output (without it an existing file is refused)."""
    backend: Literal["nccl", "gloo"] | None = None
    """torch.distributed backend under torchrun (default: nccl on CUDA, gloo on CPU); unused in one process."""

    def main(self) -> None:
        # Settings that cannot work are refused here, before any work.
        config = checked(resolve_preset(self.preset, self.quantizer))
        check_output(self.output, resume=self.resume, overwrite=self.overwrite)
        with distributed_session(config.device, self.backend) as ctx:
            self._run(config, ctx)

    def _run(self, config, ctx) -> None:
        source = PrecomputedFeatures(self.images_dir, self.features_dir, set_name=self.set_name)
        frames, depth_job = self._with_depth(source)
        scales = self.scales if self.scales is not None else [float(i) for i in range(source.num_scales)]
        if len(scales) != source.num_scales:
            raise InputError(f"--scales has {len(scales)} values but the feature maps have {source.num_scales} scales")
        size = (source.height, source.width)
        config.fitted(*config.label_size(source.image_size, size), size)  # before any work
        # The encoder recorded beside the features (ns-vqff synth writes it) wins; a contradicting --clip-model fails.
        spec = features_encoder_spec(self.features_dir, self.encoder.spec())
        if spec is not None and spec.get("dim") not in (None, source.dim):
            raise InputError(
                f"encoder {spec.get('model_name')} gives {spec['dim']}-d embeddings; features are {source.dim}-d"
            )
        t = time.perf_counter()
        vqff = quantize_frames(
            frames,
            len(source),
            {self.set_name: FeatureSetInfo(scales=scales, encoder=spec)},
            config,
            self.output,
            metadata={
                "images_dir": str(Path(self.images_dir).resolve()),
                "image_files": [p.name for p in source.images],
                "source_image_size": list(source.image_size),
                # Scene identity (count, size, content hashes): query/composite refuse another scene's images.
                SCENE_KEY: scene_record(source.images, source.image_size, source.frame_names) if ctx.is_main else None,
            },
            # Names, sizes and mtimes of the feature files: resuming over regenerated features is refused.
            job={
                "features": source.fingerprint(),
                "features_dir": str(Path(self.features_dir).resolve()),
                **depth_job,
            },
            resume=self.resume,
            distributed=ctx,
            frame_size=(source.height, source.width),
        )
        if not ctx.is_main:
            return
        ranks = f", {ctx.world_size} ranks" if ctx.is_distributed else ""
        CONSOLE.print(
            f"[green]wrote[/green] {self.output} ({vqff.num_frames} frames, {time.perf_counter() - t:.1f} s{ranks})"
        )
        print_info(vqff, self.output)

    def _with_depth(self, source):
        """The frame source with --depth-dir's depth and --cameras' poses, and what the resume job records of them
        (nothing without --depth-dir: the job, and so the file, as before)."""
        if self.depth_dir is None:
            if self.cameras is not None:
                raise InputError("--cameras is the cameras of --depth-dir's depth maps: pass --depth-dir too")
            return source, {}
        if self.cameras is None:
            raise InputError(
                "--depth-dir needs the cameras of its depth maps: pass --cameras transforms.json (nerfstudio's)"
            )

        frames = DepthFrames(source, self.depth_dir, load_cameras(self.cameras), self.depth_type, self.depth_scale)
        if frames.missing:
            CONSOLE.print(
                f"[bold yellow]warning:[/bold yellow] {len(frames.missing)} of {len(frames)} frames have no depth map "
                f"in {self.depth_dir} (e.g. {frames.missing[0]}.npy); they are stored without depth",
                highlight=False,
            )
        job = {
            "depth": frames.fingerprint(),
            "depth_dir": str(Path(self.depth_dir).resolve()),
            "cameras": str(Path(self.cameras).resolve()),
            "depth_type": self.depth_type,
            "depth_scale": self.depth_scale,
        }
        return frames, job


@dataclass
class Query:
    """Score a VQ-FF against a text prompt or an embedding: per-frame masks, overlays and a summary."""

    vqff: Path
    """The .vqff file."""
    output_dir: Path
    """Where masks (<frame name>.png), overlays/ and summary.json go; a previous query's outputs there are replaced,
    other files are never overwritten."""
    prompt: str | None = None
    """Text query (needs the file's encoder); give this or --embedding."""
    embedding: Path | None = None
    """A .npy query embedding [D] instead of a prompt."""
    negatives: Path | None = None
    """A .npy [Q, D] of negative embeddings (default: LERF's canonical phrases through the file's encoder)."""
    threshold: float | None = None
    """Mask = relevancy > threshold, in [0, 1); default: the threshold recorded in the file (0.85 for features of a
    random-weight CLIP, 0.5 otherwise), else 0.5."""
    feature_set: str | None = None
    """Feature set to query (default: the first)."""
    overlays: bool = True
    """Also write relevancy heat-map overlays."""
    images_dir: Path | None = None
    """RGB frames for overlays (default: the folder recorded in the file, if any); refused when they are not the
    file's frames (content hashes, or names and aspect ratio for files without them)."""
    device: str = "cpu"
    """Device for scoring ('cuda' is cuda:LOCAL_RANK under torchrun)."""
    backend: Literal["nccl", "gloo"] | None = None
    """torch.distributed backend under torchrun, where ranks share the codebook scoring (default: nccl on CUDA,
    gloo on CPU); unused in one process."""

    def main(self) -> None:
        with distributed_session(self.device, self.backend) as ctx:
            self._run(ctx)

    def _run(self, ctx) -> None:
        import warnings

        t0 = time.perf_counter()
        vqff = VQFeatureField.load(self.vqff)
        threshold, source = resolve_threshold(self.threshold, vqff.metadata)
        t1 = time.perf_counter()
        engine = QueryEngine(vqff, feature_set=self.feature_set, device=self.device, distributed=ctx)
        positive, negatives = load_query_embeddings(engine, self.prompt, self.embedding, self.negatives)
        t2 = time.perf_counter()
        result = engine.query(positive, negatives, threshold=threshold)
        result.timings = {"load_file": t1 - t0, "embed_text": t2 - t1, **result.timings}
        if not ctx.is_main:  # every rank has the result; one writes it
            return
        record = query_record(
            self.vqff, engine.feature_set.name, self.prompt, self.embedding, self.negatives, threshold, source
        )
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", UserWarning)
            write_query_outputs(
                result, vqff, self.output_dir, overlays=self.overlays, images_dir=self.images_dir, query=record
            )
        for warning in caught:
            CONSOLE.print(f"[bold yellow]warning:[/bold yellow] {warning.message}", highlight=False, soft_wrap=True)
        n_hit = int((result.mask_area > 0).sum())
        CONSOLE.print(
            f"[green]query[/green] {self.prompt or self.embedding} at threshold {threshold:g} ({source}): "
            f"{n_hit}/{vqff.num_frames} frames with a mask; "
            f"scores for all frames in {1e3 * (result.timings['score_codebook'] + result.timings['gather_tables']):.1f} ms; "
            f"outputs in {self.output_dir}"
        )


@dataclass
class Export:
    """Render every view of a trained run batch by batch and quantize it into a VQ-FF (resumable)."""

    config: Annotated[
        ExportConfig, tyro.conf.OmitArgPrefixes, tyro.conf.arg(name="", constructor=checks_deferred(ExportConfig))
    ]
    """What to render and how to quantize it: the library's ExportConfig, one flag per field (its quantizer's
    defaults: the --preset's; --device: CUDA when available, else the CPU)."""
    preset: PresetFlag = DEFAULT_PRESET
    overwrite: bool = False
    """Replace an existing --output (without it an existing file is refused)."""
    backend: Literal["nccl", "gloo"] | None = None
    """torch.distributed backend under torchrun (default: nccl on CUDA, gloo on CPU); unused in one process."""

    def main(self) -> None:
        # Everything that can be refused is refused before the run loads (minutes on a big scene).
        config = self.checked_config()
        check_output(config.output, resume=config.resume, overwrite=self.overwrite)
        # eval_setup renders on CUDA whenever it exists: one GPU per rank then.
        with distributed_session(default_device(), self.backend) as ctx:
            self._run(ctx, config)

    def checked_config(self) -> ExportConfig:
        """The ExportConfig to run: the flags' values on the --preset's quantizer, checked (a value that cannot work
        raises the one-line error)."""
        quantizer = checked(resolve_preset(self.preset, self.config.quantizer))
        config = checked(self.config)
        return config if config.quantizer == quantizer else dataclasses.replace(config, quantizer=quantizer)

    def _run(self, ctx, config: ExportConfig) -> None:
        vqff, stats = export(config, progress=ctx.is_main, distributed=ctx)
        if not ctx.is_main:
            return
        ranks = f" on {stats.ranks} ranks (stage seconds summed over ranks)" if stats.ranks > 1 else ""
        table = Table(
            title=f"export: {stats.frames} frames in {stats.total_s:.1f} s ({stats.total_s / stats.frames:.3f} s/frame)"
            + ranks
        )
        table.add_column("stage")
        table.add_column("s total")
        table.add_column("s/frame")
        for stage, seconds in stats.stages.items():
            table.add_row(stage, f"{seconds:.2f}", f"{seconds / stats.frames:.4f}")
        if stats.peak_gpu_bytes is not None:
            table.add_row("peak GPU memory", f"{stats.peak_gpu_bytes / 2**30:.2f} GiB", "")
        CONSOLE.print(table)
        print_info(vqff, config.output)


@dataclass
class Info:
    """Describe a VQ-FF: frames, scales, codebook sizes, bytes in total and per frame, index bits."""

    path: tyro.conf.Positional[Path]
    """The .vqff file."""
    json: bool = False
    """Print JSON instead of a table."""

    def main(self) -> None:
        vqff = VQFeatureField.load(self.path)
        if self.json:
            print(json.dumps(info_dict(vqff), indent=2))
        else:
            print_info(vqff, self.path)


@dataclass
class Synth:
    """Write the built-in synthetic scene with ground truth (nerfstudio dataset, instance masks, features)."""

    output_dir: Path
    """Dataset folder to create (new or empty; --overwrite replaces a scene written there before)."""
    num_frames: int = 12
    """Frames on the camera path."""
    height: int = 96
    """Image height."""
    width: int = 128
    """Image width."""
    num_scales: int = 4
    """Feature scales."""
    embeddings: Literal["text", "random"] = "text"
    """Ground-truth features: 'text' embeds the instance names ('cat', 'coffee cup', ...) with the text encoder of
    --clip-model and records it in features/encoder_spec.json, so that `quantize` records it and `query --prompt`
    finds the objects; 'random': random unit vectors of --feature-dim from no encoder (query with --embedding)."""
    clip_model: str = "vqff-tiny-clip"
    """open_clip model of the text encoder; the default is a tiny architecture with random weights (offline)."""
    clip_pretrained: str | None = None
    """open_clip pretrained tag or local checkpoint for --clip-model; None: seeded random weights."""
    feature_dim: int | None = None
    """Dimension of 'random' embeddings (default 64); 'text' embeddings have the encoder's dimension."""
    seed: int = 0
    """Scene seed."""
    write_features: bool = True
    """Write ground-truth features/<frame>.npy (and features/encoder_spec.json)."""
    seed_points: bool = True
    """Write a seed point cloud (sparse_pc.ply from the ground-truth depth of every 6th pixel, named in
    transforms.json) for splat methods."""
    overwrite: bool = False
    """Replace the synthetic scene already in --output-dir (its files are removed first)."""

    def main(self) -> None:
        scene, folder, spec = write_synthetic_dataset(
            self.output_dir,
            dict(
                num_frames=self.num_frames,
                image_height=self.height,
                image_width=self.width,
                num_scales=self.num_scales,
                feature_dim=self.feature_dim,
                seed=self.seed,
            ),
            embeddings=self.embeddings,
            clip_model=self.clip_model,
            clip_pretrained=self.clip_pretrained,
            write_features=self.write_features,
            seed_points_stride=6 if self.seed_points else None,
            overwrite=self.overwrite,
        )
        if not self.write_features:
            features = "no features"
        elif spec is None:
            features = f"random {scene.feature_dim}-d features (no encoder: query with --embedding)"
        else:
            features = f"{spec['model_name']} text features (encoder in {folder / ENCODER_SPEC_FILE})"
        CONSOLE.print(
            f"[green]wrote[/green] synthetic scene ({scene.num_frames} frames, objects {scene.object_names}, "
            f"{features}) to {folder}",
            highlight=False,
            soft_wrap=True,
        )


@dataclass
class Demo:
    """The whole pipeline on the synthetic scene: train a small field on CPU -> export -> query by prompt -> masks."""

    output_dir: Path = Path("demo")
    """Where the scene, the training run, the .vqff file and the query outputs go."""
    prompt: str | None = None
    """Object to find (default: the scene's first object, 'cat')."""
    field: Literal["lerf", "langsplat", "none"] = "lerf"
    """Field to train: vqff-lerf (CLIP pyramid on nerfacto, the main pipeline), vqff-langsplat (splats from the seed
    points; the demo trains it on the precomputed teacher only: its region teacher on the world CLIP is scored by
    `benchmarks/grounding_benchmark.py --field langsplat`), or none (quantize the ground-truth features: the core
    engine alone, precomputed teacher)."""
    teacher: Literal["world-clip", "precomputed"] | None = None
    """What the field learns from. world-clip (the default for lerf): the scene has no features; vqff-lerf-tiny learns
    LERF's CLIP pyramid of the images, encoded by the shipped world CLIP, and the prompt is embedded by the same
    CLIP, rebuilt from the exported file. precomputed (the default for langsplat and none): the scene's ground-truth
    features are --clip-model's text embeddings of the object names (circular: a check of the plumbing, not of
    grounding)."""
    iterations: int | None = None
    """Training iterations (default: 300 for lerf on the world CLIP, 600 for lerf precomputed, 400 for langsplat)."""
    num_frames: int = 24
    """Frames of the synthetic scene (a 90-degree arc)."""
    downscale: float = 2.0
    """Export renders at 1/downscale of the 72x96 images."""
    n_superpixels: int = 512
    """Superpixels per frame (the paper's 1024 is for larger images)."""
    threshold: float | None = None
    """Mask threshold; default 0.55 with a trained CLIP (the world CLIP, or --clip-pretrained), 0.85 with random
    weights (everything is similar)."""
    clip_pretrained: str | None = None
    """Precomputed teacher: open_clip pretrained tag or local checkpoint for a real text encoder (then --clip-model
    too)."""
    clip_model: str = "vqff-tiny-clip"
    """Precomputed teacher: open_clip model name; the default is a tiny architecture that runs with random weights
    offline."""
    device: Literal["cpu", "cuda"] = "cpu"
    """Device for training, export and query."""
    num_threads: int | None = None
    """torch CPU threads (None: torch's default, all cores)."""

    def main(self) -> None:
        from vqff_ns.recipes.demo import DEFAULT_ITERATIONS, resolve_teacher, run_demo  # nerfstudio's trainer

        teacher = resolve_teacher(self.field, self.teacher)
        iterations = self.iterations or DEFAULT_ITERATIONS[(self.field, teacher)]
        report = run_demo(
            self.output_dir,
            prompt=self.prompt,
            field=self.field,
            iterations=iterations,
            num_frames=self.num_frames,
            downscale=self.downscale,
            n_superpixels=self.n_superpixels,
            device=self.device,
            clip_model=self.clip_model,
            clip_pretrained=self.clip_pretrained,
            threshold=self.threshold,
            teacher=teacher,
            num_threads=self.num_threads,
        )
        encoder = (report.get("encoder") or {}).get("model_name", "no encoder")
        title = f"demo: '{report['prompt']}' on the synthetic scene ({self.field}, {teacher} teacher: {encoder})"
        table = Table(title=title)
        table.add_column("metric")
        table.add_column("value")
        keys = ["frames", "map_size", "scales", "threshold", "mean_iou_vqff", "mean_iou_without_vqff", "without_vqff"]
        keys += [k for k in ("mean_iou_vqff_vs_field", "mean_cosine_decoded") if k in report]
        keys += ["bytes_per_frame", "query_ms", *(["render_query_ms"] if "render_query_ms" in report else [])]
        for key in keys:
            table.add_row(key, f"{report[key]:.4g}" if isinstance(report[key], float) else str(report[key]))
        for key, seconds in report["timings_s"].items():
            table.add_row(key, f"{seconds:.1f}")
        CONSOLE.print(table)
        CONSOLE.print(f"masks and overlays in {report['query_dir']}")
        if report.get("contact_sheet"):
            CONSOLE.print(f"three of them, overlays above masks: {report['contact_sheet']}")
        if report.get("figure"):
            CONSOLE.print(f"frame, ground truth, relevancy and mask of three frames: {report['figure']}")


def info_dict(vqff) -> dict:
    report = vqff.memory_report()
    report["frame_names"] = vqff.frame_names[:5] + (["..."] if vqff.num_frames > 5 else [])
    report["batches"] = len(vqff.batches) - 1 if vqff.batches else None
    for name, fs in vqff.feature_sets.items():
        report["feature_sets"][name]["scales"] = fs.scales
        report["feature_sets"][name]["encoder"] = fs.encoder
        report["feature_sets"][name]["codebook_size_per_scale"] = fs.scale_codebook_sizes()
    return report


def print_info(vqff, path: Path) -> None:
    report = vqff.memory_report()
    h, w = vqff.image_size
    table = Table(title=f"{path}: {vqff.num_frames} frames of {h}x{w}, {report['total_bytes'] / 2**20:.2f} MiB")
    for col in ("set", "scales", "dim", "codes", "MB/frame", "vs float32 maps", "vs int32 index maps", "index bits"):
        table.add_column(col)
    shared = (report["label_bytes"] + report["count_bytes"]) / vqff.num_frames
    for name, s in report["feature_sets"].items():
        own = (s["codebook_bytes"] + s["table_bytes"]) / vqff.num_frames
        table.add_row(
            name,
            str(s["num_scales"]),
            str(s["dim"]),
            str(s["codebook_size"]),
            f"{(own + shared) / 1e6:.3f}",
            f"{s['uncompressed_float32_bytes'] / vqff.num_frames / (own + shared):.0f}x smaller",
            f"{s['dense_int32_index_maps_plus_float32_codebook_bytes'] / vqff.num_frames / (own + shared):.1f}x smaller",
            f"{s['index_bits']:.2f}",
        )
    CONSOLE.print(table)
    depth = report.get("depth")
    if depth is not None:
        CONSOLE.print(
            f"depth set: {depth['views_with_depth']}/{vqff.num_frames} views of {depth['size'][0]}x{depth['size'][1]}, "
            f"{depth['bytes_per_frame'] / 1e6:.4f} MB/frame ({depth['encoding']}, relative error <= "
            f"{depth['relative_error']:.2g}; along-ray distance in the poses' frame)",
            highlight=False,
        )


def commands(preset: str = DEFAULT_PRESET):
    """The subcommands of ``ns-vqff``, those that quantize with their defaults on ``preset`` (tyro's default
    instances: the flags then override single values of it, and ``--help`` shows the preset's)."""
    missing = tyro.MISSING
    quantize = Quantize(missing, missing, missing, preset=preset, quantizer=on_preset(QuantizerConfig, preset))
    export = Export(on_preset(ExportConfig, preset, load_config=missing, output=missing), preset=preset)
    return Union[
        Annotated[Quantize, tyro.conf.subcommand("quantize", default=quantize)],
        Annotated[Query, tyro.conf.subcommand("query")],
        Annotated[Export, tyro.conf.subcommand("export", default=export)],
        Annotated[Info, tyro.conf.subcommand("info")],
        Annotated[Points, tyro.conf.subcommand("points")],
        Annotated[SelectFrames, tyro.conf.subcommand("select-frames")],
        Annotated[EQABatch, tyro.conf.subcommand("eqa-batch")],
        Annotated[Synth, tyro.conf.subcommand("synth")],
        Annotated[Composite, tyro.conf.subcommand("composite")],
        Annotated[Eval, tyro.conf.subcommand("eval")],
        Annotated[Demo, tyro.conf.subcommand("demo")],
        Annotated[WorldCLIPTrainConfig, tyro.conf.subcommand("train-world-clip")],
    ]


Commands = commands()
"""The subcommands on the default preset (``tyro.cli(Commands)`` cannot apply another ``--preset``: use
:func:`parse_args`)."""


def parse_args(args: Sequence[str] | None = None):
    """The subcommand of ``ns-vqff`` parsed from ``args`` (default ``sys.argv[1:]``). ``--preset`` is read first, so
    that the quantizer flags default to the preset's values and every other flag overrides one of them (also in
    ``--help``)."""
    args = list(sys.argv[1:] if args is None else args)
    preset = preset_in(args)
    return mark_parsed(tyro.cli(commands(preset), args=args), preset)


def run(command) -> int:
    """Runs a parsed subcommand through the one error boundary (:func:`vqff_ns.errors.run_cli`)."""

    return run_cli(command, CONSOLE)


def entrypoint() -> None:
    tyro.extras.set_accent_color("bright_yellow")
    sys.exit(run(parse_args()))


if __name__ == "__main__":
    entrypoint()
