"""Where `ns-vqff eval` gets the original feature maps of a view, one view at a time.

* the synthetic scene (``--synthetic``): ground-truth maps generated on the fly, with instance ids for boxes;
* precomputed maps (``--features-dir``, the files the VQ-FF was quantized from), with their RGB images;
* a trained run (``--load-config``): the views rendered fresh through the export seam (``FieldFrameSource``).

Each source returns :class:`vqff_ns.quantize.quantizer.FrameInput` (RGB for superpixels + maps per feature set), so
the same source also feeds re-quantization (the codebook-size sweep) and the ablation. Nothing is cached: a view's
maps exist only while it is scored.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from vqff_ns.data.precomputed import PrecomputedFeatures
from vqff_ns.eval.localization import keyframe_cameras
from vqff_ns.export.exporter import (
    ExportConfig,
    FieldFrameSource,  # nerfstudio itself loads only inside load_run
)
from vqff_ns.models.protocol import FeatureFieldModel
from vqff_ns.quantize.quantizer import FeatureSetInfo, FrameInput
from vqff_ns.quantize.source import FrameSource
from vqff_ns.runs import load_run


@dataclass
class EvalSource(FrameSource):
    """Frames of the original maps, with what they are and how long making them took."""

    kind: Literal["synthetic", "precomputed", "rendered"]
    """How the maps are made."""
    description: str
    """One line for the report, e.g. 'freshly rendered by outputs/.../config.yml'."""
    frame_names: list[str]
    """Name of each frame, as in the VQ-FF."""
    sets: dict[str, FeatureSetInfo]
    """Feature sets each frame holds, with their scales."""
    load: Callable[[int], FrameInput]
    """Returns frame i."""
    seconds: float = 0.0
    """Time spent in ``load`` so far."""
    calls: int = 0
    """Frames loaded so far."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Source-specific handles (the synthetic scene, the pipeline)."""
    ahead: FrameSource | None = None
    """What ``load`` reads from, when it offers superpixel images ahead of the maps
    (:meth:`~vqff_ns.quantize.source.FrameSource.superpixel_input`): then re-quantizing from this source computes
    superpixels on the quantizer's threads, as ``ns-vqff export`` and ``quantize`` do."""

    @property
    def num_frames(self) -> int:
        return len(self.frame_names)

    def frame(self, i: int) -> FrameInput:
        t = time.perf_counter()
        out = self.load(i)
        self.seconds += time.perf_counter() - t
        self.calls += 1
        return out

    def __call__(self, i: int) -> FrameInput:
        """Frame i (the quantizer's ``FrameSource``)."""
        return self.frame(i)

    def superpixel_input(self, i: int) -> tuple[np.ndarray, tuple[int, int]] | None:
        if self.ahead is None:
            return None
        t = time.perf_counter()
        given = self.ahead.superpixel_input(i)
        self.seconds += time.perf_counter() - t
        return given

    def drop_superpixel_inputs(self) -> None:
        if self.ahead is not None:
            self.ahead.drop_superpixel_inputs()


def synthetic_source(scene, feature_device: str = "cpu", set_name: str = "clip") -> EvalSource:
    """Frames of a :class:`vqff_ns.synthetic.SyntheticScene` (maps made on ``feature_device``, returned there).

    ``extra["instance_ids"](i)``: the ground-truth instance ids of frame i at the maps' resolution [h, w] (uint8),
    without casting the rays again for the frame loaded last.
    """
    last: dict[int, Any] = {}  # the frame loaded last, whose rays give its instance ids

    def load(i: int) -> FrameInput:
        frame = scene.render_frame(i)
        last.clear()
        last[i] = frame
        x = scene.features_tensor(i, frame, device=feature_device)
        return FrameInput(scene.frame_names[i], frame.image, {set_name: x}, scene.camera_to_world(i))

    def instance_ids(i: int) -> np.ndarray:
        return scene.instance_ids_at_feature_resolution(i, last.get(i))

    return EvalSource(
        kind="synthetic",
        description=f"synthetic scene ({scene.num_frames} frames, ground-truth maps generated on {feature_device})",
        frame_names=list(scene.frame_names),
        sets={set_name: FeatureSetInfo(scales=[float(s) for s in scene.scales])},
        load=load,
        extra={"scene": scene, "instance_ids": instance_ids},
    )


def precomputed_source(vqff, features_dir: Path, images_dir: Path | None, set_name: str | None) -> EvalSource:
    """The ``<image stem>.npy`` maps a VQ-FF was quantized from (``ns-vqff quantize``), checked against the file."""

    name = set_name or vqff.default_set.name
    fs = vqff.feature_set(name)
    if images_dir is None:
        recorded = vqff.metadata.get("images_dir")
        if not recorded:
            raise ValueError(
                "the VQ-FF records no images folder: pass --images-dir (the RGB frames the features belong to)"
            )
        images_dir = Path(recorded)
    source = PrecomputedFeatures(Path(images_dir), Path(features_dir), set_name=name)
    if source.frame_names != vqff.frame_names:
        ours, theirs = set(vqff.frame_names), set(source.frame_names)
        detail = (
            f"{len(ours - theirs)} VQ-FF frames have no feature file (e.g. {sorted(ours - theirs)[:1]}), "
            f"{len(theirs - ours)} feature files are not in the VQ-FF (e.g. {sorted(theirs - ours)[:1]})"
            if ours != theirs
            else "the same names in another order"
        )
        raise ValueError(
            f"the VQ-FF's {vqff.num_frames} frames do not match the {len(source)} frames of {features_dir}: {detail}"
        )
    if source.num_scales != fs.num_scales or source.dim != fs.dim:
        raise ValueError(
            f"{features_dir} holds {source.num_scales} scales of {source.dim}-d maps, but set {name!r} of the VQ-FF "
            f"has {fs.num_scales} scales of {fs.dim}-d codes: these are not the maps it was made from"
        )
    # The feature maps' size, not the label maps' (a file with finer labels, --preset lossless, has both).
    fh, fw = vqff.feature_map_size
    if (source.height, source.width) != (fh, fw):
        raise ValueError(
            f"{features_dir} holds {source.height}x{source.width} maps, the VQ-FF was made from {fh}x{fw} feature "
            "maps: these are not the maps it was made from"
        )
    return EvalSource(
        kind="precomputed",
        description=f"precomputed maps in {features_dir}",
        frame_names=source.frame_names,
        sets={name: FeatureSetInfo(scales=list(fs.scales), encoder=fs.encoder)},
        load=source.frame,
        ahead=source,
    )


def _export_config(load_config: Path, vqff, output: Path, downscale: float, split: str, sets: list[str]):
    return ExportConfig(
        load_config=load_config,
        output=output,
        split=split,  # type: ignore[arg-type]
        downscale=downscale,
        scales=list(vqff.feature_set(sets[0]).scales),
        feature_sets=sets,
        superpixel_image="rendered",
    )


def _with_output_name(pipeline, config, vqff):
    """Models without the multi-scale seam were exported by output name: one single-scale set."""

    if isinstance(pipeline.model, FeatureFieldModel):
        return config
    if len(vqff.feature_sets) != 1:
        raise ValueError(
            f"{type(pipeline.model).__name__} renders one output per view, but the VQ-FF has sets "
            f"{list(vqff.feature_sets)}"
        )
    config.output_name = vqff.default_set.name
    config.feature_sets = None
    config.scales = None
    return config


def rendered_source(vqff, load_config: Path, output_dir: Path) -> tuple[EvalSource, Any]:
    """Views of a trained run rendered fresh, at the split and downscale ``ns-vqff export`` recorded in the file.

    Returns (source, pipeline) - the pipeline is reused for LERF keyframes.
    """
    split, downscale = vqff.metadata.get("split"), vqff.metadata.get("downscale")
    if split is None or downscale is None:
        raise ValueError(
            "the VQ-FF records no export split/downscale (it was not made by `ns-vqff export`): pass the maps it was "
            "quantized from with --features-dir instead of --load-config"
        )
    pipeline = load_run(load_config).pipeline
    config = _export_config(
        load_config, vqff, output_dir / "unused.vqff", float(downscale), split, list(vqff.feature_sets)
    )
    config = _with_output_name(pipeline, config, vqff)
    field_source = FieldFrameSource(pipeline, config)
    if field_source.frame_names != vqff.frame_names:
        raise ValueError(
            f"the run renders {field_source.num_frames} '{split}' views (e.g. {field_source.frame_names[:2]}) but the "
            f"VQ-FF has {vqff.num_frames} frames (e.g. {vqff.frame_names[:2]}): it was exported from another run"
        )
    for name, info in field_source.sets.items():
        fs = vqff.feature_set(name)
        if not np.allclose(info.scales, fs.scales):
            raise ValueError(
                f"set {name!r}: the run renders scales {info.scales[:4]}..., the VQ-FF has {fs.scales[:4]}..."
            )
    return (
        EvalSource(
            kind="rendered",
            description=f"freshly rendered by {load_config}",
            frame_names=field_source.frame_names,
            sets=field_source.sets,
            load=field_source,
            extra={"field_source": field_source},
            ahead=field_source,
        ),
        pipeline,
    )


class KeyframeFieldSource(FieldFrameSource):
    """Renders LERF's annotated keyframes (not the dataset's views) through the export seam.

    Args:
        pipeline: a loaded pipeline.
        config: export settings (downscale applies to keyframes.json's render size).
        lerf: the keyframes.
    """

    def __init__(self, pipeline, config, lerf) -> None:
        self._lerf = lerf
        super().__init__(pipeline, config)

    def _cameras(self):
        self.frame_names = list(self._lerf.names)
        return keyframe_cameras(self._lerf), []

    def dataset_metadata(self) -> dict[str, Any]:
        return {"source": "LERF keyframes", "lerf_dir": str(self._lerf.scene_dir)}


def keyframe_source(pipeline, vqff, load_config: Path, lerf, downscale: float, set_name: str, output_dir: Path):
    """A source of LERF's keyframes rendered by the run: frames named as the annotations, the VQ-FF's scales."""
    config = _export_config(load_config, vqff, output_dir / "unused.vqff", downscale, "train", [set_name])
    config = _with_output_name(pipeline, config, vqff)
    field_source = KeyframeFieldSource(pipeline, config, lerf)
    return EvalSource(
        kind="rendered",
        description=f"LERF keyframes of {lerf.scene_dir} rendered by {load_config}",
        frame_names=field_source.frame_names,
        sets=field_source.sets,
        load=field_source,
        ahead=field_source,
    )


def training_frame_names(pipeline) -> set[str] | None:
    """Stems of the images a loaded run trained on (its datamanager's train split), or None when it does not say."""
    outputs = getattr(getattr(pipeline, "datamanager", None), "train_dataparser_outputs", None)
    if outputs is None:
        return None
    return {Path(f).stem for f in outputs.image_filenames}


def held_out_warnings(labelled: dict[str, list[str]], trained: set[str] | None) -> list[str]:
    """One line per protocol whose labelled frames the run did not train on (or, for LERF-Mask, whose novel test
    views it did): LangSplat scores renders of its training views and 3D-OVS trains on all images, so a labelled
    frame held out by the dataparser (nerfstudio's colmap parser keeps every 8th image for eval, nerfstudio-data 10%)
    becomes a novel view and the numbers change. Empty when ``trained`` is None (no run) or all is as the protocol
    has it."""
    if trained is None:
        return []
    out = []
    for protocol, names in labelled.items():
        if protocol == "lerf-mask":
            seen = [n for n in names if n in trained]
            if seen:
                out.append(
                    f"{protocol}: the run trained on {len(seen)} of the {len(names)} test views (e.g. {seen[0]}); "
                    "Gaussian Grouping's are novel views (held out of training)"
                )
            continue
        held = [n for n in names if n not in trained]
        if held:
            out.append(
                f"{protocol}: {len(held)} of the {len(names)} labelled frames were held out of training (e.g. "
                f"{held[0]}): the peers score views they trained on - train with the dataparser's "
                "--eval-mode all (ns-train <method> ... colmap --eval-mode all, or nerfstudio-data --eval-mode all)"
            )
    return out
