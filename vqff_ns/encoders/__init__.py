"""2D feature encoders whose features VQ-FF lifts into 3D: OpenCLIP (image + text) and DINO (image only).

Importing this package is cheap: open_clip and timm are imported only when an encoder is built.

Example::

    encoder = OpenCLIPEncoderConfig(model_name="ViT-B-16", pretrained="laion2b_s34b_b88k").setup(device="cuda")
    spec = encoder.spec()  # JSON-serializable; later, in another process:
    encoder = build_encoder_from_spec(spec, device="cpu")
"""

from vqff_ns.encoders.base import FeatureEncoder, FeatureEncoderConfig, build_encoder_from_spec
from vqff_ns.encoders.dino import DINOEncoder, DINOEncoderConfig
from vqff_ns.encoders.openclip import (
    BUNDLED_MODEL_CONFIG_DIR,
    TINY_CLIP_CONFIG,
    TINY_CLIP_MODEL_NAME,
    OpenCLIPEncoder,
    OpenCLIPEncoderConfig,
)

__all__ = [
    "BUNDLED_MODEL_CONFIG_DIR",
    "DINOEncoder",
    "DINOEncoderConfig",
    "FeatureEncoder",
    "FeatureEncoderConfig",
    "OpenCLIPEncoder",
    "OpenCLIPEncoderConfig",
    "TINY_CLIP_CONFIG",
    "TINY_CLIP_MODEL_NAME",
    "build_encoder_from_spec",
]
