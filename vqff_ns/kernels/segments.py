"""Per-segment sums and per-row gathered dot products over blocks of maps: the superpixel split's two ops on CUDA
(:mod:`vqff_ns.quantize.split`, whose torch code is their reference and the CPU path).

A block is ``rows`` [B, N, D]: B maps of the same N rows (a frame's feature pixels, or the units of its chosen
superpixels). :func:`segment_sums` gives, per map, each segment's (weighted) sum of rows; :func:`gathered_dots` each
row's dot product with its centre ``centres[:, index[n]]``, summed over the B maps. The torch code writes the
gathered and weighted rows out (a [B, N, D] tensor each: the split's cost on a GPU was those passes over memory,
0.088 s of a 240x320 frame's 0.345 s on an H200); the kernels read each row once. Both are deterministic (no
atomics); the kernels add in their own order, so their results differ from torch's in the last bits.
"""

from __future__ import annotations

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


def gathered_dots(
    rows: Float[Tensor, "B N D"], centres: Float[Tensor, "B C D"], index: Int[Tensor, " N"]
) -> Float[Tensor, " N"]:
    """``sum_b rows[b, n] . centres[b, index[n]]`` for every row n, float32, by the Triton kernel (the gathered
    centres never go to memory; on CPU tensors through Triton's interpreter)."""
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
