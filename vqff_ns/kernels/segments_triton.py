"""Triton kernels of the superpixel split's per-segment sums and per-unit dot products (imported only where Triton
runs; see segments.py).

``segment_sums_kernel``: program (segment, map, column block): the (weighted) sum of the segment's rows, read in
segment order through ``order`` (no atomics: the same bits every run). ``gathered_dots_kernel``: program (block of
rows): each row's dot product with its centre ``centres[index[u]]``, summed over every map of the block, without the
gathered centres going to memory.
"""

import triton.language as tl
from triton.language.standard import _sum_combine


def segment_sums_kernel(
    rows_ptr,
    weights_ptr,
    order_ptr,
    offsets_ptr,
    out_ptr,
    num_rows,
    num_segments,
    dim,
    has_weights: tl.constexpr,
    block_rows: tl.constexpr,
    block_dim: tl.constexpr,
):
    segment = tl.program_id(0)
    block_map = tl.program_id(1).to(tl.int64)
    cols = tl.program_id(2) * block_dim + tl.arange(0, block_dim)
    in_dim = cols < dim
    start = tl.load(offsets_ptr + segment)
    end = tl.load(offsets_ptr + segment + 1)
    acc = tl.full((block_rows, block_dim), 0.0, tl.float32)
    for first in range(start, end, block_rows):
        j = first + tl.arange(0, block_rows)
        in_run = j < end
        row = tl.load(order_ptr + j, mask=in_run, other=0)
        x = tl.load(rows_ptr + (block_map * num_rows + row)[:, None] * dim + cols[None, :],
                    mask=in_run[:, None] & in_dim[None, :], other=0.0)  # fmt: skip
        if has_weights:
            x = x * tl.load(weights_ptr + row, mask=in_run, other=0.0)[:, None]
        acc += x
    out = (block_map * num_segments + segment) * dim + cols
    tl.store(out_ptr + out, tl.reduce(acc, 0, _sum_combine), mask=in_dim)


def gathered_dots_kernel(
    rows_ptr,
    centres_ptr,
    index_ptr,
    out_ptr,
    num_rows,
    num_centres,
    maps,
    dim,
    block_rows: tl.constexpr,
    block_dim: tl.constexpr,
):
    row = tl.program_id(0).to(tl.int64) * block_rows + tl.arange(0, block_rows)
    valid = row < num_rows
    centre = tl.load(index_ptr + row, mask=valid, other=0)
    acc = tl.full((block_rows, block_dim), 0.0, tl.float32)
    for m in range(maps):
        for first in range(0, dim, block_dim):
            cols = first + tl.arange(0, block_dim)
            mask = valid[:, None] & (cols < dim)[None, :]
            x = tl.load(rows_ptr + (m * num_rows + row)[:, None] * dim + cols[None, :], mask=mask, other=0.0)
            c = tl.load(centres_ptr + (m * num_centres + centre)[:, None] * dim + cols[None, :], mask=mask, other=0.0)
            acc += x * c
    tl.store(out_ptr + row, tl.reduce(acc, 1, _sum_combine), mask=valid)
