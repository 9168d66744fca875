"""``ns-vqff points``: where a prompt is in 3D, from a VQ-FF's instant relevancy and its stored depth (thin over
:func:`vqff_ns.query.points.relevancy_points`)."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

from rich.console import Console

from vqff_ns.data.ply import write_ply
from vqff_ns.errors import InputError, OutputExistsError
from vqff_ns.query.io import load_query_embeddings
from vqff_ns.query.masks import QueryEngine
from vqff_ns.query.points import relevancy_colours, relevancy_points
from vqff_ns.query.relevancy import resolve_threshold
from vqff_ns.vqff import VQFeatureField

CONSOLE = Console(width=120)


@dataclass
class Points:
    """Where a prompt is in 3D: every view's relevancy (the instant query, no rendering) back-projected with the
    file's depth, fused in a voxel grid and written as a PLY point cloud coloured by relevancy (turbo); prints the
    box and centroid of the object's points. Points are in the capture's world frame (the dataparser's transform and
    scale undone; a --cameras transforms.json's own frame for files of `quantize --depth-dir`)."""

    vqff: Path
    """The .vqff file (with a depth set: `ns-vqff export`, or `quantize --depth-dir`)."""
    output: Path
    """The .ply file to write (binary little-endian: x, y, z, red, green, blue, relevancy, views, agreeing_views)."""
    prompt: str | None = None
    """Text query (needs the file's encoder); give this or --embedding."""
    embedding: Path | None = None
    """A .npy query embedding [D] instead of a prompt."""
    negatives: Path | None = None
    """A .npy [Q, D] of negative embeddings (default: LERF's canonical phrases through the file's encoder)."""
    threshold: float | None = None
    """The object's points have a mean relevancy above it and as many agreeing views (above it) as --min-views;
    default: the file's recorded threshold, as `query`."""
    min_views: int = 2
    """Views that must agree (their mean relevancy in the voxel above --threshold) for a voxel to be kept."""
    voxel_size: float | None = None
    """Voxel edge in the capture's units (default: two pixels' footprint at the views' median depth)."""
    all_points: bool = False
    """Write every fused voxel (the whole scene, coloured by relevancy), not only the object's."""
    feature_set: str | None = None
    """Feature set to query (default: the first)."""
    json: bool = False
    """Print the box, centroid and counts as JSON instead of text."""
    overwrite: bool = False
    """Replace an existing --output."""
    device: str = "cpu"
    """Device for scoring."""

    def main(self) -> None:
        import warnings

        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        if self.output.is_dir():
            raise InputError(f"--output {self.output} is a directory; give a file path such as {self.output / 'p.ply'}")
        if self.output.exists() and not self.overwrite:
            raise OutputExistsError(f"{self.output} exists: pass --overwrite to replace it, or write another --output")
        t0 = time.perf_counter()
        vqff = VQFeatureField.load(self.vqff)
        threshold, source = resolve_threshold(self.threshold, vqff.metadata)
        engine = QueryEngine(vqff, feature_set=self.feature_set, device=self.device)
        positive, negatives = load_query_embeddings(engine, self.prompt, self.embedding, self.negatives)
        result = engine.query(positive, negatives, threshold=threshold)
        t1 = time.perf_counter()
        columns = (TextColumn("[bold]points"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
        with (
            warnings.catch_warnings(record=True) as caught,
            Progress(*columns, console=CONSOLE, disable=self.json, transient=False) as bar,
        ):
            warnings.simplefilter("always", UserWarning)
            task = bar.add_task("views", total=vqff.num_frames)
            points = relevancy_points(
                vqff,
                result,
                threshold,
                min_views=self.min_views,
                voxel_size=self.voxel_size,
                on_view=lambda _: bar.advance(task),
            )
        t2 = time.perf_counter()
        if not self.json:  # with --json they go into the JSON
            for warning in caught:
                CONSOLE.print(f"[bold yellow]warning:[/bold yellow] {warning.message}", highlight=False, soft_wrap=True)
        keep = slice(None) if self.all_points else points.keep
        write_ply(
            self.output,
            points.xyz[keep],
            relevancy_colours(points.relevancy[keep], threshold),
            {
                "relevancy": points.relevancy[keep],
                "views": points.views[keep].astype("int32"),
                "agreeing_views": points.agreeing_views[keep].astype("int32"),
            },
            comments=[
                f"vqff points of {self.prompt or self.embedding} from {self.vqff.name}",
                "frame: capture (dataparser transform and scale undone)",
            ],
        )
        summary = {
            "prompt": self.prompt,
            "embedding": None if self.embedding is None else str(self.embedding),
            "output": str(self.output),
            "threshold_source": source,
            "written": int(points.keep.sum()) if not self.all_points else len(points.xyz),
            **points.summary(),
            "timings_s": {"load_and_query": t1 - t0, "fuse": t2 - t1},
            "warnings": [str(w.message) for w in caught],
        }
        if self.json:
            print(json.dumps(summary, indent=2))
            return
        views = vqff.num_frames - len(points.skipped_views)
        CONSOLE.print(
            f"[green]points[/green] {self.prompt or self.embedding} at threshold {threshold:g} ({source}), "
            f"{self.min_views}+ agreeing views, voxels of {points.voxel_size:.4g}: {summary['points']} of "
            f"{summary['voxels']} voxels from {views} views in {t2 - t1:.2f} s -> {self.output}",
            highlight=False,
        )
        if summary["centroid"] is None:
            CONSOLE.print("no point is above the threshold: the prompt is not found in 3D", highlight=False)
            return
        fmt = ", ".join
        CONSOLE.print(
            f"box min ({fmt(f'{v:.4g}' for v in summary['box_min'])}) max ({fmt(f'{v:.4g}' for v in summary['box_max'])}); "
            f"centroid ({fmt(f'{v:.4g}' for v in summary['centroid'])}) in the capture's frame",
            highlight=False,
        )
