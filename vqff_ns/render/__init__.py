"""Rendering of Gaussian splats for the splat-based feature field (vqff-langsplat).

``rasterize`` has gsplat's semantics on two backends: gsplat's CUDA kernels, and a pure-torch tile-masked dense
compositor that runs anywhere (CPU training and rendering, parity tests). Importing this package is cheap: gsplat
is imported inside the functions that use it.
"""
