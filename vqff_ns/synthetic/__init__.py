"""Synthetic scene with exact ground truth (images, instance ids, depth, multi-scale features) for tests and demos."""

from vqff_ns.synthetic.scene import (
    AVAILABLE_OBJECTS,
    SyntheticFrame,
    SyntheticGroundTruth,
    SyntheticScene,
    SyntheticSceneConfig,
    load_ground_truth,
)

__all__ = [
    "AVAILABLE_OBJECTS",
    "SyntheticFrame",
    "SyntheticGroundTruth",
    "SyntheticScene",
    "SyntheticSceneConfig",
    "load_ground_truth",
]
