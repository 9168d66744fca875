"""The whole pipeline on the synthetic scene, small enough for a CPU: the text-embedding scene, export, query, score.

Used by ``ns-vqff demo``, ``ns-vqff synth`` and the end-to-end tests. The scene's ground-truth features are text
embeddings of its instance names (``"cat"``, ``"floor"``, ...) made by a real open_clip text tower (the tiny
random-init ``vqff-tiny-clip`` offline, any open_clip model with weights otherwise), so a prompt typed by the user finds
its object through the trained field, the exported VQ-FF and the same encoder. The field learns these features through
the *precomputed* teacher (``DATA/features/*.npy`` plus the encoder spec in ``DATA/features/encoder_spec.json``),
exactly as a user's own 2D features would be learned (trainer settings: :mod:`vqff_ns.recipes.training`).
``ns-vqff synth`` writes the same kind of scene (:func:`write_synthetic_dataset`). Masks are scored by eval's one mask
IoU (:mod:`vqff_ns.eval.masks`, the *visible or claimed* frame rule).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from vqff_ns.data.precomputed import PrecomputedFeatures
from vqff_ns.encoders import OpenCLIPEncoderConfig
from vqff_ns.errors import InputError, OutputExistsError
from vqff_ns.eval.masks import downsample_mask, mean_mask_iou
from vqff_ns.export.exporter import ExportConfig, export_pipeline
from vqff_ns.io import load_image, write_atomic
from vqff_ns.quantize.config import paper_preset
from vqff_ns.quantize.quantizer import FeatureSetInfo, quantize_frames
from vqff_ns.quantize.superpixels import SuperpixelConfig
from vqff_ns.query.masks import QueryEngine
from vqff_ns.runs import load_run
from vqff_ns.synthetic import SyntheticScene, SyntheticSceneConfig, load_ground_truth
from vqff_ns.synthetic.layouts import ORBIT_CAMERAS

ENCODER_SPEC_FILE = "features/encoder_spec.json"
"""Where :func:`write_scene` records the spec of the encoder that made the scene's features, relative to the scene:
beside the feature maps (``vqff_ns.data.precomputed.FEATURES_ENCODER_SPEC``), where ``ns-vqff quantize`` finds it."""


@dataclass
class TextSceneConfig:
    """A synthetic scene whose features are an open_clip model's embeddings of its instance names."""

    num_frames: int = 24
    """Views on the orbit (the recipes train on every one: ``recipes.training.train_on_every_view``)."""
    image_size: tuple[int, int] = (96, 128)
    """Image height and width."""
    num_scales: int = 4
    """Stored feature scales (0 to 1.5 world units)."""
    clip_model: str = "vqff-tiny-clip"
    """open_clip model of the text tower (vqff-tiny-clip: tiny random-init architecture, offline)."""
    clip_pretrained: str | None = None
    """open_clip pretrained tag or local checkpoint file; None: random weights."""
    fov_degrees: float = 50.0
    """Horizontal field of view: narrower than the scene default (60) so objects cover more of each small image."""
    arc_degrees: float = 90.0
    """Arc of the camera orbit: a dense arc (as a hand-held capture) lets a field converge in a few hundred CPU
    iterations, which 12 views around the full circle do not."""
    seed: int = 0
    """Scene layout and noise seed."""
    seed_points_stride: int | None = 6
    """Write a seed point cloud from every stride-th pixel's ground-truth depth (as COLMAP points for splatfacto);
    None: no point cloud."""
    layout: Literal["room", "orbit"] = "room"
    """Scene layout: the bounded room, or objects on a ground plane under open sky (cameras of
    ``vqff_ns.synthetic.layouts.ORBIT_CAMERAS``; give it ``arc_degrees=360``, see :func:`orbit_scene_config`)."""


def orbit_scene_config(**overrides: Any) -> TextSceneConfig:
    """The unbounded capture of issue 15: 40 views on the full circle around objects on a ground plane under open
    sky, 96x128 images, 4 scales of 64-d tiny-CLIP features; ``overrides`` replace any field."""
    settings: dict[str, Any] = dict(layout="orbit", num_frames=40, arc_degrees=360.0, image_size=(96, 128))
    return TextSceneConfig(**{**settings, **overrides})


def text_embedding_scene(encoder, **scene_config: Any):
    """The synthetic scene (``SyntheticSceneConfig(**scene_config)``) whose ground-truth features are ``encoder``'s
    text embeddings of its instance names."""
    config = SyntheticSceneConfig(feature_dim=encoder.dim, **scene_config)
    names = SyntheticScene(config).instance_names
    with torch.no_grad():
        text = encoder.encode_text(names).float().cpu().numpy()
    return SyntheticScene(config, embeddings=dict(zip(names, text, strict=True)))


def write_text_scene(config: TextSceneConfig, output_dir: Path, device: str = "cpu") -> Path:
    """Writes the scene (nerfstudio dataset + ground truth + features + encoder spec) and returns its folder; a
    previous scene in ``output_dir`` is replaced."""
    encoder = OpenCLIPEncoderConfig(model_name=config.clip_model, pretrained=config.clip_pretrained).setup(
        device=device
    )
    cameras = {k: v for k, v in ORBIT_CAMERAS.items() if k != "arc_degrees"} if config.layout == "orbit" else {}
    scene = text_embedding_scene(
        encoder,
        num_frames=config.num_frames,
        image_height=config.image_size[0],
        image_width=config.image_size[1],
        num_scales=config.num_scales,
        fov_degrees=config.fov_degrees,
        arc_degrees=config.arc_degrees,
        seed=config.seed,
        **({"layout": config.layout, **cameras} if config.layout != "room" else {}),
    )
    # The demo's own scene folder: a previous scene there is replaced (foreign files are still refused).
    return write_scene(scene, output_dir, encoder.spec(), seed_points_stride=config.seed_points_stride, overwrite=True)


def write_seed_points(scene, data: Path, stride: int) -> Path:
    """Back-projects every ``stride``-th pixel of every frame (ground-truth depth, image colour) into
    ``data/sparse_pc.ply`` and names it in ``transforms.json`` (``ply_file_path``), as nerfstudio's COLMAP import does."""
    truth = load_ground_truth(data)
    k = scene.intrinsics()
    rows, cols = np.mgrid[0 : k["h"] : stride, 0 : k["w"] : stride]
    directions = np.stack(
        [(cols + 0.5 - k["cx"]) / k["fl_x"], -(rows + 0.5 - k["cy"]) / k["fl_y"], -np.ones(rows.shape)], -1
    ).reshape(-1, 3)
    points, colours = [], []
    for i in range(scene.num_frames):
        c2w = scene.camera_to_world(i)
        depth = truth.depth(i)[rows, cols].reshape(-1, 1)
        hit = np.isfinite(depth[:, 0])  # no points on the orbit layout's sky
        points.append((c2w[:3, 3] + depth * (directions @ c2w[:3, :3].T))[hit])
        colours.append(load_image(data / "images" / f"{truth.frame_names[i]}.png")[rows, cols].reshape(-1, 3)[hit])
    xyz, rgb = np.concatenate(points), np.concatenate(colours)
    header = (
        f"ply\nformat ascii 1.0\nelement vertex {len(xyz)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    body = "".join(f"{x:.5f} {y:.5f} {z:.5f} {r} {g} {b}\n" for (x, y, z), (r, g, b) in zip(xyz, rgb, strict=True))
    path = data / "sparse_pc.ply"
    write_atomic(path, (header + body).encode())
    transforms = json.loads((data / "transforms.json").read_text())
    transforms["ply_file_path"] = path.name
    write_atomic(data / "transforms.json", json.dumps(transforms, indent=2).encode())
    return path


@dataclass
class MaskScore:
    """IoU of a query's masks against the synthetic ground truth."""

    prompt: str
    mean_iou: float
    """Mean IoU over the frames where the object is visible or the query claims it."""
    frames_scored: int
    per_frame: dict[str, float] = field(default_factory=dict)


def score_masks(result, scene_dir: Path, prompt: str, threshold: float | None = None) -> MaskScore:
    """Scores a :class:`~vqff_ns.query.masks.QueryResult` against the scene's instance masks, frame by name."""
    truth = load_ground_truth(scene_dir)
    index = {name: i for i, name in enumerate(truth.frame_names)}
    missing = [n for n in result.frame_names if n not in index]
    if missing:
        raise ValueError(f"frames {missing[:3]} of the query are not frames of the scene in {scene_dir}")
    pairs = []
    for i, name in enumerate(result.frame_names):
        predicted = result.mask(i, threshold)
        pairs.append((predicted, downsample_mask(truth.object_mask(prompt, index[name]), predicted.shape)))
    score = mean_mask_iou(pairs)  # visible or claimed
    per_frame = {result.frame_names[k]: iou for k, iou in zip(score.frames, score.ious, strict=True)}
    return MaskScore(prompt=prompt, mean_iou=score.mean, frames_scored=len(per_frame), per_frame=per_frame)


SCENE_OUTPUTS = (
    "images",
    "instances",
    "depths",
    "features",
    "transforms.json",
    "scene.json",
    "embeddings.npy",
    "sparse_pc.ply",
)
"""What :func:`write_scene` puts into a scene folder; replacing a scene removes these and nothing else."""


def _previous_scene(output_dir: Path, overwrite: bool) -> list[Path]:
    """The entries of a previous scene in ``output_dir`` that writing a new one replaces (empty for a new folder).

    Raises:
        OutputExistsError: ``output_dir`` holds a scene and ``overwrite`` is off, holds anything a scene does not
            write (never removed), or is a file.
    """
    output_dir = Path(output_dir)
    if output_dir.exists() and not output_dir.is_dir():
        raise OutputExistsError(f"{output_dir} is a file, not a folder: choose another --output-dir")
    entries = sorted(output_dir.iterdir()) if output_dir.is_dir() else []
    foreign = [p.name for p in entries if p.name not in SCENE_OUTPUTS]
    if foreign:
        raise OutputExistsError(
            f"{output_dir} holds files a synthetic scene does not write ({', '.join(foreign[:3])}"
            f"{', ...' if len(foreign) > 3 else ''}): choose a new or empty --output-dir (--overwrite replaces only "
            "a previous synthetic scene)"
        )
    if entries and not overwrite:
        raise OutputExistsError(
            f"{output_dir} already holds a synthetic scene ({', '.join(p.name for p in entries)}): pass --overwrite "
            "to replace it (its files are removed first), or choose another --output-dir"
        )
    return entries


def write_scene(
    scene,
    output_dir: Path,
    encoder_spec: dict[str, Any] | None,
    write_features: bool = True,
    seed_points_stride: int | None = None,
    overwrite: bool = False,
) -> Path:
    """Writes ``scene`` (:meth:`SyntheticScene.write`) into ``output_dir`` and returns it, with the spec of the
    encoder that made its features beside them (:data:`ENCODER_SPEC_FILE`; JSON null for random embeddings, so that
    ``ns-vqff quantize`` records no encoder and refuses a ``--clip-model`` for them) and, every
    ``seed_points_stride``-th pixel, a seed point cloud.

    Raises:
        OutputExistsError: see :func:`_previous_scene`. With ``overwrite`` a previous scene's files are removed
            first, so no frame of a larger previous scene stays behind.
    """
    output_dir = Path(output_dir)
    for path in _previous_scene(output_dir, overwrite):
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()
    output_dir.mkdir(parents=True, exist_ok=True)
    scene_dir = scene.write(output_dir, write_features=write_features)
    if write_features:
        write_atomic(scene_dir / ENCODER_SPEC_FILE, json.dumps(encoder_spec, indent=2).encode())
    if seed_points_stride:
        write_seed_points(scene, scene_dir, seed_points_stride)
    return scene_dir


def write_synthetic_dataset(
    output_dir: Path,
    scene_config: dict[str, Any],
    embeddings: Literal["text", "random"] = "text",
    clip_model: str = "vqff-tiny-clip",
    clip_pretrained: str | None = None,
    write_features: bool = True,
    seed_points_stride: int | None = 6,
    overwrite: bool = False,
    device: str = "cpu",
):
    """``ns-vqff synth``: the synthetic scene (``SyntheticSceneConfig(**scene_config)``) written as a dataset with
    ground truth. Returns ``(scene, folder, encoder spec or None)``.

    Args:
        embeddings: ``"text"``: the instance names embedded by ``clip_model``'s text encoder (the features live in
            its space, so a typed prompt finds its object); ``"random"``: random unit vectors of
            ``scene_config["feature_dim"]`` from no encoder.
        clip_pretrained: open_clip pretrained tag or local checkpoint; None: random weights (seeded: the recorded
            spec rebuilds the same encoder).

    Raises:
        OutputExistsError: before any work, for an output folder that :func:`write_scene` would refuse.
        InputError: ``embeddings`` unknown, or a ``feature_dim`` other than the text encoder's.
    """
    _previous_scene(Path(output_dir), overwrite)  # refuse before building an encoder
    scene_config = {k: v for k, v in scene_config.items() if not (k == "feature_dim" and v is None)}
    if embeddings == "random":
        scene, spec = SyntheticScene(SyntheticSceneConfig(**scene_config)), None
    elif embeddings == "text":
        encoder = OpenCLIPEncoderConfig(model_name=clip_model, pretrained=clip_pretrained).setup(device=device)
        dim = scene_config.pop("feature_dim", None)
        if dim is not None and dim != encoder.dim:
            raise InputError(
                f"--feature-dim {dim} does not match the {encoder.dim}-d text embeddings of {clip_model}: drop "
                "--feature-dim (text features have the encoder's dimension) or pass --embeddings random"
            )
        scene, spec = text_embedding_scene(encoder, **scene_config), encoder.spec()
    else:
        raise InputError(f"embeddings must be 'text' or 'random', got {embeddings!r}")
    folder = write_scene(scene, output_dir, spec, write_features, seed_points_stride, overwrite=overwrite)
    return scene, folder, spec


NEGATIVES = ("object", "things", "stuff", "texture")
"""LERF's canonical negative prompts, as the demo queries with them."""


def score_vqff_query(vqff, scene_dir: Path, prompts: list[str], threshold: float, device: str = "cpu"):
    """``{prompt: MaskScore}`` of text queries (embedded by the file's encoder, :data:`NEGATIVES`) through a VQ-FF."""
    engine = QueryEngine(vqff, device=device)
    negatives = engine.embed(list(NEGATIVES))
    positives = engine.embed(prompts)
    return {
        prompt: score_masks(engine.query(positives[i], negatives, threshold=threshold), scene_dir, prompt)
        for i, prompt in enumerate(prompts)
    }


def score_features_own(scene_dir: Path, output: Path, prompts: list[str], threshold: float, n_superpixels: int = 512):
    """The features' own IoU: the scene's ground-truth feature maps quantized into a VQ-FF (as ``ns-vqff quantize``,
    what ``ns-vqff demo --field none`` does) and queried; ``{prompt: MaskScore}``. The ceiling a trained field's
    export can reach with the same quantizer and query."""
    scene_dir = Path(scene_dir)
    truth = load_ground_truth(scene_dir)
    spec = json.loads((scene_dir / ENCODER_SPEC_FILE).read_text())
    features = PrecomputedFeatures(scene_dir / "images", scene_dir / "features", set_name="clip")
    vqff = quantize_frames(
        features,
        len(features),
        {"clip": FeatureSetInfo(scales=[float(s) for s in truth.scales], encoder=spec)},
        paper_preset(superpixels=SuperpixelConfig(n_superpixels=n_superpixels)),
        Path(output),
        metadata={"images_dir": str((scene_dir / "images").resolve())},
        progress=False,
    )
    return score_vqff_query(vqff, scene_dir, prompts, threshold)


def score_lerf_run(
    run_config: Path,
    scene_dir: Path,
    output: Path,
    prompts: list[str],
    threshold: float,
    num_scales: int = 8,
    downscale: float = 2.0,
    n_superpixels: int = 512,
    device: str = "cpu",
):
    """A trained vqff-lerf run exported into a VQ-FF (``ns-vqff export``: ``num_scales`` CLIP scales from 0 to 1.5,
    at 1/``downscale`` of the images) and queried; ``{prompt: MaskScore}``."""
    run = load_run(Path(run_config), device=device)
    config = ExportConfig(
        load_config=Path(run_config),
        output=Path(output),
        downscale=downscale,
        scales=np.linspace(0.0, 1.5, num_scales).tolist(),
        quantizer=paper_preset(superpixels=SuperpixelConfig(n_superpixels=n_superpixels)),
    )
    vqff, _ = export_pipeline(run.pipeline, config, progress=False, job={"step": run.step})
    return score_vqff_query(vqff, scene_dir, prompts, threshold)
