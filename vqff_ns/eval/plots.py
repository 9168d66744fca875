"""PNG plots of an evaluation report (matplotlib's Agg canvas, imported here only: no display, no global backend).

* ``pr_curves.png``: localization precision vs recall, VQ-FF vs the uncompressed maps (paper Fig. 7);
* ``fidelity_vs_codebook_size.png``: mean cosine vs codes per map: local quantization (superpixel, patch) from the
  ablation sweep, the VQ-FF (local + global) at its alpha and any re-quantized alphas, the reference as a line;
* ``ablation.png``: the paper's Fig. 5: cosine and LPIPS of PCA visualizations vs codebook size, per feature set;
* ``fidelity_per_scale.png``: VQ-FF and reference cosine per scale.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

from vqff_ns.io import write_atomic


def _figure(nrows: int, ncols: int, size: tuple[float, float]):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, axes


def _save(fig, path: Path) -> Path:
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png")
    write_atomic(path, buf.getvalue())
    return path


def plot_pr_curves(localization: dict[str, Any], path: Path, originals_kind: str) -> Path:
    fig, axes = _figure(1, 1, (5.5, 4.5))
    ax = axes[0, 0]
    labels = {"vqff": "VQ-FF", "dense": f"uncompressed ({originals_kind})"}
    for method, r in localization["methods"].items():
        c = r["curve"]
        recall, precision = [0.0, *c["recall"]], [1.0, *c["precision"]]
        ax.step(
            recall,
            precision,
            where="post",
            label=f"{labels[method]}: AP {r['average_precision']:.3f}, acc {r['accuracy']:.3f}",
        )
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.set_title(f"localization ({localization['num_positives']} boxes)")
    ax.legend(loc="lower left", fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_fidelity_vs_codebook(report: dict[str, Any], path: Path) -> Path:
    sets = list(report["fidelity"])
    fig, axes = _figure(1, len(sets), (5.5 * len(sets), 4.5))
    ablation = (report.get("ablation") or {}).get("sets", {})
    for ax, name in zip(axes[0], sets, strict=True):
        fid = report["fidelity"][name]
        for kind, marker in (("superpixel", "o"), ("patch", "s")):
            rows = sorted(ablation.get(name, {}).get(kind, []), key=lambda r: r["codes_per_map"])
            if rows:
                ax.plot(
                    [r["codes_per_map"] for r in rows],
                    [r["cosine"] for r in rows],
                    marker=marker,
                    label=f"local only: {kind}",
                )
        points = [(fid["codes_per_map"], fid["vqff"], report["quantizer"].get("alpha"))]
        points += [
            (p["codes_per_map"], p["cosine"], p["alpha"]) for p in (report.get("codebook_sweep") or {}).get(name, [])
        ]
        points.sort()
        ax.plot(
            [p[0] for p in points], [p[1] for p in points], marker="*", markersize=10, label="VQ-FF (local + global)"
        )
        for x, y, alpha in points:
            if alpha is not None:
                ax.annotate(f"a={alpha:g}", (x, y), textcoords="offset points", xytext=(4, -10), fontsize=7)
        ax.axhline(fid["reference"], color="gray", linestyle="--", label="reference (spherical mean)")
        ax.set_xscale("log")
        ax.set_xlabel("codes per feature map (codebook size per frame and scale)")
        ax.set_ylabel("mean cosine to the original maps")
        ax.set_title(f"fidelity vs codebook size: {name}")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_ablation(ablation: dict[str, Any], path: Path) -> Path:
    sets = list(ablation["sets"])
    fig, axes = _figure(len(sets), 2, (11, 4.2 * len(sets)))
    for row, name in zip(axes, sets, strict=True):
        s = ablation["sets"][name]
        for col, (metric, label) in enumerate(
            (("cosine", "cosine (higher is better)"), ("lpips", "LPIPS of PCA (lower is better)"))
        ):
            ax = row[col]
            drawn = False
            for kind, marker in (("superpixel", "o"), ("patch", "s")):
                rows = sorted((r for r in s[kind] if r[metric] is not None), key=lambda r: r["codes_per_map"])
                if rows:
                    ax.plot([r["codes_per_map"] for r in rows], [r[metric] for r in rows], marker=marker, label=kind)
                    drawn = True
            ax.set_xscale("log")
            ax.set_xlabel("codebook size (codes per map)")
            ax.set_ylabel(label)
            ax.set_title(f"{name}: {metric}")
            ax.grid(alpha=0.3)
            if drawn:
                ax.legend(fontsize=8)
            else:
                ax.text(
                    0.5,
                    0.5,
                    "LPIPS unavailable\n(no pretrained AlexNet weights)",
                    ha="center",
                    va="center",
                    transform=ax.transAxes,
                )
    return _save(fig, path)


def plot_fidelity_per_scale(fidelity: dict[str, Any], path: Path) -> Path:
    sets = list(fidelity)
    fig, axes = _figure(1, len(sets), (5.5 * len(sets), 4))
    for ax, name in zip(axes[0], sets, strict=True):
        f = fidelity[name]
        xs = list(range(len(f["vqff_per_scale"])))
        ax.plot(xs, f["vqff_per_scale"], marker="o", label="VQ-FF")
        ax.plot(xs, f["reference_per_scale"], marker="s", label="reference (spherical mean)")
        ax.set_xlabel("scale index")
        ax.set_ylabel("mean cosine")
        ax.set_title(f"fidelity per scale: {name}")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    return _save(fig, path)


def write_plots(report: dict[str, Any], plots_dir: Path) -> dict[str, str]:
    """Writes every plot the report has data for; returns {name: path relative to the report's folder}."""
    plots_dir = Path(plots_dir)
    plots_dir.mkdir(parents=True, exist_ok=True)
    out: dict[str, Path] = {}
    loc = report.get("localization")
    if loc and loc.get("methods"):
        out["pr_curves"] = plot_pr_curves(loc, plots_dir / "pr_curves.png", report["input"]["originals_kind"])
    out["fidelity_vs_codebook_size"] = plot_fidelity_vs_codebook(report, plots_dir / "fidelity_vs_codebook_size.png")
    if report.get("ablation"):
        out["ablation"] = plot_ablation(report["ablation"], plots_dir / "ablation.png")
    out["fidelity_per_scale"] = plot_fidelity_per_scale(report["fidelity"], plots_dir / "fidelity_per_scale.png")
    return {name: str(p.relative_to(plots_dir.parent)) for name, p in out.items()}
