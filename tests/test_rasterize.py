"""The splat rasterizer: torch backend vs a brute-force reference and finite differences (CPU), vs gsplat (CUDA)."""

import pytest
import torch

from vqff_ns.render.cameras import world_to_camera
from vqff_ns.render.rasterize import gsplat_rasterized_channels, rasterize, resolve_backend
from vqff_ns.render.reference import rasterize_reference


def splats(n=12, d=4, seed=0, dtype=torch.float64, device="cpu", opacity=(0.1, 0.9), spread=0.6, size=(0.05, 0.35)):
    """n random Gaussians in front of an identity camera at z ~ 3, and a 24x20 pinhole camera."""
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=dtype) * torch.tensor([spread, spread * 0.8, 0.3], dtype=dtype)
    means[:, 2] += 3.0
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    scales = torch.rand(n, 3, generator=g, dtype=dtype) * (size[1] - size[0]) + size[0]
    opacities = torch.rand(n, generator=g, dtype=dtype) * (opacity[1] - opacity[0]) + opacity[0]
    colors = torch.rand(n, d, generator=g, dtype=dtype)
    viewmats = torch.eye(4, dtype=dtype)[None]
    Ks = torch.tensor([[22.0, 0, 12.3], [0, 21.0, 9.7], [0, 0, 1]], dtype=dtype)[None]
    tensors = [means, quats, scales, opacities, colors, viewmats, Ks]
    return [t.to(device) for t in tensors]


def leaves(*tensors):
    return [t.clone().requires_grad_(True) for t in tensors]


@pytest.mark.parametrize(
    "case",
    [
        dict(),
        dict(tile_size=8, chunk_elements=37, checkpoint=True, background=True),
        dict(
            tile_size=8, chunk_elements=10**6, checkpoint=False, opacity=(0.9, 0.99), n=30, spread=0.3, size=(0.1, 0.5)
        ),
    ],
    ids=["default", "small-chunks-checkpointed-background", "opaque-early-termination"],
)
def test_torch_backend_matches_brute_force_reference(case):
    case = dict(case)
    tile_size = case.pop("tile_size", 16)
    chunk_elements = case.pop("chunk_elements", 1 << 21)
    checkpoint = case.pop("checkpoint", None)
    background = case.pop("background", False)
    means, quats, scales, opacities, colors, viewmats, Ks = splats(**case)
    params = leaves(means, quats, scales, opacities, colors)
    bg = torch.rand(1, colors.shape[1], dtype=colors.dtype) if background else None
    W, H = 24, 20
    out, alpha, meta = rasterize(
        *params,
        viewmats,
        Ks,
        W,
        H,
        backend="torch",
        tile_size=tile_size,
        backgrounds=bg,
        chunk_elements=chunk_elements,
        checkpoint=checkpoint,
    )
    ref_params = leaves(means, quats, scales, opacities, colors)
    ref, ref_alpha = rasterize_reference(
        *ref_params, viewmats[0], Ks[0], W, H, tile_size=tile_size, background=None if bg is None else bg[0]
    )
    assert out.shape == (1, H, W, colors.shape[1]) and alpha.shape == (1, H, W, 1)
    assert meta["backend"] == "torch" and meta["radii"].shape == (1, means.shape[0])
    assert alpha.max() > 0.5  # the splats are in view
    torch.testing.assert_close(out[0], ref, atol=1e-12, rtol=1e-10)
    torch.testing.assert_close(alpha[0], ref_alpha, atol=1e-12, rtol=1e-10)
    if case.get("opacity", (0, 0))[0] > 0.5:
        assert alpha.max() > 0.999  # the stack is opaque: the 1e-4 transmittance stop was exercised

    weights = torch.randn_like(ref)
    grads = torch.autograd.grad((out[0] * weights).sum() + alpha.sum(), params)
    ref_grads = torch.autograd.grad((ref * weights).sum() + ref_alpha.sum(), ref_params)
    for name, g, r in zip(["means", "quats", "scales", "opacities", "colors"], grads, ref_grads, strict=True):
        assert r.abs().max() > 0, name
        torch.testing.assert_close(g, r, atol=1e-10, rtol=1e-8, msg=lambda m, name=name: f"{name}: {m}")


def test_torch_backend_gradients_match_finite_differences():
    means, quats, scales, opacities, colors, viewmats, Ks = splats(n=5, d=2, seed=3)
    weights = torch.randn(1, 20, 24, 3, dtype=torch.float64)

    def loss(means, quats, scales, opacities, colors):
        out, alpha, _ = rasterize(
            means, quats, scales, opacities, colors, viewmats, Ks, 24, 20, backend="torch", render_mode="RGB+ED"
        )
        return (torch.cat([out[..., :2], alpha], dim=-1) * weights).sum() + 0.01 * out[..., 2].sum()

    assert torch.autograd.gradcheck(loss, leaves(means, quats, scales, opacities, colors), eps=1e-6, atol=1e-5)


def test_render_modes_and_one_call_features():
    means, quats, scales, opacities, colors, viewmats, Ks = splats(n=10, d=3, dtype=torch.float32)
    sh = torch.randn(10, 4, 3) * 0.3  # degree 1
    features = torch.randn(10, 5)
    both, alpha, _ = rasterize(
        means,
        quats,
        scales,
        opacities,
        sh,
        viewmats,
        Ks,
        24,
        20,
        sh_degree=1,
        features=features,
        render_mode="RGB+ED",
        backend="torch",
    )
    rgb, _, _ = rasterize(means, quats, scales, opacities, sh, viewmats, Ks, 24, 20, sh_degree=1, backend="torch")
    feat, _, _ = rasterize(means, quats, scales, opacities, features, viewmats, Ks, 24, 20, backend="torch")
    depth, _, _ = rasterize(
        means, quats, scales, opacities, colors, viewmats, Ks, 24, 20, render_mode="D", backend="torch"
    )
    assert both.shape == (1, 20, 24, 3 + 5 + 1)
    torch.testing.assert_close(both[..., :3], rgb)
    torch.testing.assert_close(both[..., 3:8], feat)
    torch.testing.assert_close(both[..., 8:] * alpha.clamp_min(1e-10), depth)  # ED = accumulated depth / alpha
    covered = alpha[..., 0] > 0.5
    assert (both[..., 8][covered] > 2.0).all() and (both[..., 8][covered] < 4.5).all()  # depths near z = 3


def test_absgrad_sums_per_pixel_gradient_magnitudes():
    means, quats, scales, opacities, colors, viewmats, Ks = splats(n=8, d=3, dtype=torch.float64)
    # One pixel: the per-pixel sum of |grad| is |grad| itself.
    K1 = Ks.clone()
    K1[0, 0, 2], K1[0, 1, 2] = 0.5, 0.5
    params = leaves(means, quats, scales, opacities, colors)
    out, _, meta = rasterize(*params, viewmats, K1, 1, 1, backend="torch", absgrad=True)
    meta["means2d"].retain_grad()
    out.sum().backward()
    assert meta["means2d"].grad.abs().sum() > 0
    torch.testing.assert_close(meta["means2d"].absgrad, meta["means2d"].grad.abs())
    # Many pixels: |sum| <= sum of |.|, strictly somewhere, and the same with checkpointed steps.
    runs = []
    for checkpoint in (False, True):
        params = leaves(means, quats, scales, opacities, colors)
        out, _, meta = rasterize(*params, viewmats, Ks, 24, 20, backend="torch", absgrad=True, checkpoint=checkpoint)
        meta["means2d"].retain_grad()
        (out * torch.linspace(-1, 1, 24, dtype=out.dtype)[:, None]).sum().backward()
        runs.append((meta["means2d"].grad.clone(), meta["means2d"].absgrad.clone()))
    grad, absgrad = runs[0]
    assert (absgrad >= grad.abs() - 1e-12).all() and (absgrad > grad.abs() + 1e-6).any()
    torch.testing.assert_close(runs[1][1], absgrad)


def test_shape_errors_name_the_bad_tensor():
    means, quats, scales, opacities, colors, viewmats, Ks = splats(n=6, dtype=torch.float32)
    args = dict(means=means, quats=quats, scales=scales, opacities=opacities, colors=colors, viewmats=viewmats, Ks=Ks)
    cases = {
        "means must be \\[N, 3\\], got \\(6, 2\\)": dict(means=means[:, :2]),
        "opacities must be \\[6\\].*got \\(6, 1\\).*squeeze": dict(opacities=opacities[:, None]),
        "quats must be \\[6, 4\\]": dict(quats=quats[:5]),
        "Ks must be \\[1, 3, 3\\]": dict(Ks=Ks[0]),
        "viewmats must be \\[C, 4, 4\\]": dict(viewmats=viewmats[0]),
        "colors must be \\[N, D\\] or \\[C, N, D\\]": dict(colors=colors[:3]),
    }
    for message, bad in cases.items():
        with pytest.raises(ValueError, match=message):
            rasterize(**{**args, **bad}, width=24, height=20, backend="torch")
    with pytest.raises(ValueError, match="sh_degree=3 needs"):
        rasterize(**{**args, "colors": torch.zeros(6, 4, 3)}, width=24, height=20, sh_degree=3, backend="torch")
    with pytest.raises(ValueError, match="features must be \\[N, F\\]"):
        rasterize(**args, width=24, height=20, features=torch.zeros(5, 2), backend="torch")
    with pytest.raises(ValueError, match="backgrounds must be"):
        rasterize(**args, width=24, height=20, backgrounds=torch.zeros(1, 3), backend="torch")
    with pytest.raises(ValueError, match="unknown render_mode"):
        rasterize(**args, width=24, height=20, render_mode="RGBD", backend="torch")
    with pytest.raises(ValueError, match="unknown rasterization backend"):
        rasterize(**args, width=24, height=20, backend="cuda")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="needs CUDA tensors.*backend='torch'"):
            rasterize(**args, width=24, height=20, backend="gsplat")
    assert resolve_backend("auto", torch.device("cpu")) == "torch"
    assert resolve_backend("auto", torch.device("cuda")) == "gsplat"


def test_gsplat_channel_padding_arithmetic():
    # gsplat 1.4.0 pads to compiled channel counts and splits > 32 channels into 32-channel passes.
    assert [gsplat_rasterized_channels(c) for c in (3, 4, 9, 27, 28, 32, 33, 51)] == [3, 4, 9, 32, 32, 32, 33, 64]


def test_world_to_camera_inverts_the_opencv_camera_pose():
    g = torch.Generator().manual_seed(0)
    q, _ = torch.linalg.qr(torch.randn(2, 3, 3, generator=g))
    c2w = torch.cat([q, torch.randn(2, 3, 1, generator=g)], dim=2)
    viewmats = world_to_camera(c2w)
    opencv = torch.eye(4).repeat(2, 1, 1)
    opencv[:, :3, :3] = c2w[:, :, :3] * torch.tensor([1.0, -1.0, -1.0])  # OpenGL -> OpenCV camera axes
    opencv[:, :3, 3] = c2w[:, :, 3]
    torch.testing.assert_close(viewmats @ opencv, torch.eye(4).repeat(2, 1, 1), atol=1e-5, rtol=0)


# ----------------------------------------------------------------------------------------------------------------------
# Parity with gsplat's CUDA kernels (run where CUDA exists)


def _relative_error(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm().clamp_min(1e-12))


@pytest.mark.gpu
@pytest.mark.parametrize("mode", ["classic", "antialiased"])
def test_torch_backend_matches_gsplat_forward_and_gradients(mode):
    device = torch.device("cuda")
    n, W, H = 400, 96, 72
    g = torch.Generator().manual_seed(7)
    means = torch.randn(n, 3, generator=g) * torch.tensor([1.2, 0.9, 0.6]) + torch.tensor([0.0, 0.0, 4.0])
    quats = torch.randn(n, 4, generator=g)
    scales = torch.rand(n, 3, generator=g) * 0.15 + 0.02
    opacities = torch.rand(n, generator=g) * 0.9 + 0.05
    sh = torch.randn(n, 4, 3, generator=g) * 0.3  # SH degree 1
    features = torch.randn(n, 24, generator=g)  # RGB + 24 = 27 channels: gsplat pads to 32
    viewmats = torch.eye(4)[None].repeat(2, 1, 1)
    viewmats[1, :3, 3] = torch.tensor([0.3, -0.2, 0.4])
    Ks = torch.tensor([[80.0, 0, 48.0], [0, 80.0, 36.0], [0, 0, 1]])[None].repeat(2, 1, 1)
    background = torch.rand(2, 27, generator=g)
    inputs = [t.to(device) for t in (means, quats, scales, opacities, sh, features)]
    cams = [viewmats.to(device), Ks.to(device)]
    weights = torch.randn(2, H, W, 28, generator=g).to(device)

    results = {}
    for backend in ("gsplat", "torch"):
        params = [t.clone().requires_grad_(True) for t in inputs]
        out, alpha, meta = rasterize(
            *params[:5],
            *cams,
            W,
            H,
            features=params[5],
            sh_degree=1,
            backgrounds=background.to(device),
            render_mode="RGB+ED",
            rasterize_mode=mode,
            absgrad=True,
            backend=backend,
        )
        meta["means2d"].retain_grad()
        ((out * weights).sum() + alpha.sum()).backward()
        results[backend] = dict(
            out=out.detach(),
            alpha=alpha.detach(),
            radii=meta["radii"],
            grads=[p.grad for p in params],
            means2d_grad=meta["means2d"].grad,
            absgrad=meta["means2d"].absgrad,
        )
        assert meta["backend"] == backend
    a, b = results["torch"], results["gsplat"]
    both = (a["radii"] > 0) & (b["radii"] > 0)
    assert both.sum() > 0.5 * both.numel()
    assert ((a["radii"] > 0) == (b["radii"] > 0)).float().mean() > 0.995  # culling agrees (float rounding aside)
    assert (a["radii"] == b["radii"]).float().mean() > 0.99
    # Forward: equal up to float32 rounding. Rounding can flip a (pixel, Gaussian) pair across the 1/255 alpha
    # cut-off, which moves that pixel by up to 1/255 of the Gaussian's values: bound the mean, the 99.9th percentile
    # and the max; compare depth accumulated (expected depth jumps where a lone faint splat flips).
    diff = (a["out"][..., :27] - b["out"][..., :27]).abs()
    assert diff.mean() < 1e-5 and torch.quantile(diff.flatten(), 0.999) < 1e-4 and diff.max() < 5e-2
    accumulated = a["out"][..., 27:] * a["alpha"] - b["out"][..., 27:] * b["alpha"]
    assert accumulated.abs().mean() < 1e-4 and accumulated.abs().max() < 5e-2
    assert (a["alpha"] - b["alpha"]).abs().max() < 1e-2
    names = ["means", "quats", "scales", "opacities", "sh", "features"]
    for name, ga, gb in zip(names, a["grads"], b["grads"], strict=True):
        assert _relative_error(ga, gb) < 1e-2, name
    assert _relative_error(a["means2d_grad"][both], b["means2d_grad"][both]) < 1e-2
    assert _relative_error(a["absgrad"][both], b["absgrad"][both]) < 1e-2
