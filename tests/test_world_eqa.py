"""EQA frame selection, non-circular (issue 16, item 6): a question naming the cat, on the world-CLIP VQ-FF.

The session's grounding run (``world_fixtures.world_grounding``: vqff-lerf trained through the world-CLIP pyramid
teacher on the rendered images only, exported) is the episode. A question goes through the rule-based keyword
extractor and :func:`~vqff_ns.eqa.selection.select_relevant_frames` (mask areas from the codebook, nothing rendered);
the frames it finds relevant are scored against the ground-truth cat masks, which no step of the run saw.

The cat is in every one of the 24 views (11.6% of a frame at most, 5.6% at least, shrinking over the arc's last
third), so "visible" alone would make every selected frame right. The selection's own criterion is applied to the
ground truth instead: a frame is relevant when the cat's true mask covers at least ``min_area`` of it, which the
arc's last views do not at the paper's 10%; precision and recall are of the frames passing the area filter.
"""

from __future__ import annotations

import numpy as np
import pytest

QUESTION = "Where is the cat?"
"""A question naming the cat; the rule-based extractor keeps "cat"."""

# Measured on the 2-core dev VM (the shared 200-iteration run, threshold 0.55), two runs (in pytest / in the benchmark
# process: the training is not bit-identical across processes): at the paper's min_area 0.10, 18 / 17 frames pass the
# area filter, 16 pass it on the ground truth: precision 0.889 / 0.941, recall 1.00 / 1.00; at min_area 0.05 (every
# view shows the cat at >= 5.4%: visibility) 22 / 20 of 24 frames, recall 0.917 / 0.833; Spearman correlation of the
# frames' mask areas with their true areas 0.637 / 0.801; of the 8 frames selected at max_frames 8, 6 / 7 truly pass.
PRECISION_FLOOR = 0.7
"""Frames passing the area filter that truly pass it, at min_area 0.10 (measured 0.889, 0.941)."""
RECALL_FLOOR = 0.8
"""Truly passing frames that pass the area filter, at min_area 0.10 (measured 1.00, 1.00)."""
VISIBLE_RECALL_FLOOR = 0.7
"""Views of the cat (all 24) that pass the area filter at min_area 0.05 (measured 0.917, 0.833)."""
AREA_CORRELATION_FLOOR = 0.4
"""Spearman correlation of the frames' mask areas with the cat's true areas (measured 0.637, 0.801)."""
SELECTED_PRECISION_FLOOR = 0.6
"""Share of the frames selected at max_frames 8 that truly pass min_area 0.10 (measured 0.75, 0.875)."""


def gt_area(world_grounding, vqff, prompt: str = "cat") -> np.ndarray:
    """Share of each VQ-FF frame the ground-truth mask of ``prompt`` covers (at the VQ-FF's map resolution)."""
    from vqff_ns.eval.masks import downsample_mask
    from vqff_ns.synthetic import load_ground_truth

    truth = load_ground_truth(world_grounding.scene_dir)
    index = {n: i for i, n in enumerate(truth.frame_names)}
    size = tuple(vqff.labels.shape[1:])
    return np.array([downsample_mask(truth.object_mask(prompt, index[n]), size).mean() for n in vqff.frame_names])


def precision_recall(predicted, actual) -> tuple[float, float]:
    predicted, actual = set(predicted), set(actual)
    both = len(predicted & actual)
    return both / max(len(predicted), 1), both / max(len(actual), 1)


@pytest.mark.slow
def test_question_selects_the_frames_the_cat_fills(world_grounding):
    from scipy.stats import spearmanr

    from vqff_ns.eqa.config import SelectionConfig
    from vqff_ns.eqa.selection import PAPER_MIN_AREA, select_relevant_frames
    from vqff_ns.query.masks import QueryEngine
    from vqff_ns.vqff import VQFeatureField

    vqff = VQFeatureField.load(world_grounding.vqff_path)
    engine = QueryEngine(vqff)
    threshold = world_grounding.report["threshold"]
    area = gt_area(world_grounding, vqff)
    scores = {}
    for min_area in (PAPER_MIN_AREA, 0.05):
        found = select_relevant_frames(
            vqff, QUESTION, engine=engine, config=SelectionConfig(threshold=threshold, min_area=min_area)
        )
        truth = np.flatnonzero(area >= min_area)
        scores[min_area] = (found, *precision_recall(found.selection.relevant, truth))
    found, precision, recall = scores[PAPER_MIN_AREA]
    chosen = select_relevant_frames(
        vqff, QUESTION, engine=engine, config=SelectionConfig(threshold=threshold, max_frames=8)
    )
    selected_precision = precision_recall(chosen.indices, np.flatnonzero(area >= PAPER_MIN_AREA))[0]
    rho = float(spearmanr(found.area_fraction, area)[0])
    print({k: (len(v[0].selection.relevant), round(v[1], 3), round(v[2], 3)) for k, v in scores.items()}, rho)
    assert found.keywords == "cat" and not found.selection.fallback
    assert precision > PRECISION_FLOOR and recall > RECALL_FLOOR, (precision, recall, found.to_dict())
    assert scores[0.05][2] > VISIBLE_RECALL_FLOOR, scores[0.05][
        2
    ]  # the views that show the cat (all of them) are found
    assert rho > AREA_CORRELATION_FLOOR, (rho, found.area_fraction, area)
    assert chosen.selection.num_selected == 8 and selected_precision > SELECTED_PRECISION_FLOOR, chosen.to_dict()


@pytest.mark.slow
def test_question_about_an_absent_thing_falls_back(world_grounding):
    from vqff_ns.eqa.config import SelectionConfig
    from vqff_ns.eqa.selection import select_relevant_frames, uniform_indices

    threshold = world_grounding.report["threshold"]
    for question in ("Where did I leave the dog?", "Is there a banana on the table?"):
        selection = select_relevant_frames(
            world_grounding.vqff_path, question, config=SelectionConfig(threshold=threshold, max_frames=8)
        )
        assert selection.selection.relevant == (), selection.to_dict()  # no frame has a mask: nothing relevant
        assert selection.selection.fallback and set(selection.selection.groups) == {"uniform"}
        assert list(selection.indices) == uniform_indices(24, 8)  # the documented baseline, 8 strided frames
        assert float(selection.area_fraction.max()) == 0.0
