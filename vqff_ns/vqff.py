"""The Vector-Quantized Feature Field: a scene's multi-scale feature maps as codebooks plus index tables.

Storage is factorized (beyond the paper's dense index maps): superpixels are shared by every scale of a frame, so
a frame stores one superpixel label map, and each (frame, scale) a small table superpixel -> code. Scores and
mask areas of a query then need only the tables and the per-superpixel pixel counts; pixels are touched only when
a mask or a decoded map is asked for.

File layout (``.vqff``, a safetensors file; no pickle anywhere):

==============================  =====================  =========================================================
tensor                          shape                  meaning
==============================  =====================  =========================================================
``labels_zlib``                  [B] uint8              each frame's label map [H, W] (uint16/int32, C order), deflated
                                                       (zlib) and concatenated: frame i is bytes offsets[i]:offsets[i+1]
``labels_zlib_offsets``           [N + 1] int64          where each frame's deflated label map starts
``superpixel_counts``           [N, S] int32           pixels per superpixel (0 = padding past a frame's count)
``camera_to_worlds``            [N, 4, 4] float32      optional, nerfstudio convention
``sets/<name>/codebook``        [K, D] float16         codes of all scales, scale-major
``sets/<name>/scale_offsets``   [M + 1] int64          codes of scale m are rows offsets[m]:offsets[m + 1]
``sets/<name>/tables``          [N, M, S] uint16/u32   code (within its scale's block) of each superpixel
``depth/zlib``                  [B] uint8              optional (version 3): each view's depth map [h, w] float16,
                                                       row deltas deflated (DEPTH_ENCODING); empty stream: no depth
``depth/zlib_offsets``          [N + 1] int64          where each view's deflated depth map starts
``depth/intrinsics``            [N, 4] float32         fx, fy, cx, cy of each view in the depth map's pixels
==============================  =====================  =========================================================

Version 2 stores the label maps deflated (``labels_zlib``; a superpixel map compresses ~17x, 0.61 -> 0.036 MB at
480x640, so labels at the image's resolution cost almost nothing); version 1 stored them raw as ``labels`` [N, H, W]
and is still read. Everything else is the same in both. Version 3 adds the optional depth set (:class:`DepthSet`:
each view's depth, for ``ns-vqff points``); a file without one is written as version 2, byte for byte as before.

The header's ``__metadata__["vqff"]`` holds JSON: format version, frame names, image size (the label maps'),
label dtype,
batch boundaries, the quantization config, and per feature set its scales, dim and the encoder spec that made the
features. Label maps may be finer than the feature maps they were quantized from (superpixels at the image's
resolution, features at 1/f): the header then also holds ``feature_size`` [h, w]; files without it (all files of
the paper preset, and every file before it existed) have labels at the feature maps' resolution. Readers of
version 1 read both: the tensors' layout is the same, masks and decoded maps are just at the labels' resolution.
"""

from __future__ import annotations

import itertools
import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from jaxtyping import Float, Int
from numpy import ndarray

from vqff_ns.identity import SCENE_KEY
from vqff_ns.io import write_atomic
from vqff_ns.vqff_streams import (
    _METADATA_KEY,
    DEPTH_ENCODING,
    DEPTH_FORMAT_VERSION,
    DEPTH_RELATIVE_ERROR,
    FORMAT_NAME,
    FORMAT_VERSION,
    DepthSet,
    VQFFFormatError,
    _parse_metadata,
    _read_safetensors,
    decode_depth,
    decode_labels,
    encode_depth,
    encode_labels,
)
from vqff_ns.vqff_streams import READABLE_VERSIONS as READABLE_VERSIONS  # re-exported: callers import from here
from vqff_ns.vqff_streams import label_dtype as label_dtype
from vqff_ns.vqff_streams import smallest_uint_dtype as smallest_uint_dtype

DEFAULT_THRESHOLD = 0.5
"""Mask = relevancy > 0.5 (LERF, pretrained CLIP); this or the next is a file's ``metadata["query_threshold"]``."""
RANDOM_WEIGHTS_THRESHOLD = 0.85
"""For a random-init CLIP's features: it puts every short text close to every other (non-targets reach ~0.8)."""


@dataclass
class FeatureSet:
    """One named family of feature maps (e.g. CLIP at 30 scales, or DINO at one), quantized."""

    name: str
    """Identifier, e.g. 'clip' or 'dino'."""
    codebook: Float[ndarray, "K D"]
    """Codes of every scale (float16 on disk), scale-major."""
    scale_offsets: Int[ndarray, " M1"]
    """[M + 1]: the codes of scale m are ``codebook[scale_offsets[m]:scale_offsets[m + 1]]``."""
    tables: Int[ndarray, "N M S"]
    """Code of each superpixel of each frame at each scale, relative to the scale's block."""
    scales: list[float]
    """Scale value of each of the M scales (e.g. LERF's world-space scales, or LangSplat level ids)."""
    encoder: dict[str, Any] | None = None
    """Spec of the encoder whose embedding space the features live in (lets query embed text); None if unknown."""

    @property
    def num_scales(self) -> int:
        return int(self.tables.shape[1])

    @property
    def dim(self) -> int:
        return int(self.codebook.shape[1])

    @property
    def codebook_size(self) -> int:
        return int(self.codebook.shape[0])

    def scale_codebook_sizes(self) -> list[int]:
        return np.diff(self.scale_offsets).astype(int).tolist()

    def global_codes(self, frames: slice | Sequence[int] | int = slice(None)) -> Int[ndarray, "n M S"]:
        """Tables turned into row indices of ``codebook`` (int64)."""
        tables = self.tables[frames].astype(np.int64)
        offsets = self.scale_offsets[:-1].astype(np.int64)
        return tables + offsets.reshape((1,) * (tables.ndim - 2) + (-1, 1))


@dataclass
class VQFeatureField:
    """A scene's quantized multi-scale feature maps (see the module docstring for the layout)."""

    labels: Int[ndarray, "N H W"]
    """Superpixel label maps, one per frame."""
    superpixel_counts: Int[ndarray, "N S"]
    """Pixels per superpixel; 0 marks padding for frames with fewer than S superpixels."""
    feature_sets: dict[str, FeatureSet]
    """Named feature sets; the first is the default."""
    frame_names: list[str]
    """Name of each frame (the image file stem); mask files are written under these names."""
    camera_to_worlds: Float[ndarray, "N 4 4"] | None = None
    """Camera poses (nerfstudio convention), when the source had them."""
    batches: list[int] = field(default_factory=list)
    """Frame offsets of the global-quantization batches, [num_batches + 1]."""
    metadata: dict[str, Any] = field(default_factory=dict)
    """Everything else: quantization config, image size of the source, images dir, producer."""
    feature_size: tuple[int, int] | None = None
    """(h, w) of the feature maps the file was quantized from when its label maps are finer; None: the labels'."""
    depth: DepthSet | None = None
    """Each view's depth and intrinsics (format 3; needs ``camera_to_worlds``), when the source had them."""

    def __post_init__(self) -> None:
        if self.feature_size is not None:
            self.feature_size = (int(self.feature_size[0]), int(self.feature_size[1]))
            if self.feature_size == tuple(self.labels.shape[1:]):
                self.feature_size = None
        self.validate()

    # ------------------------------------------------------------------ pinned API
    @property
    def num_frames(self) -> int:
        return int(self.labels.shape[0])

    @property
    def num_scales(self) -> int:
        return self.default_set.num_scales

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) of the label maps: of masks and decoded maps (the feature maps' unless :attr:`feature_size` says)."""
        return int(self.labels.shape[1]), int(self.labels.shape[2])

    @property
    def feature_map_size(self) -> tuple[int, int]:
        """(h, w) of the feature maps the file approximates (its label maps' unless they are finer)."""
        return self.feature_size if self.feature_size is not None else self.image_size

    @property
    def default_set(self) -> FeatureSet:
        return next(iter(self.feature_sets.values()))

    def feature_set(self, name: str | None = None) -> FeatureSet:
        """The named feature set (the default one for None)."""
        if name is None:
            return self.default_set
        if name not in self.feature_sets:
            raise KeyError(f"no feature set {name!r} in this VQ-FF; it has {list(self.feature_sets)}")
        return self.feature_sets[name]

    def frame_index(self, frame: int | str) -> int:
        """Index of a frame given by index or name."""
        if isinstance(frame, str):
            try:
                return self.frame_names.index(frame)
            except ValueError:
                raise KeyError(f"no frame named {frame!r}; names look like {self.frame_names[:3]}") from None
        if not -self.num_frames <= frame < self.num_frames:
            raise IndexError(f"frame {frame} out of range for {self.num_frames} frames")
        return int(frame) % self.num_frames

    def decode(self, frame: int | str, scale: int, feature_set: str | None = None) -> Float[ndarray, "H W D"]:
        """The quantized feature map of one frame at one scale, float32 [H, W, D]."""
        fs = self.feature_set(feature_set)
        i = self.frame_index(frame)
        if not -fs.num_scales <= scale < fs.num_scales:
            raise IndexError(f"scale {scale} out of range for {fs.num_scales} scales")
        scale = scale % fs.num_scales
        codes = fs.tables[i, scale].astype(np.int64) + int(fs.scale_offsets[scale])
        return fs.codebook[codes[self.labels[i].astype(np.int64)]].astype(np.float32)

    # ------------------------------------------------------------------ memory
    def memory_report(self) -> dict[str, Any]:
        """Bytes of each part as stored (label maps deflated, codebooks float16), per frame and in total, index bits (log2 of the codebook size, the paper's
        'bits/dim'), plus the size of the same maps uncompressed (float32) and as dense int32 index maps. The depth
        set, if any, is reported apart (``depth``, ``total_with_depth_bytes``): ``total_bytes`` is the feature
        field's."""
        n = max(1, self.num_frames)
        h, w = self.image_size
        label_bytes = int(encode_labels(self.labels)[0].nbytes)  # deflated, as on disk
        shared = label_bytes + self.superpixel_counts.nbytes
        sets = {}
        total = shared
        for name, fs in self.feature_sets.items():
            codebook_bytes = fs.codebook.size * 2  # float16 on disk
            table_bytes = fs.tables.nbytes
            total += codebook_bytes + table_bytes
            sets[name] = {
                "num_scales": fs.num_scales,
                "dim": fs.dim,
                "codebook_size": fs.codebook_size,
                "codebook_bytes": codebook_bytes,
                "table_bytes": table_bytes,
                "index_bits": math.log2(max(2, max(fs.scale_codebook_sizes() or [2]))),
                "uncompressed_float32_bytes": n * fs.num_scales * h * w * fs.dim * 4,
                "dense_int32_index_maps_plus_float32_codebook_bytes": n * fs.num_scales * h * w * 4
                + fs.codebook_size * fs.dim * 4,
            }
        depth = {}
        if self.depth is not None:
            # Apart from total_bytes / bytes_per_frame (the feature field, what the paper's memory compares).
            depth_bytes = self.depth.stored_bytes()
            depth = {
                "depth": {
                    "size": list(self.depth.size),
                    "views_with_depth": sum(self.depth.has_depth(i) for i in range(n)),
                    "bytes": depth_bytes,
                    "bytes_per_frame": depth_bytes / n,
                    "encoding": DEPTH_ENCODING,
                    "relative_error": DEPTH_RELATIVE_ERROR,
                },
                "total_with_depth_bytes": total + depth_bytes,
            }
        return {
            "num_frames": self.num_frames,
            "image_size": [h, w],
            "label_bytes": label_bytes,
            "label_memory_bytes": self.labels.nbytes,
            "count_bytes": self.superpixel_counts.nbytes,
            "total_bytes": total,
            "bytes_per_frame": total / n,
            "feature_sets": sets,
            **depth,
        }

    # ------------------------------------------------------------------ validation
    def validate(self) -> None:
        """Checks shapes and index ranges; raises :class:`VQFFFormatError` naming what is inconsistent."""
        if self.labels.ndim != 3:
            raise VQFFFormatError(f"labels must be [N, H, W], got {self.labels.shape}")
        if self.labels.dtype not in (np.uint16, np.int32) or self.superpixel_counts.dtype.kind not in "iu":
            raise VQFFFormatError(
                f"labels must be uint16/int32 and counts integers, got {self.labels.dtype}, {self.superpixel_counts.dtype}"
            )
        n = self.labels.shape[0]
        if n == 0 or self.labels.shape[1] == 0 or self.labels.shape[2] == 0:
            raise VQFFFormatError(f"a VQ-FF needs at least one frame of non-empty maps, got labels {self.labels.shape}")
        if self.superpixel_counts.ndim != 2 or self.superpixel_counts.shape[0] != n:
            raise VQFFFormatError(f"superpixel_counts must be [N={n}, S], got {self.superpixel_counts.shape}")
        s = self.superpixel_counts.shape[1]
        if len(self.frame_names) != n:
            raise VQFFFormatError(f"{len(self.frame_names)} frame names for {n} frames")
        for name in self.frame_names:
            check_frame_name(name)
        if len(set(self.frame_names)) != n:
            duplicate = next(name for name in self.frame_names if self.frame_names.count(name) > 1)
            raise VQFFFormatError(f"frame_names are not unique ({duplicate!r} is repeated)")
        _check_batches(self.batches, n)
        if self.camera_to_worlds is not None and self.camera_to_worlds.shape != (n, 4, 4):
            raise VQFFFormatError(f"camera_to_worlds must be [N={n}, 4, 4], got {self.camera_to_worlds.shape}")
        if self.depth is not None:
            if self.camera_to_worlds is None:
                raise VQFFFormatError("a depth set needs the views' poses (camera_to_worlds), and the file has none")
            self.depth.validate(n)
        if int(self.labels.max()) >= s or int(self.labels.min()) < 0:
            raise VQFFFormatError(
                f"labels span [{int(self.labels.min())}, {int(self.labels.max())}] but there are {s} superpixel slots"
            )
        h, w = self.labels.shape[1:]
        if self.feature_size is not None and not (1 <= self.feature_size[0] <= h and 1 <= self.feature_size[1] <= w):
            raise VQFFFormatError(f"feature_size {list(self.feature_size)} must be within the label maps' {h}x{w}")
        if (self.superpixel_counts.sum(axis=1) != h * w).any():
            raise VQFFFormatError("superpixel_counts do not add up to the pixels of each frame")
        if not self.feature_sets:
            raise VQFFFormatError("a VQ-FF needs at least one feature set")
        for name, fs in self.feature_sets.items():
            if fs.codebook.ndim != 2 or fs.codebook.dtype.kind != "f":
                raise VQFFFormatError(
                    f"set {name!r}: codebook must be a float [K, D], got {fs.codebook.dtype} {fs.codebook.shape}"
                )
            bad = ~np.isfinite(fs.codebook)
            if bad.any():
                rows = np.flatnonzero(bad.any(axis=1))
                raise VQFFFormatError(
                    f"set {name!r}: the codebook has {int(bad.sum())} NaN/Inf values in {rows.size} of "
                    f"{fs.codebook.shape[0]} codes (first: row {int(rows[0])}); the file is corrupt or was made from "
                    "non-finite features - quantize/export it again from finite features"
                )
            if fs.tables.dtype.kind not in "iu":
                raise VQFFFormatError(f"set {name!r}: tables must be integers, got {fs.tables.dtype}")
            if fs.tables.ndim != 3 or fs.tables.shape[0] != n or fs.tables.shape[2] != s:
                raise VQFFFormatError(f"set {name!r}: tables must be [N={n}, M, S={s}], got {fs.tables.shape}")
            m = fs.tables.shape[1]
            if len(fs.scales) != m:
                raise VQFFFormatError(f"set {name!r}: {len(fs.scales)} scale values for {m} scales")
            offsets = np.asarray(fs.scale_offsets)
            if offsets.shape != (m + 1,) or offsets[0] != 0 or offsets[-1] != fs.codebook.shape[0]:
                raise VQFFFormatError(f"set {name!r}: scale_offsets {offsets.tolist()} do not span the codebook")
            sizes = np.diff(offsets)
            if (sizes < 0).any():
                raise VQFFFormatError(f"set {name!r}: scale_offsets decrease")
            if n and m:
                table_max = fs.tables.reshape(n, m, s).max(axis=(0, 2))
                if (table_max.astype(np.int64) >= np.maximum(sizes, 1)).any():
                    raise VQFFFormatError(f"set {name!r}: a table points past its scale's codebook block")

    # ------------------------------------------------------------------ I/O
    def to_metadata(self) -> dict[str, Any]:
        size = {} if self.feature_size is None else {"feature_size": list(self.feature_size)}
        depth = {} if self.depth is None else {"depth": _depth_metadata(self.depth)}
        return {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION if self.depth is None else DEPTH_FORMAT_VERSION,
            "frame_names": list(self.frame_names),
            "image_size": list(self.image_size),
            "labels_dtype": str(self.labels.dtype),
            **size,
            "batches": list(self.batches),
            "feature_sets": [
                {"name": fs.name, "scales": [float(v) for v in fs.scales], "dim": fs.dim, "encoder": fs.encoder}
                for fs in self.feature_sets.values()
            ],
            "extra": self.metadata,
            **depth,
        }

    def save(self, path: str | os.PathLike) -> Path:
        """Writes the file atomically (temp file in the same directory, then rename)."""
        from safetensors.numpy import save

        path = Path(path)
        blob, offsets = encode_labels(self.labels)
        tensors: dict[str, ndarray] = {
            "labels_zlib": blob,
            "labels_zlib_offsets": offsets,
            "superpixel_counts": np.ascontiguousarray(self.superpixel_counts.astype(np.int32)),
        }
        if self.camera_to_worlds is not None:
            tensors["camera_to_worlds"] = np.ascontiguousarray(self.camera_to_worlds.astype(np.float32))
        for name, fs in self.feature_sets.items():
            tensors[f"sets/{name}/codebook"] = np.ascontiguousarray(fs.codebook.astype(np.float16))
            tensors[f"sets/{name}/scale_offsets"] = np.ascontiguousarray(fs.scale_offsets.astype(np.int64))
            tensors[f"sets/{name}/tables"] = np.ascontiguousarray(fs.tables)
        if self.depth is not None:
            tensors["depth/zlib"], tensors["depth/zlib_offsets"] = encode_depth(self.depth.maps)
            tensors["depth/intrinsics"] = np.ascontiguousarray(self.depth.intrinsics.astype(np.float32))
        data = save(tensors, metadata={_METADATA_KEY: json.dumps(self.to_metadata())})
        write_atomic(path, data)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> VQFeatureField:
        """Reads and validates a .vqff file. Never unpickles."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"VQ-FF file not found: {path}")
        header, tensors = _read_safetensors(path)
        meta = _parse_metadata(header, path)
        try:
            sets = {}
            for spec in meta["feature_sets"]:
                name = spec["name"]
                sets[name] = FeatureSet(
                    name=name,
                    codebook=tensors[f"sets/{name}/codebook"],
                    scale_offsets=tensors[f"sets/{name}/scale_offsets"],
                    tables=tensors[f"sets/{name}/tables"],
                    scales=[float(v) for v in spec["scales"]],
                    encoder=spec.get("encoder"),
                )
            if meta["version"] == 1:
                labels = tensors["labels"]
            else:
                labels = decode_labels(
                    tensors["labels_zlib"], tensors["labels_zlib_offsets"], meta["labels_dtype"], meta["image_size"]
                )
            depth = None
            if meta["version"] >= 3 and meta.get("depth") is not None:
                depth = DepthSet(
                    maps=decode_depth(tensors["depth/zlib"], tensors["depth/zlib_offsets"], meta["depth"]["size"]),
                    intrinsics=tensors["depth/intrinsics"],
                )
            vqff = cls(
                labels=labels,
                superpixel_counts=tensors["superpixel_counts"],
                feature_sets=sets,
                frame_names=list(meta["frame_names"]),
                camera_to_worlds=tensors.get("camera_to_worlds"),
                batches=list(meta.get("batches", [])),
                metadata=dict(meta.get("extra", {})),
                feature_size=tuple(meta["feature_size"]) if meta.get("feature_size") is not None else None,
                depth=depth,
            )
        except KeyError as e:
            raise VQFFFormatError(f"{path}: missing entry {e} - the file is incomplete or not a VQ-FF") from None
        except VQFFFormatError as e:
            raise VQFFFormatError(f"{path}: {e}") from None
        except (TypeError, ValueError) as e:
            raise VQFFFormatError(f"{path}: inconsistent contents ({e})") from None
        _check_metadata_against_tensors(meta, vqff, path)
        return vqff


def _depth_metadata(depth: DepthSet) -> dict[str, Any]:
    """The header's ``depth`` entry: how to read the depth tensors (a reader needs ``size``; the rest documents)."""
    return {
        "size": list(depth.size),
        "encoding": DEPTH_ENCODING,
        "kind": "ray",
        "relative_error": DEPTH_RELATIVE_ERROR,
        "frame": "camera_to_worlds (nerfstudio convention); extra.dataparser_transform/scale map it to the capture's",
    }


def check_frame_name(name: Any) -> None:
    """Refuses a frame name that is not a plain file name: frame names become output file names
    (``<output-dir>/<frame>.png`` of ``ns-vqff query``, ``lifting_masks/<frame>.png`` of ``ns-vqff composite``), so a
    name with a path separator, ``.``/``..`` or an empty name would write outside the output folder."""
    if not isinstance(name, str) or not name or name in (".", "..") or any(c in name for c in ("/", "\\", "\0")):
        raise VQFFFormatError(
            f"frame_names holds {name!r}, which is not a plain file name (empty, '.', '..', or with a path separator "
            "or NUL); frame names become output file names, so the file is refused - quantize/export it again"
        )


def _check_batches(batches: Sequence[Any], num_frames: int) -> None:
    """``batches`` is empty (unknown) or frame offsets 0 = b_0 < b_1 < ... < b_B = N."""
    if not batches:
        return
    ok = all(isinstance(b, int) and not isinstance(b, bool) for b in batches)
    if not ok or batches[0] != 0 or batches[-1] != num_frames or any(a >= b for a, b in itertools.pairwise(batches)):
        raise VQFFFormatError(
            f"metadata 'batches' {list(batches)[:8]} are not increasing frame offsets from 0 to the {num_frames} "
            "frames; the header was edited or the file is corrupt - quantize/export it again"
        )


def _check_batch_codes(vqff: VQFeatureField, path: Path) -> None:
    """Each global-quantization batch has its own block of codes, after the previous batch's (see
    :func:`vqff_ns.quantize.quantizer.assemble`): batch boundaries that cut elsewhere were not written with the file."""
    b = vqff.batches
    if len(b) <= 2:
        return
    valid = (vqff.superpixel_counts > 0)[:, None]  # [N, 1, S]
    for fs in vqff.feature_sets.values():
        t = fs.tables
        lo = np.where(valid, t, np.iinfo(t.dtype).max).min(axis=2)  # [N, M]: lowest code of each frame and scale
        hi = np.where(valid, t, 0).max(axis=2)
        for start, mid, end in zip(b[:-2], b[1:-1], b[2:], strict=True):
            if (hi[start:mid].max(axis=0) >= lo[mid:end].min(axis=0)).any():
                raise VQFFFormatError(
                    f"{path}: metadata 'batches' {b[:8]} do not match the codes of set {fs.name!r} (frames before and "
                    f"after frame {mid} share codes); the header was edited or the file is corrupt - quantize/export "
                    "it again"
                )


def _check_metadata_against_tensors(meta: dict[str, Any], vqff: VQFeatureField, path: Path) -> None:
    """Header fields that restate the tensors must agree with them (a hand-edited header fails here)."""
    h, w = vqff.image_size
    if "image_size" in meta and meta["image_size"] != [h, w]:
        raise VQFFFormatError(
            f"{path}: metadata 'image_size' {meta['image_size']} disagrees with the label maps ({h}x{w}); the header "
            "was edited or the file is corrupt - quantize/export it again"
        )
    for spec in meta["feature_sets"]:
        fs = vqff.feature_sets[spec["name"]]
        if "dim" in spec and spec["dim"] != fs.dim:
            raise VQFFFormatError(
                f"{path}: metadata 'dim' of feature set {fs.name!r} is {spec['dim']!r} but its codebook is "
                f"{fs.dim}-d; the header was edited or the file is corrupt - quantize/export it again"
            )
    _check_batch_codes(vqff, path)
    threshold = vqff.metadata.get("query_threshold")
    if threshold is not None and (
        not isinstance(threshold, int | float) or isinstance(threshold, bool) or not 0.0 <= threshold < 1.0
    ):
        raise VQFFFormatError(
            f"{path}: metadata 'query_threshold' {threshold!r} is not a relevancy threshold in [0, 1); pass "
            "--threshold explicitly or quantize/export the file again"
        )

    scene = vqff.metadata.get(SCENE_KEY)
    if scene is not None:
        hashes = scene.get("frame_sha256") if isinstance(scene, dict) else None
        if (
            not isinstance(hashes, dict)
            or scene.get("num_frames") != vqff.num_frames
            or not set(hashes) <= set(vqff.frame_names)
        ):
            raise VQFFFormatError(
                f"{path}: metadata 'scene' (the frames' identity record) does not describe this file's "
                f"{vqff.num_frames} frames; the header was edited or the file is corrupt - quantize/export it again"
            )
