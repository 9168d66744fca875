"""The main pipeline end to end on CPU: train vqff-langsplat / vqff-lerf on the synthetic scene, export, query.

Each run is the ``ns-vqff demo`` code path (``vqff_ns.recipes.demo.run_demo``): nerfstudio's Trainer, an
``eval_setup``-loaded export of every view, then a text prompt through the exported file, scored against the
ground-truth instance masks and against the same query made by rendering every view from the field.

vqff-lerf is the demo's default run (the session's ``world_demo``, ``tests/world_fixtures.py``: trained through the
CLIP-pyramid teacher of the shipped world CLIP on the rendered images, 200 iterations; ``tests/test_demo.py`` and
the grounding tests score the same run). vqff-langsplat trains on the scene's precomputed ground-truth features
(tiny-CLIP text embeddings of the instance names, ``--teacher precomputed``); it starts from the scene's seed points
and converges in a few hundred CPU iterations. Both are held to a ground-truth IoU floor.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import tyro

from vqff_ns.devices import torch_threads
from vqff_ns.io import load_image
from vqff_ns.scripts.vqff import Commands, run
from vqff_ns.vqff import VQFeatureField

PROMPT = "cat"
ITERATIONS = 200
"""vqff-langsplat's training iterations."""
# Measured on the 2-core dev VM, one thread (docs/benchmarks.md, "The whole pipeline on CPU"): vqff-langsplat 0.797 at
# 200 iterations (field 0.823, VQ-FF vs field 0.878, decoded cosine 0.999; 154 s for the whole run, unloaded) and
# 0.80 at 300; the world-CLIP vqff-lerf demo run 0.61-0.62 (200 iterations). Every view in training (the recipes since
# issue 26; 10% were held out before), the same VM: vqff-langsplat 0.802 -> 0.787, vqff-lerf 0.645 -> 0.701.
IOU_FLOOR = {"langsplat": 0.6, "lerf": 0.35}
ENCODER = {"langsplat": "vqff-tiny-clip", "lerf": "vqff-world-clip"}
"""The text encoder each run's file records (``--prompt`` needs nothing else)."""


def cli(*args) -> int:
    return run(tyro.cli(Commands, args=[str(a) for a in args]))


@pytest.fixture(scope="module", params=["langsplat", pytest.param("lerf", marks=pytest.mark.world_run)])
def demo_run(request, tmp_path_factory):
    from vqff_ns.recipes.demo import run_demo

    if request.param == "lerf":
        out, report = request.getfixturevalue("world_demo")
        return "lerf", out, report
    out = tmp_path_factory.mktemp(f"demo_{request.param}")
    with torch_threads(1):  # see tests/test_langsplat_model.py: one thread is faster on a shared 2-core machine
        report = run_demo(
            out,
            prompt=PROMPT,
            field=request.param,
            iterations=ITERATIONS,
            num_frames=24,
            image_size=(72, 96),
            downscale=2.0,
            export_scales=6,
            n_superpixels=512,
            progress=False,
            teacher="precomputed",  # the scene's text-embedding features
        )
    return request.param, out, report


def test_exported_file_records_what_query_needs(demo_run):
    field, out, report = demo_run
    vqff = VQFeatureField.load(out / "scene.vqff")
    clip = vqff.feature_set("clip")
    assert clip.encoder["model_name"] == ENCODER[field]  # --prompt needs nothing else
    assert clip.num_scales == (6 if field == "lerf" else 3)
    assert vqff.num_frames == report["frames"] and vqff.num_frames == 24  # every view: train + eval
    assert vqff.labels.shape[1:] == (36, 48)  # 72x96 images exported at --downscale 2
    poses = vqff.camera_to_worlds
    assert poses is not None and poses.shape == (vqff.num_frames, 4, 4)
    assert np.allclose(poses[:, 3], [0, 0, 0, 1])
    assert vqff.metadata["source_image_size"] == [72, 96]
    assert vqff.metadata["method"] == {"lerf": "VQFFLerfModel", "langsplat": "VQFFLangSplatModel"}[field]


def test_query_of_the_export(demo_run):
    field, out, report = demo_run
    assert report["frames_scored"] >= 5
    # The VQ-FF keeps what the field renders: decoded maps vs the field's own maps of the same views.
    assert report["mean_cosine_decoded"] > 0.85, report
    assert report["mean_iou_vqff"] > IOU_FLOOR[field], report
    # Its masks are the field's masks (rendering every view at every scale), within boundary pixels.
    assert report["mean_iou_vqff_vs_field"] > {"langsplat": 0.7, "lerf": 0.5}[field], report
    assert report["mean_iou_vqff"] > report["mean_iou_without_vqff"] - 0.1, report
    # How much faster than rendering every view: benchmarks/timing_benchmark.py query-vs-render.
    summary = json.loads((out / "query" / "summary.json").read_text())
    assert len(summary["frames"]) == report["frames"]
    # The contact sheet: 3 overlays above their masks, each pixel 4x.
    sheet = load_image(out / "masks.png")
    assert sheet.shape == (2 * 36 * 4, 3 * 48 * 4, 3)
    first_mask = load_image(out / "query" / f"{summary['frames'][0]['name']}.png")[:, :, 0]
    assert np.array_equal(sheet[36 * 4 :: 4, : 48 * 4 : 4, 0], first_mask)


def test_cli_query_by_prompt_on_the_export(demo_run, tmp_path):
    _, out, report = demo_run
    args = ("query", "--vqff", out / "scene.vqff", "--prompt", PROMPT, "--output-dir", tmp_path / "q")
    assert cli(*args, "--threshold", report["threshold"]) == 0
    assert len(list((tmp_path / "q").glob("frame_*.png"))) == report["frames"]


def test_export_with_inline_superpixels_equals_threaded_superpixels(demo_run, tmp_path, monkeypatch):
    field, out, _ = demo_run
    if field != "langsplat":
        pytest.skip("the superpixel threads are the exporter's, not the model's: one model checks them")
    from vqff_ns.export.exporter import FieldFrameSource

    ahead = []
    original = FieldFrameSource.superpixel_input
    monkeypatch.setattr(FieldFrameSource, "superpixel_input", lambda self, i: (ahead.append(i), original(self, i))[1])
    (load_config,) = (out / "outputs").rglob("config.yml")
    files = {}
    for workers in (1, 3):
        files[workers] = tmp_path / f"workers{workers}.vqff"
        args = ("export", "--load-config", load_config, "--output", files[workers], "--downscale", 2)
        assert cli(*args, "--n-superpixels", 512, "--superpixel-workers", workers) == 0
        # With threads every frame's image is asked for ahead; inline, never.
        assert len(ahead) == (0 if workers == 1 else VQFeatureField.load(files[workers]).num_frames)
        ahead.clear()
    a, b = VQFeatureField.load(files[1]), VQFeatureField.load(files[3])
    assert a.frame_names == b.frame_names
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_array_equal(a.feature_set("clip").tables, b.feature_set("clip").tables)
    np.testing.assert_array_equal(a.feature_set("clip").codebook, b.feature_set("clip").codebook)
