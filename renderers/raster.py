"""Vertex projection (JAX, differentiable) and rasterisation (Warp, discrete).

``project_vertices`` maps object-frame vertices to screen space; ``rasterize`` turns the screen
vertices into per-pixel triangle ids and a z-buffer. Rasterisation is a step function of the
pose, so it carries no gradient: its inputs are wrapped in ``stop_gradient`` and all pose
gradients come from ``interpolate`` and ``antialias``.

Near plane: vertices with z_cam < ``near_m`` (or non-finite) are marked invalid (z = -1) and
every triangle that touches one is skipped, not clipped. Objects crossing the near plane lose
those triangles; at the working distances of pose estimation (>= 10 cm) this never happens.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from renderers import interop


def project_vertices(
    vertices_obj: jax.Array, R: jax.Array, t: jax.Array, K: jax.Array, near_m: float = 0.01
) -> jax.Array:
    """Object-frame vertices to screen space.

    Args:
      vertices_obj: (B, V, 3) float32 metres; R (B, 3, 3), t (B, 3) metres (T_cam_obj);
        K (B, 3, 3) pixels.
      near_m: near plane, metres.
    Returns:
      (B, V, 3) float32 (x_px, y_px, z_cam_m); invalid vertices are (0, 0, -1). Finite values
      and finite gradients everywhere.
    """
    x_cam = jnp.einsum("bij,bvj->bvi", R, vertices_obj) + t[:, None, :]
    uvw = jnp.einsum("bij,bvj->bvi", K, x_cam)
    z = x_cam[..., 2]
    valid = (z >= near_m) & jnp.all(jnp.isfinite(uvw), axis=-1) & (uvw[..., 2] > 0.0)
    w_safe = jnp.where(valid, uvw[..., 2], 1.0)
    x = jnp.where(valid, uvw[..., 0] / w_safe, 0.0)
    y = jnp.where(valid, uvw[..., 1] / w_safe, 0.0)
    # Screen coordinates far outside any crop only waste raster work and lose float precision.
    x = jnp.clip(x, -1e6, 1e6)
    y = jnp.clip(y, -1e6, 1e6)
    return jnp.stack([x, y, jnp.where(valid, z, -1.0)], axis=-1)


def rasterize(
    verts_scr: jax.Array,
    faces: jax.Array,
    obj_idx: jax.Array,
    num_objects: int,
    height: int,
    width: int,
    cull: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Visible triangle and z-buffer per pixel.

    Args:
      verts_scr: (B, V, 3) float32 from ``project_vertices``.
      faces: (O, F, 3) int32; rows (0, 0, 0) are padding.
      obj_idx: (B,) int32 object of each crop.
      cull: (B,) float32 or None: skip triangles whose screen-space signed area (cross product
        of the edges in pixel coordinates) has this sign; ``backface_cull_sign`` gives the
        value that removes the back faces of closed meshes. 0 / None keeps every triangle.
    Returns:
      tri_id (B, H, W) int32, index into ``faces[obj_idx[b]]``, -1 where empty;
      zbuf (B, H, W) float32 metres of the nearest surface, 3e38 where empty.
    """
    verts_scr = jax.lax.stop_gradient(verts_scr)
    if cull is None:
        cull = jnp.zeros(verts_scr.shape[0], jnp.float32)
    cull = jax.lax.stop_gradient(cull.astype(jnp.float32))
    return interop.rasterize_ffi(verts_scr, faces, obj_idx, cull, num_objects, height, width)


def backface_cull_sign(closed: jax.Array, K: jax.Array) -> jax.Array:
    """(B,) cull sign for ``rasterize``: closed (B,) bool (outward-oriented closed mesh, see
    ``MeshBatch.closed``), K (B, 3, 3). A triangle whose outward normal points away from the
    camera projects with positive signed area when fx * fy > 0 (x right, y down)."""
    return jnp.where(closed, jnp.sign(K[:, 0, 0] * K[:, 1, 1]), 0.0).astype(jnp.float32)
