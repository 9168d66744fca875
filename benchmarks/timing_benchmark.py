"""Wall-clock claims the tests check only in substance (tests do not time; this prints), on the synthetic scene.

* ``query-vs-render``: the demo pipeline (``vqff_ns.recipes.demo.run_demo``, the code path of
  ``tests/test_pipeline.py``) trains a small field, exports it and queries the prompt through the VQ-FF (scores and
  mask areas of every frame) and by rendering every view from the field; prints both times and their ratio (the
  test used to require >= 10x).
* ``eqa``: ``run_eqa_batch`` of five questions on the 24-frame synthetic room of ``tests/test_eqa.py`` (codebook
  scores only, no pixels; the test used to require < 20 s on 2 CPU cores).

Prints one JSON line per case (machine, settings, seconds).

    python benchmarks/timing_benchmark.py eqa
    python benchmarks/timing_benchmark.py query-vs-render --field langsplat --iterations 100
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

QUESTIONS = {
    "Where is the cat?": "cat",
    "Is the coffee cup empty?": "coffee cup",
    "What is the astronaut made of?": "astronaut",
    "What colour is the rocket?": "rocket",
    "How many coins are there?": "coins",
}
"""The questions of tests/test_eqa.py and the object each is about."""


def machine() -> dict:
    return {
        "machine": platform.node(),
        "cpu": platform.processor() or platform.machine(),
        "torch_threads": torch.get_num_threads(),
        "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
    }


def query_vs_render(work: Path, field: str, iterations: int, device: str) -> dict:
    from vqff_ns.recipes.demo import run_demo

    report = run_demo(
        work / "demo",
        prompt="cat",
        field=field,
        iterations=iterations,
        num_frames=24,
        image_size=(72, 96),
        downscale=2.0,
        export_scales=6,
        n_superpixels=512,
        device=device,
        progress=False,
    )
    return {
        "case": "query-vs-render",
        "field": field,
        "iterations": iterations,
        "frames": report["frames"],
        "query_ms": report["query_ms"],
        "render_query_ms": report["render_query_ms"],
        "speedup": report["render_query_ms"] / report["query_ms"],
        "mean_iou_vqff": report["mean_iou_vqff"],
    }


def eqa(work: Path, device: str) -> dict:
    from vqff_ns.data.precomputed import PrecomputedFeatures
    from vqff_ns.encoders import OpenCLIPEncoderConfig
    from vqff_ns.eqa.config import OutputConfig, SelectionConfig
    from vqff_ns.eqa.openeqa import EQABatchConfig, run_eqa_batch
    from vqff_ns.quantize.config import paper_preset
    from vqff_ns.quantize.quantizer import FeatureSetInfo, quantize_frames
    from vqff_ns.quantize.superpixels import SuperpixelConfig
    from vqff_ns.recipes.pipeline import text_embedding_scene

    encoder = OpenCLIPEncoderConfig(model_name="vqff-tiny-clip", pretrained=None).setup(device="cpu")
    # tests/test_eqa.py's scene: 25 degree cameras, so that every object leaves the view for part of the orbit.
    scene = text_embedding_scene(
        encoder, num_frames=24, image_height=72, image_width=96, num_scales=3, fov_degrees=25.0
    )
    scene_dir = scene.write(work / "scene", write_features=True)
    source = PrecomputedFeatures(scene_dir / "images", scene_dir / "features", set_name="clip")
    episode = work / "vqffs" / "synthetic-v0"
    episode.mkdir(parents=True)
    quantize_frames(
        source.frame,
        len(source),
        {"clip": FeatureSetInfo(scales=[float(s) for s in scene.scales], encoder=encoder.spec())},
        paper_preset(superpixels=SuperpixelConfig(n_superpixels=512), device=device),
        episode / "room.vqff",
        progress=False,
    )
    questions = [
        {"question_id": f"q{k}", "question": q, "episode_history": "synthetic-v0/room"} for k, q in enumerate(QUESTIONS)
    ]
    (work / "questions.json").write_text(json.dumps(questions))
    t = time.perf_counter()
    config = EQABatchConfig(
        vqff_dir=work / "vqffs",
        selection=SelectionConfig(threshold=0.85, min_area=0.02, device=device),
        output=OutputConfig(frames="none", contact_sheet=False),
    )
    report = run_eqa_batch(work / "questions.json", work / "out", config)
    seconds = time.perf_counter() - t
    return {
        "case": "eqa",
        "questions": len(questions),
        "frames": scene.num_frames,
        "seconds": seconds,
        "mean_frame_reduction": report.mean_frame_reduction,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("case", choices=["query-vs-render", "eqa"])
    parser.add_argument("--field", choices=["langsplat", "lerf"], default="langsplat")
    parser.add_argument("--iterations", type=int, default=300, help="training iterations (query-vs-render)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 is faster on a shared 2-core host)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        if args.case == "eqa":
            result = eqa(Path(tmp), args.device)
        else:
            result = query_vs_render(Path(tmp), args.field, args.iterations, args.device)
    print(json.dumps({**machine(), **result}))


if __name__ == "__main__":
    main()
