"""The evaluation report: JSON, and a Markdown summary that puts each of our numbers next to the paper's.

The paper's numbers are a data table (:data:`PAPER`), each entry with the table or section it comes from (labels
are those of the paper's LaTeX source, numbers in brackets the order of the tables in it). Localization and the
local-quantization ablation are figures in the paper (curves, no printed numbers): the report quotes their
findings instead.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from vqff_ns.io import write_atomic

PAPER: dict[str, dict[str, Any]] = {
    "fidelity": {
        "source": "Table 2 (tab:lerf_comparison), Sec. 5 'Global Quantization': mean cosine of quantized vs "
        "original feature maps over all scales, views at stride N/20, 14 LERF scenes",
        "rows": {
            "LERF (Clip)": {"reference": 0.941, "vqff": 0.995},
            "LERF (Dino)": {"reference": 0.896, "vqff": 0.977},
            "LangSplat (Clip)": {"reference": 0.556, "vqff": 0.902},
        },
    },
    "memory_mb_per_frame": {
        "source": "Table 4 (tab:memory_usage): memory footprint, MB per frame",
        "rows": {
            "LERF (Clip)": {"codebook_mb": 2.891, "indices_mb": 5.251, "combined_mb": 8.142},
            "LERF (Dino)": {"codebook_mb": 0.072, "indices_mb": 0.175, "combined_mb": 0.247},
            "LangSplat (Clip)": {"codebook_mb": 0.288, "indices_mb": 0.514, "combined_mb": 0.802},
        },
    },
    "bits_per_dim": {
        "source": "Sec. 5 'Performance' (text): codebook bits/dim",
        "rows": {"LERF (Clip)": 17.62, "LERF (Dino)": 17.95, "LangSplat (Clip)": 13.21},
    },
    "quantize_seconds_per_frame": {
        "source": "Table 3 (tab:render_time): per-frame quantization time (rendering included), seconds",
        "rows": {"LERF": 6.748, "LangSplat": 0.567},
    },
    "quantize_seconds_per_scene": {
        "source": "Sec. 5 'Performance' (text): average time to quantize a scene (LERF 6m45s, LangSplat 34s)",
        "rows": {"LERF": 405.0, "LangSplat": 34.0},
    },
    "ablation": {
        "source": "Sec. 5 'Local Quantization', Fig. 5 (fig:feature_quant_metrics) and supplement Sec. C-D figures",
        "patch_sizes": [2, 4, 8, 12, 16, 20, 24, 32],
        "n_superpixels": [8192, 4096, 2048, 1024, 512, 256, 128, 64],
        "views_per_sequence": 20,
        "finding": "superpixel and patch quantization give about the same cosine; superpixels give clearly lower "
        "LPIPS of PCA visualizations (LERF CLIP, LERF DINO); for LangSplat superpixels are slightly better in "
        "cosine too. Figures only, no printed numbers.",
    },
    "localization": {
        "source": "Sec. 5 'Object Detection', Fig. 7 (fig:object_detection_metrics): precision-recall on the "
        "LERF object localization annotations, LERF's max-relevancy measure",
        "finding": "the VQ-FF slightly exceeds querying LERF's rendered field in precision at a fixed recall "
        "(denoising) and is on par with LangSplat. Curves only, no printed numbers.",
    },
}

PAPER_METHODS = ("LERF", "LangSplat")


def paper_method(vqff_metadata: dict[str, Any], synthetic: bool) -> tuple[str | None, str]:
    """Which of the paper's renderers a file corresponds to, and why: the exporting model's class (``method`` in
    the file's metadata), or LERF for the synthetic scene (a LERF-like multi-scale CLIP field)."""
    if synthetic:
        return "LERF", "synthetic scene: ground-truth multi-scale CLIP-like maps, compared with the paper's LERF rows"
    method = str(vqff_metadata.get("method", ""))
    if "langsplat" in method.lower():
        return "LangSplat", f"exported from {method}"
    if "lerf" in method.lower():
        return "LERF", f"exported from {method}"
    return None, f"source model {method or 'unknown'}: no matching row in the paper"


def paper_row(method: str | None, set_name: str) -> str | None:
    """The paper's table row for a feature set of a method: '<method> (Dino)' for DINO sets, else '(Clip)'."""
    if method is None:
        return None
    row = f"{method} ({'Dino' if 'dino' in set_name.lower() else 'Clip'})"
    return row if row in PAPER["fidelity"]["rows"] else None


def write_json(path: Path, report: dict[str, Any]) -> Path:
    write_atomic(Path(path), json.dumps(report, indent=2, default=_json_default).encode())
    return Path(path)


def _json_default(value: Any) -> Any:
    import numpy as np

    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON serializable")


def _f(value: Any, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, int | float):
        return f"{value:.{digits}f}"
    return str(value)


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return lines


def markdown(report: dict[str, Any]) -> str:
    """The Markdown summary of a report made by :func:`vqff_ns.eval.run.run_eval`."""
    out: list[str] = [f"# ns-vqff eval: {report['input']['description']}", ""]
    out += [
        f"- VQ-FF: `{report['input'].get('vqff')}`; original maps: {report['input']['originals']}",
        f"- machine: {report['machine']['summary']}; command: `{report['command']}`",
        f"- views: {len(report['views'])} of {report['num_frames']} frames at stride "
        f"{report['view_stride']} (the paper's N/20)",
        f"- paper rows: {report['paper_method']['reason']}",
        "",
    ]
    method = report["paper_method"]["name"]

    out += ["## Feature-map fidelity (mean cosine, decoded vs original)", ""]
    out += [f"Paper: {PAPER['fidelity']['source']}.", ""]
    rows = []
    for name, fid in report["fidelity"].items():
        prow = paper_row(method, name)
        paper = PAPER["fidelity"]["rows"].get(prow or "", {})
        rows.append(
            [
                name,
                str(len(fid["vqff_per_scale"])),
                _f(fid["reference"]),
                f"**{_f(fid['vqff'])}**",
                prow or "-",
                _f(paper.get("reference")),
                _f(paper.get("vqff")),
            ]
        )
    out += _table(
        [
            "feature set",
            "scales",
            "reference (ours)",
            "VQ-FF (ours)",
            "paper row",
            "reference (paper)",
            "VQ-FF (paper)",
        ],
        rows,
    )
    for name, fid in report["fidelity"].items():
        per = fid["vqff_per_scale"]
        ref = fid["reference_per_scale"]
        out += [
            "",
            f"Per scale, `{name}` (scale index: VQ-FF / reference): "
            + ", ".join(f"{m}: {a:.3f} / {b:.3f}" for m, (a, b) in enumerate(zip(per, ref, strict=True))),
        ]
    sweep = report.get("codebook_sweep") or {}
    if any(sweep.values()):
        out += [
            "",
            "Fidelity vs codebook size (re-quantized at other alpha; codes per map = codebook per scale / N):",
            "",
        ]
        rows = [
            [name, _f(p["alpha"], 3), _f(p["codes_per_map"], 1), _f(p["cosine"])]
            for name, points in sweep.items()
            for p in points
        ]
        out += _table(["feature set", "alpha", "codes per map", "VQ-FF cosine"], rows)

    out += [
        "",
        "## Memory per frame (MB)",
        "",
        f"Paper: {PAPER['memory_mb_per_frame']['source']}; bits/dim: {PAPER['bits_per_dim']['source']}.",
        "",
    ]
    rows = []
    mem = report["memory"]
    for name, m in mem["sets"].items():
        prow = paper_row(method, name)
        paper = PAPER["memory_mb_per_frame"]["rows"].get(prow or "", {})
        bits = PAPER["bits_per_dim"]["rows"].get(prow or "")
        rows.append(
            [
                name,
                f"{_f(m['codebook_mb'])} / {_f(paper.get('codebook_mb'))}",
                f"{_f(m['indices_mb'])} / {_f(paper.get('indices_mb'))}",
                f"**{_f(m['combined_mb'])}** / {_f(paper.get('combined_mb'))}",
                f"{_f(m['index_bits_per_scale'], 2)}, {_f(m['index_bits_total'], 2)} / {_f(bits, 2)}",
                f"{m['codebook_size']:,}",
                _f(m["uncompressed_float32_mb"], 1),
            ]
        )
    out += _table(
        [
            "feature set",
            "codebook (ours / paper)",
            "indices (ours / paper)",
            "combined (ours / paper)",
            "bits: per scale, all scales (ours) / paper",
            "codes",
            "uncompressed float32",
        ],
        rows,
    )
    out += [
        "",
        f"File total {mem['total_mb_per_frame']:.3f} MB per frame. Our indices = tables + label map + superpixel "
        "counts (one label map per frame, shared by all scales and sets; the paper stores dense index maps). "
        "The paper does not define bits/dim; ours are log2 of the largest per-scale codebook (bits a table entry "
        "needs) and log2 of the whole codebook.",
    ]

    out += ["", "## Timings", ""]
    t = report["timings"]
    rows = []
    if t.get("quantize_seconds_per_frame") is not None:
        paper_frame = PAPER["quantize_seconds_per_frame"]["rows"].get(method or "")
        paper_scene = PAPER["quantize_seconds_per_scene"]["rows"].get(method or "")
        rows.append(["quantization, s per frame", _f(t["quantize_seconds_per_frame"], 4), _f(paper_frame, 3)])
        rows.append(["quantization, s per scene", _f(t["quantize_seconds"], 2), _f(paper_scene, 0)])
        for stage, seconds in t.get("quantize_stages_seconds", {}).items():
            rows.append([f"- {stage}, s per frame", _f(seconds / report["num_frames"], 4), "-"])
    if t.get("source_seconds_per_view") is not None:
        rows.append(
            [
                f"original maps ({report['input']['originals_kind']}), s per view",
                _f(t["source_seconds_per_view"], 4),
                "-",
            ]
        )
    if t.get("vqff_query_seconds") is not None:
        rows.append(["VQ-FF query, all frames, one phrase (ms)", _f(1e3 * t["vqff_query_seconds"], 2), "-"])
    if t.get("dense_query_seconds_per_view") is not None:
        rows.append(
            [
                "uncompressed query, one view, one phrase (ms); x N frames",
                f"{1e3 * t['dense_query_seconds_per_view']:.2f}; {1e3 * t['dense_query_seconds_per_view'] * report['num_frames']:.1f}",
                "-",
            ]
        )
    if t.get("ablation_seconds") is not None:
        rows.append(["ablation sweep, s", _f(t["ablation_seconds"], 1), "-"])
    out += _table(["", "ours", "paper"], rows)
    out += [
        "",
        f"Paper: {PAPER['quantize_seconds_per_frame']['source']}; {PAPER['quantize_seconds_per_scene']['source']}. "
        "Our quantization time excludes making the maps (the paper's includes rendering them).",
    ]

    abl = report.get("ablation")
    out += ["", "## Local quantization ablation: superpixel vs patch", ""]
    if abl is None:
        out += ["Not run (--ablation.enabled False)."]
    else:
        out += [f"Paper: {PAPER['ablation']['source']}. Finding: {PAPER['ablation']['finding']}", ""]
        if not abl["lpips_available"]:
            out += [f"LPIPS: {abl['lpips_message']}", ""]
        for name, s in abl["sets"].items():
            rows = [
                ["patch", f"p = {r['patch_size']}", _f(r["codes_per_map"], 1), _f(r["cosine"]), _f(r["lpips"])]
                for r in s["patch"]
            ]
            rows += [
                ["superpixel", f"n = {r['n_superpixels']}", _f(r["codes_per_map"], 1), _f(r["cosine"]), _f(r["lpips"])]
                for r in s["superpixel"]
            ]
            out += [f"`{name}`, scales {s['scales']}:", ""]
            out += _table(
                ["quantizer", "setting", "codes per map", "cosine (higher better)", "LPIPS (lower better)"], rows
            )
            out += [""]

    loc = report.get("localization")
    out += ["## Localization (LERF's protocol: max-relevancy pixel in a labelled box)", ""]
    if loc is None or "skipped" in loc:
        out += [f"Skipped: {loc['skipped'] if loc else 'off'}."]
    else:
        out += [
            f"Paper: {PAPER['localization']['source']}. Finding: {PAPER['localization']['finding']}",
            "",
            f"Ground truth: {loc['ground_truth']}; {loc['num_queries']} queries ({loc['num_positives']} with a box) "
            f"on {loc['num_views']} views; negatives: {loc['negatives']}.",
            "",
        ]
        names = {"vqff": "VQ-FF (tables)", "dense": f"uncompressed maps ({report['input']['originals_kind']})"}
        rows = [[names[m], _f(r["accuracy"]), _f(r["average_precision"])] for m, r in loc["methods"].items()]
        out += _table(["method", "localization accuracy (LERF)", "average precision"], rows)
    masks = report.get("mask_iou")
    if masks is not None:
        out += ["", "## Masks vs ground-truth instance masks (IoU): VQ-FF vs the uncompressed maps", ""]
        if "skipped" in masks:
            out += [f"Skipped: {masks['skipped']}."]
        else:
            out += [f"Ground truth: {masks['ground_truth']}; threshold {masks['threshold']}.", ""]
            rows = [
                [label, _f(r["vqff"]), _f(r["uncompressed"]), f"{r['gap']:+.3f}", str(r["pairs"])]
                for key, label in (("scene_negatives", "scene negatives"), ("generic_negatives", "generic negatives"))
                if (r := masks.get(key))
            ]
            out += _table(["negatives", "VQ-FF", "uncompressed maps", "gap (VQ-FF - uncompressed)", "pairs"], rows)
    if report.get("plots"):
        out += ["", "## Plots", ""]
        out += [f"- {name}: `{path}`" for name, path in report["plots"].items()]
    return "\n".join(out) + "\n"


def write_markdown(path: Path, report: dict[str, Any]) -> Path:
    write_atomic(Path(path), markdown(report).encode())
    return Path(path)


# ---------------------------------------------------------------------- the peers' benchmarks
# Checked (issue 17) against what could be reached from here: the overall values LangSplat 84.3 (LERF-OVS
# localization) and 93.4 (3D-OVS mIoU), LangSplatV2 59.9 (LERF-OVS mIoU) agree with the papers' summaries (the
# alphaxiv.org overviews of arXiv 2312.16084 and 2507.07136, secondary sources); every row's overall is the mean of
# its scenes to the rounding (tests/test_eval_protocols.py). The per-scene values were not re-read from the papers'
# tables (not reachable through the search tool): they are as first transcribed; LangSplatV2's figurines mIoU is
# 56.6 here and 56.4 in another transcription (both average to 59.9), so it is marked unresolved. LangSplat's 3D-OVS
# scoring is unpublished: its 3D-OVS evaluation code is not released (github.com/minghanqin/LangSplat issues 36 and 68
# ask for it), and the code in its issue 20 is the reporter's own, with no maintainer reply. Ours is 3D-OVS's argmax
# over the classes, which LangSplat's table need not follow. LangSplatV2 also reports 3D-OVS; its row is not
# transcribed (not verified). LangSplatV2's LERF-OVS scores come from its own eval_lerf.py, which post-processes
# differently from LangSplat's (--lerf-ovs.variant langsplat-v2).
PEERS: dict[str, dict[str, Any]] = {
    "lerf-ovs": {
        "scenes": ["ramen", "figurines", "teatime", "waldo_kitchen"],
        "source": "LangSplat (Qin et al., CVPR 2024, arXiv 2312.16084) Table 1 (localization accuracy, %) and "
        "Table 2 (IoU, %) on LERF-OVS; LangSplatV2 (Li et al., 2025, arXiv 2507.07136) Table 1 (its eval_lerf.py: "
        "29 px AvgPool2d mean and 7x7 average vote, --lerf-ovs.variant langsplat-v2). LERF's row is LangSplat's "
        "re-evaluation of LERF. Overall = mean over the four scenes. Localization in the papers is LangSplat's "
        "any-tied-pixel rule.",
        "rows": {
            "LERF": {
                "miou": [28.2, 38.6, 45.0, 37.9],
                "miou_overall": 37.4,
                "localization": [62.0, 75.0, 84.8, 72.7],
                "localization_overall": 73.6,
            },
            "LangSplat": {
                "miou": [51.2, 44.7, 65.1, 44.5],
                "miou_overall": 51.4,
                "localization": [73.2, 80.4, 88.1, 95.5],
                "localization_overall": 84.3,
            },
            "LangSplatV2": {
                "miou": [51.8, 56.6, 72.2, 59.1],
                "miou_overall": 59.9,
                "localization": [74.7, 82.1, 93.2, 86.4],
                "localization_overall": 84.1,
                "unresolved": {
                    "mIoU figurines": "56.6 in this transcription, 56.4 in another; both average to the "
                    "published 59.9 overall"
                },
            },
        },
    },
    "3d-ovs": {
        "scenes": ["bed", "bench", "room", "sofa", "lawn"],
        "source": "LangSplat (arXiv 2312.16084) Table 3: mIoU (%) on 3D-OVS; overall = mean over the five scenes. "
        "LangSplat's 3D-OVS evaluation code is not released (its issues 36 and 68 ask for it; the code in its issue "
        "20 is the reporter's, with no maintainer reply), so its scoring is unknown; ours is 3D-OVS's argmax over "
        "the classes, which LangSplat's table need not follow.",
        "rows": {
            "LERF": {"miou": [73.5, 53.2, 46.6, 27.0, 73.7], "miou_overall": 54.8},
            "LangSplat": {"miou": [92.5, 94.2, 94.1, 90.0, 96.1], "miou_overall": 93.4},
        },
    },
    "lerf-mask": {
        "source": "Gaussian Grouping (Ye et al., ECCV 2024, arXiv 2312.00732): LERF-Mask (figurines, ramen, teatime; "
        "2-4 novel test views each), mIoU and mBIoU by its script/eval_lerf_mask.py",
        "finding": "not transcribed: the paper's per-scene values could not be checked from here; compare with its "
        "Table on LERF-Mask",
    },
    "existence": {
        "source": "VQ-FF paper Sec. 5 'Object Detection', Fig. 7 (fig:object_detection_metrics): precision-recall "
        "of LERF's max-relevancy measure, VQ-FF vs rendering every frame of LERF / LangSplat",
        "finding": "the VQ-FF's codebook query slightly exceeds LERF's rendered field in precision at a fixed recall "
        "and is on par with LangSplat. Curves only, no printed numbers.",
    },
}
"""Published numbers of the peer protocols (percent), with the table each comes from."""

PEER_METHOD_NAMES = {"vqff": "VQ-FF (codebook query)", "dense": "uncompressed maps"}
PEER_DENSE_NAMES = {
    "synthetic": "ground-truth maps",
    "precomputed": "precomputed maps",
    "rendered": "the field rendered per view",
}
"""What the uncompressed side is, by ``report['originals']`` (the source kind of :func:`vqff_ns.eval.cli.run_peers`)."""
SYNTHETIC_NOTE = (
    "Ours are on the synthetic world (random instance embeddings, no text encoder): they check the protocol end to "
    "end, they do not rank methods. Published numbers are on the real datasets."
)
"""The caveat printed above synthetic results unless the report brings its own (``report['synthetic_note']``)."""


def _peer_name(report: dict[str, Any], method: str) -> str:
    if method == "dense" and report.get("originals") in PEER_DENSE_NAMES:
        return PEER_DENSE_NAMES[report["originals"]]
    return PEER_METHOD_NAMES[method]


def _pct(value: Any) -> str:
    return "-" if value is None else f"{100 * value:.1f}"


TIE_RULES_TEXT = {
    "any_tie": "a hit when any pixel tied at the maximum of the mean-filtered map lies in any box (LangSplat's, the "
    "papers' rule)",
    "median_tie": "the lower median row and column of the tied pixels must lie in a box (the VQ-FF authors' rule)",
}
"""How the Markdown names the two localization rules (:data:`vqff_ns.eval.lerf_ovs.TIE_RULES`)."""


def _published_lerf_ovs_table(pub: dict[str, Any]) -> list[str]:
    """The published LERF-OVS rows; a value marked unresolved is printed with a '?' and explained below."""
    header = ["method", "mIoU overall", "localization overall"]
    header += [f"mIoU {s}" for s in pub["scenes"]] + [f"loc. {s}" for s in pub["scenes"]]
    rows, notes = [], []
    for name, v in pub["rows"].items():
        unresolved = v.get("unresolved", {})
        cells = [
            f"{x:.1f}" + ("?" if f"mIoU {s}" in unresolved else "")
            for x, s in zip(v["miou"], pub["scenes"], strict=True)
        ]
        cells += [
            f"{x:.1f}" + ("?" if f"loc. {s}" in unresolved else "")
            for x, s in zip(v["localization"], pub["scenes"], strict=True)
        ]
        rows.append([name, f"{v['miou_overall']:.1f}", f"{v['localization_overall']:.1f}", *cells])
        notes += [f"? {name} {key}: unresolved, {why}." for key, why in unresolved.items()]
    return _table(header, rows) + ([""] + notes if notes else [])


def peers_markdown(report: dict[str, Any]) -> str:
    """The Markdown summary of :func:`vqff_ns.eval.cli.run_peers`: ours next to the published numbers."""
    tag = " (synthetic)" if report["synthetic"] else ""
    out = [f"# ns-vqff eval --protocol {report['protocol']}: {report['input']}", ""]
    out += [f"- machine: {report['machine']}; command: `{report['command']}`", ""]
    if report["synthetic"]:
        out += [report.get("synthetic_note") or SYNTHETIC_NOTE, ""]
    out += [f"**Warning**: {line}." for line in report.get("warnings", [])] + ([""] if report.get("warnings") else [])
    protocols = report["protocols"]
    if "lerf-ovs" in protocols:
        r, pub = protocols["lerf-ovs"], PEERS["lerf-ovs"]
        variant = r.get("variant", "langsplat")
        who = "LangSplatV2's eval_lerf.py" if variant == "langsplat-v2" else "LangSplat's evaluate_iou_loc.py"
        out += [f"## LERF-OVS ({who}, --lerf-ovs.variant {variant})", "", f"Published: {pub['source']}", ""]
        out += [
            f"Ours: {r['num_prompts']} (frame, prompt) pairs on {r['num_frames']} labelled frames; threshold "
            f"{r['threshold']}, {r['kernel']} px mean filter, {2 * r['majority_radius'] + 1} px vote, "
            f"levels = scales {r['scales'] if r['scales'] is not None else 'all'}. Localization by two tie rules: "
            f"'any tie' = {TIE_RULES_TEXT['any_tie']}; 'median tie' = {TIE_RULES_TEXT['median_tie']}.",
            "",
        ]
        out += _published_lerf_ovs_table(pub)
        rows = [
            [
                f"**ours, {_peer_name(report, m)}{tag}**",
                _pct(v["miou"]),
                _pct(v["localization_accuracy"]),
                _pct(v.get("localization_accuracy_median_tie")),
                "-" if v.get("median_tied_pixels") is None else f"{v['median_tied_pixels']:g}",
            ]
            for m, v in r["methods"].items()
        ]
        header = ["method", "mIoU", "localization, any tie", "localization, median tie", "median tied pixels"]
        out += ["", "Ours:", ""] + _table(header, rows) + [""]
    if "lerf-mask" in protocols:
        r, pub = protocols["lerf-mask"], PEERS["lerf-mask"]
        out += [
            "## LERF-Mask (Gaussian Grouping's eval_lerf_mask.py)",
            "",
            f"Published: {pub['source']}; {pub['finding']}.",
            "",
        ]
        out += [
            f"Ours: {r['num_masks']} masks of {len(r['prompts'])} prompts on {r['num_views']} test views; prediction = "
            f"the LERF-OVS mask ({r['variant']}: threshold {r['threshold']}, {r['kernel']} px mean filter, "
            f"{2 * r['majority_radius'] + 1} px vote); boundary width {r['dilation_ratio']} of the diagonal; means per "
            "prompt over its views, then over prompts.",
            "",
        ]
        rows = [
            [f"ours, {_peer_name(report, m)}{tag}", _pct(v["miou"]), _pct(v["mbiou"])] for m, v in r["methods"].items()
        ]
        out += _table(["method", "mIoU", "mBIoU"], rows) + [""]
    if "3d-ovs" in protocols:
        r, pub = protocols["3d-ovs"], PEERS["3d-ovs"]
        out += ["## 3D-OVS (argmax of cosine over the classes)", "", f"Published: {pub['source']}", ""]
        out += [
            f"Ours: {r['num_views']} labelled views, {len(r['classes'])} classes, maps {r['map_size'][0]}x"
            f"{r['map_size'][1]}, scale {r['scale'] if r['scale'] is not None else 'per class (highest peak)'}.",
            "",
        ]
        header = ["method", "mIoU overall", "mIoU, classes in view", "accuracy"] + [f"mIoU {s}" for s in pub["scenes"]]
        rows = [
            [name, f"{v['miou_overall']:.1f}", "-", "-"] + [f"{x:.1f}" for x in v["miou"]]
            for name, v in pub["rows"].items()
        ]
        rows += [
            [
                f"**ours, {_peer_name(report, m)}{tag}**",
                _pct(v["miou"]),
                _pct(v.get("miou_present")),
                _pct(v["accuracy"]),
                *["-"] * len(pub["scenes"]),
            ]
            for m, v in r["methods"].items()
        ]
        out += _table(header, rows) + [""]
    if "existence" in protocols:
        r, pub = protocols["existence"], PEERS["existence"]
        out += ["## Scene-level existence (the VQ-FF authors' detection protocol)", ""]
        out += [f"Paper: {pub['source']}. Finding: {pub['finding']}", ""]
        out += [
            f"Ours: {r['num_labels']} labels ({r['num_present']} present); the uncompressed side read "
            f"{r['dense_frames']} frames.",
            "",
        ]
        rows = [
            [f"ours, {_peer_name(report, m)}{tag}", _f(v["average_precision"]), _f(v["best_f1"])]
            for m, v in r["methods"].items()
        ]
        out += _table(["method", "average precision", "best F1"], rows) + [""]
    if report.get("timings"):
        out += ["## Timings (seconds)", ""]
        out += _table(["", "seconds"], [[k, _f(v, 4)] for k, v in report["timings"].items()]) + [""]
    return "\n".join(out)


def scenes_markdown(report: dict[str, Any]) -> str:
    """The Markdown of :func:`vqff_ns.eval.cli.run_scenes`: per scene and the mean over scenes (the papers'
    'overall'), with the published per-scene values of the protocol where it has them."""
    out = [f"# ns-vqff eval --protocol {report['protocol']} --scenes {' '.join(report['scenes'])}", ""]
    out += [f"- command: `{report['command']}`", "- overall = the mean over these scenes, as the papers report", ""]
    for name, per_method in report["mean"].items():
        out += [f"## {name}", ""]
        header = ["method", "metric", *report["scenes"], "overall (mean)"]
        rows = []
        for method, metrics in per_method.items():
            for key, mean in metrics.items():
                vals = [report["per_scene"][s][name][method][key] for s in report["scenes"]]
                rows.append([f"ours, {PEER_METHOD_NAMES[method]}", key, *(_pct(v) for v in vals), _pct(mean)])
        pub = PEERS.get(name, {})
        for row_name, v in pub.get("rows", {}).items():
            for key, pub_key in (("miou", "miou"), ("localization_accuracy", "localization")):
                if pub_key not in v:
                    continue
                by_scene = dict(zip(pub["scenes"], v[pub_key], strict=True))
                cells = [f"{by_scene[s]:.1f}" if s in by_scene else "-" for s in report["scenes"]]
                rows.append([f"{row_name} (published)", key, *cells, f"{v[pub_key + '_overall']:.1f} (its scenes)"])
        out += _table(header, rows) + [""]
    return "\n".join(out)
