"""The recipes train on every frame (issue 26, item 3): the peers score views they trained on (LangSplat renders its
training views, 3D-OVS trains on all images), while nerfstudio-data's default holds 10% of the frames out as
eval-only. Every recipe trainer config's dataparser, set up on a 12-view scene, gives all 12 frames to training, so
``ns-vqff eval`` has no labelled frame to warn about."""

from __future__ import annotations

import copy

import pytest

from vqff_ns.eval.sources import held_out_warnings
from vqff_ns.recipes.grounding import GroundingConfig, langsplat_world_clip_trainer_config, world_clip_trainer_config
from vqff_ns.recipes.training import (
    langsplat_trainer_config,
    lerf_tiny_trainer_config,
    lerf_trainer_config,
    lerf_variant_trainer_config,
)
from vqff_ns.synthetic import SyntheticScene, SyntheticSceneConfig

NUM_FRAMES = 12
"""Views of the scene: nerfstudio-data's default (train_split_fraction 0.9: ceil(10.8) = 11 trained) holds one out."""

RECIPES = {
    "lerf": lambda scene, out: lerf_trainer_config(scene, out, iterations=1),
    "lerf-tiny": lambda scene, out: lerf_tiny_trainer_config(scene, out, iterations=1),
    "lerf-default": lambda scene, out: lerf_variant_trainer_config(scene, out, 1, "default"),
    "langsplat": lambda scene, out: langsplat_trainer_config(scene, out, iterations=1),
    "world-clip-lerf": lambda scene, out: world_clip_trainer_config(scene, out, GroundingConfig(iterations=1)),
    "world-clip-langsplat": lambda scene, out: langsplat_world_clip_trainer_config(
        scene, out, GroundingConfig(iterations=1, field="langsplat")
    ),
}
"""The trainer configs of the recipes (demo, pipeline, grounding; the peer benchmark trains ``world-clip-lerf``)."""


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    config = SyntheticSceneConfig(num_frames=NUM_FRAMES, image_height=24, image_width=32)
    return SyntheticScene(config).write(tmp_path_factory.mktemp("views") / "scene", write_features=False)


@pytest.mark.parametrize("recipe", list(RECIPES))
def test_the_recipe_trains_on_every_labelled_frame(recipe, scene_dir, tmp_path):
    trainer = RECIPES[recipe](scene_dir, tmp_path / "outputs")
    dataparser = copy.deepcopy(trainer.pipeline.datamanager.dataparser)
    dataparser.data = trainer.pipeline.datamanager.data  # as the datamanager sets it up
    outputs = dataparser.setup().get_dataparser_outputs("train")
    trained = {path.stem for path in outputs.image_filenames}
    every = {path.stem for path in (scene_dir / "images").glob("*.png")}
    assert len(every) == NUM_FRAMES and trained == every
    # What `ns-vqff eval --load-config` checks against the labelled frames: nothing held out.
    assert held_out_warnings({"lerf-ovs": sorted(every), "3d-ovs": sorted(every)}, trained) == []
