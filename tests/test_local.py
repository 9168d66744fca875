import numpy as np
import pytest
import torch

from vqff_ns.quantize.local import decode_local, local_quantize, superpixel_counts


def reference_spherical_means(features, labels, s):
    """Loop over superpixels: the paper's formula, written out."""
    m, _, _, d = features.shape
    out = np.zeros((m, s, d), np.float32)
    for k in range(s):
        sel = labels == k
        for j in range(m):
            f = features[j][sel]
            if len(f) == 0:
                continue
            f = f / np.linalg.norm(f, axis=1, keepdims=True)
            total = f.sum(0)
            out[j, k] = total / np.linalg.norm(total)
    return out


def test_matches_loop_reference():
    rng = np.random.default_rng(0)
    feats = rng.normal(size=(3, 12, 10, 8)).astype(np.float32)
    labels = rng.integers(0, 7, size=(12, 10))
    labels[labels == 5] = 4  # superpixel 5 is empty
    ours = local_quantize(torch.from_numpy(feats), torch.from_numpy(labels), 7).numpy()
    np.testing.assert_allclose(ours, reference_spherical_means(feats, labels, 7), atol=1e-5)
    assert np.all(ours[:, 5] == 0)
    np.testing.assert_allclose(np.linalg.norm(ours[:, [0, 1, 2, 3, 4, 6]], axis=-1), 1.0, atol=1e-5)


def test_spherical_mean_maximizes_summed_cosine():
    rng = np.random.default_rng(1)
    f = rng.normal(size=(1, 1, 50, 6)).astype(np.float32)
    code = local_quantize(torch.from_numpy(f), torch.zeros(1, 50, dtype=torch.long), 1)[0, 0].numpy()
    unit = f[0, 0] / np.linalg.norm(f[0, 0], axis=1, keepdims=True)
    best = (unit @ code).sum()
    for _ in range(20):
        other = code + 0.1 * rng.normal(size=6)
        other /= np.linalg.norm(other)
        assert (unit @ other).sum() <= best + 1e-5


def test_decode_and_counts(blocky_frame):
    _, regions, emb, feats = blocky_frame
    labels = torch.from_numpy(regions)
    codebook = local_quantize(torch.from_numpy(feats), labels, 3)
    decoded = decode_local(codebook, labels)
    assert decoded.shape == feats.shape
    cos = (decoded[0] * torch.from_numpy(emb[regions])).sum(-1)
    assert cos.min() > 0.99
    assert superpixel_counts(labels, 3).tolist() == [int((regions == k).sum()) for k in range(3)]


def test_shape_errors():
    with pytest.raises(ValueError, match="do not match"):
        local_quantize(torch.zeros(2, 4, 4, 3), torch.zeros(4, 5, dtype=torch.long), 1)
    with pytest.raises(ValueError, match=r"\[M, H, W, D\]"):
        local_quantize(torch.zeros(2, 2, 4, 4, 3), torch.zeros(4, 4, dtype=torch.long), 1)


@pytest.mark.gpu
def test_cuda_local_quantization_is_deterministic_and_matches_cpu():
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(4, 120, 160, 64, generator=g)
    labels = torch.randint(0, 900, (120, 160), generator=g)
    runs = [local_quantize(feats.cuda(), labels.cuda(), 900).cpu() for _ in range(3)]
    assert all(torch.equal(runs[0], r) for r in runs[1:])  # bitwise: k-means ties must not flip between runs
    torch.testing.assert_close(runs[0], local_quantize(feats, labels, 900), atol=1e-5, rtol=1e-5)
    assert not torch.are_deterministic_algorithms_enabled()  # the scoped switch is restored


# ---------------------------------------------------------------------- label maps finer than the feature maps
def _brute_force_fine(feats, labels, s, mode):
    """Upsample the unit features to the labels' resolution with the same weights, then sum per superpixel and
    normalize (the definition the sparse weighted sum must reproduce)."""
    unit = torch.nn.functional.normalize(torch.from_numpy(feats), dim=-1)  # [M, h, w, D]
    big = labels.shape
    if mode == "area":
        # The feature pixel each label pixel's centre falls in: floor((i + 1/2) h / H), in integers.
        rows = ((2 * np.arange(big[0]) + 1) * feats.shape[1]) // (2 * big[0])
        cols = ((2 * np.arange(big[1]) + 1) * feats.shape[2]) // (2 * big[1])
        up = unit[:, rows][:, :, cols]
    else:
        up = torch.nn.functional.interpolate(unit.permute(0, 3, 1, 2), size=big, mode="bilinear", align_corners=False)
        up = up.permute(0, 2, 3, 1)
    m, d = feats.shape[0], feats.shape[-1]
    sums = torch.zeros(m, s, d, dtype=torch.float64)
    sums.index_add_(1, torch.from_numpy(labels.reshape(-1)).long(), up.reshape(m, -1, d).double())
    return torch.nn.functional.normalize(sums, dim=-1).float().numpy(), up


@pytest.mark.parametrize("mode", ["area", "bilinear"])
@pytest.mark.parametrize("big", [(24, 32), (19, 29)])  # an exact 4x and a ratio that does not divide
def test_fine_labels_match_upsampled_brute_force(mode, big):
    from vqff_ns.quantize.local import superpixel_feature_weights

    rng = np.random.default_rng(3)
    feats = rng.normal(size=(3, 6, 8, 5)).astype(np.float32)
    labels = rng.integers(0, 9, size=big)
    labels[labels == 4] = 3  # superpixel 4 is empty
    weights = superpixel_feature_weights(labels, 9, (6, 8), mode)
    assert float(weights.weights.sum()) == pytest.approx(big[0] * big[1])  # every label pixel's weights sum to 1
    ours = local_quantize(torch.from_numpy(feats), torch.from_numpy(labels), 9, weights).numpy()
    reference, _ = _brute_force_fine(feats, labels, 9, mode)
    np.testing.assert_allclose(ours, reference, atol=2e-5)
    assert np.all(ours[:, 4] == 0)


def test_fine_labels_need_their_weights():
    with pytest.raises(ValueError, match="superpixel_feature_weights"):
        local_quantize(torch.zeros(1, 4, 4, 3), torch.zeros(8, 8, dtype=torch.long), 1)


def test_decoded_cosine_matches_decoding_at_label_resolution():
    from vqff_ns.quantize.local import decoded_cosine, superpixel_feature_weights

    rng = np.random.default_rng(4)
    feats = rng.normal(size=(2, 5, 7, 6)).astype(np.float32)
    labels = rng.integers(0, 6, size=(20, 28))
    weights = superpixel_feature_weights(labels, 6, (5, 7), "area")
    codes = local_quantize(torch.from_numpy(feats), torch.from_numpy(labels), 6, weights)
    _, up = _brute_force_fine(feats, labels, 6, "area")
    decoded = decode_local(codes, torch.from_numpy(labels))  # [M, H, W, D]
    expected = (decoded * up).sum(-1).mean(dim=(1, 2))
    ours = decoded_cosine(torch.from_numpy(feats), codes, torch.from_numpy(labels), weights)
    torch.testing.assert_close(ours, expected, atol=1e-5, rtol=1e-5)
    # Same-resolution labels: the plain per-pixel mean.
    same = rng.integers(0, 6, size=(5, 7))
    codes = local_quantize(torch.from_numpy(feats), torch.from_numpy(same), 6)
    unit = torch.nn.functional.normalize(torch.from_numpy(feats), dim=-1)
    expected = (decode_local(codes, torch.from_numpy(same)) * unit).sum(-1).mean(dim=(1, 2))
    torch.testing.assert_close(decoded_cosine(torch.from_numpy(feats), codes, torch.from_numpy(same)), expected)


def test_image_resolution_labels_follow_edges_the_feature_maps_blur(blocky_frame):
    """A region boundary inside feature pixels: superpixels at the image's resolution keep it in the label map (the
    mask edge), while the codes still come from the 1/4-resolution features."""
    from vqff_ns.quantize.stages import FrameInput, QuantizerConfig, local_stage
    from vqff_ns.quantize.superpixels import SuperpixelConfig

    image, regions, emb, _ = blocky_frame  # 48x64, boundaries at column 32 and row 30 (not multiples of 4 at row 30)
    feats = torch.from_numpy(emb[regions[::4, ::4]][None])  # [1, 12, 16, D], the features at 1/4
    config = QuantizerConfig(superpixels=SuperpixelConfig(48, compactness=20.0), label_resolution="image")
    local = local_stage(FrameInput("f", image, {"clip": feats}), config)
    assert local.labels.shape == (48, 64) and local.feature_size == (12, 16)
    majority = np.array([np.bincount(regions[local.labels == s]).argmax() for s in range(local.num_segments)])
    assert (majority[local.labels] == regions).mean() > 0.99  # the label map follows the true edges
    paper = QuantizerConfig(superpixels=SuperpixelConfig(48, compactness=20.0), label_resolution="features")
    coarse = local_stage(FrameInput("f", image, {"clip": feats}), paper).labels
    assert coarse.shape == (12, 16)


@pytest.mark.gpu
def test_cuda_fine_labels_are_deterministic_and_match_cpu():
    from vqff_ns.quantize.local import superpixel_feature_weights

    g = torch.Generator().manual_seed(1)
    feats = torch.randn(4, 60, 80, 64, generator=g)
    labels = torch.randint(0, 700, (240, 320), generator=g)
    for mode in ("area", "bilinear"):
        weights = superpixel_feature_weights(labels, 700, (60, 80), mode)
        runs = [local_quantize(feats.cuda(), labels.cuda(), 700, weights).cpu() for _ in range(3)]
        assert all(torch.equal(runs[0], r) for r in runs[1:])
        torch.testing.assert_close(runs[0], local_quantize(feats, labels, 700, weights), atol=1e-5, rtol=1e-5)
        fast = local_quantize(feats.cuda(), labels.cuda(), 700, weights, deterministic=False).cpu()
        torch.testing.assert_close(fast, runs[0], atol=1e-5, rtol=1e-5)
    assert not torch.are_deterministic_algorithms_enabled()


@pytest.mark.parametrize("mode", ["area", "bilinear"])
def test_fine_labels_sparse_matmul_gives_the_bits_of_the_weighted_gather(mode):
    """The CPU path's CSR matmul sums each superpixel's entries in their order, as the gather + index_add_ it
    replaced did (the same files for finer label maps); the fidelity's algebra (sum_s c_s . (A f)_s) agrees with the
    per-entry sum to rounding."""
    from vqff_ns.quantize.local import decoded_cosine, normalize, superpixel_feature_weights

    rng = np.random.default_rng(7)
    feats = torch.from_numpy(rng.normal(size=(3, 12, 16, 24)).astype(np.float32))
    labels = (np.arange(48)[:, None] // 5) * 11 + (np.arange(64)[None] // 6)  # blocks that straddle feature pixels
    s = int(labels.max()) + 1
    weights = superpixel_feature_weights(labels, s, (12, 16), mode)
    flat = normalize(feats.reshape(3, -1, 24))
    gathered = flat[:, weights.pixels] * weights.weights[None, :, None]
    reference = normalize(torch.zeros(3, s, 24).index_add_(1, weights.segments, gathered))
    ours = local_quantize(feats, torch.from_numpy(labels), s, weights)
    assert torch.equal(ours, reference)
    per_entry = (ours[:, weights.segments] * flat[:, weights.pixels]).sum(-1) @ weights.weights / labels.size
    torch.testing.assert_close(decoded_cosine(feats, ours, torch.from_numpy(labels), weights), per_entry)


@pytest.mark.parametrize("mode", [None, "area", "bilinear"])
def test_sorted_segment_sums_match_index_add(mode, monkeypatch):
    """The CUDA path's atomics-free sum (run here on CPU tensors) against index_add_, with empty superpixels and
    scale blocks smaller than the maps (several gathers)."""
    from vqff_ns.quantize import local
    from vqff_ns.quantize.local import normalize, sorted_segment_sums, superpixel_feature_weights

    g = torch.Generator().manual_seed(3)
    feats = normalize(torch.randn(5, 12 * 16, 8, generator=g))
    s = 40  # labels use 0..34: five superpixels stay empty
    monkeypatch.setattr(local, "_MAX_GATHER_ELEMENTS", 2 * 12 * 16 * 8)
    if mode is None:
        labels = torch.randint(0, 35, (12 * 16,), generator=g)
        reference = torch.zeros(5, s, 8).index_add_(1, labels, feats)
        ours = sorted_segment_sums(feats, s, labels)
    else:
        labels = torch.randint(0, 35, (24, 32), generator=g)
        w = superpixel_feature_weights(labels, s, (12, 16), mode)
        reference = torch.zeros(5, s, 8).index_add_(1, w.segments, feats[:, w.pixels] * w.weights[None, :, None])
        ours = sorted_segment_sums(feats, s, w.segments, w.pixels, w.weights)
    torch.testing.assert_close(ours, reference, atol=1e-5, rtol=1e-5)
    assert torch.equal(ours[:, 35:], torch.zeros(5, 5, 8))
    with pytest.raises(ValueError, match="past the"):
        sorted_segment_sums(feats, 30, torch.arange(12 * 16) % 35)
