"""Masks vs ground-truth instance masks, the VQ-FF and the uncompressed maps side by side (issue 18: the gap that
compression costs, tracked by ``ns-vqff eval`` for any scene with ground truth)."""

from __future__ import annotations

import statistics
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from vqff_ns.eval.metrics import mask_iou
from vqff_ns.quantize.local import nearest_cells

if TYPE_CHECKING:
    from vqff_ns.eval.config import EvalConfig
    from vqff_ns.eval.sources import EvalSource


def upsample_mask(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Nearest upsampling of a mask to (H, W): each pixel takes the cell its centre falls in
    (:func:`~vqff_ns.quantize.local.nearest_cells`, the same cells as the quantizer's 'area' weights)."""
    h, w = mask.shape
    if (h, w) == tuple(size):
        return mask
    rows = nearest_cells(size[0], h)
    cols = nearest_cells(size[1], w)
    return mask[rows[:, None], cols[None, :]]


@dataclass
class MaskTruth:
    """Ground-truth instance masks of a scene: ids per view at the image's resolution, and the queried instances."""

    instance_ids: Any
    """frame index -> instance id map [H, W] (image resolution)."""
    embeddings: np.ndarray
    """[K, D] embedding of every instance (the scene negatives of instance k are all the others)."""
    queried: list[int]
    """Instance ids queried (the objects)."""
    description: str


class MaskIoUAccumulator:
    """Mask IoU vs ground-truth instance masks, VQ-FF and uncompressed maps side by side, per negative set.

    For each queried instance, two queries (threshold 0.5): scene negatives (every other instance's embedding) and
    generic negatives (4 fixed random unit vectors, stand-ins for LERF's canonical phrases). Both masks are compared at
    the ground truth's resolution (nearest upsampling: the VQ-FF's from its label maps, the uncompressed maps' from
    their feature pixels), over (instance, view) pairs where the instance covers at least ``min_pixels`` feature pixels.
    """

    def __init__(self, truth: MaskTruth, views: list[int], dim: int, min_pixels: int, device, threshold: float = 0.5):
        from vqff_ns.eval.metrics import generic_negatives

        self.truth, self.views, self.min_pixels, self.threshold = truth, list(views), min_pixels, threshold
        self.device = device
        generic = generic_negatives(dim)
        e = truth.embeddings
        self.queries = [
            (p, k, e[k], neg) for k in truth.queried for p, neg in (("scene", np.delete(e, k, 0)), ("generic", generic))
        ]
        self.ious: dict[str, dict[str, list[float]]] = {
            p: {"vqff": [], "uncompressed": []} for p in ("scene", "generic")
        }
        self._vqff_masks: dict[tuple[str, int, int], np.ndarray] = {}
        self._ids_view, self._ids = -1, np.zeros((0, 0))

    def _gt(self, i: int, k: int, feature_size: tuple[int, int]) -> np.ndarray | None:
        if self._ids_view != i:  # one lookup per view (the synthetic scene casts its rays for it)
            self._ids_view, self._ids = i, np.asarray(self.truth.instance_ids(i))
        ids = self._ids
        mask = ids == k
        scale = (ids.shape[0] * ids.shape[1]) / float(feature_size[0] * feature_size[1])
        return mask if mask.sum() >= self.min_pixels * scale else None

    def add_vqff(self, vqff, set_name: str) -> None:
        from vqff_ns.query.masks import QueryEngine

        engine = QueryEngine(vqff, feature_set=set_name, device=self.device)
        for protocol, k, pos, neg in self.queries:
            result = engine.query(pos, neg, threshold=self.threshold)
            for i in self.views:
                self._vqff_masks[(protocol, k, i)] = result.mask(i)
        self._feature_size = vqff.feature_map_size

    def add_dense(self, i: int, features) -> None:
        """One view's uncompressed maps [M, h, w, D]: the same queries, scored against the ground truth."""
        from vqff_ns.query.baseline import query_maps

        h, w = features.shape[1:3]
        maps = features.to(self.device).float()
        for protocol, k, pos, neg in self.queries:
            gt = self._gt(i, k, (h, w))
            if gt is None:
                continue
            _, _, rel, _ = query_maps(maps, torch.from_numpy(pos), torch.from_numpy(neg))
            dense = (rel > self.threshold).numpy()
            vq = self._vqff_masks[(protocol, k, i)]
            self.ious[protocol]["uncompressed"].append(mask_iou(upsample_mask(dense, gt.shape), gt))
            self.ious[protocol]["vqff"].append(mask_iou(upsample_mask(vq, gt.shape), gt))

    def report(self) -> dict[str, Any]:
        out: dict[str, Any] = {"ground_truth": self.truth.description, "threshold": self.threshold}
        for protocol, methods in self.ious.items():
            if not methods["vqff"]:
                continue
            vq, dense = statistics.fmean(methods["vqff"]), statistics.fmean(methods["uncompressed"])
            out[f"{protocol}_negatives"] = {
                "vqff": vq,
                "uncompressed": dense,
                "gap": vq - dense,
                "pairs": len(methods["vqff"]),
            }
        if "scene_negatives" not in out:
            return {"skipped": f"no instance covers {self.min_pixels} feature pixels in any evaluated view"}
        return out


def mask_truth(config: EvalConfig, vqff, source: EvalSource) -> MaskTruth | str:
    """Ground-truth instance masks for the mask-IoU comparison, or the reason there are none."""
    loc = config.localization
    if config.synthetic:
        scene = source.extra["scene"]

        def ids(i: int) -> np.ndarray:
            return scene.render_frame(i).instance_ids

        queried = list(range(2, len(scene.instance_names)))
        return MaskTruth(ids, scene.embeddings, queried, "synthetic scene's instance ids (image resolution)")
    if loc.synthetic_gt is not None:
        from vqff_ns.synthetic import load_ground_truth

        gt = load_ground_truth(loc.synthetic_gt)
        lookup = {n: i for i, n in enumerate(gt.frame_names)}
        if any(n not in lookup for n in vqff.frame_names):
            return f"{loc.synthetic_gt} has no ground truth for some of the VQ-FF's frames"

        def ids(i: int) -> np.ndarray:
            return gt.instance_ids(lookup[vqff.frame_names[i]])

        queried = list(range(2, len(gt.instance_names)))
        return MaskTruth(ids, gt.embeddings(), queried, f"instance ids of {loc.synthetic_gt} (image resolution)")
    return "no ground-truth instance masks (--synthetic or --localization.synthetic-gt)"
