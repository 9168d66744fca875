"""The Triton kernels against their references on the CPU: the hash-grid encoding against nerfstudio's torch
HashEncoding (forward and backward), the CLIP composite's kernels (Gram norms, composite_tail, composite_head) against
float64 definitions.

Triton kernels run on CPU tensors through Triton's interpreter (vqff_ns.kernels.launch), so these tests prove the
kernels CI ships; the gpu-marked twins run them compiled, and the GPU times them (``benchmarks/gpu_session.sh speed``:
``composite_kernel_bench.py``, ``lerf_benchmark.py``, ``lerf_render_profile.py``).
"""

from __future__ import annotations

import pytest
import torch
from nerfstudio.field_components.encodings import HashEncoding

from vqff_ns.errors import DependencyError, InputError
from vqff_ns.fields.hash_encoding import KernelHashEncoding, use_kernel_hash_encodings
from vqff_ns.kernels import launch
from vqff_ns.kernels.hashgrid import hash_grid_encode, hash_grid_reference
from vqff_ns.kernels.heads import composite_head, composite_tail, gram_quadratic_form, last_layer_factor

GRIDS = [  # (levels, min_res, max_res, log2 table size, features): LERF's language grid, nerfacto's, odd ones
    (12, 16, 128, 10, 8),
    (16, 16, 2048, 12, 2),
    (3, 2, 9, 6, 4),
    (1, 5, 5, 4, 1),
]


def grid(levels, min_res, max_res, log2, features, seed=0) -> HashEncoding:
    torch.manual_seed(seed)
    enc = HashEncoding(levels, min_res, max_res, log2, features, implementation="torch")
    with torch.no_grad():
        enc.hash_table.uniform_(-1, 1)  # larger than the init scale: rounding differences would show
    return enc


def points(n: int = 700, seed: int = 1) -> torch.Tensor:
    x = torch.rand(n, 3, generator=torch.Generator().manual_seed(seed))
    # Cell corners and faces (ceil == floor there), the box's bounds, a point at 1 - eps.
    x[:6] = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.5, 0.25, 0.125], [0.0, 1.0, 0.5], [1 - 1e-7, 1e-7, 0.3],
                          [0.0625, 0.5, 0.75]])  # fmt: skip
    return x


@pytest.mark.parametrize("spec", GRIDS, ids=lambda s: f"L{s[0]}F{s[4]}T{s[3]}")
def test_forward_equals_nerfstudio_torch_hash_encoding(spec):
    enc = grid(*spec)
    x = points()
    expected = enc(x)
    torch.testing.assert_close(hash_grid_reference(x, enc.hash_table, enc.scalings, enc.hash_table_size), expected)
    got = hash_grid_encode(x, enc.hash_table, enc.scalings, enc.hash_table_size, backend="triton")
    assert got.shape == expected.shape == (len(x), spec[0] * spec[4])
    torch.testing.assert_close(got, expected, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("spec", GRIDS[:3], ids=lambda s: f"L{s[0]}F{s[4]}T{s[3]}")
def test_backward_equals_nerfstudio_table_gradient(spec):
    """The atomics' scatter equals autograd through torch's gathers (duplicate corners in one program included:
    small tables collide often)."""
    enc = grid(*spec)
    x = points()
    upstream = torch.randn(len(x), spec[0] * spec[4], generator=torch.Generator().manual_seed(3))
    (enc(x) * upstream).sum().backward()
    expected = enc.hash_table.grad.clone()
    enc.hash_table.grad = None
    (
        hash_grid_encode(x, enc.hash_table, enc.scalings, enc.hash_table_size, backend="triton") * upstream
    ).sum().backward()
    torch.testing.assert_close(enc.hash_table.grad, expected, rtol=1e-5, atol=1e-5)


def test_kernel_hash_encoding_keeps_the_state_dict_and_renders_the_same():
    """Same parameters and state dict as HashEncoding: a run trained with either loads into the other."""
    enc = grid(*GRIDS[0])
    kernel = KernelHashEncoding(12, 16, 128, 10, 8, implementation="torch")
    kernel.load_state_dict(enc.state_dict())
    assert list(kernel.state_dict()) == list(enc.state_dict()) == ["hash_table"]
    kernel.kernel_backend = "triton"
    x = points().view(7, 100, 3)  # batch dimensions are kept
    out = kernel(x)
    assert out.shape == (7, 100, 96)
    torch.testing.assert_close(out, enc(x), rtol=1e-6, atol=1e-6)
    kernel.kernel_backend = "auto"  # on the CPU: nerfstudio's torch code itself
    assert torch.equal(kernel(x), enc(x))


def test_use_kernel_hash_encodings_turns_nerfacto_grids_in_place():
    from nerfstudio.fields.density_fields import HashMLPDensityField

    field = HashMLPDensityField(torch.tensor([[-1.0] * 3, [1.0] * 3]), num_levels=4, max_res=64, log2_hashmap_size=8,
                                implementation="torch")  # fmt: skip
    before = {k: v.clone() for k, v in field.state_dict().items()}
    x = torch.rand(50, 3) * 2 - 1
    density_before = field.density_fn(x)
    assert use_kernel_hash_encodings(field, "triton") == 1
    assert isinstance(field.encoding, KernelHashEncoding) and field.mlp_base[0] is field.encoding
    assert all(torch.equal(before[k], v) for k, v in field.state_dict().items())
    torch.testing.assert_close(field.density_fn(x), density_before, rtol=1e-5, atol=1e-6)
    with pytest.raises(InputError, match="kernel backend must be auto, triton or torch, got 'cuda'"):
        use_kernel_hash_encodings(field, "cuda")


@pytest.mark.parametrize("spec", GRIDS, ids=lambda s: f"L{s[0]}F{s[4]}T{s[3]}")
def test_position_gradient_equals_autograd_through_nerfstudio(spec):
    """Positions that need a gradient (nerfacto's density field always asks, for its normals) get autograd's
    gradient through nerfstudio's torch encoding (cell corners and faces included), with the table's in the same
    backward; a table without a gradient gets none."""
    enc = grid(*spec)
    upstream = torch.randn(700, spec[0] * spec[4], generator=torch.Generator().manual_seed(4))
    x_ref, x = points().requires_grad_(), points().requires_grad_()
    (enc(x_ref) * upstream).sum().backward()
    table_expected, enc.hash_table.grad = enc.hash_table.grad.clone(), None
    out = hash_grid_encode(x, enc.hash_table, enc.scalings, enc.hash_table_size, backend="triton")
    (out * upstream).sum().backward()
    torch.testing.assert_close(x.grad, x_ref.grad, rtol=1e-4, atol=1e-4 * spec[2])
    torch.testing.assert_close(enc.hash_table.grad, table_expected, rtol=1e-5, atol=1e-5)
    frozen = enc.hash_table.detach()
    x.grad = None
    (hash_grid_encode(x, frozen, enc.scalings, enc.hash_table_size, backend="triton") * upstream).sum().backward()
    torch.testing.assert_close(x.grad, x_ref.grad, rtol=1e-4, atol=1e-4 * spec[2])
    y = points(20).requires_grad_()
    with pytest.raises(InputError, match="no second derivative .* use the torch kernel backend"):
        torch.autograd.grad(hash_grid_encode(y, enc.hash_table, enc.scalings, enc.hash_table_size, "triton").sum(), y,
                            create_graph=True)  # fmt: skip


def test_deterministic_mode_takes_the_reference():
    """Under deterministic algorithms the op takes the reference: the table gradient is the same every run."""
    enc = grid(*GRIDS[2])
    torch.use_deterministic_algorithms(True)
    try:
        y = points(50)
        a = torch.autograd.grad(hash_grid_encode(y, enc.hash_table, enc.scalings, 64, "triton").sum(), enc.hash_table)
        b = torch.autograd.grad(hash_grid_encode(y, enc.hash_table, enc.scalings, 64, "triton").sum(), enc.hash_table)
        assert torch.equal(a[0], b[0])
    finally:
        torch.use_deterministic_algorithms(False)


def test_bad_inputs_are_refused_with_what_to_fix():
    enc = grid(*GRIDS[2])
    x = points(10)
    with pytest.raises(InputError, match=r"positions must be \[N, 3\], got \[10, 2\]"):
        hash_grid_encode(x[:, :2], enc.hash_table, enc.scalings, 64, "triton")
    with pytest.raises(InputError, match=r"table must be \[levels \* table_size, F\] = \[3 \* 32, F\]"):
        hash_grid_encode(x, enc.hash_table, enc.scalings, 32, "triton")
    with pytest.raises(InputError, match="table_size must be a power of two, got 48"):
        hash_grid_encode(x, torch.zeros(144, 4), enc.scalings, 48, "triton")
    with pytest.raises(InputError, match="power-of-two feature width"):
        hash_grid_encode(x, torch.zeros(192, 3), enc.scalings, 64, "triton")
    assert hash_grid_encode(x[:0], enc.hash_table, enc.scalings, 64, "triton").shape == (0, 12)


def test_the_triton_backend_without_triton_is_a_clear_error(monkeypatch):
    monkeypatch.setattr(launch, "triton_available", lambda: False)
    assert not launch.use_triton("auto", "cuda")  # auto falls back to the reference
    with pytest.raises(DependencyError, match="the triton kernel backend needs Triton"):
        launch.use_triton("triton", "cpu")


def test_a_training_step_moves_the_same_parameters_the_same_way():
    """One optimizer step through each backend from the same state: the same updated table (Adam normalizes the
    gradient, so rounding differences in the atomics' sums barely move it)."""
    enc_torch, enc_triton = grid(*GRIDS[0], seed=5), grid(*GRIDS[0], seed=5)
    use_kernel_hash_encodings(enc_triton, "triton")
    x, target = points(400), torch.randn(400, 96, generator=torch.Generator().manual_seed(9))
    for enc in (enc_torch, enc_triton):
        opt = torch.optim.Adam(enc.parameters(), lr=1e-2, eps=1e-15)
        loss = (enc(x) - target).square().mean()
        loss.backward()
        opt.step()
    torch.testing.assert_close(enc_triton.hash_table, enc_torch.hash_table, rtol=1e-5, atol=1e-5)


@pytest.mark.gpu
@pytest.mark.parametrize("spec", GRIDS[:2], ids=lambda s: f"L{s[0]}F{s[4]}T{s[3]}")
def test_compiled_kernels_match_the_reference_on_cuda(spec):
    """The same kernels compiled for the GPU (what the CPU tests interpret), forward, table and position gradients."""
    enc = grid(*spec).cuda()
    x_ref, x = points(20_000).cuda().requires_grad_(), points(20_000).cuda().requires_grad_()
    upstream = torch.randn(len(x), spec[0] * spec[4], device="cuda")
    expected = enc(x_ref)
    (expected * upstream).sum().backward()
    grad_expected, enc.hash_table.grad = enc.hash_table.grad.clone(), None
    scalings = enc.scalings.cuda()
    got = hash_grid_encode(x, enc.hash_table, scalings, enc.hash_table_size, backend="triton")
    assert torch.equal(got, expected)  # no fused multiply-adds: torch's roundings, bit for bit
    (got * upstream).sum().backward()
    torch.testing.assert_close(enc.hash_table.grad, grad_expected, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(x.grad, x_ref.grad, rtol=1e-4, atol=1e-4 * spec[2])


@pytest.mark.parametrize("width", [16, 64, 256])
def test_gram_quadratic_form_is_the_squared_norm_of_the_last_layer(width):
    """h . (G h + 2 W^T c) + |c|^2 = |W h + c|^2: the kernel (interpreted here) and the torch expression against
    the float64 norm, in float32 and half precision (the kernel accumulates in float32)."""
    g = torch.Generator().manual_seed(width)
    x = torch.randn(300, width, generator=g).relu()
    w, c = torch.randn(48, width, generator=g) / width**0.5, torch.randn(48, generator=g)
    exact = (x.double() @ w.double().T + c.double()).square().sum(-1) - c.double().square().sum()
    gram, bias = w.T @ w, 2 * w.T @ c
    for backend in ("triton", "torch"):
        got = gram_quadratic_form(x, gram, bias, backend)
        assert got.dtype == torch.float32
        torch.testing.assert_close(got.double(), exact, rtol=1e-5, atol=1e-4)
    half = gram_quadratic_form(x.half(), gram.half(), bias.half(), "triton")  # (bfloat16: not in numpy)
    torch.testing.assert_close(half.double(), exact, rtol=5e-3, atol=5e-2)
    with pytest.raises(InputError, match=r"takes x \[N, H\], gram \[H, H\] and bias \[H\]"):
        gram_quadratic_form(x, gram[:-1], bias, "triton")
    if width == 16:
        with pytest.raises(InputError, match="power-of-two width >= 16"):
            gram_quadratic_form(x[:, :12], gram[:12, :12], bias[:12], "triton")
        assert gram_quadratic_form(x[:, :12], gram[:12, :12], bias[:12], "auto").shape == (300,)


@pytest.mark.parametrize("kernel_layers", ["all", "last"])
def test_clip_composite_with_the_triton_norms_equals_the_torch_one(monkeypatch, kernel_layers):
    """Both norms of the kernel (the Gram matrix's, and with VQFF_COMPOSITE_NORMS=factor the last layer's triangular
    factor, made once per version of the layer's weights) give the torch route's render."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from test_lerf_model import tiny_model

    from vqff_ns.fields.lerf_field import VQFFLanguageField

    field = tiny_model().language_field
    features, weights = torch.randn(13, 6, field.feature_dim), torch.rand(13, 6)
    scales = torch.tensor([0.0, 0.5, 1.5])
    with torch.no_grad():
        expected = field.clip_composite(features, weights, scales, kernel_backend="torch", kernel_layers=kernel_layers)
        got = field.clip_composite(features, weights, scales, kernel_backend="triton", kernel_layers=kernel_layers)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)
    # A head with as many outputs as its width at least (LERF's: 512 of 256), so that the factor applies.
    torch.manual_seed(0)
    field = VQFFLanguageField(
        torch.tensor([[-1.0] * 3, [1.0] * 3]), clip_dim=48, grid_levels=(2,), grid_resolutions=((4, 8),),
        grid_log2_hashmap_sizes=(8,), features_per_level=2, clip_hidden_dim=32, clip_num_hidden_layers=3,
    )  # fmt: skip
    features = torch.randn(13, 6, field.feature_dim)
    last = field._plain_layers(field.clip_head)[-1]
    assert last.out_features >= last.in_features
    with torch.no_grad():
        expected = field.clip_composite(features, weights, scales, kernel_backend="torch", kernel_layers=kernel_layers)
        assert field._last_layer_factor is None  # the torch route takes the Gram matrix
        monkeypatch.setenv("VQFF_COMPOSITE_NORMS", "gram")
        got = field.clip_composite(features, weights, scales, kernel_backend="triton", kernel_layers=kernel_layers)
        torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)
        assert field._last_layer_factor is None
        monkeypatch.delenv("VQFF_COMPOSITE_NORMS")  # the default: the factor
        factored = field.clip_composite(features, weights, scales, kernel_backend="triton", kernel_layers=kernel_layers)
        torch.testing.assert_close(factored, expected, rtol=1e-5, atol=1e-6)
        made = field._last_layer_factor[1]
        field.clip_composite(features, weights, scales, kernel_backend="triton", kernel_layers=kernel_layers)
        assert field._last_layer_factor[1] is made  # once per version of the weights
        last.weight.mul_(2.0)
        field.clip_composite(features, weights, scales, kernel_backend="triton", kernel_layers=kernel_layers)
        assert field._last_layer_factor[1] is not made
        torch.testing.assert_close(field._last_layer_factor[1][0].float(), made[0].float() * 2.0, rtol=1e-5, atol=1e-6)
        monkeypatch.setenv("VQFF_COMPOSITE_NORMS", "qr")
        with pytest.raises(InputError, match="VQFF_COMPOSITE_NORMS='qr': give 'gram' or 'factor'"):
            field.clip_composite(features, weights, scales, kernel_backend="triton", kernel_layers=kernel_layers)


def _composite_tail_exact(x, weights, out_w, out_b, hidden):
    """The tail's definition in float64: h = relu(x W^T + b), o = W_out h + c, a = w / |o| over its largest entry
    per ray; per ray sum_k a_k h_k and sum_k a_k."""
    h = x.double() if hidden is None else (x.double() @ hidden[0].double() + hidden[1].double()).relu()
    norms = (h @ out_w.double().T + out_b.double()).norm(dim=-1)
    r, k = weights.shape
    a = weights.double().repeat(x.shape[0] // (r * k), 1).reshape(-1) / norms
    a = a.view(-1, k)
    a = a / a.amax(dim=-1, keepdim=True).clamp_min(1e-30)
    return (a[..., None] * h.view(-1, k, h.shape[1])).sum(1), a.sum(-1)


def test_the_last_layers_triangular_factor_gives_its_output_norms():
    """|W h + c|^2 = |R h + d|^2 + e for last_layer_factor's (R^T, d, e) in float64: R^T lower triangular, e >= 0
    (c with a part outside W's columns, and c inside them: e = 0); a layer with fewer outputs than inputs refused."""
    g = torch.Generator().manual_seed(3)
    w, h = torch.randn(72, 32, generator=g), torch.randn(50, 32, generator=g)
    for c in (torch.randn(72, generator=g), w @ torch.randn(32, generator=g)):
        factor_t, d, residual = last_layer_factor(w, c, torch.float64)
        assert torch.equal(factor_t, factor_t.tril()) and float(residual) >= 0.0
        exact = (h.double() @ w.double().T + c.double()).square().sum(-1)
        factored = (h.double() @ factor_t + d.double()).square().sum(-1) + residual.double()
        torch.testing.assert_close(factored, exact, rtol=1e-6, atol=1e-4)  # d and e are float32
    assert float(residual) < 1e-3  # c = W v: nothing outside W's columns
    with pytest.raises(InputError, match=r"O >= H"):
        last_layer_factor(w.T, torch.zeros(32), torch.float32)


@pytest.mark.parametrize(
    ("groups", "rays", "samples", "width", "part"), [(3, 11, 24, 32, 16), (2, 7, 5, 16, None), (1, 3, 130, 64, 16)]
)
@pytest.mark.parametrize("with_hidden", [True, False])
def test_composite_tail_is_the_weighted_sum_of_unit_outputs(groups, rays, samples, width, part, with_hidden):
    """The kernel (interpreted here) and the torch route against the float64 definition: rays not a multiple of a
    block's, more samples than a block's 128 rows, zero-weight rays and samples; float32 and half inputs;
    activations in 1, 2 and 4 column blocks."""
    g = torch.Generator().manual_seed(groups * 100 + samples)
    x = torch.randn(groups * rays * samples, width, generator=g).relu()
    weights = torch.rand(rays, samples, generator=g) * (torch.rand(rays, samples, generator=g) > 0.2)
    weights[1] = 0.0
    out_w, out_b = torch.randn(72, width, generator=g) / width**0.5, torch.randn(72, generator=g)
    hidden = (
        (torch.randn(width, width, generator=g) / width**0.5, torch.randn(width, generator=g)) if with_hidden else None
    )
    gram, gram_bias, bias_sq = out_w.T @ out_w, 2 * out_w.T @ out_b, float(out_b.square().sum())
    factor = last_layer_factor(out_w, out_b, torch.float32)
    sums, totals = _composite_tail_exact(x, weights, out_w, out_b, hidden)
    h = x.double() if hidden is None else (x.double() @ hidden[0].double() + hidden[1].double()).relu()
    norms = (h @ out_w.double().T + out_b.double()).norm(dim=-1).view(-1, samples)
    peaks = (weights.double().repeat(groups, 1) / norms).amax(dim=-1)  # each ray's largest w / |o|
    for backend, factored in (("triton", None), ("triton", factor), ("torch", None), ("torch", factor)):
        got_peaks = torch.full((groups * rays,), -1.0)
        got_sums, got_totals = composite_tail(
            x, weights, gram, gram_bias, bias_sq, hidden, backend, peaks=got_peaks, part=part, factor=factored
        )
        assert got_sums.dtype == got_totals.dtype == torch.float32
        torch.testing.assert_close(got_sums.double(), sums, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(got_totals.double(), totals, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(got_peaks.double(), peaks, rtol=1e-5, atol=1e-7)
        unrequested = composite_tail(x, weights, gram, gram_bias, bias_sq, hidden, backend, part=part, factor=factored)
        assert torch.equal(unrequested[0], got_sums) and torch.equal(unrequested[1], got_totals)
    assert torch.equal(got_totals.view(groups, rays)[:, 1], torch.zeros(groups))
    half = tuple(t.half() for t in hidden) if hidden is not None else None
    half_factor = last_layer_factor(out_w, out_b, torch.float16)
    scale = sums.abs().amax()
    for factored in (None, half_factor):
        got_sums, got_totals = composite_tail(
            x.half(), weights, gram.half(), gram_bias.half(), bias_sq, half, "triton", part=part, factor=factored
        )
        torch.testing.assert_close(got_sums.double() / scale, sums / scale, rtol=0, atol=2e-2)
    with pytest.raises(InputError, match=r"factor takes last_layer_factor's"):
        composite_tail(x, weights, gram, gram_bias, bias_sq, hidden, "triton", factor=half_factor)
    with pytest.raises(InputError, match=r"takes x \[G R K, H\]"):
        composite_tail(x[:-1], weights, gram, gram_bias, bias_sq, hidden, "triton")
    with pytest.raises(InputError, match=r"peaks \[\d+\] torch.float32 \(want \[G R\] float32\)"):
        composite_tail(x, weights, gram, gram_bias, bias_sq, hidden, "torch", peaks=torch.zeros(groups * rays + 1))


def _head_inputs(seed, groups, rays, samples, layers, width):
    """composite_head's inputs, random: first-layer products, group biases, weights (zeros, one zero-weight ray), the
    last layer (72 outputs: a square triangular factor up to width 64) and the hidden layers (W^T, b)."""
    g = torch.Generator().manual_seed(seed)
    pre = torch.randn(rays * samples, width, generator=g)
    group_bias = torch.randn(groups, width, generator=g)
    weights = torch.rand(rays, samples, generator=g) * (torch.rand(rays, samples, generator=g) > 0.2)
    weights[1] = 0.0
    out_w, out_b = torch.randn(72, width, generator=g) / width**0.5, torch.randn(72, generator=g)
    hidden = [
        (torch.randn(width, width, generator=g) / width**0.5, torch.randn(width, generator=g)) for _ in range(layers)
    ]
    return pre, group_bias, weights, out_w, out_b, hidden


@pytest.mark.parametrize(
    ("groups", "rays", "samples", "layers", "width", "part"),
    [(3, 11, 24, 2, 16, None), (2, 7, 5, 1, 32, 16), (1, 3, 130, 3, 64, 16)],
)
def test_composite_head_is_the_tail_after_the_first_layers(groups, rays, samples, layers, width, part):
    """Every hidden layer in the kernel (interpreted here) and its torch route against the float64 definition:
    per group relu(pre + b_g), the hidden layers, then the tail; the peaks; rays not a multiple of a block's, more
    samples than a block's rows, zero-weight rays; float32 and half inputs; activations in 1, 2 and 4 column
    blocks (``part``)."""
    pre, group_bias, weights, out_w, out_b, hidden = _head_inputs(
        groups * 10 + samples, groups, rays, samples, layers, width
    )
    gram, gram_bias, bias_sq = out_w.T @ out_w, 2 * out_w.T @ out_b, float(out_b.square().sum())
    x = (pre.double()[None] + group_bias.double()[:, None]).relu().view(-1, width)
    for w, b in hidden[:-1]:
        x = (x @ w.double() + b.double()).relu()
    sums, totals = _composite_tail_exact(x, weights, out_w, out_b, hidden[-1])
    factor = last_layer_factor(out_w, out_b, torch.float32)
    for backend, factored in (("triton", None), ("triton", factor), ("torch", None)):
        peaks = torch.empty(groups * rays)
        got_sums, got_totals = composite_head(
            pre, group_bias, hidden, weights, gram, gram_bias, bias_sq, backend, peaks=peaks, part=part,
            factor=factored,
        )  # fmt: skip
        torch.testing.assert_close(got_sums.double(), sums, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(got_totals.double(), totals, rtol=1e-5, atol=1e-5)
        tail_peaks = torch.empty(groups * rays)
        composite_tail(x.float(), weights, gram, gram_bias, bias_sq, hidden[-1], "torch", peaks=tail_peaks)
        torch.testing.assert_close(peaks, tail_peaks, rtol=1e-5, atol=1e-7)
    assert torch.equal(got_totals.view(groups, rays)[:, 1], torch.zeros(groups))
    half = [(w.half(), b.half()) for w, b in hidden]
    scale = sums.abs().amax()
    for factored in (None, last_layer_factor(out_w, out_b, torch.float16)):
        got_sums, _ = composite_head(
            pre.half(), group_bias, half, weights, gram.half(), gram_bias.half(), bias_sq, "triton", part=part,
            factor=factored,
        )  # fmt: skip
        torch.testing.assert_close(got_sums.double() / scale, sums / scale, rtol=0, atol=2e-2)
    with pytest.raises(InputError, match=r"composite_head takes pre \[R K, H\]"):
        composite_head(pre[:-1], group_bias, hidden, weights, gram, gram_bias, bias_sq, "triton")
    with pytest.raises(InputError, match="at least one hidden layer"):
        composite_head(pre, group_bias, [], weights, gram, gram_bias, bias_sq, "triton")
    with pytest.raises(InputError, match="part must be a power of two >= 16 dividing the width"):
        composite_head(pre, group_bias, hidden, weights, gram, gram_bias, bias_sq, "triton", part=8)


@pytest.mark.parametrize(("width", "part"), [(32, 16), (16, None)])
def test_weight_tiles_through_tensor_descriptors_give_the_pointer_loads_bits(monkeypatch, width, part):
    """The composite kernel's weight tiles loaded through tensor descriptors (TMA on a GPU; interpreted here) are the
    same tiles as through pointers: both functions give the same bits either way; the environment picks the default
    and a bad value is refused."""
    from vqff_ns.kernels.heads import composite_weight_descriptors

    g = torch.Generator().manual_seed(width)
    rays, samples, groups = 5, 7, 2
    pre = torch.randn(rays * samples, width, generator=g)
    group_bias = torch.randn(groups, width, generator=g)
    weights = torch.rand(rays, samples, generator=g)
    out_w, out_b = torch.randn(24, width, generator=g) / width**0.5, torch.randn(24, generator=g)
    gram, gram_bias, bias_sq = out_w.T @ out_w, 2 * out_w.T @ out_b, float(out_b.square().sum())
    hidden = [(torch.randn(width, width, generator=g) / width**0.5, torch.randn(width, generator=g)) for _ in range(2)]
    x = torch.randn(groups * rays * samples, width, generator=g).relu()
    for last in (hidden[-1], None):
        by_pointers = composite_tail(x, weights, gram, gram_bias, bias_sq, last, "triton", part=part)
        by_descriptors = composite_tail(
            x, weights, gram, gram_bias, bias_sq, last, "triton", part=part, weight_descriptors=True
        )
        assert all(torch.equal(a, b) for a, b in zip(by_pointers, by_descriptors, strict=True))
    args = (pre, group_bias, hidden, weights, gram, gram_bias, bias_sq, "triton")
    by_pointers = composite_head(*args, part=part, weight_descriptors=False)
    monkeypatch.setenv("VQFF_COMPOSITE_WEIGHT_LOADS", "descriptors")
    assert composite_weight_descriptors("cpu") and not composite_weight_descriptors("cpu", False)
    by_descriptors = composite_head(*args, part=part)  # the environment's choice
    assert all(torch.equal(a, b) for a, b in zip(by_pointers, by_descriptors, strict=True))
    monkeypatch.setenv("VQFF_COMPOSITE_WEIGHT_LOADS", "pointers")
    assert not composite_weight_descriptors("cpu")
    monkeypatch.setenv("VQFF_COMPOSITE_WEIGHT_LOADS", "tma")
    with pytest.raises(InputError, match="VQFF_COMPOSITE_WEIGHT_LOADS='tma': give 'descriptors' or 'pointers'"):
        composite_head(*args, part=part)


@pytest.mark.gpu
def test_gram_kernel_on_cuda_half_and_float32():
    """float16 runs the kernel; float32 (heads without autocast) takes the reference under auto (its tiles would
    not fit an H100's shared memory) and is refused under triton."""
    g = torch.Generator().manual_seed(0)
    x = torch.randn(5000, 256, generator=g).relu().cuda()
    w, c = (torch.randn(512, 256, generator=g) / 16).cuda(), torch.randn(512, generator=g).cuda()
    gram, bias = w.T @ w, 2 * w.T @ c
    exact = ((x.double() @ w.double().T + c.double()).square().sum(-1) - c.double().square().sum()).float()
    torch.testing.assert_close(gram_quadratic_form(x.half(), gram.half(), bias.half()), exact, rtol=5e-3, atol=5e-2)
    torch.testing.assert_close(gram_quadratic_form(x, gram, bias), exact, rtol=1e-4, atol=1e-3)
    with pytest.raises(InputError, match="16-bit inputs"):
        gram_quadratic_form(x, gram, bias, "triton")


@pytest.mark.gpu
def test_composite_tail_kernel_on_cuda_at_lerf_sizes():
    """The compiled kernel at vqff-lerf's shape (width 256, 24 samples, the last hidden layer fused) against the
    float64 definition and the torch route, in float16 (the export's heads)."""
    g = torch.Generator().manual_seed(1)
    x = torch.randn(2 * 1000 * 24, 256, generator=g).relu().cuda()
    weights = (torch.rand(1000, 24, generator=g) ** 4).cuda()
    out_w, out_b = (torch.randn(512, 256, generator=g) / 16).cuda(), torch.randn(512, generator=g).cuda()
    hidden = ((torch.randn(256, 256, generator=g) / 16).cuda(), (torch.randn(256, generator=g) / 4).cuda())
    gram, gram_bias, bias_sq = out_w.T @ out_w, 2 * out_w.T @ out_b, float(out_b.square().sum())
    sums, totals = _composite_tail_exact(x, weights, out_w, out_b, hidden)
    half = (hidden[0].half(), hidden[1].half())
    factor = last_layer_factor(out_w, out_b, torch.float16)
    for backend, factored, part in (("triton", None, None), ("torch", None, None), ("triton", factor, 128)):
        got_sums, got_totals = composite_tail(
            x.half(), weights, gram.half(), gram_bias.half(), bias_sq, half, backend, part=part, factor=factored
        )
        cosine = torch.nn.functional.cosine_similarity(got_sums.double(), sums, dim=-1)
        assert float(cosine.min()) > 0.9999, (backend, factored is not None)
        torch.testing.assert_close(got_totals.double(), totals, rtol=2e-3, atol=2e-3)


@pytest.mark.gpu
def test_composite_head_kernel_on_cuda_at_lerf_sizes():
    """Every hidden layer in the compiled kernel at vqff-lerf's shape (width 256, 24 samples, 3 hidden layers, 3
    scales) against the float64 definition and the torch route, in float16, with the peaks."""
    g = torch.Generator().manual_seed(2)
    pre = (torch.randn(1000 * 24, 256, generator=g) / 2).cuda()
    group_bias = (torch.randn(3, 256, generator=g) / 4).cuda()
    weights = (torch.rand(1000, 24, generator=g) ** 4).cuda()
    out_w, out_b = (torch.randn(512, 256, generator=g) / 16).cuda(), torch.randn(512, generator=g).cuda()
    hidden = [
        ((torch.randn(256, 256, generator=g) / 12).cuda(), (torch.randn(256, generator=g) / 4).cuda()) for _ in "abc"
    ]
    gram, gram_bias, bias_sq = out_w.T @ out_w, 2 * out_w.T @ out_b, float(out_b.square().sum())
    x = (pre.double()[None] + group_bias.double()[:, None]).relu().view(-1, 256)
    for w, b in hidden[:-1]:
        x = (x @ w.double() + b.double()).relu()
    sums, totals = _composite_tail_exact(x, weights, out_w, out_b, hidden[-1])
    half = [(w.half(), b.half()) for w, b in hidden]
    hopper = torch.cuda.get_device_capability()[0] >= 9  # weight tiles through tensor descriptors (TMA) there
    factor = last_layer_factor(out_w, out_b, torch.float16)
    runs = [("triton", False, None, None), ("torch", False, None, None), ("triton", False, factor, 128)]
    runs += [("triton", False, factor, 64), ("triton", True, None, None), ("triton", True, factor, 128)] * hopper
    for backend, descriptors, factored, part in runs:
        peaks = torch.empty(3 * 1000, device="cuda")
        got_sums, got_totals = composite_head(
            pre.half(), group_bias, half, weights, gram.half(), gram_bias.half(), bias_sq, backend, peaks=peaks,
            weight_descriptors=descriptors, factor=factored, part=part,
        )  # fmt: skip
        cosine = torch.nn.functional.cosine_similarity(got_sums.double(), sums, dim=-1)
        assert float(cosine.min()) > 0.9999, (backend, descriptors, factored is not None, part)
        torch.testing.assert_close(got_totals.double(), totals, rtol=2e-3, atol=2e-3)
        assert bool((peaks > 0).all()) and bool(torch.isfinite(peaks).all())


def test_a_launch_configuration_the_gpu_cannot_take_falls_back_to_the_next():
    """Triton's OutOfResources (shared memory) and PTXASError (registers) move on to the next configuration; any
    other error reaches the caller, and when none fits, an error naming each one's failure and the setting to change
    (on an H200 every two-stage configuration asked more shared memory than the card has)."""
    from vqff_ns.kernels.heads import _launch_by_rays

    class OutOfResources(Exception):
        pass

    class PTXASError(Exception):
        pass

    tried = []

    def launch(errors):
        def run(rows, rays_per_block, block_rays, options):
            tried.append((rows, rays_per_block, block_rays, options["num_warps"]))
            if errors:
                raise errors.pop(0)

        return run

    configurations = [(256, 16, 2), (256, 8, 2), (64, 4, 2)]
    _launch_by_rays(
        launch([OutOfResources("smem"), PTXASError("ptxas fatal")]), 24, torch.device("cuda"), configurations
    )
    assert tried == [(256, 10, 16, 16), (256, 10, 16, 8), (64, 2, 16, 4)]
    with pytest.raises(ValueError, match="not a resource"):
        _launch_by_rays(launch([ValueError("not a resource")]), 24, torch.device("cuda"), configurations)
    from vqff_ns.errors import DeviceError

    with pytest.raises(DeviceError, match=r"fits this GPU: 256,8,2: PTXASError: a; 64,4,2: OutOfResources: b\. "):
        _launch_by_rays(launch([PTXASError("a"), OutOfResources("b")]), 24, torch.device("cuda"), configurations[1:])


def test_composite_blocks_from_the_environment(monkeypatch):
    from vqff_ns.kernels.heads import _blocks_from_environment

    monkeypatch.delenv("VQFF_COMPOSITE_BLOCKS", raising=False)
    assert _blocks_from_environment() is None
    monkeypatch.setenv("VQFF_COMPOSITE_BLOCKS", "128,8,2; 64,4,3")
    assert _blocks_from_environment() == [(128, 8, 2), (64, 4, 3)]
    for bad in ("128,8", "96,4,2", "a,b,c", ";"):
        monkeypatch.setenv("VQFF_COMPOSITE_BLOCKS", bad)
        with pytest.raises(InputError, match="rows,warps,stages"):
            _blocks_from_environment()


def _split_rows(maps: int, rows: int, dim: int, segments: int, seed: int = 3):
    """Rows of a split's block with a long segment (past one program's tile), an empty one and non-power-of-two D."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(maps, rows, dim, generator=g)
    seg = torch.randint(0, segments, (rows,), generator=g)
    seg[: rows // 2] = 1  # segment 1 holds half the rows: several of the kernel's row blocks
    seg[seg == 2] = 3  # segment 2 is empty
    return x, seg, torch.rand(rows, generator=g)


@pytest.mark.parametrize(("maps", "rows", "dim"), [(2, 700, 600), (3, 50, 7), (1, 1, 1)])
def test_segment_sums_kernel_equals_index_add(maps, rows, dim):
    from vqff_ns.kernels.segments import segment_sums, segment_sums_reference

    segments = 6
    x, seg, w = _split_rows(maps, rows, dim, segments)
    order = torch.argsort(seg, stable=True)
    offsets = torch.cat([torch.zeros(1, dtype=torch.long), torch.bincount(seg, minlength=segments).cumsum(0)])
    for weights in (None, w):
        expected = torch.zeros(maps, segments, dim, dtype=torch.float64).index_add_(
            1, seg, x.double() * (1.0 if weights is None else weights.double()[None, :, None])
        )
        for got in (segment_sums(x, order, offsets, weights), segment_sums_reference(x, seg, segments, weights)):
            assert got.dtype == torch.float32 and got.shape == (maps, segments, dim)
            torch.testing.assert_close(got.double(), expected, rtol=1e-5, atol=1e-4)
            if rows > 2:
                assert torch.equal(got[:, 2], torch.zeros(maps, dim))
    with pytest.raises(InputError, match=r"takes rows \[B, N, D\], order \[N\] and offsets \[S \+ 1\]"):
        segment_sums(x[0], order, offsets)
    with pytest.raises(InputError, match=r"weights must be \[N\]"):
        segment_sums(x, order, offsets, w[:-1] if rows > 1 else w[:0])


@pytest.mark.parametrize(("maps", "rows", "dim", "centres"), [(2, 700, 600, 9), (3, 50, 7, 1), (1, 1, 1, 1)])
def test_gathered_dots_kernel_equals_the_gathered_product(maps, rows, dim, centres):
    from vqff_ns.kernels.segments import gathered_dots, gathered_dots_reference

    g = torch.Generator().manual_seed(4)
    x, c = torch.randn(maps, rows, dim, generator=g), torch.randn(maps, centres, dim, generator=g)
    index = torch.randint(0, centres, (rows,), generator=g)
    expected = (x.double() * c.double()[:, index]).sum((0, 2))
    blocks = [x[:1], x[1:]] if maps > 1 else [x]  # the maps in blocks, as the split holds them
    centre_blocks = [c[:1], c[1:]] if maps > 1 else [c]
    for got in (gathered_dots(blocks, centre_blocks, index), gathered_dots_reference(blocks, centre_blocks, index)):
        assert got.dtype == torch.float32 and got.shape == (rows,)
        torch.testing.assert_close(got.double(), expected, rtol=1e-5, atol=1e-4)
    with pytest.raises(InputError, match=r"takes rows \[B, N, D\], centres \[B, C, D\] and index \[N\]"):
        gathered_dots([x], [c[:, :, :-1] if dim > 1 else c[:0]], index)
    with pytest.raises(InputError, match="as many blocks of centres as of rows, got 0 and 1"):
        gathered_dots([x], [], index)
