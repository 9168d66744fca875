"""Teacher features of vqff-lerf: the CLIP tile pyramid, the feature cache and the precomputed-feature source."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from vqff_ns.data.cache import FeatureCache, cache_key
from vqff_ns.data.pyramid import CLIPPyramid, CLIPPyramidConfig, TileGrid, sample_grid_bilinear
from vqff_ns.data.teachers import CLIPPyramidSource, PrecomputedFeatureSource


class MeanColourEncoder:
    """A fake image encoder: the embedding of a tile is its mean colour (plus a constant), and calls are counted."""

    dim = 4
    device = torch.device("cpu")
    name = "test:mean-colour"

    def __init__(self, version: int = 0) -> None:
        self.calls = 0
        self.version = version

    def encode_image(self, images):
        self.calls += 1
        return torch.cat([images.mean(dim=(2, 3)), torch.ones(len(images), 1)], dim=1)

    def spec(self):
        return {"type": "test", "version": self.version, "dim": self.dim}


def test_tile_grid_geometry_and_tiles_are_where_the_grid_says():
    image = np.random.default_rng(0).integers(0, 256, size=(20, 30, 3), dtype=np.uint8)
    config = CLIPPyramidConfig(tile_size_range=(0.2, 0.5), num_tile_sizes=2, stride_ratio=0.5, small_tile_size=0.1)
    encoder = MeanColourEncoder()
    pyramid = CLIPPyramid.build([image], encoder, config, progress=False)
    grid = pyramid.grids[0]
    assert (grid.kernel, grid.stride, grid.padding) == (4, 2, 2)
    assert (grid.rows, grid.cols) == ((20 + 4 - 4) // 2 + 1, (30 + 4 - 4) // 2 + 1)
    # Tile (r, c) covers rows [r s - p, r s - p + k) of the zero-padded image.
    padded = np.zeros((24, 34, 3), dtype=np.float64)
    padded[2:22, 2:32] = image / 255.0
    for r, c in [(0, 0), (3, 5), (grid.rows - 1, grid.cols - 1)]:
        expected = padded[r * 2 : r * 2 + 4, c * 2 : c * 2 + 4].mean(axis=(0, 1))
        np.testing.assert_allclose(pyramid.levels[0][0, r, c, :3].float().numpy(), expected, atol=2e-3)
    assert pyramid.levels[1].shape[1:3] == (5, 7)  # tiles of 10 px, stride 5, padding 5
    assert pyramid.levels[0].dtype == torch.float16


def test_pyramid_sample_is_bilinear_over_tiles_and_linear_over_scales():
    # Two levels with hand-set values: level l, tile (r, c) has value [r, c, 10 l, 1].
    grids = [TileGrid(kernel=4, stride=2, padding=2, rows=5, cols=6), TileGrid(8, 4, 4, rows=4, cols=5)]
    levels = []
    for level, g in enumerate(grids):
        r, c = torch.meshgrid(torch.arange(g.rows).float(), torch.arange(g.cols).float(), indexing="ij")
        levels.append(torch.stack([r, c, torch.full_like(r, 10.0 * level), torch.ones_like(r)], -1)[None].half())
    pyramid = CLIPPyramid(levels, [0.2, 0.4], grids, (10, 12))
    # Pixel (y, x) = (3.0, 4.5): on level 0 the tile rows are at y = 2 t, so grid coords (1.5, 2.25);
    # on level 1 tiles are at y = 4 t, so (0.75, 1.125). Scale 0.25 is 1/4 of the way from 0.2 to 0.4.
    coords = torch.tensor([[3.0, 4.5], [0.0, 100.0]])
    out = pyramid.sample(torch.tensor([0, 0]), coords, torch.tensor([0.25, 0.4]))
    level0 = torch.tensor([1.5, 2.25, 0.0, 1.0])
    level1 = torch.tensor([0.75, 1.125, 10.0, 1.0])
    torch.testing.assert_close(out[0], 0.75 * level0 + 0.25 * level1)
    # Outside the image: clamped to the border tiles; at the largest scale: level 1 only.
    torch.testing.assert_close(out[1], torch.tensor([0.0, 4.0, 10.0, 1.0]))
    # sample_grid_bilinear on its own, at a cell centre and between cells.
    grid = torch.arange(2 * 3 * 1, dtype=torch.float32).view(1, 2, 3, 1)
    vals = sample_grid_bilinear(grid, torch.tensor([0, 0]), torch.tensor([0.0, 0.5]), torch.tensor([2.0, 0.5]))
    torch.testing.assert_close(vals[:, 0], torch.tensor([2.0, (0 + 1 + 3 + 4) / 4]))


def test_pyramid_sample_groups_rays_of_every_level_in_any_order():
    """Rays between different pairs of levels, interleaved (the sample groups them by level with one sort): each
    equals its own two-level blend, computed ray by ray; an image index outside the pyramid is refused."""
    grids = [TileGrid(4, 2, 2, rows=5, cols=6), TileGrid(8, 4, 4, rows=4, cols=5), TileGrid(12, 6, 6, rows=3, cols=4)]
    gen = torch.Generator().manual_seed(0)
    levels = [torch.randn(2, g.rows, g.cols, 3, generator=gen).half() for g in grids]
    pyramid = CLIPPyramid(levels, [0.2, 0.4, 0.8], grids, (10, 12))
    scales = torch.tensor([0.7, 0.25, 0.2, 0.8, 0.39, 0.5, 0.1, 0.41])
    image_idx = torch.tensor([1, 0, 1, 0, 0, 1, 1, 0])
    coords = torch.rand(8, 2, generator=gen) * torch.tensor([10.0, 12.0])
    out = pyramid.sample(image_idx, coords, scales)
    for i in range(8):
        s = float(scales[i].clamp(0.2, 0.8))
        lower = 0 if s < 0.4 else 1
        weight = (s - [0.2, 0.4, 0.8][lower]) / ([0.2, 0.4, 0.8][lower + 1] - [0.2, 0.4, 0.8][lower])
        below = pyramid.sample_level(lower, image_idx[i : i + 1], coords[i : i + 1])
        above = pyramid.sample_level(lower + 1, image_idx[i : i + 1], coords[i : i + 1])
        torch.testing.assert_close(out[i], (below + weight * (above - below))[0], rtol=1e-5, atol=1e-5)
    source = CLIPPyramidSource(pyramid, {"type": "test", "dim": 3})
    with pytest.raises(IndexError, match=r"image indices must be in \[0, 2\), got 0 to 2"):
        source.sample(torch.tensor([0, 2]), coords[:2], scales[:2])


def test_cache_hit_skips_encoding_and_keys_follow_content(tmp_path):
    rng = np.random.default_rng(1)
    images = [rng.integers(0, 256, size=(16, 20, 3), dtype=np.uint8) for _ in range(2)]
    config = CLIPPyramidConfig(tile_size_range=(0.25, 0.5), num_tile_sizes=2)
    cache = FeatureCache(tmp_path / "cache")

    first_encoder = MeanColourEncoder()
    first = CLIPPyramidSource.build(images, first_encoder, config, cache, progress=False)
    assert first_encoder.calls > 0
    assert len(list((tmp_path / "cache").glob("*.safetensors"))) == 1

    second_encoder = MeanColourEncoder()
    second = CLIPPyramidSource.build(images, second_encoder, config, cache, progress=False)
    assert second_encoder.calls == 0
    for a, b in zip(first.pyramid.levels, second.pyramid.levels, strict=True):
        assert torch.equal(a, b)
    assert second.info == first.info

    def key(imgs, encoder=None, cfg=config):
        encoder = encoder or MeanColourEncoder()
        return cache_key("clip-pyramid", imgs, {"spec": encoder.spec(), "name": encoder.name}, cfg.cache_dict())

    base = key(images)
    changed = [images[0].copy(), images[1]]
    changed[0][3, 4, 1] ^= 1
    assert key(changed) != base
    assert key(images, MeanColourEncoder(version=1)) != base
    assert key(images, cfg=CLIPPyramidConfig(tile_size_range=(0.25, 0.5), num_tile_sizes=3)) != base
    assert (
        key(images, cfg=CLIPPyramidConfig(tile_size_range=(0.25, 0.5), num_tile_sizes=2, encode_batch_size=3)) == base
    )
    assert key([images[1], images[0]]) != base

    # A truncated entry is a miss, recomputed and overwritten.
    entry = next((tmp_path / "cache").glob("*.safetensors"))
    entry.write_bytes(entry.read_bytes()[:100])
    third_encoder = MeanColourEncoder()
    CLIPPyramidSource.build(images, third_encoder, config, cache, progress=False)
    assert third_encoder.calls > 0
    assert cache.load(entry.stem) is not None


def write_features(folder, arrays):
    folder.mkdir(parents=True, exist_ok=True)
    names = []
    for i, arr in enumerate(arrays):
        np.save(folder / f"frame_{i}.npy", arr)
        names.append(folder.parent / "images" / f"frame_{i}.png")
    return names


def test_precomputed_source_interpolates_space_and_scale(tmp_path):
    d = 3
    e0, e1 = np.eye(d, dtype=np.float32)[0], np.eye(d, dtype=np.float32)[1]
    # 2 scales, 2x2 maps: scale 0 is e0 everywhere; scale 1 is e1 in the left column, e0 in the right one.
    maps = np.zeros((2, 2, 2, d), dtype=np.float16)
    maps[0] = e0
    maps[1, :, 0] = e1
    maps[1, :, 1] = e0
    names = write_features(tmp_path / "features", [maps])
    source = PrecomputedFeatureSource.from_directory(
        tmp_path / "features", names, torch.tensor([[4, 4]]), scales=[0.0, 2.0]
    )
    assert source.info.scale_range == (0.0, 2.0) and source.info.scale_space == "world"
    # Pixel centre (1, 1) is the centre of map cell (0, 0); scale 1.0 is half way: normalize(e0 + e1).
    out = source.sample(
        torch.tensor([0, 0, 0]), torch.tensor([[1.0, 1.0], [1.0, 3.0], [2.0, 2.0]]), torch.tensor([1.0, 2.0, 2.0])
    )
    torch.testing.assert_close(out[0], torch.tensor([1.0, 1.0, 0.0]) / 2**0.5)
    torch.testing.assert_close(out[1], torch.tensor([1.0, 0.0, 0.0]))
    torch.testing.assert_close(out[2], torch.tensor([1.0, 1.0, 0.0]) / 2**0.5)  # between the columns
    scales = source.random_scales(1000, "cpu")
    assert 0.0 <= float(scales.min()) and float(scales.max()) <= 2.0 and float(scales.std()) > 0.4


def test_precomputed_source_errors_say_what_is_wrong(tmp_path):
    good = np.zeros((2, 4, 4, 8), dtype=np.float16)
    names = write_features(tmp_path / "a", [good, np.zeros((2, 4, 4, 6), dtype=np.float16)])
    with pytest.raises(ValueError, match=r"frame_1\.npy: feature shape \(2, 4, 4, 6\) differs"):
        PrecomputedFeatureSource.describe(tmp_path / "a", names, scales=[0, 1])

    names = write_features(tmp_path / "b", [good])
    with pytest.raises(ValueError, match="dimension 8, but their encoder spec says dim=512"):
        PrecomputedFeatureSource.describe(tmp_path / "b", names, scales=[0, 1], encoder_spec={"type": "x", "dim": 512})
    with pytest.raises(ValueError, match="feature-scales"):
        PrecomputedFeatureSource.describe(tmp_path / "b", names)
    with pytest.raises(ValueError, match="has 3 values but the feature maps hold 2 scales"):
        PrecomputedFeatureSource.describe(tmp_path / "b", names, scales=[0, 1, 2])
    (tmp_path / "scene.json").write_text(json.dumps({"scales": [0.0, 0.75]}))
    info = PrecomputedFeatureSource.describe(tmp_path / "b", names, scales_file=tmp_path / "scene.json")
    assert info.scale_range == (0.0, 0.75) and info.dim == 8
    with pytest.raises(FileNotFoundError, match="have no feature file"):
        PrecomputedFeatureSource.describe(tmp_path / "b", [*names, tmp_path / "images" / "other.png"], scales=[0, 1])
    with pytest.raises(FileNotFoundError, match="features directory"):
        PrecomputedFeatureSource.describe(tmp_path / "nowhere", names, scales=[0, 1])
    np.save(tmp_path / "b" / "frame_0.npy", np.zeros((4, 4, 8), dtype=np.int32))
    with pytest.raises(ValueError, match="must be float16/float32"):
        PrecomputedFeatureSource.describe(tmp_path / "b", names)
