"""Triton kernels of the CLIP head's export render (imported only where Triton runs; see heads.py).

``gram_quadratic_form_kernel``: per block of rows of the last hidden activations ``h``, ``h . (G h + g)``,
accumulated in float32 on the tensor cores, without writing ``G h`` out. ``composite_kernel``: per block of whole
rays and per scale, the hidden layers (none, the last, or all of them after the first layer's products), those norms
and each ray's weighted sum, with every activation kept in registers.
"""

import triton.language as tl
from triton.language.standard import _elementwise_max, _sum_combine


def gram_quadratic_form_kernel(
    x_ptr,
    gram_ptr,
    bias_ptr,
    out_ptr,
    num_rows,
    width: tl.constexpr,
    block_rows: tl.constexpr,
    block_k: tl.constexpr,
):
    rows = tl.program_id(0).to(tl.int64) * block_rows + tl.arange(0, block_rows)
    valid = rows < num_rows
    cols = tl.arange(0, width)
    acc = tl.full((block_rows, width), 0.0, tl.float32)
    for k0 in range(0, width, block_k):
        ks = k0 + tl.arange(0, block_k)
        a = tl.load(x_ptr + rows[:, None] * width + ks[None, :], mask=valid[:, None], other=0.0)
        b = tl.load(gram_ptr + ks[:, None] * width + cols[None, :])
        acc = tl.dot(a, b, acc)
    acc += tl.load(bias_ptr + cols).to(tl.float32)[None, :]
    x = tl.load(x_ptr + rows[:, None] * width + cols[None, :], mask=valid[:, None], other=0.0).to(tl.float32)
    # tl.reduce with the standard sum (what tl.sum is) runs compiled and in the interpreter alike.
    tl.store(out_ptr + rows, tl.reduce(acc * x, 1, _sum_combine), mask=valid)


def composite_kernel(
    x_ptr,
    group_bias_ptr,
    hidden_t_ptr,
    hidden_bias_ptr,
    gram_ptr,
    gram_bias_ptr,
    weights_ptr,
    sums_ptr,
    totals_ptr,
    peaks_ptr,
    bias_sq_ptr,
    num_rays,
    group_stride,
    width: tl.constexpr,
    part: tl.constexpr,
    samples: tl.constexpr,
    num_hidden: tl.constexpr,
    rays_per_block: tl.constexpr,
    block_rays: tl.constexpr,
    block_rows: tl.constexpr,
    has_group_bias: tl.constexpr,
    has_peaks: tl.constexpr,
    weight_descriptors: tl.constexpr = False,
    factored: tl.constexpr = False,
):
    """Program (ray block, group): ``rays_per_block`` whole rays (``samples`` rows each) of the group's activations
    ``x`` (at ``x_ptr + group * group_stride``; 0: the groups share them), with ``has_group_bias`` the group's bias
    and a ReLU first, then ``num_hidden`` hidden layers ``relu(h W^T + b)``, each row's norm
    ``sqrt(h . (G h + g) + |c|^2)``, ``a = w / norm`` divided by its largest entry per ray, and per ray
    ``sum_k a_k h_k`` and ``sum_k a_k`` (float32; with ``has_peaks`` each ray's largest ``w / norm``).

    Every activation stays in registers, as a tuple of ``width / part`` column blocks: a layer is (width / part)^2
    products of [rows, part] x [part, part] tiles, so with ``part < width`` no [width, width] matrix is held in
    registers (at width 256, a whole one is 64 registers a thread beside the accumulator's 128).

    With ``factored`` the norms come from the last layer's triangular factor instead: ``gram`` is ``R^T`` (lower
    triangular, ``W = Q R``), ``gram_bias`` ``d = Q^T c`` and ``bias_sq`` ``|c|^2 - |d|^2``, each row's
    ``|o|^2 = |h R^T + d|^2 + |c|^2 - |d|^2`` (a sum of squares), and the (parts - 1) parts / 2 blocks of ``R^T``
    above its diagonal, zero, are not multiplied.

    With ``weight_descriptors`` the hidden layers' stacked ``W^T`` [num_hidden H, H] and ``G`` [H, H] come as tensor
    descriptors of [part, part] blocks (the launcher's ``TensorDescriptor``s): the tensor memory accelerator loads
    their tiles straight into shared memory (Hopper and newer) instead of through registers."""
    group = tl.program_id(1).to(tl.int64)
    first_ray = tl.program_id(0).to(tl.int64) * rays_per_block
    local = tl.arange(0, block_rows)
    ray_of_row = local // samples
    ray = first_ray + ray_of_row
    valid = (local < rays_per_block * samples) & (ray < num_rays)
    rows = first_ray * samples + local
    cols = tl.arange(0, part)
    parts: tl.constexpr = width // part
    dtype = x_ptr.dtype.element_ty
    h = ()
    for i in tl.static_range(parts):
        x = tl.load(x_ptr + group * group_stride + rows[:, None] * width + i * part + cols[None, :],
                    mask=valid[:, None], other=0.0)  # fmt: skip
        if has_group_bias:
            x = x.to(tl.float32) + tl.load(group_bias_ptr + group * width + i * part + cols).to(tl.float32)[None, :]
            x = tl.maximum(x, 0.0).to(dtype)
        h = h + (x,)
    blocks = cols[:, None] * width + cols[None, :]  # one [part, part] tile of a [width, width] matrix
    for layer in range(num_hidden):  # a loop, not unrolled: the compiler keeps fewer tiles live
        out = ()
        for j in tl.static_range(parts):
            for i in tl.static_range(parts):
                row = layer * width + i * part  # the tile's first row in the stacked [num_hidden H, H]
                if weight_descriptors:
                    tile = hidden_t_ptr.load([row, j * part])
                else:
                    tile = tl.load(hidden_t_ptr + row * width + j * part + blocks)
                if i == 0:
                    a = tl.dot(h[0], tile)
                else:
                    a = tl.dot(h[i], tile, a)
            a += tl.load(hidden_bias_ptr + layer * width + j * part + cols).to(tl.float32)[None, :]
            out = out + (tl.maximum(a, 0.0).to(dtype),)
        h = out
    squared = tl.full((block_rows,), 0.0, tl.float32)
    for j in tl.static_range(parts):  # each column block of G h (R h) goes into the norms at once (is not held)
        for i in tl.static_range(j * factored, parts):  # factored: R^T's blocks above the diagonal are zero
            if weight_descriptors:
                tile = gram_ptr.load([i * part, j * part])
            else:
                tile = tl.load(gram_ptr + i * part * width + j * part + blocks)
            if i == j * factored:
                gh = tl.dot(h[i], tile)
            else:
                gh = tl.dot(h[i], tile, gh)
        gh += tl.load(gram_bias_ptr + j * part + cols).to(tl.float32)[None, :]
        if factored:
            squared += tl.reduce(gh * gh, 1, _sum_combine)
        else:
            squared += tl.reduce(gh * h[j].to(tl.float32), 1, _sum_combine)
    norms = tl.sqrt(tl.maximum(squared + tl.load(bias_sq_ptr), 1e-24))
    sample = local - ray_of_row * samples
    w = tl.load(weights_ptr + ray * samples + sample, mask=valid, other=0.0).to(tl.float32)
    a = tl.where(valid, w / norms, 0.0)
    # Each ray's weights as a row of A [rays, rows] (zero elsewhere), divided by the row's largest: the weighted sums
    # are products A h on the tensor cores, in h's dtype with float32 accumulation (the torch route's bmm).
    ray_ids = tl.arange(0, block_rays)
    mine = tl.where(ray_of_row[None, :] == ray_ids[:, None], a[None, :], 0.0)
    peak = tl.reduce(mine, 1, _elementwise_max)
    mine = mine / tl.maximum(peak, 1e-30)[:, None]
    mine_h = mine.to(dtype)
    out_ray = first_ray + ray_ids
    keep = (ray_ids < rays_per_block) & (out_ray < num_rays)
    out = group * num_rays + out_ray
    for i in tl.static_range(parts):
        sums = tl.dot(mine_h, h[i])
        tl.store(sums_ptr + out[:, None] * width + i * part + cols[None, :], sums, mask=keep[:, None])
    tl.store(totals_ptr + out, tl.reduce(mine, 1, _sum_combine), mask=keep)
    if has_peaks:
        tl.store(peaks_ptr + out, peak, mask=keep)
