"""LPIPS without a download at model construction, shared by vqff-lerf, vqff-langsplat and the edit methods."""

from __future__ import annotations

import contextlib

import torch
from nerfstudio.utils.rich_utils import CONSOLE
from torch import Tensor


class LazyLPIPS:
    """torchmetrics' LPIPS, built on first use instead of at model construction.

    nerfacto and splatfacto build LPIPS in ``populate_modules``, which downloads AlexNet weights (fails offline).
    Here the metric is built when an evaluation first asks for it; if that fails, LPIPS is NaN with one warning and
    training and the other metrics go on. Not an ``nn.Module``: it adds nothing to checkpoints.
    """

    def __init__(self, **kwargs) -> None:
        self._kwargs = kwargs
        self._metric = None
        self._error: str | None = None

    def __call__(self, preds: Tensor, target: Tensor) -> Tensor:
        if self._metric is None and self._error is None:
            from torchmetrics.image.lpip import LearnedPerceptualImagePatchSimilarity

            try:
                self._metric = LearnedPerceptualImagePatchSimilarity(**self._kwargs)
            except Exception as err:  # download failures surface as anything from URLError to RuntimeError
                self._error = f"{type(err).__name__}: {err}"
                CONSOLE.print(
                    f"[bold yellow]LPIPS is unavailable ({self._error}); it is reported as NaN. Put AlexNet's "
                    "weights (alexnet-owt-7be5be79.pth) under $TORCH_HOME/hub/checkpoints to enable it."
                )
        if self._metric is None:
            return torch.tensor(float("nan"))
        self._metric = self._metric.to(preds.device)
        return self._metric(preds, target)


@contextlib.contextmanager
def lazy_lpips():
    """Makes nerfacto's / splatfacto's ``populate_modules`` build a :class:`LazyLPIPS` instead of torchmetrics' LPIPS."""
    import torchmetrics.image.lpip as lpip_module

    original = lpip_module.LearnedPerceptualImagePatchSimilarity
    lpip_module.LearnedPerceptualImagePatchSimilarity = LazyLPIPS
    try:
        yield
    finally:
        lpip_module.LearnedPerceptualImagePatchSimilarity = original
