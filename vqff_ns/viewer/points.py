"""The viewer's 3D points of a prompt: the prompt's relevancy in a VQ-FF export of the run, lifted by the file's depth
(``vqff_ns.query.points``), drawn as a viser point cloud in nerfstudio's viewer; off by default.

:class:`RelevancyPointCloud` is held by :class:`~vqff_ns.viewer.relevancy.RelevancyPrompt` (``prompt.points``); the
model shows its elements (:meth:`RelevancyPointCloud.elements`) as attributes, where nerfstudio's viewer finds them.
The file comes from the model config's ``viewer_vqff`` or the "3D points VQ-FF" box; points are placed as the viewer
places its training cameras: the dataparser's frame, times ``VISER_NERFSTUDIO_SCALE_RATIO``.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from jaxtyping import Float
from nerfstudio.utils.rich_utils import CONSOLE
from numpy import ndarray
from torch import Tensor

from vqff_ns.errors import UserError
from vqff_ns.query.masks import QueryEngine
from vqff_ns.query.points import capture_transform, relevancy_colours, relevancy_points, to_dataparser_frame
from vqff_ns.query.relevancy import resolve_threshold
from vqff_ns.vqff import VQFeatureField

POINTS_CHECKBOX = "Show 3D points"
"""Label of the checkbox that shows the prompt's 3D points (off by default)."""
POINTS_FILE = "3D points VQ-FF"
POINTS_THRESHOLD = "3D points threshold"
POINTS_STATUS = "3D points status"
POINT_CLOUD_NAME = "/vqff_relevancy_points"
"""Scene node of the point cloud in viser."""
NO_FILE = "no VQ-FF with depth: type the path of this run's export (ns-vqff export) into '3D points VQ-FF'"


def viewer_points(vqff: VQFeatureField, points_xyz: Float[ndarray, "P 3"], scale_ratio: float) -> Float[ndarray, "P 3"]:
    """Capture-frame points of ``vqff`` (:func:`~vqff_ns.query.points.relevancy_points`) in the viewer's scene:
    the dataparser's frame the file recorded, times the viewer's ``scale_ratio`` (nerfstudio's
    ``VISER_NERFSTUDIO_SCALE_RATIO``, as its camera frustums)."""
    transform, scale = capture_transform(vqff.metadata)
    return (to_dataparser_frame(points_xyz, transform, scale) * scale_ratio).astype(np.float32)


class RelevancyPointCloud:
    """The "Show 3D points" checkbox, its threshold, the VQ-FF file box and a one-line status, and the point cloud.

    When shown and a prompt is set, the prompt's thresholded fused points (:func:`relevancy_points`: the VQ-FF's
    instant query, no rendering) are drawn with viser's ``add_point_cloud``, coloured by relevancy (turbo above the
    threshold, as ``ns-vqff points``); :meth:`refresh` redraws them (the prompt box calls it on a new prompt), and
    unchecking removes them. Without a file with depth, the status line says so.

    Args:
        query: returns the current prompt's (positive [D], negatives [Q, D]) embeddings, None without a prompt.
        vqff_path: a .vqff export of the run with depth (None: typed into the file box).
        feature: the file's feature set to query.
    """

    def __init__(
        self, query: Callable[[], tuple[Tensor, Tensor] | None], vqff_path: Path | None = None, feature: str = "clip"
    ) -> None:
        from nerfstudio.viewer.viewer_elements import ViewerCheckbox, ViewerControl, ViewerSlider, ViewerText

        self.query = query
        self.feature = feature
        self.checkbox = ViewerCheckbox(
            POINTS_CHECKBOX, False, cb_hook=lambda _: self.refresh(), hint="The prompt's points in 3D, from a VQ-FF"
        )
        self.file_box = ViewerText(
            POINTS_FILE,
            "" if vqff_path is None else str(vqff_path),
            cb_hook=lambda _: self._on_file(),
            hint="A .vqff export of this run with depth (ns-vqff export stores it by default)",
        )
        self.threshold = ViewerSlider(POINTS_THRESHOLD, 0.5, 0.0, 1.0, 0.01, cb_hook=lambda _: self._on_threshold())
        self.status = ViewerText(POINTS_STATUS, "off", disabled=True)
        self.control = ViewerControl()  # the viewer sets it up (its viser server) when it starts
        self._vqff: VQFeatureField | None = None
        self._engine: QueryEngine | None = None
        self._loaded: str | None = None
        self._handle = None
        self._drawn: tuple | None = None  # (prompt, threshold, file) of the cloud in the scene
        self.drawn_points = 0
        """Points in the scene now (0 when none is shown)."""
        self._lock = threading.RLock()
        self._setting_threshold = False

    def elements(self, prefix: str) -> dict[str, Any]:
        """The viewer elements by attribute name (``prefix`` first, so that they sort after the prompt box)."""
        return {
            f"{prefix}_points": self.checkbox,
            f"{prefix}_points_file": self.file_box,
            f"{prefix}_points_status": self.status,
            f"{prefix}_points_threshold": self.threshold,
            f"{prefix}_points_viewer": self.control,
        }

    @property
    def shown(self) -> bool:
        """Whether a point cloud is in the scene."""
        return self._handle is not None

    def _say(self, message: str) -> None:
        self.status.value = message
        if message not in ("off", ""):
            CONSOLE.print(f"3D points: {message}", highlight=False)

    def _on_file(self) -> None:
        with self._lock:
            self._loaded = None
            self.refresh()

    def _on_threshold(self) -> None:
        if not self._setting_threshold:
            self.refresh()

    def _load(self) -> VQFeatureField | None:
        """The file of the file box (loaded once per path); None, with the status saying why, when it cannot be."""
        path = str(self.file_box.value).strip()
        if self._loaded == path:
            return self._vqff
        self._vqff = self._engine = None
        self._loaded = path
        if not path:
            return None
        try:
            vqff = VQFeatureField.load(Path(path).expanduser())
        except (OSError, UserError, ValueError) as err:
            self._say(f"cannot read {path}: {err}")
            return None
        if vqff.depth is None:
            self._say(f"{Path(path).name} has no depth set: export the run again (depth is on by default)")
            return None
        feature = self.feature if self.feature in vqff.feature_sets else None
        self._vqff, self._engine = vqff, QueryEngine(vqff, feature_set=feature)
        self._setting_threshold = True  # the file's threshold; no redraw from the slider's hook
        try:
            self.threshold.value = resolve_threshold(None, vqff.metadata)[0]
        finally:
            self._setting_threshold = False
        return vqff

    def _remove(self) -> None:
        self._drawn, self.drawn_points = None, 0
        if self._handle is not None:
            self._handle.remove()
            self._handle = None

    def refresh(self) -> None:
        """Draws the current prompt's points (or removes them: unchecked, no prompt, no usable file)."""
        with self._lock:
            if not self.checkbox.value:
                self._remove()
                self.status.value = "off"
                return
            vqff = self._load()
            if vqff is None:
                self._remove()
                if not self._loaded:
                    self._say(NO_FILE)
                return
            query = self.query()
            if query is None:
                self._remove()
                self._say("type a prompt into the 'Relevancy prompt' box")
                return
            server = getattr(self.control, "viser_server", None)
            if server is None:
                self._say("the viewer is not running")
                return
            from nerfstudio.viewer.viewer import VISER_NERFSTUDIO_SCALE_RATIO

            threshold = float(self.threshold.value)
            key = (query, threshold, self._loaded)
            drawn = self._drawn
            if drawn is not None and drawn[0] is query and drawn[1:] == key[1:]:
                return  # a repeated callback (viser runs them on its own threads, later)
            positive, negatives = (t.detach().float().cpu() for t in query)
            try:
                result = self._engine.query(positive, negatives, threshold=threshold)
                points = relevancy_points(vqff, result, threshold)
            except (UserError, ValueError) as err:
                self._remove()
                self._say(f"no points: {err}")
                return
            relevancy = points.relevancy[points.keep]
            xyz = viewer_points(vqff, points.kept, VISER_NERFSTUDIO_SCALE_RATIO)
            scale = capture_transform(vqff.metadata)[1]
            self._remove()
            if len(xyz):
                self._handle = server.scene.add_point_cloud(
                    POINT_CLOUD_NAME,
                    points=xyz,
                    colors=relevancy_colours(relevancy, threshold),
                    point_size=float(points.voxel_size * scale * VISER_NERFSTUDIO_SCALE_RATIO),
                    point_shape="circle",
                )
            self._drawn, self.drawn_points = key, len(xyz)
            self._say(f"{len(xyz)} points above {threshold:.2f} (of {len(points.xyz)} voxels)")
