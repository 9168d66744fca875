"""Depth maps and cameras of your own frames (``ns-vqff quantize --depth-dir DIR --cameras transforms.json``).

``<image stem>.npy`` depth maps [h, w] (any resolution of the image's aspect ratio) and the cameras of a nerfstudio
``transforms.json`` (pinhole intrinsics ``fl_x, fl_y, cx, cy, w, h``, global or per frame, and each frame's
``transform_matrix``, camera-to-world in nerfstudio's OpenGL convention) become each frame's depth set entry: depth
along the pixel's unit ray in the units of the poses (z-depth, what depth sensors and nerfstudio's ``depth_file_path``
give, is converted), with the intrinsics scaled to the depth map's resolution.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from jaxtyping import Float
from numpy import ndarray

from vqff_ns.errors import InputError
from vqff_ns.quantize.source import FrameSource
from vqff_ns.quantize.stages import FrameInput

DepthType = Literal["z", "ray"]
_PINHOLE_MODELS = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE", None)


@dataclass(frozen=True)
class PinholeCamera:
    """One frame's camera from a transforms.json."""

    camera_to_world: Float[ndarray, "4 4"]
    """nerfstudio convention (OpenGL: x right, y up, looking along -z)."""
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def intrinsics_at(self, height: int, width: int) -> tuple[float, float, float, float]:
        """fx, fy, cx, cy at another resolution of the same view."""
        sx, sy = width / self.width, height / self.height
        return self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy


def load_cameras(path: Path) -> dict[str, PinholeCamera]:
    """The cameras of a nerfstudio ``transforms.json``, by image stem.

    Raises:
        InputError: a missing or unreadable file, a non-pinhole camera model, a frame without intrinsics or pose.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"--cameras {path} does not exist; give the scene's nerfstudio transforms.json")
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"--cameras {path} is not a readable JSON file ({e})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list):
        raise InputError(f"--cameras {path} has no 'frames' list: it is not a nerfstudio transforms.json")
    cameras = {}
    for j, frame in enumerate(meta["frames"]):
        entry = {**meta, **frame} if isinstance(frame, dict) else {}
        model = entry.get("camera_model")
        if model not in _PINHOLE_MODELS:
            raise InputError(
                f"--cameras {path}: camera_model {model!r} is not a pinhole camera (OPENCV, PINHOLE); depth of "
                "fisheye or equirectangular views cannot be back-projected here"
            )
        try:
            pose = np.asarray(entry["transform_matrix"], dtype=np.float64)
            camera = PinholeCamera(
                camera_to_world=pose,
                fx=float(entry["fl_x"]),
                fy=float(entry.get("fl_y", entry["fl_x"])),
                cx=float(entry.get("cx", float(entry["w"]) / 2)),
                cy=float(entry.get("cy", float(entry["h"]) / 2)),
                width=int(entry["w"]),
                height=int(entry["h"]),
            )
            name = Path(str(entry["file_path"])).stem
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(
                f"--cameras {path}: frame {j} lacks {e} (a transforms.json frame needs file_path, transform_matrix, "
                "and fl_x, w, h given globally or per frame)"
            ) from None
        if pose.shape != (4, 4) or not np.isfinite(pose).all() or min(camera.fx, camera.fy) <= 0:
            raise InputError(f"--cameras {path}: frame {j} ({name}) has no finite 4x4 pose or focal lengths > 0")
        cameras[name] = camera
    return cameras


def ray_depth_from_z(z: Float[ndarray, "h w"], intrinsics: tuple[float, float, float, float]) -> Float[ndarray, "h w"]:
    """z-depth (along the viewing axis) to the distance along each pixel centre's unit ray."""
    fx, fy, cx, cy = intrinsics
    h, w = z.shape
    x = (np.arange(w) + 0.5 - cx) / fx
    y = (np.arange(h) + 0.5 - cy) / fy
    return z * np.sqrt(1.0 + x[None, :] ** 2 + y[:, None] ** 2)


class DepthFrames(FrameSource):
    """A frame source with each frame's depth and camera added; the superpixel images ahead are the source's.

    Args:
        source: the frames (``PrecomputedFeatures``), with ``frame_names``.
        depth_dir: folder of ``<frame name>.npy`` depth maps [h, w]; a frame without one gets no depth (warned).
        cameras: :func:`load_cameras` of the scene; every frame needs one.
        depth_type: "z" (z-depth, the default of sensors and nerfstudio datasets) or "ray" (along-ray distance).
        depth_scale: multiplies the stored values into the poses' units (e.g. 0.001 for millimetres).
    """

    def __init__(
        self,
        source: FrameSource,
        depth_dir: Path,
        cameras: dict[str, PinholeCamera],
        depth_type: DepthType = "z",
        depth_scale=1.0,
    ) -> None:
        self.source = source
        self.depth_dir = Path(depth_dir)
        if not self.depth_dir.is_dir():
            raise InputError(f"--depth-dir {self.depth_dir} is not a folder of <image stem>.npy depth maps")
        if depth_type not in ("z", "ray"):
            raise InputError(f"--depth-type must be 'z' or 'ray', got {depth_type!r}")
        if not math.isfinite(depth_scale) or depth_scale <= 0:
            raise InputError(f"--depth-scale must be a number > 0, got {depth_scale}")
        names = list(source.frame_names)
        lacking = [n for n in names if n not in cameras]
        if lacking:
            raise InputError(
                f"{len(lacking)} of {len(names)} frames have no camera in --cameras (e.g. {lacking[0]!r}); its frames' "
                "file_path stems must name the images"
            )
        self.cameras = [cameras[n] for n in names]
        self.frame_names = names
        self.depth_type, self.depth_scale = depth_type, float(depth_scale)
        self.missing = [n for n in names if not (self.depth_dir / f"{n}.npy").is_file()]
        if len(self.missing) == len(names):
            raise InputError(f"--depth-dir {self.depth_dir} holds none of the frames' <image stem>.npy depth maps")

    def __len__(self) -> int:
        return len(self.frame_names)

    def superpixel_input(self, i: int) -> tuple[ndarray, tuple[int, int]] | None:
        return self.source.superpixel_input(i)

    def drop_superpixel_inputs(self) -> None:
        self.source.drop_superpixel_inputs()

    def __getattr__(self, name: str) -> Any:  # sizes, images: the source's
        if name == "source":
            raise AttributeError(name)
        return getattr(self.source, name)

    def depth(self, i: int) -> tuple[Float[ndarray, "h w"], tuple[float, float, float, float]] | None:
        """Frame i's along-ray depth (float32, the poses' units) and intrinsics at its resolution; None without a
        file."""
        path = self.depth_dir / f"{self.frame_names[i]}.npy"
        if not path.is_file():
            return None
        try:
            depth = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise InputError(f"{path} is not a readable .npy depth map ({e})") from None
        if depth.ndim == 3 and depth.shape[-1] == 1:
            depth = depth[..., 0]
        if depth.ndim != 2 or depth.dtype.kind not in "fiu" or 0 in depth.shape:
            raise InputError(f"{path}: a depth map must be a number array [h, w], got {depth.dtype} {depth.shape}")
        camera = self.cameras[i]
        h, w = depth.shape
        if abs((h / w) / (camera.height / camera.width) - 1.0) > 0.02 + 1.0 / h + 1.0 / w:
            raise InputError(
                f"{path}: a {h}x{w} depth map does not have the aspect ratio of its {camera.height}x{camera.width} "
                "camera in --cameras"
            )
        k = camera.intrinsics_at(h, w)
        depth = depth.astype(np.float32) * np.float32(self.depth_scale)
        if self.depth_type == "z":
            depth = ray_depth_from_z(depth, k).astype(np.float32)
        return depth, k

    def __call__(self, i: int) -> FrameInput:
        frame = self.source(i)
        frame.camera_to_world = self.cameras[i].camera_to_world.astype(np.float32)
        given = self.depth(i)
        if given is not None:
            frame.depth, frame.depth_intrinsics = given
        return frame

    def fingerprint(self) -> list[tuple[str, int, int]]:
        """(name, size, mtime_ns) of every depth file (a resumed run over changed depth is another job)."""
        out = []
        for name in self.frame_names:
            path = self.depth_dir / f"{name}.npy"
            if path.is_file():
                st = path.stat()
                out.append((name, st.st_size, st.st_mtime_ns))
        return out
