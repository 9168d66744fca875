"""Per-segment sums and per-row gathered dot products over blocks of maps: the superpixel split's two ops
(:mod:`vqff_ns.quantize.split`), Triton kernels and the torch references beside them (the CPU path).

A block is ``rows`` [B, N, D]: B maps of the same N rows. The references write the weighted and gathered rows out (a
[B, N, D] tensor each); the kernels read each row once and use no atomics (the same bits every run; the sums'
``index_add_`` reference has float atomics on CUDA, where the split takes sorted sums without Triton). The kernels
add in their own order, so their results differ from the references' in the last bits.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from jaxtyping import Float, Int
from torch import Tensor

from vqff_ns.errors import InputError
from vqff_ns.kernels.launch import compiled, launch_options


def _blocks(device: torch.device) -> tuple[int, int]:
    """(rows, columns) of a program's tile: 32 x 128 on CUDA; large tiles in the interpreter, whose cost is per
    operation."""
    return (32, 128) if device.type == "cuda" else (256, 512)


def segment_sums(
    rows: Float[Tensor, "B N D"],
    order: Int[Tensor, " N"],
    offsets: Int[Tensor, " S1"],
    weights: Float[Tensor, " N"] | None = None,
) -> Float[Tensor, "B S D"]:
    """Per map of ``rows``, the sum of each segment's rows (times ``weights``), float32, empty segments zero, by the
    Triton kernel (on CPU tensors through Triton's interpreter).

    Args:
        rows: [B, N, D] float32.
        order: [N] the rows in segment order (``argsort`` of their segment ids).
        offsets: [S + 1] where each segment's run starts in ``order`` (``offsets[0] = 0``, ``offsets[S] = N``).
        weights: [N] per-row weights, or None for 1.
    """
    if rows.ndim != 3 or order.shape != (rows.shape[1],) or offsets.ndim != 1 or offsets.numel() < 1:
        raise InputError(
            f"segment_sums takes rows [B, N, D], order [N] and offsets [S + 1], got {list(rows.shape)}, "
            f"{list(order.shape)} and {list(offsets.shape)}"
        )
    if weights is not None and weights.shape != order.shape:
        raise InputError(f"weights must be [N] = [{order.numel()}], got {list(weights.shape)}")
    maps, num_rows, dim = rows.shape
    count = offsets.numel() - 1
    out = torch.empty(maps, count, dim, dtype=torch.float32, device=rows.device)
    if not out.numel():
        return out.zero_()
    block_rows, block_dim = _blocks(rows.device)
    block_dim = min(block_dim, _pow2(dim))
    kernel = compiled(_kernels().segment_sums_kernel, rows.device)
    kernel[(count, maps, -(-dim // block_dim))](
        rows.float().contiguous(), rows if weights is None else weights.float().contiguous(), order.contiguous(),
        offsets.contiguous(), out, num_rows, count, dim, has_weights=weights is not None, block_rows=block_rows,
        block_dim=block_dim, **launch_options(rows.device, exact=False),
    )  # fmt: skip
    return out


def segment_sums_reference(
    rows: Float[Tensor, "B N D"], segment: Int[Tensor, " N"], count: int, weights: Float[Tensor, " N"] | None = None
) -> Float[Tensor, "B S D"]:
    """:func:`segment_sums` in torch by ``index_add_`` over each row's ``segment`` id (in [0, count)): the weighted
    rows written out, then added in row order (on CUDA by float atomics: not the same bits every run)."""
    if weights is not None:
        rows = rows * weights[None, :, None]
    out = torch.zeros(rows.shape[0], count, rows.shape[2], dtype=rows.dtype, device=rows.device)
    return out.index_add_(1, segment, rows)


def gathered_dots_reference(
    rows: Sequence[Float[Tensor, "B N D"]], centres: Sequence[Float[Tensor, "B C D"]], index: Int[Tensor, " N"]
) -> Float[Tensor, " N"]:
    """:func:`gathered_dots` in torch: each block's centres gathered and multiplied out, the maps' dot products added
    map by map in order."""
    total = None
    for r, c in zip(rows, centres, strict=True):
        for row in (r * c[:, index]).sum(2):
            total = row if total is None else total + row
    return total


def gathered_dots(
    rows: Sequence[Float[Tensor, "B N D"]], centres: Sequence[Float[Tensor, "B C D"]], index: Int[Tensor, " N"]
) -> Float[Tensor, " N"]:
    """``sum_b rows[b, n] . centres[b, index[n]]`` for every row n over every map of the blocks ``rows`` (a block of
    ``centres`` each), float32, by the Triton kernel (one launch a block; the gathered centres never go to memory;
    on CPU tensors through Triton's interpreter)."""
    if len(rows) != len(centres) or not rows:
        raise InputError(
            f"gathered_dots takes as many blocks of centres as of rows, got {len(centres)} and {len(rows)}"
        )
    total = None
    for r, c in zip(rows, centres, strict=True):
        block = _gathered_dots_block(r, c, index)
        total = block if total is None else total + block
    return total


def _gathered_dots_block(
    rows: Float[Tensor, "B N D"], centres: Float[Tensor, "B C D"], index: Int[Tensor, " N"]
) -> Float[Tensor, " N"]:
    if rows.ndim != 3 or centres.ndim != 3 or centres.shape[::2] != rows.shape[::2] or index.shape != rows.shape[1:2]:
        raise InputError(
            f"gathered_dots takes rows [B, N, D], centres [B, C, D] and index [N], got {list(rows.shape)}, "
            f"{list(centres.shape)} and {list(index.shape)}"
        )
    maps, num_rows, dim = rows.shape
    out = torch.empty(num_rows, dtype=torch.float32, device=rows.device)
    if not num_rows:
        return out
    if not maps or not dim:
        return out.zero_()
    block_rows, block_dim = _blocks(rows.device)
    block_dim = min(block_dim, _pow2(dim))
    kernel = compiled(_kernels().gathered_dots_kernel, rows.device)
    kernel[(-(-num_rows // block_rows),)](
        rows.float().contiguous(), centres.float().contiguous(), index.contiguous(), out, num_rows,
        centres.shape[1], maps, dim, block_rows=block_rows, block_dim=block_dim,
        **launch_options(rows.device, exact=False),
    )  # fmt: skip
    return out


def _pow2(n: int) -> int:
    return 1 << max(0, int(n) - 1).bit_length()


def _kernels():
    from vqff_ns.kernels import segments_triton

    return segments_triton
