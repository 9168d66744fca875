"""The fused multi-scale feature render of vqff-lerf (the export's hot path) against the reference path.

The fused path (``feature_render_path="fused"``, the default on CUDA) is the heads' exact rewrite
(``VQFFLanguageField.clip_composite`` / ``dino_composite``: first CLIP layer once per sample, all scales batched,
compositing before the last linear layer); ``"reference"`` is the head once per scale on every language sample.
Compared here on the CPU (untrained tiny models: fast), in float32 and in float16 (the CUDA precision, emulated).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).parent))
from test_lerf_model import make_camera, tiny_model  # noqa: E402

from vqff_ns.fields.lerf_field import CompositeCounts  # noqa: E402
from vqff_ns.models.lerf import LanguageSamples  # noqa: E402

SCALES = [0.0, 0.2, 0.5, 0.9, 1.5]


def render(model, path: str, sets=None, **settings):
    model.config.feature_render_path = path
    for key, value in settings.items():
        setattr(model.config, key, value)
    maps = model.render_feature_sets(make_camera(), sets or {"clip": SCALES, "dino": [0.0]}).maps
    return maps, dict(model.feature_render_stats)


def peaked(model, sharpness: float = 12.0, empty_every: int = 0, scale: float = 0.9):
    """Replaces the model's language samples by ones whose weights fall off fast along the ray (a trained field's
    surfaces), scaled by ``scale`` (tiny values: rays through empty space). Every ``empty_every``-th ray gets zero
    weight (rays that hit nothing)."""
    original = model._language_samples

    def language_samples(ray_samples, weights):
        samples = original(ray_samples, weights)
        k = samples.weights.shape[-2]
        generator = torch.Generator().manual_seed(samples.weights.shape[0])
        logits = sharpness * torch.rand(samples.weights.shape[0], k, generator=generator)
        w = torch.softmax(logits, dim=-1)[..., None] * scale
        if empty_every:
            w[::empty_every] = 0.0
        return LanguageSamples(samples.positions, samples.distances, w.to(samples.weights))

    model._language_samples = language_samples
    return model


def min_cosine(a, b):
    """Smallest cosine between the maps' vectors; two zero vectors (rays of no weight) agree."""
    cosine = F.cosine_similarity(a.double(), b.double(), dim=-1)
    both_zero = (a.norm(dim=-1) == 0) & (b.norm(dim=-1) == 0)
    return float(torch.where(both_zero, torch.ones_like(cosine), cosine).min())


def composite_by_definition(field, features, weights, scales):
    """LERF's CLIP render written out: unit head outputs at each scale, weighted sum over samples, normalized."""
    out = []
    for s in scales:
        unit = field.clip(features, torch.full((*features.shape[:-1], 1), float(s)))
        summed = (weights[..., None] * unit).sum(dim=1)
        out.append(summed / summed.norm(dim=-1, keepdim=True).clamp_min(1e-12))
    return torch.stack(out)


@pytest.mark.parametrize(("kernel_layers", "backend"), [("last", "auto"), ("all", "triton"), ("all", "torch")])
def test_clip_composite_is_the_composite_of_unit_head_outputs(kernel_layers, backend):
    """The three rewrites (split first layer, norm by the Gram matrix, last layer after compositing) are exact
    algebra: the definition's maps up to float rounding, in scale groups of any size, with zero-weight rays zero;
    with the last hidden layer or every one inside the composite kernel (interpreted here) or its torch route."""
    torch.manual_seed(0)
    field = tiny_model().language_field
    features = torch.randn(11, 7, field.feature_dim)
    weights = torch.rand(11, 7) ** 4
    weights[3] = 0.0
    scales = torch.tensor(SCALES)
    with torch.no_grad():
        expected = composite_by_definition(field, features, weights, scales)
        for rows in (1 << 22, 77, 1):
            got = field.clip_composite(
                features, weights, scales, max_rows_per_pass=rows, kernel_backend=backend, kernel_layers=kernel_layers
            )
            assert got.shape == (len(SCALES), 11, field.clip_dim) and got.dtype == torch.float32
            torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)
        assert (got[:, 3] == 0).all()


def test_clip_composite_keeps_tiny_weights_exact_in_half_precision():
    """Weights of 1e-7 (rays through near-empty space): the per-ray rescaling of ``a`` keeps float16 composites
    from underflowing (storing weight x embedding in float16 did: min cosine 0.95 on an H200)."""
    torch.manual_seed(1)
    field = tiny_model().language_field
    features = torch.randn(64, 24, field.feature_dim)
    weights = 1e-7 * torch.rand(64, 24) ** 3
    scales = torch.tensor(SCALES)
    with torch.no_grad():
        expected = composite_by_definition(field, features.double().float(), weights, scales)
        half = field.clip_composite(features, weights, scales, compute_dtype=torch.bfloat16)
    assert min_cosine(half, expected) > 0.999


def diverse_head(field, seed: int = 0):
    """The CLIP head re-drawn with unit-variance weights: its embeddings differ from sample to sample (an untrained
    head's are nearly its bias), so rays can be incoherent."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for parameter in field.clip_head.parameters():
            parameter.copy_(torch.randn(parameter.shape, generator=generator) / parameter.shape[-1] ** 0.5)
    return field


@pytest.mark.parametrize("tolerance", [0.005, 0.05])
@pytest.mark.parametrize(("backend", "kernel_layers"), [("torch", "last"), ("triton", "last"), ("triton", "all")])
def test_partial_composite_is_within_its_certified_angle(tolerance, backend, kernel_layers):
    """With a tolerance each ray is rendered from its heaviest samples; every ray and scale stays within
    asin(tolerance) of the every-sample definition (float32 heads: the bound is the only error), fewer samples go
    through the head, zero-weight rays stay zero."""
    torch.manual_seed(3)
    field = diverse_head(tiny_model().language_field)
    features = 3 * torch.randn(96, 24, field.feature_dim)
    sharpness = torch.linspace(0.0, 40.0, 96)[:, None]  # from flat rays to one-surface rays
    weights = torch.softmax(sharpness * torch.rand(96, 24), dim=-1) * torch.rand(96, 1)
    weights[::11] = 0.0
    scales = torch.tensor(SCALES)
    counts = CompositeCounts()
    with torch.no_grad():
        expected = composite_by_definition(field, features, weights, scales)
        got = field.clip_composite(
            features, weights, scales, kernel_backend=backend, tolerance=tolerance, counts=counts,
            kernel_layers=kernel_layers,
        )  # fmt: skip
    cosine = F.cosine_similarity(got.double(), expected.double(), dim=-1)[:, weights.sum(-1) > 0]
    assert float(cosine.min()) >= (1 - tolerance**2) ** 0.5 - 1e-6
    assert float(cosine.min()) < 1 - 1e-9  # something was left out
    assert 0 < counts.head_samples < 96 * 24 * 0.8
    assert (got[:, ::11] == 0).all()


def test_partial_composite_renders_incoherent_rays_again():
    """Rays whose two heaviest samples point nearly opposite ways have a short kept sum, so the weight left out
    could turn them: they fail the certificate and are rendered again from every sample (then they equal the
    definition), while coherent rays keep their partial render."""
    torch.manual_seed(4)
    field = diverse_head(tiny_model().language_field, seed=1)
    pool = 3 * torch.randn(400, field.feature_dim)
    with torch.no_grad():
        unit = field.clip(pool, torch.full((400, 1), 0.5))
    similarity = unit @ unit.T
    a, b = divmod(int(similarity.argmin()), 400)
    assert float(similarity[a, b]) < -0.15
    rays = 16
    features = 3 * torch.randn(rays, 24, field.feature_dim)
    # 22 light samples: the 16 heaviest leave out 8 x 4.5e-4 = 0.0036 of weight, within 0.8 x 0.005 of the kept
    # weight (~1), so every ray is rendered from 16 samples; the certificate needs 0.0036 <= 0.005 |S'|.
    weights = torch.full((rays, 24), 4.5e-4)
    weights[:, 0], weights[:, 1] = 0.5, 0.49
    features[:8, 0], features[:8, 1] = pool[a], pool[b]  # incoherent rays
    features[8:, 0] = features[8:, 1] = pool[a]  # coherent ones
    counts = CompositeCounts()
    with torch.no_grad():
        expected = composite_by_definition(field, features, weights, torch.tensor([0.5]))
        got = field.clip_composite(features, weights, torch.tensor([0.5]), tolerance=0.005, counts=counts)
    assert counts.rendered_again == 8 and counts.every_sample_rays == 0
    assert counts.head_samples == 16 * 16 + 8 * 24  # every ray from its 16 heaviest, the incoherent again from 24
    torch.testing.assert_close(got[:, :8], expected[:, :8], rtol=1e-5, atol=1e-6)
    assert min_cosine(got[:, 8:], expected[:, 8:]) >= (1 - 0.005**2) ** 0.5 - 1e-6


def test_clip_composite_checks_its_tolerance_and_kernel_layers():
    field = tiny_model().language_field
    features, weights = torch.randn(2, 3, field.feature_dim), torch.rand(2, 3)
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match=r"tolerance must be in \[0, 1\)"):
            field.clip_composite(features, weights, torch.tensor(SCALES), tolerance=bad)
    with pytest.raises(ValueError, match="kernel_layers must be all or last, got 'al'"):
        field.clip_composite(features, weights, torch.tensor(SCALES), kernel_layers="al")


@pytest.mark.parametrize("tolerance", [0.0, 0.005])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
def test_clip_composite_writes_into_a_slice_of_a_larger_map(tolerance, dtype):
    """``out=`` (the export's maps, one chunk of rays at a time): the same bytes as a new tensor, written in place,
    the rest of the map untouched; scale groups of several passes (rows_per_pass) included."""
    torch.manual_seed(5)
    field = tiny_model().language_field
    features, weights = torch.randn(6, 4, field.feature_dim), torch.rand(6, 4)
    weights[2] = 0.0
    scales = torch.tensor(SCALES)
    settings = dict(compute_dtype=dtype, max_rows_per_pass=50, tolerance=tolerance)
    with torch.no_grad():
        expected = field.clip_composite(features, weights, scales, **settings)
        maps = torch.full((len(SCALES), 10, field.clip_dim), 7.0)
        got = field.clip_composite(features, weights, scales, out=maps[:, 3:9], **settings)
    assert got.data_ptr() == maps[:, 3:9].data_ptr()
    assert torch.equal(maps[:, 3:9], expected)
    assert bool((maps[:, :3] == 7.0).all()) and bool((maps[:, 9:] == 7.0).all())


def test_fused_maps_in_another_dtype_are_the_float32_maps_converted():
    """render_feature_sets(dtype=float16): the CLIP maps cannot be written in place, so they are copied."""
    model = tiny_model()
    model.config.feature_render_path = "fused"
    sets = {"clip": SCALES, "dino": [0.0]}
    full = model.render_feature_sets(make_camera(), sets).maps
    half = model.render_feature_sets(make_camera(), sets, dtype=torch.float16).maps
    for name in sets:
        assert half[name].dtype == torch.float16
        assert torch.equal(half[name], full[name].half())


def test_clip_composite_refuses_an_out_it_cannot_fill():
    field = tiny_model().language_field
    features, weights, scales = torch.randn(2, 3, field.feature_dim), torch.rand(2, 3), torch.tensor(SCALES)
    for bad in (torch.empty(len(SCALES), 3, field.clip_dim), torch.empty(len(SCALES), 2, field.clip_dim).half()):
        with pytest.raises(ValueError, match=r"out must be a float32 tensor of shape \[5, 2, "):
            field.clip_composite(features, weights, scales, out=bad)


def test_dino_composite_is_the_weighted_mean_of_the_head():
    torch.manual_seed(2)
    field = tiny_model().language_field
    features = torch.randn(9, 5, field.feature_dim)
    weights = torch.rand(9, 5)
    weights[0] = 0.0
    with torch.no_grad():
        expected = (weights[..., None] * field.dino(features)).sum(1) / weights.sum(1, keepdim=True).clamp_min(1e-8)
        torch.testing.assert_close(field.dino_composite(features, weights), expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_dino_composite_in_half_precision_stays_at_the_float64_mean(dtype):
    """The heads' precision on CUDA: 16-bit hidden layers, float32 accumulation, the last layer in float32."""
    torch.manual_seed(3)
    field = tiny_model().language_field.double()
    features = torch.randn(40, 24, field.feature_dim, dtype=torch.float64)
    weights = torch.softmax(8 * torch.rand(40, 24, dtype=torch.float64), dim=-1)
    weights[5] = 0.0
    with torch.no_grad():
        expected = (weights[..., None] * field.dino(features)).sum(1) / weights.sum(1, keepdim=True).clamp_min(1e-8)
        field = field.float()
        got = field.dino_composite(features.float(), weights.float(), compute_dtype=dtype)
    assert got.dtype == torch.float32 and got.shape == expected.shape
    assert bool((got[5] == 0).all())
    keep = torch.arange(40) != 5
    cosine = F.cosine_similarity(got[keep].double(), expected[keep], dim=-1)
    assert float(cosine.min()) >= (0.99999 if dtype == torch.float16 else 0.9999)
    relative = (got[keep].double() - expected[keep]).norm(dim=-1) / expected[keep].norm(dim=-1)
    assert float(relative.max()) < (5e-3 if dtype == torch.float16 else 3e-2)


def test_dino_composite_refuses_a_compute_dtype_it_does_not_run():
    field = tiny_model().language_field
    with pytest.raises(ValueError, match="compute_dtype must be float32, float16 or bfloat16, got torch.float64"):
        field.dino_composite(torch.randn(2, 3, field.feature_dim), torch.rand(2, 3), compute_dtype=torch.float64)


def test_heads_without_plain_layers_composite_per_scale():
    """A head the rewrites do not cover (here: a skip connection) takes the per-scale definition instead."""
    field = tiny_model().language_field
    features, weights, scales = torch.randn(4, 3, field.feature_dim), torch.rand(4, 3), torch.tensor(SCALES)
    with torch.no_grad():
        expected = field.clip_composite(features, weights, scales)
        field.clip_head._skip_connections = {99}  # never a real skip (99 layers): only the rewrite's check sees it
        assert field._plain_layers(field.clip_head) is None
        torch.testing.assert_close(field.clip_composite(features, weights, scales), expected, rtol=1e-5, atol=1e-6)


def test_fused_equals_the_reference_over_chunks_and_scale_groups():
    model = peaked(tiny_model(), empty_every=7)
    for chunk, rows in ((1 << 12, 1 << 22), (100, 500)):
        model.config.eval_num_rays_per_chunk = chunk  # (peaked draws its weights per chunk size)
        reference, ref_stats = render(model, "reference")
        assert ref_stats["path"] == "reference" and ref_stats["rays"] == 18 * 24
        fused, stats = render(model, "fused", feature_head_rows_per_pass=rows, feature_render_tolerance=0.0)
        assert stats["path"] == "fused" and stats["language_samples"] == ref_stats["language_samples"]
        assert stats["clip_head_samples"] == stats["language_samples"] and stats["clip_rays_rendered_again"] == 0
        torch.testing.assert_close(fused["clip"], reference["clip"], rtol=1e-5, atol=2e-6)
        torch.testing.assert_close(fused["dino"], reference["dino"], rtol=1e-5, atol=2e-6)
    # Rays of zero weight render as the reference does (zero vectors), not as NaN.
    rays = fused["clip"].reshape(len(SCALES), 18 * 24, -1)
    assert (rays[:, :100:7] == 0).all() and torch.isfinite(fused["clip"]).all() and torch.isfinite(fused["dino"]).all()


def test_fused_single_sets_and_the_per_scale_seam_agree():
    model = peaked(tiny_model())
    both, _ = render(model, "fused")
    torch.testing.assert_close(model.render_feature_scales(make_camera(), SCALES), both["clip"])
    torch.testing.assert_close(model.render_feature_scales(make_camera(), [0.0], feature="dino"), both["dino"])
    clip_only, _ = render(model, "fused", sets={"clip": SCALES[:2]})
    torch.testing.assert_close(clip_only["clip"], both["clip"][:2])


def test_render_path_settings_are_checked_and_auto_is_the_reference_on_the_cpu():
    for key, value, message in (
        ("feature_render_path", "fast", "feature_render_path must be auto, fused or reference, got 'fast'"),
        ("feature_head_rows_per_pass", 0, "feature_head_rows_per_pass must be >= 1"),
        ("feature_head_kernel_layers", "some", "feature_head_kernel_layers must be all or last, got 'some'"),
        ("feature_render_tolerance", 1.0, r"feature_render_tolerance must be in \[0, 1\) \(0: every sample\), got 1.0"),
    ):
        fresh = tiny_model()
        setattr(fresh.config, key, value)
        with pytest.raises(ValueError, match=message):
            fresh.render_feature_scales(make_camera(), [0.0])
    model = tiny_model()
    assert model.config.feature_render_path == "auto" and model.resolved_feature_render_path() == "reference"
    model.render_feature_scales(make_camera(), [0.0])
    assert model.feature_render_stats["path"] == "reference"  # CPU exports stay the reference's, byte for byte


def test_the_triton_kernel_backend_renders_what_the_torch_one_does():
    """The whole render (nerfacto's density and proposal grids, the language grids) through the Triton kernels,
    run on the CPU by Triton's interpreter, against nerfstudio's torch hash grids: same maps and image."""
    model = tiny_model()
    expected, rgb, _ = model.render_feature_sets(make_camera(), {"clip": SCALES, "dino": [0.0]}, rgb=True)
    from vqff_ns.fields.hash_encoding import use_kernel_hash_encodings

    assert use_kernel_hash_encodings(model, "triton") >= 3  # density grid, >= 1 proposal grid, language grids
    got, got_rgb, _ = model.render_feature_sets(make_camera(), {"clip": SCALES, "dino": [0.0]}, rgb=True)
    torch.testing.assert_close(got["clip"], expected["clip"], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(got["dino"], expected["dino"], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(got_rgb, rgb, rtol=1e-5, atol=1e-6)
    model.set_kernel_backend("torch")  # every grid back, and the config the fused render reads
    from vqff_ns.fields.hash_encoding import KernelHashEncoding

    grids = [m for m in model.modules() if isinstance(m, KernelHashEncoding)]
    assert len(grids) >= 3 and {g.kernel_backend for g in grids} == {"torch"}
    assert model.config.kernel_backend == "torch"


@pytest.mark.gpu
def test_fused_float16_heads_match_the_float32_reference_on_cuda():
    model = peaked(tiny_model(), scale=1e-6).to("cuda")
    camera = make_camera().to("cuda")
    model.config.feature_heads_autocast, model.config.feature_render_path = "off", "reference"
    reference = model.render_feature_scales(camera, SCALES)
    model.config.feature_heads_autocast, model.config.feature_render_path = "float16", "fused"
    fused = model.render_feature_scales(camera, SCALES)
    assert fused.dtype == torch.float32
    assert min_cosine(fused, reference) >= 0.9999
