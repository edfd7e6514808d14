"""Warp-lang rasteriser with a differentiable JAX shading and silhouette stage."""
