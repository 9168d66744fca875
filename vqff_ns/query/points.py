"""Where a prompt is in 3D: every view's relevancy (an instant VQ-FF query) lifted by its depth into world points.

Each view's pixel (at the depth map's resolution) takes the relevancy of the superpixel under its centre at the view's
chosen scale (:class:`~vqff_ns.query.masks.QueryResult`), and is back-projected with its along-ray depth and the
file's pose and intrinsics (:class:`~vqff_ns.vqff.DepthSet`); the points are mapped to the capture's frame (the
dataparser's transform and scale undone) and fused in a voxel grid: per voxel the mean position, each view's mean
relevancy, the mean over views and the number of views that saw it and that agree (their mean above the threshold).
Nothing is rendered.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from jaxtyping import Bool, Float, Int, UInt8
from numpy import ndarray

from vqff_ns.errors import InputError
from vqff_ns.query.masks import QueryResult
from vqff_ns.vqff import VQFeatureField

VOXEL_PIXELS = 2.0
"""The default voxel is this many pixels' footprint at the views' median depth (see :func:`default_voxel_size`)."""
_KEY_BITS = 21
_KEY_LIMIT = 1 << (_KEY_BITS - 1)


@dataclass
class RelevancyPoints:
    """The fused voxels of a prompt's relevancy, in the capture's world frame (see :func:`capture_transform`)."""

    xyz: Float[ndarray, "P 3"]
    """Mean position of the samples in each voxel (float32, capture frame)."""
    relevancy: Float[ndarray, " P"]
    """Mean over the views that saw the voxel of each view's mean relevancy there."""
    views: Int[ndarray, " P"]
    """Views that saw the voxel."""
    agreeing_views: Int[ndarray, " P"]
    """Views whose mean relevancy in the voxel is above the threshold."""
    keep: Bool[ndarray, " P"]
    """The object's voxels: relevancy above the threshold and at least ``min_views`` agreeing views."""
    threshold: float
    min_views: int
    voxel_size: float
    """Edge of a voxel in capture units."""
    skipped_views: list[str] = field(default_factory=list)
    """Views without a finite depth or pose (not used)."""
    samples: int = 0
    """Back-projected pixels (finite depth) over all used views."""

    @property
    def kept(self) -> Float[ndarray, "K 3"]:
        return self.xyz[self.keep]

    def box(self) -> tuple[Float[ndarray, " 3"], Float[ndarray, " 3"]] | None:
        """Axis-aligned (min, max) corners of the kept points; None without any."""
        if not self.keep.any():
            return None
        return self.kept.min(axis=0), self.kept.max(axis=0)

    def centroid(self) -> Float[ndarray, " 3"] | None:
        """Mean of the kept points; None without any."""
        return self.kept.mean(axis=0) if self.keep.any() else None

    def summary(self) -> dict[str, Any]:
        box, centroid = self.box(), self.centroid()
        return {
            "points": int(self.keep.sum()),
            "voxels": len(self.xyz),
            "threshold": self.threshold,
            "min_views": self.min_views,
            "voxel_size": self.voxel_size,
            "box_min": None if box is None else box[0].tolist(),
            "box_max": None if box is None else box[1].tolist(),
            "centroid": None if centroid is None else centroid.tolist(),
            "skipped_views": list(self.skipped_views),
            "samples": self.samples,
            "frame": "capture (dataparser transform and scale undone)",
        }


def unit_rays(intrinsics: Float[ndarray, " 4"], size: tuple[int, int]) -> Float[ndarray, "h w 3"]:
    """Unit directions in the camera frame (nerfstudio: x right, y up, looking along -z) through the pixel centres
    of an (h, w) view with fx, fy, cx, cy, as nerfstudio's ``Cameras.generate_rays`` makes them."""
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    h, w = size
    x = (np.arange(w, dtype=np.float64) + 0.5 - cx) / fx
    y = -(np.arange(h, dtype=np.float64) + 0.5 - cy) / fy
    gx, gy = np.meshgrid(x, y)
    d = np.stack([gx, gy, -np.ones_like(gx)], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def backproject(
    depth: Float[ndarray, "h w"], intrinsics: Float[ndarray, " 4"], camera_to_world: Float[ndarray, "4 4"]
) -> Float[ndarray, "h w 3"]:
    """o + depth * d of every pixel: d the pixel centre's unit ray rotated into the world, depth along it (NaN/inf
    depth gives non-finite points)."""
    c2w = np.asarray(camera_to_world, dtype=np.float64)
    rays = unit_rays(intrinsics, depth.shape) @ c2w[:3, :3].T
    with np.errstate(invalid="ignore"):
        return c2w[:3, 3] + rays * np.asarray(depth, dtype=np.float64)[..., None]


def capture_transform(metadata: dict[str, Any]) -> tuple[Float[ndarray, "3 4"], float]:
    """The dataparser's ``transform`` [3, 4] and ``scale`` a file recorded (``ns-vqff export``: nerfstudio maps a
    capture point p to ``scale * (transform @ [p, 1])``); identity and 1 when it recorded none (its poses are the
    capture's: ``ns-vqff quantize --cameras``)."""
    transform = np.asarray(metadata.get("dataparser_transform", np.eye(4)[:3]), dtype=np.float64)
    scale = float(metadata.get("dataparser_scale", 1.0))
    if transform.shape == (4, 4):
        transform = transform[:3]
    if transform.shape != (3, 4) or not np.isfinite(transform).all() or not np.isfinite(scale) or scale <= 0:
        raise InputError(
            f"the file's dataparser_transform {transform.tolist()} / dataparser_scale {scale} is not a [3, 4] "
            "transform and a scale > 0; export the run again"
        )
    return transform, scale


def to_capture_frame(
    points: Float[ndarray, "*P 3"], transform: Float[ndarray, "3 4"], scale: float
) -> Float[ndarray, "*P 3"]:
    """Points of the dataparser's frame back in the capture's: ``inverse(transform) @ (p / scale)``."""
    rotation, translation = transform[:, :3], transform[:, 3]
    return (np.asarray(points, dtype=np.float64) / scale - translation) @ np.linalg.inv(rotation).T


def to_dataparser_frame(
    points: Float[ndarray, "*P 3"], transform: Float[ndarray, "3 4"], scale: float
) -> Float[ndarray, "*P 3"]:
    """Points of the capture's frame in the dataparser's (nerfstudio's world, where its viewer draws the training
    cameras): ``scale * (transform @ [p, 1])``, the inverse of :func:`to_capture_frame`."""
    rotation, translation = transform[:, :3], transform[:, 3]
    return scale * (np.asarray(points, dtype=np.float64) @ rotation.T + translation)


def default_voxel_size(vqff: VQFeatureField, scale: float = 1.0) -> float:
    """:data:`VOXEL_PIXELS` pixels' footprint (depth / focal length) at the median depth over the views, in
    capture units (depths divided by the dataparser ``scale``)."""
    depth = vqff.depth
    medians = []
    for i in range(vqff.num_frames):
        d = depth.maps[i, ::4, ::4].astype(np.float32)
        d = d[np.isfinite(d) & (d > 0)]
        if d.size:
            medians.append(float(np.median(d)) / float(np.mean(depth.intrinsics[i, :2])))
    if not medians:
        raise InputError("no view of the file has a finite depth: there is nothing to back-project")
    return VOXEL_PIXELS * float(np.median(medians)) / scale


def _pixel_lookup(label_size: tuple[int, int], depth_size: tuple[int, int]) -> tuple[ndarray, ndarray]:
    """Rows and columns of the label map under each depth pixel's centre (the same pixel-centre rule as the
    quantizer's finer label maps)."""
    (hl, wl), (hd, wd) = label_size, depth_size
    rows = np.minimum(((np.arange(hd) + 0.5) * hl / hd).astype(np.int64), hl - 1)
    cols = np.minimum(((np.arange(wd) + 0.5) * wl / wd).astype(np.int64), wl - 1)
    return rows, cols


def _voxel_keys(points: Float[ndarray, "P 3"], voxel_size: float) -> Int[ndarray, " P"]:
    cells = np.floor(points / voxel_size).astype(np.int64)
    if cells.size and (np.abs(cells).max() >= _KEY_LIMIT):
        raise InputError(
            f"--voxel-size {voxel_size:g} makes more than {2 * _KEY_LIMIT} voxels along an axis of the scene; "
            "give a larger --voxel-size"
        )
    cells += _KEY_LIMIT
    return (cells[:, 0] << (2 * _KEY_BITS)) | (cells[:, 1] << _KEY_BITS) | cells[:, 2]


def relevancy_points(
    vqff: VQFeatureField,
    result: QueryResult,
    threshold: float,
    *,
    min_views: int = 2,
    voxel_size: float | None = None,
    on_view: Callable[[int], None] | None = None,
) -> RelevancyPoints:
    """Back-projects every view's relevancy (``result``, a query of ``vqff``) with its depth and fuses the points.

    Args:
        threshold: a view agrees on a voxel when its mean relevancy there is above it; kept voxels need a mean above
            it too.
        min_views: agreeing views a kept voxel needs (>= 1).
        voxel_size: voxel edge in capture units (default: :func:`default_voxel_size`).
        on_view: called with each view's index once it is fused (a progress bar).

    Raises:
        InputError: a file without a depth set, a ``result`` of another file, bad ``min_views`` / ``voxel_size``.

    Views without a finite depth or pose are skipped with one warning naming them; pixels of non-finite or
    non-positive depth (the sky) are left out.
    """
    if vqff.depth is None:
        raise InputError(
            "the file has no depth set, so its relevancy has no place in 3D: export the run again (depth is stored "
            "by default unless --no-depth), or quantize with --depth-dir DIR --cameras transforms.json"
        )
    if result.num_frames != vqff.num_frames or tuple(result.labels.shape) != tuple(vqff.labels.shape):
        raise InputError("the query result is of another file than the one whose depth is back-projected")
    if int(min_views) < 1:
        raise InputError(f"--min-views must be >= 1, got {min_views}")
    transform, scale = capture_transform(vqff.metadata)
    if voxel_size is None:
        voxel_size = default_voxel_size(vqff, scale)
    if not np.isfinite(voxel_size) or voxel_size <= 0:
        raise InputError(f"--voxel-size must be a length > 0 in the capture's units, got {voxel_size}")
    depth = vqff.depth
    rows, cols = _pixel_lookup(vqff.image_size, depth.size)
    rays = {}  # unit rays per distinct intrinsics (usually one camera for every view)
    keys_, rel_, n_, xyz_ = [], [], [], []
    skipped, samples = [], 0
    for i in range(vqff.num_frames):
        d = depth.maps[i].astype(np.float32)
        valid = np.isfinite(d) & (d > 0)
        c2w = vqff.camera_to_worlds[i]
        if not valid.any() or not np.isfinite(c2w).all():
            skipped.append(vqff.frame_names[i])
            if on_view is not None:
                on_view(i)
            continue
        k = tuple(float(v) for v in depth.intrinsics[i])
        if k not in rays:
            rays[k] = unit_rays(np.asarray(k), depth.size)
        directions = rays[k][valid] @ np.asarray(c2w[:3, :3], dtype=np.float64).T
        points = to_capture_frame(c2w[:3, 3] + directions * d[valid][:, None].astype(np.float64), transform, scale)
        labels = vqff.labels[i][rows[:, None], cols[None, :]][valid].astype(np.int64)
        rel = result.chosen_superpixel_relevancy[i][labels].astype(np.float64)
        keys, inverse = np.unique(_voxel_keys(points, voxel_size), return_inverse=True)
        count = np.bincount(inverse, minlength=len(keys))
        keys_.append(keys)
        rel_.append(np.bincount(inverse, rel, minlength=len(keys)) / count)
        n_.append(count)
        xyz_.append(np.stack([np.bincount(inverse, points[:, a], minlength=len(keys)) for a in range(3)], axis=1))
        samples += int(valid.sum())
        if on_view is not None:
            on_view(i)
    if skipped:
        warnings.warn(
            f"{len(skipped)} of {vqff.num_frames} views have no finite depth or pose and were skipped: "
            f"{', '.join(skipped[:5])}{', ...' if len(skipped) > 5 else ''}",
            stacklevel=2,
        )
    if not keys_:
        raise InputError("no view of the file has a finite depth and pose: there is nothing to back-project")
    keys, inverse = np.unique(np.concatenate(keys_), return_inverse=True)
    view_rel = np.concatenate(rel_)
    counts = np.concatenate(n_).astype(np.float64)
    views = np.bincount(inverse, minlength=len(keys))
    mean_rel = np.bincount(inverse, view_rel, minlength=len(keys)) / views
    agreeing = np.bincount(inverse, (view_rel > threshold).astype(np.float64), minlength=len(keys)).astype(np.int64)
    sums = np.concatenate(xyz_)
    n = np.bincount(inverse, counts, minlength=len(keys))
    xyz = np.stack([np.bincount(inverse, sums[:, a], minlength=len(keys)) / n for a in range(3)], axis=1)
    return RelevancyPoints(
        xyz=xyz.astype(np.float32),
        relevancy=mean_rel.astype(np.float32),
        views=views.astype(np.int64),
        agreeing_views=agreeing,
        keep=(mean_rel > threshold) & (agreeing >= int(min_views)),
        threshold=float(threshold),
        min_views=int(min_views),
        voxel_size=float(voxel_size),
        skipped_views=skipped,
        samples=samples,
    )


def relevancy_colours(relevancy: Float[ndarray, " P"], threshold: float) -> UInt8[ndarray, "P 3"]:
    """Turbo colours of relevancy clipped to [threshold, 1], as the query's heat-map overlays."""
    from matplotlib import colormaps

    scaled = np.clip((relevancy - threshold) / max(1e-6, 1.0 - threshold), 0.0, 1.0)
    return (colormaps["turbo"](scaled)[..., :3] * 255 + 0.5).astype(np.uint8)
