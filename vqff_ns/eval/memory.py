"""Memory per frame (paper Table 4) and bits per index (the paper's "bits/dim", Sec. 5 "Performance").

The paper stores a dense index map per (frame, scale); our files store one superpixel label map per frame (shared by
every scale and feature set) plus a table superpixel -> code per (frame, scale). "Indices" here are tables + label
map + superpixel counts, so the columns compare like for like with the paper's "Codebook Indices". A file with
several feature sets shares the label maps, so each set's "combined" counts them once and the file total once.
"""

from __future__ import annotations

import math
from typing import Any

MB = 1e6
"""The paper's MB (decimal)."""


def memory_table(vqff) -> dict[str, Any]:
    """MB per frame of each feature set of a :class:`vqff_ns.vqff.VQFeatureField`, and of the whole file.

    Per set: ``codebook_mb`` (float16 codes), ``tables_mb``, ``shared_mb`` (label map + counts), ``indices_mb`` =
    tables + shared, ``combined_mb`` = codebook + indices, ``codebook_size`` (all scales), ``index_bits_per_scale``
    (log2 of the largest per-scale codebook: bits one table entry needs), ``index_bits_total`` (log2 of the whole
    codebook), and the same maps uncompressed (float32) and in the paper's layout (dense int32 index maps +
    float32 codebook) for scale.
    """
    report = vqff.memory_report()
    n = max(1, report["num_frames"])
    shared = (report["label_bytes"] + report["count_bytes"]) / n / MB
    sets = {}
    for name, s in report["feature_sets"].items():
        codebook = s["codebook_bytes"] / n / MB
        tables = s["table_bytes"] / n / MB
        sets[name] = {
            "num_scales": s["num_scales"],
            "dim": s["dim"],
            "codebook_size": s["codebook_size"],
            "codebook_mb": codebook,
            "tables_mb": tables,
            "shared_mb": shared,
            "indices_mb": tables + shared,
            "combined_mb": codebook + tables + shared,
            "index_bits_per_scale": s["index_bits"],
            "index_bits_total": math.log2(max(2, s["codebook_size"])),
            "uncompressed_float32_mb": s["uncompressed_float32_bytes"] / n / MB,
            "paper_layout_mb": s["dense_int32_index_maps_plus_float32_codebook_bytes"] / n / MB,
        }
    return {
        "num_frames": report["num_frames"],
        "image_size": report["image_size"],
        "total_mb_per_frame": report["bytes_per_frame"] / MB,
        "sets": sets,
    }
