"""Query inputs and outputs: embeddings from text or .npy, mask PNGs, heat-map overlays, summary.json.

An output folder holds one query: ``<frame>.png`` masks, ``overlays/<frame>.png`` and ``summary.json``, which lists
the files the query wrote (``"files"``) and what made them (``"query"``: prompt or embedding, negatives, threshold,
source file, feature set). A new query into the same folder first removes the files of the previous one (only
those listed, never anything else) and refuses to overwrite files it did not write.
"""

from __future__ import annotations

import json
import math
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from jaxtyping import Float, UInt8
from numpy import ndarray

from vqff_ns.errors import FormatError, InputError, OutputExistsError, SceneMismatchError
from vqff_ns.identity import SCENE_KEY, check_images
from vqff_ns.io import IMAGE_SUFFIXES, load_image, png_bytes, write_atomic
from vqff_ns.quantize.superpixels import resize_image
from vqff_ns.query.relevancy import CANONICAL_NEGATIVES, check_query_vectors
from vqff_ns.vqff import VQFFFormatError, check_frame_name

if TYPE_CHECKING:
    from vqff_ns.query.masks import QueryEngine, QueryResult
    from vqff_ns.vqff import VQFeatureField

SUMMARY_NAME = "summary.json"
PRODUCER = "ns-vqff query"
"""``summary.json``'s ``"producer"``: marks a folder's outputs as a query's (and so removable by the next one)."""
OVERLAYS_DIR = "overlays"
ASPECT_TOLERANCE = 0.02
"""Largest relative difference of aspect ratio (H / W) between an image and the file's frames taken as rounding."""


def load_embedding_file(path: Path, dim: int, what: str, flag: str | None = None) -> Float[ndarray, ...]:
    """A [D] or [Q, D] float32 array from a .npy file, refused when of another dim, non-finite or zero.

    Args:
        path: the .npy file.
        dim: the feature set's dim.
        what: what the array is, for errors ("query embedding", "negatives").
        flag: the CLI flag that gave the file (e.g. "--embedding"), named in errors.
    """
    path = Path(path)
    given = f"{flag} {path}" if flag else str(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} file not found: {given}")
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as e:
        raise FormatError(f"{given}: not a plain .npy array ({e})") from None
    if not isinstance(arr, np.ndarray) or arr.ndim not in (1, 2) or arr.size == 0 or arr.dtype.kind not in "fiu":
        raise InputError(
            f"{given}: {what} must be a numeric .npy array of shape [D] or [Q, D], got "
            f"{getattr(arr, 'shape', type(arr))} {getattr(arr, 'dtype', '')}"
        )
    arr = np.asarray(arr, dtype=np.float32)
    if arr.shape[-1] != dim:
        raise InputError(f"{given}: {what} has dim {arr.shape[-1]} but the feature set is {dim}-d")
    check_query_vectors(arr, given)
    return arr


def load_query_embeddings(
    engine: QueryEngine, prompt: str | None, embedding: Path | None, negatives: Path | None
) -> tuple[Float[ndarray, " D"], Float[ndarray, "Q D"] | None]:
    """The positive (from --prompt or --embedding) and optional negatives (from --negatives)."""
    if (prompt is None) == (embedding is None):
        raise InputError("give exactly one of --prompt TEXT or --embedding FILE.npy")
    dim = engine.feature_set.dim
    if prompt is not None:
        positive = engine.embed([prompt])[0]
    else:
        positive = load_embedding_file(embedding, dim, "query embedding", "--embedding").reshape(-1, dim)
        if positive.shape[0] != 1:
            raise InputError(f"--embedding {embedding}: expected one embedding [D], got {positive.shape[0]}")
        positive = positive[0]
    neg = None
    if negatives is not None:
        neg = load_embedding_file(negatives, dim, "negatives", "--negatives").reshape(-1, dim)
    elif engine.feature_set.encoder is None:
        raise InputError(
            "this feature set came from no known encoder, so the canonical negatives cannot be embedded: "
            "pass --negatives FILE.npy ([Q, D] embeddings)"
        )
    return positive, neg


def query_record(
    vqff_path: Path | None,
    feature_set: str,
    prompt: str | None,
    embedding: Path | None,
    negatives: Path | None,
    threshold: float,
    threshold_source: str,
) -> dict[str, Any]:
    """What a query was, for ``summary.json``'s ``"query"``: paths resolved, negatives as phrases or a file."""
    return {
        "vqff": None if vqff_path is None else str(Path(vqff_path).resolve()),
        "feature_set": feature_set,
        "prompt": prompt,
        "embedding": None if embedding is None else str(Path(embedding).resolve()),
        "negatives": {"phrases": list(CANONICAL_NEGATIVES)}
        if negatives is None
        else {"embedding": str(Path(negatives).resolve())},
        "threshold": float(threshold),
        "threshold_source": threshold_source,
    }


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


# ---------------------------------------------------------------------- frames of the overlays
@dataclass
class OverlayImages:
    """The RGB frame under each overlay (None: a heat map alone), and where they came from."""

    paths: list[Path | None]
    folder: Path | None = None
    note: str | None = None
    """Why some or all overlays have no frame under them (a warning for the user), else None."""


def overlay_images(vqff: VQFeatureField, images_dir: Path | None = None) -> OverlayImages:
    """Finds each frame's image in ``images_dir`` (``--images-dir``) or, when None, in the folder recorded in the
    file, and checks that they are this file's frames.

    The check is the file's scene record (:func:`vqff_ns.identity.check_images`: a content hash per frame) when it
    has one; else each frame must have an image whose aspect ratio is the file's source images'.

    Raises:
        InputError: ``images_dir`` is not a folder.
        SceneMismatchError: frames without an image, or images of another scene.
    """

    none = [None] * vqff.num_frames
    if images_dir is None:
        recorded = vqff.metadata.get("images_dir")
        if recorded is None:
            return OverlayImages(
                none,
                note="the file records no images folder, so the overlays are heat maps without the frames under "
                "them; pass --images-dir DIR (the scene's RGB frames) or --no-overlays",
            )
        folder = Path(recorded)
        what = f"the images folder recorded in the file ({folder})"
        if not folder.is_dir():
            return OverlayImages(
                none,
                note=f"{what} no longer exists, so the overlays are heat maps without the frames under them; pass "
                "--images-dir DIR (the scene's RGB frames) or --no-overlays",
            )
        hint = "; pass --images-dir DIR with this scene's frames, or --no-overlays"
    else:
        folder = Path(images_dir)
        what = f"--images-dir {folder}"
        if not folder.is_dir():
            raise InputError(f"{what}: folder not found; give the folder of the scene's RGB frames (or --no-overlays)")
        hint = ""
    images = _images_by_frame(folder, vqff, what)
    missing = [name for name in vqff.frame_names if name not in images]
    if missing:
        raise SceneMismatchError(
            f"{what}: no image for {len(missing)} of the file's {vqff.num_frames} frames (e.g. {missing[0]!r}); "
            f"these are not the frames the file was made from{hint}"
        )
    record = vqff.metadata.get(SCENE_KEY)
    try:
        if record:
            check_images(record, images, what)
        else:
            _check_aspects(vqff, images, what)
    except SceneMismatchError as e:
        raise SceneMismatchError(f"{e}{hint}") from None
    return OverlayImages([images[name] for name in vqff.frame_names], folder=folder.resolve())


def _images_by_frame(folder: Path, vqff: VQFeatureField, what: str) -> dict[str, Path]:
    """Frame name -> image file of ``folder`` (by file stem; the file names recorded in the file break ties)."""

    recorded = {Path(n).stem: n for n in vqff.metadata.get("image_files", []) if isinstance(n, str)}
    by_stem: dict[str, list[Path]] = {}
    for path in folder.iterdir():
        if path.suffix.lower() in IMAGE_SUFFIXES and path.is_file():
            by_stem.setdefault(path.stem, []).append(path)
    out = {}
    for name in vqff.frame_names:
        candidates = by_stem.get(name, [])
        if len(candidates) > 1:
            candidates = [p for p in candidates if p.name == recorded.get(name)]
            if len(candidates) != 1:
                raise InputError(f"{what}: several images are named {name}.* (one per frame, please)")
        if candidates:
            out[name] = candidates[0]
    return out


def _check_aspects(vqff: VQFeatureField, images: dict[str, Path], what: str) -> None:
    from PIL import Image

    source = vqff.metadata.get("source_image_size")
    ref_h, ref_w = source if isinstance(source, list) and len(source) == 2 else vqff.image_size
    for name, path in images.items():
        try:
            with Image.open(path) as im:
                width, height = im.size
        except OSError as e:
            raise InputError(f"{what}: cannot read image {path}: {e}") from None
        if abs((height / width) / (ref_h / ref_w) - 1.0) > ASPECT_TOLERANCE:
            raise SceneMismatchError(
                f"{what}: image {path.name} is {height}x{width}, but the file's frames came from {ref_h}x{ref_w} "
                f"images (another aspect ratio): not the frames of this file (frame {name!r})"
            )


# ---------------------------------------------------------------------- the output folder
def _strict(value: Any) -> Any:
    """``value`` with NaN/Inf floats (numpy or not) replaced by None, so that it is valid JSON."""
    if isinstance(value, dict):
        return {str(k): _strict(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_strict(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def json_bytes(value: Any) -> bytes:
    """Strict JSON (NaN/Inf become null, never the non-standard ``NaN``) of a summary, indented."""
    return json.dumps(_strict(value), indent=2, allow_nan=False).encode()


def _output_files(frame_names: list[str], overlays: bool) -> list[str]:
    files = [f"{name}.png" for name in frame_names]
    return files + ([f"{OVERLAYS_DIR}/{name}.png" for name in frame_names] if overlays else [])


def _previous_outputs(output_dir: Path) -> list[str]:
    """The files a previous query wrote into ``output_dir`` (from its summary.json), relative to it."""
    summary_path = output_dir / SUMMARY_NAME
    if not summary_path.exists():
        return []
    foreign = OutputExistsError(
        f"--output-dir {output_dir} holds a {SUMMARY_NAME} that ns-vqff query did not write; give a new or empty "
        "--output-dir"
    )
    try:
        summary = json.loads(summary_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        raise foreign from None
    frames = summary.get("frames") if isinstance(summary, dict) else None
    if not isinstance(frames, list) or "threshold" not in summary:
        raise foreign
    files = summary.get("files")
    if files is None:  # written before summaries listed their files: the masks and overlays of its frames
        names = [f.get("name") for f in frames if isinstance(f, dict)]
        if not all(isinstance(n, str) for n in names):
            raise foreign
        files = _output_files(names, overlays=True)
    if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
        raise foreign
    for rel in files:  # only our own names: a hand-edited summary.json must not make us delete anything else
        parts = rel.split("/")
        if not (rel.endswith(".png") and (len(parts) == 1 or (len(parts) == 2 and parts[0] == OVERLAYS_DIR))):
            raise foreign
        try:
            check_frame_name(parts[-1][: -len(".png")])
        except VQFFFormatError:
            raise foreign from None
    return files


def prepare_output_dir(output_dir: Path, files: list[str]) -> None:
    """Clears ``output_dir`` of the previous query's outputs, refusing when ``files`` would overwrite others.

    Raises:
        OutputExistsError: a file to write exists and is not a previous query's output (or ``output_dir`` is a file).
    """
    output_dir = Path(output_dir)
    if output_dir.exists() and not output_dir.is_dir():
        raise OutputExistsError(f"--output-dir {output_dir} is a file, not a folder; give a folder")
    if not output_dir.exists():
        return
    previous = set(_previous_outputs(output_dir))
    overlays = output_dir / OVERLAYS_DIR
    if overlays.exists() and not overlays.is_dir():
        raise OutputExistsError(f"--output-dir {output_dir} holds a file named {OVERLAYS_DIR}; give another folder")
    collisions = [rel for rel in files if rel not in previous and (output_dir / rel).exists()]
    if collisions:
        raise OutputExistsError(
            f"--output-dir {output_dir} holds {len(collisions)} file(s) that ns-vqff query did not write but would "
            f"overwrite (e.g. {collisions[0]}); give a new or empty --output-dir"
        )
    for rel in previous:
        path = output_dir / rel
        if path.is_file() or path.is_symlink():
            path.unlink()
    if overlays.is_dir() and not any(overlays.iterdir()):
        overlays.rmdir()


def write_query_outputs(
    result: QueryResult,
    vqff: VQFeatureField,
    output_dir: Path,
    overlays: bool = True,
    images_dir: Path | None = None,
    query: dict[str, Any] | None = None,
) -> Path:
    """Writes ``<frame>.png`` masks (0/255 at the map resolution), ``overlays/<frame>.png`` and ``summary.json``.

    The previous query's outputs in ``output_dir`` are removed first (see the module docstring); the images of the
    overlays are checked to be this file's frames before anything is written (:func:`overlay_images`).

    Args:
        query: what the query was (:func:`query_record`), recorded in summary.json.

    Raises:
        OutputExistsError: ``output_dir`` holds files the query did not write that it would overwrite.
        InputError, SceneMismatchError: from :func:`overlay_images`.
    """

    output_dir = Path(output_dir)
    images = overlay_images(vqff, images_dir) if overlays or images_dir is not None else None
    files = _output_files(result.frame_names, overlays)
    prepare_output_dir(output_dir, files)
    summary = result.summary()
    summary = {
        "producer": PRODUCER,
        "query": query,
        **summary,
        "overlay_images": None if images is None or images.folder is None else str(images.folder),
        "files": files,
    }
    # Listed before the first mask is written: outputs of a query that dies half-way are still removed by the next.
    output_dir.mkdir(parents=True, exist_ok=True)
    write_atomic(output_dir / SUMMARY_NAME, json_bytes({**summary, "complete": False}))
    if images is not None and images.note and overlays:
        warnings.warn(images.note, UserWarning, stacklevel=2)
        summary["overlay_note"] = images.note
    t0 = time.perf_counter()
    for i, name in enumerate(result.frame_names):
        write_atomic(output_dir / f"{name}.png", png_bytes(result.mask(i).astype(np.uint8) * 255))
    t1 = time.perf_counter()
    if overlays:
        (output_dir / OVERLAYS_DIR).mkdir(exist_ok=True)
        for i, (name, path) in enumerate(zip(result.frame_names, images.paths, strict=True)):
            image = None if path is None else resize_image(load_image(path), vqff.image_size)
            overlay = heatmap_overlay(result.relevancy_map(i), image, result.threshold)
            write_atomic(output_dir / OVERLAYS_DIR / f"{name}.png", png_bytes(overlay))
    t2 = time.perf_counter()
    summary["timings_s"] = {**summary["timings_s"], "write_masks": t1 - t0, "write_overlays": t2 - t1}
    write_atomic(output_dir / SUMMARY_NAME, json_bytes({**summary, "complete": True}))
    return output_dir
