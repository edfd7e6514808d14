"""Warp-lang rasteriser with a differentiable JAX shading and silhouette stage.

``render(meshes, obj_idx, R, t, K, ...)`` renders a batch of crops inside jit/vmap/grad on CPU and
CUDA; meshes come from ``load_mesh`` / ``mesh_from_trimesh`` and are batched by ``stack_meshes``.
"""

from renderers.mesh import (
    Mesh,
    MeshBatch,
    load_mesh,
    mesh_diameter,
    mesh_from_trimesh,
    sample_points,
    stack_meshes,
)
from renderers.render import RenderOutput, render

__all__ = [
    "Mesh",
    "MeshBatch",
    "RenderOutput",
    "load_mesh",
    "mesh_diameter",
    "mesh_from_trimesh",
    "render",
    "sample_points",
    "stack_meshes",
]
