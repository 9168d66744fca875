"""3D-OVS (Liu et al., NeurIPS 2023): its LLFF-style scenes converted to nerfstudio, and mIoU over the classes.

A scene of the 3D-OVS release (the layout its data loader documents, ``dataLoader/llff.py`` of
github.com/Kunhao-Liu/3D-OVS)::

    <scene>/images/...                     the frames (sorted by file name: frame i is the i-th file)
    <scene>/segmentations/classes.txt      one class per line (the text prompts); sorted, as 3D-OVS sorts them
    <scene>/segmentations/<view>/<class>.png   a binary mask (255 = the class) of every class in each labelled view;
                                           <view> is the view's index among the sorted images ("00", "03", ...)
    <scene>/poses_bounds.npy               LLFF poses: [N, 17] = a 3 x 5 matrix per image, flattened row-major
                                           (rotation columns [down, right, back], translation, and the column
                                           [height, width, focal] of the original images), then near and far

:func:`poses_bounds_to_transforms` writes nerfstudio's ``transforms.json`` (axes turned to nerfstudio's [right, up,
back]: x = LLFF's second column, y = minus its first, z = its third; focal rescaled to the actual image size), so
the scene trains with ``ns-train <method> --data <scene>``.

The evaluation follows 3D-OVS's ``evaluation_segmentation_test``: per labelled view, every pixel takes the class whose
text embedding has the highest cosine similarity with its feature; per class the IoU of that one-hot prediction with
the class's mask (0 when both are empty, as ``sklearn.metrics.jaccard_score``); a view's mIoU is the mean over
classes, the scene's the mean over views; accuracy is the fraction of pixels whose one-hot row equals the masks' row
(sklearn's multi-label accuracy). Masks are resized (nearest) to the map resolution, as 3D-OVS resizes them to its
training resolution: each side at its own (a VQ-FF with finer labels than features, ``--preset lossless``, is scored
at its label maps' size, the uncompressed maps at theirs). Our maps are multi-scale: a class is scored at ``scale``, or by default at the scale where its
cosine peaks highest in the view (LERF's choice of scale).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from jaxtyping import Bool, Float, Int
from numpy import ndarray
from torch import Tensor

from vqff_ns.eval.lerf_ovs import check_same_aspect
from vqff_ns.io import write_atomic

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")

LLFF_TO_NERFSTUDIO = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
"""Right-multiplied on LLFF's rotation columns [down, right, back]: gives [right, up, back] = [c1, -c0, c2]."""


# ---------------------------------------------------------------------- poses
def llff_to_nerfstudio(poses: Float[ndarray, "N 3 4"]) -> Float[ndarray, "N 4 4"]:
    """LLFF camera-to-worlds ([down, right, back] columns) as nerfstudio/OpenGL ones ([right, up, back])."""
    poses = np.asarray(poses, dtype=np.float64)
    out = np.tile(np.eye(4), (len(poses), 1, 1))
    out[:, :3, :3] = poses[:, :3, :3] @ LLFF_TO_NERFSTUDIO
    out[:, :3, 3] = poses[:, :3, 3]
    return out


def nerfstudio_to_llff(camera_to_worlds: Float[ndarray, "N 4 4"]) -> Float[ndarray, "N 3 4"]:
    """The inverse of :func:`llff_to_nerfstudio`: [right, up, back] -> [down, right, back] = [-c1, c0, c2]."""
    c2w = np.asarray(camera_to_worlds, dtype=np.float64)
    out = np.empty((len(c2w), 3, 4))
    out[:, :, :3] = c2w[:, :3, :3] @ LLFF_TO_NERFSTUDIO.T
    out[:, :, 3] = c2w[:, :3, 3]
    return out


def write_poses_bounds(
    path: Path, camera_to_worlds: Float[ndarray, "N 4 4"], hwf: tuple[float, float, float], bounds: ndarray
) -> Path:
    """Writes LLFF's ``poses_bounds.npy`` from nerfstudio poses, one (height, width, focal) and [N, 2] near/far."""
    poses = nerfstudio_to_llff(camera_to_worlds)
    n = len(poses)
    hwf_col = np.broadcast_to(np.asarray(hwf, dtype=np.float64)[None, :, None], (n, 3, 1))
    mats = np.concatenate([poses, hwf_col], axis=2).reshape(n, 15)
    bounds = np.broadcast_to(np.asarray(bounds, dtype=np.float64), (n, 2))
    np.save(path, np.concatenate([mats, bounds], axis=1))
    return path


def read_poses_bounds(path: Path) -> tuple[Float[ndarray, "N 3 4"], Float[ndarray, "N 3"], Float[ndarray, "N 2"]]:
    """LLFF poses [N, 3, 4] (LLFF axes), hwf [N, 3] and bounds [N, 2] of a ``poses_bounds.npy``."""
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable .npy ({e})") from None
    if data.ndim != 2 or data.shape[1] != 17:
        raise ValueError(f"{path}: LLFF poses_bounds must be [N, 17], got {data.shape}")
    mats = data[:, :15].reshape(-1, 3, 5)
    return mats[:, :, :4], mats[:, :, 4], data[:, 15:]


def _image_paths(scene: Path) -> list[Path]:
    folder = scene / "images"
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder} not found: a 3D-OVS scene holds images/, segmentations/, poses_bounds.npy")
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        raise ValueError(f"{folder}: no images")
    return paths


def poses_bounds_to_transforms(scene_dir: str | Path, output: str | Path | None = None) -> Path:
    """Converts a 3D-OVS (LLFF) scene to nerfstudio's ``transforms.json`` (default: ``<scene>/transforms.json``).

    One pinhole camera for all frames (LLFF shares intrinsics): focal from the hwf column rescaled to the images'
    actual width, principal point at the centre. Near/far go to each frame's ``bounds`` (nerfstudio ignores them)."""
    from PIL import Image

    scene = Path(scene_dir)
    path = scene / "poses_bounds.npy"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: a 3D-OVS scene holds LLFF poses in poses_bounds.npy")
    poses, hwf, bounds = read_poses_bounds(path)
    images = _image_paths(scene)
    if len(images) != len(poses):
        raise ValueError(f"{scene}: {len(images)} images but {len(poses)} poses in poses_bounds.npy")
    with Image.open(images[0]) as im:
        w, h = im.size
    h0, w0, focal = (float(v) for v in hwf[0])
    if abs(h0 * w - w0 * h) > max(h0, w0):  # the images are a resize of the posed ones, so aspect ratios agree
        raise ValueError(f"{scene}: images are {w}x{h} but poses_bounds.npy says {w0:g}x{h0:g} (another aspect ratio)")
    fl = focal * w / w0
    c2w = llff_to_nerfstudio(poses)
    data = {
        "camera_model": "OPENCV",
        "fl_x": fl,
        "fl_y": fl,
        "cx": w / 2.0,
        "cy": h / 2.0,
        "w": w,
        "h": h,
        "k1": 0.0,
        "k2": 0.0,
        "p1": 0.0,
        "p2": 0.0,
        "frames": [
            {
                "file_path": f"images/{p.name}",
                "transform_matrix": m.tolist(),
                "bounds": [float(b) for b in bnd],
            }
            for p, m, bnd in zip(images, c2w, bounds, strict=True)
        ],
    }
    out = Path(output) if output is not None else scene / "transforms.json"

    write_atomic(out, json.dumps(data, indent=2).encode())
    return out


# ---------------------------------------------------------------------- segmentations
@dataclass
class OVSView:
    """One labelled view: its image and a mask per class."""

    index: int
    """Position of the image among the sorted images (the folder's number)."""
    name: str
    """Image stem: the frame's name in a VQ-FF of the scene."""
    masks: dict[str, Path] = field(default_factory=dict)
    """Class -> its mask file."""


@dataclass
class OVSScene:
    scene_dir: Path
    classes: list[str]
    """Sorted class names (prompts)."""
    image_names: list[str]
    """Stems of the sorted images."""
    views: list[OVSView]

    def load_masks(self, view: OVSView, size: tuple[int, int] | None = None) -> Bool[ndarray, "C H W"]:
        """The view's masks in ``classes`` order (255 = the class, as 3D-OVS reads them), resized (nearest) to
        ``size`` = (H, W) when given; a mask of another aspect ratio than ``size`` raises ValueError."""
        from PIL import Image

        out = []
        for c in self.classes:
            with Image.open(view.masks[c]) as im:
                im = im.convert("L")
                if size is not None:
                    check_same_aspect(size, (im.size[1], im.size[0]), f"3D-OVS {view.masks[c]}")
                if size is not None and im.size != (size[1], size[0]):
                    im = im.resize((size[1], size[0]), Image.NEAREST)
                out.append(np.asarray(im) == 255)
        return np.stack(out)


def load_ovs3d(scene_dir: str | Path) -> OVSScene:
    """Reads a 3D-OVS scene's classes and segmentations (layout in the module docstring)."""
    scene = Path(scene_dir)
    seg = scene / "segmentations"
    classes_file = seg / "classes.txt"
    if not classes_file.is_file():
        raise FileNotFoundError(
            f"{classes_file} not found: --ovs3d.scene-dir must be a 3D-OVS scene (images/, segmentations/classes.txt, "
            "segmentations/<view>/<class>.png, poses_bounds.npy)"
        )
    classes = sorted({line.strip() for line in classes_file.read_text().splitlines() if line.strip()})
    if not classes:
        raise ValueError(f"{classes_file}: no classes")
    images = _image_paths(scene)
    views = []
    for folder in sorted((p for p in seg.iterdir() if p.is_dir()), key=lambda p: p.name):
        if not folder.name.isdigit():
            raise ValueError(f"{folder}: segmentation folders are named by view index (00, 03, ...)")
        index = int(folder.name)
        if index >= len(images):
            raise ValueError(f"{folder}: view {index} but images/ holds only {len(images)} images")
        masks = {c: folder / f"{c}.png" for c in classes}
        absent = [c for c, p in masks.items() if not p.is_file()]
        if absent:
            raise ValueError(f"{folder}: no mask for the classes {absent[:5]} (3D-OVS has one per class per view)")
        views.append(OVSView(index, images[index].stem, masks))
    if not views:
        raise ValueError(f"{seg}: no labelled views (segmentations/<view>/<class>.png)")
    return OVSScene(scene, classes, [p.stem for p in images], views)


# ---------------------------------------------------------------------- scores
def class_scores_dense(features: Float[Tensor, "M H W D"], text: Float[Tensor, "C D"]) -> Float[Tensor, "C M H W"]:
    """Cosine similarity of every pixel at every scale with each class embedding."""
    f = torch.nn.functional.normalize(features.float(), dim=-1)
    t = torch.nn.functional.normalize(text.float().to(f.device), dim=-1)
    return torch.einsum("mhwd,cd->cmhw", f, t)


def class_scores_vqff(feature_set, labels: Int[ndarray, "H W"], frame: int, text: Float[Tensor, "C D"]):
    """:func:`class_scores_dense` through the VQ-FF: the codebook scored once per class, read through the tables."""
    codebook = torch.nn.functional.normalize(torch.from_numpy(feature_set.codebook.astype(np.float32)), dim=-1)
    t = torch.nn.functional.normalize(text.float(), dim=-1)
    per_code = t @ codebook.T  # [C, K]
    codes = torch.from_numpy(feature_set.global_codes([frame])[0])  # [M, S]
    per_superpixel = per_code[:, codes]  # [C, M, S]
    return per_superpixel[:, :, torch.from_numpy(labels.astype(np.int64))]  # [C, M, H, W]


def predict_classes(scores: Float[Tensor, "C M H W"], scale: int | None = None) -> Int[ndarray, "H W"]:
    """Per pixel the class of highest cosine; each class at ``scale`` or at the scale where it peaks highest."""
    if scale is None:
        best = scores.flatten(2).amax(dim=2).argmax(dim=1)  # [C]
        per_class = scores[torch.arange(scores.shape[0]), best]
    else:
        per_class = scores[:, scale]
    return per_class.argmax(dim=0).cpu().numpy()


def view_iou(pred: Int[ndarray, "H W"], masks: Bool[ndarray, "C H W"]) -> tuple[Float[ndarray, " C"], float]:
    """Per-class IoU of a one-hot prediction with the masks (0 when both empty) and the multi-label accuracy."""
    c = masks.shape[0]
    onehot = pred[None] == np.arange(c)[:, None, None]
    inter = (onehot & masks).sum(axis=(1, 2))
    union = (onehot | masks).sum(axis=(1, 2))
    iou = np.where(union > 0, inter / np.maximum(union, 1), 0.0)
    accuracy = float((onehot == masks).all(axis=0).mean())
    return iou.astype(np.float64), accuracy


def present_classes(masks: Bool[ndarray, "C H W"]) -> Bool[ndarray, " C"]:
    """Classes whose mask is non-empty in the view. 3D-OVS's mIoU averages over every class of the scene, and a
    class out of view scores 0 there even when nothing claims it (sklearn's ``jaccard_score`` zero division). Where
    every class is visible in every labelled view the two means agree; where some class leaves the frame (the
    synthetic room's arc, a user's capture) the mean over the visible classes is reported beside 3D-OVS's."""
    return np.asarray(masks, dtype=bool).reshape(masks.shape[0], -1).any(axis=1)


class OVS3DAccumulator:
    """3D-OVS's mIoU of the labelled views, VQ-FF and dense side by side.

    Args:
        scene: the loaded scene.
        views: for each labelled view, its frame index in the VQ-FF (and the dense source).
        embeddings: class -> [D] text embedding.
        size: (H, W) of the VQ-FF's label maps (its masks are resized to it; the uncompressed maps' masks to theirs).
        scale: the scale to score (None: per class, the scale of its highest cosine).
    """

    METHODS = ("vqff", "dense")

    def __init__(
        self,
        scene: OVSScene,
        views: Sequence[int],
        embeddings: dict[str, ndarray],
        size: tuple[int, int],
        scale: int | None = None,
    ) -> None:
        missing = [c for c in scene.classes if c not in embeddings]
        if missing:
            raise ValueError(f"no embedding for the classes {missing[:5]}")
        self.scene, self.views, self.size, self.scale = scene, list(views), size, scale
        self.text = torch.from_numpy(np.stack([np.asarray(embeddings[c], dtype=np.float32) for c in scene.classes]))
        self.results: dict[str, dict[int, tuple[ndarray, float]]] = {m: {} for m in self.METHODS}
        self.sizes: dict[str, tuple[int, int]] = {"vqff": tuple(size)}
        """(H, W) each method was scored at (the uncompressed side's: its maps', once seen)."""
        self._masks: dict[tuple[int, tuple[int, int]], ndarray] = {}

    def masks(self, k: int, size: tuple[int, int] | None = None) -> ndarray:
        """View k's masks at ``size`` (default: the VQ-FF's label maps'), loaded once per size."""
        size = tuple(self.size if size is None else size)
        if (k, size) not in self._masks:
            self._masks[(k, size)] = self.scene.load_masks(self.scene.views[k], size)
        return self._masks[(k, size)]

    def add_vqff(self, vqff, set_name: str | None = None) -> None:
        fs = vqff.feature_set(set_name)
        for k, i in enumerate(self.views):
            scores = class_scores_vqff(fs, vqff.labels[i], i, self.text)
            self.results["vqff"][k] = view_iou(predict_classes(scores, self.scale), self.masks(k))

    @torch.no_grad()
    def add_dense(self, k: int, features: Float[Tensor, "M H W D"]) -> None:
        size = (int(features.shape[1]), int(features.shape[2]))
        self.sizes["dense"] = size
        scores = class_scores_dense(features, self.text)
        self.results["dense"][k] = view_iou(predict_classes(scores, self.scale), self.masks(k, size))

    def report(self) -> dict[str, Any]:
        methods = {}
        for method, per_view in self.results.items():
            if len(per_view) != len(self.views):
                continue
            ious = np.stack([per_view[k][0] for k in range(len(self.views))])  # [V, C]
            size = self.sizes.get(method, self.size)
            present = np.stack([present_classes(self.masks(k, size)) for k in range(len(self.views))])  # [V, C]
            view_present = [float(ious[k][present[k]].mean()) if present[k].any() else 0.0 for k in range(len(ious))]
            methods[method] = {
                "miou": float(ious.mean()),
                "accuracy": float(np.mean([per_view[k][1] for k in range(len(self.views))])),
                "class_iou": dict(zip(self.scene.classes, ious.mean(0).tolist(), strict=True)),
                "view_miou": {self.scene.views[k].name: float(ious[k].mean()) for k in range(len(self.views))},
                # Mean over the (view, class) pairs whose class is in the view (see present_classes).
                "miou_present": float(ious[present].mean()) if present.any() else 0.0,
                "view_miou_present": {self.scene.views[k].name: v for k, v in enumerate(view_present)},
                "map_size": list(size),
            }
        return {
            "num_views": len(self.views),
            "classes": self.scene.classes,
            "scale": self.scale,
            "map_size": list(self.size),
            "methods": methods,
        }


# ---------------------------------------------------------------------- writing the layout (synthetic data)
def write_ovs3d_scene(
    scene_dir: Path,
    images: Sequence[ndarray],
    image_names: Sequence[str],
    camera_to_worlds: Float[ndarray, "N 4 4"],
    focal: float,
    bounds: tuple[float, float],
    classes: Sequence[str],
    masks: dict[int, Bool[ndarray, "C H W"]],
) -> Path:
    """Writes a scene in 3D-OVS's layout: images, LLFF poses, classes.txt and a PNG mask per class per view."""
    from PIL import Image

    (scene_dir / "images").mkdir(parents=True, exist_ok=True)
    for image, name in zip(images, image_names, strict=True):
        Image.fromarray(np.asarray(image, dtype=np.uint8)).save(scene_dir / "images" / f"{name}.png")
    h, w = images[0].shape[:2]
    write_poses_bounds(scene_dir / "poses_bounds.npy", camera_to_worlds, (h, w, focal), np.asarray(bounds))
    seg = scene_dir / "segmentations"
    seg.mkdir(exist_ok=True)
    (seg / "classes.txt").write_text("\n".join(classes) + "\n")
    for view, per_class in masks.items():
        folder = seg / f"{view:02d}"
        folder.mkdir(exist_ok=True)
        for c, mask in zip(classes, per_class, strict=True):
            Image.fromarray((np.asarray(mask, dtype=bool) * 255).astype(np.uint8)).save(folder / f"{c}.png")
    return scene_dir


def write_synthetic_ovs3d_scene(
    scene_dir: Path, scene: Any, frames: Any, class_ids: dict[str, int], views: Sequence[int]
) -> Path:
    """A synthetic scene (:class:`vqff_ns.synthetic.SyntheticScene`) written in 3D-OVS's layout and converted to
    nerfstudio's (``transforms.json``, what ``--ovs3d.convert`` does), as a user's scene would be.

    Args:
        frames: frame index -> the scene's rendered frame (``render_frame(i)``), for every frame.
        class_ids: class name -> the instance id whose pixels are that class.
        views: the labelled views (a mask per class each).
    """
    classes = sorted(class_ids)
    masks = {i: np.stack([frames[i].instance_ids == class_ids[c] for c in classes]) for i in views}
    path = write_ovs3d_scene(
        scene_dir,
        [frames[i].image for i in range(scene.num_frames)],
        scene.frame_names,
        np.stack([scene.camera_to_world(i) for i in range(scene.num_frames)]),
        float(scene.intrinsics()["fl_y"]),
        (0.1, 2.0 * scene.config.room_half_extent),
        classes,
        masks,
    )
    poses_bounds_to_transforms(path)
    return path
