"""Query inputs and outputs: embeddings from text or .npy, mask PNGs, heat-map overlays, summary.json."""

from __future__ import annotations

import io
import json
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from jaxtyping import Float, UInt8
from numpy import ndarray

from vqff_ns.vqff import write_atomic

if TYPE_CHECKING:
    from vqff_ns.query.masks import QueryEngine, QueryResult
    from vqff_ns.vqff import VQFeatureField


def load_embedding_file(path: Path, dim: int, what: str) -> Float[ndarray, ...]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} file not found: {path}")
    try:
        arr = np.load(path, allow_pickle=False)
    except ValueError as e:
        raise ValueError(f"{path}: not a plain .npy array ({e})") from None
    if not isinstance(arr, np.ndarray) or arr.ndim not in (1, 2) or arr.size == 0:
        raise ValueError(
            f"{path}: {what} must be a .npy array of shape [D] or [Q, D], got {getattr(arr, 'shape', type(arr))}"
        )
    arr = np.asarray(arr, dtype=np.float32)
    if arr.shape[-1] != dim:
        raise ValueError(f"{path}: {what} has dim {arr.shape[-1]} but the feature set is {dim}-d")
    return arr


def load_query_embeddings(
    engine: QueryEngine, prompt: str | None, embedding: Path | None, negatives: Path | None
) -> tuple[Float[ndarray, " D"], Float[ndarray, "Q D"] | None]:
    """The positive (from --prompt or --embedding) and optional negatives (from --negatives)."""
    if (prompt is None) == (embedding is None):
        raise ValueError("give exactly one of --prompt TEXT or --embedding FILE.npy")
    dim = engine.feature_set.dim
    if prompt is not None:
        positive = engine.embed([prompt])[0]
    else:
        positive = load_embedding_file(embedding, dim, "query embedding").reshape(-1, dim)
        if positive.shape[0] != 1:
            raise ValueError(f"{embedding}: expected one embedding [D], got {positive.shape[0]}")
        positive = positive[0]
    neg = None
    if negatives is not None:
        neg = load_embedding_file(negatives, dim, "negatives").reshape(-1, dim)
    elif engine.feature_set.encoder is None:
        raise ValueError(
            "this feature set came from no known encoder, so the canonical negatives cannot be embedded: "
            "pass --negatives FILE.npy ([Q, D] embeddings)"
        )
    return positive, neg


def png_bytes(array: ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG")
    return buf.getvalue()


def heatmap_overlay(
    relevancy: Float[ndarray, "H W"], image: UInt8[ndarray, "H W 3"] | None, threshold: float
) -> UInt8[ndarray, "H W 3"]:
    """Turbo heat map of relevancy (clipped to [threshold, 1] like LERF's viewer) blended over the frame."""
    from matplotlib import colormaps

    scaled = np.clip((relevancy - threshold) / max(1e-6, 1.0 - threshold), 0.0, 1.0)
    heat = (colormaps["turbo"](scaled)[..., :3] * 255).astype(np.float32)
    if image is None:
        return heat.astype(np.uint8)
    alpha = 0.6 * (relevancy > threshold)[..., None]
    return (alpha * heat + (1 - alpha) * image.astype(np.float32)).astype(np.uint8)


def _frame_images(vqff: VQFeatureField, images_dir: Path | None) -> list[Path | None]:
    folder = images_dir or vqff.metadata.get("images_dir")
    if folder is None or not Path(folder).is_dir():
        return [None] * vqff.num_frames
    folder = Path(folder)
    by_stem = {p.stem: p for p in folder.iterdir() if p.is_file()}
    return [by_stem.get(name) for name in vqff.frame_names]


def write_query_outputs(
    result: QueryResult,
    vqff: VQFeatureField,
    output_dir: Path,
    overlays: bool = True,
    images_dir: Path | None = None,
) -> Path:
    """Writes ``<frame>.png`` masks (0/255 at the map resolution), ``overlays/<frame>.png`` and ``summary.json``."""
    from vqff_ns.data.precomputed import load_image
    from vqff_ns.quantize.superpixels import resize_image

    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    for i, name in enumerate(result.frame_names):
        write_atomic(output_dir / f"{name}.png", png_bytes(result.mask(i).astype(np.uint8) * 255))
    t1 = time.perf_counter()
    if overlays:
        (output_dir / "overlays").mkdir(exist_ok=True)
        for i, (name, path) in enumerate(zip(result.frame_names, _frame_images(vqff, images_dir), strict=False)):
            image = None if path is None else resize_image(load_image(path), vqff.image_size)
            overlay = heatmap_overlay(result.relevancy_map(i), image, result.threshold)
            write_atomic(output_dir / "overlays" / f"{name}.png", png_bytes(overlay))
    t2 = time.perf_counter()
    summary = result.summary()
    summary["timings_s"] = {**summary["timings_s"], "write_masks": t1 - t0, "write_overlays": t2 - t1}
    write_atomic(output_dir / "summary.json", json.dumps(summary, indent=2).encode())
    return output_dir
