"""2D editors for semantic lifting: ``edit(image, view) -> image``, then composited with the view's mask.

An :class:`Editor` gets an image (float RGB in [0, 1], [H, W, 3], on the training device) and an :class:`EditView`
(which training image it is, its original, its mask) and returns the edited image of the same shape. Static editors
(``in_loop = False``) edit each original once, before training; in-loop editors edit the current render of a view
every few steps, in the style of Instruct-NeRF2NeRF's iterative dataset update, and the mask is re-applied to each
update. Editors here:

- :class:`FolderEditor`: already-edited images from a folder, one per training image, matched by file stem;
- :class:`InstructPix2PixEditor`: InstructPix2Pix through ``diffusers`` (imported when first used), conditioned on
  the original image. In-loop (the default) it edits the render noised to a random level, as Instruct-NeRF2NeRF
  does; one-shot (``in_loop=False``) it edits each original once from full noise, as InstructPix2Pix itself does;
- :class:`RecolourEditor`: a deterministic recolouring of every pixel (an editor that "spills everywhere", like
  InstructPix2Pix often does), for tests and the benchmark.

Other editors plug in through :class:`EditorConfig`: subclass it with ``_target`` pointing at an :class:`Editor`.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Union

import numpy as np
import torch
import tyro
from jaxtyping import Float
from nerfstudio.configs.base_config import InstantiateConfig
from torch import Tensor

from vqff_ns.devices import check_device
from vqff_ns.io import load_image

IMAGE_EXTENSIONS: tuple[str, ...] = (".png", ".jpg", ".jpeg", ".webp", ".bmp", ".tif", ".tiff")
"""File endings the folder editor reads (case-insensitive)."""

DIFFUSERS_HINT = (
    "InstructPix2Pix editing needs diffusers and transformers: pip install diffusers transformers accelerate "
    "(the model's weights are downloaded from the Hugging Face hub on first use, or set --...editor.model to a "
    "local folder); or edit the images with any tool and use the folder editor (editor:folder --...editor.folder DIR)"
)


@dataclass
class EditView:
    """What an editor may know about the training image it edits."""

    index: int
    """Index of the image in the training dataset."""
    name: str
    """Image file stem (the key the folder editor and the VQ-FF use)."""
    original: Float[Tensor, "H W 3"]
    """The unedited dataset image, float RGB in [0, 1] (InstructPix2Pix's conditioning image)."""
    mask: Float[Tensor, "H W"] | None = None
    """The semantic-lifting mask the edit will be composited with; None in naive lifting. Editors need not use it."""
    step: int | None = None
    """Training step of an in-loop update; None for a static edit before training."""


@dataclass
class EditorConfig(InstantiateConfig):
    """Base config of an editor; ``setup()`` builds it."""

    _target: type = field(default_factory=lambda: Editor)
    """Editor class to instantiate."""


class Editor(abc.ABC):
    """``edit(image, view) -> image``; see the module docstring.

    Attributes:
        in_loop: whether this editor re-edits renders during training (Instruct-NeRF2NeRF's iterative dataset
            update) instead of editing each original once before training.
    """

    in_loop: bool = False

    def __init__(self, config: EditorConfig, **kwargs: Any) -> None:
        self.config = config

    def prepare(self, image_names: Sequence[str], known_names: Sequence[str] | None = None) -> None:
        """Called once before any edit with the training images' names (and all names the dataset knows, e.g.
        train and eval), so that an editor can check its inputs early. Does nothing by default."""
        return None

    @abc.abstractmethod
    def edit(self, image: Float[Tensor, "H W 3"], view: EditView) -> Float[Tensor, "H W 3"]:
        """The edited image, same shape and device, float RGB in [0, 1]."""


# ----------------------------------------------------------------------------------------------------------------------
# Folder of edited images
# ----------------------------------------------------------------------------------------------------------------------


@dataclass
class FolderEditorConfig(EditorConfig):
    """Already-edited images from a folder: one per training image, named like it (any image file ending)."""

    _target: type = field(default_factory=lambda: FolderEditor)
    """Editor class to instantiate."""
    folder: Path | None = None
    """Folder of the edited images, named by the training images' file stems (frame_00001.png for frame_00001.jpg)."""
    resize: bool = False
    """Resize edited images whose size differs from the training image's (bilinear); False: a size mismatch is an
    error."""


class FolderEditor(Editor):
    """Edited images read from ``config.folder``; see :class:`FolderEditorConfig`."""

    config: FolderEditorConfig

    def __init__(self, config: FolderEditorConfig, **kwargs: Any) -> None:
        super().__init__(config, **kwargs)
        if config.folder is None:
            raise ValueError("the folder editor needs the folder of edited images: --...editor.folder DIR")
        self.folder = Path(config.folder)
        if not self.folder.is_dir():
            raise FileNotFoundError(f"folder of edited images not found: {self.folder}")
        files = sorted(p for p in self.folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
        self.files: dict[str, Path] = {}
        duplicates = sorted({p.stem for p in files if sum(q.stem == p.stem for q in files) > 1})
        if duplicates:
            raise ValueError(
                f"{self.folder} has several edited images for {duplicates[:3]} (same name, other endings); keep one each"
            )
        self.files = {p.stem: p for p in files}

    def prepare(self, image_names: Sequence[str], known_names: Sequence[str] | None = None) -> None:
        """Checks that every training image has an edit and that no edit matches no image of the dataset."""
        names = list(image_names)
        known = set(names) | set(known_names or ())
        missing = [n for n in names if n not in self.files]
        extra = sorted(set(self.files) - known)
        if missing:
            raise ValueError(
                f"{len(missing)} of {len(names)} training images have no edited image in {self.folder} (e.g. "
                f"{missing[:3]}); it needs one <image stem>.png (or .jpg, ...) per training image"
            )
        if extra:
            raise ValueError(
                f"{len(extra)} edited images in {self.folder} match no image of the dataset (e.g. "
                f"{[self.files[n].name for n in extra[:3]]}); edited images are named like the dataset's images"
            )

    def path(self, name: str) -> Path:
        if name not in self.files:
            raise ValueError(f"no edited image for {name!r} in {self.folder}")
        return self.files[name]

    def edit(self, image: Float[Tensor, "H W 3"], view: EditView) -> Float[Tensor, "H W 3"]:
        path = self.path(view.name)
        edited = torch.from_numpy(load_image(path).astype(np.float32) / 255.0).to(image.device)
        if edited.shape[:2] != image.shape[:2]:
            if not self.config.resize:
                raise ValueError(
                    f"{path} is {edited.shape[0]}x{edited.shape[1]} but training image {view.name!r} is "
                    f"{image.shape[0]}x{image.shape[1]}; save edits at the training images' size, or pass "
                    "--...editor.resize True"
                )
            edited = resize_image(edited, tuple(image.shape[:2]))
        return edited


def resize_image(image: Float[Tensor, "h w C"], size: tuple[int, int]) -> Float[Tensor, "H W C"]:
    """Bilinear resize of an [h, w, C] image to (H, W)."""
    out = torch.nn.functional.interpolate(
        image.permute(2, 0, 1)[None].float(), size=size, mode="bilinear", align_corners=False, antialias=True
    )
    return out[0].permute(1, 2, 0).clamp(0.0, 1.0)


# ----------------------------------------------------------------------------------------------------------------------
# Deterministic recolouring (tests, benchmark)
# ----------------------------------------------------------------------------------------------------------------------


@dataclass
class RecolourEditorConfig(EditorConfig):
    """Every pixel recoloured: its luminance times a tint (an edit that spills everywhere, deterministically)."""

    _target: type = field(default_factory=lambda: RecolourEditor)
    """Editor class to instantiate."""
    tint: tuple[float, float, float] = (1.0, 0.25, 0.85)
    """RGB the image is recoloured towards: edited = clamp(2 * luminance * tint), so mid-grey becomes the tint."""
    strength: float = 1.0
    """Blend between the original (0) and the recoloured image (1)."""
    in_loop: bool = False
    """Re-edit renders during training (exercises the in-loop path) instead of editing the originals once."""


class RecolourEditor(Editor):
    """See :class:`RecolourEditorConfig`."""

    config: RecolourEditorConfig

    def __init__(self, config: RecolourEditorConfig, **kwargs: Any) -> None:
        super().__init__(config, **kwargs)
        if not 0.0 <= config.strength <= 1.0:
            raise ValueError(f"recolour strength must be in [0, 1], got {config.strength}")
        self.in_loop = bool(config.in_loop)

    def edit(self, image: Float[Tensor, "H W 3"], view: EditView) -> Float[Tensor, "H W 3"]:
        return recolour(image, self.config.tint, self.config.strength)


def recolour(
    image: Float[Tensor, "*bs 3"], tint: tuple[float, float, float], strength: float = 1.0
) -> Float[Tensor, "*bs 3"]:
    """``(1 - strength) * image + strength * clamp(2 * luminance(image) * tint, 0, 1)`` (Rec. 601 luminance)."""
    weights = torch.tensor([0.299, 0.587, 0.114], device=image.device, dtype=image.dtype)
    luminance = (image[..., :3] * weights).sum(-1, keepdim=True)
    tinted = (2.0 * luminance * torch.tensor(tint, device=image.device, dtype=image.dtype)).clamp(0.0, 1.0)
    return (1.0 - strength) * image[..., :3] + strength * tinted


# ----------------------------------------------------------------------------------------------------------------------
# InstructPix2Pix (diffusers)
# ----------------------------------------------------------------------------------------------------------------------


@dataclass
class InstructPix2PixEditorConfig(EditorConfig):
    """InstructPix2Pix through diffusers, conditioned on the original image: in-loop as Instruct-NeRF2NeRF does (the
    render noised to a random level), one-shot as InstructPix2Pix does (each original edited once from full noise)."""

    _target: type = field(default_factory=lambda: InstructPix2PixEditor)
    """Editor class to instantiate."""
    instruction: str = ""
    """The edit instruction, e.g. 'Turn the cat into a tiger'."""
    model: str = "timbrooks/instruct-pix2pix"
    """diffusers model id on the Hugging Face hub, or a local folder with a saved StableDiffusionInstructPix2PixPipeline."""
    guidance_scale: float = 7.5
    """Classifier-free guidance on the instruction (Instruct-NeRF2NeRF: 7.5)."""
    image_guidance_scale: float = 1.5
    """Guidance on the original image (Instruct-NeRF2NeRF: 1.5); higher keeps the edit closer to the original."""
    diffusion_steps: int = 20
    """Denoising steps per edit (DDIM)."""
    lower_bound: float = 0.02
    """In-loop edits: smallest noise level (fraction of the scheduler's training timesteps) the render is noised to."""
    upper_bound: float = 0.98
    """In-loop edits: largest noise level; each edit draws one uniformly in [lower_bound, upper_bound]."""
    in_loop: bool = True
    """Edit renders during training (iterative dataset update, from a random noise level); False edits each original
    once before training, from full noise over all diffusion steps (the noise bounds are not used)."""
    half_precision: bool = True
    """float16 weights on CUDA (always float32 on the CPU)."""
    device: str | None = None
    """Device of the diffusion model; None: the training device."""
    seed: int = 0
    """Seed of the noise of the edits."""
    local_files_only: bool = False
    """Never download: load the model from the local Hugging Face cache (or a local folder) only."""


class InstructPix2PixEditor(Editor):
    """See :class:`InstructPix2PixEditorConfig`. diffusers is imported, and the model loaded, on the first edit.

    Raises:
        ImportError: (on the first edit) when diffusers or transformers are not installed, with the install command.
    """

    config: InstructPix2PixEditorConfig

    def __init__(self, config: InstructPix2PixEditorConfig, device: str | torch.device | None = None, **kwargs) -> None:
        super().__init__(config, **kwargs)
        if not config.instruction.strip():
            raise ValueError(
                "InstructPix2Pix needs an instruction: --...editor.instruction 'Turn the cat into a tiger'"
            )
        if not 0.0 <= config.lower_bound <= config.upper_bound <= 1.0:
            raise ValueError(
                f"noise bounds must satisfy 0 <= lower_bound <= upper_bound <= 1, got {config.lower_bound}, "
                f"{config.upper_bound}"
            )
        if config.diffusion_steps < 1:
            raise ValueError(f"diffusion_steps must be >= 1, got {config.diffusion_steps}")
        self.in_loop = bool(config.in_loop)
        self.device = torch.device(config.device or device or "cpu")
        self._pipe = None
        self._text = None
        self._generator: torch.Generator | None = None

    @staticmethod
    def import_diffusers():
        """The diffusers module, or an ImportError saying how to install it."""
        try:
            import diffusers  # noqa: F401
            import transformers  # noqa: F401
        except ImportError as err:
            raise ImportError(f"{DIFFUSERS_HINT} ({err})") from None
        return diffusers

    def _load(self) -> None:
        if self._pipe is not None:
            return

        diffusers = self.import_diffusers()
        check_device(self.device)
        cfg = self.config
        dtype = torch.float16 if cfg.half_precision and self.device.type == "cuda" else torch.float32
        pipe = diffusers.StableDiffusionInstructPix2PixPipeline.from_pretrained(
            cfg.model, torch_dtype=dtype, safety_checker=None, local_files_only=cfg.local_files_only
        )
        pipe.scheduler = diffusers.DDIMScheduler.from_config(pipe.scheduler.config)
        pipe = pipe.to(self.device)
        pipe.set_progress_bar_config(disable=True)
        self._pipe = pipe
        self._dtype = dtype
        with torch.no_grad():
            self._text = self._encode_text([cfg.instruction, ""])  # [2, T, C]: instruction, empty
        self._generator = torch.Generator(device=self.device).manual_seed(cfg.seed)

    def _encode_text(self, texts: list[str]) -> Tensor:
        pipe = self._pipe
        length = min(int(pipe.tokenizer.model_max_length), int(pipe.text_encoder.config.max_position_embeddings))
        tokens = pipe.tokenizer(
            texts,
            padding="max_length",
            max_length=length,
            truncation=True,
            return_tensors="pt",
        )
        return pipe.text_encoder(tokens.input_ids.to(self.device))[0].to(self._dtype)

    @torch.no_grad()
    def edit(self, image: Float[Tensor, "H W 3"], view: EditView) -> Float[Tensor, "H W 3"]:
        """Denoising with guidance on the instruction and on the original image (``view.original``).

        In-loop (Instruct-NeRF2NeRF): the image (a render) is encoded and noised to a random level in
        [lower_bound, upper_bound], and only the scheduler's steps below that level run (as diffusers' img2img
        ``strength``). One-shot (InstructPix2Pix): every step runs from pure noise, so the edit depends on the
        original and the seed only, not on ``image``."""
        self._load()
        pipe, cfg = self._pipe, self.config
        height, width = image.shape[:2]
        # The VAE works on multiples of 8 pixels; edit at the nearest such size, then resize back.
        size = (max(8, round(height / 8) * 8), max(8, round(width / 8) * 8))

        def to_vae(x: Tensor) -> Tensor:
            x = x[..., :3].to(self.device).float()
            if tuple(x.shape[:2]) != size:
                x = resize_image(x, size)
            return (2.0 * x - 1.0).permute(2, 0, 1)[None].to(self._dtype)

        scaling = float(getattr(pipe.vae.config, "scaling_factor", 0.18215))
        condition = pipe.vae.encode(to_vae(view.original)).latent_dist.mode()
        scheduler = pipe.scheduler
        scheduler.set_timesteps(cfg.diffusion_steps, device=self.device)
        if self.in_loop:
            latents = pipe.vae.encode(to_vae(image)).latent_dist.sample(self._generator) * scaling
            train_steps = int(scheduler.config.num_train_timesteps)
            u = float(torch.rand((), generator=self._generator, device=self.device))
            level = cfg.lower_bound + (cfg.upper_bound - cfg.lower_bound) * u
            start = int(level * (train_steps - 1))
            timesteps = [t for t in scheduler.timesteps if int(t) <= start] or [scheduler.timesteps[-1]]
            noise = torch.randn(latents.shape, generator=self._generator, device=self.device, dtype=latents.dtype)
            latents = scheduler.add_noise(latents, noise, timesteps[0].reshape(1))
        else:
            timesteps = list(scheduler.timesteps)
            noise = torch.randn(condition.shape, generator=self._generator, device=self.device, dtype=condition.dtype)
            latents = noise * scheduler.init_noise_sigma
        condition = torch.cat([condition, condition, torch.zeros_like(condition)])  # text+image, image, none
        text = torch.cat([self._text[:1], self._text[1:], self._text[1:]])  # instruction, empty, empty
        for t in timesteps:
            model_input = torch.cat([torch.cat([latents] * 3), condition], dim=1)
            prediction = pipe.unet(model_input, t, encoder_hidden_states=text).sample
            with_text, with_image, unconditioned = prediction.chunk(3)
            guided = (
                unconditioned
                + cfg.guidance_scale * (with_text - with_image)
                + cfg.image_guidance_scale * (with_image - unconditioned)
            )
            latents = scheduler.step(guided, t, latents).prev_sample
        decoded = pipe.vae.decode(latents / scaling).sample.float()
        edited = (decoded[0].permute(1, 2, 0) / 2 + 0.5).clamp(0.0, 1.0)
        if tuple(edited.shape[:2]) != (height, width):
            edited = resize_image(edited, (height, width))
        return edited.to(image.device)


EditorConfigs = Union[
    Annotated[InstructPix2PixEditorConfig, tyro.conf.subcommand("instruct-pix2pix")],
    Annotated[FolderEditorConfig, tyro.conf.subcommand("folder")],
    Annotated[RecolourEditorConfig, tyro.conf.subcommand("recolour")],
]
"""The built-in editors as tyro subcommands (``...lifting.editor:folder``); other editors are set in Python."""
