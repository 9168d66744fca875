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
