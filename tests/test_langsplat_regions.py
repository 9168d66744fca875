"""Region teacher features of vqff-langsplat: mask hierarchies, per-region CLIP embeddings, cache, errors."""

import json
import sys
import types

import numpy as np
import pytest
import torch

from vqff_ns.data.langsplat_datamanager import PrecomputedTeacher, PrecomputedTeacherConfig
from vqff_ns.data.regions import (
    RegionTeacherConfig,
    SAMMaskGenerator,
    SAMMaskGeneratorConfig,
    SuperpixelHierarchyMaskGeneratorConfig,
    levels_from_scales,
    paint_masks,
    region_crops,
)
from vqff_ns.encoders import TINY_CLIP_MODEL_NAME, OpenCLIPEncoderConfig


@pytest.fixture(scope="module")
def frame():
    from vqff_ns.synthetic import SyntheticScene, SyntheticSceneConfig

    scene = SyntheticScene(SyntheticSceneConfig(num_frames=2, image_height=48, image_width=64))
    return scene.render_frame(0).image


def tiny_teacher(cache_dir, **kwargs) -> RegionTeacherConfig:
    encoder = OpenCLIPEncoderConfig(model_name=TINY_CLIP_MODEL_NAME, pretrained=None)
    return RegionTeacherConfig(encoder=encoder, cache_dir=cache_dir, **kwargs)


def test_superpixel_hierarchy_nests_three_granularities(frame):
    labels = SuperpixelHierarchyMaskGeneratorConfig(segments=(96, 24, 6)).setup().generate(frame)
    assert labels.shape == (3, 48, 64) and labels.dtype == np.int32
    counts = [int(level.max()) + 1 for level in labels]
    assert (labels >= 0).all()  # every pixel has a region at every level
    assert counts[0] > counts[1] > counts[2] >= 2
    for level, count in enumerate(counts):
        assert set(np.unique(labels[level])) == set(range(count))  # contiguous labels
    for fine, coarse in ((0, 1), (1, 2)):
        pairs = np.unique(np.stack([labels[fine].ravel(), labels[coarse].ravel()]), axis=1)
        assert pairs.shape[1] == counts[fine]  # each finer region lies inside exactly one coarser region
    with pytest.raises(ValueError, match="decreasing"):
        SuperpixelHierarchyMaskGeneratorConfig(segments=(8, 32, 4)).setup()


def test_every_pixel_of_a_region_gets_its_embedding(frame, tmp_path):
    teacher = tiny_teacher(
        tmp_path, mask_generator=SuperpixelHierarchyMaskGeneratorConfig(segments=(48, 12, 4))
    ).setup()
    labels = teacher.mask_generator.generate(frame)
    maps = teacher.maps(frame)
    assert maps.index.shape == (3, 48, 64) and maps.table.shape[1] == 64 and maps.dim == teacher.dim == 64
    assert maps.table.shape[0] == sum(int(level.max()) + 1 for level in labels)
    torch.testing.assert_close(maps.table.float().norm(dim=-1), torch.ones(maps.table.shape[0]), atol=2e-3, rtol=0)
    for level in range(3):
        dense = maps.dense(level)
        assert dense.shape == (48, 64, 64)
        for r in np.unique(labels[level]):
            region = torch.from_numpy(labels[level] == r)
            values = dense[region]
            torch.testing.assert_close(values, values[:1].expand_as(values))  # one embedding per region
    # The regions of a level are disjoint, so their crops and embeddings differ (a coarse region made of a single
    # finer region has that region's crop, hence its embedding: compare within levels).
    table, offset = maps.table.float(), 0
    for level in range(3):
        rows = table[offset : offset + int(labels[level].max()) + 1]
        assert (torch.cdist(rows, rows) + torch.eye(len(rows))).min() > 0
        offset += len(rows)
    # The levels differ: a coarse region embeds a larger crop than the fine regions inside it.
    assert not torch.allclose(maps.dense(0), maps.dense(2))


def test_cache_hit_skips_masks_and_encoding(frame, tmp_path):
    first = tiny_teacher(tmp_path).setup()
    maps = first.maps(frame)
    assert first.encodes == 1 and len(list(tmp_path.glob("*.safetensors"))) == 1
    second = tiny_teacher(tmp_path).setup()

    def fail(*args, **kwargs):
        raise AssertionError("a cache hit must not run the mask generator or the encoder")

    second.encoder.encode_image = fail
    second.mask_generator.generate = fail
    again = second.maps(frame)
    assert second.encodes == 0
    assert torch.equal(again.index, maps.index) and torch.equal(again.table, maps.table)
    # Another image, another generator config or another encoder seed: misses.
    other = tiny_teacher(tmp_path, mask_generator=SuperpixelHierarchyMaskGeneratorConfig(segments=(64, 16, 4))).setup()
    other.maps(frame)
    assert other.encodes == 1
    assert first.key(frame) != first.key(np.ascontiguousarray(frame[::-1])) != other.key(frame)
    seeded = RegionTeacherConfig(
        encoder=OpenCLIPEncoderConfig(model_name=TINY_CLIP_MODEL_NAME, pretrained=None, init_seed=1), cache_dir=tmp_path
    ).setup()
    assert seeded.key(frame) != first.key(frame)
    uncached = tiny_teacher(tmp_path, use_cache=False).setup()
    uncached.maps(frame)
    assert uncached.encodes == 1


def test_region_crops_black_out_the_background_and_pad_to_square():
    image = np.full((10, 20, 3), 200, dtype=np.uint8)
    labels = np.zeros((10, 20), dtype=np.int32)
    labels[2:6, 3:15] = 1  # a 4 x 12 region: padded to 12 x 12, centred vertically
    labels[0, 0] = 0
    crops = region_crops(image, labels, (12, 12))
    assert crops.shape == (2, 3, 12, 12)
    assert torch.allclose(crops[1, :, 4:8, :], torch.full((3, 4, 12), 200 / 255))  # the region itself
    assert crops[1, :, :4].abs().max() == 0 and crops[1, :, 8:].abs().max() == 0  # padding is black
    # Region 0 surrounds region 1: its box is the whole image and region 1's pixels are black in its crop.
    assert crops[0].min() == 0 and crops[0].max() > 0.7


def test_paint_masks_keeps_the_smallest_mask_per_pixel():
    big = np.zeros((6, 6), dtype=bool)
    big[:, :4] = True
    small = np.zeros((6, 6), dtype=bool)
    small[1:3, 1:3] = True
    hidden = np.zeros((6, 6), dtype=bool)  # fully painted over by nothing: empty masks vanish
    labels = paint_masks(np.stack([small, big, hidden]))
    assert (labels[small] == labels[1, 1]).all() and (labels[big & ~small] == labels[0, 0]).all()
    assert labels[1, 1] != labels[0, 0]
    assert (labels[:, 4:] == -1).all()
    assert set(np.unique(labels)) == {-1, 0, 1}


class _FakeSam:
    mask_threshold = 0.0

    def to(self, device):
        return self

    def eval(self):
        return self


class _FakePredictor:
    """SAM's predictor API: per point a small square, the image quadrant and the whole image (shuffled order)."""

    def __init__(self, model):
        self.model = model
        self.transform = types.SimpleNamespace(apply_coords=lambda coords, size: coords)

    def set_image(self, image):
        self.size = image.shape[:2]

    def predict_torch(self, point_coords, point_labels, multimask_output=True, return_logits=False):
        assert multimask_output and return_logits
        h, w = self.size
        ys, xs = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
        masks = []
        for x, y in point_coords[:, 0]:
            small = ((xs - x).abs() < 3) & ((ys - y).abs() < 3)
            quadrant = ((xs < w / 2) == (x < w / 2)) & ((ys < h / 2) == (y < h / 2))
            masks.append(torch.stack([quadrant, torch.ones_like(small), small]))
        logits = torch.stack(masks).float() * 10 - 5
        return logits, torch.full(logits.shape[:2], 0.9), None


def test_sam_generator_sorts_masks_into_levels(frame, tmp_path, monkeypatch):
    fake = types.ModuleType("segment_anything")
    fake.sam_model_registry = {"vit_b": lambda checkpoint: _FakeSam()}
    fake.SamPredictor = _FakePredictor
    monkeypatch.setitem(sys.modules, "segment_anything", fake)
    checkpoint = tmp_path / "sam_vit_b.pth"
    checkpoint.write_bytes(b"weights")
    config = SAMMaskGeneratorConfig(
        checkpoint=checkpoint, model_type="vit_b", points_per_side=4, points_per_batch=5, min_mask_area=10
    )
    generator = config.setup()
    labels = generator.generate(frame)
    assert labels.shape == (3, 48, 64)
    assert set(np.unique(labels[2])) == {0}  # whole: the image (16 identical masks, NMS keeps one)
    assert set(np.unique(labels[1])) == {0, 1, 2, 3}  # part: the four quadrants
    assert labels[0].max() + 1 == 16 and (labels[0] == -1).any()  # subpart: 16 small squares, gaps uncovered
    assert generator.spec()["type"] == "sam" and len(generator.spec()["checkpoint_sha256"]) == 12


def test_sam_errors_say_what_to_do(tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError, match="needs a local checkpoint.*superpixel"):
        SAMMaskGenerator(SAMMaskGeneratorConfig())
    with pytest.raises(FileNotFoundError, match="nope.pth not found"):
        SAMMaskGenerator(SAMMaskGeneratorConfig(checkpoint=tmp_path / "nope.pth"))
    checkpoint = tmp_path / "sam.pth"
    checkpoint.write_bytes(b"weights")
    monkeypatch.setitem(sys.modules, "segment_anything", None)  # not installed: import fails
    with pytest.raises(ImportError, match="segment_anything package: pip install"):
        SAMMaskGenerator(SAMMaskGeneratorConfig(checkpoint=checkpoint))


def _feature_files(tmp_path, shape, names=("a", "b")):
    features_dir = tmp_path / "features"
    features_dir.mkdir(exist_ok=True)
    rng = np.random.default_rng(0)
    for name in names:
        np.save(features_dir / f"{name}.npy", rng.normal(size=shape).astype(np.float16))
    return [tmp_path / "images" / f"{name}.png" for name in names]


def test_precomputed_teacher_picks_three_levels(tmp_path):
    images = _feature_files(tmp_path, (4, 6, 8, 16))
    teacher = PrecomputedTeacher(PrecomputedTeacherConfig(), tmp_path, images)
    assert teacher.levels == (0, 2, 3) and teacher.dim == 16 and teacher.encoder_spec is None
    maps = teacher.maps(images[1])
    stored = np.load(tmp_path / "features" / "b.npy").astype(np.float32)
    for level, scale in enumerate((0, 2, 3)):
        expected = torch.nn.functional.normalize(torch.from_numpy(stored[scale]), dim=-1)
        torch.testing.assert_close(maps.dense(level), expected, atol=2e-3, rtol=0)
    chosen = PrecomputedTeacher(PrecomputedTeacherConfig(levels=(1, 2, 3)), tmp_path, images)
    assert chosen.levels == (1, 2, 3)


def test_teacher_errors_are_clear(tmp_path):
    images = _feature_files(tmp_path, (2, 6, 8, 16))
    with pytest.raises(ValueError, match="hold 2 scale.*needs 3"):
        PrecomputedTeacher(PrecomputedTeacherConfig(), tmp_path, images)
    with pytest.raises(ValueError, match="out of range"):
        levels_from_scales(4, (0, 1, 4))
    with pytest.raises(ValueError, match="exactly 3"):
        levels_from_scales(4, (0, 1))
    with pytest.raises(FileNotFoundError, match="features directory .* not found"):
        PrecomputedTeacher(PrecomputedTeacherConfig(features_dir=tmp_path / "missing"), tmp_path, images)
    with pytest.raises(FileNotFoundError, match="have no feature file"):
        PrecomputedTeacher(PrecomputedTeacherConfig(), tmp_path, [*images, tmp_path / "images" / "c.png"])
    other = tmp_path / "other"
    other.mkdir()
    images = _feature_files(other, (3, 6, 8, 16))
    spec = other / "spec.json"
    spec.write_text(json.dumps({"type": "open_clip", "dim": 512}))
    with pytest.raises(ValueError, match="dimension 16, but their encoder spec says dim=512"):
        PrecomputedTeacher(PrecomputedTeacherConfig(encoder_spec=spec), other, images)
    np.save(other / "features" / "b.npy", np.zeros((3, 6, 8, 12), dtype=np.float16))
    teacher = PrecomputedTeacher(PrecomputedTeacherConfig(), other, images)
    with pytest.raises(ValueError, match="differs from the first training image"):
        teacher.maps(images[1])
