"""Vector-Quantized Feature Fields (VQ-FF) for fast 3D semantic lifting, as a nerfstudio plugin.

Importing this package is cheap: ``VQFeatureField`` is resolved on first access.
"""

__version__ = "0.1.0"

__all__ = ["VQFeatureField", "__version__"]


def __getattr__(name: str):
    if name == "VQFeatureField":
        from vqff_ns.vqff import VQFeatureField

        return VQFeatureField
    raise AttributeError(f"module 'vqff_ns' has no attribute {name!r}")
