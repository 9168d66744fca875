"""`ns-vqff eval`'s mask IoU vs ground truth (VQ-FF and the uncompressed maps side by side, issue 18) on hand-built
scenes whose IoUs are counted by hand; the generic-negative masks against a numpy rendition of LERF's relevancy."""

import numpy as np
import pytest
import torch

from vqff_ns.eval.masks import MaskIoUAccumulator, MaskTruth, upsample_mask
from vqff_ns.eval.metrics import generic_negatives
from vqff_ns.vqff import FeatureSet, VQFeatureField

E = np.eye(4, dtype=np.float32)  # embeddings of instances 0..3 (0, 1: backgrounds; 2, 3: the queried objects)


def _unit(v):
    return (np.asarray(v, dtype=np.float32) / np.linalg.norm(v)).astype(np.float32)


def _vqff(labels, counts, codes, tables, feature_size=None):
    return VQFeatureField(
        labels=np.asarray(labels, dtype=np.uint16),
        superpixel_counts=np.asarray(counts, dtype=np.int32),
        feature_sets={
            "clip": FeatureSet(
                "clip",
                codebook=np.asarray(codes, dtype=np.float16),
                scale_offsets=np.array([0, len(codes)]),
                tables=np.asarray(tables, dtype=np.uint8)[:, None, :],
                scales=[0.0],
            )
        },
        frame_names=[f"f{i}" for i in range(len(labels))],
        feature_size=feature_size,
    )


def _block_ids(feature_ids):
    """Instance ids at the image's resolution: each feature pixel is a 2x2 block of image pixels."""
    return np.repeat(np.repeat(np.asarray(feature_ids), 2, axis=0), 2, axis=1)


def _lerf_mask(maps, positive, negatives, threshold=0.5):
    """LERF's relevancy (worst case over the negatives, temperature 10) written out in numpy, thresholded."""
    x = maps / np.linalg.norm(maps, axis=-1, keepdims=True)
    pos = x @ _unit(positive)
    neg = x @ (negatives / np.linalg.norm(negatives, axis=1, keepdims=True)).T
    rel = (1.0 / (1.0 + np.exp(-10.0 * (pos[..., None] - neg)))).min(axis=-1)
    return rel > threshold


def _iou(a, b):
    return float((a & b).sum() / (a | b).sum())


def _accumulate(vqff, truth, dense_views, min_pixels):
    acc = MaskIoUAccumulator(truth, views=list(dense_views), dim=4, min_pixels=min_pixels, device=torch.device("cpu"))
    acc.add_vqff(vqff, "clip")
    for i, maps in dense_views.items():
        acc.add_dense(i, torch.from_numpy(maps[None]))
    return acc.report()


def test_upsample_mask_takes_the_cell_each_pixel_centre_falls_in():
    mask = np.array([[True, False], [False, True]])
    assert upsample_mask(mask, (4, 4)).tolist() == np.kron(mask, np.ones((2, 2), dtype=bool)).tolist()
    assert upsample_mask(mask, (2, 2)) is mask
    assert upsample_mask(mask, (3, 2))[:, 0].tolist() == [True, False, False]  # row centres 0.33, 1.0, 1.67


def test_labels_at_the_features_resolution_a_superpixel_across_an_edge_costs_iou():
    # Feature maps 2x4: the cat (2) fills columns 0-1, instance 3 column 2, background (0) column 3.
    feature_ids = np.array([[2, 2, 3, 0], [2, 2, 3, 0]])
    dense = {0: E[feature_ids], 1: np.broadcast_to(E[0], (2, 4, 4)).copy()}  # view 1: background only
    gt = {0: _block_ids(feature_ids), 1: np.zeros((4, 8), dtype=int)}
    # Superpixel 1 takes instance 3's column and the background pixel above it: its code leans to instance 3.
    labels = [[[0, 0, 1, 1], [0, 0, 1, 2]], np.zeros((2, 4))]
    codes = [E[2], _unit(2 * E[3] + E[0]), E[0]]
    vqff = _vqff(labels, [[4, 3, 1], [8, 0, 0]], codes, [[0, 1, 2], [2, 0, 0]])
    truth = MaskTruth(lambda i: gt[i], E, queried=[2, 3], description="hand-built")

    r = _accumulate(vqff, truth, dense, min_pixels=1)
    # Scene negatives: the uncompressed maps are exact; the VQ-FF's instance-3 mask is its superpixel, 3 feature
    # pixels = 12 image pixels for 8 true ones (IoU 2/3), the cat's is exact. View 1 has neither object: no pairs.
    scene = r["scene_negatives"]
    assert scene["pairs"] == 2
    assert scene["uncompressed"] == pytest.approx(1.0)
    assert scene["vqff"] == pytest.approx((1.0 + 2.0 / 3.0) / 2)
    assert scene["gap"] == pytest.approx(scene["vqff"] - 1.0)
    assert r["threshold"] == 0.5 and r["ground_truth"] == "hand-built"

    # Generic negatives: the same pairs, each mask against the numpy relevancy of the same maps.
    generic, expected_vq, expected_dense = generic_negatives(4), [], []
    decoded = np.asarray(codes, dtype=np.float16).astype(np.float32)[np.asarray(labels[0], dtype=int)]
    for k in (2, 3):
        gt_k = gt[0] == k
        expected_vq.append(_iou(upsample_mask(_lerf_mask(decoded, E[k], generic), (4, 8)), gt_k))
        expected_dense.append(_iou(upsample_mask(_lerf_mask(dense[0], E[k], generic), (4, 8)), gt_k))
    g = r["generic_negatives"]
    assert g["pairs"] == 2
    assert g["vqff"] == pytest.approx(np.mean(expected_vq)) and g["uncompressed"] == pytest.approx(
        np.mean(expected_dense)
    )

    # min_pixels counts feature pixels: instance 3 covers 2, so at 3 only the cat's pair is left.
    r3 = _accumulate(vqff, truth, dense, min_pixels=3)
    assert r3["scene_negatives"]["pairs"] == 1 and r3["scene_negatives"]["vqff"] == pytest.approx(1.0)
    # Nothing big enough anywhere: the section says why instead of averaging nothing.
    assert "skipped" in _accumulate(vqff, truth, dense, min_pixels=5)


def test_labels_at_the_images_resolution_follow_an_edge_the_features_cannot():
    # The cat covers image columns 0-2 of 4x8; feature pixels are 2x2 blocks, so feature column 1 is half cat and
    # renders a blend leaning to the background: the uncompressed mask stops at image column 1 (8 of 12 pixels).
    gt_ids = np.zeros((4, 8), dtype=int)
    gt_ids[:, :3] = 2
    maps = np.stack([E[2], _unit(E[2] + 2 * E[0]), E[0], E[0]])[None].repeat(2, axis=0)  # [2, 4, 4]
    # The label map at the image's resolution: superpixel 0 is exactly the cat.
    labels = (gt_ids != 2).astype(np.uint16)[None]
    vqff = _vqff(labels, [[12, 20]], [E[2], E[0]], [[0, 1]], feature_size=(2, 4))
    assert vqff.feature_map_size == (2, 4) and vqff.image_size == (4, 8)
    # Instance 3 is queried but absent: no pair for it.
    truth = MaskTruth(lambda i: gt_ids, E, queried=[2, 3], description="image-resolution labels")

    scene = _accumulate(vqff, truth, {0: maps}, min_pixels=1)["scene_negatives"]
    assert scene["pairs"] == 1
    assert scene["vqff"] == pytest.approx(1.0)
    assert scene["uncompressed"] == pytest.approx(8 / 12)
    assert scene["gap"] == pytest.approx(1.0 - 8 / 12)  # the VQ-FF beats the maps it compresses here
