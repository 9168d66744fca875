"""The honest end-to-end test (issue 16, item 2): a text prompt finds the cat through the real teacher paths.

vqff-lerf (the vqff-lerf-tiny preset, room settings) is trained on the synthetic room's rendered images through the
CLIP-pyramid teacher encoded by the shipped world CLIP, and vqff-langsplat through LangSplat's region teacher (nested
superpixels, each region's masked crop encoded by the world CLIP) - no ground-truth feature anywhere in training, no
DINO - exported, and queried by text through the encoder the file records
(``vqff_ns.recipes.grounding.run_grounding``). Masks are scored against the ground-truth instance masks, next to the
same query by rendering every view. The vqff-lerf run is the session's ``world_grounding`` (``world_fixtures.py``),
which the lifting and EQA tests reuse.
"""

from __future__ import annotations

import pytest

# vqff-lerf at world_fixtures.GROUNDING_ITERATIONS (200). Measured on the 2-core dev VM (one thread; 138 s for the whole
# run, 93 s of it training, at load average 3-4.5 from other jobs; 114 s in pytest at a lighter load): "cat" IoU 0.607
# and 0.620 through the VQ-FF, 0.638 and 0.642 by rendering every view; localization 1.00 (24 of 24 frames); "the
# cat" 0.593 and 0.635; this session (load average ~12): 0.611 / 0.607 in pytest (the shared fixture), 0.633 / 0.651
# in the benchmark's process; absent prompts ("dog", "banana", "car") empty on every frame. A mask of every pixel
# scores the cat's area share, 0.10, an empty mask 0, so the floors below are far above either. "coffee cup" is not
# held to a floor: 0.04 at 200 iterations, 0.57 at 600 (the mug is small: 4% of a frame, tiles of 7 to 36 px). Since
# the recipes train on every view (issue 26; nerfstudio-data held 10% out before), on the same VM: "cat" 0.645 -> 0.701
# through the VQ-FF, 0.654 -> 0.709 rendered, localization 1.00; "coffee cup" 0.098 -> 0 (localization 0.75 -> 0.46).
IOU_FLOOR = 0.4
"""Margin 0.2 below the measured 0.607 (four times the all-pixel mask's IoU)."""
LOCALIZATION_FLOOR = 0.75
"""Measured 1.00; LERF's localization over the frames where the cat is visible."""
VQFF_VS_RENDERED_MARGIN = 0.1
"""The VQ-FF's IoU may trail the rendered-field query's by at most this (the paper: on par or better)."""


@pytest.mark.slow
def test_text_prompt_grounds_through_the_pyramid_teacher(world_grounding):
    report = world_grounding.report
    assert report["teacher"] == "clip-pyramid" and report["encoder"]["model_name"] == "vqff-world-clip"
    assert not (world_grounding.scene_dir / "features").exists()  # nothing to learn from but the images
    _check_grounding(report, IOU_FLOOR, LOCALIZATION_FLOOR)


def _check_grounding(report: dict, iou_floor: float, localization_floor: float) -> None:
    cat = report["present"]["cat"]
    print(
        {
            p: (round(r["vqff"]["mean_iou"], 3), round(r["rendered"]["mean_iou"], 3))
            for p, r in report["present"].items()
        }
    )
    assert cat["vqff"]["frames_visible"] >= 0.8 * report["frames"]
    assert cat["vqff"]["mean_iou"] > iou_floor > 3 * cat["all_pixels_iou"], cat
    assert cat["vqff"]["localization"] > localization_floor, cat
    assert cat["vqff"]["mean_iou"] > cat["rendered"]["mean_iou"] - VQFF_VS_RENDERED_MARGIN, cat
    # A phrasing never trained with the cat's crops finds it too.
    assert report["present"]["the cat"]["vqff"]["mean_iou"] > iou_floor, report["present"]["the cat"]
    # Things not in the scene: empty masks on (nearly) every frame.
    for prompt, row in report["absent"].items():
        assert row["vqff_empty_frames"] >= 0.9, (prompt, row)


# vqff-langsplat at the CI size of langsplat_config(): 16 views, Gaussians seeded from a point cloud of every 8th
# pixel's depth (as COLMAP's points; random seeds reach IoU 0 at 200 iterations: the cat's relevancy peaks at 0.36 on
# average), 150 iterations. Measured on the 2-core dev VM (one thread, load average ~12 from other jobs; 217 s in
# pytest, 71.5 s of CPU for the whole benchmark process; the same numbers in both): "cat" IoU 0.439 through the VQ-FF,
# 0.449 by rendering every view; localization 0.875 (14 of 16 frames); "the cat" 0.464 and 0.465; absent prompts empty
# on every frame. The region teacher itself (world-CLIP crops of the images, no field) scores the cat 0.55 at its
# subpart level, so the field gets most of its teacher. Larger runs: 24 views, every 8th pixel, 200 iterations: 0.519
# and 0.530; 16 views, every 6th pixel, 200 iterations: 0.684 and 0.609. "coffee cup" (0 here, 0.15 in those) has no
# floor, as for vqff-lerf.
LANGSPLAT_IOU_FLOOR = 0.3
"""Margin 0.14 below the measured 0.439 (three times the all-pixel mask's IoU, 0.097)."""
LANGSPLAT_LOCALIZATION_FLOOR = 0.6
"""Measured 0.875."""


def langsplat_config():
    from vqff_ns.recipes.grounding import GroundingConfig

    return GroundingConfig(field="langsplat", num_frames=16, iterations=150, seed_points_stride=8)


@pytest.mark.slow
def test_text_prompt_grounds_through_the_region_teacher(tmp_path):
    from vqff_ns.recipes.grounding import run_grounding

    report = run_grounding(tmp_path, langsplat_config())
    assert report["field"] == "langsplat" and report["teacher"] == "regions"
    assert report["encoder"]["model_name"] == "vqff-world-clip"
    assert report["scales"] == 3  # the subpart, part and whole levels
    assert not (tmp_path / "scene" / "features").exists()  # nothing to learn from but the images (and seed points)
    _check_grounding(report, LANGSPLAT_IOU_FLOOR, LANGSPLAT_LOCALIZATION_FLOOR)
