"""``render``: a batch of crops of posed meshes -> RGB, depth, soft mask, triangle ids.

Pipeline (nvdiffrast style, each step its own module):
  raster.project_vertices (JAX) -> raster.rasterize (Warp, no gradient) -> shade.shade
  (interpolation, texture, Lambertian light; Warp + hand-written adjoint) -> background (JAX)
  -> antialias.antialias (Warp + hand-written adjoint) for silhouette gradients.

Back faces of closed meshes (``MeshBatch.closed``) are not rasterised: they are never visible
from outside, and skipping them halves the raster work. Crops where the object crosses the near
plane are clipped there (``raster.py``) and keep their back faces, which the cut lets one see.

Shading: rgb = albedo * (ambient + diffuse * max(0, <n, l>)), with n the interpolated vertex
normal and l = ``light_dir_cam`` the unit direction from the surface towards the light, camera
frame (the default (0, 0, -1) is a headlight). It is evaluated in the object frame
(<R n_obj, l> = <n_obj, R^T l>), so the pose gradient through the normals is a 3-vector per crop.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.struct
import jax
import jax.numpy as jnp

from renderers import antialias as aa_mod
from renderers import shade as shade_mod
from renderers.mesh import MeshBatch
from renderers.raster import (
    backface_cull_sign,
    homogeneous_vertices,
    project_vertices,
    rasterize,
)


@flax.struct.dataclass
class RenderOutput:
    """rgb (B, H, W, 3) float32 [0, 1]; depth (B, H, W) float32 metres, exact (perspective-correct
    z of the visible surface) wherever ``tri_id >= 0`` and 0 elsewhere; mask (B, H, W) float32 in
    [0, 1], 1 inside, soft across the silhouette (it can be > 0 on a pixel just outside, where
    depth is 0: use ``tri_id >= 0`` as the hard mask); tri_id (B, H, W) int32 visible face of
    ``meshes.faces[obj_idx]``, -1 where empty."""

    rgb: jax.Array
    depth: jax.Array
    mask: jax.Array
    tri_id: jax.Array


def _check(name: str, x, shape: Sequence[int | None]) -> None:
    s = tuple(jnp.shape(x))
    if len(s) != len(shape) or any(e is not None and e != d for e, d in zip(shape, s, strict=True)):
        want = tuple("B" if e is None else e for e in shape)
        raise ValueError(f"render: {name} must have shape {want}, got {s}")


def render(
    meshes: MeshBatch,
    obj_idx: jax.Array,
    R: jax.Array,
    t: jax.Array,
    K: jax.Array,
    height: int = 256,
    width: int = 256,
    light_dir_cam: Sequence[float] | jax.Array = (0.0, 0.0, -1.0),
    ambient: float = 0.4,
    diffuse: float = 0.6,
    background: float | jax.Array = 0.0,
    antialias: bool = True,
    stop_gradient: bool = False,
    near_m: float = 0.01,
    backend: str = "warp",
) -> RenderOutput:
    """Render B crops, crop b showing object ``obj_idx[b]`` at pose (R[b], t[b]) seen through K[b].

    Args:
      meshes: MeshBatch from ``stack_meshes``.
      obj_idx: (B,) int32 object index per crop.
      R: (B, 3, 3), t: (B, 3) metres, T_cam_obj (x_cam = R x_obj + t).
      K: (B, 3, 3) intrinsics of the crop, pixels (pixel (i, j) centre at x=j, y=i).
      height, width: static crop size (any, e.g. 480 x 640 for whole scene images).
      light_dir_cam: (3,) or (B, 3) direction towards the light, camera frame (normalised here).
      ambient, diffuse: shading weights, scalars or (B,) (see module docstring).
      background: scalar, (3,) or (B, H, W, 3) colour of empty pixels (no gradient).
      antialias: blend across silhouettes (soft mask and silhouette gradients); False gives
        the hard raster (mask = tri_id >= 0 as float).
      stop_gradient: no gradient through the render (as in DeepIM).
      near_m: near plane in metres (> 0, static); triangles crossing it are clipped there
        (the part nearer than near_m is not drawn; see ``raster.py``), and the cut gets no
        silhouette antialiasing or gradient (``antialias.py``).
      backend: "warp" (fast kernels with hand-written adjoints) or "jax" (reference
        interpolation / antialiasing in jax.numpy; same results, much slower on CPU).
    Returns:
      RenderOutput (see its docstring). Works under jit (height/width/flags static), vmap, grad.
      Gradients reach R, t, K and light_dir_cam; vertex colours, textures, shading weights and
      the background get none. rgb stays in [0, 1] when the mesh colours and the background do
      and ambient + diffuse <= 1 (blending is a convex combination; nothing is clipped).
    """
    num_b = jnp.shape(obj_idx)[0] if jnp.ndim(obj_idx) == 1 else None
    _check("obj_idx", obj_idx, (None,))
    _check("R", R, (num_b, 3, 3))
    _check("t", t, (num_b, 3))
    _check("K", K, (num_b, 3, 3))
    if not jnp.issubdtype(jnp.result_type(obj_idx), jnp.integer):
        raise ValueError(
            f"render: obj_idx must be an integer array, got {jnp.result_type(obj_idx)}"
        )
    if not isinstance(meshes, MeshBatch):
        raise TypeError(f"render: meshes must be a MeshBatch, got {type(meshes).__name__}")
    if int(height) <= 1 or int(width) <= 1:
        raise ValueError(f"render: height and width must be > 1, got {height} x {width}")
    if not float(near_m) > 0.0:
        raise ValueError(f"render: near_m must be > 0, got {near_m}")
    if backend not in ("warp", "jax"):
        raise ValueError(f"render: backend must be 'warp' or 'jax', got {backend!r}")
    height, width = int(height), int(width)
    light = jnp.asarray(light_dir_cam, jnp.float32)
    if light.shape not in ((3,), (num_b, 3)):
        raise ValueError(f"render: light_dir_cam must be (3,) or (B, 3), got {light.shape}")
    bg = jnp.asarray(background, jnp.float32)
    if bg.shape not in ((), (3,), (num_b, height, width, 3)):
        raise ValueError(f"render: background must be scalar, (3,) or (B, H, W, 3), got {bg.shape}")

    R = jnp.asarray(R, jnp.float32)
    t = jnp.asarray(t, jnp.float32)
    K = jnp.asarray(K, jnp.float32)
    obj_idx = jnp.asarray(obj_idx, jnp.int32)
    if stop_gradient:
        R, t, K = jax.lax.stop_gradient((R, t, K))
    shade = shade_mod.shade if backend == "warp" else shade_mod.shade_reference
    antialias_fn = aa_mod.antialias if backend == "warp" else aa_mod.antialias_reference

    faces = jnp.where(meshes.face_mask[..., None], meshes.faces, 0)
    near_m = float(near_m)
    vertices = meshes.vertices[obj_idx]
    verts_scr = project_vertices(vertices, R, t, K, near_m)
    verts_hom = homogeneous_vertices(vertices, R, t, K, near_m)
    cull = backface_cull_sign(meshes.closed[obj_idx], K, verts_hom, near_m)
    tri_id, zbuf = rasterize(
        verts_scr, faces, obj_idx, meshes.num_objects, height, width, cull, verts_hom, near_m
    )

    light = jnp.broadcast_to(light, (num_b, 3))
    light = light * jax.lax.rsqrt(jnp.maximum(jnp.sum(light * light, -1, keepdims=True), 1e-24))
    light_obj = jnp.sum(R * light[:, :, None], axis=1)  # R^T l
    ambient = jnp.broadcast_to(jnp.asarray(ambient, jnp.float32), (num_b,))
    diffuse = jnp.broadcast_to(jnp.asarray(diffuse, jnp.float32), (num_b,))
    bg = jnp.broadcast_to(bg, (1, 1, 1, 3)) if bg.ndim < 4 else bg
    rgb, depth = shade(
        tri_id, verts_scr, faces, obj_idx, meshes, light_obj, ambient, diffuse, bg, verts_hom
    )
    mask = (tri_id >= 0).astype(jnp.float32)
    if antialias:
        nbr, opp = meshes.face_neighbors, meshes.face_opposite
        rgb, mask = antialias_fn(
            rgb, mask, tri_id, zbuf, verts_scr, faces, nbr, opp, obj_idx, verts_hom, near_m
        )
    return RenderOutput(rgb=rgb, depth=depth, mask=mask, tri_id=tri_id)
