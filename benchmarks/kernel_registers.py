"""The CLIP composite kernel compiled offline for a GPU architecture, no GPU needed (issue 25): registers, spills and
shared memory per launch configuration, from ``ptxas -v`` on the PTX Triton generates.

Triton compiles for a target without a driver; only the launch needs one. So a kernel's register pressure (spills to
local memory) and its waits for the tensor cores (``wgmma.wait_group``) can be checked on a CPU machine, and against
the Triton release the GPU machines have (install it elsewhere and put it first on ``PYTHONPATH``):

    python benchmarks/kernel_registers.py --output out/kernel_registers.json
    PYTHONPATH=/tmp/triton36 python benchmarks/kernel_registers.py --arch 90

Each row is (column block, rows, warps, stages, hidden layers in the kernel, the scale's bias first, weight tiles
through tensor descriptors): the head (``composite_head``, 3 hidden layers, bias first) and the tail
(``composite_tail``, the last hidden layer) at vqff-lerf's width 256 and 24 samples a ray; then rows with the norms
from the last layer's triangular factor (``factored``: R^T's zero blocks skipped). Each row says how many programs
fit one SM by registers and shared memory (two 4-warp programs a Hopper SM overlap each other's loads and products).
About 5-30 s a row on a laptop CPU.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import tempfile
from pathlib import Path

ROWS = [  # (part, block rows, warps, stages, num_hidden, has_group_bias, weight tiles through tensor descriptors)
    (256, 128, 8, 2, 3, True, False),
    (256, 128, 8, 1, 3, True, False),
    (64, 128, 8, 1, 3, True, False),
    (256, 64, 4, 1, 3, True, False),
    (128, 64, 4, 1, 3, True, False),
    (64, 64, 4, 1, 3, True, False),
    (64, 256, 16, 1, 3, True, False),
    (256, 128, 8, 1, 1, False, False),
    (64, 128, 8, 1, 1, False, False),
    (256, 128, 8, 1, 3, True, True),
    (128, 128, 8, 1, 3, True, True),
    (64, 128, 8, 1, 3, True, True),
    (256, 128, 8, 1, 1, False, True),
    (64, 128, 8, 1, 1, False, True),
]
FACTORED_ROWS = [
    (128, 128, 8, 1, 3, True, False),
    (64, 128, 8, 1, 3, True, False),
    (128, 64, 4, 1, 3, True, False),
    (64, 64, 4, 1, 3, True, False),
    (128, 128, 8, 1, 1, False, False),
]
"""Rows of :data:`ROWS`' form compiled with ``factored`` (the norms from the last layer's triangular factor)."""
SM90_REGISTERS, SM90_SHARED = 65536, 227 * 1024
"""A Hopper SM's register file (32-bit registers) and the shared memory a program may take."""
POINTERS_16 = ("x_ptr", "hidden_t_ptr", "hidden_bias_ptr", "gram_ptr", "gram_bias_ptr")
WEIGHT_POINTERS = ("hidden_t_ptr", "gram_ptr")
POINTERS_32 = ("group_bias_ptr", "weights_ptr", "sums_ptr", "totals_ptr", "peaks_ptr", "bias_sq_ptr")


def compile_row(row: tuple, arch: int, width: int, samples: int, factored: bool = False) -> dict:
    """One row of :data:`ROWS` (or, ``factored``, of :data:`FACTORED_ROWS`) compiled."""
    import triton
    from triton.compiler import ASTSource

    from vqff_ns.kernels import heads_triton

    part, block_rows, warps, stages, num_hidden, group_bias, descriptors = row
    rays_per_block = block_rows // samples
    constants = {
        "width": width,
        "part": part,
        "samples": samples,
        "num_hidden": num_hidden,
        "rays_per_block": rays_per_block,
        "block_rays": max(16, 1 << (rays_per_block - 1).bit_length()),
        "block_rows": block_rows,
        "has_group_bias": group_bias,
        "has_peaks": False,
        "weight_descriptors": descriptors,
        "factored": factored,
    }
    signature = {name: "*fp16" for name in POINTERS_16} | {name: "*fp32" for name in POINTERS_32}
    if descriptors:  # [part, part] tiles of the weight matrices (the launcher's TensorDescriptors)
        signature |= {name: f"tensordesc<fp16[{part},{part}]>" for name in WEIGHT_POINTERS}
    signature |= {"num_rays": "i32", "group_stride": "i64"} | {name: "constexpr" for name in constants}
    # As a launch specializes them: torch's allocations are 16-byte aligned and the row counts multiples of 16 here.
    # Without this hint the compiler cannot use asynchronous copies, so it does not pipeline the layer loop and the
    # shared memory comes out 197 kB where the launch on an H200 asked 328 kB (session 15).
    kernel_fn = triton.jit(heads_triton.composite_kernel)
    pointers = [name for name in POINTERS_16 + POINTERS_32 if not (descriptors and name in WEIGHT_POINTERS)]
    divisible = (*pointers, "num_rays", "group_stride")
    attrs = {(kernel_fn.arg_names.index(name),): [["tt.divisibility", 16]] for name in divisible}
    source = ASTSource(fn=kernel_fn, signature=signature, constexprs=constants, attrs=attrs)
    entry = {"part": part, "rows": block_rows, "warps": warps, "stages": stages, "num_hidden": num_hidden}
    entry["weight_descriptors"] = descriptors
    entry["group_bias"] = group_bias
    entry["factored"] = factored
    return entry | _compiled_report(source, arch, warps, stages)


def _compiled_report(source, arch: int, warps: int, stages: int) -> dict:
    """Registers, spills, shared memory, tensor-core instructions and waits, asynchronous copies of ``source``
    compiled for ``arch`` (or the error)."""
    import triton
    from triton.backends.compiler import GPUTarget

    try:
        kernel = triton.compile(
            source, target=GPUTarget("cuda", arch, 32), options={"num_warps": warps, "num_stages": stages}
        )
    except Exception as error:  # e.g. ptxas: too few registers a thread for an instruction at 16 warps
        fatal = [line for line in str(error).splitlines() if "fatal" in line]
        return {"error": f"{type(error).__name__}: {(fatal or [str(error)[:200]])[0]}"}
    ptx = kernel.asm["ptx"]
    ptxas = Path(triton.__file__).parent / "backends" / "nvidia" / "bin" / "ptxas"
    suffix = "a" if arch >= 90 else ""
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "k.ptx").write_text(ptx)
        info = subprocess.run(
            [str(ptxas), "-v", f"--gpu-name=sm_{arch}{suffix}", f"{tmp}/k.ptx", "-o", f"{tmp}/k.o"],
            capture_output=True,
            text=True,
            check=True,
        ).stderr
    spills = re.search(r"(\d+) bytes spill stores, (\d+) bytes spill loads", info)
    registers = re.search(r"Used (\d+) registers", info)
    per_warp = -(-int(registers.group(1)) * 32 // 256) * 256 if registers else None  # allocated per warp, by 256
    return {
        "registers": int(registers.group(1)) if registers else None,
        "programs_per_sm": None
        if per_warp is None
        else min(SM90_REGISTERS // (per_warp * warps), SM90_SHARED // max(kernel.metadata.shared, 1)),
        "spill_store_bytes": int(spills.group(1)) if spills else None,
        "spill_load_bytes": int(spills.group(2)) if spills else None,
        "shared_bytes": kernel.metadata.shared,
        "wgmma": ptx.count("wgmma.mma_async"),
        "wgmma_waits": ptx.count("wgmma.wait_group"),
        "async_copies": ptx.count("cp.async"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--arch", type=int, default=90, help="compute capability x 10 (90: H100/H200)")
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--samples", type=int, default=24)
    parser.add_argument("--output", type=Path, default=None)
    args = parser.parse_args()
    import triton

    report = {"triton": triton.__version__, "arch": args.arch, "rows": []}
    for row in ROWS:
        report["rows"].append(compile_row(row, args.arch, args.width, args.samples))
        print(json.dumps(report["rows"][-1]), flush=True)
    for row in FACTORED_ROWS:
        report["rows"].append(compile_row(row, args.arch, args.width, args.samples, factored=True))
        print(json.dumps(report["rows"][-1]), flush=True)
    if args.output is not None:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
