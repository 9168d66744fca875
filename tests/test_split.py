"""Splitting high-variance superpixels (issue 26, item 1): a superpixel across an edge its features show and its colour
does not is split along the features; on a pan scene with images no larger than the features (label resolution
cannot help) it closes most of the gap to the uncompressed maps. Settings are recorded, read back and checked."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from vqff_ns.errors import InputError
from vqff_ns.eval.masks import frame_counts, upsampled_iou
from vqff_ns.quantize import stages
from vqff_ns.quantize.config import QUANTIZER_PRESETS, QuantizerConfig, paper_preset, quantizer_config_from_dict
from vqff_ns.quantize.local import decode_local, local_quantize
from vqff_ns.quantize.split import split_partition, split_superpixels
from vqff_ns.quantize.superpixels import SuperpixelConfig
from vqff_ns.query.baseline import query_maps
from vqff_ns.query.masks import QueryEngine
from vqff_ns.synthetic.pan import PanScene, PanSceneConfig

N_SUPERPIXELS = 384  # 48x64 pixels: 8 per superpixel, the lossless preset's density at 120x160 (2048 of 19,200)
GAIN_FLOOR = 0.08
"""Least accepted IoU gain of splitting (fraction 0.5, the same superpixel count) over SLIC alone on the f = 1 pan
scene below (scene negatives, local codebooks). Measured +0.146: uncompressed 0.963, SLIC 0.842, SLIC + split 0.988."""
GAP_FLOOR = -0.02
"""Lowest accepted gap of the split partition to the uncompressed maps there (the issue's goal; measured +0.025)."""
DEFAULT_GAP_FLOOR = -0.02
"""Lowest accepted gap of the default settings' file (local and global quantization, the query on the file) to the
uncompressed maps on the f = 1 pan scene: the issue's goal. Measured +0.026 (uncompressed 0.963, default 0.989;
without splitting 0.837: -0.126)."""


def _two_halves(h: int, w: int, d: int = 4) -> torch.Tensor:
    """[1, h, w, d] features: e0 on the left half, e1 on the right (what an object edge looks like)."""
    x = torch.zeros(1, h, w, d)
    x[0, :, : w // 2, 0] = 1.0
    x[0, :, w // 2 :, 1] = 1.0
    return x


def test_a_superpixel_across_a_feature_edge_is_split_along_it():
    labels = np.zeros((4, 6), dtype=np.int32)
    labels[:, 4:] = 1  # superpixel 0 spans columns 0-3 (two features), superpixel 1 columns 4-5 (one feature)
    x = _two_halves(4, 6)
    out, s = split_superpixels(labels, 2, {"clip": x}, fraction=1.0)
    assert s == 3
    # Superpixel 0 splits at column 3 (the features' edge); superpixel 1 is uniform (variance 0) and stays whole.
    assert len(np.unique(out[:, :3])) == 1 and len(np.unique(out[:, 3:4])) == 1 and out[0, 0] != out[0, 3]
    assert np.all(out[:, 4:] == 1) and set(np.unique(out)) == {0, 1, 2}
    # The split superpixel's variance was 1 - |(3 e0 + 1 e1) / 4| = 1 - sqrt(10) / 4; none remains.
    codes = local_quantize(x, torch.from_numpy(out), s)
    assert torch.allclose(decode_local(codes, torch.from_numpy(out)), x)


def test_the_budget_and_the_variance_bound_pick_the_superpixels_split():
    labels = np.repeat(np.arange(3, dtype=np.int32), 4)[None].repeat(2, axis=0)  # 2x12: three 2x4 superpixels
    x = torch.zeros(1, 2, 12, 4)
    x[0, :, :, 0] = 1.0
    x[0, :, 3, :] = torch.tensor([0.0, 1.0, 0.0, 0.0])  # superpixel 0: 3 of 4 columns e0, 1 e1 (variance 0.209)
    x[0, :, 6:8, :] = torch.tensor([0.0, 0.0, 1.0, 0.0])  # superpixel 1: half e0, half e2 (variance 0.293)
    one, s1 = split_superpixels(labels, 3, {"clip": x}, fraction=0.1)  # ceil(0.3) = 1: the larger distortion
    assert s1 == 4 and len(np.unique(one[:, 4:8])) == 2 and len(np.unique(one[:, :4])) == 1
    both, s2 = split_superpixels(labels, 3, {"clip": x}, fraction=0.9)
    assert s2 == 5 and len(np.unique(both[:, :4])) == 2 and np.all(both[:, 8:] == 2)
    bound = 1.0 - math.sqrt(10) / 4 + 0.01  # just above superpixel 0's variance
    bounded, s3 = split_superpixels(labels, 3, {"clip": x}, fraction=0.9, min_variance=bound)
    assert s3 == 4 and np.array_equal(bounded, one)


def test_finer_labels_split_on_the_feature_grid():
    labels = np.zeros((8, 12), dtype=np.int32)  # one superpixel over labels at 2x the 4x6 features
    out, s = split_superpixels(labels, 1, {"clip": _two_halves(4, 6)}, fraction=1.0)
    assert s == 2 and len(np.unique(out[:, :6])) == 1 and len(np.unique(out[:, 6:])) == 1 and out[0, 0] != out[0, 6]


def test_the_sorted_segment_sums_of_cuda_equal_the_cpu_index_add(monkeypatch):
    """On CUDA the split sums superpixels by sorted segment sums (the one-hot matmul they replaced cost 0.25 s per
    lossless frame), the sort set up once per split: both ways give the same sums (empty segments zero), for every map
    of a block, and the same split."""
    from vqff_ns.quantize import split

    g = torch.Generator().manual_seed(0)
    rows, seg = torch.randn(3, 500, 7, generator=g), torch.randint(0, 40, (500,), generator=g)
    seg[seg == 3] = 4  # segment 3 is empty
    by_index_add = split._Segments(seg, 41, "index_add").sum(rows)
    by_sorted = split._Segments(seg, 41, "sorted").sum(rows)
    torch.testing.assert_close(by_sorted, by_index_add, rtol=1e-6, atol=1e-6)
    assert torch.equal(by_sorted[:, 3], torch.zeros(3, 7)) and torch.equal(by_sorted[:, 40], torch.zeros(3, 7))
    for m in range(3):  # a block's maps sum as each map alone
        assert torch.equal(split._Segments(seg, 41, "sorted").sum(rows[m : m + 1])[0], by_sorted[m])
    with pytest.raises(ValueError, match="past the 30 segments"):
        split._Segments(seg, 30, "sorted")
    labels = np.repeat(np.repeat(np.arange(12, dtype=np.int32).reshape(3, 4), 6, axis=0), 6, axis=1)  # 18x24
    features = {"clip": torch.randn(2, 18, 24, 8, generator=g), "dino": torch.randn(1, 18, 24, 5, generator=g)}
    expected = split_superpixels(labels, 12, features, fraction=0.5)
    original = split._Segments
    monkeypatch.setattr(split, "_Segments", lambda s_, n, mode: original(s_, n, "sorted"))
    got = split_superpixels(labels, 12, features, fraction=0.5)
    assert got[1] == expected[1] > 12 and np.array_equal(got[0], expected[0])


@pytest.mark.parametrize("label_size", [(18, 24), (36, 48)])
def test_the_maps_taken_a_block_at_a_time_give_the_bits_of_one_map_at_a_time(monkeypatch, label_size):
    """The split holds a set's scales in blocks (``MAX_SPLIT_ELEMENTS``); the variance and the split are the same bits
    whether a block is one map or all of them, and at labels finer than the features."""
    from vqff_ns.quantize import split

    g = torch.Generator().manual_seed(1)
    h, w = label_size
    labels = np.repeat(np.repeat(np.arange(12, dtype=np.int32).reshape(3, 4), h // 3, axis=0), w // 4, axis=1)
    ramp = torch.linspace(0.0, 3.0, 24)[None, None, :, None]
    features = {"clip": torch.randn(5, 18, 24, 8, generator=g) + ramp, "dino": torch.randn(1, 18, 24, 5, generator=g)}
    seg, pix, weight, _ = split._units(labels, 12, (18, 24), torch.device("cpu"))
    results = []
    for limit in (1, 1 << 26):  # one map a block; every map of a set in one block
        monkeypatch.setitem(split.MAX_SPLIT_ELEMENTS, "cpu", limit)
        blocks = list(split._map_blocks(features, pix))
        assert len(blocks) == (6 if limit == 1 else 2)
        unit_weight = None if pix is None else weight
        variance = split.superpixel_variance(blocks, split._Segments(seg, 12), unit_weight)
        results.append((variance, split_superpixels(labels, 12, features, fraction=0.5)))
    (v1, s1), (v2, s2) = results
    assert torch.equal(v1[0], v2[0]) and torch.equal(v1[1], v2[1])
    assert s1[1] == s2[1] > 12 and np.array_equal(s1[0], s2[0])


def _split_case(label_size: tuple[int, int], seed: int = 5):
    """A 18x24 frame of two sets whose features ramp across it (so superpixels vary) and 12 block superpixels, at
    ``label_size``."""
    g = torch.Generator().manual_seed(seed)
    h, w = label_size
    labels = np.repeat(np.repeat(np.arange(12, dtype=np.int32).reshape(3, 4), h // 3, axis=0), w // 4, axis=1)
    ramp = torch.linspace(0.0, 3.0, 24)[None, None, :, None]
    features = {"clip": torch.randn(3, 18, 24, 8, generator=g) + ramp, "dino": torch.randn(1, 18, 24, 5, generator=g)}
    return labels, features


@pytest.mark.parametrize("label_size", [(18, 24), (36, 48)])
def test_the_split_kernels_split_as_the_torch_sums(label_size):
    """backend triton (the CUDA path: kernels.segments' sums and dots, here through Triton's interpreter) splits the
    same superpixels the same way as the torch code (the CPU path), at the features' resolution and finer."""
    labels, features = _split_case(label_size)
    expected = split_superpixels(labels, 12, features, fraction=0.5, backend="torch")
    got = split_superpixels(labels, 12, features, fraction=0.5, backend="triton")
    assert got[1] == expected[1] > 12 and np.array_equal(got[0], expected[0])
    with pytest.raises(InputError, match="kernel backend must be auto, triton or torch"):
        split_superpixels(labels, 12, features, fraction=0.5, backend="cuda")


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_the_cuda_split_is_deterministic_and_splits_as_the_cpu():
    labels, features = _split_case((36, 48))
    cuda = {k: v.cuda() for k, v in features.items()}
    expected = split_superpixels(labels, 12, features, fraction=0.5)
    runs = [split_superpixels(labels, 12, cuda, fraction=0.5, backend=b) for b in ("auto", "auto", "torch")]
    for got in runs:
        assert got[1] == expected[1] and np.array_equal(got[0], expected[0])


def test_off_returns_the_partition_itself():
    labels = np.zeros((4, 6), dtype=np.int32)
    config = QUANTIZER_PRESETS["lossless"]
    got = split_partition(labels, 1, None, {"clip": _two_halves(4, 6)}, config)
    assert got[0] is labels and got[1] == 1 and got[2] is None


@pytest.fixture(scope="module")
def pan_f1():
    """Images = features (f = 1): 48x64, small blobs; label resolution cannot help here."""
    config = PanSceneConfig(
        num_frames=4, image_height=48, image_width=64, feature_downscale=1, num_objects=8, feature_dim=32, seed=3
    )
    scene = PanScene(config)
    return scene, [scene.features_tensor(i) for i in range(scene.num_frames)]


def _local_iou(scene: PanScene, features, config: QuantizerConfig | None) -> float:
    """Mean IoU (scene negatives, objects covering >= 20 pixels) of the query on the locally quantized maps
    (superpixels, optional split, spherical means; the global codebook left out) or, with None, the maps."""
    e = scene.embeddings
    ious = []
    for i, x in enumerate(features):
        if config is not None:
            labels, s = stages.frame_partition(scene.image(i), tuple(x.shape[1:3]), config)
            labels, s, _ = split_partition(labels, s, None, {"clip": x}, config)
            lt = torch.from_numpy(labels)
            x = decode_local(local_quantize(x, lt, s), lt)
        for k in range(1, scene.num_instances):
            gt = scene.instance_ids(i) == k
            if not frame_counts(gt, min_pixels=20):
                continue
            pos, neg = torch.from_numpy(e[k]), torch.from_numpy(np.delete(e, k, axis=0))
            _, _, rel, _ = query_maps(x, pos, neg)
            ious.append(upsampled_iou((rel > 0.5).numpy(), gt))
    return float(np.mean(ious))


def _with_split(fraction: float) -> QuantizerConfig:
    base = QUANTIZER_PRESETS["lossless"]
    sp = dataclasses.replace(base.superpixels, n_superpixels=N_SUPERPIXELS, split_fraction=fraction)
    return dataclasses.replace(base, superpixels=sp)


def test_splitting_closes_the_gap_where_images_equal_the_features(pan_f1):
    scene, features = pan_f1
    uncompressed = _local_iou(scene, features, None)
    plain = _local_iou(scene, features, _with_split(0.0))
    split = _local_iou(scene, features, _with_split(0.5))
    print(f"IoU uncompressed {uncompressed:.3f}, SLIC {plain:.3f}, SLIC + split {split:.3f}")
    assert split - plain >= GAIN_FLOOR
    assert split - uncompressed >= GAP_FLOOR


def test_a_file_quantized_with_splitting_reads_back_with_its_settings(pan_f1, tmp_path):
    from vqff_ns.quantize.quantizer import FeatureSetInfo, FrameInput, quantize_frames
    from vqff_ns.vqff import VQFeatureField

    scene, features = pan_f1
    frames = [FrameInput(scene.frame_names[i], scene.image(i), {"clip": features[i]}) for i in range(len(features))]
    config = dataclasses.replace(
        QUANTIZER_PRESETS["lossless"],
        superpixels=SuperpixelConfig(n_superpixels=N_SUPERPIXELS, split_fraction=0.5),
        batch_size=2,
    )
    sets = {"clip": FeatureSetInfo(list(scene.scales))}
    vqff = quantize_frames(lambda i: frames[i], len(frames), sets, config, tmp_path / "s.vqff", progress=False)
    # What SLIC makes before the split, not split (the default would split here: images at the features' size).
    slic_only = SuperpixelConfig(n_superpixels=round(N_SUPERPIXELS / 1.5), split_fraction=0.0)
    plain_config = dataclasses.replace(config, superpixels=slic_only)
    plain = quantize_frames(lambda i: frames[i], len(frames), sets, plain_config, tmp_path / "p.vqff", progress=False)
    loaded = VQFeatureField.load(tmp_path / "s.vqff")
    assert np.array_equal(loaded.labels, vqff.labels)
    recorded = quantizer_config_from_dict(loaded.metadata["quantization"])
    assert recorded.superpixels.split_fraction == 0.5
    # SLIC made 2/3 of the count, then at most half of its superpixels were split, each in two.
    split_segments, slic_segments = ((v.superpixel_counts > 0).sum(1) for v in (vqff, plain))
    assert np.all(split_segments > slic_segments) and np.all(split_segments <= np.ceil(1.5 * slic_segments))


def test_the_settings_round_trip_through_the_file_record():
    config = dataclasses.replace(
        QUANTIZER_PRESETS["lossless"], superpixels=SuperpixelConfig(split_fraction=0.5, split_variance=0.1)
    )
    record = config.to_dict()
    assert record["superpixels"]["split_fraction"] == 0.5 and record["superpixels"]["split_variance"] == 0.1
    assert quantizer_config_from_dict(record) == config
    # Off (as the default is fitted at f = 4), the record has no split keys (files made before the option stay
    # byte-identical) and reads back as off; the default as given records None (fitted per file), and reads back so.
    plain = QUANTIZER_PRESETS["lossless"].fitted(120, 160, (30, 40))[0].to_dict()
    assert "split_fraction" not in plain["superpixels"] and "split_variance" not in plain["superpixels"]
    assert quantizer_config_from_dict(plain).superpixels.split_fraction == 0.0
    given = QUANTIZER_PRESETS["lossless"].to_dict()
    assert given["superpixels"]["split_fraction"] is None and quantizer_config_from_dict(given) == QuantizerConfig()


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("split_fraction", -0.1),
        ("split_fraction", 1.0),
        ("split_fraction", float("nan")),
        ("split_fraction", True),
        ("split_variance", 1.5),
        ("split_variance", "0.1"),
    ],
)
def test_bad_values_are_refused(field, value):
    with pytest.raises(InputError, match=rf"{field} \(--{field.replace('_', '-')}\) must be a number in \[0, 1\)"):
        SuperpixelConfig(**{field: value})


@pytest.mark.parametrize(
    ("label_size", "feature_size", "used"),
    [
        ((120, 160), (120, 160), 0.5),
        ((120, 160), (60, 80), 0.5),
        ((120, 160), (30, 40), 0.0),
        ((100, 100), (48, 48), 0.0),
    ],
    ids=["f=1", "f=2", "f=4", "f=2.08"],
)
def test_the_default_splits_where_the_labels_are_no_finer_than_twice_the_features(label_size, feature_size, used):
    lossless = QUANTIZER_PRESETS["lossless"]
    assert lossless.superpixels.split_fraction is None  # fitted to the maps
    fitted, adapted = lossless.fitted(*label_size, feature_size)
    assert fitted.superpixels.split_fraction == used and "split_fraction" not in adapted
    # A value given is used as given (0: off) at any ratio.
    for given in (0.0, 0.25):
        config = dataclasses.replace(lossless, superpixels=SuperpixelConfig(split_fraction=given))
        assert config.fitted(*label_size, feature_size)[0].superpixels.split_fraction == given
    # The paper preset never splits: its labels are the feature maps' (as any config's with label_resolution
    # 'features'), and so is the patch grid's.
    for config in (QUANTIZER_PRESETS["paper"], paper_preset(superpixels=SuperpixelConfig(64))):
        assert config.fitted(*feature_size, feature_size)[0].superpixels.split_fraction == 0.0
    patch = QuantizerConfig(local_quantizer="patch")
    assert patch.fitted(*patch.label_size(label_size, feature_size), feature_size)[0].superpixels.split_fraction == 0


def _frames(scene: PanScene, features) -> list:
    from vqff_ns.quantize.quantizer import FrameInput

    return [FrameInput(scene.frame_names[i], scene.image(i), {"clip": features[i]}) for i in range(len(features))]


def test_the_file_records_the_split_fraction_used(pan_f1, tmp_path):
    from vqff_ns.quantize.quantizer import FeatureSetInfo, quantize_frames
    from vqff_ns.vqff import VQFeatureField

    scene, features = pan_f1
    frames = _frames(scene, features)[:2]
    sets = {"clip": FeatureSetInfo(list(scene.scales))}
    config = dataclasses.replace(QUANTIZER_PRESETS["lossless"], superpixels=SuperpixelConfig(96), batch_size=2)
    quantize_frames(lambda i: frames[i], 2, sets, config, tmp_path / "f1.vqff", progress=False)
    recorded = VQFeatureField.load(tmp_path / "f1.vqff").metadata["quantization"]["superpixels"]
    assert recorded["split_fraction"] == 0.5  # the value used, not None
    assert quantizer_config_from_dict({"superpixels": recorded}).superpixels.split_fraction == 0.5
    # Images at 4x the features (each feature pixel the mean of a 4x4 block): not split, and the record has no split
    # keys (the bytes of files made before splitting existed).
    coarse = [
        dataclasses.replace(
            f,
            features={
                "clip": torch.nn.functional.avg_pool2d(f.features["clip"].permute(0, 3, 1, 2), 4)
                .permute(0, 2, 3, 1)
                .contiguous()
            },
        )
        for f in frames
    ]
    quantize_frames(lambda i: coarse[i], 2, sets, config, tmp_path / "f4.vqff", progress=False)
    file = VQFeatureField.load(tmp_path / "f4.vqff")
    assert file.feature_map_size == (12, 16) and file.image_size == (48, 64)
    superpixels = file.metadata["quantization"]["superpixels"]
    assert "split_fraction" not in superpixels and "split_variance" not in superpixels


def _file_iou(scene: PanScene, features, config: QuantizerConfig, path) -> float:
    """Mean IoU (scene negatives, objects covering >= 20 pixels) of the query on the file ``config`` quantizes the
    frames into (superpixels, local and global quantization)."""
    from vqff_ns.quantize.quantizer import FeatureSetInfo, quantize_frames

    frames = _frames(scene, features)
    sets = {"clip": FeatureSetInfo(list(scene.scales))}
    engine = QueryEngine(quantize_frames(lambda i: frames[i], len(frames), sets, config, path, progress=False))
    e = scene.embeddings
    ious = []
    for k in range(1, scene.num_instances):
        result = engine.query(e[k], np.delete(e, k, axis=0), threshold=0.5)
        for i in range(scene.num_frames):
            gt = scene.instance_ids(i) == k
            if frame_counts(gt, min_pixels=20):
                ious.append(upsampled_iou(result.mask(i), gt))
    return float(np.mean(ious))


def test_the_default_is_within_0_02_of_the_uncompressed_maps_where_images_equal_the_features(pan_f1, tmp_path):
    """Issue 26's goal at f = 1 (label resolution cannot help): the default settings, at the lossless preset's density
    (N_SUPERPIXELS), now split, and their file's masks come within 0.02 IoU of the uncompressed maps'; without the
    split (what the default was before) they do not."""
    scene, features = pan_f1
    uncompressed = _local_iou(scene, features, None)
    default = dataclasses.replace(QUANTIZER_PRESETS["lossless"], superpixels=SuperpixelConfig(N_SUPERPIXELS))
    unsplit = dataclasses.replace(default, superpixels=SuperpixelConfig(N_SUPERPIXELS, split_fraction=0.0))
    got = _file_iou(scene, features, default, tmp_path / "default.vqff")
    before = _file_iou(scene, features, unsplit, tmp_path / "unsplit.vqff")
    print(f"IoU uncompressed {uncompressed:.3f}, default {got:.3f}, without splitting {before:.3f}")
    assert got - uncompressed >= DEFAULT_GAP_FLOOR
    assert before - uncompressed < DEFAULT_GAP_FLOOR
