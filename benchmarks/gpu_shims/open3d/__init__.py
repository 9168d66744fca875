"""Stand-in for ``open3d`` on the GPU machine only, which has no open3d (its wheel is far larger than what travels
there). nerfstudio's dataparser imports open3d for one call, ``o3d.io.read_point_cloud(path)`` of the seed point
cloud; this module answers that call for ASCII PLY files with float x, y, z and uchar red, green, blue vertices (what
``vqff_ns.synthetic.pipeline.write_seed_points`` writes). ``benchmarks/gpu_session.sh`` puts it on ``PYTHONPATH``
only when ``import open3d`` fails. Not part of the package: users have the real open3d through nerfstudio."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np


def _read_point_cloud(path: str) -> SimpleNamespace:
    with open(path, "rb") as f:
        header = []
        while True:
            line = f.readline().decode("ascii").strip()
            if not line:
                raise ValueError(f"{path}: PLY header has no end_header")
            header.append(line)
            if line == "end_header":
                break
        if header[0] != "ply" or "format ascii 1.0" not in header:
            raise ValueError(f"{path}: the open3d stand-in reads ASCII PLY only (header: {header[:2]})")
        counts = [int(h.split()[2]) for h in header if h.startswith("element vertex")]
        if not counts:
            raise ValueError(f"{path}: PLY header has no 'element vertex' line")
        count = counts[0]
        names = [h.split()[2] for h in header if h.startswith("property")]
        table = np.loadtxt(f, dtype=np.float64, max_rows=count, ndmin=2) if count else np.zeros((0, len(names)))
    columns = {name: table[:, i] for i, name in enumerate(names)}
    points = np.stack([columns[c] for c in ("x", "y", "z")], axis=-1)
    if all(c in columns for c in ("red", "green", "blue")):
        colors = np.stack([columns[c] for c in ("red", "green", "blue")], axis=-1) / 255.0
    else:
        colors = np.zeros_like(points)
    return SimpleNamespace(points=points, colors=colors)


io = SimpleNamespace(read_point_cloud=_read_point_cloud)
