"""`ns-vqff demo`: the core pipeline on the built-in synthetic scene, through the real text-encoder code.

1. Build the text encoder (tiny open_clip architecture with random weights offline; any open_clip model with
   pretrained weights when given), embed the scene's instance names with it.
2. Render the synthetic scene whose ground-truth features are those embeddings (blended across scales + noise),
   write it as a nerfstudio dataset with per-image feature files.
3. Quantize the features into a VQ-FF (``ns-vqff quantize`` code path), recording the encoder spec.
4. Query an object by name (``ns-vqff query --prompt`` code path), write masks and overlays, and score them
   against the ground-truth instance masks, next to the same query on the uncompressed maps.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

# Random-init CLIP puts every short word close to every other (cosines ~0.6-0.85), so LERF relevancy of a
# non-target region against the canonical negatives can reach ~0.8. With pretrained CLIP, 0.5-0.6 is typical.
RANDOM_WEIGHTS_THRESHOLD = 0.85
PRETRAINED_THRESHOLD = 0.55


def run_demo(
    output_dir: Path,
    prompt: str | None = None,
    num_frames: int = 24,
    n_superpixels: int = 1024,
    device: str = "cpu",
    clip_model: str = "vqff-tiny-clip",
    clip_pretrained: str | None = None,
    threshold: float | None = None,
    image_size: tuple[int, int] = (120, 160),
    num_scales: int = 6,
    progress: bool = True,
) -> dict[str, Any]:
    """Runs the demo and returns its report (also written to ``output_dir/report.json``)."""
    import torch

    from vqff_ns.data.precomputed import PrecomputedFeatures
    from vqff_ns.encoders import OpenCLIPEncoderConfig
    from vqff_ns.eval.metrics import cosine_similarity_maps, dense_query, mask_iou
    from vqff_ns.quantize.quantizer import FeatureSetInfo, QuantizerConfig, quantize_frames
    from vqff_ns.quantize.superpixels import SuperpixelConfig
    from vqff_ns.query.io import write_query_outputs
    from vqff_ns.query.masks import QueryEngine
    from vqff_ns.synthetic import SyntheticScene, SyntheticSceneConfig, load_ground_truth
    from vqff_ns.vqff import write_atomic

    output_dir = Path(output_dir)
    encoder = OpenCLIPEncoderConfig(model_name=clip_model, pretrained=clip_pretrained).setup(device=device)
    if threshold is None:
        threshold = RANDOM_WEIGHTS_THRESHOLD if clip_pretrained is None else PRETRAINED_THRESHOLD

    config = SyntheticSceneConfig(
        num_frames=num_frames,
        image_height=image_size[0],
        image_width=image_size[1],
        num_scales=num_scales,
        feature_dim=encoder.dim,
    )
    names = SyntheticScene(config).instance_names
    with torch.no_grad():
        text = encoder.encode_text(names).float().cpu().numpy()
    scene = SyntheticScene(config, embeddings=dict(zip(names, text, strict=False)))
    prompt = prompt or scene.object_names[0]
    if prompt not in scene.object_names:
        raise ValueError(f"the synthetic scene has no object {prompt!r}; its objects are {scene.object_names}")
    scene_dir = scene.write(output_dir / "scene", write_features=True)

    source = PrecomputedFeatures(scene_dir / "images", scene_dir / "features", set_name="clip")
    quant = QuantizerConfig(superpixels=SuperpixelConfig(n_superpixels=n_superpixels), device=device)
    vqff_path = output_dir / "scene.vqff"
    t = time.perf_counter()
    vqff = quantize_frames(
        source.frame,
        len(source),
        {"clip": FeatureSetInfo(scales=[float(s) for s in scene.scales], encoder=encoder.spec())},
        quant,
        vqff_path,
        metadata={"images_dir": str((scene_dir / "images").resolve())},
        progress=progress,
    )
    quantize_s = time.perf_counter() - t

    engine = QueryEngine(vqff, device=device)
    positive = engine.embed([prompt])[0]
    negatives = engine.embed(["object", "things", "stuff", "texture"])
    result = engine.query(positive, negatives, threshold=threshold)
    query_dir = write_query_outputs(result, vqff, output_dir / "query")

    truth = load_ground_truth(scene_dir)
    target = truth.instance_names.index(prompt)
    ious, ious_dense, cosines = [], [], []
    for i in range(vqff.num_frames):
        gt = scene.instance_ids_at_feature_resolution(i) == target
        original = source.features(i)
        _, _, rel = dense_query(original, positive, negatives)
        # Each method is scored on the frames where the object is or where that method claims it (no shared filter
        # that would hide one method's false positives).
        if gt.any() or result.mask_area[i] > 0:
            ious.append(mask_iou(result.mask(i), gt))
        if gt.any() or (rel > threshold).any():
            ious_dense.append(mask_iou(rel > threshold, gt))
        cosines.append(
            float(
                np.mean([cosine_similarity_maps(vqff.decode(i, m), original[m]).mean() for m in range(vqff.num_scales)])
            )
        )
    report = {
        "prompt": prompt,
        "threshold": threshold,
        "encoder": encoder.spec(),
        "frames": vqff.num_frames,
        "frames_with_object": int(
            sum(1 for i in range(vqff.num_frames) if (scene.instance_ids_at_feature_resolution(i) == target).any())
        ),
        "mean_iou_vqff": float(np.mean(ious)) if ious else 0.0,
        "mean_iou_uncompressed": float(np.mean(ious_dense)) if ious_dense else 0.0,
        "mean_cosine_decoded": float(np.mean(cosines)),
        "bytes_per_frame": float(vqff.memory_report()["bytes_per_frame"]),
        "quantize_s": quantize_s,
        "query_ms": 1e3 * (result.timings["score_codebook"] + result.timings["gather_tables"]),
        "vqff": str(vqff_path),
        "query_dir": str(query_dir),
    }
    write_atomic(output_dir / "report.json", json.dumps(report, indent=2).encode())
    return report
