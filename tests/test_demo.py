"""`ns-vqff demo`'s default path and the viewer's relevancy of a typed prompt, on one world-CLIP run (issue 16, item 5).

One run (the session's ``world_demo``, ``tests/world_fixtures.py``, which the grounding, lifting and EQA tests score
too) of :func:`vqff_ns.recipes.demo.run_demo` as ``ns-vqff demo`` makes it by default, at the CI size (200
iterations): the synthetic room written without features, vqff-lerf (vqff-lerf-tiny, room settings) trained through the
CLIP-pyramid teacher encoded by the shipped world CLIP, exported, queried by text through the encoder the file
records. Then:

- the demo's masks of "cat" score against the ground-truth instance masks, and ``ns-vqff query --prompt cat`` on the
  exported file (a fresh encoder rebuilt from the file) gives the same masks;
- the viewer: the prompt is set as the viewer's text box sets it (the "Relevancy prompt" element the viewer finds on
  the pipeline, its value and callback) and the "relevancy" output of ``get_outputs_for_camera`` (what the viewer
  renders and colours) is scored on training cameras against the cat's ground-truth pixels;
- with a Chromium on the machine, ``benchmarks/viewer_screenshot.py`` drives the real viewer in the browser on the
  same run and the relevancy image the viewer sent is scored the same way, and must stay dark outside the cat as
  the viewer paints it; then "Show 3D points" on the run's export draws the prompt's points and unchecking removes
  them (skipped without Chromium).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import tyro
from PIL import Image

from vqff_ns.devices import torch_threads
from vqff_ns.eval.masks import downsample_mask, mask_iou
from vqff_ns.scripts.vqff import Commands, run

PROMPT = "cat"
"""``world_demo``'s prompt (the CI size: 200 iterations; the demo's default is 300)."""
# Measured on the 2-core dev VM (one thread, 200 iterations, 72x96 images; two runs, while other jobs loaded it to a
# load average of 9-13): the demo's VQ-FF masks of the cat IoU 0.62 and 0.61 vs the ground truth, 0.66 and 0.62 by
# rendering every view; the viewer's relevancy on training cameras 0, 7, 14: cat-minus-rest contrast 0.44 to 0.78,
# IoU of relevancy > 0.55 vs the cat 0.63 to 0.79. A mask of every pixel scores the cat's area share (~0.10), a
# uniform map a contrast of 0: the floors below are far above both.
IOU_FLOOR = 0.4
"""The demo's VQ-FF masks of the cat vs the ground truth (measured 0.61, 0.62)."""
VQFF_VS_RENDERED_MARGIN = 0.1
"""The VQ-FF's IoU may trail the rendered-field query's by at most this (the paper: on par or better)."""
VIEWER_CAMERAS = (0, 7, 14)
"""Training cameras the viewer twin renders (the cat is visible in all three)."""
VIEWER_CONTRAST_FLOOR = 0.25
"""Mean viewer relevancy on the cat's pixels minus that on the rest, on every camera (measured 0.44 to 0.78)."""
VIEWER_IOU_FLOOR = 0.4
"""IoU of the viewer's relevancy > the demo threshold vs the cat's pixels, on every camera (measured 0.63 to 0.79)."""
VIEWER_DARK_LEVEL = 0.25
"""Dark in the browser's picture: below this share of the normalized colormap's range."""
VIEWER_BRIGHT_OUTSIDE_CEILING = 0.15
"""Share of the pixels outside the cat that the browser's picture may paint above VIEWER_DARK_LEVEL (camera 0's view:
0.69 when empty space scored 0.5, 0.04 since it scores 0; a 160x100 render on the dev VM)."""


def cli(*args) -> int:
    return run(tyro.cli(Commands, args=[str(a) for a in args]))


def test_demo_finds_the_prompted_object_through_the_text_encoder(world_demo, tmp_path):
    from vqff_ns.io import load_image
    from vqff_ns.synthetic import load_ground_truth

    out, report = world_demo
    assert report["teacher"] == "world-clip" and report["encoder"]["model_name"] == "vqff-world-clip"
    assert not (out / "scene" / "features").exists()  # nothing to learn from but the images
    truth = load_ground_truth(out / "scene")
    share = np.mean([m.mean() for j in range(truth.num_frames) if (m := truth.object_mask(PROMPT, j)).any()])
    print({k: round(report[k], 3) for k in ("mean_iou_vqff", "mean_iou_without_vqff", "mean_iou_vqff_vs_field")})
    assert report["frames_scored"] >= 20
    assert report["mean_iou_vqff"] > IOU_FLOOR > 3 * share, report
    assert report["mean_iou_vqff"] > report["mean_iou_without_vqff"] - VQFF_VS_RENDERED_MARGIN, report
    # The picture the README shows: a header and three rows of frame | ground truth | relevancy | mask at 2x.
    figure = load_image(Path(report["figure"]))
    h, w = truth.config["image_height"], truth.config["image_width"]
    assert figure.shape == (16 + 3 * 2 * h, 4 * 2 * w, 3)
    # `ns-vqff query --prompt` on the exported file embeds the prompt with an encoder rebuilt from the file: the
    # demo's masks, bit for bit.
    qdir = tmp_path / "q"
    assert cli("query", "--vqff", report["vqff"], "--prompt", PROMPT, "--output-dir", qdir, "--threshold", 0.55) == 0
    summary = json.loads((qdir / "summary.json").read_text())
    names = [frame["name"] for frame in summary["frames"]]
    assert len(names) == report["frames"]
    for name in names:
        ours = np.asarray(Image.open(Path(report["query_dir"]) / f"{name}.png"))
        theirs = np.asarray(Image.open(qdir / f"{name}.png"))
        assert np.array_equal(ours, theirs), name


def test_demo_precomputed_path_quantizes_the_text_embedding_scene(tmp_path):
    """``--teacher precomputed --field none``: the older path (ground-truth text-embedding features, the core engine
    alone), still behind the flag; a few seconds."""
    from vqff_ns.recipes.demo import run_demo

    report = run_demo(
        tmp_path / "demo", field="none", num_frames=8, num_scales=3, progress=False, teacher="precomputed"
    )
    assert report["teacher"] == "precomputed" and report["encoder"]["model_name"] == "vqff-tiny-clip"
    assert report["threshold"] == 0.85  # random weights
    assert report["mean_iou_vqff"] > 0.5
    assert report["mean_cosine_decoded"] > 0.85
    # The file records the encoder, so --prompt works on it from the CLI.
    vqff = tmp_path / "demo" / "scene.vqff"
    assert cli("query", "--vqff", vqff, "--prompt", report["prompt"], "--output-dir", tmp_path / "q") == 0
    with pytest.raises(ValueError, match="world-CLIP teacher trains vqff-lerf only"):
        run_demo(tmp_path / "x", field="langsplat", teacher="world-clip")


def _viewer_prompt_box(pipeline):
    """The "Relevancy prompt" text box, found on the pipeline as nerfstudio's viewer finds its custom elements."""
    from nerfstudio.viewer.utils import parse_object
    from nerfstudio.viewer.viewer_elements import ViewerElement

    boxes = [e for _, e in parse_object(pipeline, ViewerElement, "Custom Elements") if e.name == "Relevancy prompt"]
    assert len(boxes) == 1, "the model shows no (or several) 'Relevancy prompt' boxes in the viewer"
    return boxes[0]


def _contrast_and_iou(relevancy: np.ndarray, gt: np.ndarray, threshold: float) -> tuple[float, float]:
    return float(relevancy[gt].mean() - relevancy[~gt].mean()), float(mask_iou(relevancy > threshold, gt))


def test_viewer_relevancy_of_a_typed_prompt_lights_up_the_object(world_demo):
    from vqff_ns.runs import load_run
    from vqff_ns.synthetic import load_ground_truth

    out, report = world_demo
    truth = load_ground_truth(out / "scene")
    loaded = load_run(report["run_config"], test_mode="test", device="cpu")  # as the viewer script loads it
    pipeline, model = loaded.pipeline, loaded.pipeline.model
    box = _viewer_prompt_box(pipeline)
    # What the viewer does when the user types into the box: the value changes, then the element's callback runs.
    box.value = PROMPT
    box.cb_hook(box)
    dataset = pipeline.datamanager.train_dataset
    index = {name: j for j, name in enumerate(truth.frame_names)}
    scores = []
    with torch_threads(1):
        for i in VIEWER_CAMERAS:
            outputs = model.get_outputs_for_camera(dataset.cameras[i : i + 1].to(model.device), obb_box=None)
            relevancy = outputs["relevancy"][..., 0].float().cpu().numpy()
            gt = truth.object_mask(PROMPT, index[Path(dataset.image_filenames[i]).stem])
            assert relevancy.shape == gt.shape and gt.any()
            scores.append(_contrast_and_iou(relevancy, gt, report["threshold"]))
    print("viewer relevancy (contrast, IoU) per camera:", [(round(c, 3), round(i, 3)) for c, i in scores])
    for contrast, iou in scores:
        assert contrast > VIEWER_CONTRAST_FLOOR, scores
        assert iou > VIEWER_IOU_FLOOR, scores
    # An empty box turns the relevancy outputs off again.
    box.value = ""
    box.cb_hook(box)
    assert "relevancy" not in model.get_outputs_for_camera(dataset.cameras[0:1].to(model.device), obb_box=None)


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


@pytest.mark.slow
@pytest.mark.skipif(
    _chromium() is None,
    reason="no Chromium on this machine (.ci/run installs it where it runs as root with apt-get; Debian: apt-get "
    "install -y chromium)",
)
def test_viewer_in_the_browser_lights_up_the_prompted_object(world_demo, tmp_path):
    from vqff_ns.synthetic import load_ground_truth

    out, report = world_demo
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "viewer_screenshot.py"
    shot, record = tmp_path / "viewer.png", tmp_path / "viewer_relevancy.npz"
    args = ["--load-config", report["run_config"], "--prompt", PROMPT, "--output", shot, "--relevancy-out", record]
    args += ["--points-vqff", report["vqff"]]  # then "Show 3D points" on the run's export, and off again
    # The script bounds each of its waits (900 s); this bound is above their sum so a stuck step names itself.
    proc = subprocess.run([sys.executable, str(script), *map(str, args)], capture_output=True, text=True, timeout=2400)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert Image.open(shot).size == (1280, 800)
    # The relevancy image the viewer sent to the browser for the screenshot, cropped to the training camera's frame.
    sent = np.load(record)
    truth = load_ground_truth(out / "scene")
    gt = truth.object_mask(PROMPT, truth.frame_names.index(str(sent["frame_name"])))
    relevancy = sent["relevancy"]
    gt = downsample_mask(gt, relevancy.shape)
    contrast, iou = _contrast_and_iou(relevancy, gt, report["threshold"])
    # The picture as the viewer paints it: its "Normalize" colormap stretches the whole render's range; outside the
    # cat it must stay dark (a flat 0.5 over empty space, painted mid-range, fails this and still passes contrast).
    full = sent["relevancy_full"]
    shown = (relevancy - full.min()) / max(float(full.max() - full.min()), 1e-6)
    bright_outside = float((shown[~gt] > VIEWER_DARK_LEVEL).mean())
    print(f"browser: contrast {contrast:.3f}, IoU {iou:.3f}, bright outside the cat {bright_outside:.3f}")
    assert contrast > VIEWER_CONTRAST_FLOOR, (contrast, iou)
    assert bright_outside < VIEWER_BRIGHT_OUTSIDE_CEILING, bright_outside
    assert float(shown[gt].mean()) > 2 * VIEWER_DARK_LEVEL, float(shown[gt].mean())  # the cat is lit
    # "Show 3D points" drew the prompt's points (the script waited for them, then for their removal on uncheck).
    assert int(sent["points_drawn"]) > 0, str(sent["points_status"])
