"""The viewer's "Show 3D points" (issue 27, item 4): the prompt's fused points drawn with viser's ``add_point_cloud``.

The GUI handlers run as the viewer runs them (an element's value set, then its callback) against a minimal stand-in
for viser's server that records ``add_point_cloud`` and ``remove``. The file is a text-embedding synthetic room
quantized with its ground-truth depth, its poses moved into a made-up dataparser frame (rotation, translation,
scale) that the file records, as an export's are; the drawn points are mapped back with that transform here and
checked against the cat's true solid (``synthetic.raycast``'s placement), not against the model.
"""

from __future__ import annotations

import dataclasses
import types

import numpy as np
import pytest
import torch
from world_geometry import solid_distance

from vqff_ns import VQFeatureField
from vqff_ns.scripts.vqff import parse_args, run
from vqff_ns.synthetic.raycast import OBJECT_CATALOG, place_objects
from vqff_ns.viewer.points import NO_FILE, POINT_CLOUD_NAME, POINTS_CHECKBOX
from vqff_ns.viewer.relevancy import RelevancyPrompt

PROMPT = "cat"
SCALE_RATIO = 10.0  # nerfstudio.viewer.viewer.VISER_NERFSTUDIO_SCALE_RATIO, as its camera frustums are placed
ANGLE, SHIFT, SCALE = 0.7, np.array([0.3, -0.2, 0.1]), 0.45
"""The made-up dataparser transform: rotation about z by ANGLE, then SHIFT, then times SCALE."""


def _rotation(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """A 10-view text-embedding room (the tiny random CLIP's embeddings of the instance names) quantized with the
    ground truth's depth, then its poses and depth put in the dataparser frame the file records."""
    from vqff_ns.recipes.pipeline import write_synthetic_dataset

    root = tmp_path_factory.mktemp("viewer_points")
    config = dict(num_frames=10, image_height=72, image_width=96, num_scales=2, feature_downscale=2)
    scene, folder, spec = write_synthetic_dataset(root / "scene", config, embeddings="text", seed_points_stride=None)
    capture = root / "capture.vqff"
    args = ["quantize", "--images-dir", folder / "images", "--features-dir", folder / "features", "--output", capture]
    args += ["--depth-dir", folder / "depths", "--cameras", folder / "transforms.json", "--preset", "paper"]
    assert run(parse_args([*map(str, args), "--n-superpixels", "192", "--batch-size", "5", "--device", "cpu"])) == 0
    vqff = VQFeatureField.load(capture)
    rotation = _rotation(ANGLE)
    poses = np.array(vqff.camera_to_worlds, dtype=np.float64)
    poses[:, :3, :3] = rotation @ poses[:, :3, :3]
    poses[:, :3, 3] = SCALE * (poses[:, :3, 3] @ rotation.T + SHIFT)
    depth = dataclasses.replace(vqff.depth, maps=(vqff.depth.maps.astype(np.float32) * SCALE).astype(np.float16))
    transform = np.concatenate([rotation, SHIFT[:, None]], axis=1)
    metadata = {**vqff.metadata, "dataparser_transform": transform.tolist(), "dataparser_scale": SCALE}
    moved = dataclasses.replace(vqff, camera_to_worlds=poses.astype(np.float32), depth=depth, metadata=metadata)
    path = moved.save(root / "scene.vqff")
    without_depth = dataclasses.replace(vqff, depth=None).save(root / "no_depth.vqff")
    return scene, spec, path, without_depth


class _Handle:
    def __init__(self, scene, name, points, colors, point_size) -> None:
        self.scene, self.name, self.points, self.colors, self.point_size = scene, name, points, colors, point_size

    def remove(self) -> None:
        self.scene.nodes.pop(self.name, None)


class _Scene:
    """What ``RelevancyPointCloud`` uses of ``viser.ViserServer().scene``: ``add_point_cloud`` (a node of that name
    replaces the last one) and the handle's ``remove``."""

    def __init__(self) -> None:
        self.nodes: dict[str, _Handle] = {}
        self.calls = 0

    def add_point_cloud(self, name, points, colors, point_size=0.1, point_shape="square", **_):
        assert points.ndim == 2 and points.shape[1] == 3 and colors.shape == points.shape and colors.dtype == np.uint8
        self.calls += 1
        self.nodes[name] = _Handle(self, name, points, colors, point_size)
        return self.nodes[name]


def _prompt(scene, spec, vqff_path=None) -> tuple[RelevancyPrompt, _Scene]:
    """The model's prompt box on a stand-in model (CPU, the room's encoder spec), its viewer control set up on a
    stand-in viewer as nerfstudio's viewer does when it starts."""
    field = types.SimpleNamespace(device=torch.device("cpu"), feature_encoder_spec=lambda feature="clip": spec)
    prompt = RelevancyPrompt(field, vqff_path=vqff_path)  # LERF's canonical negatives
    server = types.SimpleNamespace(scene=_Scene())
    prompt.points.control._setup(types.SimpleNamespace(viser_server=server))
    return prompt, server.scene


def _set(element, value) -> None:
    """As the viewer does on a user's edit: the value changes, then the element's callback runs."""
    element.value = value
    element.cb_hook(element)


def _cat(scene):
    cfg = scene.config
    return next(
        o
        for o in place_objects(OBJECT_CATALOG[: cfg.num_objects], cfg.layout_radius, cfg.seed)
        if o.spec.name == PROMPT
    )


def test_show_3d_points_draws_the_prompted_object_in_the_viewers_frame_and_unchecking_removes_it(room):
    scene, spec, path, _ = room
    prompt, viser_scene = _prompt(scene, spec, vqff_path=path)
    points = prompt.points
    assert points.checkbox.name == POINTS_CHECKBOX and points.checkbox.value is False  # off by default
    elements = prompt.viewer_elements()
    assert list(elements)[0] == "relevancy_prompt" and sorted(elements) == list(elements)  # the box first in the GUI
    _set(prompt.text_box, PROMPT)
    assert prompt.prompt == PROMPT and viser_scene.calls == 0 and not points.shown  # a prompt alone draws nothing

    _set(points.checkbox, True)
    assert viser_scene.calls == 1 and list(viser_scene.nodes) == [POINT_CLOUD_NAME], points.status.value
    assert points.threshold.value == 0.85  # the file's recorded threshold (random-init CLIP)
    cloud = viser_scene.nodes[POINT_CLOUD_NAME]
    # Back to the scene's own frame by the transform the file records, undone here independently of the code.
    world = ((cloud.points.astype(np.float64) / SCALE_RATIO / SCALE) - SHIFT) @ _rotation(ANGLE)
    obj = _cat(scene)
    voxel = cloud.point_size / SCALE_RATIO / SCALE
    inside = (solid_distance(obj, world) <= 0.5 * voxel).mean()
    print(f"{len(world)} points, {inside:.3f} inside the cat's solid, voxel {voxel:.4f}")
    assert len(world) >= 30 and inside >= 0.95, (len(world), inside)
    centre = np.array([obj.x, obj.y, obj.spec.height / 2])
    assert np.linalg.norm(world.mean(axis=0) - centre) <= max(obj.footprint_radius, obj.spec.height / 2) / 2
    assert str(len(world)) in points.status.value
    # Coloured by relevancy (turbo above the threshold): not one flat colour.
    assert len(np.unique(cloud.colors, axis=0)) > 1
    # A higher threshold redraws fewer points.
    _set(points.threshold, 0.9)
    assert viser_scene.calls == 2 and 0 < len(viser_scene.nodes[POINT_CLOUD_NAME].points) < len(world)

    # A new prompt redraws (another object's points); one of nothing in the room removes them.
    _set(prompt.text_box, "rocket")
    assert viser_scene.calls == 3 and POINT_CLOUD_NAME in viser_scene.nodes
    rocket = viser_scene.nodes[POINT_CLOUD_NAME].points.astype(np.float64) / SCALE_RATIO / SCALE - SHIFT
    assert np.median(solid_distance(obj, rocket @ _rotation(ANGLE))) > 2 * voxel  # not on the cat
    _set(prompt.text_box, "chair")
    assert viser_scene.calls == 3 and viser_scene.nodes == {} and points.status.value.startswith("0 points")
    # Unchecking removes the cloud, and a prompt then draws nothing.
    _set(prompt.text_box, PROMPT)
    assert viser_scene.calls == 4 and POINT_CLOUD_NAME in viser_scene.nodes
    _set(points.checkbox, False)
    assert viser_scene.nodes == {} and not points.shown and points.status.value == "off"
    _set(prompt.text_box, "rocket")
    assert viser_scene.calls == 4 and viser_scene.nodes == {}


def test_show_3d_points_without_a_file_with_depth_says_so_in_one_line(room, capsys):
    scene, spec, path, without_depth = room
    prompt, viser_scene = _prompt(scene, spec)  # no viewer_vqff in the model config
    points = prompt.points
    _set(prompt.text_box, PROMPT)
    _set(points.checkbox, True)
    assert viser_scene.nodes == {} and points.status.value == NO_FILE
    _set(points.file_box, str(without_depth))
    assert viser_scene.nodes == {} and "no_depth.vqff has no depth set: export the run again" in points.status.value
    _set(points.file_box, str(path.parent / "missing.vqff"))
    assert viser_scene.nodes == {} and points.status.value.startswith("cannot read ")
    assert "has no depth set" in capsys.readouterr().out  # also on the viewer's console
    # Typing a good file's path draws the points at once.
    _set(points.file_box, str(path))
    assert list(viser_scene.nodes) == [POINT_CLOUD_NAME], points.status.value


def test_a_zero_embedding_empty_space_has_relevancy_zero_not_one_half(room):
    """A ray through empty space renders the zero embedding, which LERF's relevancy scores exactly 0.5 (equal logits
    against every phrase); the viewer scores it 0, so its normalized colormap paints empty space dark."""
    from vqff_ns.query.relevancy import relevancy as lerf_relevancy
    from vqff_ns.viewer.relevancy import PromptRelevancy

    _, spec, _, _ = room
    scorer = PromptRelevancy(spec)
    scorer.set_prompt(PROMPT, device="cpu")
    positive, negatives = scorer.embeddings
    unit = torch.nn.functional.normalize(torch.randn(5, positive.shape[0]), dim=-1)
    embeddings = torch.cat([unit, torch.zeros(3, positive.shape[0]), positive[None]]).view(3, 3, -1)
    scores = scorer(embeddings).view(-1)
    assert float(lerf_relevancy(torch.zeros(1, positive.shape[0]), positive, negatives)[0]) == pytest.approx(0.5)
    torch.testing.assert_close(scores[:5], lerf_relevancy(unit, positive, negatives))
    assert scores[5:8].tolist() == [0.0, 0.0, 0.0] and float(scores[8]) > 0.5
