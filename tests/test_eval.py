"""`ns-vqff eval`: every metric against a hand-computed reference on tiny inputs, then end-to-end runs."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch
import tyro
from PIL import Image

from vqff_ns.eval.ablation import (
    PCALPIPS,
    AblationAccumulator,
    LPIPSUnavailable,
    local_codes_and_cosine,
    pca_basis,
    pca_image,
    pca_image_of_codes,
)
from vqff_ns.eval.config import AblationConfig, EvalConfig, LocalizationConfig, SyntheticEvalConfig
from vqff_ns.eval.fidelity import FidelityAccumulator, sample_views
from vqff_ns.eval.localization import (
    LocalizationAccumulator,
    ViewTruth,
    boxes_from_instance_ids,
    ids_at_resolution,
    load_lerf_localization,
    match_lerf_views,
)
from vqff_ns.eval.memory import memory_table
from vqff_ns.eval.metrics import (
    mask_box,
    max_relevancy_pixel,
    mean_cosine,
    pixel_in_box,
    precision_recall,
    spherical_mean_reference,
)
from vqff_ns.vqff import FeatureSet, VQFeatureField, encode_labels

torch.set_num_threads(1)
SIG10 = 1.0 / (1.0 + math.exp(-10.0))  # LERF relevancy of a pixel equal to the query, orthogonal to the negative


# ---------------------------------------------------------------------- fidelity
def test_cosine_and_reference_on_a_2x2_map():
    # Two pixels [1, 0], two [0, 1] (scaled: features are normalized first). Spherical mean = [1, 1] / sqrt(2).
    x = torch.tensor([[[3.0, 0.0], [0.0, 2.0]], [[1.0, 0.0], [0.0, 5.0]]])
    assert spherical_mean_reference(x) == pytest.approx(1 / math.sqrt(2))
    decoded = torch.tensor([[1.0, 0.0]]).expand(2, 2, 2)
    assert mean_cosine(decoded, x) == pytest.approx(0.5)  # (1 + 0 + 1 + 0) / 4
    assert mean_cosine(x, x) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="differ in shape"):
        mean_cosine(x, x[:1])


def test_fidelity_accumulator_means_over_views_then_scales():
    acc = FidelityAccumulator(2)
    a = torch.tensor([[[1.0, 0.0]]])  # [H=1, W=1, D=2]
    b = torch.tensor([[[1.0, 1.0]]])
    acc.add_map(0, a, a)  # 1
    acc.add_map(0, a, b)  # 1/sqrt(2)
    acc.add_map(1, a, -a)  # -1
    acc.add_map(1, a, a)  # 1
    r = acc.report()
    assert r["num_views"] == 2
    assert r["vqff_per_scale"] == pytest.approx([(1 + 1 / math.sqrt(2)) / 2, 0.0])
    assert r["vqff"] == pytest.approx((1 + 1 / math.sqrt(2)) / 4)
    assert r["reference"] == pytest.approx(1.0)  # a single pixel is its own spherical mean


def test_sample_views_at_stride_n_over_20():
    assert sample_views(45) == list(range(0, 40, 2))  # stride floor(45 / 20) = 2, 20 views
    assert sample_views(10) == list(range(10))  # stride 1
    assert sample_views(300) == list(range(0, 300, 15))
    assert sample_views(7, 3) == [0, 2, 4]
    with pytest.raises(ValueError):
        sample_views(0)


# ---------------------------------------------------------------------- localization metrics
def test_max_relevancy_pixel_ties_take_lower_medians():
    rel = np.zeros((3, 3))
    rel[0, 0] = rel[0, 2] = rel[2, 2] = 1.0  # rows [0, 0, 2] -> 0; columns [0, 2, 2] -> 2
    assert max_relevancy_pixel(rel) == (0, 2)
    rel = np.zeros((2, 4))
    rel[1, 1] = 0.5
    assert max_relevancy_pixel(rel) == (1, 1)


def test_boxes_and_pixel_centres():
    ids = np.zeros((4, 5), dtype=np.uint8)
    ids[1:3, 2:4] = 2
    ids[0, 0] = 4
    assert mask_box(ids == 2) == (2.0, 1.0, 4.0, 3.0)
    assert mask_box(ids == 3) is None
    boxes, absent = boxes_from_instance_ids(ids, ["bg", "floor", "cat", "dog", "mouse"], ["cat", "dog", "mouse"], 2)
    assert boxes == {"cat": [(2.0, 1.0, 4.0, 3.0)]} and absent == ["dog"]  # mouse: 1 pixel, neither
    assert pixel_in_box((1, 2), (2.0, 1.0, 4.0, 3.0)) and pixel_in_box((2, 3), (2.0, 1.0, 4.0, 3.0))
    assert not pixel_in_box((0, 2), (2.0, 1.0, 4.0, 3.0)) and not pixel_in_box((1, 4), (2.0, 1.0, 4.0, 3.0))


def test_pr_curve_on_three_views_with_known_relevancies_and_boxes():
    rels = [np.zeros((4, 4)) for _ in range(3)]
    rels[0][1, 1] = 0.9  # box (0, 0, 2, 2): hit
    rels[1][3, 3] = 0.8  # box (0, 0, 2, 2): miss
    rels[2][2, 0] = 0.7  # box (0, 2, 1, 4): hit (centre (0.5, 2.5))
    boxes = [(0, 0, 2, 2), (0, 0, 2, 2), (0, 2, 1, 4)]
    hits = np.array([pixel_in_box(max_relevancy_pixel(r), b) for r, b in zip(rels, boxes, strict=True)])
    assert hits.tolist() == [True, False, True]
    curve = precision_recall(np.array([r.max() for r in rels]), hits, num_positives=3)
    assert curve.thresholds.tolist() == pytest.approx([0.9, 0.8, 0.7])
    assert curve.precision.tolist() == pytest.approx([1.0, 0.5, 2 / 3])
    assert curve.recall.tolist() == pytest.approx([1 / 3, 1 / 3, 2 / 3])
    assert curve.average_precision == pytest.approx(1 / 3 * 1.0 + 1 / 3 * 2 / 3)  # 5/9


def test_pr_curve_ties_enter_together_and_absent_queries_cost_precision():
    # Two detections at 0.9 (one hit, one false positive on an absent phrase), one hit at 0.5; 2 boxes.
    curve = precision_recall(np.array([0.9, 0.9, 0.5]), np.array([True, False, True]), num_positives=2)
    assert curve.precision.tolist() == pytest.approx([0.5, 2 / 3])
    assert curve.recall.tolist() == pytest.approx([0.5, 1.0])
    assert curve.average_precision == pytest.approx(0.5 * 0.5 + 0.5 * 2 / 3)
    with pytest.raises(ValueError, match="at least one ground-truth box"):
        precision_recall(np.array([0.5]), np.array([False]), 0)


def _one_hot_vqff():
    """1 frame of 2x2 pixels, superpixel 0 = pixel (0, 0), superpixel 1 = the rest; one scale with codes [1, 0]
    (superpixel 0) and [0, 1] (superpixel 1)."""
    return VQFeatureField(
        labels=np.array([[[0, 1], [1, 1]]], dtype=np.uint16),
        superpixel_counts=np.array([[1, 3]], dtype=np.int32),
        feature_sets={
            "clip": FeatureSet(
                "clip",
                codebook=np.array([[1, 0], [0, 1]], dtype=np.float16),
                scale_offsets=np.array([0, 2]),
                tables=np.array([[[0, 1]]], dtype=np.uint8),
                scales=[0.0],
            )
        },
        frame_names=["f0"],
    )


def test_localization_accumulator_vqff_and_dense_on_handcrafted_inputs():
    from vqff_ns.query.masks import QueryEngine

    vqff = _one_hot_vqff()
    positives = {"cat": np.array([1.0, 0.0]), "dog": np.array([0.0, 1.0])}
    negatives = np.array([[0.0, 1.0]])
    truths = [ViewTruth(0, {"cat": [(0.0, 0.0, 1.0, 1.0)]}, absent=["dog"])]
    acc = LocalizationAccumulator(truths, positives, negatives, query_absent=True)
    acc.add_vqff(QueryEngine(vqff))
    # Dense maps: the VQ-FF's own decode, so both methods agree exactly.
    acc.add_dense(0, torch.from_numpy(vqff.decode(0, 0))[None])
    r = acc.report()
    assert r["num_queries"] == 2 and r["num_positives"] == 1
    cat = next(q for q in r["queries"] if q["label"] == "cat")
    dog = next(q for q in r["queries"] if q["label"] == "dog")
    for method in ("vqff", "dense"):
        assert cat[method]["score"] == pytest.approx(SIG10, abs=1e-6) and cat[method]["pixel"] == [0, 0]
        assert cat[method]["hit"]
        # 'dog' equals its own negative: relevancy 0.5 everywhere -> ties over all 4 pixels -> lower medians (0, 0).
        assert dog[method]["score"] == pytest.approx(0.5, abs=1e-6) and dog[method]["pixel"] == [0, 0]
        assert not dog[method]["hit"]
        m = r["methods"][method]
        assert m["accuracy"] == 1.0 and m["average_precision"] == pytest.approx(1.0)
        assert m["curve"]["precision"] == pytest.approx([1.0, 0.5])
    with pytest.raises(ValueError, match="no ground-truth boxes"):
        LocalizationAccumulator([ViewTruth(0, {}, ["dog"])], positives, negatives, True)
    with pytest.raises(ValueError, match="no embedding"):
        LocalizationAccumulator(truths, {"cat": positives["cat"]}, negatives, True)


def test_ids_at_resolution_block_majority():
    ids = np.array([[1, 1, 2, 2], [1, 3, 2, 0], [0, 0, 3, 3], [0, 0, 3, 3]], dtype=np.uint8)
    assert ids_at_resolution(ids, (2, 2)).tolist() == [[1, 2], [0, 3]]
    assert ids_at_resolution(ids, (4, 4)) is ids


# ---------------------------------------------------------------------- memory
def test_memory_table_of_a_handcrafted_vqff():
    n, h, w, s, d = 2, 2, 3, 2, 4
    vqff = VQFeatureField(
        labels=np.zeros((n, h, w), dtype=np.uint16),  # 2 * 6 * 2 = 24 bytes in memory, stored deflated
        superpixel_counts=np.array([[6, 0], [6, 0]], dtype=np.int32),  # 16 bytes
        feature_sets={
            "clip": FeatureSet(
                "clip",
                codebook=np.ones((6, d), dtype=np.float16),  # 6 * 4 * 2 = 48 bytes
                scale_offsets=np.array([0, 4, 6]),  # scale 0: 4 codes, scale 1: 2
                tables=np.zeros((n, 2, s), dtype=np.uint8),  # 8 bytes
                scales=[0.0, 1.0],
            )
        },
        frame_names=["a", "b"],
    )
    m = memory_table(vqff)
    c = m["sets"]["clip"]
    labels = encode_labels(vqff.labels)[0].size  # as on disk (format 2): two deflated streams of 12 zero bytes
    assert 0 < labels < 2 * 24
    shared = (labels + 16) / 2 * 1e-6
    assert c["codebook_mb"] == pytest.approx(24e-6) and c["tables_mb"] == pytest.approx(4e-6)
    assert c["shared_mb"] == pytest.approx(shared) and c["indices_mb"] == pytest.approx(4e-6 + shared)
    assert c["combined_mb"] == pytest.approx(28e-6 + shared) and m["total_mb_per_frame"] == pytest.approx(
        28e-6 + shared
    )
    assert c["index_bits_per_scale"] == pytest.approx(2.0) and c["index_bits_total"] == pytest.approx(math.log2(6))
    assert c["uncompressed_float32_mb"] == pytest.approx(2 * 6 * 4 * 4 * 1e-6)  # M H W D * 4 bytes per frame
    assert c["paper_layout_mb"] == pytest.approx((2 * 6 * 4 + 6 * 4 * 4 / 2) * 1e-6)  # int32 maps + float32 codes


# ---------------------------------------------------------------------- ablation
def _halves_map():
    """4x4 map, left half [1, 0], right half [0, 1]."""
    x = torch.zeros(4, 4, 2)
    x[:, :2, 0] = 1.0
    x[:, 2:, 1] = 1.0
    return x


def test_patch_ablation_on_a_map_of_two_halves():
    acc = AblationAccumulator(AblationConfig(patch_sizes=[2, 4], n_superpixels=[], lpips=False), {"clip": 2})
    image = np.zeros((8, 8, 3), dtype=np.uint8)
    x = _halves_map()
    acc.add_view(image, {"clip": torch.stack([x, x])})
    r = acc.report()
    assert r["lpips_available"] is False and "not requested" in r["lpips_message"]
    rows = {row["patch_size"]: row for row in r["sets"]["clip"]["patch"]}
    assert rows[2]["codes_per_map"] == 4 and rows[2]["cosine"] == pytest.approx(1.0)  # every patch is constant
    assert rows[4]["codes_per_map"] == 1 and rows[4]["cosine"] == pytest.approx(1 / math.sqrt(2))  # one patch
    with pytest.raises(ValueError, match="out of range"):
        AblationAccumulator(AblationConfig(scales=[5]), {"clip": 2})


def test_fast_ablation_scores_equal_the_quantizer_path():
    from vqff_ns.quantize.local import local_quantize, normalize

    g = torch.Generator().manual_seed(0)
    x = torch.randn(6, 5, 8, generator=g)
    labels = torch.randint(0, 4, (6, 5), generator=g)
    codes, cosine = local_codes_and_cosine(normalize(x.reshape(-1, 8)), labels, 4)
    reference = local_quantize(x[None], labels, 4)[0]
    torch.testing.assert_close(codes, reference)
    assert cosine == pytest.approx(mean_cosine(reference[labels], x), abs=1e-6)
    basis = pca_basis(x)
    torch.testing.assert_close(pca_image_of_codes(codes, labels, basis), pca_image(reference[labels], basis))


def test_pca_image_spans_the_original_and_lpips_needs_weights(tmp_path, monkeypatch):
    x = _halves_map()
    x[0, 0] = torch.tensor([1.0, 1.0])
    basis = pca_basis(x)
    img = pca_image(x, basis)
    assert img.shape == (3, 4, 4) and float(img.min()) == 0.0 and float(img.max()) == pytest.approx(1.0)
    assert torch.all(img[2] == 0)  # D = 2: no third principal direction, that channel is 0
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "empty"))
    with pytest.raises(LPIPSUnavailable, match="pretrained AlexNet weights"):
        PCALPIPS()
    acc = AblationAccumulator(AblationConfig(patch_sizes=[2], n_superpixels=[], lpips=True), {"clip": 1})
    acc.add_view(np.zeros((4, 4, 3), dtype=np.uint8), {"clip": x[None]})
    r = acc.report()
    assert not r["lpips_available"] and "TORCH_HOME" in r["lpips_message"]
    assert r["sets"]["clip"]["patch"][0]["lpips"] is None and r["sets"]["clip"]["patch"][0]["cosine"] > 0.9


def test_lpips_of_identical_pca_images_is_zero(offline_torch_home):
    # offline_torch_home holds random AlexNet weights under the pretrained name: rejected by default (their hash is
    # not the name's), usable when asked; LPIPS of an image with itself is exactly 0 whatever the weights.
    with pytest.raises(LPIPSUnavailable, match="placeholder weights"):
        PCALPIPS()
    metric = PCALPIPS(verify_weights=False)
    a = torch.rand(2, 3, 8, 10, generator=torch.Generator().manual_seed(0))
    assert metric(a, a) == pytest.approx(0.0, abs=1e-7)
    assert metric(a, 1 - a) > 0


# ---------------------------------------------------------------------- LERF's annotation layout
def _write_lerf(folder, poses, fovs, boxes, size=(8, 12), image_stems=None, legacy=True):
    """keyframes.json (legacy: column-major string + properties; else viser list + fov) and <i>_rgb.json files."""
    folder.mkdir(parents=True, exist_ok=True)
    frames = []
    for pose, fov in zip(poses, fovs, strict=True):
        if legacy:
            frames.append(
                {
                    "matrix": json.dumps(pose.T.reshape(-1).tolist()),
                    "properties": json.dumps([["FOV", fov], ["NAME", "c"]]),
                }
            )
        else:
            frames.append({"matrix": pose.reshape(-1).tolist(), "fov": fov, "aspect": 1.5})
    (folder / "keyframes.json").write_text(json.dumps({"render_height": 16, "render_width": 24, "keyframes": frames}))
    for k, shapes in boxes.items():
        stem = image_stems[k] if image_stems else f"{k}_rgb"
        labelme = {
            "imageHeight": size[0],
            "imageWidth": size[1],
            "imagePath": f"{stem}.png",
            "shapes": [{"label": label, "points": pts, "shape_type": "rectangle"} for label, pts in shapes],
        }
        (folder / f"{k}_rgb.json").write_text(json.dumps(labelme))
    return folder


def test_lerf_layout_poses_fov_and_boxes(tmp_path):
    pose = np.eye(4)
    pose[:3, 3] = [1.0, 2.0, 3.0]
    pose[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    boxes = {
        0: [("cup", [[6, 4], [0, 0]])],
        2: [("cup", [[0, 0], [3, 2]]), ("cup", [[9, 6], [12, 8]]), ("tea", [[1, 1], [2, 2]])],
    }
    for legacy in (True, False):
        lerf = load_lerf_localization(
            _write_lerf(tmp_path / str(legacy), [pose, pose, pose], [90.0, 60.0, 90.0], boxes, legacy=legacy)
        )
        np.testing.assert_allclose(lerf.camera_to_worlds[0], pose)
        assert lerf.fov_degrees.tolist() == [90.0, 60.0, 90.0]
        assert lerf.focal_lengths()[0] == pytest.approx(8.0)  # H / 2 / tan(45 deg)
        assert lerf.focal_lengths()[1] == pytest.approx(8.0 * math.sqrt(3))
        assert lerf.names == ["0_rgb", "keyframe_00001", "2_rgb"] and lerf.phrases == ["cup", "tea"]
        assert lerf.boxes[0] == {"cup": [(0.0, 0.0, 0.5, 0.5)]}  # corners given right to left, as fractions
        assert lerf.boxes_at(2, (4, 6))["cup"] == [(0.0, 0.0, 1.5, 1.0), (4.5, 3.0, 6.0, 4.0)]
    cams = __import__("vqff_ns.eval.localization", fromlist=["keyframe_cameras"]).keyframe_cameras(lerf)
    assert cams.fx[0, 0] == pytest.approx(8.0) and float(cams.cx[0]) == 12.0 and int(cams.height[0]) == 16
    assert match_lerf_views(lerf, ["x", "2_rgb", "0_rgb"]) == {0: 2, 2: 1}
    with pytest.raises(ValueError, match="no frame for the annotated views"):
        match_lerf_views(lerf, ["x"])


def test_lerf_layout_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="keyframes.json"):
        load_lerf_localization(tmp_path)
    bad = np.eye(4)
    bad[3, 0] = 1.0
    with pytest.raises(ValueError, match="not a camera-to-world"):
        load_lerf_localization(_write_lerf(tmp_path / "a", [bad], [50.0], {0: [("x", [[0, 0], [1, 1]])]}, legacy=False))
    with pytest.raises(ValueError, match="only 1"):
        load_lerf_localization(_write_lerf(tmp_path / "b", [np.eye(4)], [50.0], {3: [("x", [[0, 0], [1, 1]])]}))
    with pytest.raises(ValueError, match="hold no boxes"):
        load_lerf_localization(_write_lerf(tmp_path / "c", [np.eye(4)], [50.0], {0: []}))
    with pytest.raises(ValueError, match="field of view"):
        load_lerf_localization(_write_lerf(tmp_path / "d", [np.eye(4)], [0.0], {0: [("x", [[0, 0], [1, 1]])]}))


# ---------------------------------------------------------------------- end to end
TINY_SCENE = SyntheticEvalConfig(
    num_frames=8, height=48, width=64, num_scales=3, feature_dim=32, n_superpixels=128, batch_size=4
)


def _is_png(path):
    with open(path, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n", path
    with Image.open(path) as im:
        im.verify()
    return True


@pytest.fixture(scope="module")
def synthetic_report(tmp_path_factory):
    from vqff_ns.eval.run import run_eval

    out = tmp_path_factory.mktemp("eval_synthetic")
    config = EvalConfig(
        output_dir=out,
        synthetic=True,
        scene=TINY_SCENE,
        num_views=4,
        alpha_sweep=[0.2],
        ablation=AblationConfig(patch_sizes=[4, 8], n_superpixels=[64, 256]),
    )
    return run_eval(config, progress=False), out


def test_synthetic_eval_writes_report_plots_and_markdown(synthetic_report):
    report, out = synthetic_report
    saved = json.loads((out / "report.json").read_text())
    for key in ("fidelity", "codebook_sweep", "ablation", "localization", "memory", "timings", "paper", "plots"):
        assert key in saved, key
    assert saved["views"] == [0, 2, 4, 6] and saved["num_frames"] == 8
    fid = saved["fidelity"]["clip"]
    assert len(fid["vqff_per_scale"]) == 3 and fid["vqff"] > fid["reference"]
    assert saved["codebook_sweep"]["clip"][0]["alpha"] == 0.2
    assert saved["codebook_sweep"]["clip"][0]["codes_per_map"] > fid["codes_per_map"]
    assert not (out / "sweep").exists()  # re-quantized files are dropped unless --keep-sweep-files
    ab = saved["ablation"]["sets"]["clip"]
    assert [r["patch_size"] for r in ab["patch"]] == [4, 8] and [r["n_superpixels"] for r in ab["superpixel"]] == [
        64,
        256,
    ]
    assert ab["patch"][0]["codes_per_map"] == 12 * 16  # 48x64 in 4x4 patches
    # More codes per map keep more of the maps, and any local quantizer beats one spherical mean per map (the
    # reference, 0.71 here; measured cosines 0.86-0.89).
    assert ab["patch"][0]["cosine"] > ab["patch"][1]["cosine"] > fid["reference"] + 0.1
    assert ab["superpixel"][1]["cosine"] > ab["superpixel"][0]["cosine"] > fid["reference"] + 0.1
    assert all((r["lpips"] is None) == (not saved["ablation"]["lpips_available"]) for r in ab["patch"])
    loc = saved["localization"]
    assert set(loc["methods"]) == {"vqff", "dense"} and loc["num_positives"] > 0
    # The dense maps are the ground-truth features: every max-relevancy pixel lies in its box (measured 1.0); the
    # VQ-FF loses a little to superpixels at 48x64 (measured 0.9 and 0.9).
    dense, vqff_loc = loc["methods"]["dense"], loc["methods"]["vqff"]
    assert dense["accuracy"] >= 0.95 and dense["average_precision"] >= 0.95
    assert vqff_loc["accuracy"] >= 0.8 and vqff_loc["average_precision"] >= 0.8
    assert saved["memory"] == memory_table(VQFeatureField.load(out / "synthetic.vqff"))
    assert {"quantize_seconds_per_frame", "vqff_query_seconds", "dense_query_seconds_per_view"} <= set(saved["timings"])
    assert set(saved["plots"]) == {"pr_curves", "fidelity_vs_codebook_size", "ablation", "fidelity_per_scale"}
    assert all(_is_png(out / p) for p in saved["plots"].values())
    md = (out / "report.md").read_text()
    for paper_number in ("0.941", "0.995", "2.891", "5.251", "8.142", "6.748", "17.62"):
        assert paper_number in md, paper_number
    assert f"**{fid['vqff']:.3f}**" in md and "LERF (Clip)" in md


def test_synthetic_eval_fidelity_matches_an_independent_pass(synthetic_report):
    from vqff_ns.synthetic import SyntheticScene, SyntheticSceneConfig

    report, out = synthetic_report
    vqff = VQFeatureField.load(out / "synthetic.vqff")
    s = TINY_SCENE
    scene = SyntheticScene(
        SyntheticSceneConfig(
            num_frames=s.num_frames,
            image_height=s.height,
            image_width=s.width,
            num_scales=s.num_scales,
            feature_dim=s.feature_dim,
            noise_std=s.noise / s.feature_dim**0.5,
        )
    )
    acc = FidelityAccumulator(3)
    for i in report["views"]:
        x = torch.from_numpy(scene.features(i))
        acc.add_view(x, [torch.from_numpy(vqff.decode(i, m)) for m in range(3)])
    assert acc.report()["vqff_per_scale"] == pytest.approx(report["fidelity"]["clip"]["vqff_per_scale"], abs=1e-6)
    assert acc.report()["reference"] == pytest.approx(report["fidelity"]["clip"]["reference"], abs=1e-6)


TINY_ARGS = [
    "--synthetic",
    "--scene.num-frames", "4",
    "--scene.height", "24",
    "--scene.width", "32",
    "--scene.num-scales", "2",
    "--scene.feature-dim", "16",
    "--scene.n-superpixels", "32",
    "--num-views", "2",
    "--ablation.patch-sizes", "8",
    "--ablation.n-superpixels", "32",
    "--localization.min-pixels", "4",
]  # fmt: skip


def test_eval_dataclass_main_through_tyro(tmp_path, capsys):
    from vqff_ns.eval.cli import Eval
    from vqff_ns.scripts.vqff import run

    command = tyro.cli(Eval, args=[*TINY_ARGS, "--output-dir", str(tmp_path)])
    assert run(command) == 0
    assert "report:" in capsys.readouterr().out
    assert json.loads((tmp_path / "report.json").read_text())["fidelity"]["clip"]["num_views"] == 2
    assert run(tyro.cli(Eval, args=["--vqff", str(tmp_path / "missing.vqff"), "--features-dir", str(tmp_path)])) == 2
    assert "VQ-FF file not found" in capsys.readouterr().out


def test_python_m_entry_point(tmp_path):
    env = {**__import__("os").environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run(
        [sys.executable, "-m", "vqff_ns.eval.cli", *TINY_ARGS, "--output-dir", str(tmp_path), "--no-plots"],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert (tmp_path / "report.json").is_file() and (tmp_path / "report.md").is_file()
    assert not (tmp_path / "plots").exists()
    bad = subprocess.run(
        [sys.executable, "-m", "vqff_ns.eval.cli", "--synthetic", "--vqff", "x.vqff"],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert bad.returncode == 2 and "leave out --vqff" in bad.stdout and "Traceback" not in bad.stdout + bad.stderr


# ---------------------------------------------------------------------- a .vqff + precomputed maps
@pytest.fixture(scope="module")
def quantized_scene(synthetic_dir, tmp_path_factory):
    from vqff_ns.data.precomputed import PrecomputedFeatures
    from vqff_ns.quantize.quantizer import FeatureSetInfo, QuantizerConfig, quantize_frames
    from vqff_ns.quantize.superpixels import SuperpixelConfig

    scene_dir, scene = synthetic_dir
    source = PrecomputedFeatures(scene_dir / "images", scene_dir / "features")
    path = tmp_path_factory.mktemp("eval_precomputed") / "scene.vqff"
    quantize_frames(
        source.frame,
        len(source),
        {"features": FeatureSetInfo([float(s) for s in scene.scales])},
        QuantizerConfig(superpixels=SuperpixelConfig(128), batch_size=6),
        path,
        metadata={"images_dir": str(scene_dir / "images")},
        progress=False,
    )
    return path, scene_dir, scene


def _lerf_from_ground_truth(folder, scene_dir, vqff, min_pixels):
    """LERF's layout written from the synthetic ground truth: every frame a keyframe, labelme boxes at 2x the
    feature resolution, imagePath = the frame's name (how a .vqff of the annotated views is matched)."""
    from vqff_ns.synthetic import load_ground_truth

    gt = load_ground_truth(scene_dir)
    h, w = vqff.image_size
    boxes = {}
    for i, name in enumerate(vqff.frame_names):
        ids = ids_at_resolution(gt.instance_ids(gt.frame_names.index(name)), (h, w))
        found, _ = boxes_from_instance_ids(ids, gt.instance_names, gt.object_names, min_pixels)
        boxes[i] = [(label, [[2 * b[0], 2 * b[1]], [2 * b[2], 2 * b[3]]]) for label, bs in found.items() for b in bs]
    poses = [np.eye(4)] * vqff.num_frames
    _write_lerf(folder, poses, [60.0] * len(poses), boxes, size=(2 * h, 2 * w), image_stems=vqff.frame_names)
    np.savez(folder.parent / "phrases.npz", **dict(zip(gt.instance_names, gt.embeddings(), strict=True)))
    return folder, folder.parent / "phrases.npz"


def test_precomputed_eval_with_synthetic_and_lerf_ground_truth_agree(quantized_scene, tmp_path):
    from vqff_ns.eval.run import run_eval

    path, scene_dir, _ = quantized_scene
    common = dict(vqff=path, features_dir=scene_dir / "features", num_views=3, plots=False,
                  ablation=AblationConfig(enabled=False))  # fmt: skip
    a = run_eval(
        EvalConfig(
            output_dir=tmp_path / "a",
            localization=LocalizationConfig(synthetic_gt=scene_dir, views="all", query_absent=False),
            **common,
        ),
        progress=False,
    )
    vqff = VQFeatureField.load(path)
    lerf_dir, phrases = _lerf_from_ground_truth(tmp_path / "lerf" / "scene", scene_dir, vqff, 20)
    b = run_eval(
        EvalConfig(
            output_dir=tmp_path / "b", localization=LocalizationConfig(lerf_dir=lerf_dir, embeddings=phrases), **common
        ),
        progress=False,
    )
    assert a["input"]["kind"] == "precomputed" and a["fidelity"]["features"]["vqff"] > 0.5
    assert a["fidelity"] == b["fidelity"]
    la, lb = a["localization"], b["localization"]
    assert la["num_queries"] == lb["num_queries"] > 0 and la["num_views"] == vqff.num_frames
    for method in ("vqff", "dense"):
        assert la["methods"][method]["accuracy"] == pytest.approx(lb["methods"][method]["accuracy"])
        assert la["methods"][method]["average_precision"] == pytest.approx(lb["methods"][method]["average_precision"])
    assert "paper" in (tmp_path / "b" / "report.md").read_text().lower()


def test_eval_source_gives_superpixel_images_ahead_and_requantizes_the_same_file(quantized_scene, tmp_path):
    """ns-vqff eval re-quantizes (codebook-size sweep, keyframes) through its source, whose images go to the
    quantizer's superpixel threads: the file equals the one made inline from the same maps."""
    from vqff_ns.eval.sources import precomputed_source
    from vqff_ns.quantize.quantizer import QuantizerConfig, quantize_frames
    from vqff_ns.quantize.superpixels import SuperpixelConfig

    path, scene_dir, _ = quantized_scene
    vqff = VQFeatureField.load(path)
    source = precomputed_source(vqff, scene_dir / "features", None, None)
    image, size = source.superpixel_input(0)
    assert image.shape == (*vqff.image_size, 3) and size == vqff.image_size
    source.drop_superpixel_inputs()
    again = tmp_path / "again.vqff"
    quantize_frames(
        source,
        source.num_frames,
        source.sets,
        QuantizerConfig(superpixels=SuperpixelConfig(128), batch_size=6),
        again,
        metadata={"images_dir": str(scene_dir / "images")},
        progress=False,
        superpixel_workers=2,
    )
    assert again.read_bytes() == path.read_bytes()
    assert source.calls == source.num_frames and source.seconds > 0


def test_eval_input_errors(quantized_scene, tmp_path):
    from vqff_ns.eval.run import run_eval

    path, scene_dir, _ = quantized_scene
    feats = scene_dir / "features"
    with pytest.raises(ValueError, match="give --vqff"):
        run_eval(EvalConfig(output_dir=tmp_path), progress=False)
    with pytest.raises(FileNotFoundError, match="VQ-FF file not found"):
        run_eval(EvalConfig(output_dir=tmp_path, vqff=tmp_path / "x.vqff", features_dir=feats), progress=False)
    with pytest.raises(ValueError, match="exactly one of"):
        run_eval(EvalConfig(output_dir=tmp_path, vqff=path, features_dir=feats, load_config=path), progress=False)
    with pytest.raises(ValueError, match="no boxes for localization"):
        run_eval(
            EvalConfig(
                output_dir=tmp_path, vqff=path, features_dir=feats, localization=LocalizationConfig(mode="require")
            ),
            progress=False,
        )
    # A .vqff whose frames are not the features dir's: 11 of the 12 frames.
    images, features = tmp_path / "images", tmp_path / "features"
    images.mkdir()
    features.mkdir()
    for p in sorted((scene_dir / "images").glob("*.png"))[:-1]:
        (images / p.name).symlink_to(p)
        (features / f"{p.stem}.npy").symlink_to(feats / f"{p.stem}.npy")
    with pytest.raises(ValueError, match="do not match"):
        run_eval(EvalConfig(output_dir=tmp_path, vqff=path, features_dir=features, images_dir=images), progress=False)
    with pytest.raises(KeyError, match="no feature set"):
        run_eval(EvalConfig(output_dir=tmp_path, vqff=path, features_dir=feats, set_name="dino"), progress=False)


# ---------------------------------------------------------------------- a trained run (--load-config)
@pytest.mark.slow
def test_load_config_eval_renders_fresh_maps_and_lerf_keyframes(synthetic_dir, offline_torch_home, tmp_path):
    from conftest import tiny_nerfacto_config, train

    from vqff_ns.eval.run import run_eval
    from vqff_ns.export.exporter import ExportConfig, export
    from vqff_ns.quantize.quantizer import QuantizerConfig
    from vqff_ns.quantize.superpixels import SuperpixelConfig

    scene_dir, scene = synthetic_dir
    load_config = train(tiny_nerfacto_config(scene_dir, tmp_path / "outputs"))
    quantizer = QuantizerConfig(superpixels=SuperpixelConfig(64), batch_size=5)
    export_config = ExportConfig(
        load_config, tmp_path / "rgb.vqff", output_name="rgb", downscale=4, quantizer=quantizer
    )
    vqff, _ = export(export_config, progress=False)
    # LERF keyframes = the first two training views (poses in the model's frame, as the viewer writes them).
    ids = [ids_at_resolution(scene.instance_ids_at_feature_resolution(scene.frame_names.index(n)), (24, 32))
           for n in vqff.frame_names[:2]]  # fmt: skip
    boxes = {}
    for k, frame_ids in enumerate(ids):
        found, _ = boxes_from_instance_ids(frame_ids, scene.instance_names, scene.object_names, 4)
        boxes[k] = [(label, [[b[0], b[1]], [b[2], b[3]]]) for label, bs in found.items() for b in bs]
    poses = [np.vstack([vqff.camera_to_worlds[k][:3], [0, 0, 0, 1]]) for k in range(2)]
    lerf_dir = _write_lerf(tmp_path / "lerf", poses, [scene.config.fov_degrees] * 2, boxes, size=(24, 32))
    lerf = json.loads((lerf_dir / "keyframes.json").read_text())
    lerf["render_height"], lerf["render_width"] = 96, 128
    (lerf_dir / "keyframes.json").write_text(json.dumps(lerf))
    rng = np.random.default_rng(0)
    np.savez(tmp_path / "phrases.npz", **{name: rng.random(3).astype(np.float32) for name in scene.object_names})
    report = run_eval(
        EvalConfig(
            output_dir=tmp_path / "eval",
            vqff=tmp_path / "rgb.vqff",
            load_config=load_config,
            num_views=3,
            ablation=AblationConfig(patch_sizes=[4], n_superpixels=[64]),
            localization=LocalizationConfig(lerf_dir=lerf_dir, embeddings=tmp_path / "phrases.npz"),
        ),
        progress=False,
    )
    assert report["input"]["kind"] == "rendered" and report["input"]["originals_kind"] == "rendered"
    # The same renderer made the file: decoded maps are close to the fresh renders.
    assert report["fidelity"]["rgb"]["vqff"] > 0.9
    loc = report["localization"]
    assert "keyframes rendered and quantized here" in loc["ground_truth"] and loc["num_views"] == len(boxes)
    assert set(loc["methods"]) == {"vqff", "dense"}
    kf = VQFeatureField.load(tmp_path / "eval" / "lerf_keyframes.vqff")
    assert kf.frame_names == ["0_rgb", "1_rgb"] and kf.image_size == (24, 32)
    assert "source_seconds_per_view" in report["timings"]
