"""Triton kernels of the multiresolution hash-grid encoding (imported only where Triton runs; see hashgrid.py).

One program encodes ``block`` points at one level: the 8 corners' hashes (Instant-NGP's primes, nerfstudio's
corner order), their ``features``-wide table rows gathered and interpolated trilinearly in nerfstudio's order of
operations; the backward scatters ``weight * grad`` of each corner into the table with atomic adds and, where the
positions need it (nerfacto's density field always asks), gives each level's gradient in the positions.

nerfstudio hashes int32 coordinates in int64 and takes the result modulo the power-of-two table size, i.e. its low
bits; the same int64 products keep them (negative coordinates too: two's complement). Corners are named as in
``HashEncoding.pytorch_fwd``: 0 ccc, 1 cfc, 2 ffc, 3 fcc, 4 ccf, 5 cff, 6 fff, 7 fcf (x, y, z; c ceil, f floor).
"""

import triton.language as tl
from triton.language.standard import _sum_combine


def hash_grid_forward_kernel(
    x_ptr,
    table_ptr,
    scalings_ptr,
    out_ptr,
    num_points,
    table_mask,
    table_size,
    num_levels: tl.constexpr,
    features: tl.constexpr,
    block: tl.constexpr,
):
    level = tl.program_id(1)
    points = tl.program_id(0).to(tl.int64) * block + tl.arange(0, block)
    valid = points < num_points
    rows = valid[:, None]
    cols = tl.arange(0, features)[None, :]
    scaling = tl.load(scalings_ptr + level)
    x = tl.load(x_ptr + points * 3 + 0, mask=valid, other=0.0) * scaling
    y = tl.load(x_ptr + points * 3 + 1, mask=valid, other=0.0) * scaling
    z = tl.load(x_ptr + points * 3 + 2, mask=valid, other=0.0) * scaling
    xf, yf, zf = tl.floor(x), tl.floor(y), tl.floor(z)
    ox, oy, oz = (x - xf)[:, None], (y - yf)[:, None], (z - zf)[:, None]
    hxc = tl.ceil(x).to(tl.int32).to(tl.int64)
    hxf = xf.to(tl.int32).to(tl.int64)
    hyc = tl.ceil(y).to(tl.int32).to(tl.int64) * 2654435761
    hyf = yf.to(tl.int32).to(tl.int64) * 2654435761
    hzc = tl.ceil(z).to(tl.int32).to(tl.int64) * 805459861
    hzf = zf.to(tl.int32).to(tl.int64) * 805459861
    base = table_ptr + level.to(tl.int64) * table_size * features + cols
    f0 = tl.load(base + ((hxc ^ hyc ^ hzc) & table_mask)[:, None] * features, mask=rows)
    f3 = tl.load(base + ((hxf ^ hyc ^ hzc) & table_mask)[:, None] * features, mask=rows)
    f03 = f0 * ox + f3 * (1 - ox)
    f1 = tl.load(base + ((hxc ^ hyf ^ hzc) & table_mask)[:, None] * features, mask=rows)
    f2 = tl.load(base + ((hxf ^ hyf ^ hzc) & table_mask)[:, None] * features, mask=rows)
    f12 = f1 * ox + f2 * (1 - ox)
    f5 = tl.load(base + ((hxc ^ hyf ^ hzf) & table_mask)[:, None] * features, mask=rows)
    f6 = tl.load(base + ((hxf ^ hyf ^ hzf) & table_mask)[:, None] * features, mask=rows)
    f56 = f5 * ox + f6 * (1 - ox)
    f4 = tl.load(base + ((hxc ^ hyc ^ hzf) & table_mask)[:, None] * features, mask=rows)
    f7 = tl.load(base + ((hxf ^ hyc ^ hzf) & table_mask)[:, None] * features, mask=rows)
    f47 = f4 * ox + f7 * (1 - ox)
    f0312 = f03 * oy + f12 * (1 - oy)
    f4756 = f47 * oy + f56 * (1 - oy)
    value = f0312 * oz + f4756 * (1 - oz)
    tl.store(out_ptr + points[:, None] * (num_levels * features) + level * features + cols, value, mask=rows)


def hash_grid_backward_kernel(
    x_ptr,
    grad_out_ptr,
    scalings_ptr,
    grad_table_ptr,
    table_ptr,
    grad_x_ptr,
    num_points,
    table_mask,
    table_size,
    num_levels: tl.constexpr,
    features: tl.constexpr,
    block: tl.constexpr,
    table_grad: tl.constexpr,
    position_grad: tl.constexpr,
):
    level = tl.program_id(1)
    points = tl.program_id(0).to(tl.int64) * block + tl.arange(0, block)
    valid = points < num_points
    rows = valid[:, None]
    cols = tl.arange(0, features)[None, :]
    scaling = tl.load(scalings_ptr + level)
    x = tl.load(x_ptr + points * 3 + 0, mask=valid, other=0.0) * scaling
    y = tl.load(x_ptr + points * 3 + 1, mask=valid, other=0.0) * scaling
    z = tl.load(x_ptr + points * 3 + 2, mask=valid, other=0.0) * scaling
    xf, yf, zf = tl.floor(x), tl.floor(y), tl.floor(z)
    ox, oy, oz = (x - xf)[:, None], (y - yf)[:, None], (z - zf)[:, None]
    hxc = tl.ceil(x).to(tl.int32).to(tl.int64)
    hxf = xf.to(tl.int32).to(tl.int64)
    hyc = tl.ceil(y).to(tl.int32).to(tl.int64) * 2654435761
    hyf = yf.to(tl.int32).to(tl.int64) * 2654435761
    hzc = tl.ceil(z).to(tl.int32).to(tl.int64) * 805459861
    hzf = zf.to(tl.int32).to(tl.int64) * 805459861
    grad = tl.load(grad_out_ptr + points[:, None] * (num_levels * features) + level * features + cols, mask=rows)
    i0 = ((hxc ^ hyc ^ hzc) & table_mask)[:, None] * features
    i3 = ((hxf ^ hyc ^ hzc) & table_mask)[:, None] * features
    i1 = ((hxc ^ hyf ^ hzc) & table_mask)[:, None] * features
    i2 = ((hxf ^ hyf ^ hzc) & table_mask)[:, None] * features
    i5 = ((hxc ^ hyf ^ hzf) & table_mask)[:, None] * features
    i6 = ((hxf ^ hyf ^ hzf) & table_mask)[:, None] * features
    i4 = ((hxc ^ hyc ^ hzf) & table_mask)[:, None] * features
    i7 = ((hxf ^ hyc ^ hzf) & table_mask)[:, None] * features
    level_rows = level.to(tl.int64) * table_size * features + cols
    if table_grad:
        g_zc, g_zf = grad * oz, grad * (1 - oz)
        g03, g12 = g_zc * oy, g_zc * (1 - oy)
        g47, g56 = g_zf * oy, g_zf * (1 - oy)
        base = grad_table_ptr + level_rows
        tl.atomic_add(base + i0, g03 * ox, mask=rows)
        tl.atomic_add(base + i3, g03 * (1 - ox), mask=rows)
        tl.atomic_add(base + i1, g12 * ox, mask=rows)
        tl.atomic_add(base + i2, g12 * (1 - ox), mask=rows)
        tl.atomic_add(base + i5, g56 * ox, mask=rows)
        tl.atomic_add(base + i6, g56 * (1 - ox), mask=rows)
        tl.atomic_add(base + i4, g47 * ox, mask=rows)
        tl.atomic_add(base + i7, g47 * (1 - ox), mask=rows)
    if position_grad:
        # d value / d offset along each axis (offset = x * scaling - floor: d/dx = scaling), summed over features
        # against the upstream gradient (tl.reduce: what tl.sum is; it runs in the interpreter too); one row per
        # level in grad_x [L, N, 3], summed over levels by the caller.
        base = table_ptr + level_rows
        f0, f3 = tl.load(base + i0, mask=rows), tl.load(base + i3, mask=rows)
        f1, f2 = tl.load(base + i1, mask=rows), tl.load(base + i2, mask=rows)
        f5, f6 = tl.load(base + i5, mask=rows), tl.load(base + i6, mask=rows)
        f4, f7 = tl.load(base + i4, mask=rows), tl.load(base + i7, mask=rows)
        f03, f12 = f0 * ox + f3 * (1 - ox), f1 * ox + f2 * (1 - ox)
        f47, f56 = f4 * ox + f7 * (1 - ox), f5 * ox + f6 * (1 - ox)
        d_x = oz * (oy * (f0 - f3) + (1 - oy) * (f1 - f2)) + (1 - oz) * (oy * (f4 - f7) + (1 - oy) * (f5 - f6))
        d_y = oz * (f03 - f12) + (1 - oz) * (f47 - f56)
        d_z = (f03 * oy + f12 * (1 - oy)) - (f47 * oy + f56 * (1 - oy))
        out = grad_x_ptr + (level.to(tl.int64) * num_points + points) * 3
        tl.store(out + 0, tl.reduce(grad * d_x, 1, _sum_combine) * scaling, mask=valid)
        tl.store(out + 1, tl.reduce(grad * d_y, 1, _sum_combine) * scaling, mask=valid)
        tl.store(out + 2, tl.reduce(grad * d_z, 1, _sum_combine) * scaling, mask=valid)
