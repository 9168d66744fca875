"""Local quantization ablation (paper Sec. 5 "Local Quantization", Fig. 5 and supplement): superpixel vs patch.

Every sampled view's map at every scale is locally quantized (spherical mean per region) with a regular grid of
p x p patches (p in 2..32) and with SLIC superpixels (8192..64 of them), decoded, and scored by

* cosine (higher is better): mean per-pixel cosine of decoded vs original;
* LPIPS of PCA visualizations (lower is better): the original map's top-3 principal components, min-max scaled to
  [0, 1] on the original, give an RGB image of both maps; LPIPS (AlexNet) compares the two images. LPIPS needs
  pretrained AlexNet weights, which are optional: without them only the cosine part runs, with a clear message.

The x-axis of the paper's plots is the codebook size: codes per map = regions made per frame.
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
from jaxtyping import Float, Int, UInt8
from numpy import ndarray
from torch import Tensor

from vqff_ns.eval.config import AblationConfig
from vqff_ns.quantize.local import normalize
from vqff_ns.quantize.superpixels import SuperpixelConfig, compute_superpixels, patch_labels

LPIPS_MIN_SIDE = 64
"""PCA images are upsampled (nearest) to at least this many pixels on the short side: AlexNet's five stages need it."""


# ---------------------------------------------------------------------- PCA visualizations and LPIPS
@dataclass
class PCABasis:
    """The top-3 principal directions of one original map, and its projection's range (the visualization's scale)."""

    mean: Float[Tensor, " D"]
    components: Float[Tensor, "D 3"]
    low: Float[Tensor, " 3"]
    high: Float[Tensor, " 3"]


def pca_basis(features: Float[Tensor, "H W D"]) -> PCABasis:
    """Principal directions of a map's unit-normalized features (eigenvectors of their covariance, largest first;
    zero columns when D < 3), with the min and max of the map's own projection on each."""
    flat = normalize(features.float().reshape(-1, features.shape[-1]))
    mean = flat.mean(0)
    centred = flat - mean
    cov = centred.T @ centred / max(1, centred.shape[0])
    _, vectors = torch.linalg.eigh(cov.double())
    components = vectors.flip(1)[:, :3].float()
    if components.shape[1] < 3:
        components = torch.cat([components, components.new_zeros(components.shape[0], 3 - components.shape[1])], 1)
    proj = centred @ components
    return PCABasis(mean, components, proj.amin(0), proj.amax(0))


def pca_image(features: Float[Tensor, "H W D"], basis: PCABasis) -> Float[Tensor, "3 H W"]:
    """RGB image in [0, 1] of a map through a basis (values outside the original's range are clipped)."""
    h, w, d = features.shape
    proj = (normalize(features.float().reshape(-1, d)) - basis.mean) @ basis.components
    span = (basis.high - basis.low).clamp_min(1e-12)
    return ((proj - basis.low) / span).clamp(0, 1).T.reshape(3, h, w)


def pca_image_of_codes(
    codes: Float[Tensor, "S D"], labels: Int[Tensor, "H W"], basis: PCABasis
) -> Float[Tensor, "3 H W"]:
    """``pca_image(codes[labels], basis)`` without materializing the decoded [H, W, D] map (codes projected once)."""
    h, w = labels.shape
    proj = ((normalize(codes.float()) - basis.mean) @ basis.components)[labels.reshape(-1).long()]
    span = (basis.high - basis.low).clamp_min(1e-12)
    return ((proj - basis.low) / span).clamp(0, 1).T.reshape(3, h, w)


def local_codes_and_cosine(
    unit_features: Float[Tensor, "P D"], labels: Int[Tensor, " P"], num_segments: int
) -> tuple[Float[Tensor, "S D"], float]:
    """Local quantization of one map (``quantize.local.local_quantize``: spherical mean per region) and the mean
    cosine of the decoded map to the original, without decoding: each code is its region's normalized sum, so
    ``sum_p code[l_p] . f_p = sum_s ||sum_{p in s} f_p||`` (features unit-normalized beforehand)."""
    sums = torch.zeros(num_segments, unit_features.shape[1], dtype=unit_features.dtype, device=unit_features.device)
    sums.index_add_(0, labels.reshape(-1).long(), unit_features)
    norms = sums.norm(dim=1)
    return sums / norms.clamp_min(1e-12)[:, None], float(norms.sum() / unit_features.shape[0])


class LPIPSUnavailable(RuntimeError):
    """LPIPS cannot run here (no pretrained AlexNet weights); the message says how to provide them."""


def lpips_weights_path() -> Path:
    """Where torchvision keeps the pretrained AlexNet weights LPIPS needs (``$TORCH_HOME/hub/checkpoints``)."""
    from torchvision.models import AlexNet_Weights

    return Path(torch.hub.get_dir()) / "checkpoints" / Path(AlexNet_Weights.DEFAULT.url).name


def _check_pretrained(path: Path) -> None:
    """torchvision names weight files ``<name>-<sha256 prefix>.pth``: a file whose hash does not match is a placeholder
    (tests and the GPU setup write random AlexNet weights under this name so that nerfstudio models build)."""
    import hashlib
    import re

    match = re.search(r"-([a-f0-9]+)\.", path.name)
    if match is None:
        return
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            digest.update(chunk)
    if not digest.hexdigest().startswith(match.group(1)):
        raise LPIPSUnavailable(
            f"LPIPS skipped: {path} is not torchvision's pretrained AlexNet (its SHA-256 does not start with "
            f"{match.group(1)}: placeholder weights, which would give meaningless LPIPS); the cosine part of the "
            "ablation ran without it"
        )


class PCALPIPS:
    """LPIPS (AlexNet, torchmetrics' bundled linear layers) between PCA images; built once, used for every map.

    Args:
        device: where LPIPS runs.
        verify_weights: check the AlexNet file's SHA-256 against the prefix in its name (rejects placeholders).

    Raises:
        LPIPSUnavailable: when the pretrained AlexNet weights are not on disk (they are never downloaded here) or
            the file there is not them.
    """

    def __init__(self, device: str | torch.device = "cpu", verify_weights: bool = True) -> None:
        weights = lpips_weights_path()
        if not weights.is_file():
            raise LPIPSUnavailable(
                f"LPIPS skipped: it needs torchvision's pretrained AlexNet weights at {weights} (copy "
                f"{weights.name} there or point TORCH_HOME at a folder holding hub/checkpoints/{weights.name}); "
                "the cosine part of the ablation ran without it"
            )
        if verify_weights:
            _check_pretrained(weights)
        try:
            from torchmetrics.image.lpip import LearnedPerceptualImagePatchSimilarity
        except ImportError as e:  # torchmetrics comes with nerfstudio; a broken install is worth a clear message
            raise LPIPSUnavailable(f"LPIPS skipped: torchmetrics' LPIPS cannot be imported ({e})") from None
        self.device = torch.device(device)
        self.metric = LearnedPerceptualImagePatchSimilarity(net_type="alex", reduction="sum", normalize=True)
        self.metric = self.metric.to(self.device).eval()

    @torch.no_grad()
    def __call__(self, a: Float[Tensor, "B 3 H W"], b: Float[Tensor, "B 3 H W"]) -> float:
        """Sum of LPIPS over the batch (images in [0, 1])."""
        h, w = a.shape[-2:]
        if min(h, w) < LPIPS_MIN_SIDE:
            factor = -(-LPIPS_MIN_SIDE // min(h, w))
            a = torch.nn.functional.interpolate(a, scale_factor=factor, mode="nearest")
            b = torch.nn.functional.interpolate(b, scale_factor=factor, mode="nearest")
        value = self.metric(a.to(self.device).clamp(0, 1), b.to(self.device).clamp(0, 1))
        self.metric.reset()
        return float(value)


# ---------------------------------------------------------------------- the sweep
@dataclass
class _Setting:
    kind: Literal["superpixel", "patch"]
    value: int
    segments: list[int] = field(default_factory=list)
    cosine: list[float] = field(default_factory=list)
    lpips_sum: float = 0.0
    lpips_count: int = 0


class AblationAccumulator:
    """Runs the sweep on one view at a time and keeps only running scores.

    Args:
        config: the sweep.
        num_scales: scales of each feature set to ablate (by name).
        device: where local quantization, cosines and LPIPS run.
    """

    def __init__(self, config: AblationConfig, num_scales: dict[str, int], device: str | torch.device = "cpu") -> None:
        config.validate()
        self.config = config
        self.device = torch.device(device)
        self.scales: dict[str, list[int]] = {}
        for name, m in num_scales.items():
            scales = list(range(m)) if config.scales is None else [int(s) for s in config.scales]
            bad = [s for s in scales if not 0 <= s < m]
            if bad:
                raise ValueError(f"ablation scales {bad} out of range for set {name!r} with {m} scales")
            self.scales[name] = scales
        self.settings = {
            name: [_Setting("patch", p) for p in config.patch_sizes]
            + [_Setting("superpixel", n) for n in config.n_superpixels]
            for name in num_scales
        }
        self.lpips: PCALPIPS | None = None
        self.lpips_message: str | None = None
        if config.lpips:
            try:
                self.lpips = PCALPIPS(self.device)
            except LPIPSUnavailable as e:
                self.lpips_message = str(e)
        else:
            self.lpips_message = "LPIPS not requested (--ablation.lpips False)"

    def _partition(self, setting: _Setting, image: UInt8[ndarray, "H0 W0 3"], size: tuple[int, int]):
        if setting.kind == "patch":
            return patch_labels(size[0], size[1], setting.value)
        config = SuperpixelConfig(setting.value, self.config.compactness, self.config.superpixel_backend)
        return compute_superpixels(image, config, size=size)

    @torch.no_grad()
    def add_view(self, image: UInt8[ndarray, "H0 W0 3"], features: dict[str, Float[Tensor, "M H W D"]]) -> None:
        """Every setting on one view, for every feature set (their partitions are shared: one RGB frame)."""
        partitions: dict[tuple[str, int], tuple[Tensor, int]] = {}
        for name, feats in features.items():
            if name not in self.settings:
                continue
            size = (int(feats.shape[1]), int(feats.shape[2]))
            for setting in self.settings[name]:
                key = (setting.kind, setting.value)
                if key not in partitions:
                    labels, segments = self._partition(setting, image, size)
                    partitions[key] = (torch.from_numpy(labels).to(self.device).long(), segments)
                setting.segments.append(partitions[key][1])
            # One scale at a time: memory stays at one extra map, not a copy of the frame's M maps.
            for m in self.scales[name]:
                original = feats[m].to(self.device).float()  # [H, W, D]
                unit = normalize(original.reshape(-1, original.shape[-1]))
                basis = pca_basis(original) if self.lpips is not None else None
                original_image = pca_image(original, basis)[None] if basis is not None else None
                for setting in self.settings[name]:
                    labels, segments = partitions[(setting.kind, setting.value)]
                    codes, cosine = local_codes_and_cosine(unit, labels, segments)
                    setting.cosine.append(cosine)
                    if self.lpips is not None and basis is not None:
                        image = pca_image_of_codes(codes, labels, basis)[None]
                        setting.lpips_sum += self.lpips(original_image, image)
                        setting.lpips_count += 1

    def report(self) -> dict[str, Any]:
        """Per set and quantizer: one row per setting with codes per map, mean cosine and mean LPIPS (or None)."""
        sets = {}
        for name, settings in self.settings.items():
            rows: dict[str, list[dict[str, Any]]] = {"patch": [], "superpixel": []}
            for s in settings:
                if not s.cosine:
                    continue
                rows[s.kind].append(
                    {
                        "patch_size" if s.kind == "patch" else "n_superpixels": s.value,
                        "codes_per_map": statistics.fmean(s.segments),
                        "cosine": statistics.fmean(s.cosine),
                        "lpips": s.lpips_sum / s.lpips_count if s.lpips_count else None,
                    }
                )
            sets[name] = {"scales": self.scales[name], **rows}
        return {
            "lpips_available": self.lpips is not None,
            "lpips_message": self.lpips_message,
            "sets": sets,
        }
