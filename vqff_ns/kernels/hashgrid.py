"""Multiresolution hash-grid encoding (Instant-NGP, as nerfstudio's torch ``HashEncoding``): Triton and reference.

:func:`hash_grid_encode` is the op: positions in [0, 1]^3 and a table of ``num_levels`` stacked hash tables give
each point's trilinearly interpolated features at every level, with the table's gradient in backward. It equals
nerfstudio's ``HashEncoding.pytorch_fwd`` (same hash, corner order and interpolation; :func:`hash_grid_reference`
is that computation in plain torch) up to float rounding, so runs trained with either load and render the same.

The Triton backward adds each point's ``weight * grad`` into the table with float atomics, whose order is not
fixed: gradients differ between runs in the last bits. The positions' gradient (nerfacto's density field makes its
sample positions require one, for normals) comes from the same kernel, per level, summed in a fixed order. Under
``torch.use_deterministic_algorithms(True)`` the op takes the reference path instead.
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor

from vqff_ns.errors import InputError
from vqff_ns.kernels.launch import KernelBackend, compiled, launch_options, use_triton


def _block(device: torch.device) -> int:
    """Points per Triton program (one level each): 128 on CUDA; large blocks in the interpreter, whose cost is per
    operation."""
    return 128 if device.type == "cuda" else 4096


def hash_grid_reference(
    positions: Float[Tensor, "N 3"], table: Float[Tensor, "LT F"], scalings: Float[Tensor, " L"], table_size: int
) -> Float[Tensor, "N LF"]:
    """nerfstudio's torch hash-grid encoding: per level, the 8 corners of the cell around ``positions * scaling``
    (floor and ceil), hashed into that level's ``table_size`` rows, interpolated trilinearly."""
    num_levels = scalings.shape[0]
    scaled = positions[:, None, :] * scalings.to(positions)[:, None]  # [N, L, 3]
    ceil, floor = torch.ceil(scaled).to(torch.int32), torch.floor(scaled).to(torch.int32)
    offset = scaled - floor
    primes = torch.tensor([1, 2654435761, 805459861], device=positions.device)
    level_rows = torch.arange(num_levels, device=positions.device) * table_size

    def corner(cx: bool, cy: bool, cz: bool) -> Tensor:
        coords = torch.stack([(ceil if c else floor)[..., i] for i, c in enumerate((cx, cy, cz))], dim=-1) * primes
        hashed = torch.bitwise_xor(torch.bitwise_xor(coords[..., 0], coords[..., 1]), coords[..., 2])
        return table[hashed % table_size + level_rows]  # [N, L, F]

    ox, oy, oz = offset[..., 0:1], offset[..., 1:2], offset[..., 2:3]
    f03 = corner(True, True, True) * ox + corner(False, True, True) * (1 - ox)
    f12 = corner(True, False, True) * ox + corner(False, False, True) * (1 - ox)
    f56 = corner(True, False, False) * ox + corner(False, False, False) * (1 - ox)
    f47 = corner(True, True, False) * ox + corner(False, True, False) * (1 - ox)
    f0312 = f03 * oy + f12 * (1 - oy)
    f4756 = f47 * oy + f56 * (1 - oy)
    return (f0312 * oz + f4756 * (1 - oz)).flatten(start_dim=-2)


class _HashGridEncode(torch.autograd.Function):
    @staticmethod
    def forward(ctx, positions: Tensor, table: Tensor, scalings: Tensor, table_size: int) -> Tensor:
        from vqff_ns.kernels import hashgrid_triton

        num_points, num_levels, features = positions.shape[0], scalings.shape[0], table.shape[1]
        out = positions.new_empty(num_points, num_levels * features, dtype=table.dtype)
        if num_points:
            kernel = compiled(hashgrid_triton.hash_grid_forward_kernel, positions.device)
            block = _block(positions.device)
            kernel[(-(-num_points // block), num_levels)](
                positions, table, scalings, out, num_points, table_size - 1, table_size,
                num_levels=num_levels, features=features, block=block, **launch_options(positions.device),
            )  # fmt: skip
        ctx.save_for_backward(positions, scalings, table)
        ctx.table_size = table_size
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        from vqff_ns.kernels import hashgrid_triton

        if torch.is_grad_enabled():  # a backward with create_graph=True: the kernel's gradients are not differentiable
            raise InputError(
                "the Triton hash grid has no second derivative (a gradient taken with create_graph=True); use the "
                "torch kernel backend (kernel_backend='torch') for losses on its gradients"
            )

        positions, scalings, table = ctx.saved_tensors
        num_points, num_levels, features = positions.shape[0], scalings.shape[0], table.shape[1]
        table_grad, position_grad = ctx.needs_input_grad[1], ctx.needs_input_grad[0]
        grad_table = torch.zeros_like(table) if table_grad else None
        grad_levels = positions.new_empty(num_levels, num_points, 3) if position_grad else None
        if num_points and (table_grad or position_grad):
            kernel = compiled(hashgrid_triton.hash_grid_backward_kernel, positions.device)
            block = _block(positions.device)
            kernel[(-(-num_points // block), num_levels)](
                positions, grad_out.contiguous(), scalings, grad_table if table_grad else table, table,
                grad_levels if position_grad else positions, num_points, ctx.table_size - 1, ctx.table_size,
                num_levels=num_levels, features=features, block=block, table_grad=table_grad,
                position_grad=position_grad, **launch_options(positions.device),
            )  # fmt: skip
        grad_positions = grad_levels.sum(dim=0) if position_grad else None
        return grad_positions, grad_table, None, None


def hash_grid_encode(
    positions: Float[Tensor, "N 3"],
    table: Float[Tensor, "LT F"],
    scalings: Float[Tensor, " L"],
    table_size: int,
    backend: KernelBackend = "auto",
) -> Float[Tensor, "N LF"]:
    """Hash-grid features of ``positions`` (in [0, 1]^3; nerfstudio's ``HashEncoding`` layout).

    Args:
        positions: [N, 3] float32 points.
        table: [L * table_size, F] float32 stacked per-level tables (``HashEncoding.hash_table``); F a power of two.
        scalings: [L] per-level grid resolutions (``HashEncoding.scalings``: floor(min_res * growth^level)).
        table_size: rows per level, a power of two (``2 ** log2_hashmap_size``).
        backend: auto (Triton on CUDA, the reference elsewhere), triton (on CPU through Triton's interpreter) or
            torch (:func:`hash_grid_reference`).

    Returns:
        [N, L * F] features, level-major as nerfstudio's; differentiable in ``table`` and ``positions`` (Triton:
        once, a second derivative raises InputError; the reference, taken when deterministic algorithms are on: to
        any order).
    """
    if positions.ndim != 2 or positions.shape[-1] != 3:
        raise InputError(f"positions must be [N, 3], got {list(positions.shape)}")
    num_levels = scalings.shape[0] if scalings.ndim == 1 else -1
    if num_levels < 1 or table.ndim != 2 or table.shape[0] != num_levels * table_size:
        raise InputError(
            f"table must be [levels * table_size, F] = [{max(num_levels, 0)} * {table_size}, F] for scalings of shape "
            f"{list(scalings.shape)}, got {list(table.shape)}"
        )
    if table_size < 1 or table_size & (table_size - 1):
        raise InputError(f"table_size must be a power of two, got {table_size}")
    if not use_triton(backend, positions.device) or torch.are_deterministic_algorithms_enabled():
        return hash_grid_reference(positions, table, scalings, table_size)
    features = table.shape[1]
    if features & (features - 1) or positions.dtype != torch.float32 or table.dtype != torch.float32:
        raise InputError(
            f"the Triton hash grid takes float32 positions and tables with a power-of-two feature width, got "
            f"{positions.dtype}, {table.dtype} and width {features}; use the torch backend"
        )
    if positions.device != table.device:
        raise InputError(f"positions are on {positions.device} but the table is on {table.device}")
    scalings = scalings.to(device=positions.device, dtype=torch.float32).contiguous()
    return _HashGridEncode.apply(positions.contiguous(), table.contiguous(), scalings, int(table_size))
