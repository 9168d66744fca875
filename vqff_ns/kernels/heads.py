"""The CLIP head's export render kernels, Triton and torch reference (``VQFFLanguageField.clip_composite``).

For a linear last layer ``o = W h + c``, ``|o|^2 = h . (G h + g) + |c|^2`` with ``G = W^T W`` and ``g = 2 W^T c``.
:func:`gram_quadratic_form` gives ``h . (G h + g)`` for every row of ``h``; :func:`composite_tail` runs the last
hidden layer, those norms and each ray's weighted sum of the unit outputs' inputs in one pass, and
:func:`composite_head` every hidden layer from the first layer's per-sample products on. Both launch one Triton
kernel (``heads_triton.composite_kernel``), whose activations stay in registers (as column blocks of ``part``).
Given the last layer's triangular factor (:func:`last_layer_factor`: ``W = Q R``, ``|o|^2 = |R h + d|^2 + e``), the
kernel takes the norms as that sum of squares instead, skipping ``R^T``'s zero blocks.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor

from vqff_ns.errors import DeviceError, InputError
from vqff_ns.kernels.launch import KernelBackend, compiled, launch_options, use_triton


def gram_quadratic_form_reference(
    x: Float[Tensor, "N H"], gram: Float[Tensor, "H H"], bias: Float[Tensor, " H"]
) -> Float[Tensor, " N"]:
    """``h . (G h + g)`` per row in torch: the product in ``x``'s dtype, the sum in float32."""
    return (F.linear(x, gram, bias) * x).sum(dim=-1, dtype=torch.float32)


def gram_quadratic_form(
    x: Float[Tensor, "N H"],
    gram: Float[Tensor, "H H"],
    bias: Float[Tensor, " H"],
    backend: KernelBackend = "auto",
) -> Float[Tensor, " N"]:
    """``h . (G h + g)`` for each row h of ``x`` (float32), ``gram`` symmetric.

    Args:
        x: [N, H] activations (float16/bfloat16 on CUDA, any float dtype on the CPU).
        gram: [H, H] symmetric matrix in ``x``'s dtype.
        bias: [H] vector.
        backend: auto (Triton on CUDA for 16-bit inputs of a power-of-two H >= 16, else the reference), triton,
            torch.
    """
    if x.ndim != 2 or gram.shape != (x.shape[1], x.shape[1]) or bias.shape != (x.shape[1],):
        raise InputError(
            f"gram_quadratic_form takes x [N, H], gram [H, H] and bias [H], got {list(x.shape)}, "
            f"{list(gram.shape)} and {list(bias.shape)}"
        )
    width = x.shape[1]
    if not _kernel_takes(backend, x, (gram,), "Gram"):
        return gram_quadratic_form_reference(x, gram, bias)
    from vqff_ns.kernels import heads_triton

    x, gram, bias = x.contiguous(), gram.contiguous(), bias.contiguous()
    out = torch.empty(x.shape[0], dtype=torch.float32, device=x.device)
    if x.shape[0]:
        block_rows, block_k = (128, 64) if x.is_cuda else (1024, width)
        extra = {"num_warps": 8, "num_stages": 3} if x.is_cuda else {}
        kernel = compiled(heads_triton.gram_quadratic_form_kernel, x.device)
        kernel[(-(-x.shape[0] // block_rows),)](
            x, gram, bias, out, x.shape[0], width=width, block_rows=block_rows, block_k=min(block_k, width),
            **extra, **launch_options(x.device, exact=False),
        )  # fmt: skip
    return out


def last_layer_factor(
    weight: Float[Tensor, "O H"], bias: Float[Tensor, " O"], dtype: torch.dtype
) -> tuple[Float[Tensor, "H H"], Float[Tensor, " H"], Float[Tensor, " 1"]]:
    """The last layer ``o = W h + c`` as a triangular factor for the composite kernel's norms: with ``W = Q R``
    (reduced QR in float64, O >= H), ``|o|^2 = |R h + d|^2 + e`` for ``d = Q^T c`` and ``e = |c|^2 - |d|^2``
    (the part of ``c`` outside ``W``'s columns). Returns ``R^T`` (lower triangular) in ``dtype``, ``d`` and ``e``
    (float32): the ``factor`` of :func:`composite_tail` and :func:`composite_head`.

    Raises:
        InputError: fewer outputs than inputs (no square factor), or shapes that are not a layer's.
    """
    if weight.ndim != 2 or bias.shape != (weight.shape[0],) or weight.shape[0] < weight.shape[1]:
        raise InputError(
            f"last_layer_factor takes a layer's weight [O, H] with O >= H and its bias [O], got {list(weight.shape)} "
            f"and {list(bias.shape)}"
        )
    q, r = torch.linalg.qr(weight.double())
    d = q.T @ bias.double()
    residual = (bias.double().square().sum() - d.square().sum()).clamp_min(0.0)
    return r.T.contiguous().to(dtype), d.float(), residual.float().reshape(1)


def _kernel_takes(backend: KernelBackend, x: Tensor, matrices: Sequence[Tensor], kernel: str) -> bool:
    """Whether the CLIP head's Triton ``kernel`` runs on activations ``x`` [N, H] with ``matrices``: Triton runs on
    ``x``'s device (:func:`~vqff_ns.kernels.launch.use_triton`) and the kernel takes them (a power-of-two H >= 16,
    every matrix in ``x``'s dtype, 16-bit ``x`` on CUDA: float32 tiles of these shapes exceed an H100's shared memory,
    and ``tl.dot`` would round them to TF32); under ``auto`` anything else takes the torch reference.

    Raises:
        InputError: ``triton`` asked for with inputs the kernel does not take.
    """
    width = x.shape[-1]
    half = x.dtype in (torch.float16, torch.bfloat16)
    same = all(t.dtype == x.dtype for t in matrices)
    supported = width >= 16 and not width & (width - 1) and same and (half or not x.is_cuda)
    if not use_triton(backend, x.device) or (backend == "auto" and not supported):
        return False
    if not supported:
        raise InputError(
            f"the Triton {kernel} kernel takes a power-of-two width >= 16, every matrix in the activations' dtype and "
            f"(on CUDA) 16-bit inputs, got width {width}, activations {x.dtype}, matrices "
            f"{', '.join(sorted({str(t.dtype) for t in matrices}))}; use the torch backend"
        )
    return True


def composite_tail_reference(
    x: Float[Tensor, "N H"],
    weights: Float[Tensor, "R K"],
    gram: Float[Tensor, "H H"],
    gram_bias: Float[Tensor, " H"],
    bias_sq: float | Tensor,
    hidden: tuple[Tensor, Tensor] | None = None,
    peaks: Float[Tensor, " G"] | None = None,
) -> tuple[Float[Tensor, "G H"], Float[Tensor, " G"]]:
    """:func:`composite_tail` in torch: the last hidden layer as one matmul with its bias and ReLU in the epilogue,
    the norms by :func:`gram_quadratic_form_reference`, the weighted sums as a ``bmm`` in ``x``'s dtype (the rescaled
    weights cast to it), returned as float32."""
    num_rays, samples = weights.shape
    if hidden is not None:
        x = torch._addmm_activation(hidden[1], x, hidden[0])
    groups = x.shape[0] // (num_rays * samples)
    squared = gram_quadratic_form_reference(x, gram, gram_bias) + bias_sq
    norms = squared.clamp_min(1e-24).sqrt().view(groups, num_rays, samples)
    a = weights[None].float() / norms
    peak = a.amax(dim=-1, keepdim=True)
    if peaks is not None:
        peaks.copy_(peak.view(-1))
    a = (a / peak.clamp_min(1e-30)).view(-1, samples)
    sums = torch.bmm(a.view(-1, 1, samples).to(x.dtype), x.view(-1, samples, x.shape[1])).view(-1, x.shape[1])
    return sums.float(), a.sum(dim=-1)


def composite_tail(
    x: Float[Tensor, "N H"],
    weights: Float[Tensor, "R K"],
    gram: Float[Tensor, "H H"],
    gram_bias: Float[Tensor, " H"],
    bias_sq: float | Tensor,
    hidden: tuple[Tensor, Tensor] | None = None,
    backend: KernelBackend = "auto",
    blocks: Sequence[tuple[int, int, int]] | None = None,
    peaks: Float[Tensor, " G"] | None = None,
    part: int | None = None,
    weight_descriptors: bool | None = None,
    factor: tuple[Tensor, Tensor, Tensor] | None = None,
) -> tuple[Float[Tensor, "G H"], Float[Tensor, " G"]]:
    """The CLIP composite's tail in one pass over the activations (``VQFFLanguageField.clip_composite``): for rows
    ``x`` = G groups (scales) x R rays x K samples of hidden activations, optionally the last hidden layer
    ``h = relu(x W^T + b)`` (``hidden`` = (W^T, b)), each row's output norm ``sqrt(h . (G h + g) + |c|^2)``, the
    weights ``a = w / norm`` divided by their largest entry per ray, and per ray ``sum_k a_k h_k`` and ``sum_k a_k``.

    The Triton kernel keeps ``h`` in registers: the last hidden layer's output, its norms and the weighted sum never
    go to memory (the torch route writes ``h``, reads it for the norms and again for the sum). Its sums are float32
    over the 16-bit ``h``.

    Args:
        x: [G R K, H] activations (float16/bfloat16 on CUDA), rows ordered (group, ray, sample).
        weights: [R, K] compositing weights, shared by the groups.
        gram, gram_bias, bias_sq: ``W^T W``, ``2 W^T c`` (in ``x``'s dtype) and ``|c|^2`` of the last layer (a
            0-d tensor on ``x``'s device needs no host sync).
        hidden: the last hidden layer's transposed weight [H, H] and bias [H] in ``x``'s dtype, or None.
        backend: auto (Triton on CUDA where supported, else the reference), triton, torch.
        blocks: (rows, warps, stages) launch configurations on CUDA, tried in order until one fits the GPU's shared
            memory (default: ``VQFF_COMPOSITE_BLOCKS`` if set, e.g. ``128,8,2;64,4,2``, else
            :data:`COMPOSITE_BLOCKS`; a fixed list, so a GPU gives the same bits every run).
        peaks: if given, a [G R] float32 tensor that receives each ray's largest ``w / norm`` (the divisor of its
            weights: ``sum_k w_k / norm_k = totals * peaks``).
        part: the Triton kernel's column block (a power of two >= 16 dividing H; default :data:`COMPOSITE_PART`,
            or H if smaller): a layer is (H / part)^2 tile products.
        weight_descriptors: the Triton kernel loads the weight tiles through tensor descriptors (the tensor memory
            accelerator: Hopper or newer on CUDA) rather than pointers; default :func:`composite_weight_descriptors`.
        factor: the same last layer as :func:`last_layer_factor`'s (R^T, d, e): the Triton kernel then takes each
            norm as ``sqrt(|h R^T + d|^2 + e)``, a sum of squares, and skips R^T's zero blocks (with ``part < H``);
            the torch route uses ``gram`` either way (the CPU's bits do not change).

    Returns:
        sums [G R, H] and totals [G R], float32.
    """
    num_rays, samples = weights.shape
    width = x.shape[1] if x.ndim == 2 else -1
    if (
        x.ndim != 2
        or num_rays * samples == 0
        or x.shape[0] % (num_rays * samples)
        or gram.shape != (width, width)
        or gram_bias.shape != (width,)
        or (hidden is not None and (hidden[0].shape != (width, width) or hidden[1].shape != (width,)))
        or (peaks is not None and (peaks.shape != (x.shape[0] // samples,) or peaks.dtype != torch.float32))
    ):
        raise InputError(
            f"composite_tail takes x [G R K, H] for weights [R, K], gram [H, H], gram_bias [H] and hidden ([H, H], "
            f"[H]) or None, got {list(x.shape)}, {list(weights.shape)}, {list(gram.shape)}, {list(gram_bias.shape)}"
            + ("" if hidden is None else f", {list(hidden[0].shape)}, {list(hidden[1].shape)}")
            + ("" if peaks is None else f" and peaks {list(peaks.shape)} {peaks.dtype} (want [G R] float32)")
        )
    part = _column_part(width, part)
    if not _kernel_takes(backend, x, (gram, *(hidden or ())), "composite"):
        return composite_tail_reference(x, weights, gram, gram_bias, bias_sq, hidden, peaks)
    groups = x.shape[0] // (num_rays * samples)
    hidden_t, hidden_bias = (hidden[0][None], hidden[1][None]) if hidden is not None else (gram[None], gram_bias[None])
    return _composite(
        x, None, hidden_t, hidden_bias, int(hidden is not None), weights, gram, gram_bias, bias_sq, groups,
        num_rays * samples * width, blocks, "VQFF_COMPOSITE_BLOCKS", peaks, part, weight_descriptors,
        _checked_factor(factor, width, x),
    )  # fmt: skip


def composite_head_reference(
    pre: Float[Tensor, "N H"],
    group_bias: Float[Tensor, "G H"],
    hidden: Sequence[tuple[Tensor, Tensor]],
    weights: Float[Tensor, "R K"],
    gram: Float[Tensor, "H H"],
    gram_bias: Float[Tensor, " H"],
    bias_sq: float | Tensor,
    peaks: Float[Tensor, " G"] | None = None,
) -> tuple[Float[Tensor, "G H"], Float[Tensor, " G"]]:
    """:func:`composite_head` in torch: each group's first activations ``relu(pre + b_g)`` (the sum in float32,
    rounded to ``pre``'s dtype), the hidden layers but the last as matmuls with their bias and ReLU in the epilogue,
    then :func:`composite_tail_reference` with the last."""
    x = (pre.float()[None] + group_bias.float()[:, None]).relu_().to(pre.dtype).view(-1, pre.shape[1])
    for weight_t, bias in hidden[:-1]:
        x = torch._addmm_activation(bias, x, weight_t)
    return composite_tail_reference(x, weights, gram, gram_bias, bias_sq, hidden[-1] if hidden else None, peaks)


def composite_head(
    pre: Float[Tensor, "N H"],
    group_bias: Float[Tensor, "G H"],
    hidden: Sequence[tuple[Tensor, Tensor]],
    weights: Float[Tensor, "R K"],
    gram: Float[Tensor, "H H"],
    gram_bias: Float[Tensor, " H"],
    bias_sq: float | Tensor,
    backend: KernelBackend = "auto",
    blocks: Sequence[tuple[int, int, int]] | None = None,
    peaks: Float[Tensor, " G"] | None = None,
    part: int | None = None,
    weight_descriptors: bool | None = None,
    factor: tuple[Tensor, Tensor, Tensor] | None = None,
) -> tuple[Float[Tensor, "G H"], Float[Tensor, " G"]]:
    """The CLIP composite from the first layer's products on (``VQFFLanguageField.clip_composite``): for
    ``pre`` = the first layer's per-sample products ``W_f f`` of R rays x K samples (rows ordered (ray, sample)),
    shared by G groups (scales) that each add their bias ``b_g`` before the first ReLU, the hidden layers
    ``h = relu(h W^T + b)``, each row's output norm, the weights ``a = w / norm`` over their largest entry per ray,
    and per ray and group ``sum_k a_k h_k`` and ``sum_k a_k``: :func:`composite_tail` with every hidden layer fused.

    The Triton kernel keeps every activation in registers: per (sample, scale) nothing goes to memory (the torch
    route writes each layer's activations and reads them back); each program reads the layers' weights (from L2).

    Args:
        pre: [R K, H] first-layer products (float16/bfloat16 on CUDA).
        group_bias: [G, H] each group's first-layer bias (any float dtype; added in float32).
        hidden: the hidden layers after the first, each (W^T [H, H], b [H]) in ``pre``'s dtype (at least one).
        weights, gram, gram_bias, bias_sq, backend, peaks: as :func:`composite_tail`.
        blocks: as :func:`composite_tail`'s (default: ``VQFF_COMPOSITE_HEAD_BLOCKS`` if set, else
            :data:`COMPOSITE_BLOCKS`).
        part, weight_descriptors, factor: as :func:`composite_tail`'s.

    Returns:
        sums [G R, H] and totals [G R] (group-major), float32.
    """
    num_rays, samples = weights.shape
    width = pre.shape[1] if pre.ndim == 2 else -1
    groups = group_bias.shape[0] if group_bias.ndim == 2 else -1
    if (
        pre.ndim != 2
        or pre.shape[0] != num_rays * samples
        or num_rays * samples == 0
        or group_bias.shape[1:] != (width,)
        or not hidden
        or any(w.shape != (width, width) or b.shape != (width,) for w, b in hidden)
        or gram.shape != (width, width)
        or gram_bias.shape != (width,)
        or (peaks is not None and (peaks.shape != (groups * num_rays,) or peaks.dtype != torch.float32))
    ):
        raise InputError(
            f"composite_head takes pre [R K, H] for weights [R, K], group_bias [G, H], at least one hidden layer "
            f"([H, H], [H]), gram [H, H], gram_bias [H] and peaks [G R] float32 or None, got {list(pre.shape)}, "
            f"{list(weights.shape)}, {list(group_bias.shape)}, {[(list(w.shape), list(b.shape)) for w, b in hidden]}, "
            f"{list(gram.shape)}, {list(gram_bias.shape)}" + ("" if peaks is None else f", {list(peaks.shape)}")
        )
    part = _column_part(width, part)
    if not _kernel_takes(backend, pre, (gram, *(t for layer in hidden for t in layer)), "composite-head"):
        return composite_head_reference(pre, group_bias, hidden, weights, gram, gram_bias, bias_sq, peaks)
    hidden_t = torch.stack([w for w, _ in hidden])
    hidden_bias = torch.stack([b for _, b in hidden])
    return _composite(
        pre, group_bias, hidden_t, hidden_bias, len(hidden), weights, gram, gram_bias, bias_sq, groups, 0, blocks,
        "VQFF_COMPOSITE_HEAD_BLOCKS", peaks, part, weight_descriptors, _checked_factor(factor, width, pre),
    )  # fmt: skip


def _checked_factor(
    factor: tuple[Tensor, Tensor, Tensor] | None, width: int, x: Tensor
) -> tuple[Tensor, Tensor, Tensor] | None:
    """``factor`` (:func:`last_layer_factor`'s) checked against the activations ``x`` of ``width`` columns.

    Raises:
        InputError: shapes, dtype or device that are not a factor of this layer's.
    """
    if factor is None:
        return None
    factor_t, d, residual = factor
    if (
        factor_t.shape != (width, width)
        or factor_t.dtype != x.dtype
        or d.shape != (width,)
        or residual.numel() != 1
        or any(t.device != x.device for t in factor)
    ):
        raise InputError(
            f"factor takes last_layer_factor's (R^T [H, H] in the activations' dtype, d [H], e [1]) on their device "
            f"for H = {width}, {x.dtype}, {x.device}; got {list(factor_t.shape)} {factor_t.dtype}, {list(d.shape)}, "
            f"{list(residual.shape)} on {factor_t.device}"
        )
    return factor


def composite_norms() -> str:
    """How the composite kernel takes the output norms by default: ``VQFF_COMPOSITE_NORMS`` (``gram``: the Gram
    matrix's quadratic form; ``factor``: the last layer's triangular factor, :func:`last_layer_factor`) if set, else
    :data:`COMPOSITE_NORMS`.

    Raises:
        InputError: another value of ``VQFF_COMPOSITE_NORMS``.
    """
    text = os.environ.get("VQFF_COMPOSITE_NORMS", "").strip().lower()
    if text not in ("", "gram", "factor"):
        raise InputError(f"VQFF_COMPOSITE_NORMS={text!r}: give 'gram' or 'factor'")
    return text or COMPOSITE_NORMS


def _column_part(width: int, part: int | None) -> int:
    """The composite kernel's column block: ``part`` (default ``VQFF_COMPOSITE_PART`` if set, else
    :data:`COMPOSITE_PART`) capped at ``width``.

    Raises:
        InputError: not a power of two >= 16 dividing ``width``.
    """
    if part is None:
        text = os.environ.get("VQFF_COMPOSITE_PART", "").strip()
        if text and not text.isdigit():
            raise InputError(f"VQFF_COMPOSITE_PART={text!r}: give the column block, e.g. 128")
        part = int(text) if text else COMPOSITE_PART
    part = min(width, part)
    if part < 16 or part & (part - 1) or width % part:
        raise InputError(
            f"the composite kernel's part must be a power of two >= 16 dividing the width {width}, got {part}"
        )
    return part


def _composite(
    x: Tensor,
    group_bias: Tensor | None,
    hidden_t: Tensor,
    hidden_bias: Tensor,
    num_hidden: int,
    weights: Tensor,
    gram: Tensor,
    gram_bias: Tensor,
    bias_sq: float | Tensor,
    groups: int,
    group_stride: int,
    blocks: Sequence[tuple[int, int, int]] | None,
    variable: str,
    peaks: Tensor | None,
    part: int,
    weight_descriptors: bool | None,
    factor: tuple[Tensor, Tensor, Tensor] | None = None,
) -> tuple[Tensor, Tensor]:
    """Launches ``heads_triton.composite_kernel`` over (ray blocks, groups) for :func:`composite_tail` (each group's
    rows ``group_stride`` elements apart) and :func:`composite_head` (stride 0: the groups share ``x``, each adds its
    ``group_bias`` before a ReLU); ``hidden_t`` / ``hidden_bias`` stack the ``num_hidden`` layers; with
    ``factor`` the norms come from it instead of ``gram``, ``gram_bias`` and ``bias_sq``."""
    from vqff_ns.kernels import heads_triton

    num_rays, samples = weights.shape
    width = x.shape[1]
    sums = torch.empty(groups * num_rays, width, dtype=torch.float32, device=x.device)
    totals = torch.empty(groups * num_rays, dtype=torch.float32, device=x.device)
    if factor is not None:
        gram, gram_bias, bias_sq = factor
    x, gram, gram_bias = x.contiguous(), gram.contiguous(), gram_bias.contiguous()
    hidden_t, hidden_bias = hidden_t.contiguous(), hidden_bias.contiguous()
    has_group_bias = group_bias is not None
    group_bias = group_bias.float().contiguous() if has_group_bias else totals  # any pointer: the kernel skips it
    weights = weights.float().contiguous()
    bias_sq = torch.as_tensor(bias_sq, dtype=torch.float32, device=x.device).reshape(1)
    kernel = compiled(heads_triton.composite_kernel, x.device)
    descriptors = composite_weight_descriptors(x.device, weight_descriptors)
    hidden_w, gram_w = hidden_t, gram
    if descriptors:  # [part, part] tiles of the stacked hidden W^T [num_hidden H, H] and of G
        from triton.tools.tensor_descriptor import TensorDescriptor

        hidden_w = TensorDescriptor.from_tensor(hidden_t.view(-1, width), [part, part])
        gram_w = TensorDescriptor.from_tensor(gram, [part, part])

    def launch(block_rows: int, rays_per_block: int, block_rays: int, extra: dict) -> None:
        kernel[(-(-num_rays // rays_per_block), groups)](
            x, group_bias, hidden_w, hidden_bias, gram_w, gram_bias, weights, sums, totals,
            totals if peaks is None else peaks, bias_sq, num_rays, group_stride, width=width, part=part,
            samples=samples, num_hidden=num_hidden, rays_per_block=rays_per_block, block_rays=block_rays,
            block_rows=block_rows, has_group_bias=has_group_bias, has_peaks=peaks is not None,
            weight_descriptors=descriptors, factored=factor is not None, **extra,
        )  # fmt: skip

    if groups:
        _launch_by_rays(launch, samples, x.device, blocks, variable)
    return sums, totals


def _launch_by_rays(
    launch: Callable[[int, int, int, dict], None],
    samples: int,
    device: torch.device,
    blocks: Sequence[tuple[int, int, int]] | None,
    variable: str = "VQFF_COMPOSITE_BLOCKS",
) -> None:
    """Launches a kernel of whole rays per program with the first launch configuration (rows, warps, stages) that
    fits the GPU (its shared memory, and registers enough for ptxas): ``launch(block_rows, rays_per_block,
    block_rays, options)``; the configurations are ``blocks``, else the environment's ``variable``, else
    :data:`COMPOSITE_BLOCKS`.

    Raises:
        DeviceError: none of them fits (each one's failure named); any other launch error as it came.
    """
    on_cuda = torch.device(device).type == "cuda"
    candidates = list(blocks or _blocks_from_environment(variable) or COMPOSITE_BLOCKS) if on_cuda else [(128, 0, 0)]
    unfit: list[str] = []
    last: Exception | None = None
    for block_rows, warps, stages in candidates:
        block_rows = max(block_rows, 1 << (samples - 1).bit_length())
        rays_per_block = block_rows // samples
        extra = {"num_warps": warps, "num_stages": stages} if on_cuda else {}
        try:
            launch(
                block_rows,
                rays_per_block,
                max(16, 1 << (rays_per_block - 1).bit_length()),
                {**extra, **launch_options(device, exact=False)},
            )
            return
        except Exception as error:  # a configuration this GPU or ptxas cannot take: the next one
            if type(error).__name__ not in _UNFIT_CONFIGURATION:
                raise
            unfit.append(f"{block_rows},{warps},{stages}: {type(error).__name__}: {str(error).splitlines()[0][:160]}")
            last = error
    raise DeviceError(
        f"no launch configuration (rows, warps, stages) of the kernel fits this GPU: {'; '.join(unfit)}. Give ones "
        f"that do in {variable} (e.g. {variable}=64,4,1: fewer rows, one stage)"
    ) from last


_UNFIT_CONFIGURATION = ("OutOfResources", "PTXASError")
"""Triton's errors for a launch configuration the GPU cannot take: more shared memory than it has, or (ptxas) fewer
registers a thread than an instruction needs (e.g. 256 rows on 16 warps with whole matrices)."""

COMPOSITE_PART = 128
"""The composite kernel's column block, capped at the width: at width 256 two blocks, four tile products a layer
(which the triangular factor's norms need to skip R^T's zero block). On an H100 (``composite_kernel_bench.py``,
docs/benchmarks.md "Session 18") the head took 6.12 ms a pass at 128 columns, 6.28 with whole matrices and 7.01 at
64 (Triton waits for each tile product: 32 waits vs 8 vs 2); with the factor's norms 5.83 ms at 128 (6.47 at 64).
Compiled for sm_90 the head spills 4 B a thread at 128 columns, none with the factor, 16 B with whole matrices
(``benchmarks/kernel_registers.py``)."""

COMPOSITE_BLOCKS: tuple[tuple[int, int, int], ...] = ((128, 8, 1), (64, 4, 1))
"""(rows, warps, stages) per program of the composite kernel on CUDA, tried in order: a configuration the GPU cannot
take (:data:`_UNFIT_CONFIGURATION`) falls back to the next."""


COMPOSITE_NORMS = "factor"
"""The composite kernel's output norms by default (:func:`composite_norms`): the last layer's triangular factor, a
sum of squares (no cancellation between its terms). On an H100 the head took 5.83 ms a pass with it against 6.12
with the Gram matrix at 128 columns; with both defaults the render took 140.7 ms a view against 146.5 with the old
ones (whole matrices, Gram), within the guard (CLIP min cosine 0.99999897)."""


COMPOSITE_WEIGHT_DESCRIPTORS = False
"""Whether the composite kernel loads its weight tiles through tensor descriptors by default (``TensorDescriptor``:
the tensor memory accelerator puts them in shared memory without staging them in registers). Off: compiled for
sm_90 it leaves no spills in any arrangement (``benchmarks/kernel_registers.py``), but on an H200 it sped the layered
route's tail up 12% and the whole head in one kernel (the default route) not at all
(``benchmarks/composite_kernel_bench.py``, docs/benchmarks.md "Session 16")."""


def composite_weight_descriptors(device: torch.device | str, asked: bool | None = None) -> bool:
    """Whether the composite kernel on ``device`` loads its weights through tensor descriptors: ``asked``, else
    ``VQFF_COMPOSITE_WEIGHT_LOADS`` (``descriptors`` or ``pointers``) if set, else
    :data:`COMPOSITE_WEIGHT_DESCRIPTORS`. Triton's interpreter runs them anywhere.

    Raises:
        InputError: a bad ``VQFF_COMPOSITE_WEIGHT_LOADS``, or descriptors on a CUDA GPU older than Hopper (sm_90).
    """
    if asked is None:
        text = os.environ.get("VQFF_COMPOSITE_WEIGHT_LOADS", "").strip().lower()
        if text not in ("", "descriptors", "pointers"):
            raise InputError(f"VQFF_COMPOSITE_WEIGHT_LOADS={text!r}: give 'descriptors' or 'pointers'")
        asked = COMPOSITE_WEIGHT_DESCRIPTORS if not text else text == "descriptors"
    device = torch.device(device)
    if asked and device.type == "cuda" and torch.cuda.get_device_capability(device)[0] < 9:
        raise InputError(
            "the composite kernel's weight descriptors need the tensor memory accelerator of a Hopper or newer GPU "
            f"(sm_90+); {torch.cuda.get_device_name(device)} has none: use weight_descriptors=False "
            "(VQFF_COMPOSITE_WEIGHT_LOADS=pointers)"
        )
    return bool(asked)


def _blocks_from_environment(name: str = "VQFF_COMPOSITE_BLOCKS") -> list[tuple[int, int, int]] | None:
    """The environment variable ``name`` (``rows,warps,stages`` separated by ``;``), for tuning on a new GPU; None if
    unset."""
    text = os.environ.get(name, "").strip()
    if not text:
        return None
    try:
        blocks = [tuple(int(v) for v in item.split(",")) for item in text.split(";") if item.strip()]
    except ValueError:
        blocks = []
    if not blocks or any(len(b) != 3 or min(b) < 1 or b[0] & (b[0] - 1) for b in blocks):
        raise InputError(
            f"{name}={text!r}: give rows,warps,stages (rows a power of two) separated by ';', e.g. 128,8,2;64,4,2"
        )
    return blocks
