"""The README's picture of ``ns-vqff points`` (issue 27): a prompt's fused 3D points over the scene's, seen from above
and from the side, with the kept points' box (tests/test_points.py checks such points against the true geometry).

    python benchmarks/points_figure.py --vqff demo/scene.vqff --prompt cat --output docs/images/points_cat.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from vqff_ns.query.io import load_query_embeddings  # noqa: E402
from vqff_ns.query.masks import QueryEngine  # noqa: E402
from vqff_ns.query.points import relevancy_points  # noqa: E402
from vqff_ns.query.relevancy import resolve_threshold  # noqa: E402
from vqff_ns.vqff import VQFeatureField  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--vqff", type=Path, required=True)
    parser.add_argument("--prompt", required=True)
    parser.add_argument("--output", type=Path, required=True)
    parser.add_argument("--min-views", type=int, default=2)
    args = parser.parse_args()
    vqff = VQFeatureField.load(args.vqff)
    threshold, _ = resolve_threshold(None, vqff.metadata)
    engine = QueryEngine(vqff)
    positive, negatives = load_query_embeddings(engine, args.prompt, None, None)
    points = relevancy_points(
        vqff, engine.query(positive, negatives, threshold=threshold), threshold, min_views=args.min_views
    )
    xyz, keep = points.xyz, points.keep
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.4))
    for ax, (i, j, label) in zip(axes, [(0, 1, "from above (x, y)"), (0, 2, "from the side (x, z)")], strict=True):
        ax.scatter(xyz[~keep, i], xyz[~keep, j], s=1, c="0.75", linewidths=0)
        sc = ax.scatter(
            xyz[keep, i], xyz[keep, j], s=3, c=points.relevancy[keep], cmap="turbo", vmin=threshold, vmax=1.0
        )
        if keep.any():
            low, high = points.box()
            ax.add_patch(
                plt.Rectangle(
                    (low[i], low[j]), high[i] - low[i], high[j] - low[j], fill=False, ec="k", lw=1.2, label="box"
                )
            )
        ax.set_title(label)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
    fig.colorbar(sc, ax=axes, shrink=0.8, label=f"relevancy of '{args.prompt}' (kept points)")
    kept = int(keep.sum())
    fig.suptitle(
        f"ns-vqff points --prompt '{args.prompt}': {kept} of {len(keep)} voxels kept\n"
        f"(threshold {threshold:g}, >= {args.min_views} agreeing views); grey: the rest of the scene",
        fontsize=10,
    )
    args.output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.output, dpi=90)
    print(f"wrote {args.output}: {kept} points kept, box {points.box()}")


if __name__ == "__main__":
    main()
